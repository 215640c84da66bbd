"""DVS event simulation with CARLA's semantics: a pure-JAX core, a host API.

CARLA's `sensor.camera.dvs` (`ADVSCamera::Simulation`, ESIM's generator;
docs/events.md, "The CARLA DVS model") interpolates log intensity linearly
between two consecutive frames and, per pixel, walks the reference level
`c <- c + pol*C` while it stays inside the frame pair's interval ((L0, L1]
for ON, [L1, L0) for OFF), stamping each crossing at
`t0 + (c - L0) * dt / (L1 - L0)`. An event is kept iff the pixel never fired
or `t - t_last >= T_r`; the reference level advances whether or not the
event is kept. The first frame only sets the reference, and a pixel whose
frame pair differs by <= 1e-6 is skipped.

Vectorised form (docs/events.md, "The vectorised simulator"). All pixels
advance together through crossing steps k = 1, 2, ...; a step is a handful
of elementwise float64 ops on flat [H*W] arrays. A round runs S sub-steps of
K crossings (the per-step cap K; its outputs are [S * K, pixels]) and then
checks which pixels still have a crossing pending, so the cap never drops an
event; it only starts another round:
  1. a dense round of `DENSE_K` crossings over every pixel -- or, when at
     most 1/`SPARSE_PAIR` of the pixels changed between the two frames (a
     standing camera: only the vehicles move), the same round compacted
     over the changed pixels, found on the host with the core's own skip
     test, so every other pixel is left exactly as the dense round leaves
     it (no crossing, state untouched);
  2. while any pixel is pending: a compacted round over just those pixels
     (host-side `flatnonzero`, padded to a power of two), with S sub-steps
     chosen on the host from the bound on the remaining crossings
     `floor(max |L1 - ref| / C_min) + 1` (the sub-step bound applied to
     what is left), a power of two (few compiled shapes), at least
     `max_substeps` and at most what covers the bound.
Why rounds rather than one dense pass of S * K steps: the crossing count is
very uneven (8-bit quantisation in dark regions gives |ΔL| up to 6.9, i.e.
~28 crossings at C = 0.25, at a handful of pixels, while ~98 % of the pixels
of textured 200 Hz video cross 0 or 1 level per pair), and a dense pass costs
S * K steps at every pixel: that first version took ~6 s per 50 ms window at
720x1280, 10x more than the rounds. A round after one whose S covered the
bound (it should never happen) is counted in `overflow_rounds`. A pixel's
crossings are in time order and every timestamp is computed from the full
frame pair (not from sub-step ends), so the events are bitwise independent
of K, S and the round schedule (tested); the 1e-6 skip applies to the full
frame pair.

Exactness. The scalar reference (`evdg.events.reference`) runs in float64.
The core does the same float64 arithmetic in the same order, inside jit with
64-bit types enabled only for these calls (`jax.enable_x64` scoped, never
globally): the level is advanced by repeated addition exactly as CARLA's loop
does, and the timestamp is `t0 + trunc((c - L0) * rate)` with the per-pixel
`rate = dt / (L1 - L0)` (one division per pixel and frame pair instead of one
per crossing; a scalar divided by an array, which XLA leaves correctly
rounded, unlike array / scalar). Times are whole microseconds held as float64
(exact below 2^53); events leave the core as integer offsets from the pair's
start time, and the host adds the int64 start. The refractory period compares
integer microsecond timestamps (CARLA compares nanoseconds; evdg's events are
microseconds at rest). "Never fired" is last = -inf (CARLA tests
`last == 0`, which misreads an event at t = 0).

Threshold noise (a deviation from CARLA; docs/events.md): with
`sigma_pos` / `sigma_neg` > 0 each pixel gets a fixed-pattern threshold
`max(C + sigma * N(0, 1), 0.01)`, drawn once per sequence from `noise_seed`
(v2e's model). CARLA redraws per pixel per frame, which breaks the closed
form and can stall the reference level.

Host side: `simulate` for a whole sequence, `DVSSimulator` for chunk-by-chunk
streaming with explicit state; both give identical events. Each crossing
leaves the core as one int64 code `off << 33 | y << 17 | x << 1 | p` (-1 if
none or dropped), so the host only compresses the codes of each round, sorts
them (NumPy's SIMD sort on int64) and unpacks them with shifts: events are
ordered by (t, y, x), a canonical order independent of the round schedule;
frame pairs are already in time order.
"""

