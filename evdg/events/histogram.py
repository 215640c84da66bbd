"""Stacked event histograms (RVT's detector input), built inside jit.

The representation is RVT's `StackedHistogram` (`uzh-rpg/RVT:
data/utils/representations.py`): uint8 [2 * n_bins, H, W] with channel
`p * n_bins + bin` (OFF bins first, oldest to newest), per-cell counts clipped
at `clip`.

Two binnings:
  'window': `bin = floor((t - t_start) / (t_end - t_start) * n_bins)` over the
     half-open window [t_start, t_end); independent of the events.
  'rvt':    RVT's rule, normalised by the first and last event in the window:
     `bin = min(floor((t - t0) / max(t1 - t0, 1 us) * n_bins), n_bins - 1)`.
Events outside [t_start, t_end), padded entries, and entries with coordinates
outside the image or a polarity other than 0/1 are ignored. Counts never wrap
(RVT's fast mode accumulates in uint8 and can): either int32 counts clipped
afterwards, or, faster on CPU, uint8 saturating increments `c + (c < clip)`,
which give the identical result.

Time and exactness. Event times stay whole microseconds everywhere: inside
jit they are int32 microseconds relative to the window start (the project
convention; `pad_events` makes them from int64 absolute times), so no float
round trip can move an event. Bins are computed in integer arithmetic: a
float32 estimate of `dt * n_bins / span` followed by an exact int32
correction of +-1. The correction is needed because XLA rewrites `a / s`
into `a * (1 / s)`, which is not correctly rounded and moves events that sit
exactly on a bin edge. The result equals the integer rule for every event of
a window with `span_us * n_bins < 2^31` (and |dt| < 2^22 us, where the
float32 estimate is within one of the exact quotient).

Host side: `stacked_histogram` takes an `EVENT_DTYPE` array and int64
microsecond window edges, pads the events to a power-of-two bucket so that one
trace serves every window of similar size, and returns a NumPy array. The
padding itself (`pad_events`, the padded-length rule `bucket_size`) is
`evdg.events.padding`, which data loaders use without importing JAX.
"""

from __future__ import annotations

import functools
import math
from typing import Mapping

import jax
import jax.numpy as jnp
import numpy as np

from evdg.events import padding

BINNINGS = ("window", "rvt")
ACCUMULATE = ("auto", "saturate", "int32")

MAX_ABS_REL_US = padding.MAX_ABS_REL_US
# int32 products `dt * n_bins` must not overflow.
_MAX_SPAN_TIMES_BINS = (1 << 31) - 1


def floor_div_bins(num_dt: jax.Array, span: jax.Array,
                   n_bins: int) -> jax.Array:
  """Exact `floor(num_dt * n_bins / span)` for int32 inputs, span >= 1.

  A float32 estimate (at most one off) is corrected by exact int32
  comparisons, avoiding integer division, which does not vectorise on CPU.
  """
  num = num_dt * n_bins
  inv = jnp.float32(n_bins) / span.astype(jnp.float32)
  q = jnp.floor(num_dt.astype(jnp.float32) * inv).astype(jnp.int32)
  q = q - (q * span > num).astype(jnp.int32)
  q = q + ((q + 1) * span <= num).astype(jnp.int32)
  return q


