"""Benchmark: saving and restoring a train state (evdg.training.checkpoint).

The train states of the default CPU model (`configs/joint.py`) and of
RVT-B (`:paper`'s model) at the default input size, saved and restored
by `evdg.training.checkpoint.Checkpointer` (packed: one array per dtype) and, in
the same run, as orbax's own tree of one array per leaf (what evdg wrote
before the packing). Medians over repeats, seconds; the restored states
are checked to equal the saved ones. Files go to a temporary folder that
is removed at the end.

  ./run.sh bench checkpoint
  ./run.sh bench checkpoint --repeats=5
"""

from __future__ import annotations

import statistics
import tempfile
import time

from absl import flags
import jax
import numpy as np
import orbax.checkpoint as ocp

from configs import joint
from data_pipeline import presets
from evdg.core import command_line as cli
from evdg.models import detector
from evdg.training import checkpoint as ckpt_lib
from evdg.training import optim
from evdg.training import state as train_state

FLAGS = flags.FlagValues()
flags.DEFINE_integer("repeats", 3, "saves and restores per row",
                     flag_values=FLAGS)


def _state(arg: str):
  config = joint.get_config(arg)
  model = detector.from_config(config.model)
  tx, _ = optim.make_optimizer(config.optim, 1000)
  p = presets.get(config.data.preset)  # its stream states: [B, H, W] maps
  return train_state.create_train_state(
      config, model, tx, jax.random.key_data(jax.random.key(0)), p.height,
      p.width)


def _times(save, restore, repeats):
  s, r = [], []
  for k in range(repeats):
    t0 = time.perf_counter()
    save(k)
    s.append(time.perf_counter() - t0)
    t0 = time.perf_counter()
    out = restore(k)
    r.append(time.perf_counter() - t0)
  return statistics.median(s), statistics.median(r), out


def main(argv=None):
  cli.parse(FLAGS, argv, prog="benchmarks/bench_checkpoint.py", doc=__doc__)
  print(f"jax {jax.__version__}, orbax-checkpoint "
        f"{getattr(ocp, '__version__', '?')}, {FLAGS.repeats} repeats")
  print(f"{'state':<10} {'leaves':>6} {'MB':>6} | {'packed save':>11} "
        f"{'restore':>7} | {'per-leaf save':>13} {'restore':>7} | ratio")
  for name, arg in (("default", ""), ("rvt_b", "paper")):
    state = _state(arg)
    leaves = jax.tree.leaves(state)
    mb = sum(x.nbytes for x in leaves) / 1e6
    with tempfile.TemporaryDirectory() as tmp:
      ck = ckpt_lib.Checkpointer(f"{tmp}/packed", keep=2)
      ps, pr, got = _times(lambda k: ck.save(k, state, {}),
                           lambda k: ck.restore(k, state)[0], FLAGS.repeats)
      ck.close()
      jax.tree.map(np.testing.assert_array_equal, got, state)
      mgr = ocp.CheckpointManager(f"{tmp}/leaves")
      abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, state)

      def save_leaves(k):
        mgr.save(k, args=ocp.args.StandardSave(state), force=True)
        mgr.wait_until_finished()

      ls, lr, got = _times(save_leaves, lambda k: mgr.restore(
          k, args=ocp.args.StandardRestore(abstract)), FLAGS.repeats)
      mgr.close()
      jax.tree.map(np.testing.assert_array_equal, got, state)
    print(f"{name:<10} {len(leaves):>6} {mb:6.1f} | {ps:10.2f}s {pr:6.2f}s "
          f"| {ls:12.2f}s {lr:6.2f}s | save x{ls / ps:.1f}, restore "
          f"x{lr / pr:.1f}")


if __name__ == "__main__":
  main()
