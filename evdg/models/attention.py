"""MaxViT window/grid partition attention as used by RVT (channel-last).

RVT (Gehrig & Scaramuzza, CVPR 2023) follows each strided-conv downsample with
a pair of partition-attention blocks: a *window* block (attention inside
non-overlapping ph x pw tiles) and a *grid* block (a dilated ph x pw grid whose
group takes one token from every tile). Neither has a positional bias or
embedding (the overlapping conv is the positional prior), so weights do not
depend on the partition size and one model runs at any resolution.

All tensors are NHWC float32. The block is pre-norm:
  x <- x + LS1(Attn(LN1(x)));  x <- x + LS2(MLP(LN2(x)))
with LayerNorm eps 1e-5, LayerScale gamma init 1e-5, exact (erf) GELU and an
MLP ratio of 4. See docs/models.md, "The RVT backbone".

Speed (stage 1's small attention is memory-bound on the CPU): the block
partitions its input once, runs LayerNorm, attention and the MLP on the
partitioned [G, T, C] layout (all but attention are per-token, so the
layout does not change their result) and un-partitions once, so each block
moves its activations through exactly two transposes.
"""

from typing import Tuple

import jax
import jax.numpy as jnp
from flax import linen as nn

from evdg.models import init as init_lib

LN_EPS = 1e-5
LAYER_SCALE_INIT = 1e-5


def _check_divisible(h: int, w: int, ph: int, pw: int, what: str):
  if ph <= 0 or pw <= 0:
    raise ValueError(f"{what}: partition size must be positive, got "
                     f"({ph}, {pw})")
  if h % ph or w % pw:
    raise ValueError(
        f"{what}: feature map {h}x{w} is not divisible by the partition size "
        f"({ph}, {pw}); pad the input to a multiple of 32 * partition_split")