def stacked_histogram_jax(t: jax.Array, x: jax.Array, y: jax.Array,
                          p: jax.Array, valid: jax.Array, t_end: jax.Array,
                          t_start: jax.Array | int = 0, *, height: int,
                          width: int, n_bins: int = 10, clip: int = 10,
                          binning: str = "window",
                          accumulate: str = "auto") -> jax.Array:
  """Stacked histogram of one padded event chunk; jittable and vmappable.

  Shapes are fixed by the padding, and the window edges are traced, so one
  trace serves every window and every number of valid events. For a batch
  [B, L, N], see `stacked_histogram_batch`.

  Args:
    t: int32 [N], event times in whole microseconds relative to an origin
      (usually the window start, as `padding.pad_events` gives them;
      |t| < 2^22).
    x: int [N] pixel column in [0, width); others are dropped.
    y: int [N] pixel row in [0, height); others are dropped.
    p: int [N] polarity, 0 = OFF, 1 = ON; other values are dropped.
    valid: bool [N], False for padding.
    t_end: int32 scalar, window end in microseconds (exclusive), same origin
      as `t`; must be > t_start (not checked inside jit).
    t_start: int32 scalar, window start in microseconds (inclusive).
    height: image height H in pixels (static).
    width: image width W in pixels (static).
    n_bins: number of time bins per polarity (static, >= 1).
    clip: counts are clipped to [0, clip] (static, 1..255).
    binning: 'window' (window edges) or 'rvt' (first/last event) (static).
    accumulate: 'saturate' (uint8 saturating increments), 'int32' (int32
      scatter-add, then clip) or 'auto' (saturate on CPU, int32 elsewhere)
      (static). Both give identical results and never wrap.

  Returns:
    uint8 [2 * n_bins, H, W], channel `p * n_bins + bin`.
  """
  check_static(height, width, n_bins, clip, binning)
  if accumulate not in ACCUMULATE:
    raise ValueError(f"accumulate must be one of {ACCUMULATE}, got "
                     f"{accumulate!r}")
  t = jnp.asarray(t).astype(jnp.int32)
  t_start = jnp.asarray(t_start).astype(jnp.int32)
  t_end = jnp.asarray(t_end).astype(jnp.int32)
  return _histogram_us(t - t_start, x, y, p, valid, t_end - t_start,
                       height=height, width=width, n_bins=n_bins, clip=clip,
                       binning=binning, accumulate=accumulate)


def _event_channels(dt: jax.Array, x: jax.Array, y: jax.Array,
                    p: jax.Array, valid: jax.Array, span: jax.Array, *,
                    height: int, width: int, n_bins: int,
                    binning: str) -> tuple[jax.Array, ...]:
  """Where each event of one window goes: (channel, x, y, keep).

  dt int32 [N] microseconds from the window start, span int32 scalar window
  length in microseconds (|dt| and span < 2^22); other arguments as
  `stacked_histogram_jax`. Returns int32 [N] channel `p * n_bins + bin`,
  int32 [N] x and y, and bool [N] keep (False: the event is dropped).
  """
  x = x.astype(jnp.int32)
  y = y.astype(jnp.int32)
  p = p.astype(jnp.int32)
  keep = (valid & (dt >= 0) & (dt < span)
          & (x >= 0) & (x < width) & (y >= 0) & (y < height)
          & ((p == 0) | (p == 1)))

  if binning == "window":
    b = floor_div_bins(dt, jnp.maximum(span, 1), n_bins)
  else:
    # RVT normalises by the first and last event of the window (it assumes
    # sorted times, so min/max are the same thing); at least 1 us.
    # The reductions run on float32 (exact for |dt| < 2^24 us), stacked
    # into one [2, N] max: XLA's CPU reductions are 2x faster on float32
    # than on int32 and than two separate (or one variadic) reductions.
    tf = dt.astype(jnp.float32)
    ends = jnp.max(jnp.where(keep, jnp.stack([-tf, tf]), -jnp.inf), axis=1)
    any_kept = jnp.isfinite(ends[1])
    ends = jnp.where(any_kept, ends, 0.0).astype(jnp.int32)
    t0, t1 = -ends[0], ends[1]
    b = floor_div_bins(dt - t0, jnp.maximum(t1 - t0, 1), n_bins)
  b = jnp.clip(b, 0, n_bins - 1)
  return p * n_bins + b, x, y, keep


def _count(idx: jax.Array, size: int, clip: int,
           accumulate: str) -> jax.Array:
  """uint8 [size] counts of the flat indices idx (int32 [N]), clipped at
  `clip`; indices >= size are dropped."""
  if accumulate == "auto":
    accumulate = "saturate" if jax.default_backend() == "cpu" else "int32"
  if accumulate == "saturate":
    # `.at[].apply` applies the update once per occurrence of an index (like
    # `np.ufunc.at`), so a saturating increment gives min(count, clip)
    # exactly and cannot wrap. On CPU it is 3-5x faster than an int32
    # scatter-add plus a clip pass: the buffer is 4x smaller.
    return jnp.zeros((size,), jnp.uint8).at[idx].apply(
        lambda c: c + (c < clip).astype(jnp.uint8), mode="drop")
  # Plain int32 counts (atomic adds on accelerators), clipped afterwards.
  counts = jnp.zeros((size,), jnp.int32).at[idx].add(1, mode="drop")
  return jnp.minimum(counts, clip).astype(jnp.uint8)


