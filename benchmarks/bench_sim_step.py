"""Benchmark: DVS simulation inside jit (`sim_histogram`) against the step.

What a training step would add if it simulated its own input: B rows x L
windows of the default CPU run (4 x 3, 50 ms windows of 5 frames at
100 Hz), each row its own training sequence and sensor setting (base, e1,
e3 and an asymmetric 0.3 / 0.6, 2 ms one), straight to stacked histograms.

Input: --sequences training sequences of the preset rendered by the world
(`small`: a standing camera, 360x640 sensor pixels binned 4x4 to 90x160;
~1 s each), spread over the split (its towns and weathers: dusk and night
add read noise, so about half their pixels change every frame, against
0.1-10 % in daylight). Each of --batches batches draws B distinct
sequences and a start window; its frames are given as per-frame changes
of all rows together (`batch_deltas`, padded as a training batch is:
`change_bucket` of the largest count, at least 2^16).

Rows printed (medians of --repeats rounds after a compiling call per
shape; each round times every batch, the per-row layout and one training
step in turn, so that the machine's drift reaches them alike; wall time
and process CPU time, which other jobs on the machine inflate less):
  batches    `simulate_rows` over the drawn batches: per batch its
             padding and time, then the mean (what a run pays on average)
  per row    the first batch with each row's changes padded to the
             largest row's (`simulate_batch`) instead of one list
  step       the default training step on synthetic events
             (`bench_train.build_row`: the batch fetch and the step), and
             the ratio mean simulation / step (the budget: <= 0.25).
Every batch's histograms are checked against the host simulator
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
from configs import joint
from data_pipeline import generate
from data_pipeline import presets
from evdg.core import command_line as cli
from evdg.core import sensors
from evdg.data import input_pipeline
from evdg.events import histogram
from evdg.events import sim_histogram as sh
from evdg.events import simulator
from evdg.training import runtime
from evdg.training import sharding

SETTINGS = ("base", "e1", "e3",
            {"name": "asym", "pos_threshold": 0.3, "neg_threshold": 0.6,
             "refractory_us": 2000.0, "fov_deg": 90.0})

FLAGS = flags.FlagValues()
flags.DEFINE_bool("quick", False, "smoke preset, 2 repeats", flag_values=FLAGS)
flags.DEFINE_integer("repeats", 7, "timed rounds (each: every batch and one "
                     "training step)", flag_values=FLAGS)
flags.DEFINE_integer("batch", 4, "rows B", flag_values=FLAGS)
flags.DEFINE_integer("windows", 0, "windows per row L (0: the default "
                     "training config's seq_len)", flag_values=FLAGS)
flags.DEFINE_integer("sequences", 12, "training sequences rendered, spread "
                     "over the split", flag_values=FLAGS)
flags.DEFINE_integer("batches", 6, "batches drawn from them",
                     flag_values=FLAGS)
flags.DEFINE_integer("seed", 0, "seed of the batch draws", flag_values=FLAGS)


def render(preset: presets.Preset, position: int = 0
           ) -> tuple[np.ndarray, np.ndarray]:
  """uint8 [T, Hs, Ws] gray frames and int64 [T] times (µs) of training
  sequence `position` at 90 deg, as the build's simulators consume them."""
  town, route = preset.sequences("train")[position]
  chunks = []

  class Sink:
    def add(self, gray, times):
      chunks.append((np.asarray(gray).copy(), np.asarray(times).copy()))

  generate.produce_group(preset, town, route, [], frames=Sink(), fov_deg=90.0)
  return (np.concatenate([c[0] for c in chunks]),
          np.concatenate([c[1] for c in chunks]))


def host_histograms(gray, times, sensor, preset, windows, first=0):
  """The host path for one row: events, binned, windowed, histogrammed;
  windows [first, first + windows) of a sequence simulated from its
  start."""
  s = sensors.get(sensor)
  sim = simulator.DVSSimulator(s, preset.sensor_height, preset.sensor_width)
  sim.reset(simulator.log_intensity(gray[0], s.log_eps), int(times[0]))
  p, out, buf = preset.substeps, [], None
  for k in range(first + windows):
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
  return np.stack(out[first:])


def _time_once(fn):
  """(wall, process CPU) seconds of one call of fn, until its result is
  ready."""
  t0, c0 = time.perf_counter(), time.process_time()
  jax.block_until_ready(fn())
  return time.perf_counter() - t0, time.process_time() - c0


