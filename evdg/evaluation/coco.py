"""COCO box metrics through the pycocotools API.

One COCO image per label frame; `category_id = class + 1`; GT `area = w*h`;
detections scored by the score they carry (`eval.score`: RVT's class
confidence or YOLOX's objectness x class confidence). The same box
filter is applied to ground truth and predictions before matching, as the
Prophesee/RVT evaluators do.

Area ranges are pycocotools' defaults (small < 32^2, medium 32^2-96^2,
large > 96^2 px^2, in the evaluated image's pixels). The paper describes
AP_M / AP_L by side length (32-96 px, > 96 px); evdg reports the area-based
values that pycocotools computes. At a resolution below 720x1280 the same
absolute bins are used, so the same object falls into a smaller bin (at
180x320, a 96 px side at 720x1280 is 24 px): compare AP_S/M/L only between
runs at one resolution.

Engines: "pycocotools" (the reference); "faster" (faster-coco-eval:
identical numbers, tested, several times faster, but no per-image
results); "fast" (faster-coco-eval's numbers and evdg's own NumPy matching
for the match records, `evdg.evaluation.matching`: the same records as
pycocotools and its numbers to 1e-12 -- faster-coco-eval sums in another
order --, tested, at about a fifth of its time).

`coco_metrics_and_matches` also returns the evaluation's per-image match
records (`evdg.evaluation.matches`), from which the AP of any subset or
bootstrap multiset of the frames is recomputed without pycocotools
("pycocotools" and "fast" engines).
"""

from __future__ import annotations

import contextlib
import io
from typing import Sequence

import numpy as np

from evdg.core import boxes as boxes_lib

METRIC_NAMES = ("AP", "AP50", "AP75", "AP_S", "AP_M", "AP_L")
# Detections per image COCO scores (its maxDets for AP): the highest by
# score; the rest of an image's detections are ignored.
MAX_DETS = 100


def _engine(name):
  if name == "pycocotools":
    from pycocotools.coco import COCO  # pylint: disable=g-import-not-at-top
    from pycocotools.cocoeval import COCOeval  # pylint: disable=g-import-not-at-top
    return COCO, COCOeval
  if name in ("faster", "fast"):
    from faster_coco_eval import COCO  # pylint: disable=g-import-not-at-top
    from faster_coco_eval import COCOeval_faster  # pylint: disable=g-import-not-at-top
    return COCO, COCOeval_faster
  raise ValueError(f"unknown COCO engine {name!r} (pycocotools | faster | "
                   "fast)")


def coco_metrics(gt: Sequence[tuple[np.ndarray, np.ndarray]],
                 det: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]],
                 height: int, width: int, num_classes: int = 1,
                 min_side: float = 0.0, min_diag: float = 0.0,
                 engine: str = "pycocotools",
                 max_dets: int = MAX_DETS) -> dict[str, float | None]:
  """COCO AP metrics over a list of frames.

  Args:
    gt: per frame (boxes float [M, 4] xywh px, labels int [M]).
    det: per frame (boxes float [K, 4] xywh px, scores float [K] = class
      confidence, labels int [K]); same length as `gt`.
    height, width: image size in pixels.
    num_classes: number of classes (categories 1..num_classes).
    min_side, min_diag: the box filter applied to GT and detections.
    engine: "pycocotools" (reference), "faster" (faster-coco-eval) or
      "fast" (faster-coco-eval's numbers, evdg's match records).
    max_dets: detections per image scored, the highest by score (COCO's
      maxDets, 100 by default); pass every detection, COCO keeps these.
  Returns:
    {AP, AP50, AP75, AP_S, AP_M, AP_L}: floats in [0, 1], or None where
    COCO leaves a metric undefined (no GT in that size range). With no GT
    box at all every metric is None.
  """
  return coco_metrics_and_matches(gt, det, height, width, num_classes,
                                  min_side, min_diag, engine,
                                  max_dets=max_dets)[0]


