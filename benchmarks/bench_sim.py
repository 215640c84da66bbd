"""Benchmark: the DVS simulator on one 50 ms window, against plain NumPy.

Input: 11 frames at 200 Hz (one 50 ms label window, 10 frame pairs) of a
translating smooth-noise texture (2 octaves of Gaussian-filtered noise, blob
size scaled with the image, gray 128 +- 45 clipped to [0, 255]; 3 px right
and 1 px down per frame, i.e. 600 px/s), quantised to 8 bit and turned into
log intensity (`log_intensity`), at 180x320, 360x640 and 720x1280.
Sensor: the paper's E_base (0.5 / 0.5, refractory 10 us) and E1 (0.25).

Timed, medians over repeats, compile (first call) separately:
  events      `simulate(log_frames, times_us, sensor)` (the event list);
  hist        `stacked_histogram` of those events (10 bins, clip 10, window
              [0, 50 ms)) if `evdg.events.histogram` provides it, else a
              flat np.bincount histogram (said in the output);
  numpy       a straightforward vectorised NumPy version of the same
              algorithm (`numpy_simulate` below), checked to give the same
              events.
A breakdown of `DVSSimulator.step` (input transfer, device rounds, host
collection of the event codes, sorting, packing) shows where the time goes.

Target: events + histogram <= 0.4 s at 720x1280 on 2 cores.

  ./run.sh bench sim            # full run
  ./run.sh bench sim --quick    # a short check that it works
"""

from __future__ import annotations

import statistics
import time

from absl import flags
import jax
import numpy as np
from scipy import ndimage

from evdg.core import command_line as cli
from evdg.core import sensors
from evdg.events import simulator
from evdg.events.types import EVENT_DTYPE

FRAMES, FRAME_US = 11, 5_000
SHIFT = (1, 3)  # px per frame (down, right)


def texture_video(height: int, width: int, seed: int = 0) -> np.ndarray:
  """float32 [FRAMES, H, W] log intensity of a translating 8-bit texture."""
  rng = np.random.default_rng(seed)
  pad_y, pad_x = SHIFT[0] * FRAMES + 1, SHIFT[1] * FRAMES + 1
  z = rng.standard_normal((height + pad_y, width + pad_x))
  # Blob sizes scale with the image so every resolution sees the same scene.
  s = max(height, width) / 1280
  z = (ndimage.gaussian_filter(z, 6 * s)
       + 0.4 * ndimage.gaussian_filter(z, 2 * s))
  z = (z - z.mean()) / z.std()
  tex = np.clip(128 + 45 * z, 0, 255)
  frames = [np.round(tex[i * SHIFT[0]:i * SHIFT[0] + height,
                         i * SHIFT[1]:i * SHIFT[1] + width]).astype(np.uint8)
            for i in range(FRAMES)]
  return simulator.log_intensity(np.stack(frames))


def numpy_simulate(log_frames, times_us, sensor) -> np.ndarray:
  """The same algorithm, vectorised over pixels in plain NumPy (float64).

  Per frame pair, loops over crossing k while any pixel still crosses; the
  same float64 expressions as the simulator, so the events are identical.
  """
  frames = np.asarray(log_frames, np.float64)
  cp, cn = simulator.threshold_maps(sensor, *frames.shape[1:])
  tr = float(sensor.refractory_us)
  ref = frames[0].copy()
  last = np.full(ref.shape, -np.inf)
  ts, xs, ys, ps = [], [], [], []
  for i in range(1, frames.shape[0]):
    l0, l1 = frames[i - 1], frames[i]
    t0, dt = int(times_us[i - 1]), float(times_us[i] - times_us[i - 1])
    d = l1 - l0
    valid = np.abs(d) > simulator.CARLA_TOLERANCE
    up = l1 >= l0
    step = np.where(up, cp, -np.asarray(cn))
    with np.errstate(divide="ignore"):
      rate = dt / np.where(valid, d, 1.0)
    c = ref.copy()
    while valid.any():
      c = c + step
      valid &= np.where(up, (c > l0) & (c <= l1), (c < l0) & (c >= l1))
      t = t0 + np.trunc((c - l0) * rate)
      keep = valid & (t - last >= tr)
      last = np.where(keep, t, last)
      ref = np.where(valid, c, ref)
      y, x = np.nonzero(keep)
      ts.append(t[y, x].astype(np.int64))
      xs.append(x)
      ys.append(y)
      ps.append(up[y, x])
  ev = np.empty(sum(len(v) for v in ts), EVENT_DTYPE)
  if ts:
    t = np.concatenate(ts)
    order = np.argsort(t, kind="stable")
    ev["t"] = t[order]
    ev["x"] = np.concatenate(xs)[order]
    ev["y"] = np.concatenate(ys)[order]
    ev["p"] = np.concatenate(ps)[order]
  return ev


