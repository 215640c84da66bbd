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
  ./run.sh bench train --json     # stored events against in-step simulation

--json times whole training runs instead (`python -m evdg.main`, the default
CPU model on `--preset`'s data, `small` by default, its training
configurations built with kept frames if missing): the joint run on stored
events and the randomized run that simulates its input in the step
(`in_step`), in alternating rounds so that the machine's drift reaches
both alike. Each
run's frames/s is its own `perf/frames_per_s` (after the compiling step).
It prints, last, {"joint_frames_per_s", "in_step_frames_per_s", "ratio",
"step_ms": {"joint", "in_step"}, "rounds", "steps"} (medians over rounds).
`--runs=in_step,codesign,codesign_every1` times the co-design runs (the
sensor updated every 4th step, and every step) against the in-step one
instead: "<run>_frames_per_s" and "<run>_step_ratio" (its step time over
the in-step one's).
"""

from __future__ import annotations

import statistics
import time
from typing import Any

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


LOOP_RUNS = {
    "joint": ["configs/joint.py:preset={preset}"],
    "in_step": ["configs/randomized.py:preset={preset},in_step",
                "--config.randomize.validate_on=base"],
    # The co-designed sensor moving from the first step: every 4th step
    # (the default) and every step.
    "codesign": ["configs/codesign.py:preset={preset}",
                 "--config.randomize.validate_on=base",
                 "--config.codesign.start_fraction=0"],
    "codesign_every1": ["configs/codesign.py:preset={preset}",
                        "--config.randomize.validate_on=base",
                        "--config.codesign.start_fraction=0",
                        "--config.codesign.every=1"],
}
DEFAULT_RUNS = "joint,in_step"


def loop_runs(steps: int, rounds: int, data_dir: str | None,
              preset: str = "small", log=print,
              runs: str = DEFAULT_RUNS) -> dict[str, Any]:
  """Times the training runs named in `runs` (keys of LOOP_RUNS), `rounds`
  times each in alternation, `steps` steps a run; returns the --json
  record."""
  names = [n.strip() for n in runs.split(",") if n.strip()]
  unknown = sorted(set(names) - set(LOOP_RUNS))
  if unknown or not names:
    raise ValueError(f"--runs={runs!r}: choose from {', '.join(LOOP_RUNS)}")
  import json  # pylint: disable=g-import-not-at-top
  import os  # pylint: disable=g-import-not-at-top
  import subprocess  # pylint: disable=g-import-not-at-top
  import sys  # pylint: disable=g-import-not-at-top
  import tempfile  # pylint: disable=g-import-not-at-top
  from data_pipeline import generate  # pylint: disable=g-import-not-at-top
  from evdg.core import sensors  # pylint: disable=g-import-not-at-top
  from data_pipeline import layout  # pylint: disable=g-import-not-at-top
  data_dir = os.path.abspath(data_dir or layout.default_data_dir())
  generate.run(preset, list(sensors.TRAIN_SET), data_dir, progress=False,
               keep_frames=True)
  fps: dict[str, list[float]] = {k: [] for k in names}
  batch = None
  with tempfile.TemporaryDirectory() as tmp:
    for r in range(rounds):
      for name in names:
        args = LOOP_RUNS[name]
        wd = os.path.join(tmp, f"{name}_{r}")
        cmd = [sys.executable, "-m", "evdg.main",
               f"--config={args[0].format(preset=preset)}",
               *args[1:], f"--workdir={wd}", f"--config.train.steps={steps}",
               f"--config.data.data_dir={data_dir}",
               "--config.data.build_if_missing=false",
               "--config.train.eval_every=0", "--config.eval.at_end=false",
               f"--config.train.checkpoint_every={steps}",
               f"--config.train.log_every={steps}", "--config.progress=false"]
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
        with open(os.path.join(wd, "metrics.jsonl")) as f:
          last = [json.loads(line) for line in f][-1]
        with open(os.path.join(wd, "config.json")) as f:
          tc = json.load(f)["train"]
        batch = tc["batch_size"] * tc["seq_len"]
        fps[name].append(last["perf/frames_per_s"])
        log(f"round {r + 1}/{rounds} {name:>15}: "
            f"{fps[name][-1]:6.1f} frames/s", flush=True)
  med = {k: statistics.median(v) for k, v in fps.items()}
  rec = {f"{k}_frames_per_s": v for k, v in med.items()}
  if "joint" in med and "in_step" in med:
    rec["ratio"] = med["in_step"] / med["joint"]
  for k in ("codesign", "codesign_every1"):
    if k in med and "in_step" in med:
      # A co-design step against the exact in-step one.
      rec[f"{k}_step_ratio"] = med["in_step"] / med[k]
  return {**rec,
          "step_ms": {k: 1e3 * batch / v for k, v in med.items()},
          "rounds": rounds, "steps": steps, "preset": preset,
          "allocator": runtime.active_allocator(),
          "all_frames_per_s": fps}


FLAGS = flags.FlagValues()
flags.DEFINE_bool("quick", False, "the first row, 2 steps", flag_values=FLAGS)
flags.DEFINE_integer("steps", 0, "timed steps (default 6, 2 with --quick; "
                     "with --json: steps per run, default 150)",
                     flag_values=FLAGS)
flags.DEFINE_bool("json", False, "time the joint and in-step training runs "
                  "instead; print their JSON record last", flag_values=FLAGS)
flags.DEFINE_integer("rounds", 2, "with --json: runs of each kind",
                     flag_values=FLAGS)
flags.DEFINE_string("preset", "small", "with --json: the dataset preset",
                    flag_values=FLAGS)
flags.DEFINE_string("runs", DEFAULT_RUNS, "with --json: the runs timed, of "
                    + ", ".join(LOOP_RUNS), flag_values=FLAGS)
cli.define_data_dir(FLAGS)


def main(argv=None):
  cli.parse(FLAGS, argv, prog="benchmarks/bench_train.py", doc=__doc__)
  args = FLAGS
  if args.json:
    import json  # pylint: disable=g-import-not-at-top
    rec = loop_runs(args.steps or 150, args.rounds, args.data_dir,
                    args.preset, runs=args.runs)
    print(json.dumps(rec))
    return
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