from __future__ import annotations

import functools
import math
import time

import jax
import jax.numpy as jnp
import numpy as np

from evdg.core import sensors
from evdg.events.types import EVENT_DTYPE, empty_events

# CARLA's skip tolerance on |L1 - L0| of a frame pair.
CARLA_TOLERANCE = 1e-6
# Crossings per sub-step (the per-step cap K) of the compacted rounds.
K_CAP = 2
# Crossings of the dense round over all pixels: each costs a full pass, and
# on textured 200 Hz video only ~1.6 % of the pixels cross more than one
# level per frame pair (0.7 % more than two), so one is cheapest.
DENSE_K = 1
# Sub-steps of a compacted round: at least MAX_SUBSTEPS, more while the
# round's work (padded pixels x crossings) stays within 1/ROUND_BUDGET of one
# dense crossing pass.
MAX_SUBSTEPS = 2
ROUND_BUDGET = 8
# A frame pair in which at most 1/SPARSE_PAIR of the pixels changed (a
# standing camera: only the vehicles move) starts with a compacted round over
# the changed pixels instead of the dense round over all of them.
SPARSE_PAIR = 8
# CARLA clamps noisy thresholds at this minimum contrast.
MIN_THRESHOLD = 0.01
# Event time offsets within a frame pair take 30 bits of the event code.
MAX_FRAME_GAP_US = 2**30
# Bit layout of the int64 event codes: off << 33 | y << 17 | x << 1 | p.
_T_SHIFT, _Y_SHIFT, _X_SHIFT = 33, 17, 1
# Event coordinates are uint16.
MAX_SIDE = 65535
# CARLA's RGB -> gray weights (docs/events.md, "The CARLA DVS model").
GRAY_WEIGHTS = (0.2989, 0.587, 0.114)


# ---------------------------------------------------------------------------
# Frame preprocessing.


def rgb_to_gray(rgb) -> np.ndarray:
  """CARLA's luminance: `0.2989 R + 0.587 G + 0.114 B`.

  Args:
    rgb: [..., 3] (or [..., 4], alpha ignored) uint8 or float in [0, 255],
      channels in R, G, B order.

  Returns:
    float32 [...] gray level in [0, 255] (not rounded, as in CARLA).
  """
  rgb = np.asarray(rgb)
  if rgb.ndim < 1 or rgb.shape[-1] not in (3, 4):
    raise ValueError(f"rgb must have a last axis of 3 (RGB) or 4 (RGBA), got "
                     f"shape {rgb.shape}")
  _check_pixel_values(rgb, "rgb")
  c = rgb[..., :3].astype(np.float64)
  w = GRAY_WEIGHTS
  return (w[0] * c[..., 0] + w[1] * c[..., 1] + w[2] * c[..., 2]).astype(
      np.float32)


def log_intensity(gray_uint8, eps: float = 1e-3) -> np.ndarray:
  """CARLA's log intensity `L = ln(eps + I / 255)`.

  Args:
    gray_uint8: [...] gray levels, uint8 (rendered frames) or float in
      [0, 255] (e.g. from `rgb_to_gray`).
    eps: log epsilon (> 0), CARLA's `log_eps`, default 1e-3.

  Returns:
    float32 [...] log intensity (computed in float64, rounded once).
  """
  if not (isinstance(eps, (int, float)) and math.isfinite(eps) and eps > 0):
    raise ValueError(f"eps must be a finite number > 0, got {eps!r}")
  gray = np.asarray(gray_uint8)
  _check_pixel_values(gray, "gray_uint8")
  if gray.dtype == np.uint8:  # a 256-entry table: ~10x faster on frames
    lut = np.log(eps + np.arange(256, dtype=np.float64) / 255.0)
    return lut.astype(np.float32)[gray]
  return np.log(eps + gray.astype(np.float64) / 255.0).astype(np.float32)


def _check_pixel_values(a: np.ndarray, name: str) -> None:
  if a.dtype == np.uint8:
    return
  if not (np.issubdtype(a.dtype, np.floating) or
          np.issubdtype(a.dtype, np.integer)):
    raise ValueError(f"{name} must be uint8 or float in [0, 255], got dtype "
                     f"{a.dtype}")
  if a.size and not (np.all(np.isfinite(a)) and a.min() >= 0 and
                     a.max() <= 255):
    raise ValueError(f"{name} values must be finite and in [0, 255]")