def window_partition(x: jax.Array, size: Tuple[int, int]) -> jax.Array:
  """Splits a feature map into non-overlapping windows.

  Args:
    x: [N, H, W, C] array; H % size[0] == W % size[1] == 0.
    size: (ph, pw) window size in tokens.
  Returns:
    [N * (H/ph) * (W/pw), ph * pw, C]; group g = (n, tile row, tile column) in
    row-major order, tokens in row-major order inside the window.
  """
  n, h, w, c = x.shape
  ph, pw = size
  _check_divisible(h, w, ph, pw, "window_partition")
  x = x.reshape(n, h // ph, ph, w // pw, pw, c)
  x = x.transpose(0, 1, 3, 2, 4, 5)
  return x.reshape(n * (h // ph) * (w // pw), ph * pw, c)


def window_unpartition(x: jax.Array, size: Tuple[int, int],
                       hw: Tuple[int, int]) -> jax.Array:
  """Inverse of `window_partition`.

  Args:
    x: [N * (H/ph) * (W/pw), ph * pw, C].
    size: (ph, pw) window size.
    hw: (H, W) of the feature map.
  Returns:
    [N, H, W, C].
  """
  (ph, pw), (h, w) = size, hw
  _check_divisible(h, w, ph, pw, "window_unpartition")
  c = x.shape[-1]
  x = x.reshape(-1, h // ph, w // pw, ph, pw, c)
  x = x.transpose(0, 1, 3, 2, 4, 5)
  return x.reshape(-1, h, w, c)


def grid_partition(x: jax.Array, size: Tuple[int, int]) -> jax.Array:
  """Splits a feature map into a dilated grid (MaxViT "grid attention").

  Group (r, s) holds the tokens (i, j) with i % (H/gh) == r and
  j % (W/gw) == s: one token from every (H/gh) x (W/gw) tile.

  Args:
    x: [N, H, W, C] array; H % size[0] == W % size[1] == 0.
    size: (gh, gw) grid size = tokens per group along each axis.
  Returns:
    [N * (H/gh) * (W/gw), gh * gw, C].
  """
  n, h, w, c = x.shape
  gh, gw = size
  _check_divisible(h, w, gh, gw, "grid_partition")
  x = x.reshape(n, gh, h // gh, gw, w // gw, c)
  x = x.transpose(0, 2, 4, 1, 3, 5)
  return x.reshape(n * (h // gh) * (w // gw), gh * gw, c)


def grid_unpartition(x: jax.Array, size: Tuple[int, int],
                     hw: Tuple[int, int]) -> jax.Array:
  """Inverse of `grid_partition`.

  Args:
    x: [N * (H/gh) * (W/gw), gh * gw, C].
    size: (gh, gw) grid size.
    hw: (H, W) of the feature map.
  Returns:
    [N, H, W, C].
  """
  (gh, gw), (h, w) = size, hw
  _check_divisible(h, w, gh, gw, "grid_unpartition")
  c = x.shape[-1]
  x = x.reshape(-1, h // gh, w // gw, gh, gw, c)
  x = x.transpose(0, 3, 1, 4, 2, 5)
  return x.reshape(-1, h, w, c)


def exact_gelu(x: jax.Array) -> jax.Array:
  """GELU with the erf form (PyTorch's default; Flax's nn.gelu is tanh)."""
  return jax.nn.gelu(x, approximate=False)


class TorchDense(nn.Module):
  """nn.Dense with PyTorch's default U(+-1/sqrt(fan_in)) init."""
  features: int
  use_bias: bool = True

  @nn.compact
  def __call__(self, x: jax.Array) -> jax.Array:
    """Args: x [..., C_in]. Returns: [..., features]."""
    fan_in = x.shape[-1]
    kernel = self.param("kernel", init_lib.torch_kernel_init,
                        (fan_in, self.features), jnp.float32)
    y = jnp.dot(x, kernel)
    if self.use_bias:
      y = y + self.param("bias", init_lib.torch_bias_init(fan_in),
                         (self.features,), jnp.float32)
    return y


class LayerScale(nn.Module):
  """Per-channel learnable scale gamma (init `init_value`, RVT 1e-5)."""
  init_value: float = LAYER_SCALE_INIT

  @nn.compact
  def __call__(self, x: jax.Array) -> jax.Array:
    gamma = self.param("gamma", nn.initializers.constant(self.init_value),
                       (x.shape[-1],), jnp.float32)
    return x * gamma


class MultiHeadSelfAttention(nn.Module):
  """Self-attention inside each group, no positional bias.

  The qkv Linear's 3C outputs are laid out as (heads, 3, dim_head), RVT's
  head-interleaved order, so PyTorch weights port by a plain copy.

  Attributes:
    dim_head: channels per head; heads = C / dim_head.
  """
  dim_head: int

  @nn.compact
  def __call__(self, x: jax.Array) -> jax.Array:
    """Args: x [G, T, C]. Returns: [G, T, C]."""
    g, t, c = x.shape
    if c % self.dim_head:
      raise ValueError(f"channels {c} not divisible by dim_head "
                       f"{self.dim_head}")
    heads = c // self.dim_head
    qkv = TorchDense(3 * c, name="qkv")(x)
    qkv = qkv.reshape(g, t, heads, 3, self.dim_head)
    q, k, v = qkv[..., 0, :], qkv[..., 1, :], qkv[..., 2, :]
    q = q * (self.dim_head ** -0.5)
    logits = jnp.einsum("gthd,gshd->ghts", q, k)
    attn = jax.nn.softmax(logits, axis=-1)
    out = jnp.einsum("ghts,gshd->gthd", attn, v).reshape(g, t, c)
    return TorchDense(c, name="proj")(out)


class Mlp(nn.Module):
  """Linear(C -> ratio*C) -> exact GELU -> Linear(ratio*C -> C), with bias."""
  ratio: int = 4

  @nn.compact
  def __call__(self, x: jax.Array) -> jax.Array:
    c = x.shape[-1]
    x = TorchDense(self.ratio * c, name="fc1")(x)
    x = exact_gelu(x)
    return TorchDense(c, name="fc2")(x)


class PartitionAttentionBlock(nn.Module):
  """One MaxViT block (window or grid) on an NHWC feature map.

  Attributes:
    partition: "window" or "grid".
    partition_size: (ph, pw) tokens per group along H and W.
    dim_head: channels per attention head.
    skip_first_norm: drop LN1 (the first block of a stage follows the
      downsample's LayerNorm, so RVT omits it there).
    mlp_ratio: hidden width factor of the MLP.
    layer_scale_init: initial LayerScale gamma of both branches (RVT 1e-5).
  """
  partition: str
  partition_size: Tuple[int, int]
  dim_head: int
  skip_first_norm: bool = False
  mlp_ratio: int = 4
  layer_scale_init: float = LAYER_SCALE_INIT

  @nn.compact
  def __call__(self, x: jax.Array) -> jax.Array:
    """Args: x float32 [N, H, W, C]. Returns: [N, H, W, C]."""
    if self.partition == "window":
      part, unpart = window_partition, window_unpartition
    elif self.partition == "grid":
      part, unpart = grid_partition, grid_unpartition
    else:
      raise ValueError(f"partition must be 'window' or 'grid', got "
                       f"{self.partition!r}")
    hw = x.shape[1:3]
    size = tuple(self.partition_size)
    x = part(x, size)
    y = x if self.skip_first_norm else nn.LayerNorm(
        epsilon=LN_EPS, name="norm1")(x)
    y = MultiHeadSelfAttention(self.dim_head, name="attn")(y)
    x = x + LayerScale(self.layer_scale_init, name="ls1")(y)
    y = nn.LayerNorm(epsilon=LN_EPS, name="norm2")(x)
    y = Mlp(self.mlp_ratio, name="mlp")(y)
    x = x + LayerScale(self.layer_scale_init, name="ls2")(y)
    return unpart(x, size, hw)
