"""One process of the 2-process checks in tests/test_distributed.py.

  python tests/multiprocess_worker.py ADDRESS NUM_PROCESSES PROCESS_ID WORKDIR

Joins the job through `evdg.training.sharding.initialize_distributed` (gloo on
CPU, one CPU device per process), exercises the multi-process helpers and a
checkpoint round trip through the shared WORKDIR, and prints one JSON line of
what it saw. Not collected by pytest (no test_ prefix).
"""

import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(
    __file__))))

import jax  # pylint: disable=g-import-not-at-top
import jax.numpy as jnp  # pylint: disable=g-import-not-at-top
import numpy as np  # pylint: disable=g-import-not-at-top

from evdg.training import sharding  # pylint: disable=g-import-not-at-top


def main(address, num_processes, process_id, workdir):
  jax.config.update("jax_platforms", "cpu")
  assert sharding.initialize_distributed(
      "", address, int(num_processes), int(process_id))
  from evdg.training import checkpoint as ckpt_lib  # pylint: disable=g-import-not-at-top
  n, me = jax.process_count(), jax.process_index()
  mesh = sharding.make_mesh()
  batch_size = 2 * len(jax.devices())
  lo, hi = sharding.process_rows(batch_size, mesh)
  # Each process supplies only its rows; the global batch must be rows
  # 0..B-1 in order, whoever supplied them.
  local = {"x": np.arange(lo, hi, dtype=np.float32)[:, None] * np.ones(
      (1, 3), np.float32)}
  glob = sharding.shard_batch(local, mesh, batch_size)
  total = jax.jit(lambda b: jnp.sum(b["x"][:, 0] * (1 + jnp.arange(
      batch_size))), out_shardings=sharding.replicated(mesh))(glob)
  # A value whose float32 rounding would show: must come back bit-exact.
  exact = np.asarray([1 / 3 + me, np.nan], np.float64)
  gathered = sharding.process_allgather_f64(exact)
  # Host-built state onto the mesh and back to a host copy.
  rep, bat = sharding.replicated(mesh), sharding.batch_sharded(mesh)
  tree = {"w": np.arange(6, dtype=np.float32).reshape(2, 3),
          "rows": np.arange(batch_size * 2, dtype=np.float32).reshape(
              batch_size, 2)}
  placed = sharding.put_global(tree, {"w": rep, "rows": bat})
  host_w = sharding.host_local({"w": placed["w"]})["w"]
  # Checkpoints: saved by all, best.json by process 0, restored by all.
  ck = ckpt_lib.Checkpointer(workdir, keep=2)
  ck.save(1, placed, {"sampler": {"step": 1}}, metrics={"val/AP": 0.5})
  best = ck.resolve("best")  # right after the save: the barrier's job
  abstract = jax.tree.map(lambda x: jax.ShapeDtypeStruct(
      x.shape, x.dtype, sharding=x.sharding), placed)
  step, restored, meta = ck.restore_latest(abstract)
  ck.close()
  mine = lambda a: [np.asarray(s.data).tolist() for s in a.addressable_shards]
  print(json.dumps({
      "process": me, "count": n, "devices": len(jax.devices()),
      "rows": [lo, hi], "total": float(total),
      "max": sharding.process_max(10 * (me + 1)),
      "gathered": [[float(v).hex() for v in row] for row in gathered],
      "host_w": host_w.tolist(), "best": best, "step": step,
      "meta": meta, "restored_rows": mine(restored["rows"]),
      "placed_rows": mine(placed["rows"]),
      "restored_w": np.asarray(restored["w"].addressable_data(0)).tolist()}))


if __name__ == "__main__":
  main(*sys.argv[1:])