def _histogram_us(dt: jax.Array, x: jax.Array, y: jax.Array, p: jax.Array,
                  valid: jax.Array, span: jax.Array, *, height: int,
                  width: int, n_bins: int, clip: int, binning: str,
                  accumulate: str) -> jax.Array:
  """The histogram on integer times: dt int32 [N] microseconds from the
  window start, span int32 scalar window length in microseconds (|dt| and
  span < 2^22). Other arguments as `stacked_histogram_jax`.
  Returns uint8 [2 * n_bins, H, W]."""
  ch, x, y, keep = _event_channels(dt, x, y, p, valid, span, height=height,
                                   width=width, n_bins=n_bins,
                                   binning=binning)
  size = 2 * n_bins * height * width
  # One flat 1-D scatter is ~2x faster than a 3-D one on the CPU;
  # dropped events get an out-of-range index and `mode='drop'`.
  idx = jnp.where(keep, (ch * height + y) * width + x, size)
  hist = _count(idx, size, clip, accumulate)
  return hist.reshape(2 * n_bins, height, width)


def check_static(height, width, n_bins, clip, binning) -> None:
  """Raises ValueError unless the static histogram arguments are usable:
  positive int height / width / n_bins, a clip in [1, 255], a known
  binning, and few enough cells for int32 flat indices."""
  if not (isinstance(height, (int, np.integer)) and height >= 1 and
          isinstance(width, (int, np.integer)) and width >= 1):
    raise ValueError(f"height and width must be positive ints, got "
                     f"{height!r}, {width!r}")
  if not isinstance(n_bins, (int, np.integer)) or n_bins < 1:
    raise ValueError(f"n_bins must be an int >= 1, got {n_bins!r}")
  if not isinstance(clip, (int, np.integer)) or not 1 <= clip <= 255:
    raise ValueError(f"clip must be an int in [1, 255], got {clip!r}")
  if binning not in BINNINGS:
    raise ValueError(f"binning must be one of {BINNINGS}, got {binning!r}")
  if 2 * n_bins * height * width >= 1 << 31:
    raise ValueError("histogram too large for int32 flat indices: "
                     f"{2 * n_bins}x{height}x{width}")


@functools.partial(jax.jit, static_argnames=("height", "width", "n_bins",
                                             "clip", "binning"))
def _host_histogram_jit(dt, x, y, p, n_valid, span, *, height, width, n_bins,
                        clip, binning):
  """The host wrapper's entry: the first n_valid of [N] entries are events.

  A count instead of a mask: the host then prepares the window with one
  subtraction and three copies.
  """
  valid = jnp.arange(dt.shape[0]) < n_valid
  return _histogram_us(dt, x, y, p, valid, span, height=height, width=width,
                       n_bins=n_bins, clip=clip, binning=binning,
                       accumulate="auto")


def _whole_us(name: str, value) -> int:
  """A window edge as an exact int: ints, or floats holding whole values.

  `int(12.7)` would move the edge by 0.7 us and silently change which
  events fall in the window; event times are whole microseconds, so a
  fractional edge is a caller's unit mistake.
  """
  if isinstance(value, np.generic) or (isinstance(value, np.ndarray)
                                       and value.ndim == 0):
    value = value.item()  # NumPy scalars: Python's rules and repr
  if isinstance(value, bool):
    raise ValueError(f"{name} must be whole microseconds, got {value!r}")
  if isinstance(value, int):
    return value
  if isinstance(value, float):
    if value.is_integer():
      return int(value)
    raise ValueError(f"{name} must be whole microseconds, got {value!r}; "
                     "round it explicitly (event times are int64 us)")
  raise ValueError(f"{name} must be an int number of microseconds, got "
                   f"{type(value).__name__} {value!r}")


