"""The YOLOX decoupled head, anchor grids and box decoding.

See docs/models.md, "Neck and head".

Raw head outputs are [N, A, 5 + C] in the channel order of YOLOX,
[t_x, t_y, t_w, t_h, obj_logit, cls_logit_0..C-1], with the A anchors ordered
level by level (strides 8, 16, 32) and row-major (y, then x) within a level.
The loss (`evdg.training.losses`) takes them undecoded; inference decodes them
with `decode_outputs` and post-processes with `evdg.models.postprocess`.
"""

import math
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import linen as nn

from evdg.models.init import torch_bias_init, torch_kernel_init
from evdg.models import pafpn
from evdg.models.pafpn import BaseConv

# YOLOX initialises the obj/cls biases to a prior probability of 0.01 so the
# initial objectness loss over ~20k background anchors stays small.
PRIOR_PROB = 0.01
PRIOR_BIAS = -math.log((1.0 - PRIOR_PROB) / PRIOR_PROB)


def _pred_conv(features: int, bias_init, name: str) -> nn.Module:
  # 1x1 prediction conv with bias; PyTorch-default weights.
  return pafpn.conv(features, 1, use_bias=True,
                    kernel_init=torch_kernel_init, bias_init=bias_init,
                    name=name)


class YOLOXHead(nn.Module):
  """Decoupled anchor-free head, one prediction per feature cell.

  Attributes:
    num_classes: number of object classes C.
    width: width multiplier; hidden channels = int(256 * width). The RVT
      configs use width = C4 / 1024 (hidden 128 / 96 / 64 for B / S / T).
    in_channels: channels of the input levels (P3, P4, P5), checked.
    strides: the levels' strides in input pixels (only their number is used
      here; decoding takes the strides from `make_grids`).
  """
  num_classes: int
  width: float
  in_channels: Sequence[int] = (256, 512, 1024)
  strides: Sequence[int] = (8, 16, 32)

  @nn.compact
  def __call__(self, feats: Sequence[jax.Array],
               train: bool = False) -> jax.Array:
    """Runs the head on every level.

    Args:
      feats: per level float32 [N, H_l, W_l, in_channels[l]].
      train: BatchNorm mode (see `evdg.models.pafpn`).
    Returns:
      float32 [N, A, 5 + num_classes], A = sum_l H_l * W_l, raw (logits and
      undecoded box offsets) in the order [reg(4), obj(1), cls(C)].
    Raises:
      ValueError: if the features do not match in_channels / strides.
    """
    if self.num_classes < 1:
      raise ValueError(f"num_classes must be >= 1, got {self.num_classes}")
    if not (len(feats) == len(self.in_channels) == len(self.strides)):
      raise ValueError(
          f"YOLOXHead: {len(feats)} features, {len(self.in_channels)} "
          f"in_channels and {len(self.strides)} strides must agree")
    hidden = int(256 * self.width)
    prior = nn.initializers.constant(PRIOR_BIAS)
    outs = []
    for l, (x, c) in enumerate(zip(feats, self.in_channels)):
      if x.ndim != 4 or x.shape[-1] != c:
        raise ValueError(f"YOLOXHead: level {l} feature of shape {x.shape} "
                         f"does not have {c} channels (NHWC)")
      x = BaseConv(hidden, 1, name=f"stems_{l}")(x, train)
      cls_feat = x
      reg_feat = x
      for k in range(2):
        cls_feat = BaseConv(hidden, 3, name=f"cls_convs_{l}_{k}")(
            cls_feat, train)
        reg_feat = BaseConv(hidden, 3, name=f"reg_convs_{l}_{k}")(
            reg_feat, train)
      cls_out = _pred_conv(self.num_classes, prior,
                           f"cls_preds_{l}")(cls_feat)
      reg_out = _pred_conv(4, torch_bias_init(hidden),
                           f"reg_preds_{l}")(reg_feat)
      obj_out = _pred_conv(1, prior, f"obj_preds_{l}")(reg_feat)
      out = jnp.concatenate([reg_out, obj_out, cls_out], axis=-1)
      n, h, w, d = out.shape
      outs.append(out.reshape(n, h * w, d))
    return jnp.concatenate(outs, axis=1)


