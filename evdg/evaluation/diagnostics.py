"""Where the AP is lost: COCO AP by box size and by events per box.

COCO's `areaRng` filter is a generic range test on each annotation's
`area` field: ground truth outside the range is ignored, and so are
unmatched detections outside it. Putting another per-box quantity into
`area` (for ground truth and detections alike) gives AP restricted to any
such bins -- here sqrt(box area) in pixels and the number of events that
fall inside the box in its window. A detection is binned by the same
quantity measured on its own box, which is what COCO does with sizes.
"""

from __future__ import annotations

import contextlib
import io
from typing import Sequence

import numpy as np

# Bins in pixels of sqrt(w * h) and in events inside the box per window.
SIZE_BINS = (("<12 px", 0, 12), ("12-24 px", 12, 24), ("24-48 px", 24, 48),
             (">=48 px", 48, 1e9))
EVENT_BINS = (("<10 ev", 0, 10), ("10-50 ev", 10, 50),
              ("50-200 ev", 50, 200), (">=200 ev", 200, 1e12))


def events_in_boxes(x: np.ndarray, y: np.ndarray,
                    boxes: np.ndarray) -> np.ndarray:
  """Number of events inside each box.

  Args:
    x, y: int or float [N] event pixel coordinates of one window.
    boxes: float [M, 4] (x, y, w, h) in pixels.

  Returns:
    int64 [M]: events with x in [x0, x0 + w) and y in [y0, y0 + h).
  """
  b = np.asarray(boxes, np.float64).reshape(-1, 4)
  if b.shape[0] == 0 or len(x) == 0:
    return np.zeros((b.shape[0],), np.int64)
  # A 2-D histogram of the window, then box sums from its integral image:
  # O(N + M) instead of O(N * M).
  h = int(max(np.max(y) + 1, np.ceil(b[:, 1] + b[:, 3]).max(), 1))
  w = int(max(np.max(x) + 1, np.ceil(b[:, 0] + b[:, 2]).max(), 1))
  img = np.zeros((h + 1, w + 1), np.int64)
  np.add.at(img, (np.asarray(y, np.int64) + 1, np.asarray(x, np.int64) + 1),
            1)
  ii = img.cumsum(0).cumsum(1)
  # Pixel (u, v) is inside when x0 <= u < x0 + w: integer columns
  # ceil(x0) .. ceil(x0 + w) - 1.
  x0 = np.clip(np.ceil(b[:, 0]).astype(np.int64), 0, w)
  x1 = np.clip(np.ceil(b[:, 0] + b[:, 2]).astype(np.int64), 0, w)
  y0 = np.clip(np.ceil(b[:, 1]).astype(np.int64), 0, h)
  y1 = np.clip(np.ceil(b[:, 1] + b[:, 3]).astype(np.int64), 0, h)
  return ii[y1, x1] - ii[y0, x1] - ii[y1, x0] + ii[y0, x0]


