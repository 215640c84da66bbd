"""The differentiable relaxation of the in-jit DVS simulator (relaxed_sim).

Against the exact simulator (`sim_histogram.simulate_rows`) on a tiny
sensor (16x24 pixels binned 2x2, two rows with their own settings, three
50 ms windows of five 10 ms frame pairs) watching moving bright blobs over
a static texture: the relaxation's limit, its counts at a useful
temperature, its gradients' signs, the straight-through variant, and the
state carried between chunks.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from evdg.events import relaxed_sim as rs
from evdg.events import sim_histogram as sh

P, WINDOW_US, FRAME_US, WINDOWS = 5, 50_000, 10_000, 3
HS, WS, SCALE = 16, 24, 2
STATIC = dict(sensor_width=WS, window_us=WINDOW_US, scale=SCALE)
# Two rows' (ON, OFF threshold, refractory µs). Thresholds whose ratio is
# no small fraction: with e.g. 0.3 / 0.6, a pixel that rises two ON levels
# and falls one OFF level lands on its old level up to float64 rounding,
# which float32 cannot resolve (the limit holds up to such near-ties).
SETTINGS = ((0.2137, 0.2719, 1234.5), (0.3113, 0.4771, 2345.6))
# Refractory periods longer than a frame pair, for the refractory tests.
SLOW = ((0.2137, 0.2719, 15_000.0), (0.3113, 0.4771, 25_000.0))
LIMIT = dict(temperature=1e-6, refractory_temperature=1e-7)


def _blobs(n, seed, speed=1.0, amp=170.0, sigma=2.5, background=40.0):
  """uint8 [n, HS, WS]: three Gaussian blobs moving (wrapping) over a
  static texture, `speed` pixels per frame."""
  rng = np.random.default_rng(seed)
  yy, xx = np.mgrid[0:HS, 0:WS].astype(np.float64)
  y0, x0 = rng.uniform(2, HS - 2, 3), rng.uniform(0, WS, 3)
  vy = rng.uniform(-0.3, 0.3, 3) * speed
  vx = rng.choice([-1, 1], 3) * rng.uniform(0.6, 1.2, 3) * speed
  texture = background * rng.uniform(0.8, 1.2, (HS, WS))
  out = []
  for i in range(n):
    f = texture.copy()
    for j in range(3):
      cy, cx = y0[j] + vy[j] * i, (x0[j] + vx[j] * i) % WS
      f += amp * np.exp(-((yy - cy) ** 2 + (xx - cx) ** 2) / (2 * sigma ** 2))
    out.append(np.clip(f, 0, 255).astype(np.uint8))
  return np.stack(out)


def _log(settings):
  """`LogSetting` of float32 [B] logs of (ON, OFF, refractory) rows (a
  zero refractory period: -inf)."""
  with np.errstate(divide="ignore"):
    a = np.log(np.asarray(settings, np.float64)).astype(np.float32)
  return rs.LogSetting(*(jnp.asarray(a[:, i]) for i in range(3)))


def _scene(seeds=(0, 1), **kw):
  """(exact states, relaxed states, idx, val, times) of two rows' blobs."""
  rows = [_blobs(1 + WINDOWS * P, s, **kw) for s in seeds]
  idx, val, _ = sh.batch_deltas(rows)
  table = jnp.asarray(sh.log_table())
  h, w = HS // SCALE, WS // SCALE
  stack = lambda *a: jnp.stack(a)
  exact = jax.tree.map(stack, *[sh.init_state(jnp.asarray(f[0]), table,
                                              height=h, width=w)
                                for f in rows])
  relaxed = jax.tree.map(stack, *[rs.init_relaxed_state(
      jnp.asarray(f[0]), table, height=h, width=w) for f in rows])
  times = (np.arange(1, WINDOWS * P + 1) * FRAME_US).astype(np.int32)
  times = jnp.asarray(np.stack([times.reshape(WINDOWS, P)] * len(rows)))
  return (exact, relaxed, jnp.asarray(idx.reshape(WINDOWS, P, -1)),
          jnp.asarray(val.reshape(WINDOWS, P, -1)), times)


