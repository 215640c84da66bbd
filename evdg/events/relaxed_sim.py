"""A differentiable relaxation of the in-jit DVS simulator (`sim_histogram`).

`sim_histogram.simulate_rows` counts CARLA's events bit for bit, so its
histograms are piecewise constant in the sensor setting: their gradient
with respect to the thresholds and the refractory period is zero almost
everywhere. `relaxed_rows` replaces each hard decision of that simulator
by a smooth one, so that the stacked histograms become differentiable in
the setting's log values (`LogSetting`: log ON / OFF threshold, log
refractory period in µs); `straight_through_rows` gives the exact
histograms forward and the relaxed ones' gradient backward.

The relaxation, per changed entry of a frame pair (only those can make
events, as in the exact simulator; the per-pixel state -- soft reference
level, soft last-event time -- is dense, gathered at and scattered back
to the changed entries):

* Soft level crossings. An entry goes from log level L0 to L1 (up if
  L1 >= L0, as CARLA's) with reference level r and threshold C (ON up,
  OFF down). In units of C, a = s (L0 - r) / C and b = s (L1 - r) / C
  (s = +1 up, -1 down); CARLA's crossings are the levels r + s k C with
  a < k <= b, and none if the first one is not past L0 (a >= 1). Crossing
  k >= 1 gets the weight w_k = sigmoid((b - k) / tau) (tau =
  `temperature`), the entry none if a >= 1 (a hard test); no sigmoid of
  a: the reference already moved by the fractional weight of a level
  partly crossed before. The reference moves by s C sum_k w_k, whether
  the crossings are kept or not (as CARLA's). Crossings k = 1 .. K (K =
  `max_crossings`, `MAX_CROSSINGS`) each get a timestamp, a refractory
  gate and a histogram cell; those beyond K are one "tail" whose total
  weight sum_{k > K} w_k has a closed form (`_stair`, no cap on the
  count), counted at the tail's middle time.
* Timestamps. Crossing k is at t0 + (k - a) / (b - a) (t1 - t0), clipped
  to the pair (linear interpolation, as CARLA's), in the forward pass
  truncated to whole microseconds with the untruncated time's gradient.
* Soft refractory period. Each pixel carries a soft last-kept-event time
  l. Crossing k is kept with g_k = sigmoid((t_k - l - T) / (tau_r
  max(T_r, 1 µs))) (tau_r = `refractory_temperature`; T = T_r in the
  backward pass, ceil(T_r) - 1/2 in the forward pass, which on whole
  microseconds is the exact rule t_k - l >= T_r), its kept mass is
  m_k = w_k g_k, and l moves to (1 - m_k) max(l, t_k - T - 1 µs - 3 gate
  widths) + m_k t_k: the clamp (`CLAMP_WIDTHS`) keeps a mixture with a far
  past time (or "never") from giving a time that blocks nothing. The
  tail keeps the fraction min(1, spacing / T_r) of its crossings.
* Histograms. The kept masses are scatter-added (float32) into the cells
  (polarity, time bin, y // scale, x // scale) of the windows
  [t_end - window, t_end); the bin is the hard timestamp's, a mass at
  exactly a window's end goes to the next window's first bin (the spill,
  carried in the state), each window is clipped with min(h, clip).
* Ties. A pixel that returns to a gray level it had lands exactly on a
  level, which CARLA counts (its interval is closed at L1); float32 misses
  it by ~1e-6, so b is shifted by `TIE` thresholds and a crossing within
  `SNAP` of L1 is stamped at exactly t1.
* Gradient through the state. The gradient flows through the carried
  reference levels and last-event times from pair to pair
  (`state_gradient`, default); through the state a pair multiplies a
  gradient by up to |1 - 1 / (4 tau)| (the staircase's slope), so for
  small temperatures it grows chaotic: use tau in [0.1, 0.3], tau_r >=
  0.1.

The limit. As tau -> 0 and tau_r -> 0 every weight and gate becomes 0 or
1 and each step is the exact simulator's rule, so the histograms equal
`simulate_rows`' wherever no pixel crosses more than K levels in one frame
pair (beyond K the tail's count is still exact, its refractory rate and
timing are not), up to float32 rounding of levels and times (float64 in
the exact simulator): tau far below TIE and a gate far narrower than
1/2 µs (tested at tau = 1e-6, tau_r = 1e-7).

Its bias at a useful temperature (fractional crossings, one soft last
time instead of a mixture of histories, hard time bins, clipped cells
passing no gradient) and its cost, measured: docs/sensor_search.md.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from evdg.core import sensors
from evdg.events import histogram
from evdg.events import sim_histogram
from evdg.events import simulator

# Explicit crossings per changed pixel and frame pair (the rest: the tail).
MAX_CROSSINGS = 8
# Half-width (in crossings) of the smooth staircase's exact part: the
# sigmoids of the 2 * STAIR_HALF + 1 levels nearest x are summed, those
# below count 1 and those above 0 (error < sigmoid(-(STAIR_HALF + 1/2) /
# tau) per side: 1e-15 at tau = 0.1, 1e-3 at tau = 0.5).
STAIR_HALF = 3
# `RelaxedState.last` of a pixel that never fired (µs before `time`).
NEVER_REL = np.float32(-2.0 ** 23)
# Ties (in thresholds): a level within TIE below the frame pair's new level
# counts as reached (CARLA's interval is closed there), one within TIE of
# the old level as not past it. A pixel that returns to a gray level it
# had makes such ties often (the level is the old reference plus and minus
# whole thresholds); float32 misses them by ~1e-6, and by more after many
# soft updates. (A shift of the counts by TIE thresholds: negligible at
# tau >> TIE.) Measured on a limit-test scene: TIE = 0 left 22 and 71
# counts different (settings base and e1, symmetric thresholds), 2e-5
# none.
TIE = 2e-5
# A crossing within SNAP thresholds of the new level (a tie) is stamped at
# exactly the pair's end (a float32 time just before it would truncate to
# the microsecond before; larger SNAPs move genuine near-ties).
SNAP = 3e-6
# A soft last-event time is kept no older than T_r + 1 µs + CLAMP_WIDTHS
# gate widths before the pixel's latest crossing (`_advance_pair`).
CLAMP_WIDTHS = 3.0


class LogSetting(NamedTuple):
  """The rows' sensor settings as log values (a pytree, differentiable).

  Attributes:
    log_pos: float32 [B] log of the ON contrast threshold (itself in
      log-intensity units).
    log_neg: float32 [B] log of the OFF contrast threshold.
    log_refractory_us: float32 [B] log of the refractory period in µs
      (-inf: no refractory period).
  """
  log_pos: jax.Array
  log_neg: jax.Array
  log_refractory_us: jax.Array


class RelaxedState(NamedTuple):
  """The relaxed simulator's state between chunks (a pytree).

  Every leaf has a leading [B] axis in `relaxed_rows` (none for one row,
  as `init_relaxed_state` gives it).

  Attributes:
    prev: uint8 [B, N] gray level of the last frame fed (sensor grid, flat;
      N = Hs * Ws).
    ref: float32 [B, N] soft reference levels (log-intensity units).
    last: float32 [B, N] soft time of the last kept event, µs relative to
      `time` (<= 0; `NEVER_REL`: never fired; a pixel that crossed is
      kept no older than ~T_r before its latest crossing, which blocks
      the same as any older time).
    time: int32 [B] time of the last frame fed (µs from the sequence's
      first frame, as `SimState.time`).
    spill: float32 [B, 2, H, W] soft counts at exactly the last window's
      end per polarity (OFF, ON) on the stored grid, clipped: the next
      window's first bin.
  """
  prev: jax.Array
  ref: jax.Array
  last: jax.Array
  time: jax.Array
  spill: jax.Array


def log_setting(settings) -> LogSetting:
  """[B] noise-free sensor settings (anything `sensors.get` takes: a
  `SensorConfig`, a paper name or a mapping of its fields) -> their
  `LogSetting`, float32 [B] NumPy arrays (a zero refractory period gives
  -inf)."""
  rows = [sensors.get(s) for s in settings]
  with np.errstate(divide="ignore"):
    logs = lambda f: np.log(np.asarray([getattr(s, f) for s in rows],
                                       np.float64)).astype(np.float32)
    return LogSetting(logs("pos_threshold"), logs("neg_threshold"),
                      logs("refractory_us"))


def exact_setting(log: LogSetting) -> sim_histogram.Setting:
  """The exact simulator's `Setting` of log values (jit-able).

  Args:
    log: `LogSetting` of float32 [B] arrays (traced or not; no gradient
      passes).

  Returns:
    `sim_histogram.Setting` of uint32 [B, 2] bit patterns of
    exp(float64(log)): the float64 thresholds and refractory period (µs)
    `simulate_rows` takes. They are the float32 log values' exponentials,
    so e.g. log(0.2) gives 0.2 only to ~1e-7.
  """
  with jax.enable_x64(True):
    def bits(x):
      x = jax.lax.stop_gradient(jnp.asarray(x)).astype(jnp.float64)
      return jax.lax.bitcast_convert_type(jnp.exp(x), jnp.uint32)
    return sim_histogram.Setting(bits(log.log_pos), bits(log.log_neg),
                                 bits(log.log_refractory_us))


def init_relaxed_state(first_frame: jax.Array, table: jax.Array, *,
                       height: int, width: int) -> RelaxedState:
  """The relaxed state after a sequence's first frame (one row).

  Args:
    first_frame: uint8 [Hs, Ws] gray frame (sensor grid) at time 0.
    table: float32 [256] `sim_histogram.log_table`.
    height, width: the stored grid (Hs = height * scale; static).

  Returns:
    `RelaxedState` without the [B] axis: prev = the frame, ref = its log
    intensity, never fired, time 0, no spill (stack rows with
    `jax.tree.map(lambda *a: jnp.stack(a), ...)`).
  """
  prev = jnp.asarray(first_frame).reshape(-1).astype(jnp.uint8)
  return RelaxedState(prev, jnp.asarray(table, jnp.float32)[prev],
                      jnp.full(prev.shape, NEVER_REL, jnp.float32),
                      jnp.zeros((), jnp.int32),
                      jnp.zeros((2, height, width), jnp.float32))


def relaxed_state_from_exact(states: sim_histogram.SimState) -> RelaxedState:
  """The relaxed state of an exact `SimState` (any leading axes; jit-able):
  the float64 reference levels rounded to float32, the last kept event
  made relative to `time` (`NEVER` -> `NEVER_REL`), the spill as float32.
  `straight_through_rows` starts every chunk's relaxed pass from it."""
  with jax.enable_x64(True):
    ref = jax.lax.bitcast_convert_type(states.ref, jnp.float64).astype(
        jnp.float32)
  rel = (states.last - states.time[..., None]).astype(jnp.float32)
  last = jnp.where(states.last == sim_histogram.NEVER, NEVER_REL,
                   jnp.maximum(rel, NEVER_REL))
  return RelaxedState(states.prev, ref, last, states.time,
                      states.spill.astype(jnp.float32))