def coco_metrics_and_matches(
    gt: Sequence[tuple[np.ndarray, np.ndarray]],
    det: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]],
    height: int, width: int, num_classes: int = 1, min_side: float = 0.0,
    min_diag: float = 0.0, engine: str = "pycocotools",
    sequence_ids: Sequence | None = None,
    frame_indices: Sequence[int] | None = None, max_dets: int = MAX_DETS):
  """`coco_metrics` plus the per-image match records of the evaluation.

  Args:
    gt, det, height, width, num_classes, min_side, min_diag, engine,
      max_dets: as `coco_metrics`.
    sequence_ids: per frame, its sequence (kept in the records so that a
      bootstrap can resample sequences; None = one per frame).
    frame_indices: per frame, its index within the sequence (None = 0..).

  Returns:
    (metrics, records): metrics as `coco_metrics`; records an
    `evdg.evaluation.matches.MatchRecords` over the frames (from which the AP of
    any multiset of the frames can be recomputed), or None with
    engine='faster' (its C++ evaluator keeps no per-image results).
  """
  _engine(engine)  # an unknown engine fails before any work
  from evdg.evaluation import matches as coco_matches  # pylint: disable=g-import-not-at-top
  if len(gt) != len(det):
    raise ValueError(f"{len(gt)} GT frames but {len(det)} detection frames")
  if sequence_ids is not None and len(sequence_ids) != len(gt):
    raise ValueError(f"{len(sequence_ids)} sequence ids for {len(gt)} frames")
  images, annotations, results = [], [], []
  kept = []  # the filtered frames, for engine="fast"'s own matching
  for i, ((gb, gl), (db, ds, dl)) in enumerate(zip(gt, det), start=1):
    images.append({"id": i, "height": int(height), "width": int(width)})
    gb = np.asarray(gb, np.float64).reshape(-1, 4)
    gl = np.asarray(gl).reshape(-1)
    keep = boxes_lib.size_mask(gb, min_side, min_diag)
    for b, l in zip(gb[keep], gl[keep]):
      annotations.append({
          "id": len(annotations) + 1, "image_id": i,
          "category_id": int(l) + 1, "bbox": [float(v) for v in b],
          "area": float(b[2] * b[3]), "iscrowd": 0, "ignore": 0})
    db = np.asarray(db, np.float64).reshape(-1, 4)
    ds = np.asarray(ds, np.float64).reshape(-1)
    dl = np.asarray(dl).reshape(-1)
    dkeep = boxes_lib.size_mask(db, min_side, min_diag)
    if engine == "fast":
      kept.append(((gb[keep], gl[keep]), (db[dkeep], ds[dkeep], dl[dkeep])))
    for b, s, l in zip(db[dkeep], ds[dkeep], dl[dkeep]):
      results.append({"image_id": i, "category_id": int(l) + 1,
                      "bbox": [float(v) for v in b], "score": float(s),
                      "area": float(b[2] * b[3])})
  if not annotations:
    return ({k: None for k in METRIC_NAMES},
            coco_matches.empty(num_classes, _ids(sequence_ids, len(gt)),
                               frame_indices))
  COCO, COCOeval = _engine(engine)
  with contextlib.redirect_stdout(io.StringIO()):
    coco_gt = COCO()
    coco_gt.dataset = {
        "images": images, "annotations": annotations,
        "categories": [{"id": c + 1, "name": str(c)}
                       for c in range(num_classes)]}
    coco_gt.createIndex()
    coco_dt = coco_gt.loadRes(results) if results else COCO()
    if not results:
      coco_dt.dataset = {"images": images, "annotations": [],
                         "categories": coco_gt.dataset["categories"]}
      coco_dt.createIndex()
    ev = COCOeval(coco_gt, coco_dt, "bbox")
    ev.params.imgIds = [im["id"] for im in images]
    # AP and AR use the last entry (COCO's default is [1, 10, 100]).
    ev.params.maxDets = [min(1, max_dets), min(10, max_dets), int(max_dets)]
    ev.evaluate()
    ev.accumulate()
    ev.summarize()
  stats = np.asarray(ev.stats[:6], np.float64)
  metrics = {k: (None if v < 0 else float(v))
             for k, v in zip(METRIC_NAMES, stats)}
  # Image ids 1..n are in frame order, as pycocotools sorts them.
  if engine == "pycocotools":
    records = coco_matches.from_cocoeval(ev, _ids(sequence_ids, len(gt)),
                                         frame_indices)
  elif engine == "fast":
    from evdg.evaluation import matching  # pylint: disable=g-import-not-at-top
    records = matching.match_records(
        [k[0] for k in kept], [k[1] for k in kept], num_classes,
        sequence_ids=_ids(sequence_ids, len(gt)),
        frame_indices=frame_indices, max_dets=int(max_dets))
  else:
    records = None
  return metrics, records


def _ids(sequence_ids, n):
  return [str(i) for i in range(n)] if sequence_ids is None else list(
      sequence_ids)
