"""Profile: where the whole jitted training step spends its time (XLA:CPU).

Compiles the real `evdg.training.loop` step (histograms, augmentation, detector
over L steps, YOLOX/SimOTA loss, gradients, clip, Adam) for one of
`bench_train`'s rows, runs it under `jax.profiler` and reads the per-thunk
events of XLA's CPU runtime from the trace. Each executed HLO instruction
(a fusion, a matmul/conv call, a copy, a loop) is attributed through its
metadata in the compiled HLO (the JAX `op_name` and the Python call stack
of its `stack_frame_id`) to

  part      histogram | augment | stage1..4 / downsample, window, grid,
            temporal | backbone (other: the input padding) | neck (fpn) |
            head | loss (SimOTA + terms) | optimizer | other (instructions
            without metadata: mostly layout copies XLA inserted)
  pass      forward or backward (a `transpose(` in the op name is JAX's
            reverse-mode pass)

and the table shows the busy milliseconds per (part, pass) and their share
of all busy time. The header gives the step's wall time, the process's CPU
time per step (cores used = CPU / wall, all threads: the measure of thread
use) and the busy time of the thunks. Busy time undercounts work XLA runs
asynchronously (its own Eigen convolutions return at once and finish on
the intra-op pool): a gap in the trace after such a thunk is its time.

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
import statistics
import tempfile
import time

from absl import flags
import jax

from benchmarks import bench_train
from evdg.core import command_line as cli
from evdg.training import runtime
from evdg.training import sharding

ROWS = {name.split()[0]: (arg, h, w) for name, arg, h, w in bench_train.ROWS}

# Parts by the source file of the innermost repository frame of an
# instruction's call stack (op names carry module paths, not functions).
_FILES = (
    ("histogram", ("evdg/events/histogram.py", "evdg/model_input.py")),
    ("augment", ("evdg/augment.py",)),
    ("loss", ("evdg/losses.py", "evdg/boxes.py")),
    ("optimizer", ("optax/", "evdg/optim.py")),
)
_STAGE = re.compile(r"backbone/(stage\d)/(downsample|window_block|grid_block|"
                    r"temporal)")
_INSTR = re.compile(r"^\s*(?:ROOT\s+)?%([\w.\-]+)\s*=\s")
_OP_NAME = re.compile(r'metadata=\{[^}]*?op_name="([^"]*)"')
_FRAME = re.compile(r"metadata=\{[^}]*?stack_frame_id=(\d+)")


def classify(op_name: str, files: tuple[str, ...] = ()) -> tuple[str, str]:
  """(part, pass) of an HLO op from its JAX `op_name` and the source files
  of its call stack (innermost first)."""
  pas = "backward" if "transpose(" in op_name else "forward"
  m = _STAGE.search(op_name)
  if m:
    return f"{m.group(1)}/{m.group(2).replace('_block', '')}", pas
  for name, part in (("/fpn/", "neck"), ("/head/", "head")):
    if name in op_name:
      return part, pas
  for f in files:
    for part, keys in _FILES:
      if any(k in f for k in keys):
        return part, pas
  if "backbone" in op_name:
    return "backbone (other)", pas
  if files and files[0].endswith("evdg/train.py"):
    return "train step (other)", pas
  return "other", pas


def _stack_files(hlo_text: str) -> dict[int, tuple[str, ...]]:
  """stack_frame_id -> source files of the call stack, innermost first,
  from the FileNames / FileLocations / StackFrames tables that close a
  compiled module's text."""
  files, locations, frames, table = {}, {}, {}, None
  for line in hlo_text.splitlines():
    s = line.strip()
    if s in ("FileNames", "FunctionNames", "FileLocations", "StackFrames"):
      table = s
      continue
    m = re.match(r"(\d+) (.*)", s)
    if table is None or not m:
      if _INSTR.match(line):
        table = None
      continue
    i, rest = int(m.group(1)), m.group(2)
    fields = dict(re.findall(r"(\w+)=(\d+)", rest))
    if table == "FileNames":
      files[i] = rest.strip('"')
    elif table == "FileLocations" and "file_name_id" in fields:
      locations[i] = int(fields["file_name_id"])
    elif table == "StackFrames" and "file_location_id" in fields:
      frames[i] = (int(fields["file_location_id"]),
                   int(fields["parent_frame_id"]))
  out = {}
  for start in frames:
    stack, fid, seen = [], start, set()
    while fid in frames and fid not in seen:
      seen.add(fid)
      loc, parent = frames[fid]
      stack.append(files.get(locations.get(loc), "?"))
      fid = parent
    out[start] = tuple(stack)
  return out