def _stair(x, start: int, tau):
  """Smooth sum_{k >= start} sigmoid((x - k) / tau) (float32, same shape
  as x): -> #{k >= start : k <= x} as tau -> 0, for any x (no cap).

  The 2 * STAIR_HALF + 1 levels around round(x) are summed exactly; those
  below count 1, those above 0 (their sigmoids are within
  sigmoid(-(STAIR_HALF + 1/2) / tau) of that).
  """
  kc = jnp.round(jax.lax.stop_gradient(x))
  s = jnp.maximum(kc - STAIR_HALF - start, 0.0)
  for j in range(-STAIR_HALF, STAIR_HALF + 1):
    k = kc + j
    s = s + jnp.where(k >= start, jax.nn.sigmoid((x - k) / tau), 0.0)
  return s


def _floor_st(t):
  """Whole microseconds in the forward pass, the identity's gradient."""
  return t + jax.lax.stop_gradient(jnp.floor(t) - t)


class _Layout(NamedTuple):
  """Static layout: bins per polarity, clip, scale, the stored grid
  (height x width), the sensor's width and pixels per row, K."""
  n_bins: int
  clip: int
  scale: int
  height: int
  width: int
  width_s: int
  n_pix: int
  k: int
  state_gradient: bool


class _Context(NamedTuple):
  """A window's shared values: thresholds cp, cn and refractory period tr
  (float32 [B] each, log-intensity units and µs), the level table, each
  row's window start t_win (int32 [B], µs from the call's start), the
  window length span (int32 µs), the temperatures tau and tau_r."""
  cp: jax.Array
  cn: jax.Array
  tr: jax.Array
  table: jax.Array
  t_win: jax.Array
  span: jax.Array
  tau: jax.Array
  tau_r: jax.Array


