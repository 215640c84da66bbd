"""A/B: whole training steps of several code versions, interleaved.

Each variant is a checkout (`name=PATH`, e.g. `main=../main speed=.`),
optionally with environment variables (`name=PATH|XLA_FLAGS=...|K=V`).
One worker process per variant imports the code of its checkout
(PYTHONPATH=PATH), builds the same row on the same synthetic batch and
compiles; then the workers step in alternation, one at a time (so they
never compete for the cores), in the order A B C, C B A, ... The report:
the first step's loss (inference rows: the sum of the raw outputs; the
numbers must agree to float32 rounding), the median wall time per step and
its ratio to the first variant, the CPU time per step (all threads: cores
used = CPU / wall) and what other processes used of the machine meanwhile
(read from /proc/stat: the load to report).

Rows: `bench_train`'s (the real `evdg.training.loop` step, data loading
excluded: the batch is fixed), `models:NAME:H:W`, `bench_models`' train step
(e.g. `models:rvt_t:256:320`, its RVT-T 256x320 B2 L5 row), or `infer:NAME`, its
batch-1 inference step at 256x320.

  ./run.sh bench step_ab main=/path/to/main speed=.
  ./run.sh bench step_ab --row=models:rvt_t:256:320 --repeats=9 a=. b=../x
  ./run.sh bench step_ab base=. \
      "noynn=.|XLA_FLAGS=--xla_cpu_experimental_ynn_fusion_type="
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import time

from absl import flags

from evdg.core import command_line as cli

FLAGS = flags.FlagValues()
flags.DEFINE_string("row", "default", "a bench_train row (default | rvt | "
                    "rvt_t | ssms_s), models:NAME:H:W or infer:NAME",
                    flag_values=FLAGS)
flags.DEFINE_integer("repeats", 15, "timed steps per variant",
                     flag_values=FLAGS)
flags.DEFINE_bool("worker", False, "internal: run as one variant's worker",
                  flag_values=FLAGS)


def _worker(row: str) -> None:
  """Builds the row from the code on sys.path, answers 'step' lines with
  one timed step each (JSON: wall, cpu seconds)."""
  import jax  # pylint: disable=g-import-not-at-top
  t0 = time.perf_counter()
  if row.startswith(("models:", "infer:")):
    from benchmarks import bench_models  # pylint: disable=g-import-not-at-top
    captured = {}

    def capture(fn, repeats):
      del repeats
      captured["fn"] = fn
      return 0.0

    if row.startswith("models:"):
      _, name, h, w = row.split(":")
      bench_models.bench_train(name, int(h), int(w), 1, timer=capture)
    else:
      bench_models.bench_inference(row.split(":")[1], 1, timer=capture)
    step = captured["fn"]
    loss = float(jax.numpy.sum(step()))
  else:
    from benchmarks import bench_train  # pylint: disable=g-import-not-at-top
    from evdg.training import sharding  # pylint: disable=g-import-not-at-top
    rows = {n.split()[0]: (a, h, w) for n, a, h, w in bench_train.ROWS}
    jstep, state, batches, mesh, _ = bench_train.build_row(*rows[row])
    _, b = next(batches)
    batch = sharding.shard_batch(b, mesh)
    carry = {"state": state}

    def step():
      carry["state"], m = jstep(carry["state"], batch)
      return m["train/total_loss"]

    loss = float(step())
  print(json.dumps({"ready_s": time.perf_counter() - t0, "loss": loss}),
        flush=True)
  for line in sys.stdin:
    if line.strip() != "step":
      break
    t0, c0 = time.perf_counter(), time.process_time()
    jax.block_until_ready(step())
    print(json.dumps({"wall": time.perf_counter() - t0,
                      "cpu": time.process_time() - c0}), flush=True)


def _busy_cpu_seconds() -> float:
  """CPU seconds the whole machine has been busy (not idle / iowait)."""
  with open("/proc/stat") as f:
    ticks = [int(v) for v in f.readline().split()[1:]]
  return (sum(ticks) - ticks[3] - ticks[4]) / os.sysconf("SC_CLK_TCK")


def _parse_variant(spec: str) -> tuple[str, str, dict[str, str]]:
  name, sep, rest = spec.partition("=")
  if not sep or not name:
    cli.usage_error("benchmarks/bench_step_ab.py",
                    f"a variant is NAME=PATH[|ENV=VALUE...], got {spec!r}")
  path, *envs = rest.split("|")
  env = dict(e.split("=", 1) for e in envs)
  return name, os.path.abspath(path), env


def main(argv=None):
  rest = cli.parse(FLAGS, argv, prog="benchmarks/bench_step_ab.py",
                   doc=__doc__)
  if FLAGS.worker:
    _worker(FLAGS.row)
    return
  variants = [_parse_variant(s) for s in rest]
  if not variants:
    # `./run.sh bench all` runs every benchmark without arguments.
    print("bench_step_ab: no variants to compare (NAME=PATH ...); skipped")
    return
  procs = []
  for _, path, env in variants:
    procs.append(subprocess.Popen(
        [sys.executable, os.path.abspath(__file__), "--worker",
         f"--row={FLAGS.row}"], cwd=path, text=True, stdin=subprocess.PIPE,
        stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
        env=dict(os.environ, PYTHONPATH=path, **env)))
  names = [v[0] for v in variants]
  for name, p in zip(names, procs):
    line = p.stdout.readline()
    if not line:
      raise SystemExit(f"variant {name}'s worker failed (run it alone: "
                       f"{sys.executable} {__file__} --worker)")
    ready = json.loads(line)
    print(f"{name}: first step {ready['ready_s']:.0f} s incl. compile, "
          f"loss {ready['loss']:.6f}", flush=True)
  wall = {n: [] for n in names}
  cpu = {n: [] for n in names}
  busy0, t0 = _busy_cpu_seconds(), time.perf_counter()
  for i in range(FLAGS.repeats):
    order = range(len(names)) if i % 2 == 0 else reversed(range(len(names)))
    for j in order:
      procs[j].stdin.write("step\n")
      procs[j].stdin.flush()
      d = json.loads(procs[j].stdout.readline())
      wall[names[j]].append(d["wall"])
      cpu[names[j]].append(d["cpu"])
  others = ((_busy_cpu_seconds() - busy0 - sum(map(sum, cpu.values())))
            / (time.perf_counter() - t0))
  for p in procs:
    p.stdin.close()
    p.wait()
  print(f"row {FLAGS.row}, {FLAGS.repeats} alternating steps per variant; "
        f"other processes used {max(others, 0):.2f} of "
        f"{os.cpu_count()} cores meanwhile")
  base = statistics.median(wall[names[0]])
  for n in names:
    w, c = statistics.median(wall[n]), statistics.median(cpu[n])
    print(f"{n:>16}: median {1e3 * w:7.0f} ms  x{base / w:5.3f}  CPU "
          f"{1e3 * c:6.0f} ms = {c / w:.2f} cores  "
          f"{[round(1e3 * t) for t in wall[n]]}")


if __name__ == "__main__":
  main()
