"""Benchmark: DVS simulation inside jit (`sim_histogram`) against the step.

What a training step would add if it simulated its own input: B rows x L
windows of the default CPU run (4 x 5, 50 ms windows of 5 frames at
100 Hz), each row with its own sensor setting (base, e1, e3 and an
asymmetric 0.3 / 0.6, 2 ms one), straight to stacked histograms.

Input: one sequence of the preset rendered by the world (`small`: a
standing camera, 360x640 sensor pixels binned 4x4 to 90x160; ~30 s to
render), its frames given as per-frame changes (`frame_deltas`, padded to
the largest change count of the chunk rounded up to a multiple of 4096).

Rows printed (medians of --repeats after a compiling call; wall time and
process CPU time, which other jobs on the machine inflate less):
  map        `simulate_batch` (rows one after the other: the library's)
  vmap       the rows vectorised (every row's crossing loop runs as long
             as the slowest row's)
  one row    a single row (what one stream row costs)
  step       the default training step on synthetic events
             (`bench_train.time_row`), measured in the same run, and the
             ratio simulation / step (the issue's budget: <= 0.25).
The first row's histograms are checked against the host simulator
(`DVSSimulator` + `stacked_histogram`) before timing.

  ./run.sh bench sim_step            # small preset
  ./run.sh bench sim_step --quick    # smoke preset (90x160, scale 1), 2 repeats
"""

from __future__ import annotations

import functools
import statistics
import time

from absl import flags
import jax
import jax.numpy as jnp
import numpy as np

from benchmarks import bench_train
from data_pipeline import generate
from data_pipeline import presets
from evdg import cli
from evdg import runtime
from evdg import sensors
from evdg.events import histogram
from evdg.events import sim_histogram as sh
from evdg.events import simulator

SETTINGS = ("base", "e1", "e3",
            {"name": "asym", "pos_threshold": 0.3, "neg_threshold": 0.6,
             "refractory_us": 2000.0, "fov_deg": 90.0})

FLAGS = flags.FlagValues()
flags.DEFINE_bool("quick", False, "smoke preset, 2 repeats", flag_values=FLAGS)
flags.DEFINE_integer("repeats", 5, "timed calls per row", flag_values=FLAGS)
flags.DEFINE_integer("batch", 4, "rows B", flag_values=FLAGS)
flags.DEFINE_integer("windows", 5, "windows per row L", flag_values=FLAGS)
flags.DEFINE_integer("step_repeats", 4, "timed training steps",
                     flag_values=FLAGS)


def render(preset: presets.Preset) -> tuple[np.ndarray, np.ndarray]:
  """uint8 [T, Hs, Ws] gray frames and int64 [T] times (µs) of the first
  training sequence at 90 deg, as the build's simulators consume them."""
  town, route = preset.sequences("train")[0]
  chunks = []

  class Sink:
    def add(self, gray, times):
      chunks.append((np.asarray(gray).copy(), np.asarray(times).copy()))

  generate.produce_group(preset, town, route, [], frames=Sink(), fov_deg=90.0)
  return (np.concatenate([c[0] for c in chunks]),
          np.concatenate([c[1] for c in chunks]))


def host_histograms(gray, times, sensor, preset, windows):
  """The host path for one row: events, binned, windowed, histogrammed."""
  s = sensors.get(sensor)
  sim = simulator.DVSSimulator(s, preset.sensor_height, preset.sensor_width)
  sim.reset(simulator.log_intensity(gray[0], s.log_eps), int(times[0]))
  p, out, buf = preset.substeps, [], None
  for k in range(windows):
    sl = slice(1 + k * p, 1 + (k + 1) * p)
    ev = generate.bin_events(
        sim.step(simulator.log_intensity(gray[sl], s.log_eps), times[sl]),
        preset.sensor_scale)
    buf = ev if buf is None else np.concatenate([buf, ev])
    t_end = int(times[sl][-1])
    i0, i1 = np.searchsorted(buf["t"], [t_end - preset.window_us, t_end])
    window, buf = buf[i0:i1], buf[i1:]
    out.append(histogram.stacked_histogram(
        window, preset.height, preset.width, t_end - preset.window_us,
        t_end))
  return np.stack(out)