def hlo_metadata(hlo_text: str) -> dict[str, tuple[str, tuple[str, ...]]]:
  """Instruction name -> (op_name, source files of its call stack), from
  compiled HLO text."""
  files_of = _stack_files(hlo_text)
  out = {}
  for line in hlo_text.splitlines():
    m = _INSTR.match(line)
    if not m:
      continue
    op = _OP_NAME.search(line)
    frame = _FRAME.search(line)
    out[m.group(1)] = (op.group(1) if op else "",
                       files_of.get(int(frame.group(1)), ()) if frame
                       else ())
  return out


_KINDS = (("convolution", "convolution"), ("dot", "matrix product"),
          ("scatter", "scatter"), ("gather", "gather"),
          ("reduce", "reduction"), ("reduce-window", "reduction"))
_COMPUTATION = re.compile(r"^(?:ENTRY\s+)?%?([\w.\-]+)\s.*\{\s*$")
_OPCODE = re.compile(r"^\s*(?:ROOT\s+)?%[\w.\-]+\s*=\s*\S+\s+([\w\-]+)\(")


def hlo_kinds(hlo_text: str) -> dict[str, str]:
  """Instruction name -> what it computes: convolution, matrix product,
  scatter, gather, reduction, transpose / copy (data movement only) or
  element-wise, from the opcodes inside each fusion's computation."""
  bodies, current = {}, None
  for line in hlo_text.splitlines():
    m = _COMPUTATION.match(line)
    if m and not line.startswith(" "):
      current = m.group(1)
      bodies[current] = set()
      continue
    m = _OPCODE.match(line)
    if m and current is not None:
      bodies[current].add(m.group(1))
  moves = {"parameter", "bitcast", "copy", "transpose", "reshape", "slice",
           "concatenate", "pad", "broadcast", "constant", "tuple",
           "get-tuple-element", "dynamic-slice", "dynamic-update-slice"}
  out = {}
  for line in hlo_text.splitlines():
    m = _INSTR.match(line)
    op = _OPCODE.match(line)
    if not m or not op:
      continue
    called = re.search(r"calls=%([\w.\-]+)", line)
    ops = bodies.get(called.group(1), set()) if called else {op.group(1)}
    kind = next((k for opcode, k in _KINDS if opcode in ops), None)
    if kind is None:
      kind = "transpose / copy" if ops <= moves else "element-wise"
    out[m.group(1)] = kind
  return out


def build(row: str):
  """(jitted step, state, batch iterator, mesh) of a bench_train row."""
  step, state, batches, mesh, _ = bench_train.build_row(*ROWS[row])
  return step, state, batches, mesh


def thunk_events(trace_dir: str) -> list[tuple[str, float, float, str]]:
  """(HLO instruction, start us, duration us, run id) of every executed
  thunk in a written trace."""
  files = glob.glob(os.path.join(trace_dir, "**", "*.trace.json.gz"),
                    recursive=True)
  if not files:
    raise RuntimeError(f"no trace written under {trace_dir}")
  with gzip.open(files[0]) as f:
    tr = json.load(f)
  events = tr["traceEvents"] if isinstance(tr, dict) else tr
  out = []
  for e in events:
    args = e.get("args") or {}
    if e.get("ph") == "X" and "hlo_op" in args:
      out.append((args["hlo_op"], float(e["ts"]), float(e.get("dur", 0.0)),
                  str(args.get("run_id", ""))))
  return out