# ---------------------------------------------------------------------------
# Thresholds.


def threshold_maps(sensor: sensors.SensorConfig, height: int, width: int):
  """Per-pixel contrast thresholds of a sensor (fixed-pattern noise).

  Without noise (both sigmas 0) the thresholds are the plain floats. With
  noise, `C(x) = max(C + sigma * N(0, 1), 0.01)` per pixel and polarity,
  drawn once from `numpy.random.default_rng(noise_seed)`: the same sensor and
  shape always give the same maps.

  Args:
    sensor: the sensor configuration.
    height, width: image size in pixels.

  Returns:
    (cp, cn): each a Python float or a float64 [height, width] array, the ON
    and OFF thresholds in log-intensity units.
  """
  if not sensor.has_noise:
    return float(sensor.pos_threshold), float(sensor.neg_threshold)
  return _noisy_maps(float(sensor.pos_threshold), float(sensor.neg_threshold),
                     float(sensor.sigma_pos), float(sensor.sigma_neg),
                     int(sensor.noise_seed), int(height), int(width))


@functools.lru_cache(maxsize=8)
def _noisy_maps(cp, cn, sp, sn, seed, height, width):
  # Cached: the data generator re-simulates the same sequence many times.
  z = np.random.default_rng(seed).standard_normal((2, height, width))
  maps = (np.maximum(cp + sp * z[0], MIN_THRESHOLD),
          np.maximum(cn + sn * z[1], MIN_THRESHOLD))
  for m in maps:
    m.setflags(write=False)
  return maps


# ---------------------------------------------------------------------------
# The JAX core (float64; call only under `jax.enable_x64(True)`).


def _crossing_ok(c, l0, l1, up):
  """CARLA's loop condition for a candidate level c."""
  return jnp.where(up, (c > l0) & (c <= l1), (c < l0) & (c >= l1))


