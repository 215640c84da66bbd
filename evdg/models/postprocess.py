"""Fixed-shape, jittable YOLOX post-processing (docs/models.md).

RVT's `postprocess`: threshold on sigma(obj) * class_conf, then class-aware
greedy NMS (torchvision `batched_nms`) on that score. XLA needs static
shapes, so the candidates are the top `pre_nms_topk` anchors by score (a cap
RVT does not have) and the survivors are packed into `max_det` rows with a
validity mask (the evaluation keeps them all: max_det = pre_nms_topk).

The score COCO ranks the detections by is a choice (`detection_scores`):
RVT writes `class_conf` alone (its `to_prophesee`; the papers' numbers),
YOLOX's own evaluation `sigma(obj) * class_conf`. With one class and
YOLOX's loss, which trains the class output on the assigned anchors only,
the class confidence of a background anchor that passes the threshold is
untrained, so RVT's score ranks such boxes by a number the loss never saw.
"""

import jax
import jax.numpy as jnp

from evdg.core import boxes as boxes_lib

# The detection scores COCO can rank by (`detection_scores`): "class" =
# class_conf (RVT, the papers' protocol), "obj_class" = sigma(obj) x
# class_conf (YOLOX).
SCORES = ("class", "obj_class")


def detection_scores(dets: jax.Array, score: str = "class") -> jax.Array:
  """The score of each detection row that COCO ranks by.

  Args:
    dets: float [..., 7] rows (x1, y1, x2, y2, obj, class_conf, class), as
      `postprocess` returns them (NumPy or JAX).
    score: one of `SCORES`: "class" -> class_conf (RVT's `to_prophesee`),
      "obj_class" -> obj * class_conf (YOLOX's COCO evaluator; the
      quantity `postprocess` thresholds and orders by).

  Returns:
    float [...] scores in [0, 1].

  Raises:
    ValueError: an unknown `score`.
  """
  check_score(score)
  if score == "class":
    return dets[..., 5]
  return dets[..., 4] * dets[..., 5]


def check_score(score: str) -> None:
  """Raises ValueError unless `score` is one of `SCORES`."""
  if score not in SCORES:
    raise ValueError(f"unknown detection score {score!r}; known: "
                     f"{', '.join(SCORES)}")


def greedy_nms_mask(boxes: jax.Array, classes: jax.Array, valid: jax.Array,
                    iou_thre: float) -> jax.Array:
  """Class-aware greedy NMS over candidates sorted by decreasing score.

  Candidate k is kept iff it is valid and no kept candidate of higher rank
  and the same class overlaps it with IoU > iou_thre (torchvision's rule).

  Args:
    boxes: float32 [K, 4] xyxy, sorted by decreasing score.
    classes: int32 [K] class of each candidate.
    valid: bool [K] candidates that passed the confidence threshold.
    iou_thre: IoU above which the lower-ranked box is suppressed.
  Returns:
    bool [K] keep mask.
  """
  k = boxes.shape[0]
  rank = jnp.arange(k)
  # suppress[a, b]: a would suppress b if a is kept.
  suppress = ((boxes_lib.pairwise_iou_xyxy(boxes, boxes) > iou_thre)
              & (classes[:, None] == classes[None, :])
              & (rank[:, None] < rank[None, :]))

  def body(a, keep):
    # Visiting in rank order, keep[a] is final once reached: only
    # higher-ranked boxes can have suppressed it.
    return jnp.where(keep[a], keep & ~suppress[a], keep)

  return jax.lax.fori_loop(0, k, body, valid)


def _postprocess_one(dec, conf_thre, nms_thre, pre_nms_topk, max_det):
  """One image: dec float32 [A, 5 + C] -> ([max_det, 7], bool [max_det])."""
  cls_prob = dec[:, 5:]
  class_conf = jnp.max(cls_prob, axis=-1)
  class_pred = jnp.argmax(cls_prob, axis=-1).astype(jnp.int32)
  obj = dec[:, 4]
  score = obj * class_conf
  passed = score >= conf_thre
  # Failed anchors rank below every passing one (scores are >= 0).
  _, idx = jax.lax.top_k(jnp.where(passed, score, -1.0), pre_nms_topk)
  boxes = boxes_lib.cxcywh_to_xyxy(dec[idx, :4])
  keep = greedy_nms_mask(boxes, class_pred[idx], passed[idx], nms_thre)
  # Pack the kept candidates to the front, preserving score order.
  order = jnp.argsort(~keep, stable=True)[:max_det]
  rows = jnp.concatenate(
      [boxes[order], obj[idx][order, None], class_conf[idx][order, None],
       class_pred[idx][order, None].astype(dec.dtype)], axis=-1)
  row_valid = keep[order]
  return jnp.where(row_valid[:, None], rows, 0.0), row_valid


def postprocess(decoded: jax.Array, conf_thre: float = 0.1,
                nms_thre: float = 0.45, pre_nms_topk: int = 1000,
                max_det: int = 300) -> tuple[jax.Array, jax.Array]:
  """Confidence threshold + class-aware NMS with fixed output shapes.

  Args:
    decoded: float32 [N, A, 5 + C] from `yolox_head.decode_outputs`
      (boxes cxcywh in input pixels, sigmoided obj and cls).
    conf_thre: keep anchors with sigma(obj) * class_conf >= conf_thre
      (RVT config 0.1; the papers' evaluations use 0.001). May be traced.
    nms_thre: NMS IoU threshold. May be traced.
    pre_nms_topk: static; candidates entering NMS (top by score), clipped
      to A.
    max_det: static; output rows per image, clipped to the candidate count.
      Survivors beyond it (lowest sigma(obj) * class_conf) are dropped.
  Returns:
    dets: float32 [N, max_det, 7] rows (x1, y1, x2, y2, obj, class_conf,
      class) in input pixels, ordered by decreasing obj * class_conf, zero
      where invalid. The COCO score is column 5 (class_conf).
    valid: bool [N, max_det].
  Raises:
    ValueError: on a bad shape or non-positive static sizes.
  """
  if decoded.ndim != 3 or decoded.shape[-1] < 6:
    raise ValueError(f"decoded must be [N, A, 5 + C] with C >= 1, got "
                     f"{decoded.shape}")
  if pre_nms_topk < 1 or max_det < 1:
    raise ValueError(f"pre_nms_topk ({pre_nms_topk}) and max_det "
                     f"({max_det}) must be >= 1")
  k = min(pre_nms_topk, decoded.shape[1])
  m = min(max_det, k)
  fn = lambda d: _postprocess_one(d, conf_thre, nms_thre, k, m)
  return jax.vmap(fn)(decoded)