@functools.lru_cache(maxsize=None)
def _scenes():
  return {"blobs": _scene(), "fast": _scene((2, 3), speed=3.0)}


@functools.lru_cache(maxsize=None)
def _exact_fn(clip=10):
  return jax.jit(functools.partial(sh.simulate_rows, clip=clip, **STATIC))


@functools.lru_cache(maxsize=None)
def _relaxed_fn(clip=10, max_crossings=rs.MAX_CROSSINGS):
  # The temperatures are traced: one compilation serves them all.
  return jax.jit(functools.partial(rs.relaxed_rows, clip=clip,
                                   max_crossings=max_crossings, **STATIC))


def _exact(scene, settings, clip=10):
  exact, _, idx, val, times = _scenes()[scene]
  hist, _ = _exact_fn(clip)(exact, idx, val, times,
                            rs.exact_setting(_log(settings)),
                            jnp.asarray(sh.log_table()))
  return np.asarray(hist).astype(np.float32)


def _relaxed(scene, settings, clip=10, max_crossings=rs.MAX_CROSSINGS,
             **temps):
  _, relaxed, idx, val, times = _scenes()[scene]
  hist, _ = _relaxed_fn(clip, max_crossings)(
      relaxed, idx, val, times, _log(settings), jnp.asarray(sh.log_table()),
      **temps)
  return np.asarray(hist)


def _weighted(fn, log, state, idx, val, times, weights, spill_weights, tau,
              tau_r):
  """sum(histograms * weights) + sum(final spill * spill_weights) of `fn`
  (relaxed_rows or straight_through_rows), and the histograms."""
  hist, state = fn(state, idx, val, times, log,
                   jnp.asarray(sh.log_table()), temperature=tau,
                   refractory_temperature=tau_r, **STATIC)
  spill = state.spill.astype(jnp.float32)
  return (hist * weights).sum() + (spill * spill_weights).sum(), hist


@functools.lru_cache(maxsize=None)
def _grad_fn(fn=rs.relaxed_rows):
  """jit(value_and_grad) of `_weighted` w.r.t. the log setting (one
  compilation per change-list length, for any weights and temperature)."""
  return jax.jit(jax.value_and_grad(functools.partial(_weighted, fn),
                                    has_aux=True))


def _grad(scene, settings, weights=None, spill_weights=None, tau=0.1,
          tau_r=0.1, fn=rs.relaxed_rows):
  """((value, histograms), gradient) of the weighted sum (default: the
  total count) of a scene's histograms."""
  exact, relaxed, idx, val, times = _scenes()[scene]
  state = relaxed if fn is rs.relaxed_rows else exact
  if weights is None:
    weights = np.ones((2, WINDOWS, 20, 8, 12), np.float32)
  if spill_weights is None:
    spill_weights = np.zeros((2, 2, 8, 12), np.float32)
  return _grad_fn(fn)(_log(settings), state, idx, val, times,
                      jnp.asarray(weights), jnp.asarray(spill_weights),
                      jnp.float32(tau), jnp.float32(tau_r))


def _total_grad(scene, settings, **kw):
  (total, _), grad = _grad(scene, settings, **kw)
  return total, grad


@pytest.mark.parametrize("settings", [SETTINGS, SLOW])
def test_the_zero_temperature_limit_is_the_exact_simulator(settings):
  want = _exact("blobs", settings)
  got = _relaxed("blobs", settings, **LIMIT)
  assert got.shape == want.shape == (2, WINDOWS, 20, 8, 12)
  assert want.sum() > 1500
  same = np.mean(np.abs(got - want) < 1e-3)
  # Measured: every cell (a near-tie can flip one in float32).
  assert same >= 0.999, same
  assert abs(got.sum() / want.sum() - 1) < 0.005