def feature_hw_for_input(height: int, width: int,
                         strides: Sequence[int] = (8, 16, 32)
                         ) -> tuple[tuple[int, int], ...]:
  """Feature-map sizes of the backbone levels for an input size.

  The backbone's stride convs use padding k//2, so each level has
  ceil(size / stride) cells.

  Args:
    height, width: model input size in pixels (after padding).
    strides: level strides.
  Returns:
    ((H_l, W_l), ...) per level.
  """
  return tuple((-(-height // s), -(-width // s)) for s in strides)


def make_grids(feature_hw: Sequence[Sequence[int]],
               strides: Sequence[int] = (8, 16, 32)
               ) -> tuple[np.ndarray, np.ndarray]:
  """Per-anchor cell indices and strides, in the head's anchor order.

  Args:
    feature_hw: ((H_l, W_l), ...) per level.
    strides: the levels' strides in pixels.
  Returns:
    grids: float32 [A, 2], the cell index (j, i) = (column, row) of each
      anchor.
    anchor_strides: float32 [A], the stride of each anchor's level.
  Raises:
    ValueError: if the number of levels and strides differ or a size is < 1.
  """
  if len(feature_hw) != len(strides):
    raise ValueError(f"{len(feature_hw)} feature sizes for "
                     f"{len(strides)} strides")
  grids, anchor_strides = [], []
  for (h, w), s in zip(feature_hw, strides):
    if h < 1 or w < 1:
      raise ValueError(f"feature size ({h}, {w}) must be positive")
    ii, jj = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    grids.append(np.stack([jj.ravel(), ii.ravel()], axis=-1))
    anchor_strides.append(np.full(h * w, s))
  return (np.concatenate(grids).astype(np.float32),
          np.concatenate(anchor_strides).astype(np.float32))


def decode_boxes(raw: jax.Array, grids: jax.Array,
                 strides: jax.Array) -> jax.Array:
  """Box part of the decoding, (cx, cy, w, h) in input pixels.

  (cx, cy) = (t_xy + (j, i)) * stride (cell corner, no +0.5, as YOLOX) and
  (w, h) = exp(t_wh) * stride.

  Args:
    raw: float32 [..., A, 5 + C] raw head outputs (only [..., :4] is read).
    grids: float32 [A, 2] from `make_grids`.
    strides: float32 [A] from `make_grids`.
  Returns:
    float32 [..., A, 4].
  """
  s = strides[:, None]
  xy = (raw[..., 0:2] + grids) * s
  wh = jnp.exp(raw[..., 2:4]) * s
  return jnp.concatenate([xy, wh], axis=-1)


def decode_outputs(raw: jax.Array, grids: jax.Array,
                   strides: jax.Array) -> jax.Array:
  """Decodes raw head outputs for inference.

  Args:
    raw: float32 [N, A, 5 + C] from `YOLOXHead`.
    grids: float32 [A, 2] from `make_grids`.
    strides: float32 [A] from `make_grids`.
  Returns:
    float32 [N, A, 5 + C]: [cx, cy, w, h] in input pixels, then sigmoid(obj)
    and sigmoid(cls_c).
  Raises:
    ValueError: if the anchor counts disagree.
  """
  if raw.shape[-2] != grids.shape[0] or grids.shape[0] != strides.shape[0]:
    raise ValueError(f"anchor counts differ: raw {raw.shape}, grids "
                     f"{grids.shape}, strides {strides.shape}")
  return jnp.concatenate(
      [decode_boxes(raw, grids, strides), jax.nn.sigmoid(raw[..., 4:])],
      axis=-1)
