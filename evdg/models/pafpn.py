"""YOLOX PAFPN neck (RVT's `yolo_pafpn.py`), NHWC, Flax linen.

The neck fuses the backbone features at strides 8/16/32 top-down, then
bottom-up (docs/models.md, "Neck and head"). Module names follow the
PyTorch attribute names (`lateral_conv0`, `C3_p4`, ...) so a weight port is
a rename per leaf.

All modules take `train: bool` in `__call__`: BatchNorm normalises with the
batch statistics and updates `batch_stats` when True (pass
`mutable=['batch_stats']` to `apply`), and uses the running averages when
False. Under `jax.jit` with a batch-sharded input, the batch mean is already
global (SPMD), so no `axis_name` is needed.
"""

from typing import Callable, Sequence

import jax
import jax.numpy as jnp
from flax import linen as nn

from evdg.models.init import torch_kernel_init

# PyTorch BatchNorm2d momentum 0.1 means new = 0.9 old + 0.1 batch, which is
# Flax's momentum 0.9.
BN_MOMENTUM = 0.9
BN_EPS = 1e-5

# Whether 1x1 convolutions run as matrix products (`conv`); False only to
# measure or test against `nn.Conv` (the parameters are the same either way).
POINTWISE_AS_DOT = True


class PointwiseConv(nn.Module):
  """A 1x1, stride-1 `nn.Conv` computed as a matrix product over channels.

  The parameters are nn.Conv's (`kernel` [1, 1, C_in, features], then
  `bias` [features]: same names, order and initialisers, hence the same
  initial values) and so is the result, up to float32 rounding. Why: the
  weight gradient of a convolution is itself a convolution, which XLA:CPU
  runs on transposed activations ([C_in, H, W, N] with an H x W window),
  slowly; a matrix product over the N * H * W rows is much cheaper (measured:
  benchmarks/RESULTS.md, 2026-12-17, "the default training step").

  Attributes:
    features: output channels.
    use_bias: add a bias.
    kernel_init, bias_init: as nn.Conv's.
  """
  features: int
  use_bias: bool = False
  kernel_init: Callable = nn.initializers.lecun_normal()
  bias_init: Callable = nn.initializers.zeros_init()

  @nn.compact
  def __call__(self, x: jax.Array) -> jax.Array:
    """Args: x float32 [..., C_in]. Returns: [..., features]."""
    cin = x.shape[-1]
    kernel = self.param("kernel", self.kernel_init,
                        (1, 1, cin, self.features), jnp.float32)
    y = jnp.dot(x, kernel.reshape(cin, self.features))
    if self.use_bias:
      y = y + self.param("bias", self.bias_init, (self.features,),
                         jnp.float32)
    return y


def conv(features: int, kernel_size: int, stride: int = 1,
         use_bias: bool = False, kernel_init: Callable = torch_kernel_init,
         bias_init: Callable = nn.initializers.zeros_init(),
         name: str = "conv") -> nn.Module:
  """A square NHWC convolution with padding (k - 1) // 2, as nn.Conv.

  1x1 stride-1 convolutions are `PointwiseConv` (a matrix product, same
  parameters) unless `POINTWISE_AS_DOT` is False; every other one is
  nn.Conv.

  Args:
    features: output channels.
    kernel_size: k.
    stride: spatial stride.
    use_bias: add a bias.
    kernel_init, bias_init: the initialisers.
    name: the module name (the parameters' path).
  Returns:
    An unbound module `x [N, H, W, C_in] -> [N, H', W', features]`.
  """
  if kernel_size == 1 and stride == 1 and POINTWISE_AS_DOT:
    return PointwiseConv(features, use_bias=use_bias,
                         kernel_init=kernel_init, bias_init=bias_init,
                         name=name)
  p = (kernel_size - 1) // 2
  return nn.Conv(features, (kernel_size, kernel_size),
                 strides=(stride, stride), padding=((p, p), (p, p)),
                 use_bias=use_bias, kernel_init=kernel_init,
                 bias_init=bias_init, name=name)


class BaseConv(nn.Module):
  """Conv (no bias, 'same' padding (k-1)/2) -> BatchNorm -> SiLU.

  Attributes:
    features: output channels.
    kernel_size: square kernel size k.
    stride: spatial stride.
  """
  features: int
  kernel_size: int = 1
  stride: int = 1

  @nn.compact
  def __call__(self, x: jax.Array, train: bool = False) -> jax.Array:
    """Applies the block.

    Args:
      x: float32 [N, H, W, C_in].
      train: use batch statistics (and update them) when True.
    Returns:
      float32 [N, ceil(H/stride), ceil(W/stride), features].
    """
    x = conv(self.features, self.kernel_size, self.stride)(x)
    x = nn.BatchNorm(use_running_average=not train, momentum=BN_MOMENTUM,
                     epsilon=BN_EPS, name="bn")(x)
    return nn.silu(x)


class Bottleneck(nn.Module):
  """1x1 BaseConv then 3x3 BaseConv, with an optional residual.

  Attributes:
    features: output channels.
    shortcut: add the input when True and the channel counts agree.
    expansion: hidden channels = int(features * expansion).
  """
  features: int
  shortcut: bool = True
  expansion: float = 1.0

  @nn.compact
  def __call__(self, x: jax.Array, train: bool = False) -> jax.Array:
    """Args: x float32 [N, H, W, C]. Returns float32 [N, H, W, features]."""
    hidden = int(self.features * self.expansion)
    y = BaseConv(hidden, 1, name="conv1")(x, train)
    y = BaseConv(self.features, 3, name="conv2")(y, train)
    if self.shortcut and x.shape[-1] == self.features:
      y = y + x
    return y


