"""Mixed precision (evdg.training.precision): what is cast, what stays float32."""

import collections

import jax
from jax.extend import core as jex_core
import jax.numpy as jnp
import numpy as np
import pytest

from evdg.models import presets
from evdg.training import precision


def test_cast_params_keeps_s5_and_non_float32_leaves():
  params = {"stage1": {"window_block": {"qkv": {"kernel": jnp.ones((2, 6))}},
                       "temporal": {"s5": {"Lambda": jnp.ones((4, 2)),
                                           "B": jnp.ones((4, 3, 2))},
                                    "ff_enc": {"kernel": jnp.ones((3, 6))}}},
            "count": jnp.arange(3), "z": jnp.ones(2, jnp.complex64)}
  out = precision.cast_params(params, jnp.bfloat16)
  assert out["stage1"]["window_block"]["qkv"]["kernel"].dtype == jnp.bfloat16
  assert out["stage1"]["temporal"]["ff_enc"]["kernel"].dtype == jnp.bfloat16
  assert out["stage1"]["temporal"]["s5"]["Lambda"].dtype == jnp.float32
  assert out["stage1"]["temporal"]["s5"]["B"].dtype == jnp.float32
  assert out["count"].dtype == params["count"].dtype
  assert out["z"].dtype == jnp.complex64
  assert precision.cast_params(params, jnp.float32) is params


def test_compute_dtype_names():
  assert precision.compute_dtype("float32") == jnp.float32
  assert precision.compute_dtype("bfloat16") == jnp.bfloat16
  with pytest.raises(ValueError, match="compute_dtype must be one of"):
    precision.compute_dtype("float16")


def _products_by_dtype(closed_jaxpr) -> collections.Counter:
  """(primitive, first operand dtype) counts of every matrix product and
  convolution in a jaxpr, nested jaxprs (scans, custom VJPs) included."""
  counts = collections.Counter()

  def walk(jaxpr):
    for eqn in jaxpr.eqns:
      if eqn.primitive.name in ("dot_general", "conv_general_dilated"):
        counts[(eqn.primitive.name, str(eqn.invars[0].aval.dtype))] += 1
      for sub in jex_core.jaxprs_in_params(eqn.params):
        walk(sub)

  walk(closed_jaxpr.jaxpr)
  return counts


def _setup(name):
  model = presets.build(name, num_classes=1)
  steps, b, h, w = 2, 1, 64, 96
  x = jax.random.randint(jax.random.key(1), (steps, b, h, w, 20), 0,
                         4).astype(jnp.float32)
  state = model.initial_state(b, h, w)
  reset = jnp.ones((steps, b), bool)
  # Shapes only: the checks below trace, nothing is compiled (the numbers
  # of a bfloat16 step: tests/test_train.py's bfloat16 training).
  variables = jax.eval_shape(lambda k: model.init(k, x, state, reset),
                             jax.random.key(0))

  def forward(params, batch_stats, dtype):
    (out, new_state), _ = model.apply(
        {"params": precision.cast_params(params, dtype),
         "batch_stats": batch_stats}, x.astype(dtype), state,
        reset, train=True, mutable=["batch_stats"])
    return out.astype(jnp.float32), new_state

  return variables, state, forward


@pytest.mark.parametrize("name", ["rvt_tiny", "ssms_tiny"])
def test_bfloat16_runs_the_detector_in_bfloat16(name):
  """Forward + backward of the detector under the training step's policy
  (traced, not compiled): the convolutions and nearly all matrix products
  take bfloat16 operands (the temporal layers' own stay float32), the
  carried state keeps its dtype and the gradients arrive in float32."""
  variables, state, forward = _setup(name)
  params, stats = variables["params"], variables["batch_stats"]
  loss = lambda p, s: jnp.mean(forward(p, s, jnp.bfloat16)[0] ** 2)
  counts = _products_by_dtype(jax.make_jaxpr(jax.grad(loss))(params, stats))
  assert counts[("conv_general_dilated", "float32")] == 0
  assert counts[("conv_general_dilated", "bfloat16")] > 0
  low = counts[("dot_general", "bfloat16")]
  assert low > 4 * counts[("dot_general", "float32")], counts
  _, new_state = jax.eval_shape(
      lambda p, s: forward(p, s, jnp.bfloat16), params, stats)
  dtypes = lambda t: jax.tree.map(lambda a: a.dtype, t)
  assert dtypes(new_state) == dtypes(state)
  grads = jax.eval_shape(jax.grad(loss), params, stats)
  assert {a.dtype for a in jax.tree.leaves(grads)} == {np.dtype("float32")}