def _timed(fn, repeats):
  jax.block_until_ready(fn())
  wall, cpu = [], []
  for _ in range(repeats):
    t0, c0 = time.perf_counter(), time.process_time()
    jax.block_until_ready(fn())
    wall.append(time.perf_counter() - t0)
    cpu.append(time.process_time() - c0)
  return statistics.median(wall), statistics.median(cpu)


def main(argv=None):
  cli.parse(FLAGS, argv, prog="benchmarks/bench_sim_step.py", doc=__doc__)
  a = FLAGS
  preset = presets.get("smoke" if a.quick else "small")
  repeats = 2 if a.quick else a.repeats
  b, wn, p = a.batch, a.windows, preset.substeps
  print(f"jax {jax.__version__} on {jax.devices()[0].platform}, allocator "
        f"{runtime.active_allocator()}; preset {preset.name}: sensor "
        f"{preset.sensor_height}x{preset.sensor_width} -> "
        f"{preset.height}x{preset.width}, {p} frames per window; B x L = "
        f"{b} x {wn}; medians of {repeats}", flush=True)
  t0 = time.perf_counter()
  gray, times = render(preset)
  print(f"rendered {gray.shape[0]} frames in {time.perf_counter() - t0:.1f} s",
        flush=True)
  gray, times = gray[:1 + wn * p], times[:1 + wn * p]
  _, _, n = sh.frame_deltas(gray)
  size = int(-(-int(n.max()) // 4096) * 4096)
  idx, val, _ = sh.frame_deltas(gray, size)
  print(f"changed pixels per frame: median {int(np.median(n))} "
        f"({100 * np.median(n) / gray[0].size:.1f} %), max {int(n.max())}, "
        f"padded to {size}", flush=True)
  table = jnp.asarray(sh.log_table())
  rel = (times[1:] - times[0]).astype(np.int32).reshape(wn, p)
  rows = lambda x: jnp.asarray(np.broadcast_to(x, (b,) + x.shape))
  i_b = rows(idx.reshape(wn, p, size))
  v_b = rows(val.reshape(wn, p, size))
  t_b = rows(rel)
  settings = sh.stack_settings([SETTINGS[r % len(SETTINGS)]
                                for r in range(b)])
  one = sh.init_state(jnp.asarray(gray[0]), table, height=preset.height,
                      width=preset.width)
  states = jax.tree.map(lambda x: jnp.stack([x] * b), one)
  static = dict(sensor_width=preset.sensor_width, window_us=preset.window_us,
                scale=preset.sensor_scale)
  run_map = jax.jit(functools.partial(sh.simulate_batch, **static))
  hist, _ = run_map(states, i_b, v_b, t_b, settings, table)
  for r in range(min(b, len(SETTINGS))):
    want = host_histograms(gray, times, SETTINGS[r], preset, wn)
    if not np.array_equal(np.asarray(hist[r]), want):
      raise AssertionError(f"row {r}: histograms differ from the host path")
  print(f"histograms equal the host simulator's for {min(b, len(SETTINGS))} "
        f"settings; events per window (clipped counts) "
        f"{int(np.asarray(hist, np.int64).sum()) // (b * wn)}", flush=True)

  vm = jax.jit(jax.vmap(functools.partial(sh.simulate_windows, **static),
                        in_axes=(0, 0, 0, 0, 0, None)))
  single = jax.jit(functools.partial(sh.simulate_windows, **static))
  first = jax.tree.map(lambda x: x[0], settings)
  results = {}
  for name, fn in (
      ("map", lambda: run_map(states, i_b, v_b, t_b, settings, table)),
      ("vmap", lambda: vm(states, i_b, v_b, t_b, settings, table)),
      ("one row", lambda: single(one, i_b[0], v_b[0], t_b[0], first,
                                 table))):
    wall, cpu = _timed(fn, repeats)
    results[name] = wall
    per = b * wn if name != "one row" else wn
    print(f"{name:>8}: {wall * 1e3:8.1f} ms wall, {cpu * 1e3:8.1f} ms CPU "
          f"({wall * 1e3 / per:.1f} ms per window)", flush=True)
  step = bench_train.time_row("", 90, 160, 2 if a.quick else a.step_repeats)
  print(f"    step: {step['step_s'] * 1e3:8.1f} ms (default training step, "
        f"B x L {step['batch']}, 90x160)")
  print(f"simulation / step: {results['map'] / step['step_s']:.2f} "
        f"(budget 0.25)")


if __name__ == "__main__":
  main()