def test_the_distance_to_the_exact_histograms_falls_with_the_temperature():
  want = _exact("blobs", SETTINGS)
  dist = [np.abs(_relaxed("blobs", SETTINGS, temperature=t,
                          refractory_temperature=t) - want).sum()
          for t in (0.3, 0.1, 0.03)]
  assert dist[0] > dist[1] > dist[2] > 0, dist


@pytest.mark.parametrize("settings", [SETTINGS, SLOW])
def test_the_counts_at_a_moderate_temperature_are_close(settings):
  want = _exact("blobs", settings).sum()
  got = _relaxed("blobs", settings, temperature=0.1,
                 refractory_temperature=0.1).sum()
  assert abs(got / want - 1) < 0.1, got / want


@pytest.mark.parametrize("scene,settings", [("blobs", SETTINGS),
                                            ("fast", SLOW)])
def test_gradients_are_finite_and_have_the_physical_sign(scene, settings):
  total, grad = _total_grad(scene, settings)
  assert total > 1000
  for g in grad:
    assert np.all(np.isfinite(g)) and np.all(g != 0), grad
  # Higher thresholds, fewer crossings; a longer refractory period drops
  # more of them (each row's own setting).
  assert np.all(grad.log_pos < 0) and np.all(grad.log_neg < 0), grad
  assert np.all(grad.log_refractory_us < 0), grad


def test_the_refractory_gradient_vanishes_without_repeated_crossings():
  # 1 µs: no pixel crosses twice within it; the gradient is ~0 (<= 0).
  settings = tuple((p, n, 1.0) for p, n, _ in SETTINGS)
  _, grad = _total_grad("blobs", settings)
  assert np.all(grad.log_refractory_us <= 0)
  assert np.all(np.abs(grad.log_refractory_us) < 1e-2 * np.abs(grad.log_pos))


def test_the_tail_beyond_max_crossings_counts_exactly_in_the_limit():
  # Fast blobs cross many levels per frame pair; with K = 1 most of them
  # are in the tail. No refractory period, no clip: the total is exact.
  settings = tuple((p, n, 0.0) for p, n, _ in SETTINGS)
  want = _exact("fast", settings, clip=255)
  got = _relaxed("fast", settings, clip=255, max_crossings=1, **LIMIT)
  assert want.sum() > 3000
  np.testing.assert_allclose(got.sum(axis=(2, 3, 4)),
                             want.sum(axis=(2, 3, 4)), rtol=1e-6)


def test_straight_through_is_the_exact_forward_and_the_relaxed_gradient():
  (_, hist), g_st = _grad("blobs", SETTINGS, fn=rs.straight_through_rows)
  assert hist.dtype == jnp.float32
  np.testing.assert_array_equal(hist, _exact("blobs", SETTINGS))
  # The relaxed pass starts from the exact state (here the first frame's).
  exact, relaxed = _scenes()["blobs"][:2]
  for a, b in zip(jax.tree.leaves(rs.relaxed_state_from_exact(exact)),
                  jax.tree.leaves(relaxed)):
    np.testing.assert_array_equal(a, b)
  _, g_rel = _total_grad("blobs", SETTINGS)
  for a, b in zip(g_st, g_rel):
    assert np.all(np.asarray(a) != 0)
    np.testing.assert_allclose(a, b, rtol=1e-5)