def idle_after(events: list[tuple[str, float, float, str]]
               ) -> dict[str, float]:
  """Microseconds inside each run (step) with no thunk running, by the
  thunk that ended last before each gap (an asynchronous one: its work
  still running, or the runtime between thunks)."""
  idle = collections.Counter()
  runs = collections.defaultdict(list)
  for op, ts, dur, run in events:
    runs[run].append((ts, dur, op))
  for run_events in runs.values():
    end, last = None, None
    for ts, dur, op in sorted(run_events):
      if end is not None and ts > end:
        idle[last] += ts - end
      if end is None or ts + dur > end:
        end, last = ts + dur, op
  return dict(idle)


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
  # The jitted step's own compiler options (runtime.train_compiler_options)
  # come with it through lower().
  compiled = step.lower(state, batch).compile()
  meta = hlo_metadata(compiled.as_text())
  kinds = hlo_kinds(compiled.as_text())
  cost = compiled.cost_analysis()
  if isinstance(cost, (list, tuple)):
    cost = cost[0] if cost else {}
  state, m = compiled(state, batch)  # warm-up
  jax.block_until_ready(m)
  batch_list = []
  for _ in range(args.steps):
    _, b = next(batches)
    batch_list.append(sharding.shard_batch(b, mesh))
  # Unprofiled first: wall and CPU time (all threads) per step.
  walls, cpus = [], []
  for b in batch_list:
    t0, c0 = time.perf_counter(), time.process_time()
    state, m = compiled(state, b)
    jax.block_until_ready(m)
    walls.append(time.perf_counter() - t0)
    cpus.append(time.process_time() - c0)
  wall, cpu = statistics.median(walls), statistics.median(cpus)
  trace_dir = tempfile.mkdtemp(prefix="evdg_profile_")
  try:
    jax.profiler.start_trace(trace_dir)
    for b in batch_list:
      state, m = compiled(state, b)
      jax.block_until_ready(m)
    jax.profiler.stop_trace()
    events = thunk_events(trace_dir)
  finally:
    shutil.rmtree(trace_dir, ignore_errors=True)
  busy = collections.Counter()
  for op, _, dur, _ in events:
    busy[op] += dur / args.steps
  idle = collections.Counter(
      {op: us / args.steps for op, us in idle_after(events).items()})
  per = collections.Counter()
  for op, us in busy.items():
    per[classify(*meta.get(op, ("", ())))] += us
  total = sum(per.values())
  print(f"jax {jax.__version__}, row {args.row} {ROWS[args.row]}, "
        f"allocator {runtime.active_allocator()}, {os.cpu_count()} cores, "
        f"load {os.getloadavg()[0]:.2f}, compiler options "
        f"{runtime.train_compiler_options(jax.default_backend())}")
  print(f"step wall {1e3 * wall:.0f} ms, CPU {1e3 * cpu:.0f} ms = "
        f"{cpu / wall:.2f} cores (medians of {args.steps}, unprofiled); "
        f"profiled: thunks busy {total / 1e3:.0f} ms, no thunk running "
        f"{sum(idle.values()) / 1e3:.0f} ms per step; XLA "
        f"estimate {float(cost.get('flops', 0)) / 1e9:.1f} GFLOP, "
        f"{float(cost.get('bytes accessed', 0)) / 1e9:.2f} GB accessed")
  print(f"{'part':<22} {'forward ms':>10} {'backward ms':>11} {'share':>6}")
  parts = sorted({p for p, _ in per}, key=lambda p: -(
      per[(p, 'forward')] + per[(p, 'backward')]))
  for p in parts:
    f, bw = per[(p, "forward")] / 1e3, per[(p, "backward")] / 1e3
    print(f"{p:<22} {f:10.1f} {bw:11.1f} {100 * (f + bw) * 1e3 / total:5.1f}%")
  by_kind = collections.Counter()
  for op, us in busy.items():
    by_kind[kinds.get(op, "element-wise")] += us
  print("by kind, ms per step (share): " + ", ".join(
      f"{k} {us / 1e3:.0f} ({100 * us / total:.0f} %)"
      for k, us in by_kind.most_common()))
  print("no thunk running after (asynchronous work), ms per step: "
        + ", ".join(f"{op} ({classify(*meta.get(op, ('', ())))[0]}) "
                    f"{us / 1e3:.1f}" for op, us in idle.most_common(4)))
  if args.top:
    print(f"\ntop {args.top} HLO instructions (ms per step):")
    for op, us in busy.most_common(args.top):
      print(f"{us / 1e3:8.1f}  {op:<28} {meta.get(op, ('?',))[0][:110]}")


if __name__ == "__main__":
  main()
