"""YOLOX loss with SimOTA label assignment, fixed-shape and jittable.

Follows RVT's YOLOX (`yolo_head.py::get_losses/get_assignments`, the newer
variant with the centre prior only; docs/models.md, "Loss"):

- Assignment (no gradient): an anchor is geometry-valid for a GT iff its
  centre ((j + 0.5) s, (i + 0.5) s) lies strictly inside the square of
  half-size 1.5 s around the GT centre; candidates are anchors valid for at
  least one GT. cost = L_cls + 3 L_iou + 1e6 [not geometry-valid]; GT g takes
  its k_g = max(1, floor(sum of its top-min(10, n_cand) IoUs)) cheapest
  candidates; an anchor taken by several GTs goes to the argmin-cost GT.
- Losses, each over N_fg = max(total foreground count of the batch, 1):
  5 (1 - IoU^2) on foreground, BCE-with-logits objectness on every anchor,
  BCE-with-logits class on foreground with targets onehot * IoU(pred, GT).

GTs are padded to a fixed M per frame with a validity mask, so a frame
without boxes is just an all-False row and gives a finite loss.
"""

import jax
import jax.numpy as jnp

from evdg.core import boxes as boxes_lib
from evdg.models.yolox_head import decode_boxes

CENTER_RADIUS = 1.5
GEOMETRY_COST = 1e6
IOU_COST_WEIGHT = 3.0
DYNAMIC_K_TOPK = 10
IOU_LOSS_WEIGHT = 5.0


# --------------------------------------------------------------------------
# Assignment.


def simota_assign(pred_boxes: jax.Array, obj_logits: jax.Array,
                  cls_logits: jax.Array, anchor_centers: jax.Array,
                  anchor_strides: jax.Array, gt_boxes: jax.Array,
                  gt_labels: jax.Array, gt_valid: jax.Array
                  ) -> dict[str, jax.Array]:
  """SimOTA assignment of one frame, fixed shapes, no gradient.

  Args:
    pred_boxes: float32 [A, 4] decoded (cx, cy, w, h), input pixels.
    obj_logits: float32 [A].
    cls_logits: float32 [A, C].
    anchor_centers: float32 [A, 2] ((j + 0.5) s, (i + 0.5) s).
    anchor_strides: float32 [A].
    gt_boxes: float32 [M, 4] (cx, cy, w, h), input pixels.
    gt_labels: int32 [M] in [0, C).
    gt_valid: bool [M].
  Returns:
    dict with
      fg: bool [A] foreground anchors.
      matched_gt: int32 [A] index of the matched GT (0 where not fg).
      pred_iou: float32 [A] IoU(pred, matched GT) (0 where not fg).
      cls_target: float32 [A, C] onehot(class) * pred_iou (0 where not fg).
      box_target: float32 [A, 4] matched GT box (0 where not fg).
      num_fg: int32 [] foreground count.
  """
  # The costs are float32 whatever the model dtype (YOLOX disables autocast
  # here): the 1e6 prior term would swamp lower precisions.
  args = jax.lax.stop_gradient(
      (pred_boxes, obj_logits, cls_logits, gt_boxes, anchor_centers,
       anchor_strides))
  (pred_boxes, obj_logits, cls_logits, gt_boxes, anchor_centers,
   anchor_strides) = (jnp.asarray(x, jnp.float32) for x in args)
  num_anchors, num_classes = cls_logits.shape
  gt_valid = gt_valid.astype(bool)
  # Padded GTs become unit boxes so no IoU divides by zero; masks drop them.
  safe_gt = jnp.where(gt_valid[:, None], gt_boxes,
                      jnp.array([0.0, 0.0, 1.0, 1.0], gt_boxes.dtype))

  # Centre prior: strictly inside the (2 * 1.5 s)-wide square.
  radius = CENTER_RADIUS * anchor_strides[None, :]
  delta = jnp.abs(anchor_centers[None, :, :] - safe_gt[:, None, :2])
  geom = (jnp.all(delta < radius[..., None], axis=-1)
          & gt_valid[:, None])                                    # [M, A]
  cand = jnp.any(geom, axis=0)                                    # [A]
  pair = cand[None, :] & gt_valid[:, None]

  iou = boxes_lib.pairwise_iou_cxcywh(safe_gt, pred_boxes)        # [M, A]
  iou_cost = -jnp.log(iou + 1e-8)
  # sum_c BCE(sqrt(sig(cls_c) sig(obj)), onehot_c), logs clamped at -100
  # as torch's binary_cross_entropy, without materialising [M, A, C].
  log_p = 0.5 * (jax.nn.log_sigmoid(cls_logits)
                 + jax.nn.log_sigmoid(obj_logits)[:, None])
  log_1mp = jnp.maximum(jnp.log1p(-jnp.exp(log_p)), -100.0)
  log_p = jnp.maximum(log_p, -100.0)
  neg_all = -jnp.sum(log_1mp, axis=-1)                            # [A]
  label_idx = jnp.clip(gt_labels, 0, num_classes - 1)
  pos_gain = (log_p - log_1mp)[:, label_idx].T                    # [M, A]
  cls_cost = neg_all[None, :] - pos_gain
  cost = (cls_cost + IOU_COST_WEIGHT * iou_cost
          + GEOMETRY_COST * (~geom).astype(cls_cost.dtype))

  # Dynamic k from the top-min(10, n_cand) candidate IoUs; non-candidates
  # count as 0, so a plain top-10 over all anchors sums the same.
  kmax = min(DYNAMIC_K_TOPK, num_anchors)
  top_iou, _ = jax.lax.top_k(jnp.where(pair, iou, 0.0), kmax)
  dyn_k = jnp.maximum(jnp.floor(jnp.sum(top_iou, axis=-1)), 1.0)
  dyn_k = dyn_k.astype(jnp.int32)                                 # [M]

  # Each GT takes its dyn_k cheapest candidates (dyn_k <= 10 = kmax since
  # IoU <= 1). top_k breaks ties by the lower anchor index.
  masked_cost = jnp.where(pair, cost, jnp.inf)
  neg_top, top_idx = jax.lax.top_k(-masked_cost, kmax)            # [M, k]
  take = ((jnp.arange(kmax)[None, :] < dyn_k[:, None])
          & jnp.isfinite(neg_top))
  rows = jnp.broadcast_to(jnp.arange(gt_boxes.shape[0])[:, None],
                          top_idx.shape)
  matching = jnp.zeros(cost.shape, jnp.int32).at[rows, top_idx].add(
      take.astype(jnp.int32))                                     # [M, A]

  # An anchor taken by several GTs goes to the GT of least cost (over all
  # valid GTs, as YOLOX).
  multi = jnp.sum(matching, axis=0) > 1
  best = jnp.argmin(jnp.where(gt_valid[:, None], cost, jnp.inf), axis=0)
  best_onehot = (jnp.arange(gt_boxes.shape[0])[:, None] == best[None, :])
  matching = jnp.where(multi[None, :], best_onehot.astype(jnp.int32),
                       matching)

  fg = jnp.sum(matching, axis=0) > 0
  matched_gt = jnp.where(fg, jnp.argmax(matching, axis=0), 0)
  matched_gt = matched_gt.astype(jnp.int32)
  pred_iou = jnp.where(fg, iou[matched_gt, jnp.arange(num_anchors)], 0.0)
  onehot = jax.nn.one_hot(gt_labels[matched_gt], num_classes,
                          dtype=cls_logits.dtype)
  cls_target = onehot * pred_iou[:, None]
  box_target = jnp.where(fg[:, None], gt_boxes[matched_gt], 0.0)
  return {"fg": fg, "matched_gt": matched_gt, "pred_iou": pred_iou,
          "cls_target": cls_target, "box_target": box_target,
          "num_fg": jnp.sum(fg).astype(jnp.int32)}


