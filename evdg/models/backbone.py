"""The recurrent MaxViT backbone of RVT and SSMS (S5-ViT).

Four stages at strides 4, 8, 16, 32 with dims E * (1, 2, 4, 8). A stage is
  overlapping strided conv (no bias) + LayerNorm  ->  window-attention block
  ->  grid-attention block  ->  temporal layer (LSTM for RVT, S5 for SSMS),
and its output (the temporal layer's output) feeds both the next stage and the
neck. See docs/models.md, "The RVT backbone" and "SSMS".

Every stage processes a whole chunk of L time steps: input [L, B, H, W, C]
(NHWC). Downsampling and attention run on the flattened L*B batch (they have
no time dependence); the temporal layer then runs over L at every pixel.

Resolution: the input is zero-padded bottom/right to a multiple of
32 * partition_split, and the partition size is padded_size /
(32 * partition_split), so stage 4 is split into partition_split^2 windows
and the weights (no positional bias) serve every resolution.
"""

import math
from typing import Any, Sequence, Tuple

import jax
import jax.numpy as jnp
from flax import linen as nn

from evdg.models import attention
from evdg.models import init as init_lib
from evdg.models import lstm as lstm_lib

STRIDES = (4, 8, 16, 32)
TEMPORAL_KINDS = ("lstm", "s5")


def padded_hw(height: int, width: int,
              partition_split: int = 1) -> Tuple[int, int]:
  """Input size after padding bottom/right to a multiple of 32 * split.

  Args:
    height, width: input size in pixels (> 0).
    partition_split: number of stage-4 partitions per axis (>= 1).
  Returns:
    (H_pad, W_pad) in pixels.
  """
  if height <= 0 or width <= 0:
    raise ValueError(f"input size must be positive, got {height}x{width}")
  if partition_split < 1:
    raise ValueError(f"partition_split must be >= 1, got {partition_split}")
  m = 32 * partition_split
  return (math.ceil(height / m) * m, math.ceil(width / m) * m)


