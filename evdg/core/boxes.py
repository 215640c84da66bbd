"""Boxes: their three formats, IoU, and the paper's size filter.

Every box in evdg is four float pixel coordinates in the continuous image
plane (pixel (i, j) covers [j, j + 1) x [i, i + 1)), in one of three
layouts along the last axis:

  xywh    top-left corner, width, height: datasets, COCO, augmentation;
  cxcywh  centre, width, height: the YOLOX head and its loss;
  xyxy    top-left and bottom-right corners: NMS and detection rows.

The conversions take NumPy or JAX arrays and return the same kind.

IoU comes in the two flavours the reference implementations use, which
differ on degenerate boxes and in float rounding, so each keeps its own
formula (the numbers of the losses and of NMS depend on them):

  `iou_cxcywh` / `pairwise_iou_cxcywh`: YOLOX's rule (`bboxes_iou` and
      `IOUloss`): the intersection counts only when the boxes overlap
      strictly; no guard against a zero union beyond an optional epsilon.
  `pairwise_iou_xyxy`: torchvision's `box_iou` as used by `batched_nms`:
      clipped intersection, IoU 0 where the union is 0.

The size filter. The paper (after Prophesee's Gen4 / RVT evaluation) drops
boxes with a side below 20 px or a diagonal below 60 px at 720 x 1280. At
another resolution the limits scale with the image height, `s = H / 720`;
for the 16:9 presets (90x160, 180x320, 720x1280) this equals scaling by
`sqrt(H W / (720 * 1280))`. The same rule labels the generated dataset,
CARLA recordings, and the `paper` evaluation protocol.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

# The paper's limits, defined at its 720 x 1280 resolution.
PAPER_HEIGHT = 720
PAPER_MIN_SIDE_PX = 20.0
PAPER_MIN_DIAG_PX = 60.0


def _xp(boxes):
  return jnp if isinstance(boxes, jax.Array) else np


# ---------------------------------------------------------------------------
# Conversions.


def xywh_to_cxcywh(boxes):
  """Top-left (x, y, w, h) -> centre (cx, cy, w, h), float [..., 4]."""
  xp = _xp(boxes)
  boxes = xp.asarray(boxes)
  return xp.concatenate([boxes[..., :2] + boxes[..., 2:4] / 2,
                         boxes[..., 2:4]], axis=-1)


def cxcywh_to_xyxy(boxes):
  """Centre (cx, cy, w, h) -> corners (x1, y1, x2, y2), float [..., 4]."""
  xp = _xp(boxes)
  boxes = xp.asarray(boxes)
  half = boxes[..., 2:4] / 2
  return xp.concatenate([boxes[..., 0:2] - half, boxes[..., 0:2] + half],
                        axis=-1)


def xyxy_to_xywh(boxes):
  """Corners (x1, y1, x2, y2) -> top-left (x, y, w, h), float [..., 4]."""
  xp = _xp(boxes)
  boxes = xp.asarray(boxes)
  return xp.concatenate([boxes[..., 0:2], boxes[..., 2:4] - boxes[..., 0:2]],
                        axis=-1)


# ---------------------------------------------------------------------------
# IoU (inside jit).


def iou_cxcywh(a: jax.Array, b: jax.Array, eps: float = 0.0) -> jax.Array:
  """YOLOX's IoU of matching boxes, broadcast: [..., 4] x [..., 4] -> [...].

  Args:
    a, b: float (cx, cy, w, h) boxes; leading axes broadcast.
    eps: added to the union (YOLOX's loss uses 1e-16; its assignment
      none, and its callers keep the areas positive).
  """
  tl = jnp.maximum(a[..., :2] - a[..., 2:] / 2, b[..., :2] - b[..., 2:] / 2)
  br = jnp.minimum(a[..., :2] + a[..., 2:] / 2, b[..., :2] + b[..., 2:] / 2)
  inside = jnp.all(tl < br, axis=-1)
  inter = jnp.where(inside, jnp.prod(br - tl, axis=-1), 0.0)
  union = a[..., 2] * a[..., 3] + b[..., 2] * b[..., 3] - inter
  if eps:
    union = union + eps
  return inter / union


def pairwise_iou_cxcywh(a: jax.Array, b: jax.Array) -> jax.Array:
  """YOLOX's IoU of every pair: float [G, 4] x [A, 4] cxcywh -> [G, A]."""
  return iou_cxcywh(a[:, None, :], b[None, :, :])


def pairwise_iou_xyxy(a: jax.Array, b: jax.Array) -> jax.Array:
  """torchvision's IoU of every pair: float [K, 4] x [L, 4] xyxy -> [K, L].

  Degenerate pairs (zero union) give IoU 0.
  """
  lt = jnp.maximum(a[:, None, :2], b[None, :, :2])
  rb = jnp.minimum(a[:, None, 2:], b[None, :, 2:])
  wh = jnp.clip(rb - lt, 0.0)
  inter = wh[..., 0] * wh[..., 1]
  area_a = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])
  area_b = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
  union = area_a[:, None] + area_b[None, :] - inter
  return jnp.where(union > 0, inter / jnp.where(union > 0, union, 1.0), 0.0)


# ---------------------------------------------------------------------------
# The size filter (host side, NumPy).


def size_mask(boxes_xywh, min_side: float = 0.0,
              min_diag: float = 0.0) -> np.ndarray:
  """Keep mask: both sides >= min_side and the diagonal >= min_diag.

  Args:
    boxes_xywh: float [M, 4] (x, y, w, h) pixels (anything reshapeable).
    min_side, min_diag: limits in pixels (inclusive).

  Returns:
    bool [M].
  """
  b = np.asarray(boxes_xywh, np.float64).reshape(-1, 4)
  w, h = b[:, 2], b[:, 3]
  return (w >= min_side) & (h >= min_side) & (w * w + h * h >= min_diag ** 2)


def paper_limits(height: int) -> tuple[float, float]:
  """(min_side, min_diag) in pixels of the paper's filter at `height` rows."""
  s = height / PAPER_HEIGHT
  return PAPER_MIN_SIDE_PX * s, PAPER_MIN_DIAG_PX * s


def paper_mask(boxes_xywh, height: int) -> np.ndarray:
  """The paper's size filter at an image of `height` rows: bool [M]."""
  return size_mask(boxes_xywh, *paper_limits(height))
