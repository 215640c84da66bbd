"""Initialisers matching the PyTorch defaults of the reference implementations.

RVT/SSMS/YOLOX use PyTorch's default init: conv/linear weights from
kaiming_uniform(a=sqrt(5)), i.e. U(-1/sqrt(fan_in), 1/sqrt(fan_in)), and
biases from the same bound. Matching it keeps the training recipe (lr 2e-4,
clipping at 1.0) meaningful.
"""

import math

import jax
import jax.numpy as jnp
from flax import linen as nn

# U(-1/sqrt(fan_in), 1/sqrt(fan_in)) has variance 1/(3 fan_in).
torch_kernel_init = nn.initializers.variance_scaling(
    1.0 / 3.0, "fan_in", "uniform")


def torch_bias_init(fan_in: int):
  """Bias initialiser U(-1/sqrt(fan_in), 1/sqrt(fan_in)).

  Args:
    fan_in: the layer's input fan-in (in_features, or in_ch * kh * kw).
  Returns:
    A Flax initialiser `(key, shape, dtype) -> array`.
  """
  bound = 1.0 / math.sqrt(max(fan_in, 1))

  def init(key, shape, dtype=jnp.float32):
    return jax.random.uniform(key, shape, dtype, -bound, bound)

  return init
