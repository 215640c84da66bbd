"""The exact simulator with a secant gradient (secant_sim).

On the relaxation tests' tiny scene (16x24 pixels binned 2x2, two rows
with their own settings, moving blobs): the forward is the exact
simulator's, bit for bit; the gradient of a weighted sum of the
histograms is the weighted sum of the exact histograms' secants, each row
answering to its own setting only; and the counts fall as the thresholds
and a long refractory period rise.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from evdg.events import relaxed_sim as rs
from evdg.events import secant_sim
from evdg.events import sim_histogram as sh
from tests.events import test_relaxed_sim as scene

STATIC = scene.STATIC
SHAPE = (2, scene.WINDOWS, 20, 8, 12)


def _weights(seed=0):
  return np.random.default_rng(seed).normal(size=SHAPE).astype(np.float32)


@functools.lru_cache(maxsize=None)
def _grad_fn(step, one_sided):
  def weighted(log, state, idx, val, times, weights):
    hist, _ = secant_sim.secant_rows(state, idx, val, times, log,
                                     jnp.asarray(sh.log_table()), step=step,
                                     one_sided=one_sided, **STATIC)
    return (hist * weights).sum(), hist
  return jax.jit(jax.value_and_grad(weighted, has_aux=True))


def _grad(settings, weights, step=0.15, one_sided=False, name="blobs"):
  exact, _, idx, val, times = scene._scenes()[name]
  return _grad_fn(step, one_sided)(scene._log(settings), exact, idx, val,
                                   times, jnp.asarray(weights))


def _shifted_sum(settings, weights, field, rows, delta, name="blobs"):
  """sum(exact histograms * weights) per row, the given rows' `field`
  moved by delta (log units)."""
  log = scene._log(settings)
  x = getattr(log, field).at[np.asarray(rows, np.int32)].add(delta)
  hist = scene._exact_fn()(*(scene._scenes()[name][i] for i in (0, 2, 3, 4)),
                           rs.exact_setting(log._replace(**{field: x})),
                           jnp.asarray(sh.log_table()))[0]
  prod = np.asarray(hist, np.float64) * weights
  return prod.reshape(prod.shape[0], -1).sum(axis=1)


@pytest.mark.parametrize("settings", [scene.SETTINGS, scene.SLOW])
def test_the_forward_is_the_exact_simulator(settings):
  (_, hist), _ = _grad(settings, _weights())
  assert hist.dtype == jnp.float32
  np.testing.assert_array_equal(hist, scene._exact("blobs", settings))


@pytest.mark.parametrize("settings", [scene.SETTINGS, scene.SLOW])
def test_the_gradient_is_the_exact_histograms_secant(settings):
  w = _weights(1)
  step = 0.15
  _, grad = _grad(settings, w, step)
  for field in rs.LogSetting._fields:
    for row in range(2):
      # Only this row's setting moves: the other row's pixels are its own.
      up = _shifted_sum(settings, w, field, [row], step)[row]
      down = _shifted_sum(settings, w, field, [row], -step)[row]
      want = (up - down) / (2 * step)
      got = float(getattr(grad, field)[row])
      np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-3)


def test_one_sided_differences_start_from_the_forward():
  w = _weights(2)
  step = 0.2
  _, grad = _grad(scene.SLOW, w, step, one_sided=True)
  base = _shifted_sum(scene.SLOW, w, "log_pos", [], 0.0)
  for field in rs.LogSetting._fields:
    want = (_shifted_sum(scene.SLOW, w, field, [0, 1], step) - base) / step
    np.testing.assert_allclose(np.asarray(getattr(grad, field)), want,
                               rtol=1e-4, atol=1e-3)


@pytest.mark.parametrize("name", ["blobs", "fast"])
def test_counts_fall_as_the_thresholds_and_a_long_refractory_period_rise(
    name):
  _, grad = _grad(scene.SLOW, np.ones(SHAPE, np.float32), name=name)
  for field in rs.LogSetting._fields:
    assert np.all(np.asarray(getattr(grad, field)) < 0), field


def test_a_step_that_is_not_positive_is_refused():
  exact, _, idx, val, times = scene._scenes()["blobs"]
  with pytest.raises(ValueError, match="step=0"):
    secant_sim.secant_rows(exact, idx, val, times, scene._log(scene.SETTINGS),
                           jnp.asarray(sh.log_table()), step=0.0, **STATIC)