def ap_by_bins(gt: Sequence[tuple[np.ndarray, np.ndarray]],
               det: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]],
               gt_values: Sequence[np.ndarray],
               det_values: Sequence[np.ndarray],
               bins: Sequence[tuple[str, float, float]], *, height: int,
               width: int, num_classes: int = 1) -> dict[str, dict]:
  """COCO AP and AP50 restricted to bins of a per-box quantity.

  Args:
    gt: per frame (boxes float [M, 4] xywh px, labels int [M]).
    det: per frame (boxes [K, 4] xywh, scores [K], labels [K]).
    gt_values, det_values: per frame, the binned quantity of each GT box
      ([M]) and each detection ([K]).
    bins: (name, lo, hi) half-open ranges [lo, hi).
    height, width: image size (pixels).
    num_classes: classes 0..num_classes-1.

  Returns:
    {name: {"AP": float | None, "AP50": float | None, "n_gt": int}}; None
    where the bin holds no ground truth.
  """
  from pycocotools.coco import COCO  # pylint: disable=g-import-not-at-top
  from pycocotools.cocoeval import COCOeval  # pylint: disable=g-import-not-at-top
  images, anns, dets, n_gt = [], [], [], {name: 0 for name, _, _ in bins}
  for i, ((gb, gl), (db, ds, dl), gv, dv) in enumerate(
      zip(gt, det, gt_values, det_values), start=1):
    images.append({"id": i, "height": int(height), "width": int(width)})
    for b, l, v in zip(np.reshape(gb, (-1, 4)), np.reshape(gl, -1),
                       np.reshape(gv, -1)):
      anns.append({"id": len(anns) + 1, "image_id": i,
                   "category_id": int(l) + 1,
                   "bbox": [float(c) for c in b],
                   "area": float(v), "iscrowd": 0, "ignore": 0})
      for name, lo, hi in bins:
        n_gt[name] += int(lo <= v < hi)
    for b, s, l, v in zip(np.reshape(db, (-1, 4)), np.reshape(ds, -1),
                          np.reshape(dl, -1), np.reshape(dv, -1)):
      dets.append((i, int(l) + 1, [float(c) for c in b], float(s), float(v)))
  out = {name: {"AP": None, "AP50": None, "n_gt": n_gt[name]}
         for name, _, _ in bins}
  if not anns:
    return out
  with contextlib.redirect_stdout(io.StringIO()):
    coco_gt = COCO()
    coco_gt.dataset = {"images": images, "annotations": anns,
                       "categories": [{"id": c + 1, "name": str(c)}
                                      for c in range(num_classes)]}
    coco_gt.createIndex()
    coco_dt = COCO()
    coco_dt.dataset = {
        "images": images, "categories": coco_gt.dataset["categories"],
        "annotations": [{"id": k + 1, "image_id": i, "category_id": c,
                         "bbox": b, "score": s, "area": v, "iscrowd": 0}
                        for k, (i, c, b, s, v) in enumerate(dets)]}
    coco_dt.createIndex()
    ev = COCOeval(coco_gt, coco_dt, "bbox")
    ev.params.imgIds = [im["id"] for im in images]
    ev.params.areaRng = [[float(lo), float(hi)] for _, lo, hi in bins]
    ev.params.areaRngLbl = [name for name, _, _ in bins]
    ev.evaluate()
    ev.accumulate()
  # precision: [T (IoU), R (recall), K (class), A (bin), M (maxDets)].
  prec = ev.eval["precision"][..., -1]
  for a, (name, _, _) in enumerate(bins):
    p = prec[:, :, :, a]
    if not n_gt[name] or not (p > -1).any():
      continue
    out[name]["AP"] = float(np.mean(p[p > -1]))
    p50 = p[0]
    out[name]["AP50"] = float(np.mean(p50[p50 > -1])) if (
        p50 > -1).any() else None
  return out


def breakdown(frames: Sequence[dict], events: Sequence[np.ndarray], *,
              height: int, width: int, protocol,
              num_classes: int = 1) -> dict[str, dict]:
  """AP by box size and by events per box for predicted frames.

  Args:
    frames: `evaluation.predict_split` output (gt_boxes, det_boxes, ...).
    events: per frame, its window's events (EVENT_DTYPE, x/y in pixels).
    height, width: image size.
    protocol: the evaluation protocol (box filter), as `evaluate` uses.
    num_classes: classes.

  Returns:
    {"size": ap_by_bins(...) over SIZE_BINS, "events": ... over EVENT_BINS,
     "share_gt_lt10_events": float, "n_gt": int}. Frames whose filtered GT
    is empty are skipped (as the evaluation does).
  """
  from evdg.evaluation import protocol as eval_protocol  # pylint: disable=g-import-not-at-top
  gt, det, gsize, dsize, gev, dev = [], [], [], [], [], []
  for f, ev in zip(frames, events):
    gk = eval_protocol.filter_boxes(f["gt_boxes"], f["t_end_us"], protocol)
    if not gk.any():
      continue
    dk = eval_protocol.filter_boxes(f["det_boxes"], f["t_end_us"], protocol)
    gb, db = f["gt_boxes"][gk], f["det_boxes"][dk]
    gt.append((gb, f["gt_labels"][gk]))
    det.append((db, f["det_scores"][dk], f["det_labels"][dk]))
    gsize.append(np.sqrt(gb[:, 2] * gb[:, 3]))
    dsize.append(np.sqrt(np.maximum(db[:, 2] * db[:, 3], 0)))
    gev.append(events_in_boxes(ev["x"], ev["y"], gb))
    dev.append(events_in_boxes(ev["x"], ev["y"], db))
  kw = dict(height=height, width=width, num_classes=num_classes)
  all_gev = np.concatenate(gev) if gev else np.zeros((0,))
  return {"size": ap_by_bins(gt, det, gsize, dsize, SIZE_BINS, **kw),
          "events": ap_by_bins(gt, det, gev, dev, EVENT_BINS, **kw),
          "share_gt_lt10_events": (float(np.mean(all_gev < 10))
                                   if all_gev.size else float("nan")),
          "n_gt": int(all_gev.size)}
