"""A/B: the whole training step with and without materialised loss targets.

`evdg.training.losses.yolox_loss` computes its [N, M] targets (boxes after the
augmentation, validity, labels) once before the SimOTA assignment
(`MATERIALIZE_TARGETS`). Without it XLA:CPU fuses the augmentation's box
arithmetic into every [N, M, A] cost fusion and recomputes it per anchor.
This compiles the real step of a `bench_train` row both ways, checks that
the first step's losses are bit-identical, then times the two alternately
(same batch, same sitting) and prints the medians and their ratio.

  ./run.sh bench loss_targets                  # the default CPU row
  ./run.sh bench loss_targets --row=rvt_t --repeats=7
"""

from __future__ import annotations

import time

from absl import flags
import jax
import numpy as np

from benchmarks import bench_profile_step
from evdg.core import command_line as cli
from evdg.training import losses
from evdg.training import runtime
from evdg.training import sharding

FLAGS = flags.FlagValues()
flags.DEFINE_enum("row", "default", sorted(bench_profile_step.ROWS),
                  "bench_train row", flag_values=FLAGS)
flags.DEFINE_integer("repeats", 5, "timed steps per variant",
                     flag_values=FLAGS)


def _compiled(materialize: bool, row: str):
  """(step, state after one step, batch, first-step metrics) of a variant."""
  losses.MATERIALIZE_TARGETS = materialize
  try:
    step, state, batches, mesh = bench_profile_step.build(row)
    _, b = next(batches)
    batch = sharding.shard_batch(b, mesh)
    state, m = step(state, batch)  # compiles with the flag as set now
    jax.block_until_ready(m)
  finally:
    losses.MATERIALIZE_TARGETS = True
  return [step, state, batch, {k: float(v) for k, v in m.items()}]


def main(argv=None):
  cli.parse(FLAGS, argv, prog="benchmarks/bench_loss_targets.py",
            doc=__doc__)
  print(f"jax {jax.__version__}, row {FLAGS.row}, allocator "
        f"{runtime.active_allocator()}")
  runs = {name: _compiled(flag, FLAGS.row)
          for name, flag in (("fused", False), ("materialised", True))}
  keys = [k for k in runs["fused"][3] if "loss" in k]
  same = all(runs["fused"][3][k] == runs["materialised"][3][k] for k in keys)
  print("first-step losses identical:", same,
        {k: runs["materialised"][3][k] for k in keys})
  times = {name: [] for name in runs}
  for _ in range(FLAGS.repeats):
    for name, run in runs.items():  # alternate: both see the same noise
      step, state, batch, _ = run
      t0 = time.perf_counter()
      state, m = step(state, batch)
      jax.block_until_ready(m)
      times[name].append(time.perf_counter() - t0)
      run[1] = state
  for name, ts in times.items():
    print(f"{name:13s} median {np.median(ts) * 1e3:7.0f} ms  "
          f"{[round(t * 1e3) for t in ts]}")
  print(f"speed-up (median fused / median materialised): "
        f"{np.median(times['fused']) / np.median(times['materialised']):.2f}x")
  if not same:
    raise SystemExit("the two variants' losses differ")


if __name__ == "__main__":
  main()
