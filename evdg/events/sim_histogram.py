"""DVS simulation straight to stacked histograms, inside jit, any setting.

`evdg.events.simulator` turns frames into an event list on the host side of
a loop (it compacts the pixels that still have crossings with host-side
`flatnonzero` and sorts the event codes). A training step that only needs
the detector's input can instead simulate inside the jitted computation:
the sensor setting (ON / OFF thresholds, refractory period) is a traced
per-row input, so the rows of one batch can each have their own setting,
and a streamed row carries the simulator's state from one chunk to the
next. The events are never materialised: each kept crossing is counted
straight into its stacked-histogram cell.

Rows. The B rows of a batch are simulated as one flat sensor of B * N
pixels (`simulate_rows`; row b's pixel i is entry b * N + i, and each entry
looks its row's setting and frame times up), so a frame's work is the sum
of its rows' changed pixels (`batch_deltas`). A standing camera changes
0.1-10 % of its pixels per frame in daylight but ~50 % at dusk and night
(read noise), so padding every row to the largest row's count, as one
list per row would, costs up to 4x more on a mixed batch; `vmap` over rows
was slower still (every row's loop ran as long as the slowest row's).

Exactness. The crossings are `simulator.crossings`, the same float64
arithmetic in the same order as the event simulator, run under a scoped
`jax.enable_x64` (only inside this computation; the rest of a traced step
stays 32-bit). The schedule differs (one cheap test per changed pixel
finds those whose next level is inside the frame pair's interval; only
those are listed inside jit, in order, by `_compact`, and advanced a few
crossings at a time in rounds of `TAIL_SIZE` until none is left), but a
pixel's crossings and their timestamps do not
depend on the schedule, so the histogram equals
`histogram.stacked_histogram` of the events `simulator.DVSSimulator` gives
on the same frames, binned to the stored grid (`x // scale`, `y // scale`)
and cut into the dataset's windows `[t_end - window, t_end)` (tested bit
for bit against the stored dataset and the host simulator). An event at
exactly a window's end belongs to the next window (the host keeps it
buffered); the state carries those counts (`spill`) to the next window's
first bin.

Times are int32 microseconds relative to the sequence's first frame (any
origin gives the same events: only differences of whole microseconds
enter), so a sequence may last up to 2^31 µs (35 min). The window binning
is `histogram`'s 'window' rule, computed on the integer offsets.

No float64 crosses the boundary: outside this module JAX runs 32-bit, where
a float64 argument would be rounded to float32 on the way into a jitted
function (0.2 becomes 0.200000003, and every crossing level with it). The
float64 values -- the thresholds and refractory period of `Setting`, the
reference levels of `SimState` -- travel as their bit patterns in uint32
pairs (`f64_bits`), are bitcast back inside the x64 scope, and survive
checkpoints, host copies and sharding unchanged.

Not covered: threshold noise (the per-pixel maps come from NumPy's
generator; rows must be noise-free, checked by `row_setting`) and windows
shorter than the label period.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from evdg.core import sensors
from evdg.events import histogram
from evdg.events import simulator

# Crossings per iteration of the loop over the compacted pixels with
# crossings left (unrolled: one loop test per TAIL_K crossings).
TAIL_K = 2
# The compaction packs a frame's pending flags BLOCK to a uint32 word (M,
# the padded change count, is padded to a multiple).
BLOCK = 32
# Pixels with a crossing advanced together by a round of the crossing
# loop (`simulate_rows`' tail_size).
TAIL_SIZE = 2048
# The float32 pre-test's margin around a frame pair's interval (log
# intensity units). Levels and reference levels are logs of gray levels
# (|x| < 14 for log_eps >= 1e-6), so a next level that can fall inside an
# interval has |threshold| < 28 and its float32 value is off by < 3e-6,
# far below 2^-14 = 6.1e-5.
NEAR_MARGIN = np.float32(2.0 ** -14)


# `SimState.last` of a pixel that never fired.
NEVER = np.iinfo(np.int32).min


def f64_bits(values) -> np.ndarray:
  """float64 values -> uint32 [..., 2], their bit patterns (little-endian
  words, as `lax.bitcast_convert_type` reads them)."""
  # np.array, not ascontiguousarray, which makes a 0-d value 1-d.
  a = np.array(values, np.float64, order="C")
  return a.reshape(-1).view(np.uint32).reshape(a.shape + (2,))


def bits_f64(bits) -> np.ndarray:
  """uint32 [..., 2] -> the float64 values (`f64_bits` inverted)."""
  b = np.ascontiguousarray(np.asarray(bits, np.uint32))
  return b.view(np.float64).reshape(b.shape[:-1])


def _to_f64(bits):
  return jax.lax.bitcast_convert_type(bits, jnp.float64)


def _to_bits(x):
  return jax.lax.bitcast_convert_type(x.astype(jnp.float64), jnp.uint32)


class SimState(NamedTuple):
  """One row's simulator state between windows (a pytree, 32-bit leaves).

  Attributes:
    prev: uint8 [Hs * Ws] gray level of the last frame fed (sensor grid,
      flat; its log intensity is `log_table`'s entry: a quarter of the
      bytes of a float32 copy to gather from and write to every frame).
    ref: uint32 [Hs * Ws, 2] the float64 reference levels (`f64_bits`).
    last: int32 [Hs * Ws] time of the last kept event, µs from the
      sequence's first frame (`NEVER`: never fired).
    time: int32 scalar, time of the last frame fed (µs, same origin).
    spill: uint8 [2, H, W] events at exactly the last window's end, per
      polarity on the stored grid (saturated at the histogram's clip): the
      next window's first bin.
  """
  prev: jax.Array
  ref: jax.Array
  last: jax.Array
  time: jax.Array
  spill: jax.Array


class SimGeometry(NamedTuple):
  """What an in-step simulation needs to know of the sensor (static).

  Attributes:
    sensor_height, sensor_width: Hs, Ws, the simulated sensor's pixels.
    scale: events are binned scale x scale onto the stored grid.
    window_us: the label window (µs).
    log_eps: the sensor's log(x + eps) offset (every row's).
  """
  sensor_height: int
  sensor_width: int
  scale: int
  window_us: int
  log_eps: float = 1e-3


class Setting(NamedTuple):
  """One row's sensor setting as traced values (a pytree).

  Attributes:
    pos_threshold, neg_threshold: uint32 [2], the float64 ON / OFF
      contrast thresholds (`f64_bits`).
    refractory_us: uint32 [2], the float64 refractory period in µs.
  A batch stacks them: [B, 2] each (`stack_settings`).
  """
  pos_threshold: jax.Array
  neg_threshold: jax.Array
  refractory_us: jax.Array


def row_setting(sensor) -> Setting:
  """A noise-free sensor setting (a `SensorConfig`, a paper name or a
  mapping of its fields) as a `Setting` of NumPy uint32 [2] bit patterns.

  Raises:
    ValueError: an invalid setting, or one with threshold noise (its
      per-pixel maps are not reproduced inside jit).
  """
  s = sensors.get(sensor)
  if s.has_noise:
    raise ValueError(
        f"in-step simulation takes noise-free settings; {s.name!r} has "
        f"threshold noise (sigma_pos={s.sigma_pos:g}, "
        f"sigma_neg={s.sigma_neg:g}): use the host simulator "
        "(data_pipeline.resimulation) for it")
  return Setting(f64_bits(s.pos_threshold), f64_bits(s.neg_threshold),
                 f64_bits(s.refractory_us))


def stack_settings(settings) -> Setting:
  """[B] settings (anything `row_setting` takes, or `Setting`s) -> one
  `Setting` of uint32 [B, 2] arrays (`simulate_rows`' input)."""
  rows = [s if isinstance(s, Setting) else row_setting(s) for s in settings]
  return Setting(*(np.stack([np.asarray(getattr(r, f), np.uint32)
                             for r in rows]) for f in Setting._fields))


def log_table(log_eps: float = 1e-3) -> np.ndarray:
  """float32 [256]: `simulator.log_intensity` of each gray level, the
  table the frames are looked up in (so inside jit they are the same
  float32 values as on the host)."""
  return simulator.log_intensity(np.arange(256, dtype=np.uint8), log_eps)


def init_state(first_frame: jax.Array, table: jax.Array, *, height: int,
               width: int) -> SimState:
  """The state after a sequence's first frame (it sets the reference).

  Args:
    first_frame: uint8 [Hs, Ws] gray frame (sensor grid) at time 0.
    table: float32 [256] `log_table`.
    height, width: the stored grid (Hs = height * scale; static).

  Returns:
    `SimState`: prev = the frame, ref = its log intensity, never fired,
    time 0, no spill.
  """
  with jax.enable_x64(True):
    prev = first_frame.reshape(-1).astype(jnp.uint8)
    return SimState(prev, _to_bits(table[prev]), jnp.full(prev.shape, NEVER,
                                                   jnp.int32),
                    jnp.zeros((), jnp.int32),
                    jnp.zeros((2, height, width), jnp.uint8))


def blank_states(rows: int, *, sensor_height: int, sensor_width: int,
                 scale: int) -> SimState:
  """`SimState`s of `rows` rows that hold no sequence yet (zeros, never
  fired), which a row replaces with `init_state` when its first sequence
  starts: a training state's `sim` before the first step.

  Returns:
    `SimState` with a leading [rows] axis on every leaf.
  """
  n = int(sensor_height) * int(sensor_width)
  h, w = int(sensor_height) // int(scale), int(sensor_width) // int(scale)
  return SimState(jnp.zeros((rows, n), jnp.uint8),
                  jnp.zeros((rows, n, 2), jnp.uint32),
                  jnp.full((rows, n), NEVER, jnp.int32),
                  jnp.zeros((rows,), jnp.int32),
                  jnp.zeros((rows, 2, h, w), jnp.uint8))


def _crossing(carry, pix, t_win, span, *, n_bins, cells, clip):
  """One more crossing of every pixel of a set, counted into the window.

  The arithmetic is `simulator.crossings`'s, operation for operation (that
  is what makes the counts equal the event simulator's): advance the level
  by one threshold, keep it while it stays inside the frame pair's
  interval, stamp it at `t0 + trunc((c - L0) * rate)`, keep the event if
  the pixel's refractory period has passed.

  Args:
    carry: (c, valid, last, ref, counts): float64 [S] levels, bool [S]
      still crossing, float64 [S] last kept event (µs), float64 [S]
      reference levels, uint8 [2 * n_bins + 2, cells] window counts,
      saturated at `clip`.
    pix: per-pixel constants of the pair (`_pair_constants`), each [S].
    t_win: int32 window start (µs); span: int32 window length.
    n_bins: bins per polarity; cells: H * W of the stored grid; clip: the
      histogram's clip.

  Returns:
    The carry after the crossing.
  """
  c, valid, last, ref, counts = carry
  l0, l1, up, step, rate, t0, tr, cell, p = pix
  c = c + step  # repeated addition, exactly as CARLA's loop
  valid = valid & jnp.where(up, (c > l0) & (c <= l1), (c < l0) & (c >= l1))
  t = t0 + jnp.trunc((c - l0) * rate)
  keep = valid & (t - last >= tr)
  last = jnp.where(keep, t, last)
  ref = jnp.where(valid, c, ref)
  # Whole microseconds from the window start (t <= the pair's end).
  dt = (t - t_win.astype(jnp.float64)).astype(jnp.int32)
  b = histogram.floor_div_bins(dt, span, n_bins)
  # An event at exactly the window end opens the next window: rows
  # 2 * n_bins (OFF) and 2 * n_bins + 1 (ON).
  ch = jnp.where(dt < span, p * n_bins + jnp.clip(b, 0, n_bins - 1),
                 2 * n_bins + p)
  flat = jnp.where(keep, ch * cells + cell, counts.size)
  # Saturating uint8 increments: min(count, clip) exactly, never wrapping,
  # and ~2x cheaper on the CPU than an int32 scatter-add (histogram._count).
  counts = counts.reshape(-1).at[flat].apply(
      lambda v: v + (v < clip).astype(jnp.uint8), mode="drop").reshape(
          counts.shape)
  return c, valid, last, ref, counts


def _pending(c, valid, pix):
  """bool [S]: the pixel's next crossing is still inside its interval."""
  l0, l1, up, step = pix[:4]
  nxt = c + step
  return valid & jnp.where(up, (nxt > l0) & (nxt <= l1),
                           (nxt < l0) & (nxt >= l1))


def _compact(flags, size):
  """The positions of the set flags, in order, and how many rounds of
  `size` they fill.

  `jnp.nonzero` lowers to a prefix sum over all M flags, which XLA's CPU
  backend runs as log2(M) passes (~2.7 ms for 2^18 flags). Here the flags
  are packed BLOCK to a uint32 word; a flag's rank is the words' prefix
  sum (M / BLOCK of them) plus a popcount inside its word, and one scatter
  writes each set flag's position at its rank.

  Args:
    flags: bool [M], M a multiple of BLOCK.
    size: the round length (static).

  Returns:
    (int32 [M'] the positions of the set flags, then M (M' = M rounded up
    to a multiple of size); int32 scalar ceil(count / size)).
  """
  m = flags.shape[0]
  lanes = flags.reshape(m // BLOCK, BLOCK)
  bit = jnp.left_shift(jnp.uint32(1), jnp.arange(BLOCK, dtype=jnp.uint32))
  word = jnp.sum(jnp.where(lanes, bit, jnp.uint32(0)), axis=1,
                 dtype=jnp.uint32)
  per_word = jax.lax.population_count(word).astype(jnp.int32)
  base = jnp.cumsum(per_word) - per_word
  below = jax.lax.population_count(word[:, None] & (bit - 1)).astype(
      jnp.int32)
  # The flags are read back from the words, not from `flags`: XLA would
  # otherwise fuse (recompute) the flags' producer into this pass too.
  lane_set = (word[:, None] & bit) != 0
  listed = -(-m // size) * size
  # Unset flags write past the end (dropped).
  rank = jnp.where(lane_set, base[:, None] + below, listed).reshape(-1)
  order = jnp.full((listed,), m, jnp.int32).at[rank].set(
      jnp.arange(m, dtype=jnp.int32), mode="drop")
  count = base[-1] + per_word[-1]
  return order, -(-count // size)


class _RowsLayout(NamedTuple):
  """The static layout of a `simulate_rows` call: the histogram's bins per
  polarity and clip, the sensor scale, the stored grid (height x width),
  the sensor's width and pixels per row (Ws, N = Hs * Ws), and the pixels
  a crossing round advances together (`tail`)."""
  n_bins: int
  clip: int
  scale: int
  height: int
  width: int
  width_s: int
  n_pix: int
  tail: int


class _FramePair(NamedTuple):
  """One frame pair of every row: the changed entries and the pair's times.

  idx: int32 [M] flat entries b * N + pixel whose gray level changes
    (B * N: padding); val: uint8 [M] their new gray levels; t0, t1: int32
  [B] each row's frame times (the pair's start and end).
  """
  idx: jax.Array
  val: jax.Array
  t0: jax.Array
  t1: jax.Array


class _WindowContext(NamedTuple):
  """What a window's frame pairs share: setting (cp, cn, tr) float64 [B]
  each, table float32 [256] log levels, t_win int32 [B] each row's window
  start, span the window length (int32 µs)."""
  setting: tuple[jax.Array, jax.Array, jax.Array]
  table: jax.Array
  t_win: jax.Array
  span: jax.Array


def _advance_frame_pair(state, counts, pair: _FramePair,
                        ctx: _WindowContext, layout: _RowsLayout):
  """Advances every row's pixels over one frame pair: the changed pixels
  with a crossing are found with one cheap test, then advanced in
  compacted sets until none has a crossing left.

  The rows are one flat sensor of B * N pixels (row b's pixel i is entry
  b * N + i), so a batch costs the sum of its rows' changes, not B times
  the largest.

  Args:
    state: (prev uint8 [B*N], ref f64 [B*N], last f64 [B*N], near f32
      [B*N] = ref rounded to float32, for the cheap test).
    counts: uint8 [2 * n_bins + 2, B * cells] the windows' counts.
    pair: the frame pair (`_FramePair`).
    ctx: the window's setting, levels and start (`_WindowContext`).
    layout: the call's static layout (`_RowsLayout`).

  Returns:
    ((prev, ref, last, near), counts) after the pair.
  """
  idx, val, t0, t1 = pair
  setting, table, t_win, span = ctx
  n_bins, clip, scale = layout.n_bins, layout.clip, layout.scale
  h, w = layout.height, layout.width
  width_s, n_pix, tail = layout.width_s, layout.n_pix, layout.tail
  prev, ref, last, near = state
  total = prev.shape[0]
  m = idx.shape[0]
  f64 = jnp.float64
  cp, cn, tr = setting
  def levels(i, v, dtype):
    # The frame pair's levels of entries i (new gray levels v) in dtype:
    # float32 for the full pass's pre-test, float64 for a round's pixels.
    at = jnp.minimum(i, total - 1)  # padding reads the last entry, never writes
    row = at // n_pix
    l0, l1 = table[prev[at]].astype(dtype), table[v].astype(dtype)
    # Direction from the frame pair, not from the reference (CARLA).
    up = l1 >= l0
    step = jnp.where(up, cp.astype(dtype)[row], -cn.astype(dtype)[row])
    return at, row, (l0, l1, up, step)

  # Most changed pixels do not reach the next level: one test finds those
  # that may, and only they pay for the exact float64 test, timestamps,
  # the refractory test and the histogram. The test runs in float32 on
  # `near` (half the bytes of the reference levels to gather, twice the
  # lanes per instruction) with a margin NEAR_MARGIN far above its
  # rounding (~1e-6), so it keeps every pixel the float64 test would; the
  # few extra ones fail the exact test of their first crossing.
  at, _, (l0, l1, _, step) = levels(idx, val, jnp.float32)
  nxt = near[at] + step
  pending = ((idx < total) & (l0 != l1)
             & (nxt >= jnp.minimum(l0, l1) - NEAR_MARGIN)
             & (nxt <= jnp.maximum(l0, l1) + NEAR_MARGIN))
  cross = functools.partial(_crossing, span=span, n_bins=n_bins,
                            cells=total // n_pix * h * w, clip=clip)

  # The entries with a crossing, listed in order (`_compact`), then
  # advanced tail entries per round.
  order, rounds = _compact(pending, tail)

  def compacted(r, carry):
    # Round r: listed entries [r * tail, (r + 1) * tail), advanced TAIL_K
    # crossings per iteration until none has one left.
    ref, last, near, counts = carry
    j = jax.lax.dynamic_slice(order, (r * tail,), (tail,))
    sel = j < m
    jj = jnp.minimum(j, m - 1)
    a, rw, (sl0, sl1, sup, sstep) = levels(
        jnp.where(sel, idx[jj], total), val[jj], f64)
    sel = sel & (jnp.abs(sl1 - sl0) > simulator.CARLA_TOLERANCE)
    # Array / array: correctly rounded (see `simulator.crossings`).
    rate = (t1 - t0)[rw].astype(f64) / jnp.where(sel, sl1 - sl0, 1.0)
    px = a - rw * n_pix
    cell = (rw * (h * w) + (px // width_s // scale) * w
            + (px % width_s) // scale)
    sub = (sl0, sl1, sup, sstep, rate, t0[rw].astype(f64), tr[rw], cell,
           sup.astype(jnp.int32))
    tw = t_win[rw]

    def body(k):
      k = k[:5]
      for _ in range(TAIL_K):
        k = cross(k, sub, tw)
      return k + (_pending(k[0], k[1], sub),)

    c0 = ref[a]
    k = (c0, sel, last[a], c0, counts)
    k = jax.lax.while_loop(lambda k: jnp.any(k[5]), body,
                           k + (_pending(k[0], k[1], sub),))
    put = jnp.where(sel, a, total)  # unselected entries write nothing
    return (ref.at[put].set(k[3], mode="drop"),
            last.at[put].set(k[2], mode="drop"),
            near.at[put].set(k[3].astype(jnp.float32), mode="drop"), k[4])

  ref, last, near, counts = jax.lax.fori_loop(0, rounds, compacted,
                                              (ref, last, near, counts))
  prev = prev.at[idx].set(val, mode="drop")  # padding points past the end
  return (prev, ref, last, near), counts


def change_bucket(n: int, minimum: int = 1 << 16) -> int:
  """The padded length of a batch's per-frame change list (`batch_deltas`'
  `size`): n rounded up to a quarter-octave step (4, 5, 6 or 7 x 2^k),
  at least `minimum` (a multiple of BLOCK).

  Every full pass of `simulate_rows` scales with the padded length: a
  power of two pads up to 2x the changes, these steps at most 1.25x. Each
  length compiles the simulation once (seconds; in training it is a
  function of its own, `evdg.training.step.make_sim_fn`), ~4 lengths per
  doubling of the count.

  Raises:
    ValueError: a minimum that is not a positive multiple of BLOCK.
  """
  minimum = int(minimum)
  if minimum <= 0 or minimum % BLOCK:
    raise ValueError(f"minimum={minimum} must be a positive multiple of "
                     f"{BLOCK}")
  n = int(n)
  if n <= minimum:
    return minimum
  # n in (2^(b-1), 2^b]: steps of 2^(b-3), a quarter of that octave.
  unit = max(1 << ((n - 1).bit_length() - 3), BLOCK)
  return -(-n // unit) * unit


def frame_deltas(gray, size: int | None = None):
  """Sparse frame-to-frame changes: what `simulate_windows` reads.

  A pixel whose gray level does not change between two frames has
  |L1 - L0| = 0 and CARLA skips it (no crossing, no state change), so the
  simulator only needs, per frame, the pixels that change and their new
  levels. On `small`'s standing camera that is 0.1-10 % of the pixels
  in daylight and ~50 % at dusk and night (read noise).

  Args:
    gray: uint8 [T, Hs, Ws] consecutive gray frames (T >= 2; frame 0 the
      one the state holds).
    size: pad each frame's list to this length (default: the largest).

  Returns:
    (idx int32 [T - 1, size] flat pixel indices, padded with Hs * Ws;
    val uint8 [T - 1, size] the levels at frame k + 1, padded with 0;
    n int64 [T - 1] the number of changed pixels of each frame).

  Raises:
    ValueError: not uint8 [T, Hs, Ws], or `size` below the largest count.
  """
  # One row of `batch_deltas`: its entries are the pixels themselves.
  return batch_deltas([gray], size)


def frame_changes(gray):
  """Each frame's changed pixels, unpadded: one row of `batch_deltas`.

  Args:
    gray: uint8 [T, Hs, Ws] consecutive gray frames (T >= 2).

  Returns:
    T - 1 pairs (idx int32 [n_k] the flat pixels whose level changes from
    frame k to k + 1, ascending; val uint8 [n_k] their levels at k + 1).
    They depend on the frames only, so a loader may keep them with the
    frames (`assemble_deltas` pads and joins the rows of a batch).

  Raises:
    ValueError: not uint8 [T >= 2, Hs, Ws].
  """
  g = np.asarray(gray)
  if g.dtype != np.uint8 or g.ndim != 3 or g.shape[0] < 2:
    raise ValueError(f"grays must be uint8 [T >= 2, Hs, Ws], got "
                     f"{g.dtype} {g.shape}")
  flat = g.reshape(g.shape[0], -1)
  out = []
  for k in range(flat.shape[0] - 1):
    c = np.flatnonzero(flat[k + 1] != flat[k]).astype(np.int32)
    out.append((c, flat[k + 1, c]))
  return out


def assemble_deltas(changes, n_pix: int, size=None):
  """Joins B rows' `frame_changes` into `simulate_rows`' flat lists.

  Args:
    changes: B lists (one per row) of the same number of (idx, val) pairs.
    n_pix: N, the sensor pixels of one row (Hs * Ws).
    size: as `batch_deltas`.

  Returns:
    As `batch_deltas`.

  Raises:
    ValueError: rows with different frame counts, or `size` below the
      largest count.
  """
  if not changes or any(len(c) != len(changes[0]) for c in changes):
    raise ValueError("every row needs the same number of frames, got "
                     f"{[len(c) for c in changes]}")
  total = len(changes) * n_pix
  frames = len(changes[0])
  n = np.asarray([sum(row[k][0].size for row in changes)
                  for k in range(frames)], np.int64)
  most = int(n.max()) if n.size else 0
  size = most if size is None else int(size(most) if callable(size)
                                       else size)
  if size < most:
    raise ValueError(f"size={size} is below the largest change count "
                     f"{most}")
  idx = np.full((frames, size), total, np.int32)
  val = np.zeros((frames, size), np.uint8)
  for k in range(frames):
    at = 0
    for b, row in enumerate(changes):
      c, v = row[k]
      idx[k, at:at + c.size] = c + b * n_pix
      val[k, at:at + c.size] = v
      at += c.size
  return idx, val, n


def batch_deltas(grays, size=None):
  """`frame_deltas` of B rows as one flat list per frame (`simulate_rows`'
  input): row b's pixel i is entry b * N + i, so the list is as long as the
  rows' changes together, not B times the largest.

  The entries stay in row then pixel order: the order does not change the
  counts (each pixel appears once per frame, and saturating increments
  commute), and ascending pixels keep the state's gathers local (sorting
  them by the size of the change, to group those that cross, measured
  slower). `frame_changes` + `assemble_deltas` are the two halves, for a
  loader that keeps each chunk's changes.

  Args:
    grays: B uint8 [T, Hs, Ws] frame sequences (the same T, Hs and Ws).
    size: pad each frame's list to this length (default: the largest), or
      a function of the largest count that gives the length (a bucket).

  Returns:
    (idx int32 [T - 1, size] entries, padded with B * N; val uint8
    [T - 1, size] the levels at frame k + 1; n int64 [T - 1] the changes of
    each frame over all rows).

  Raises:
    ValueError: rows of other shapes, or `size` below the largest count.
  """
  rows = [np.asarray(g) for g in grays]
  if not rows or any(g.shape != rows[0].shape for g in rows):
    raise ValueError("grays must be B >= 1 uint8 [T, Hs, Ws] arrays of one "
                     f"shape, got {[g.shape for g in rows]}")
  return assemble_deltas([frame_changes(g) for g in rows], rows[0][0].size,
                         size)


def rows_layout(prev, idx, times, *, sensor_width: int, scale: int,
                n_bins: int, clip: int, state: str) -> tuple[int, ...]:
  """(B, N, H, W) of a rows simulation's inputs: prev uint8 [B, N] (N =
  Hs * Ws), idx [Wn, P, M], times [B, Wn, P]; the stored grid H x W =
  (Hs / scale) x (Ws / scale).

  Raises:
    ValueError: prev not uint8 gray levels, N not Hs x sensor_width with
      both sides multiples of scale, bad histogram settings, or times that
      do not match the states and the changes (`state` names the state
      type in the message).
  """
  b, n_pix = prev.shape
  if prev.dtype != jnp.uint8:
    raise ValueError(f"{state}.prev must hold uint8 gray levels, got "
                     f"{prev.dtype}")
  ws = int(sensor_width)
  if n_pix % ws or (n_pix // ws) % scale or ws % scale:
    raise ValueError(f"a {n_pix}-pixel state is not Hs x {ws} with both "
                     f"sides multiples of scale={scale}")
  h, w = n_pix // ws // scale, ws // scale
  histogram.check_static(h, w, n_bins, clip, "window")
  if times.shape[0] != b or idx.shape[:2] != times.shape[1:]:
    raise ValueError(f"times [B, Wn, P] = {times.shape} does not match "
                     f"{b} states and idx [Wn, P, M] = {idx.shape}")
  return b, n_pix, h, w


def simulate_rows(states: SimState, idx: jax.Array, val: jax.Array,
                  times: jax.Array, settings: Setting, table: jax.Array, *,
                  sensor_width: int, window_us: int, scale: int,
                  n_bins: int = 10, clip: int = 10,
                  tail_size: int | None = None):
  """Stacked histograms of consecutive label windows of B rows, each with
  its own state and setting, simulated together as one flat sensor.

  Window k of row b is `[times[b, k, -1] - window_us, times[b, k, -1])`;
  its P frames (the last one the label frame) follow the state's frame and
  are given as the changes of all rows together (`batch_deltas`).

  Args:
    states: `SimState` with a leading [B] axis on every leaf (from
      `init_state` or a previous call).
    idx: int32 [Wn, P, M] per frame the changed entries b * N + pixel of
      every row (padded with B * N; N = Hs * Ws).
    val: uint8 [Wn, P, M] their new gray levels.
    times: int32 [B, Wn, P] each row's frame times, µs from its sequence's
      first frame, strictly increasing after `states.time`, each window's
      last frame `window_us` after the previous window's (label period =
      window).
    settings: uint32 [B, 2] per field (`stack_settings`).
    table: float32 [256] `log_table` of the sensor's log_eps.
    sensor_width: Ws (static); Hs = N / Ws.
    window_us: window length in µs (static; the label period).
    scale: the preset's sensor_scale (static): the stored grid is
      (Hs / scale) x (Ws / scale).
    n_bins, clip: the stacked histogram's bins per polarity and clip.
    tail_size: pixels with a crossing advanced together by a round of the
      crossing loop (static; default `TAIL_SIZE`, at most M). Smaller is
      cheaper per round, larger takes fewer rounds; the counts do not
      depend on it.

  Returns:
    (histograms uint8 [B, Wn, 2 * n_bins, H, W], channel `p * n_bins + bin`
    as `histogram.stacked_histogram`; the new states).
  """
  b, n_pix, h, w = rows_layout(states.prev, idx, times,
                               sensor_width=sensor_width, scale=scale,
                               n_bins=n_bins, clip=clip, state="SimState")
  ws = int(sensor_width)
  m = idx.shape[-1]
  if m % BLOCK or not m:  # whole blocks to compact; padding is dropped
    extra = BLOCK - m % BLOCK
    idx = jnp.pad(idx, ((0, 0), (0, 0), (0, extra)),
                  constant_values=b * n_pix)
    val = jnp.pad(val, ((0, 0), (0, 0), (0, extra)))
    m += extra
  if tail_size is None:
    tail_size = TAIL_SIZE
  tail = int(max(1, min(int(tail_size), m)))
  layout = _RowsLayout(n_bins=n_bins, clip=clip, scale=scale, height=h,
                       width=w, width_s=ws, n_pix=n_pix, tail=tail)
  with jax.enable_x64(True):
    span = jnp.int32(window_us)
    setting = tuple(_to_f64(a).reshape(b) for a in settings)  # float64 [B]

    def window(carry, inputs):
      sim, t, spill = carry  # sim: (prev, ref, last, near)
      ix, vl, ts = inputs  # [P, M], [P, M], [P, B]
      t_win = ts[-1] - window_us
      counts = jnp.zeros((2 * n_bins + 2, b * h * w), jnp.uint8)
      # The previous window's events at its end open this one (saturated
      # counts add up exactly: min(min(a, clip) + b, clip) = min(a + b,
      # clip)).
      counts = counts.at[0].set(spill[:, 0].reshape(-1))
      counts = counts.at[n_bins].set(spill[:, 1].reshape(-1))

      ctx = _WindowContext(setting, table, t_win, span)

      def one(c, xs):
        sim, t0, counts = c
        i, v, t1 = xs
        sim, counts = _advance_frame_pair(sim, counts,
                                          _FramePair(i, v, t0, t1), ctx,
                                          layout)
        return (sim, t1, counts), None

      (sim, t, counts), _ = jax.lax.scan(one, (sim, t, counts), (ix, vl, ts))
      hist = counts[:2 * n_bins].reshape(2 * n_bins, b, h, w)
      spill = counts[2 * n_bins:].reshape(2, b, h, w)
      return (sim, t, jnp.swapaxes(spill, 0, 1)), jnp.swapaxes(hist, 0, 1)

    last = jnp.where(states.last == NEVER, -jnp.inf,
                     states.last.astype(jnp.float64)).reshape(-1)
    ref = _to_f64(states.ref).reshape(-1)
    carry = ((states.prev.reshape(-1), ref, last, ref.astype(jnp.float32)),
             states.time, states.spill)
    ((prev, ref, last, _), t, spill), hists = jax.lax.scan(
        window, carry, (idx, val, jnp.transpose(times, (1, 2, 0))))
    last = jnp.where(jnp.isinf(last), NEVER, last.astype(jnp.int32))
    out = SimState(prev.reshape(b, n_pix), _to_bits(ref).reshape(b, n_pix, 2),
                   last.reshape(b, n_pix), t, spill)
  return jnp.swapaxes(hists, 0, 1), out


def simulate_windows(state: SimState, idx: jax.Array, val: jax.Array,
                     times: jax.Array, setting: Setting, table: jax.Array,
                     **static):
  """`simulate_rows` for one row.

  Args:
    state: the row's `SimState` (from `init_state` or a previous call).
    idx: int32 [Wn, P, M] per frame the flat sensor pixels that change
      (padded with Hs * Ws; `frame_deltas`).
    val: uint8 [Wn, P, M] their new gray levels.
    times: int32 [Wn, P] the frames' times (as `simulate_rows`).
    setting: the row's `Setting`; table: float32 [256] `log_table`.
    **static: the keyword arguments of `simulate_rows`.

  Returns:
    (histograms uint8 [Wn, 2 * n_bins, H, W], the new `SimState`).
  """
  one = lambda x: jnp.asarray(x)[None]
  hist, st = simulate_rows(jax.tree.map(one, state), idx, val, one(times),
                           jax.tree.map(one, setting), table, **static)
  return hist[0], jax.tree.map(lambda x: x[0], st)


def simulate_batch(states: SimState, idx: jax.Array, val: jax.Array,
                   times: jax.Array, settings: Setting, table: jax.Array,
                   **static):
  """`simulate_rows` with each row's changes given separately.

  Args:
    states: `SimState` with a leading [B] axis on every leaf.
    idx, val: [B, Wn, P, M] per row as `frame_deltas` (pixels padded with
      Hs * Ws); times: [B, Wn, P]; settings: uint32 [B, 2] per field
      (`stack_settings`); table: float32 [256], shared.
    **static: the keyword arguments of `simulate_rows`.

  Returns:
    (uint8 [B, Wn, 2 * n_bins, H, W], the new states).

  The rows' lists are joined into one of B * M entries per frame; when
  the rows change very different numbers of pixels, `batch_deltas` makes a
  shorter list (the sum of the rows' changes) and `simulate_rows` costs
  less.
  """
  idx, val = jnp.asarray(idx), jnp.asarray(val)
  b, wn, p, m = idx.shape
  n_pix = states.prev.shape[1]
  off = (jnp.arange(b, dtype=jnp.int32) * n_pix)[:, None, None, None]
  flat = jnp.where(idx < n_pix, idx + off, b * n_pix)
  flat = jnp.transpose(flat, (1, 2, 0, 3)).reshape(wn, p, b * m)
  val = jnp.transpose(val, (1, 2, 0, 3)).reshape(wn, p, b * m)
  return simulate_rows(states, flat, val, times, settings, table, **static)