# --------------------------------------------------------------------------
# Losses.


def _bce_with_logits(x: jax.Array, y: jax.Array) -> jax.Array:
  """Elementwise BCE-with-logits, stable for large |x|."""
  return jnp.maximum(x, 0.0) - x * y + jnp.log1p(jnp.exp(-jnp.abs(x)))


# Whether `yolox_loss` materialises its targets (see there); False only to
# measure what that saves (benchmarks/bench_loss_targets.py).
MATERIALIZE_TARGETS = True


def _materialize(x: jax.Array) -> jax.Array:
  """x, computed once: its product with the identity over the last axis.

  XLA:CPU removes `optimization_barrier` before fusion, but never fuses a
  dot into an element-wise consumer, so the dot's output is a buffer. The
  product is exact for finite, normal x (each output is x_k * 1 plus
  zeros); subnormals become 0, as XLA:CPU flushes them (box coordinates,
  flags and class ids are never subnormal).

  Args:
    x: float32 [..., K].
  Returns:
    float32 [..., K], equal to x.
  """
  eye = jnp.eye(x.shape[-1], dtype=x.dtype)
  return jnp.einsum("...k,kj->...j", x, eye,
                    precision=jax.lax.Precision.HIGHEST)


def yolox_loss(raw: jax.Array, grids: jax.Array, strides: jax.Array,
               gt_boxes: jax.Array, gt_labels: jax.Array,
               gt_valid: jax.Array,
               iou_weight: float = IOU_LOSS_WEIGHT,
               l1_weight: float = 0.0) -> dict[str, jax.Array]:
  """YOLOX training loss of a batch of frames.

  Args:
    raw: float32 [N, A, 5 + C] undecoded head outputs (`YOLOXHead`).
    grids: float32 [A, 2] cell indices (j, i) from `make_grids`.
    strides: float32 [A] anchor strides from `make_grids`.
    gt_boxes: float32 [N, M, 4] (cx, cy, w, h) in input pixels (a
      dataset's xywh boxes through `evdg.core.boxes.xywh_to_cxcywh`).
    gt_labels: int32 [N, M] class indices in [0, C).
    gt_valid: bool [N, M], False for padding.
    iou_weight: weight of the IoU term (5.0 in YOLOX).
    l1_weight: weight of YOLOX's L1 term on the raw box outputs (0 = off,
      as in RVT; YOLOX switches it on at weight 1 for its last epochs).
  Returns:
    dict of float32 scalars:
      loss: iou_loss + conf_loss + cls_loss (+ l1_loss).
      iou_loss: iou_weight * sum_fg (1 - IoU^2) / N_fg.
      conf_loss: sum_all anchors BCE(obj, fg) / N_fg.
      cls_loss: sum_fg sum_c BCE(cls_c, onehot_c * IoU) / N_fg.
      num_fg: total foreground anchors of the batch (not clamped; RVT
        logs num_fg / num_gts under this name instead).
      l1_loss (only with l1_weight > 0): l1_weight * sum_fg |t - t*|_1 /
        N_fg, t* the target box in the head's own coordinates (offset from
        the cell in strides, log size in strides).
    with N_fg = max(num_fg, 1).
  Raises:
    ValueError: on inconsistent shapes.
  """
  if raw.ndim != 3 or raw.shape[-1] < 6:
    raise ValueError(f"raw must be [N, A, 5 + C] with C >= 1, got "
                     f"{raw.shape}")
  n, a, _ = raw.shape
  if grids.shape != (a, 2) or strides.shape != (a,):
    raise ValueError(f"grids {grids.shape} / strides {strides.shape} do not "
                     f"match {a} anchors")
  m = gt_boxes.shape[1] if gt_boxes.ndim == 3 else -1
  if (gt_boxes.shape != (n, m, 4) or gt_labels.shape != (n, m)
      or gt_valid.shape != (n, m)):
    raise ValueError(f"targets must be boxes [N, M, 4], labels [N, M], valid "
                     f"[N, M] with N = {n}; got {gt_boxes.shape}, "
                     f"{gt_labels.shape}, {gt_valid.shape}")
  # Losses in float32 even for a lower-precision model.
  raw = raw.astype(jnp.float32)
  grids = jnp.asarray(grids, jnp.float32)
  strides = jnp.asarray(strides, jnp.float32)
  pred_boxes = decode_boxes(raw, grids, strides)                  # [N, A, 4]
  obj = raw[..., 4]
  cls = raw[..., 5:]
  centers = (grids + 0.5) * strides[:, None]
  # The targets arrive as [N, M] values the caller computed element-wise
  # (augmentation, box conversion, validity after the zoom). Left alone,
  # XLA:CPU fuses that whole chain into each [N, M, A] cost fusion of the
  # assignment and recomputes it for every anchor: in the default training
  # step the pairwise-IoU fusion took ~10 % of the step, ~30x what it takes
  # on materialised targets. `_materialize` computes them once.
  if MATERIALIZE_TARGETS:
    packed = _materialize(jnp.concatenate(
        [gt_boxes.astype(jnp.float32),
         gt_valid[..., None].astype(jnp.float32),
         gt_labels[..., None].astype(jnp.float32)], -1))
    gt_boxes = packed[..., :4].astype(gt_boxes.dtype)
    gt_valid = packed[..., 4] > 0.5
    gt_labels = packed[..., 5].astype(jnp.int32)

  assign = jax.vmap(simota_assign, in_axes=(0, 0, 0, None, None, 0, 0, 0))(
      pred_boxes, obj, cls, centers, strides, gt_boxes,
      gt_labels.astype(jnp.int32), gt_valid)
  fg = assign["fg"]
  num_fg = jnp.sum(assign["num_fg"]).astype(raw.dtype)
  denom = jnp.maximum(num_fg, 1.0)

  # Background rows compare the box with itself (IoU 1, masked out), which
  # keeps their masked-out gradients finite.
  target = jnp.where(fg[..., None], assign["box_target"],
                     jax.lax.stop_gradient(pred_boxes))
  iou = boxes_lib.iou_cxcywh(pred_boxes, target, eps=1e-16)
  iou_loss = jnp.sum(jnp.where(fg, 1.0 - iou ** 2, 0.0)) / denom
  conf_loss = jnp.sum(_bce_with_logits(obj, fg.astype(raw.dtype))) / denom
  cls_bce = _bce_with_logits(cls, assign["cls_target"])
  cls_loss = jnp.sum(jnp.where(fg[..., None], cls_bce, 0.0)) / denom
  iou_loss = iou_weight * iou_loss
  out = {"loss": iou_loss + conf_loss + cls_loss, "iou_loss": iou_loss,
         "conf_loss": conf_loss, "cls_loss": cls_loss, "num_fg": num_fg}
  if l1_weight:
    # The IoU term's gradient flattens as the IoU nears 1, and a pixel of
    # error at a 10-pixel box is most of the gap between IoU 0.5 and 0.75;
    # the L1 term keeps pulling on the raw outputs there.
    s = strides[:, None]
    t_xy = target[..., 0:2] / s - grids
    t_wh = jnp.log(jnp.maximum(target[..., 2:4], 1e-8) / s)
    l1 = jnp.abs(raw[..., 0:4] - jnp.concatenate([t_xy, t_wh], -1))
    l1_loss = l1_weight * jnp.sum(jnp.where(fg[..., None], l1, 0.0)) / denom
    out["l1_loss"] = l1_loss
    out["loss"] = out["loss"] + l1_loss
  return out