def partition_size(height: int, width: int,
                   partition_split: int = 1) -> Tuple[int, int]:
  """Window/grid partition size (tokens) for an input of height x width.

  Args:
    height, width: input size in pixels (padded or not).
    partition_split: number of stage-4 partitions per axis.
  Returns:
    (ph, pw) = padded size / (32 * partition_split), shared by all stages.
  """
  hp, wp = padded_hw(height, width, partition_split)
  m = 32 * partition_split
  return (hp // m, wp // m)


def stage_hw(height: int, width: int,
             partition_split: int = 1) -> Tuple[Tuple[int, int], ...]:
  """Feature-map sizes of the 4 stages (strides 4, 8, 16, 32), padded input."""
  hp, wp = padded_hw(height, width, partition_split)
  return tuple((hp // s, wp // s) for s in STRIDES)


class ConvDownsample(nn.Module):
  """Overlapping strided conv (kernel 2(s-1)+1, pad k//2, no bias) + LN.

  Attributes:
    dim: output channels.
    stride: 4 for stage 1 (7x7), 2 later (3x3).
  """
  dim: int
  stride: int

  @nn.compact
  def __call__(self, x: jax.Array) -> jax.Array:
    """Args: x float32 [N, H, W, C_in]. Returns: [N, H/s, W/s, dim]."""
    k = 2 * (self.stride - 1) + 1
    p = k // 2
    x = nn.Conv(self.dim, (k, k), strides=(self.stride, self.stride),
                padding=((p, p), (p, p)), use_bias=False,
                kernel_init=init_lib.torch_kernel_init, name="conv")(x)
    return nn.LayerNorm(epsilon=attention.LN_EPS, name="norm")(x)


def make_temporal(kind: str, dim: int, *, lstm_scan: bool = False,
                  s5_kwargs: Any = None, name: str = None) -> nn.Module:
  """Builds a stage's temporal layer (the shared interface of lstm.py).

  Args:
    kind: "lstm" (RVT) or "s5" (SSMS; S5Block with P = H = dim).
    dim: stage channels.
    lstm_scan: LSTM time loop as lax.scan instead of a Python loop.
    s5_kwargs: extra keyword arguments of S5Block (scan, carry_bug,
      bandlimit, discretization, step_scale).
    name: module name.
  Returns:
    An unbound linen module `layer(x, state, reset) -> (y, new_state)`.
  """
  if kind == "lstm":
    return lstm_lib.ConvLSTM1x1(dim, use_scan=lstm_scan, name=name)
  if kind == "s5":
    from evdg.models import s5  # pylint: disable=g-import-not-at-top
    return s5.S5Block(dim=dim, state_dim=dim, name=name,
                      **dict(s5_kwargs or {}))
  raise ValueError(f"temporal must be one of {TEMPORAL_KINDS}, got {kind!r}")


def temporal_initial_state(kind: str, batch: int, height: int, width: int,
                           dim: int) -> Any:
  """Zero state of one temporal layer on an h x w map (leaves [B, h, w, .])."""
  if kind == "lstm":
    return lstm_lib.lstm_initial_state(batch, height, width, dim)
  if kind == "s5":
    from evdg.models import s5  # pylint: disable=g-import-not-at-top
    return s5.s5_initial_state(batch, height, width, dim)
  raise ValueError(f"temporal must be one of {TEMPORAL_KINDS}, got {kind!r}")


def initial_state(temporal: str, stage_dims: Sequence[int], batch: int,
                  height: int, width: int,
                  partition_split: int = 1) -> Tuple[Any, ...]:
  """Zero backbone state for a batch at an input size (no params needed).

  Args:
    temporal: "lstm" or "s5".
    stage_dims: channels of the 4 stages.
    batch: B.
    height, width: input size in pixels before padding.
    partition_split: as in RecurrentBackbone (sets the padded size).
  Returns:
    A tuple (one per stage) of temporal states, leaves [B, h_s, w_s, ...].
  """
  return tuple(
      temporal_initial_state(temporal, batch, h, w, d)
      for (h, w), d in zip(stage_hw(height, width, partition_split),
                           stage_dims))


class RecurrentStage(nn.Module):
  """Downsample -> window block -> grid block -> temporal layer.

  Attributes:
    dim: stage channels.
    stride: downsampling factor of this stage (4 or 2).
    dim_head: attention channels per head.
    partition_size: (ph, pw) for both partition blocks.
    temporal: "lstm" or "s5".
    lstm_scan: see make_temporal.
    s5_kwargs: see make_temporal.
    layer_scale_init: initial LayerScale gamma of the attention blocks.
  """
  dim: int
  stride: int
  dim_head: int
  partition_size: Tuple[int, int]
  temporal: str = "lstm"
  lstm_scan: bool = False
  s5_kwargs: Any = None
  layer_scale_init: float = attention.LAYER_SCALE_INIT

  @nn.compact
  def __call__(self, x: jax.Array, state: Any,
               reset: jax.Array) -> Tuple[jax.Array, Any]:
    """Runs the stage over a chunk.

    Args:
      x: float32 (or the compute dtype of evdg.training.precision) [L, B, H, W,
        C_in].
      state: this stage's temporal state (leaves [B, H/s, W/s, ...]).
      reset: bool [L, B].
    Returns:
      (y [L, B, H/s, W/s, dim] in x's dtype, new_state).
    """
    l, b = x.shape[:2]
    y = x.reshape((l * b,) + x.shape[2:])
    y = ConvDownsample(self.dim, self.stride, name="downsample")(y)
    # The downsample ends in a LayerNorm, so the window block skips its own.
    y = attention.PartitionAttentionBlock(
        "window", self.partition_size, self.dim_head, skip_first_norm=True,
        layer_scale_init=self.layer_scale_init, name="window_block")(y)
    y = attention.PartitionAttentionBlock(
        "grid", self.partition_size, self.dim_head,
        layer_scale_init=self.layer_scale_init, name="grid_block")(y)
    y = y.reshape((l, b) + y.shape[1:])
    layer = make_temporal(self.temporal, self.dim, lstm_scan=self.lstm_scan,
                          s5_kwargs=self.s5_kwargs, name="temporal")
    out, new_state = layer(y, state, reset)
    # Under mixed precision (evdg.training.precision) the temporal layer
    # computes in float32 (its state is float32); the next stage goes on in y's
    # dtype.
    return out.astype(y.dtype), new_state


class RecurrentBackbone(nn.Module):
  """RVT / SSMS backbone over a chunk of L steps.

  Attributes:
    embed_dim: E; stage dims are E * dim_multipliers.
    dim_head: attention channels per head (heads = dim / dim_head).
    partition_split: stage-4 partitions per axis (1 for Gen1, 2 for 1 Mpx).
    in_channels: input channels (2 * n_bins = 20).
    temporal: "lstm" (RVT) or "s5" (SSMS).
    lstm_scan: LSTM time loop as lax.scan (default: Python loop).
    s5_kwargs: keyword arguments of S5Block (None = its defaults).
    dim_multipliers: stage width factors.
    layer_scale_init: initial LayerScale gamma of every attention block
      (RVT 1e-5: the blocks start as near-identities).
  """
  embed_dim: int
  dim_head: int
  partition_split: int = 1
  in_channels: int = 20
  temporal: str = "lstm"
  lstm_scan: bool = False
  s5_kwargs: Any = None
  dim_multipliers: Sequence[int] = (1, 2, 4, 8)
  layer_scale_init: float = attention.LAYER_SCALE_INIT

  @property
  def stage_dims(self) -> Tuple[int, ...]:
    return tuple(self.embed_dim * m for m in self.dim_multipliers)

  def initial_state(self, batch: int, height: int,
                    width: int) -> Tuple[Any, ...]:
    """Zero recurrent state for a batch at an input size (no params needed).

    Args:
      batch: B.
      height, width: input size in pixels before padding.
    Returns:
      A 4-tuple (one per stage) of temporal states, leaves [B, h_s, w_s, ...].
    """
    return initial_state(self.temporal, self.stage_dims, batch, height,
                         width, self.partition_split)

  @nn.compact
  def __call__(self, x: jax.Array, state: Sequence[Any],
               reset: jax.Array) -> Tuple[Tuple[jax.Array, ...],
                                          Tuple[Any, ...]]:
    """Runs all stages over a chunk.

    Args:
      x: float32 [L, B, H, W, in_channels] (any H, W; padded here).
      state: 4-tuple of stage states from `initial_state` or a previous call.
      reset: bool [L, B]; True zeroes sequence b's state before step t.
    Returns:
      (features, new_state): features a 4-tuple of float32
      [L, B, H_pad/s, W_pad/s, dim_s] for s = 4, 8, 16, 32.
    """
    if x.ndim != 5 or x.shape[-1] != self.in_channels:
      raise ValueError(f"backbone input must be [L, B, H, W, "
                       f"{self.in_channels}], got {x.shape}")
    if reset.shape != x.shape[:2]:
      raise ValueError(f"reset must be [L, B] = {x.shape[:2]}, got "
                       f"{reset.shape}")
    if len(state) != len(self.stage_dims):
      raise ValueError(f"state must have {len(self.stage_dims)} stages, got "
                       f"{len(state)}")
    h, w = x.shape[2:4]
    hp, wp = padded_hw(h, w, self.partition_split)
    if (hp, wp) != (h, w):
      x = jnp.pad(x, ((0, 0), (0, 0), (0, hp - h), (0, wp - w), (0, 0)))
    psize = partition_size(hp, wp, self.partition_split)
    feats, new_state = [], []
    for i, dim in enumerate(self.stage_dims):
      x, s = RecurrentStage(
          dim, STRIDES[0] if i == 0 else 2, self.dim_head, psize,
          temporal=self.temporal, lstm_scan=self.lstm_scan,
          s5_kwargs=self.s5_kwargs, layer_scale_init=self.layer_scale_init,
          name=f"stage{i + 1}")(x, state[i], reset)
      feats.append(x)
      new_state.append(s)
    return tuple(feats), tuple(new_state)