def _advance_pair(state, counts, idx, val, t0, t1, ctx: _Context,
                  lay: _Layout):
  """The relaxed crossings of one frame pair of every row.

  Args:
    state: (prev uint8 [B*N], ref float32 [B*N], last float32 [B*N] µs
      from the call's start).
    counts: float32 [2 * n_bins + 2, B * H * W] the window's soft counts
      (last two rows: the spill, OFF and ON).
    idx: int32 [M] changed entries b * N + pixel (B * N: padding); val:
      uint8 [M] their new gray levels.
    t0, t1: float32 [B] the pair's frame times (µs from the call's start).
    ctx, lay: `_Context`, `_Layout`.

  Returns:
    (state, counts) after the pair.
  """
  prev, ref, last = state
  total = prev.shape[0]
  n_bins, k_max = lay.n_bins, lay.k
  cells = total // lay.n_pix * lay.height * lay.width
  at = jnp.minimum(idx, total - 1)  # padding reads the last entry
  row = at // lay.n_pix
  l0, l1 = ctx.table[prev[at]], ctx.table[val]
  d = l1 - l0
  valid = (idx < total) & (jnp.abs(d) > simulator.CARLA_TOLERANCE)
  up = d >= 0  # the direction from the frame pair (CARLA)
  sgn = jnp.where(up, 1.0, -1.0)
  c = jnp.where(up, ctx.cp[row], ctx.cn[row])
  r = ref[at]
  l = last[at]
  if not lay.state_gradient:
    r, l = jax.lax.stop_gradient(r), jax.lax.stop_gradient(l)
  a0 = sgn * (l0 - r) / c
  b0 = sgn * (l1 - r) / c
  # Shifted by TIE: a level at the new level (b0 integer) is reached, one
  # at the old level (a0 integer) is not.
  b = b0 + TIE
  # CARLA stops at the first crossing outside (L0, L1]: none at all if the
  # first level is not above L0 (a0 >= 1; the exact state has a0 < 1 as
  # long as the thresholds stay the same, and the soft one nearly). A hard
  # test: below, only b counts (no sigmoid of a: it would take off again
  # the fraction of a level that the reference already moved by).
  valid = valid & (a0 + TIE < 1.0)
  # The times' end, snapped to a tie's whole level (forward only), so
  # that a tie's crossing is at exactly t1.
  near = jnp.round(b0)
  b_t = b0 + jax.lax.stop_gradient(
      jnp.where(jnp.abs(b0 - near) < SNAP, near, b0) - b0)
  width_ab = jnp.where(valid, b_t - a0, 1.0)  # |L1 - L0| / C > 0
  ts = t0[row]
  dur = t1[row] - ts
  tr = ctx.tr[row]
  # Forward: the exact rule on whole microseconds, t - l >= T_r <=>
  # t - l > ceil(T_r) - 1/2; backward: T_r.
  tr_gate = tr + jax.lax.stop_gradient(jnp.ceil(tr) - 0.5 - tr)
  gate_width = ctx.tau_r * jnp.maximum(tr, 1.0)
  px = at - row * lay.n_pix
  cell = (row * (lay.height * lay.width)
          + (px // lay.width_s // lay.scale) * lay.width
          + (px % lay.width_s) // lay.scale)
  pol = up.astype(jnp.int32)
  t_win = ctx.t_win[row]

  def time_of(k):
    # Crossing number k (float), interpolated, whole µs forward.
    return _floor_st(ts + jnp.clip((k - a0) / width_ab, 0.0, 1.0) * dur)

  def flat_of(t):
    dt = jax.lax.stop_gradient(t).astype(jnp.int32) - t_win
    bn = histogram.floor_div_bins(dt, ctx.span, n_bins)
    ch = jnp.where(dt < ctx.span, pol * n_bins + jnp.clip(bn, 0, n_bins - 1),
                   2 * n_bins + pol)
    return jnp.where(valid, ch * cells + cell, counts.size)

  def settle(l, t, m):
    # l after a crossing at t of kept mass m: the mixture of "kept" (t)
    # and "not kept" (l), with l first made no older than the gate needs
    # (a time more than T_r before t blocks nothing after t, and mixing t
    # with a far past one, or with NEVER_REL, would give a time that
    # blocks nothing either). The mixture then blocks a later crossing
    # for a duration m T_r on average, as the two outcomes would.
    l = jnp.maximum(l, t - tr_gate - 1.0 - CLAMP_WIDTHS * gate_width)
    return (1.0 - m) * l + m * t  # exact at m = 0 and m = 1

  # Crossings 1 .. K: weights, times and cells at once ([K, M]); the
  # refractory gate is sequential (each crossing's gate depends on the
  # earlier ones' kept mass), a scan over k.
  ks = jnp.arange(1, k_max + 1, dtype=b.dtype)[:, None]
  w = jnp.where(valid, jax.nn.sigmoid((b - ks) / ctx.tau), 0.0)
  t = time_of(ks)

  def gate(l, wt):
    w_k, t_k = wt
    m = w_k * jax.nn.sigmoid((t_k - l - tr_gate) / gate_width)
    return settle(l, t_k, m), m

  l, m = jax.lax.scan(gate, l, (w, t))
  flats, masses = [flat_of(t).reshape(-1)], [m.reshape(-1)]
  crossed = jnp.sum(w, axis=0)
  # The tail: crossings K + 1, K + 2, ... together.
  n_tail = jnp.where(valid, _stair(b, k_max + 1, ctx.tau), 0.0)
  spacing = dur / width_ab  # µs between two crossings
  kept = n_tail * jnp.minimum(1.0, spacing / jnp.maximum(tr, 1e-6))
  flats.append(flat_of(time_of(k_max + 0.5 * (1.0 + n_tail))))
  masses.append(kept)
  l = settle(l, time_of(k_max + n_tail), jnp.minimum(kept, 1.0))
  crossed = crossed + n_tail

  counts = counts.reshape(-1).at[jnp.concatenate(flats)].add(
      jnp.concatenate(masses), mode="drop").reshape(counts.shape)
  put = jnp.where(valid, at, total)  # only valid entries write
  ref = ref.at[put].set(r + sgn * c * crossed, mode="drop")
  last = last.at[put].set(l, mode="drop")
  prev = prev.at[idx].set(val, mode="drop")  # padding points past the end
  return (prev, ref, last), counts


def relaxed_rows(states: RelaxedState, idx: jax.Array, val: jax.Array,
                 times: jax.Array, log: LogSetting, table: jax.Array, *,
                 sensor_width: int, window_us: int, scale: int,
                 n_bins: int = 10, clip: int = 10, temperature=0.1,
                 refractory_temperature=0.1,
                 max_crossings: int = MAX_CROSSINGS,
                 state_gradient: bool = True):
  """Relaxed (differentiable) stacked histograms of consecutive label
  windows of B rows: `sim_histogram.simulate_rows` with soft crossings and
  a soft refractory period (the module docstring), jit-able, static
  shapes.

  Args:
    states: `RelaxedState` with a leading [B] axis on every leaf
      (`init_relaxed_state`, `relaxed_state_from_exact` or a previous call).
    idx: int32 [Wn, P, M] per frame the changed entries b * N + pixel of
      every row (padded with B * N; `sim_histogram.batch_deltas`).
    val: uint8 [Wn, P, M] their new gray levels.
    times: int32 [B, Wn, P] each row's frame times, µs from its sequence's
      first frame, increasing after `states.time` (as `simulate_rows`).
    log: `LogSetting` of float32 [B] log thresholds and log refractory
      period (µs): what the gradient is taken with respect to.
    table: float32 [256] `sim_histogram.log_table`.
    sensor_width: Ws (static); Hs = N / Ws.
    window_us: window length in µs (static).
    scale: the stored grid is (Hs / scale) x (Ws / scale) (static).
    n_bins, clip: bins per polarity and the clip of the counts.
    temperature: tau of the soft crossings, in thresholds (float, may be
      traced; > 0).
    refractory_temperature: tau_r of the soft refractory gate, relative
      to max(T_r, 1 µs) (float, may be traced; > 0).
    max_crossings: K, crossings per pixel and frame pair treated one by one
      (static); the rest are one tail.
    state_gradient: let the gradient flow through the carried reference
      levels and last-event times (static; default). False stops it at
      every frame pair (local gradients only: too
      large; for ablations).

  Returns:
    (float32 [B, Wn, 2 * n_bins, H, W] soft counts in [0, clip], channel
    `p * n_bins + bin` (p = 1: ON) as `simulate_rows`; the new
    `RelaxedState`).
  """
  b, n_pix, h, w = sim_histogram.rows_layout(
      states.prev, idx, times, sensor_width=sensor_width, scale=scale,
      n_bins=n_bins, clip=clip, state="RelaxedState")
  ws = int(sensor_width)
  if int(max_crossings) < 1:
    raise ValueError(f"max_crossings={max_crossings} must be >= 1")
  lay = _Layout(n_bins=n_bins, clip=clip, scale=scale, height=h, width=w,
                width_s=ws, n_pix=n_pix, k=int(max_crossings),
                state_gradient=bool(state_gradient))
  f32 = jnp.float32
  cp, cn, tr = (jnp.exp(jnp.asarray(x, f32)).reshape(b) for x in log)
  tau = jnp.asarray(temperature, f32)
  tau_r = jnp.asarray(refractory_temperature, f32)
  table = jnp.asarray(table, f32)
  span = jnp.int32(window_us)
  start = states.time.astype(jnp.int32)
  rel = jnp.transpose(times.astype(jnp.int32) - start[:, None, None],
                      (1, 2, 0))  # [Wn, P, B] µs from the call's start

  def window(carry, inputs):
    sim, t, spill = carry
    ix, vl, ts = inputs  # [P, M], [P, M], [P, B]
    ctx = _Context(cp, cn, tr, table, ts[-1] - window_us, span, tau, tau_r)
    counts = jnp.zeros((2 * n_bins + 2, b * h * w), f32)
    counts = counts.at[0].set(spill[:, 0].reshape(-1))
    counts = counts.at[n_bins].set(spill[:, 1].reshape(-1))

    def one(c, xs):
      sim, t0, counts = c
      i, v, t1 = xs
      sim, counts = _advance_pair(sim, counts, i, v, t0.astype(f32),
                                  t1.astype(f32), ctx, lay)
      return (sim, t1, counts), None

    # Rematerialised: the backward pass recomputes a pair's crossings
    # instead of storing their [K, M] intermediates (faster and smaller;
    # docs/sensor_search.md).
    (sim, t, counts), _ = jax.lax.scan(jax.checkpoint(one), (sim, t, counts),
                                       (ix, vl, ts))
    counts = jnp.minimum(counts, clip)
    hist = counts[:2 * n_bins].reshape(2 * n_bins, b, h, w)
    spill = counts[2 * n_bins:].reshape(2, b, h, w)
    return (sim, t, jnp.swapaxes(spill, 0, 1)), jnp.swapaxes(hist, 0, 1)

  sim = (states.prev.reshape(-1), states.ref.astype(f32).reshape(-1),
         states.last.astype(f32).reshape(-1))
  carry = (sim, jnp.zeros((b,), jnp.int32), states.spill.astype(f32))
  ((prev, ref, last), t, spill), hists = jax.lax.scan(
      window, carry, (idx, val, rel))
  last = jnp.maximum(last.reshape(b, n_pix) - t.astype(f32)[:, None],
                     NEVER_REL)
  out = RelaxedState(prev.reshape(b, n_pix), ref.reshape(b, n_pix), last,
                     start + t, spill)
  return jnp.swapaxes(hists, 0, 1), out


def straight_through_rows(states: sim_histogram.SimState, idx: jax.Array,
                          val: jax.Array, times: jax.Array, log: LogSetting,
                          table: jax.Array, *, sensor_width: int,
                          window_us: int, scale: int, n_bins: int = 10,
                          clip: int = 10, temperature=0.1,
                          refractory_temperature=0.1,
                          max_crossings: int = MAX_CROSSINGS,
                          tail_size: int | None = None):
  """The exact histograms forward, the relaxed ones' gradient backward.

  h = exact + (relaxed - stop_gradient(relaxed)): its value is
  `simulate_rows`' counts (bit for bit, as float32) with the setting
  `exact_setting(log)`, its gradient with respect to `log` that of
  `relaxed_rows` started from the same state (`relaxed_state_from_exact`;
  the relaxed state is not carried, so the surrogate is resynchronised
  with the exact simulator at every chunk).

  Args:
    states: the exact `SimState`s (leading [B]), as `simulate_rows`.
    idx, val, times, table: as `simulate_rows`.
    log: `LogSetting` of float32 [B] log values (thresholds in
      log-intensity units, refractory period in µs).
    sensor_width, window_us, scale, n_bins, clip, tail_size: as
      `simulate_rows` (static).
    temperature, refractory_temperature, max_crossings: as `relaxed_rows`.

  Returns:
    (float32 [B, Wn, 2 * n_bins, H, W] counts; the new exact `SimState`s).
  """
  static = dict(sensor_width=sensor_width, window_us=window_us, scale=scale,
                n_bins=n_bins, clip=clip)
  exact, new_states = sim_histogram.simulate_rows(
      states, idx, val, times, exact_setting(log), table, tail_size=tail_size,
      **static)
  relaxed, _ = relaxed_rows(
      relaxed_state_from_exact(states), idx, val, times, log, table,
      temperature=temperature, refractory_temperature=refractory_temperature,
      max_crossings=max_crossings, **static)
  hist = exact.astype(jnp.float32) + (relaxed
                                      - jax.lax.stop_gradient(relaxed))
  return hist, new_states
