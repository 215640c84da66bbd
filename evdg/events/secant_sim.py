"""The exact in-jit DVS forward with a secant gradient in the setting.

`sim_histogram.simulate_rows` counts CARLA's events bit for bit; its
histograms are piecewise constant in the sensor setting. `secant_rows`
returns those exact histograms and, when differentiated with respect to
the setting's logs (`relaxed_sim.LogSetting`), the secant of the exact
simulator itself in place of the zero derivative: for each of the three
logs v_i (ON threshold, OFF threshold, refractory period in µs),

    dh / dv_i  ~=  (h(v + s e_i) - h(v - s e_i)) / (2 s)

(central; `one_sided` uses (h(v + s e_i) - h(v)) / s), every row's own
setting moved by s. The backward pass contracts the histograms'
cotangent with these differences, so a gradient costs six (three) more
exact simulations of the rows and no detector run; the forward costs
one, as `simulate_rows`.

Unlike a relaxation (`relaxed_sim`), nothing is approximated but the
slope: each difference is the exact simulator's response to a change of
the setting, clipping, refractory gating, time bins and the reference
levels' history included. Its bias is that of a secant over +-s (the
step, in log units: s = 0.15 spans x 0.86 to x 1.16 of the setting), and
the loss's own curvature over the histograms' change is not seen (the
contraction is the loss's first-order change). Measured against finite
differences of the loss and against the relaxation:
docs/sensor_search.md.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from evdg.events import relaxed_sim
from evdg.events import sim_histogram

# The secant's half-width in log units (the check's finite-difference step).
STEP = 0.15


def _shifted(log: relaxed_sim.LogSetting, i: int, delta
             ) -> relaxed_sim.LogSetting:
  """`log` with component i of every row moved by delta (log units)."""
  parts = list(log)
  parts[i] = parts[i] + delta
  return relaxed_sim.LogSetting(*parts)


@functools.partial(jax.custom_vjp, nondiff_argnums=(6, 7, 8))
def _secant(states, idx, val, times, log, table, static, step, one_sided):
  hist, new = sim_histogram.simulate_rows(
      states, idx, val, times, relaxed_sim.exact_setting(log), table,
      **dict(static))
  return hist.astype(jnp.float32), new


def _secant_fwd(states, idx, val, times, log, table, static, step,
                one_sided):
  out = _secant(states, idx, val, times, log, table, static, step, one_sided)
  return out, (states, idx, val, times, log, table, out[0])


def _secant_bwd(static, step, one_sided, res, cts):
  states, idx, val, times, log, table, hist = res
  g_hist = cts[0]

  def sim(lg):
    h, _ = sim_histogram.simulate_rows(
        states, idx, val, times, relaxed_sim.exact_setting(lg), table,
        **dict(static))
    return h.astype(jnp.float32)

  def along(h_diff):
    # [B, ...] histogram differences -> [B] contraction with the cotangent.
    return jnp.sum((g_hist * h_diff).reshape(h_diff.shape[0], -1), axis=1)

  grads = []
  for i in range(3):
    if one_sided:
      diff = (sim(_shifted(log, i, step)) - hist) / step
    else:
      diff = (sim(_shifted(log, i, step))
              - sim(_shifted(log, i, -step))) / (2 * step)
    grads.append(along(diff).astype(log[i].dtype))
  # The frames, times, states and table get no gradient.
  none = jax.tree.map(lambda _: None, (states, idx, val, times))
  return (*none, relaxed_sim.LogSetting(*grads), None)


_secant.defvjp(_secant_fwd, _secant_bwd)


def secant_rows(states: sim_histogram.SimState, idx: jax.Array,
                val: jax.Array, times: jax.Array,
                log: relaxed_sim.LogSetting, table: jax.Array, *,
                sensor_width: int, window_us: int, scale: int,
                n_bins: int = 10, clip: int = 10, step: float = STEP,
                one_sided: bool = False, tail_size: int | None = None):
  """Exact stacked histograms whose gradient in `log` is the secant.

  Args:
    states: the exact `SimState`s (leading [B]), as `simulate_rows`.
    idx, val, times, table: as `simulate_rows` (int32 [Wn, P, M] changed
      entries, uint8 [Wn, P, M] levels, int32 [B, Wn, P] µs frame times,
      float32 [256] log levels).
    log: `relaxed_sim.LogSetting` of float32 [B] logs (thresholds in
      log-intensity units, refractory period in µs): the values the
      gradient is taken with respect to.
    sensor_width, window_us, scale, n_bins, clip, tail_size: as
      `simulate_rows` (static).
    step: the secant's half-width s in log units (static, > 0).
    one_sided: forward differences from the forward's own histograms
      (three simulations a gradient instead of six; static).

  Returns:
    (float32 [B, Wn, 2 * n_bins, H, W] counts equal to `simulate_rows`'
    at `relaxed_sim.exact_setting(log)`; the new exact `SimState`s, no
    gradient).
  """
  if not step > 0:
    raise ValueError(f"step={step} must be > 0 (log units)")
  static = tuple(sorted(dict(sensor_width=sensor_width, window_us=window_us,
                             scale=scale, n_bins=n_bins, clip=clip,
                             tail_size=tail_size).items()))
  return _secant(states, idx, val, times, log, table, static, float(step),
                 bool(one_sided))
