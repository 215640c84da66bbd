"""Mixed precision for the training step: float32 parameters, a lower
compute dtype.

With `train.compute_dtype = "bfloat16"` the step keeps its parameters,
optimizer state, batch statistics and recurrent state in float32 (the
master copies: Adam updates and the carried LSTM / S5 state never lose
bits) and runs the detector on a bfloat16 copy of the parameters and of
the input: the convolutions, attention and MLP matrix products and the
element-wise work around them run in bfloat16, which is what GPU tensor
cores (and TPUs) are fast at. Left in float32 on purpose:

* the S5 layers' own parameters (Lambda, B, C, D, log_step: their
  discretisation exp(Lambda * step) over many steps needs the mantissa),
  so the S5 recurrence runs in float32 (complex64) and its output is cast
  back;
* the LSTM, which sees its float32 state and so computes in float32 by
  type promotion; its output is cast back to the compute dtype;
* the head's outputs, cast to float32 before the YOLOX loss (SimOTA's
  costs and the BCE terms), and the H2 regulariser.

Gradients flow through the casts, so they arrive in float32 against the
float32 parameters. bfloat16 has float32's exponent range: no loss
scaling is needed. On CPUs bfloat16 is emulated and slower; it is an
option for accelerators, off by default.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

COMPUTE_DTYPES = {"float32": jnp.float32, "bfloat16": jnp.bfloat16}
# Parameter subtrees kept in float32 (module names on the path).
KEEP_FLOAT32 = ("s5",)


def compute_dtype(name: str):
  """The jnp dtype of a `train.compute_dtype` name.

  Args:
    name: "float32" or "bfloat16".
  Returns:
    jnp.float32 or jnp.bfloat16.
  """
  if name not in COMPUTE_DTYPES:
    raise ValueError(f"train.compute_dtype must be one of "
                     f"{', '.join(COMPUTE_DTYPES)}, got {name!r}")
  return COMPUTE_DTYPES[name]


def _kept(path) -> bool:
  return any(getattr(k, "key", None) in KEEP_FLOAT32 for k in path)


def cast_params(params, dtype):
  """The compute copy of a parameter tree.

  Args:
    params: a pytree of arrays (the float32 master parameters).
    dtype: the compute dtype.
  Returns:
    The same tree with every float32 leaf cast to `dtype`, except those
    under a module named in KEEP_FLOAT32; other leaves (integers, complex)
    unchanged. With dtype float32 the tree itself.
  """
  if jnp.dtype(dtype) == jnp.float32:
    return params
  return jax.tree_util.tree_map_with_path(
      lambda path, p: p.astype(dtype) if (p.dtype == jnp.float32 and
                                          not _kept(path)) else p, params)