def stacked_histogram(events: np.ndarray, height: int, width: int,
                      t_start_us: int, t_end_us: int, n_bins: int = 10,
                      clip: int = 10, binning: str = "window") -> np.ndarray:
  """Stacked histogram of the events in [t_start_us, t_end_us).

  Args:
    events: `EVENT_DTYPE` [N] (any order); x < width, y < height, p in {0, 1}.
    height: image height H in pixels.
    width: image width W in pixels.
    t_start_us: window start, int microseconds (inclusive); a float must
      hold a whole number (a fractional edge is refused, not truncated).
    t_end_us: window end, int microseconds (exclusive), > t_start_us; as
      t_start_us.
    n_bins: time bins per polarity, >= 1.
    clip: counts are clipped to [0, clip], 1..255.
    binning: 'window' or 'rvt' (see the module docstring). Note RVT's own
      window slicing includes both ends; pass t_end_us + 1 to reproduce it.

  Returns:
    np.uint8 [2 * n_bins, H, W]; all zeros for an empty window.

  Raises:
    ValueError: on a wrong dtype, coordinates outside the image, a polarity
      other than 0/1, bad n_bins/clip/binning, non-integer window edges,
      t_end_us <= t_start_us, or a window too long for exact binning.
  """
  padding.check_events(events)
  check_static(height, width, n_bins, clip, binning)
  t_start_us = _whole_us("t_start_us", t_start_us)
  t_end_us = _whole_us("t_end_us", t_end_us)
  span = t_end_us - t_start_us
  if span <= 0:
    raise ValueError(f"t_end_us ({t_end_us}) must be > t_start_us "
                     f"({t_start_us})")
  if span >= MAX_ABS_REL_US or span * n_bins > _MAX_SPAN_TIMES_BINS:
    raise ValueError(f"window of {span} us is too long for exact binning "
                     f"(at most {MAX_ABS_REL_US - 1} us)")
  if events.shape[0]:
    if events["x"].max() >= width or events["y"].max() >= height:
      raise ValueError(
          f"event coordinates outside the {height}x{width} image: max x "
          f"{events['x'].max()}, max y {events['y'].max()}")
    if events["p"].max() > 1:
      raise ValueError(f"polarity must be 0 or 1, got {events['p'].max()}")
  # Only the window's events travel to the device; this also keeps every
  # relative time inside the exact float32 range.
  t = events["t"]
  inside = (t >= t_start_us) & (t < t_end_us)
  # The common case (a simulator window) has every event inside: skip the
  # copy of the structured array.
  sel = events if inside.all() else events[inside]
  n = sel.shape[0]
  size = padding.bucket_size(n)
  # Relative times fit int32 (span < 2^22 us); the padded tail is zeros and
  # masked by the count inside jit.
  dt = np.zeros((size,), np.int32)
  np.subtract(sel["t"], np.int64(t_start_us), out=dt[:n], casting="unsafe")
  cols = {}
  for c, dtype in (("x", np.uint16), ("y", np.uint16), ("p", np.uint8)):
    cols[c] = np.zeros((size,), dtype)
    cols[c][:n] = sel[c]
  hist = _host_histogram_jit(
      dt, cols["x"], cols["y"], cols["p"], np.int32(n), np.int32(span),
      height=int(height), width=int(width), n_bins=int(n_bins),
      clip=int(clip), binning=binning)
  return np.asarray(hist)