def _histogram_fn():
  try:
    from evdg.events import histogram  # pylint: disable=g-import-not-at-top
    fn = histogram.stacked_histogram
  except (ImportError, AttributeError):
    fn = None
  if fn is not None:
    return "stacked_histogram", lambda ev, h, w: fn(ev, h, w, 0, 50_000)

  def flat(ev, h, w):  # fallback: 10 bins over [0, 50 ms), clip 10
    sel = ev[(ev["t"] >= 0) & (ev["t"] < 50_000)]
    b = sel["t"] * 10 // 50_000
    idx = ((sel["p"].astype(np.int64) * 10 + b) * h + sel["y"]) * w + sel["x"]
    counts = np.bincount(idx, minlength=20 * h * w)
    return np.minimum(counts, 10).astype(np.uint8).reshape(20, h, w)
  return "np.bincount (flat; histogram.stacked_histogram missing)", flat


def _timed(fn, repeats):
  out, times = None, []
  for _ in range(repeats):
    t0 = time.perf_counter()
    out = fn()
    times.append(time.perf_counter() - t0)
  return out, statistics.median(times)


def breakdown(frames, times, sensor, repeats):
  """Median seconds per phase of `DVSSimulator.step` for one window.

  Uses the simulator's own phase timer (`profile`): input (transfer of each
  frame to the device), device (dense and compacted rounds, blocked on),
  collect (host: kept event codes out of each round, compaction indices),
  sort (host: per-pair sort of the int64 codes), pack (host: unpacking into
  the EVENT_DTYPE array). Blocking on every device call removes any overlap,
  so the phases add up to a little more than the plain call.
  """
  phases = {}
  for _ in range(repeats):
    sim = simulator.DVSSimulator(sensor, *frames.shape[1:])
    sim.reset(frames[0], times[0]).profile = {}
    sim.step(frames[1:], times[1:])
    for k, v in sim.profile.items():
      phases.setdefault(k, []).append(v)
  return {k: statistics.median(v) for k, v in phases.items()}


FLAGS = flags.FlagValues()
flags.DEFINE_bool("quick", False, "small sizes and few repeats: a smoke check",
                  flag_values=FLAGS)


def main(argv=None):
  cli.parse(FLAGS, argv, prog="benchmarks/bench_sim.py", doc=__doc__)
  args = FLAGS
  if args.quick:
    sizes, names, repeats, np_repeats = [(180, 320), (360, 640)], ["base"], 3, 1
  else:
    sizes = [(180, 320), (360, 640), (720, 1280)]
    names, repeats, np_repeats = ["base", "e1"], 7, 2
  times = np.arange(FRAMES, dtype=np.int64) * FRAME_US
  hist_name, hist_fn = _histogram_fn()
  print(f"DVS simulator, one 50 ms window ({FRAMES} frames at 200 Hz), "
        f"jax {jax.__version__} on {jax.devices()[0].platform}; "
        f"histogram: {hist_name}")
  print(f"{'size':>9} {'cfg':>4} {'events':>9} {'compile':>8} {'events s':>9}"
        f" {'hist s':>7} {'total s':>8} {'Mpix-fr/s':>9} {'Mev/s':>7}"
        f" {'numpy s':>8} {'speedup':>7}")
  for h, w in sizes:
    frames = texture_video(h, w)
    for name in names:
      sensor = sensors.get(name)
      t0 = time.perf_counter()
      ev = simulator.simulate(frames, times, sensor)
      hist_fn(ev, h, w)
      first = time.perf_counter() - t0
      ev, t_ev = _timed(lambda: simulator.simulate(frames, times, sensor),
                        repeats)
      _, t_hist = _timed(lambda: hist_fn(ev, h, w), repeats)
      ref, t_np = _timed(lambda: numpy_simulate(frames, times, sensor),
                         np_repeats)
      if not np.array_equal(np.sort(ev), np.sort(ref)):
        raise SystemExit(f"MISMATCH vs numpy at {h}x{w} {name}: "
                         f"{len(ev)} vs {len(ref)} events")
      total = t_ev + t_hist
      pix = h * w * (FRAMES - 1)
      print(f"{h:>4}x{w:<4} {name:>4} {len(ev):>9} {first - total:>8.3f} "
            f"{t_ev:>9.4f} {t_hist:>7.4f} {total:>8.4f} "
            f"{pix / t_ev / 1e6:>9.1f} {len(ev) / t_ev / 1e6:>7.2f} "
            f"{t_np:>8.3f} {t_np / t_ev:>6.1f}x")
    b = breakdown(frames, times, sensors.get(names[0]), repeats)
    print(f"          breakdown ({names[0]}): " + ", ".join(
        f"{k} {v * 1e3:.1f} ms" for k, v in b.items()) +
          "")


if __name__ == "__main__":
  main()