def test_jit_of_grad_matches_finite_differences_of_the_relaxation():
  """jax.jit(jax.value_and_grad(.)) of a scalar that weighs the rows' ON
  and OFF counts differently, against central differences of the relaxed
  forward. The scalar counts the final window's spill too: a mass that
  moves across a bin edge (here: from the last bin into the spill) jumps
  between cells (the bins are hard), which the differences would see."""
  alpha, beta = np.array([1.0, 0.7]), np.array([-1.5, 2.0])  # OFF, ON
  weights = np.zeros((2, WINDOWS, 20, 8, 12), np.float32)
  weights[:, :, :10] = alpha[:, None, None, None, None]
  weights[:, :, 10:] = beta[:, None, None, None, None]
  spill_weights = np.stack([alpha, beta], 1)[:, :, None, None] * np.ones(
      (1, 1, 8, 12), np.float32)
  (value, _), grad = _grad("blobs", SETTINGS, weights, spill_weights)
  _, relaxed, idx, val, times = _scenes()["blobs"]
  table = jnp.asarray(sh.log_table())
  log = _log(SETTINGS)
  for field in rs.LogSetting._fields:
    for row in range(2):
      diff = []
      for sign in (1, -1):
        x = getattr(log, field).at[row].add(sign * 3e-3)
        hist, state = _relaxed_fn()(relaxed, idx, val, times,
                                    log._replace(**{field: x}), table)
        diff.append(float((np.asarray(hist, np.float64) * weights).sum()
                          + (np.asarray(state.spill) * spill_weights).sum()))
      fd = (diff[0] - diff[1]) / 6e-3
      g = float(getattr(grad, field)[row])
      assert np.isfinite(g) and g != 0
      assert abs(g - fd) <= 0.05 * abs(fd) + 1e-3 * abs(value), (
          field, row, g, fd)


def test_a_stream_in_chunks_equals_one_call():
  _, relaxed, idx, val, times = _scenes()["blobs"]
  table = jnp.asarray(sh.log_table())
  log = _log(SLOW)
  f = _relaxed_fn()
  whole, end = f(relaxed, idx, val, times, log, table)
  h1, state = f(relaxed, idx[:2], val[:2], times[:, :2], log, table)
  # A host round trip, as a checkpoint would make.
  state = jax.tree.map(lambda a: jnp.asarray(np.asarray(a)), state)
  assert int(state.time[0]) == 2 * P * FRAME_US
  assert np.all(np.asarray(state.last) <= 0)
  h2, state = f(state, idx[2:], val[2:], times[:, 2:], log, table)
  # Equal up to float32 rounding: the times are relative to each call's
  # start, so a crossing's time can round to the other whole µs.
  np.testing.assert_allclose(np.concatenate([h1, h2], axis=1), whole,
                             atol=1e-3)
  np.testing.assert_array_equal(state.prev, end.prev)
  np.testing.assert_array_equal(state.time, end.time)
  np.testing.assert_allclose(state.ref, end.ref, atol=1e-5)
  np.testing.assert_allclose(state.last, end.last, atol=2.0)
  np.testing.assert_allclose(state.spill, end.spill, atol=1e-3)


def test_settings_and_bad_inputs():
  log = rs.log_setting(["base", {"name": "x", "pos_threshold": 0.2,
                                 "neg_threshold": 0.7, "refractory_us": 0.0,
                                 "fov_deg": 90.0}])
  assert log.log_pos.dtype == np.float32 and log.log_pos.shape == (2,)
  assert np.isneginf(log.log_refractory_us[1])
  setting = rs.exact_setting(log)
  assert setting.pos_threshold.shape == (2, 2)
  np.testing.assert_allclose(sh.bits_f64(setting.neg_threshold), [0.5, 0.7],
                             rtol=1e-6)
  assert sh.bits_f64(setting.refractory_us)[1] == 0.0
  _, relaxed, idx, val, times = _scenes()["blobs"]
  table = jnp.asarray(sh.log_table())
  with pytest.raises(ValueError, match="multiples of scale"):
    rs.relaxed_rows(relaxed, idx, val, times, log, table, sensor_width=WS,
                    window_us=WINDOW_US, scale=5)
  with pytest.raises(ValueError, match="does not match"):
    rs.relaxed_rows(relaxed, idx, val, times[:, :2], log, table, **STATIC)
  with pytest.raises(ValueError, match="max_crossings"):
    rs.relaxed_rows(relaxed, idx, val, times, log, table, max_crossings=0,
                    **STATIC)