def _pixel_keys(pix, width):
  """int64 `y << 17 | x << 1` of flat pixel indices (see `crossings`)."""
  pix = pix.astype(jnp.int64)
  return ((pix // width) << _Y_SHIFT) | ((pix % width) << _X_SHIFT)


def crossings(l0, l1, ref, last, cp, cn, valid, keys, t0, dt, refractory, *,
              substeps: int, k_cap: int):
  """The next S * K crossings of one frame pair, vectorised over pixels.

  Call under `jax.enable_x64(True)`. All per-pixel arrays are flat [N]; the
  crossings start from the current reference `ref`.

  Args:
    l0, l1: [N] float32/float64 log intensity at t0 and t0 + dt.
    ref: float64 [N] reference levels.
    last: float64 [N] time of the last kept event, absolute µs (-inf = never
      fired).
    cp, cn: float64 scalars or [N]: ON / OFF thresholds (> 0).
    valid: bool [N], pixels to process (False: padding).
    keys: int64 [N], `y << 17 | x << 1` of each pixel.
    t0: float64 scalar, the pair's start time in µs (integer valued).
    dt: float64 scalar, t1 - t0 in µs (integer valued, > 0).
    refractory: float64 scalar, T_r in µs.
    substeps: S; k_cap: K (static).

  Returns:
    ref: float64 [N] updated reference levels.
    last: float64 [N] updated last kept event times.
    codes: int64 [S * K, N]; for the k-th crossing of a pixel the event
      `off << 33 | y << 17 | x << 1 | p` if it is kept (off = its time minus
      t0 in µs, < 2^30; p = 1 for ON), else -1 (no crossing, or dropped by
      the refractory period). Sorting these sorts events by (t, y, x).
    pending: bool [N], the pixel has more crossings than S * K (its `ref` is
      then the level of its last crossing, where the next call resumes).
    max_gap: float64 scalar, max |L1 - ref| over the pending pixels (0 if
      none): at most floor(max_gap / C_min) + 1 crossings remain anywhere.
  """
  f64 = jnp.float64
  l0 = l0.astype(f64)
  l1 = l1.astype(f64)
  d = l1 - l0
  valid = valid & (jnp.abs(d) > CARLA_TOLERANCE)
  # Direction from the frame pair, not from the reference (CARLA).
  up = l1 >= l0
  step = jnp.where(up, cp, -cn).astype(f64)
  # Scalar / array: XLA keeps this division correctly rounded (it turns
  # array / scalar into a multiplication by the reciprocal).
  rate = dt / jnp.where(valid, d, 1.0)
  keys = keys | up.astype(jnp.int64)

  def one_crossing(carry):
    c, valid, last, ref = carry
    c = c + step  # repeated addition, exactly as CARLA's loop
    valid = valid & _crossing_ok(c, l0, l1, up)
    t = t0 + jnp.trunc((c - l0) * rate)
    keep = valid & (t - last >= refractory)
    last = jnp.where(keep, t, last)
    ref = jnp.where(valid, c, ref)
    code = jnp.where(keep, ((t - t0).astype(jnp.int64) << _T_SHIFT) | keys,
                     -1)
    return (c, valid, last, ref), code

  def sub_step(carry, _):
    codes = []
    for _ in range(k_cap):
      carry, code = one_crossing(carry)
      # Materialise the state between crossings: without the barrier XLA
      # fuses the whole chain into every consumer and recomputes it K times.
      carry = jax.lax.optimization_barrier(carry)
      codes.append(code)
    return carry, jnp.stack(codes)

  carry = (ref, valid, last, ref)
  carry, codes = jax.lax.scan(sub_step, carry, None, length=substeps)
  c, valid, last, ref = carry
  pending = valid & _crossing_ok(c + step, l0, l1, up)
  max_gap = jnp.max(jnp.where(pending, jnp.abs(l1 - ref), 0.0))
  codes = codes.reshape((substeps * k_cap,) + l0.shape)
  return ref, last, codes, pending, max_gap


# The state (ref, last) is donated: updated in place, never copied.
@functools.partial(jax.jit, static_argnames=("substeps", "k_cap"),
                   donate_argnames=("ref", "last"))
def _dense_round(l0, l1, ref, last, cp, cn, t0, dt, refractory, *, substeps,
                 k_cap):
  """`crossings` over every pixel; [H, W] inputs, flat [H*W] outputs.

  Also returns whether l1 is all finite (checked here, where it is free).
  """
  width = l0.shape[1]
  finite = jnp.all(jnp.isfinite(l1))
  flat = lambda a: a if jnp.ndim(a) == 0 else a.reshape(-1)
  l0, l1, ref, last, cp, cn = map(flat, (l0, l1, ref, last, cp, cn))
  keys = _pixel_keys(jnp.arange(l0.shape[0]), width)
  return crossings(l0, l1, ref, last, cp, cn, jnp.ones(l0.shape, bool), keys,
                   t0, dt, refractory, substeps=substeps,
                   k_cap=k_cap) + (finite,)


@functools.partial(jax.jit, static_argnames=("substeps", "k_cap"),
                   donate_argnames=("ref", "last"))
def _tail_round(l0, l1, ref, last, cp, cn, idx, t0, dt, refractory, *,
                substeps, k_cap):
  """`crossings` over the pixels `idx` only (compacted), state scattered back.

  Args:
    l0, l1: [H, W] frames; ref, last: float64 [H*W] full state; cp, cn:
      scalars or [H*W]; idx: int32 [M] flat pixel indices, padded with H*W.

  Returns:
    The full `ref`, `last` [H*W] and the [M]-sized codes, pending, max_gap
    of `crossings`.
  """
  n_pix = ref.shape[0]
  valid = idx < n_pix
  gather = lambda a: a if jnp.ndim(a) == 0 else a.reshape(-1)[idx]
  out = crossings(gather(l0), gather(l1), gather(ref), gather(last),
                  gather(cp), gather(cn), valid,
                  _pixel_keys(idx, l0.shape[1]), t0, dt, refractory,
                  substeps=substeps, k_cap=k_cap)
  ref = ref.at[idx].set(out[0], mode="drop")
  last = last.at[idx].set(out[1], mode="drop")
  return (ref, last) + out[2:]


def _pow2_at_least(n: int) -> int:
  return 1 << max(0, int(n) - 1).bit_length()


def _tail_size(n: int, n_pix: int) -> int:
  """Padded size of a compacted pixel set: a power of two >= 256, or n_pix."""
  return min(max(256, _pow2_at_least(n)), n_pix)


def _padded(ids: np.ndarray, n_pix: int, m: int | None = None) -> np.ndarray:
  """int32 [m] flat pixel indices `ids` padded with n_pix (m defaults to
  `_tail_size`)."""
  idx = np.full(_tail_size(ids.size, n_pix) if m is None else m, n_pix,
                np.int32)
  idx[:ids.size] = ids
  return idx


# ---------------------------------------------------------------------------
# Host side.


def _check_sensor(sensor) -> sensors.SensorConfig:
  try:
    return sensors.get(sensor)
  except ValueError:
    raise
  except Exception as e:  # pylint: disable=broad-except
    raise ValueError(f"sensor must be a SensorConfig, a paper config name or "
                     f"a mapping, got {sensor!r}") from e


def _check_frames(log_frames, height=None, width=None) -> np.ndarray:
  a = np.asarray(log_frames)
  if a.ndim != 3:
    raise ValueError(f"log_frames must be [T, H, W], got shape {a.shape}")
  if not np.issubdtype(a.dtype, np.floating):
    raise ValueError(f"log_frames must be floating log intensity (see "
                     f"log_intensity), got dtype {a.dtype}")
  if a.dtype not in (np.float32, np.float64):
    a = a.astype(np.float64)  # exact for narrower floats
  t, h, w = a.shape
  if t < 1:
    raise ValueError("log_frames must hold at least one frame (T >= 1)")
  if h < 1 or w < 1 or h > MAX_SIDE or w > MAX_SIDE:
    raise ValueError(f"frame size must be within 1..{MAX_SIDE}, got {h}x{w}")
  if height is not None and (h, w) != (height, width):
    raise ValueError(f"frames are {h}x{w}, the simulator is "
                     f"{height}x{width}")
  return a


def _check_times(times_us, n: int) -> np.ndarray:
  t = np.asarray(times_us)
  if t.ndim != 1 or t.shape[0] != n:
    raise ValueError(f"times_us must be 1-D with one entry per frame ({n}), "
                     f"got shape {t.shape}")
  if np.issubdtype(t.dtype, np.floating):
    if not np.all(np.isfinite(t)) or np.any(t != np.round(t)):
      raise ValueError("times_us must be whole microseconds (integers)")
  elif not np.issubdtype(t.dtype, np.integer):
    raise ValueError(f"times_us must be integer microseconds, got dtype "
                     f"{t.dtype}")
  # Times are float64 inside the core: keep them exactly representable.
  if n and np.max(np.abs(t.astype(np.float64))) >= 2.0**53:
    raise ValueError("times_us out of range (|t| must be < 2^53 us)")
  return t.astype(np.int64)


def _check_gaps(prev_t: int, t: np.ndarray) -> None:
  gaps = np.diff(np.concatenate([[prev_t], t]))
  if np.any(gaps <= 0):
    i = int(np.argmax(gaps <= 0))
    raise ValueError(f"times_us must be strictly increasing; got "
                     f"{t[i]} after {prev_t if i == 0 else t[i - 1]}")
  if np.any(gaps >= MAX_FRAME_GAP_US):
    raise ValueError(f"consecutive frames must be less than "
                     f"{MAX_FRAME_GAP_US} us apart")


def _kept(codes: np.ndarray) -> np.ndarray:
  """int64 [E] kept-event codes of one round of `crossings`."""
  return codes[codes >= 0]


def _pack(pairs) -> np.ndarray:
  """EVENT_DTYPE [N] from per-pair (t0, sorted codes), pairs in time order."""
  total = sum(c.shape[0] for _, c in pairs)
  ev = np.empty(total, EVENT_DTYPE)
  a = 0
  for t0, code in pairs:
    seg = ev[a:a + code.shape[0]]
    seg["t"] = (code >> _T_SHIFT) + t0
    seg["y"] = (code >> _Y_SHIFT) & 0xFFFF
    seg["x"] = (code >> _X_SHIFT) & 0xFFFF
    seg["p"] = code & 1
    a += code.shape[0]
  return ev


class DVSSimulator:
  """Streaming DVS simulator with explicit state (CARLA semantics).

  Feed a long sequence chunk by chunk; the events are exactly those of one
  `simulate` call over the concatenated frames:

    sim = DVSSimulator(sensor, height, width)
    sim.reset(log_frames[0], times_us[0])       # sets the reference only
    ev1 = sim.step(log_frames[1:5], times_us[1:5])
    ev2 = sim.step(log_frames[5:], times_us[5:])

  State (per pixel, on the JAX device): the previous log frame, the
  reference level (float64) and the time of the last kept event (float64 µs,
  -inf = never fired); plus the previous frame time (int64 µs, host).
  Jitted functions are shared by every instance and cached per shape, so
  constructing simulators for other sensor configurations is cheap.
  """

  def __init__(self, sensor, height: int, width: int, *, k_cap: int = K_CAP,
               max_substeps: int = MAX_SUBSTEPS, dense_k: int = DENSE_K):
    """Args:
      sensor: a `SensorConfig` (or a paper configuration name).
      height, width: image size in pixels (1..65535).
      k_cap: crossings per sub-step K of the compacted rounds.
      max_substeps: most sub-steps in one compacted round over a large set.
      dense_k: crossings of the dense round over every pixel.
      The events do not depend on these three (tests vary them to force
      many rounds); they only trade passes over the image against rounds.
    """
    self.sensor = _check_sensor(sensor)
    for name, v, hi in (("height", height, MAX_SIDE),
                        ("width", width, MAX_SIDE), ("k_cap", k_cap, 64),
                        ("max_substeps", max_substeps, 1024),
                        ("dense_k", dense_k, 64)):
      if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not (
          1 <= v <= hi):
        raise ValueError(f"{name} must be an int in 1..{hi}, got {v!r}")
    self.height, self.width = int(height), int(width)
    self.k_cap, self.max_substeps = int(k_cap), int(max_substeps)
    self.dense_k = int(dense_k)
    cp, cn = threshold_maps(self.sensor, self.height, self.width)
    self._c_min = float(min(np.min(cp), np.min(cn)))
    with jax.enable_x64(True):
      # Noise maps live on the device once, flat like the state.
      self._cp, self._cn = (c if np.ndim(c) == 0 else
                            jnp.asarray(c.reshape(-1)) for c in (cp, cn))
    self._refractory = float(self.sensor.refractory_us)
    self._prev = None
    self._prev_host = None
    self._ref = None
    self._last = None
    self._t_prev = None
    # Diagnostics: compacted rounds run, and rounds that were needed although
    # the crossing bound said the previous one would finish (overflow of the
    # bound: caught, never an event lost).
    self.tail_rounds = 0
    self.overflow_rounds = 0
    # Frame pairs whose first round was compacted (few pixels changed).
    self.sparse_pairs = 0
    # Set to a dict to accumulate seconds per phase of `step` (input,
    # device, collect, sort, pack); it then blocks on every device call.
    self.profile = None

  @property
  def time_us(self) -> int | None:
    """Time of the last frame fed, µs (None before `reset`)."""
    return self._t_prev

  def state(self) -> dict:
    """A NumPy copy of the per-pixel state (for inspection and tests)."""
    if self._prev is None:
      raise ValueError("simulator not reset: call reset(frame, t_us) first")
    shape = (self.height, self.width)
    return {"prev": np.array(self._prev),
            "ref": np.array(self._ref).reshape(shape),
            "last_us": np.array(self._last).reshape(shape),
            "time_us": self._t_prev}

  def switch_sensor(self, sensor) -> "DVSSimulator":
    """Changes the sensor's biases between two `step`s, keeping the state.

    A real sensor keeps its per-pixel reference levels and refractory
    clocks when its thresholds or refractory period are reprogrammed: the
    next `step` compares against the same reference (float64 log units)
    and last-event times (us) with the new contrast thresholds (and their
    noise maps) and refractory period. The pixel array, the previous
    frame and its time are unchanged.

    Args:
      sensor: a `SensorConfig` (or a paper configuration name) with the
        same `fov_deg` and `log_eps` as the current one (another FoV is
        other frames, another log_eps another log image: start a fresh
        simulator for those).

    Returns:
      self.

    Raises:
      ValueError: another FoV or log_eps, or an invalid sensor.
    """
    new = _check_sensor(sensor)
    for field in ("fov_deg", "log_eps"):
      if getattr(new, field) != getattr(self.sensor, field):
        raise ValueError(
            f"switch_sensor keeps the pixel state, so {field} must stay "
            f"{getattr(self.sensor, field)!r} (got {getattr(new, field)!r});"
            " start a fresh simulator for another FoV or log_eps")
    cp, cn = threshold_maps(new, self.height, self.width)
    c_min = float(min(np.min(cp), np.min(cn)))
    with jax.enable_x64(True):
      maps = tuple(c if np.ndim(c) == 0 else jnp.asarray(c.reshape(-1))
                   for c in (cp, cn))
    self.sensor, self._c_min = new, c_min
    self._cp, self._cn = maps
    self._refractory = float(new.refractory_us)
    return self

  def reset(self, log_frame, t_us: int) -> "DVSSimulator":
    """Starts a sequence: the first frame sets the reference, no events.

    Args:
      log_frame: float [H, W] log intensity at time t_us.
      t_us: int, time of that frame in µs.

    Returns:
      self.
    """
    frame = np.asarray(log_frame)
    if frame.ndim != 2:
      raise ValueError(f"log_frame must be [H, W], got shape {frame.shape}")
    frame = _check_frames(frame[None], self.height, self.width)[0]
    if not np.all(np.isfinite(frame)):
      raise ValueError("log_frame contains NaN or inf")
    t = _check_times(np.asarray([t_us]), 1)
    self._prev_host = np.array(frame)  # a copy: the caller's may change
    with jax.enable_x64(True):
      self._prev = jnp.asarray(frame)
      self._ref = self._prev.astype(jnp.float64).reshape(-1)
      self._last = jnp.full(frame.size, -jnp.inf, jnp.float64)
    self._t_prev = int(t[0])
    return self

  def step(self, log_frames, times_us) -> np.ndarray:
    """Advances through more frames and returns their events.

    Args:
      log_frames: float [N, H, W] log intensity (N >= 1), following the last
        frame fed.
      times_us: int [N] frame times in µs, strictly increasing and after the
        last frame fed.

    Returns:
      EVENT_DTYPE [M] events in [previous time, times_us[-1]], sorted by t.
    """
    if self._prev is None:
      raise ValueError("simulator not reset: call reset(frame, t_us) first")
    frames = _check_frames(log_frames, self.height, self.width)
    t = _check_times(times_us, frames.shape[0])
    _check_gaps(self._t_prev, t)
    if frames.dtype != np.dtype(self._prev.dtype):
      frames = frames.astype(np.float64)
    pairs = []
    lap = _Laps(self.profile)
    with jax.enable_x64(True):
      l0 = self._prev.astype(frames.dtype)
      l0_host = self._prev_host.astype(frames.dtype)
      ref, last, t_prev = self._ref, self._last, self._t_prev
      for i in range(frames.shape[0]):
        # One frame at a time: no [N, H, W] device copy (and its page
        # faults); each frame is transferred once and reused as next l0.
        l1 = lap("input", jax.device_put(frames[i]))
        try:
          ref, last, codes = self._pair(l0, l1, ref, last, t_prev, int(t[i]),
                                        lap, l0_host, frames[i])
        except ValueError:
          # The state buffers were donated to the failed call.
          self._prev = self._ref = self._last = self._t_prev = None
          self._prev_host = None
          raise
        pairs.append((t_prev, codes))
        l0, l0_host, t_prev = l1, frames[i], int(t[i])
      self._prev, self._prev_host = l0, np.array(l0_host)
      self._ref, self._last, self._t_prev = ref, last, t_prev
    return lap("pack", _pack(pairs))

  def _pair(self, l0, l1, ref, last, t0: int, t1: int, lap, l0_host,
            l1_host):
    """One frame pair: a first round (dense, or compacted over the changed
    pixels when few changed), then compacted rounds while any pixel has
    crossings left. l0_host / l1_host: the frames' NumPy copies. Returns
    (ref, last, sorted int64 event codes)."""
    args = (self._cp, self._cn, float(t0), float(t1 - t0), self._refractory)
    n_pix = self.height * self.width
    # The pixels CARLA does not skip: the same float64 difference and test
    # as `crossings` (exact on either side), so a compacted first round
    # over them leaves every other pixel as the dense round would: no
    # crossing, state untouched.
    changed = np.flatnonzero(np.abs(
        l1_host.astype(np.float64).reshape(-1)
        - l0_host.astype(np.float64).reshape(-1)) > CARLA_TOLERANCE)
    if changed.size * SPARSE_PAIR <= n_pix:
      if not np.all(np.isfinite(l1_host)):
        raise ValueError(f"log_frames contain NaN or inf (the frame at "
                         f"{t1} us); the simulator must be reset")
      idx = _padded(changed, n_pix)
      lap("collect", None)
      ref, last, codes, pending, max_gap = lap("device", _tail_round(
          l0, l1, ref, last, *args[:2], jnp.asarray(idx), *args[2:],
          substeps=1, k_cap=self.dense_k))
      self.sparse_pairs += 1
      parts = [_kept(np.asarray(codes))]
      ids = lap("collect", idx[np.flatnonzero(np.asarray(pending))])
    else:
      ref, last, codes, pending, max_gap, finite = lap(
          "device", _dense_round(l0, l1, ref, last, *args, substeps=1,
                                 k_cap=self.dense_k))
      if not bool(finite):
        raise ValueError(f"log_frames contain NaN or inf (the frame at "
                         f"{t1} us); the simulator must be reset")
      parts = [_kept(np.asarray(codes))]
      ids = lap("collect", np.flatnonzero(np.asarray(pending)))
    covered = False
    while ids.size:
      if covered:
        self.overflow_rounds += 1
      # Sub-steps from the bound on the remaining crossings, in powers of
      # two (few compiled shapes). A large set gets max_substeps per round,
      # so that a few pixels with very many crossings run on in ever smaller
      # rounds instead of holding the whole set; a small set (round work
      # within 1/ROUND_BUDGET of a dense crossing pass) gets more.
      m = _tail_size(ids.size, n_pix)
      # The bound: floor(max_gap / C_min) + 1 crossings, +1 for rounding.
      max_rem = math.floor(float(max_gap) / self._c_min) + 2
      need = _pow2_at_least(-(-max_rem // self.k_cap))
      afford = n_pix // (ROUND_BUDGET * m * self.k_cap)
      afford = 1 << max(0, afford.bit_length() - 1)
      s = min(need, max(self.max_substeps, afford))
      covered = s == need
      idx = _padded(ids, n_pix, m)
      lap("collect", None)
      ref, last, codes, pending, max_gap = lap("device", _tail_round(
          l0, l1, ref, last, *args[:2], jnp.asarray(idx), *args[2:],
          substeps=s, k_cap=self.k_cap))
      self.tail_rounds += 1
      parts.append(_kept(np.asarray(codes)))
      ids = lap("collect", idx[np.flatnonzero(np.asarray(pending))])
    codes = np.concatenate(parts) if len(parts) > 1 else parts[0]
    # Sorting the codes orders a pair's events by (t, y, x): canonical,
    # independent of the round schedule (equal codes are equal events).
    codes.sort()
    return ref, last, lap("sort", codes)


class _Laps:
  """Optional phase timer: `lap(name, value)` charges the time since the
  previous lap to `name` (blocking on JAX values so device time is not
  charged to the host). A no-op unless given a dict."""

  def __init__(self, totals: dict | None):
    self.totals = totals
    self.tick = time.perf_counter()

  def __call__(self, name: str, value):
    if self.totals is None:
      return value
    if value is not None:
      jax.block_until_ready(value)
    now = time.perf_counter()
    self.totals[name] = self.totals.get(name, 0.0) + now - self.tick
    self.tick = now
    return value


def simulate(log_frames, times_us, sensor) -> np.ndarray:
  """DVS events of a frame sequence (CARLA semantics).

  Args:
    log_frames: float [T, H, W] log intensity (`log_intensity`), T >= 1.
    times_us: int64 [T] frame times in µs, strictly increasing.
    sensor: a `SensorConfig` (or a paper configuration name).

  Returns:
    EVENT_DTYPE [N] events sorted by t (int64 µs, truncated), x, y (uint16)
    and p (uint8, 1 = ON). The first frame only sets the reference.
  """
  frames = _check_frames(log_frames)
  t = _check_times(times_us, frames.shape[0])
  _check_gaps(int(t[0]), t[1:])
  sim = DVSSimulator(sensor, frames.shape[1], frames.shape[2])
  sim.reset(frames[0], int(t[0]))
  if frames.shape[0] == 1:
    return empty_events()
  return sim.step(frames[1:], t[1:])