def stacked_histogram_numpy(events: np.ndarray, height: int, width: int,
                            t_start_us: int, t_end_us: int, n_bins: int = 10,
                            clip: int = 10, binning: str = "window"
                            ) -> np.ndarray:
  """`stacked_histogram` in NumPy on the host, the same counts.

  The integer rule itself (`floor(dt * n_bins / span)` in int64, or RVT's
  first / last event normalisation) and one `np.bincount`: no padding and
  no device call, so a loader can hand a step ready histograms of windows
  of any size (the streaming evaluation does; tested equal to the jitted
  histogram, bin edges included).

  Args and returns: as `stacked_histogram` (events must be in the image
  and of polarity 0 / 1; those outside [t_start_us, t_end_us) are
  dropped).
  """
  padding.check_events(events)
  check_static(height, width, n_bins, clip, binning)
  t_start_us = _whole_us("t_start_us", t_start_us)
  span = _whole_us("t_end_us", t_end_us) - t_start_us
  if span <= 0:
    raise ValueError(f"t_end_us ({t_end_us}) must be > t_start_us "
                     f"({t_start_us})")
  size = 2 * n_bins * height * width
  dt = events["t"].astype(np.int64) - np.int64(t_start_us)
  x = events["x"].astype(np.int64)
  y = events["y"].astype(np.int64)
  p = events["p"].astype(np.int64)
  keep = ((dt >= 0) & (dt < span) & (x < width) & (y < height)
          & ((p == 0) | (p == 1)))
  dt, x, y, p = dt[keep], x[keep], y[keep], p[keep]
  if not dt.size:
    return np.zeros((2 * n_bins, height, width), np.uint8)
  if binning == "window":
    b = dt * n_bins // span
  else:
    t0 = dt.min()
    b = (dt - t0) * n_bins // max(int(dt.max() - t0), 1)
  b = np.clip(b, 0, n_bins - 1)
  counts = np.bincount(((p * n_bins + b) * height + y) * width + x,
                       minlength=size)
  return np.minimum(counts, clip).astype(np.uint8).reshape(
      2 * n_bins, height, width)


def stacked_histogram_batch(events: Mapping[str, jax.Array],
                            t_end: jax.Array, *, height: int, width: int,
                            n_bins: int = 10, clip: int = 10,
                            binning: str = "window",
                            channels_last: bool = False) -> jax.Array:
  """`stacked_histogram_jax` over leading batch axes (e.g. [B, L, N]).

  Args:
    events: dict with 't' (int32 us from each window's start), 'x', 'y',
      'p', 'valid', each [..., N] (`padding.pad_events` rows, stacked).
    t_end: int32 [...] (or scalar) window lengths in microseconds.
    height, width, n_bins, clip, binning: as in `stacked_histogram_jax`.
    channels_last: return [..., H, W, 2 * n_bins] (the detector's NHWC
      input) instead of [..., 2 * n_bins, H, W]: the same counts, made by
      one flat scatter over the whole batch straight into that layout.

  Returns:
    uint8 [..., 2 * n_bins, H, W], or [..., H, W, 2 * n_bins] with
    `channels_last`.
  """
  check_static(height, width, n_bins, clip, binning)
  lead = events["t"].shape[:-1]
  t_end = jnp.broadcast_to(jnp.asarray(t_end, jnp.int32), lead)
  windows = math.prod(lead)
  per_window = 2 * n_bins * height * width
  if not channels_last or windows * per_window >= 1 << 31:
    fn = functools.partial(stacked_histogram_jax, height=height, width=width,
                           n_bins=n_bins, clip=clip, binning=binning)
    for _ in lead:
      fn = jax.vmap(fn)
    hist = fn(events["t"], events["x"], events["y"], events["p"],
              events["valid"], t_end)
    return jnp.moveaxis(hist, -3, -1) if channels_last else hist
  # Channels last, as one scatter: a vmapped scatter carries the batch
  # position as extra index columns ([N_all, 3] int32 for [B, L, N]) that
  # XLA:CPU builds and reads per event, and the channel-first result would
  # still need a transpose; a flat index `((w H + y) W + x) C + channel`
  # over the whole batch (window w) needs neither. Same counts.
  fn = functools.partial(_event_channels, height=height, width=width,
                         n_bins=n_bins, binning=binning)
  for _ in lead:
    fn = jax.vmap(fn)
  ch, x, y, keep = fn(events["t"].astype(jnp.int32), events["x"],
                      events["y"], events["p"], events["valid"], t_end)
  window = jnp.arange(windows, dtype=jnp.int32).reshape(lead + (1,))
  size = windows * per_window
  c = 2 * n_bins
  idx = jnp.where(keep, ((window * height + y) * width + x) * c + ch, size)
  hist = _count(idx.reshape(-1), size, clip, "auto")
  return hist.reshape(lead + (height, width, c))
