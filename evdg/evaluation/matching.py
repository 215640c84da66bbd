"""COCO's per-image matching of detections to ground truth, in NumPy.

pycocotools' `COCOeval.evaluate()` matches every image's detections to its
GT boxes in Python, once per area range, which made it most of the cost of
scoring a test split (benchmarks/RESULTS.md). The study's bootstrap needs only the area range 'all' at maxDets
100 (`evdg.evaluation.matches.MatchRecords`). `match_records` computes
exactly those records with pycocotools' rules, vectorised over the images
(a loop over the detection rank, at most maxDets steps):

  per (image, category): the detections by descending score (a stable
  sort, as pycocotools' mergesort), the first maxDets; the bbox IoU with
  pycocotools' arithmetic (intersection min(x1 + w1, x2 + w2) - max(x1,
  x2) and likewise in y, union a1 + a2 - i, in float64); then at every IoU
  threshold t, in score order, each detection takes the still unmatched
  GT box with the highest IoU >= t (of equal IoUs the later box, as
  pycocotools' `ious < iou` test keeps the last). No GT box is a crowd or
  ignored (evdg's boxes are filtered before scoring), so no detection is
  ignored either.

The records equal `matches.from_cocoeval` of a pycocotools evaluation of
the same frames (tested on random and real detections); the COCO numbers
themselves come from faster-coco-eval (`evdg.evaluation.coco`, engine
"fast").
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

# pycocotools' default thresholds (Params.setDetParams).
IOU_THRS = np.linspace(0.5, 0.95, int(np.round((0.95 - 0.5) / 0.05)) + 1,
                       endpoint=True)
REC_THRS = np.linspace(0.0, 1.00, int(np.round((1.00 - 0.0) / 0.01)) + 1,
                       endpoint=True)


def bbox_iou(det: np.ndarray, gt: np.ndarray) -> np.ndarray:
  """float64 [..., D, G]: IoU of xywh boxes det [..., D, 4] and gt [..., G,
  4], with pycocotools' `bbIou` arithmetic (no crowd boxes)."""
  d = det[..., :, None, :]
  g = gt[..., None, :, :]
  w = (np.minimum(d[..., 0] + d[..., 2], g[..., 0] + g[..., 2])
       - np.maximum(d[..., 0], g[..., 0]))
  h = (np.minimum(d[..., 1] + d[..., 3], g[..., 1] + g[..., 3])
       - np.maximum(d[..., 1], g[..., 1]))
  inter = np.where((w > 0) & (h > 0), w * h, 0.0)
  union = d[..., 2] * d[..., 3] + g[..., 2] * g[..., 3] - inter
  with np.errstate(invalid="ignore", divide="ignore"):
    out = inter / union
  return np.where(inter > 0, out, 0.0)