class CSPLayer(nn.Module):
  """CSP block: two 1x1 branches, one through n bottlenecks, concat, 1x1.

  Attributes:
    features: output channels.
    num_blocks: bottlenecks n on the first branch.
    shortcut: residuals inside the bottlenecks (the PAFPN uses False).
    expansion: hidden channels = int(features * expansion).
  """
  features: int
  num_blocks: int = 1
  shortcut: bool = True
  expansion: float = 0.5

  @nn.compact
  def __call__(self, x: jax.Array, train: bool = False) -> jax.Array:
    """Args: x float32 [N, H, W, C]. Returns float32 [N, H, W, features]."""
    hidden = int(self.features * self.expansion)
    x1 = BaseConv(hidden, 1, name="conv1")(x, train)
    x2 = BaseConv(hidden, 1, name="conv2")(x, train)
    for k in range(self.num_blocks):
      x1 = Bottleneck(hidden, self.shortcut, 1.0, name=f"m_{k}")(x1, train)
    x = jnp.concatenate([x1, x2], axis=-1)
    return BaseConv(self.features, 1, name="conv3")(x, train)


def upsample2x(x: jax.Array) -> jax.Array:
  """Nearest-neighbour x2 upsampling, float [N, H, W, C] -> [N, 2H, 2W, C]."""
  return jnp.repeat(jnp.repeat(x, 2, axis=1), 2, axis=2)


def _check_same_hw(a: jax.Array, b: jax.Array, what: str) -> None:
  if a.shape[1:3] != b.shape[1:3]:
    raise ValueError(
        f"PAFPN: {what}: spatial shapes {a.shape[1:3]} and {b.shape[1:3]} "
        "differ; the stride-8/16/32 features must halve exactly (pad the "
        "input to a multiple of 32)")


class YOLOPAFPN(nn.Module):
  """The YOLOX path-aggregation FPN on three backbone stages.

  Attributes:
    in_channels: (C2, C3, C4), channels of the stride 8/16/32 inputs; also
      the output channels of P3/P4/P5 (no width multiplier).
    depth: depth multiplier; each CSP layer has round(3 * depth) bottlenecks
      (0.33 -> 1 for RVT-T/S, 0.67 -> 2 for RVT-B).
  """
  in_channels: Sequence[int] = (256, 512, 1024)
  depth: float = 1.0

  @nn.compact
  def __call__(self, feats: Sequence[jax.Array],
               train: bool = False) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Fuses the features.

    Args:
      feats: (x2, x1, x0), float32 NHWC at strides 8, 16, 32 with channels
        in_channels and spatial sizes (H, W), (H/2, W/2), (H/4, W/4).
      train: BatchNorm mode (see the module docstring).
    Returns:
      (P3, P4, P5): float32 [N, H, W, C2], [N, H/2, W/2, C3],
      [N, H/4, W/4, C4].
    Raises:
      ValueError: on a wrong number of features, channels or sizes.
    """
    if len(feats) != 3 or len(self.in_channels) != 3:
      raise ValueError(f"PAFPN expects 3 features and 3 in_channels, got "
                       f"{len(feats)} and {len(self.in_channels)}")
    for f, c in zip(feats, self.in_channels):
      if f.ndim != 4 or f.shape[-1] != c:
        raise ValueError(f"PAFPN: feature of shape {f.shape} does not match "
                         f"in_channels {tuple(self.in_channels)} (NHWC)")
    c2, c3, c4 = self.in_channels
    n = round(3 * self.depth)
    x2, x1, x0 = feats

    # Top-down.
    fpn_out0 = BaseConv(c3, 1, name="lateral_conv0")(x0, train)
    f_out0 = upsample2x(fpn_out0)
    _check_same_hw(f_out0, x1, "upsampled stride-32 vs stride-16")
    f_out0 = jnp.concatenate([f_out0, x1], axis=-1)
    f_out0 = CSPLayer(c3, n, False, name="C3_p4")(f_out0, train)

    fpn_out1 = BaseConv(c2, 1, name="reduce_conv1")(f_out0, train)
    f_out1 = upsample2x(fpn_out1)
    _check_same_hw(f_out1, x2, "upsampled stride-16 vs stride-8")
    f_out1 = jnp.concatenate([f_out1, x2], axis=-1)
    p3 = CSPLayer(c2, n, False, name="C3_p3")(f_out1, train)

    # Bottom-up.
    p_out1 = BaseConv(c2, 3, 2, name="bu_conv2")(p3, train)
    p_out1 = jnp.concatenate([p_out1, fpn_out1], axis=-1)
    p4 = CSPLayer(c3, n, False, name="C3_n3")(p_out1, train)

    p_out0 = BaseConv(c3, 3, 2, name="bu_conv1")(p4, train)
    p_out0 = jnp.concatenate([p_out0, fpn_out0], axis=-1)
    p5 = CSPLayer(c4, n, False, name="C3_n4")(p_out0, train)
    return p3, p4, p5
