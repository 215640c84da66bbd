"""Profile: where the whole jitted training step spends its time (XLA:CPU).

Compiles the real `evdg.train` step (histograms, augmentation, detector
over L steps, YOLOX/SimOTA loss, gradients, clip, Adam) for one of
`bench_train`'s rows, runs it under `jax.profiler` and reads the per-thunk
events of XLA's CPU runtime from the trace. Each executed HLO instruction
(a fusion, a matmul/conv call, a copy, a loop) is attributed through its
`op_name` metadata in the compiled HLO to

  part      histogram | augment | stage1..4 / downsample, window, grid,
            temporal | neck (fpn) | head | loss (SimOTA + terms) | optimizer
            | other
  pass      forward or backward (a `transpose(` in the op name is JAX's
            reverse-mode pass)

and the table shows the busy milliseconds per (part, pass), their share of
all busy time, XLA's FLOP estimate per part, and how many of the cores
were busy on average (busy time / wall time of the step).

  ./run.sh bench profile_step                       # the default CPU row
  ./run.sh bench profile_step --row=rvt_t --steps=3
  ./run.sh bench profile_step --top=25              # also the top thunks
"""

from __future__ import annotations

import collections
import glob
import gzip
import json
import os
import re
import shutil
import tempfile
import time

from absl import flags
import jax

from benchmarks import bench_train
from evdg import cli
from evdg import runtime
from evdg import sharding

ROWS = {name.split()[0]: (arg, h, w) for name, arg, h, w in bench_train.ROWS}

_PARTS = (
    ("histogram", ("event_histograms", "stacked_histogram")),
    ("augment", ("augment_row", "apply_params", "sample_params")),
    ("neck", ("/fpn/",)),
    ("head", ("/head/",)),
    ("loss", ("yolox_loss", "simota", "losses.py")),
    ("optimizer", ("adam", "clip", "tree.norm", "optax")),
)
_STAGE = re.compile(r"backbone/(stage\d)/(downsample|window_block|grid_block|"
                    r"temporal)")
_META = re.compile(r"^\s*(?:ROOT\s+)?%?([\w.\-]+)\s*=.*?metadata=\{[^}]*?"
                   r"op_name=\"([^\"]*)\"")


def classify(op_name: str) -> tuple[str, str]:
  """(part, pass) of an HLO op from its JAX `op_name` metadata."""
  pas = "backward" if "transpose(" in op_name else "forward"
  m = _STAGE.search(op_name)
  if m:
    return f"{m.group(1)}/{m.group(2).replace('_block', '')}", pas
  for part, keys in _PARTS:
    if any(k in op_name for k in keys):
      return part, pas
  if "backbone" in op_name:
    return "backbone (other)", pas
  return "other", pas


def hlo_op_names(hlo_text: str) -> dict[str, str]:
  """Instruction name -> op_name metadata, from compiled HLO text."""
  out = {}
  for line in hlo_text.splitlines():
    m = _META.match(line)
    if m:
      out[m.group(1)] = m.group(2)
  return out


def build(row: str):
  """(jitted step, state, batch iterator, mesh) of a bench_train row."""
  step, state, batches, mesh, _ = bench_train.build_row(*ROWS[row])
  return step, state, batches, mesh


def thunk_times(trace_dir: str) -> dict[str, float]:
  """Busy microseconds per executed HLO instruction in a written trace."""
  files = glob.glob(os.path.join(trace_dir, "**", "*.trace.json.gz"),
                    recursive=True)
  if not files:
    raise RuntimeError(f"no trace written under {trace_dir}")
  with gzip.open(files[0]) as f:
    tr = json.load(f)
  events = tr["traceEvents"] if isinstance(tr, dict) else tr
  busy = collections.Counter()
  for e in events:
    args = e.get("args") or {}
    if e.get("ph") == "X" and "hlo_op" in args:
      busy[args["hlo_op"]] += float(e.get("dur", 0.0))
  return dict(busy)


FLAGS = flags.FlagValues()
flags.DEFINE_enum("row", "default", sorted(ROWS), "bench_train row",
                  flag_values=FLAGS)
flags.DEFINE_integer("steps", 3, "profiled steps", flag_values=FLAGS)
flags.DEFINE_integer("top", 0, "also list the N busiest HLO instructions",
                     flag_values=FLAGS)


def main(argv=None):
  cli.parse(FLAGS, argv, prog="benchmarks/bench_profile_step.py",
            doc=__doc__)
  args = FLAGS
  step, state, batches, mesh = build(args.row)
  _, b = next(batches)
  batch = sharding.shard_batch(b, mesh)
  compiled = step.lower(state, batch).compile()
  names = hlo_op_names(compiled.as_text())
  cost = compiled.cost_analysis()
  if isinstance(cost, (list, tuple)):
    cost = cost[0] if cost else {}
  state, m = step(state, batch)  # warm-up (and the compile, if not cached)
  jax.block_until_ready(m)
  batch_list = []
  for _ in range(args.steps):
    _, b = next(batches)
    batch_list.append(sharding.shard_batch(b, mesh))
  trace_dir = tempfile.mkdtemp(prefix="evdg_profile_")
  try:
    jax.profiler.start_trace(trace_dir, create_perfetto_trace=True)
    t0 = time.perf_counter()
    for b in batch_list:
      state, m = step(state, b)
      jax.block_until_ready(m)
    wall = (time.perf_counter() - t0) / args.steps
    jax.profiler.stop_trace()
    busy = thunk_times(trace_dir)
  finally:
    shutil.rmtree(trace_dir, ignore_errors=True)
  per = collections.Counter()
  for op, us in busy.items():
    per[classify(names.get(op, op))] += us / args.steps
  total = sum(per.values())
  print(f"jax {jax.__version__}, row {args.row} {ROWS[args.row]}, "
        f"allocator {runtime.active_allocator()}, {os.cpu_count()} cores")
  print(f"step wall {1e3 * wall:.0f} ms (median-free mean of {args.steps}, "
        f"profiler on); busy {total / 1e3:.0f} ms -> {total / 1e6 / wall:.2f}"
        f" cores busy on average; XLA estimate "
        f"{float(cost.get('flops', 0)) / 1e9:.1f} GFLOP, "
        f"{float(cost.get('bytes accessed', 0)) / 1e9:.2f} GB accessed")
  print(f"{'part':<22} {'forward ms':>10} {'backward ms':>11} {'share':>6}")
  parts = sorted({p for p, _ in per}, key=lambda p: -(
      per[(p, 'forward')] + per[(p, 'backward')]))
  for p in parts:
    f, bw = per[(p, "forward")] / 1e3, per[(p, "backward")] / 1e3
    print(f"{p:<22} {f:10.1f} {bw:11.1f} {100 * (f + bw) * 1e3 / total:5.1f}%")
  if args.top:
    print(f"\ntop {args.top} HLO instructions (ms per step):")
    for op, us in sorted(busy.items(), key=lambda kv: -kv[1])[:args.top]:
      print(f"{us / 1e3 / args.steps:8.1f}  {op:<28} "
            f"{names.get(op, '?')[:110]}")


if __name__ == "__main__":
  main()