class _Step:
  """The default training step on synthetic events (`bench_train.
  build_row`), one call at a time: the batch fetch and the step, as
  `bench_train.time_row` times them."""

  def __init__(self):
    self.step, self.state, self.batches, self.mesh, _ = bench_train.build_row(
        "", 90, 160)
    jax.block_until_ready(self())  # compiles and runs once

  def __call__(self):
    _, b = next(self.batches)
    self.state, m = self.step(self.state, sharding.shard_batch(b, self.mesh))
    return m["train/total_loss"]


def _inputs(gray, times, first, wn, p):
  """(idx, val, rel, n): the changes of windows [first, first + wn) as
  [Wn, P, n_max] arrays, their int32 times from the sequence start, and the
  largest change count."""
  a, b = first * p, (first + wn) * p
  idx, val, n = sh.frame_deltas(gray[a:b + 1])
  rel = (times[a + 1:b + 1] - times[0]).astype(np.int32).reshape(wn, p)
  return (idx.reshape(wn, p, -1), val.reshape(wn, p, -1), rel,
          int(n.max()))


def _pad(a, size, fill):
  out = np.full(a.shape[:-1] + (size,), fill, a.dtype)
  out[..., :a.shape[-1]] = a
  return out


def main(argv=None):
  cli.parse(FLAGS, argv, prog="benchmarks/bench_sim_step.py", doc=__doc__)
  a = FLAGS
  preset = presets.get("smoke" if a.quick else "small")
  repeats = 2 if a.quick else a.repeats
  b, p = a.batch, preset.substeps
  wn = a.windows or joint.get_config("").train.seq_len
  print(f"jax {jax.__version__} on {jax.devices()[0].platform}, allocator "
        f"{runtime.active_allocator()}; preset {preset.name}: sensor "
        f"{preset.sensor_height}x{preset.sensor_width} -> "
        f"{preset.height}x{preset.width}, {p} frames per window; B x L = "
        f"{b} x {wn}; medians of {repeats}", flush=True)
  n_train = len(preset.sequences("train"))
  n_seq = max(b, min(a.sequences, n_train))
  positions = np.linspace(0, n_train - 1, n_seq).round().astype(int)
  t0 = time.perf_counter()
  seqs = {int(q): render(preset, int(q)) for q in positions}
  print(f"rendered {len(seqs)} of {n_train} training sequences in "
        f"{time.perf_counter() - t0:.1f} s; changed pixels per frame "
        "(median): " + ", ".join(
            f"#{q} {int(np.median(sh.frame_deltas(g)[2]))}"
            for q, (g, _) in seqs.items()), flush=True)
  table = jnp.asarray(sh.log_table())
  static = dict(sensor_width=preset.sensor_width, window_us=preset.window_us,
                scale=preset.sensor_scale)
  run_map = jax.jit(functools.partial(sh.simulate_rows, **static))
  prime = jax.jit(functools.partial(sh.simulate_windows, **static))
  init = jax.jit(functools.partial(sh.init_state, height=preset.height,
                                   width=preset.width))
  settings = sh.stack_settings([SETTINGS[r % len(SETTINGS)]
                                for r in range(b)])
  rng = np.random.default_rng(a.seed)
  cases, first_batch = [], None
  for k in range(a.batches):
    pick = rng.choice(positions, b, replace=False)
    rows, states = [], []
    for r, q in enumerate(pick):
      gray, times = seqs[int(q)]
      n_win = (gray.shape[0] - 1) // p
      first = int(rng.integers(n_win - wn + 1))
      a_, b_ = first * p, (first + wn) * p
      rows.append((int(q), first, gray[a_:b_ + 1],
                   (times[a_ + 1:b_ + 1] - times[0]).astype(np.int32)
                   .reshape(wn, p)))
      # The row's state at its first window: the sequence simulated from
      # its start (a stream row's carried state), not timed.
      st = init(jnp.asarray(gray[0]), table)
      for w in range(first):  # a window at a time: few compiled shapes
        i0, v0, t0_, n0 = _inputs(gray, times, w, 1, p)
        m0 = 1 << max(12, (n0 - 1).bit_length())
        _, st = prime(st, jnp.asarray(_pad(i0, m0, gray[0].size)),
                      jnp.asarray(_pad(v0, m0, 0)), jnp.asarray(t0_),
                      jax.tree.map(lambda x, r=r: x[r], settings), table)
      states.append(st)
    # All rows' changes in one list per frame (`batch_deltas`), padded as
    # a training batch is (`change_bucket`, at least 2^16).
    _, _, n = sh.batch_deltas([row[2] for row in rows])
    size = sh.change_bucket(int(n.max()), input_pipeline.MIN_CHANGES)
    idx, val, _ = sh.batch_deltas([row[2] for row in rows], size)
    i_b = jnp.asarray(idx.reshape(wn, p, size))
    v_b = jnp.asarray(val.reshape(wn, p, size))
    t_b = jnp.asarray(np.stack([row[3] for row in rows]))
    states = jax.tree.map(lambda *x: jnp.stack(x), *states)
    hist, _ = run_map(states, i_b, v_b, t_b, settings, table)
    for r, (q, first, *_) in enumerate(rows):
      gray, times = seqs[q]
      want = host_histograms(gray, times, SETTINGS[r % len(SETTINGS)],
                             preset, wn, first)
      if not np.array_equal(np.asarray(hist[r]), want):
        raise AssertionError(f"batch {k} row {r}: histograms differ from "
                             "the host path")
    label = (f"batch {k}: sequences {[row[0] for row in rows]}, padded to "
             f"{size} changes per frame (the rows together, largest "
             f"{int(n.max())}), events per window "
             f"{int(np.asarray(hist, np.int64).sum()) // (b * wn)}")
    cases.append((label, functools.partial(run_map, states, i_b, v_b, t_b,
                                           settings, table)))
    if first_batch is None:
      first_batch = (states, rows, t_b)
  # The first batch with each row's changes padded to the largest row's
  # (`simulate_batch`): what one list per row would cost.
  states, rows, t_b = first_batch
  per_row = [sh.frame_deltas(row[2]) for row in rows]
  m_row = 1 << max(12, (max(int(d[2].max()) for d in per_row) - 1)
                   .bit_length())
  n_pix = preset.sensor_height * preset.sensor_width
  i_r = jnp.asarray(np.stack([_pad(d[0], m_row, n_pix).reshape(wn, p, m_row)
                              for d in per_row]))
  v_r = jnp.asarray(np.stack([_pad(d[1], m_row, 0).reshape(wn, p, m_row)
                              for d in per_row]))
  per = jax.jit(functools.partial(sh.simulate_batch, **static))
  per_call = functools.partial(per, states, i_r, v_r, t_b, settings, table)
  jax.block_until_ready(per_call())  # compiles
  step = _Step()
  # Rounds of every batch, the per-row layout and one training step, so
  # that the machine's drift (its speed moves by +-30 % over minutes)
  # reaches the simulation and the step alike.
  calls = [fn for _, fn in cases] + [per_call, step]
  samples = [[] for _ in calls]
  for fn in calls:  # one untimed round: every buffer allocated once
    jax.block_until_ready(fn())
  for _ in range(repeats):
    for fn, got in zip(calls, samples):
      got.append(_time_once(fn))
  med = [tuple(statistics.median(x[i] for x in got) for i in range(2))
         for got in samples]
  for (label, _), (wall, cpu) in zip(cases, med):
    print(f"  {label}: {wall * 1e3:7.1f} ms wall, {cpu * 1e3:7.1f} ms CPU")
  batch_walls = [wall for wall, _ in med[:len(cases)]]
  mean = statistics.mean(batch_walls)
  print(f" batches: mean {mean * 1e3:.1f} ms, median "
        f"{statistics.median(batch_walls) * 1e3:.1f} ms over {a.batches} "
        "(histograms equal the host simulator's in every batch)")
  wall, cpu = med[-2]
  print(f" per row: {wall * 1e3:7.1f} ms wall, {cpu * 1e3:7.1f} ms CPU "
        f"(batch 0 with each row padded to {m_row}: {b * m_row} entries per "
        f"frame; {batch_walls[0] * 1e3:.1f} ms as one list)")
  step_s = med[-1][0]
  print(f"    step: {step_s * 1e3:8.1f} ms (default training step, B x L "
        f"{a.batch}x{wn}, 90x160, synthetic events; timed in the same "
        "rounds)")
  print(f"simulation / step: {mean / step_s:.3f} (mean over the batches; "
        "budget 0.25)")


if __name__ == "__main__":
  main()
