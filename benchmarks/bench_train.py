"""Benchmark: training throughput (frames/s) and the data-loading share.

Runs the real jitted train step of `evdg.training.loop` (histograms +
augmentation + detector + SimOTA loss (+ H2) + clip + Adam) with the real
sampler and collate, on an in-memory source of random events and boxes at the
given resolution (so any resolution can be timed without building a dataset).

Rows: the default CPU config (RVT, E = 16, batch 4 x L 5) at the `small`
preset's 90x160 (datasets 1.6.0 and 1.7.0) and at 180x320 (the size of datasets up to
1.5.0, the row the speed targets refer to), and RVT-T / SSMS-S at
256x320 (same batch and L).

  ./run.sh bench train            # all rows, 6 timed steps each
  ./run.sh bench train --quick    # the default config, 2 timed steps
"""

from __future__ import annotations

import statistics
import time

from absl import flags
import jax
import numpy as np

from configs import joint
from data_pipeline import schema
from evdg.core import command_line as cli
from evdg.data import input_pipeline
from evdg.events.types import make_events
from evdg.models import detector
from evdg.training import optim
from evdg.training import runtime
from evdg.training import sharding
from evdg.training import state as train_state
from evdg.training import step as step_lib

ROWS = (("default (rvt cpu)", "", 90, 160),
        ("rvt cpu 180x320", "", 180, 320),
        ("rvt_t", "size=t", 256, 320),
        ("ssms_s", "backbone=ssms,size=s", 256, 320))


def synthetic_source(height, width, events_per_window=20_000, frames=12,
                     seed=0):
  """One sequence of random events (uniform in the window) and 2 boxes."""
  rng = np.random.default_rng(seed)
  exs = []
  for i in range(frames):
    t0 = i * 50_000
    t = np.sort(rng.integers(t0, t0 + 50_000, events_per_window))
    ev = make_events(t, rng.integers(0, width, t.size),
                     rng.integers(0, height, t.size),
                     rng.integers(0, 2, t.size))
    boxes = np.array([[0.2 * width, 0.4 * height, 0.2 * width, 0.15 * height],
                      [0.6 * width, 0.5 * height, 0.1 * width, 0.1 * height]])
    exs.append(schema.make_example(
        events=ev, boxes=boxes, labels=np.zeros(2), config="base", town=0,
        route=0, sequence_id="bench", frame_index=i, t_start_us=t0,
        t_end_us=t0 + 50_000, height=height, width=width))
  return input_pipeline.InMemorySource(exs)


def build_row(arg, height, width):
  """The real jitted train step of a row on synthetic data.

  Returns:
    (step, state, batches, mesh, config): the jitted step, its sharded
    initial state, the batch iterator and the mesh of `sharding.shard_batch`.
  """
  config = joint.get_config(arg)
  config.mixture.names, config.mixture.weights = "base", "1.0"
  tc = config.train
  src = synthetic_source(height, width)
  sampler = input_pipeline.MixtureSampler(src, ["base"], [1.0],
                                          tc.batch_size, tc.seq_len, "mixed")
  batches = input_pipeline.BatchIterator(src, sampler, config.data.max_boxes,
                                         config.data.min_events)
  model = detector.from_config(config.model)
  tx, schedule = optim.make_optimizer(config.optim, 1000)
  mesh = sharding.make_mesh()
  state = train_state.create_train_state(
      config, model, tx, jax.random.key_data(jax.random.key(0)), height,
      width)
  shardings = step_lib.state_shardings(state, mesh)
  state = jax.device_put(state, shardings)
  step = step_lib.jit_train_step(
      step_lib.make_train_step(config, model, tx, schedule, height, width),
      mesh, shardings)
  return step, state, batches, mesh, config


def time_row(arg, height, width, steps):
  step, state, batches, mesh, config = build_row(arg, height, width)
  tc = config.train
  t0 = time.perf_counter()
  _, b = next(batches)
  state, m = step(state, sharding.shard_batch(b, mesh))
  float(m["train/total_loss"])
  compile_s = time.perf_counter() - t0
  data, compute = [], []
  for _ in range(steps):
    t0 = time.perf_counter()
    _, b = next(batches)
    b = sharding.shard_batch(b, mesh)
    t1 = time.perf_counter()
    state, m = step(state, b)
    float(m["train/total_loss"])
    t2 = time.perf_counter()
    data.append(t1 - t0)
    compute.append(t2 - t1)
  per_step = statistics.median(np.add(data, compute))
  frames = tc.batch_size * tc.seq_len
  return {"compile_s": compile_s, "step_s": per_step,
          "frames_per_s": frames / per_step,
          "data_share": sum(data) / (sum(data) + sum(compute)),
          "batch": f"{tc.batch_size}x{tc.seq_len}"}


FLAGS = flags.FlagValues()
flags.DEFINE_bool("quick", False, "the first row, 2 steps", flag_values=FLAGS)
flags.DEFINE_integer("steps", 0, "timed steps (default 6, 2 with --quick)",
                     flag_values=FLAGS)


def main(argv=None):
  cli.parse(FLAGS, argv, prog="benchmarks/bench_train.py", doc=__doc__)
  args = FLAGS
  steps = args.steps or (2 if args.quick else 6)
  rows = ROWS[:1] if args.quick else ROWS
  print(f"jax {jax.__version__} on {jax.devices()[0].platform}, median of "
        f"{steps} steps after the compiling one, allocator "
        f"{runtime.active_allocator()}")
  for name, arg, h, w in rows:
    r = time_row(arg, h, w, steps)
    print(f"{name:>18} {h}x{w} B x L {r['batch']}: {r['step_s'] * 1e3:8.0f} "
          f"ms/step  {r['frames_per_s']:6.1f} frames/s  data "
          f"{100 * r['data_share']:4.1f} %  (first step incl. compile "
          f"{r['compile_s']:.1f} s)", flush=True)


if __name__ == "__main__":
  main()