def match_records(gt: Sequence[tuple[np.ndarray, np.ndarray]],
                  det: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]],
                  num_classes: int, *, sequence_ids: Sequence,
                  frame_indices: Sequence[int] | None = None,
                  max_dets: int = 100):
  """The `MatchRecords` of frames scored by COCO (area 'all', maxDets).

  Args:
    gt: per frame (boxes float [M, 4] xywh pixels, labels int [M]),
      already filtered (none ignored).
    det: per frame (boxes [K, 4] xywh, scores [K], labels [K]).
    num_classes: categories 0..C-1 (COCO ids 1..C).
    sequence_ids: per frame, its sequence.
    frame_indices: per frame, its index in the sequence (None = 0..).
    max_dets: COCO's maxDets (the last entry), detections per image and
      category.

  Returns:
    `matches.MatchRecords` equal to `matches.from_cocoeval` of pycocotools
    on the same frames.
  """
  from evdg.evaluation import matches  # pylint: disable=g-import-not-at-top
  n_img, t = len(gt), len(IOU_THRS)
  if len(det) != n_img or len(sequence_ids) != n_img:
    raise ValueError(f"{n_img} GT frames, {len(det)} detection frames, "
                     f"{len(sequence_ids)} sequence ids")
  num_gt = np.zeros((num_classes, n_img), np.int64)
  parts = []  # (category, image [N], score [N], matched [T, N])
  for k in range(num_classes):
    gboxes, dboxes, dscores = [], [], []
    for (gb, gl), (db, ds, dl) in zip(gt, det):
      gb = np.asarray(gb, np.float64).reshape(-1, 4)
      db = np.asarray(db, np.float64).reshape(-1, 4)
      ds = np.asarray(ds, np.float64).reshape(-1)
      gboxes.append(gb[np.asarray(gl).reshape(-1) == k])
      sel = np.asarray(dl).reshape(-1) == k
      order = np.argsort(-ds[sel], kind="mergesort")[:max_dets]
      dboxes.append(db[sel][order])
      dscores.append(ds[sel][order])
    num_gt[k] = [len(g) for g in gboxes]
    n_g = max((len(g) for g in gboxes), default=0)
    n_d = max((len(d) for d in dboxes), default=0)
    if n_d == 0:
      continue
    gpad = np.zeros((n_img, max(n_g, 1), 4))
    gvalid = np.zeros((n_img, max(n_g, 1)), bool)
    dpad = np.zeros((n_img, n_d, 4))
    dvalid = np.zeros((n_img, n_d), bool)
    for i, (g, d) in enumerate(zip(gboxes, dboxes)):
      gpad[i, :len(g)], gvalid[i, :len(g)] = g, True
      dpad[i, :len(d)], dvalid[i, :len(d)] = d, True
    iou = np.where(gvalid[:, None, :], bbox_iou(dpad, gpad), -1.0)
    taken = np.zeros((n_img, t, gpad.shape[1]), bool)
    matched = np.zeros((n_img, t, n_d), bool)
    rev = np.arange(gpad.shape[1])[::-1]
    for r in range(n_d):
      cand = iou[:, r, None, :]  # [I, 1, G]
      ok = (~taken) & (cand >= np.minimum(IOU_THRS, 1 - 1e-10)[None, :,
                                                                 None])
      ok &= dvalid[:, r, None, None]
      score = np.where(ok, np.broadcast_to(cand, ok.shape), -np.inf)
      # The highest IoU; of equal ones the last box (argmax on the
      # reversed boxes finds the last maximum).
      last = rev[np.argmax(score[..., ::-1], axis=-1)]  # [I, T]
      hit = np.take_along_axis(ok, last[..., None], -1)[..., 0]
      np.put_along_axis(taken, last[..., None],
                        np.take_along_axis(taken, last[..., None], -1)
                        | hit[..., None], -1)
      matched[:, :, r] = hit
    for i in range(n_img):
      n = len(dboxes[i])
      if n:
        parts.append((k, i, dscores[i], matched[i, :, :n]))
  seq = np.asarray([str(s) for s in sequence_ids])
  cat = lambda xs, dt: np.concatenate(xs) if xs else np.zeros(0, dt)
  return matches.MatchRecords(
      iou_thrs=IOU_THRS.copy(), rec_thrs=REC_THRS.copy(),
      category_ids=np.arange(1, num_classes + 1, dtype=np.int64),
      sequence_id=seq,
      frame_index=(np.arange(n_img) if frame_indices is None else
                   np.asarray(frame_indices, np.int64)),
      num_gt=num_gt,
      det_category=cat([np.full(len(p[2]), p[0], np.int64) for p in parts],
                       np.int64),
      det_image=cat([np.full(len(p[2]), p[1], np.int64) for p in parts],
                    np.int64),
      det_score=cat([p[2] for p in parts], np.float64),
      det_matched=(np.concatenate([p[3] for p in parts], 1) if parts else
                   np.zeros((t, 0), bool)),
      det_ignore=np.zeros((t, sum(len(p[2]) for p in parts)), bool))
