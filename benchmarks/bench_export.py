"""Benchmark: the exported detector (`python -m evdg.export`) on the CPU.

For one model: the export's time (trace, lower, serialise), the file's
size, the loaded file's first call (compiling), and the per-window latency
(median ms over the windows of a synthetic recording, --rate events per
second, 50 ms windows, the state carried) of

  exported    `exported.load(FILE)(histogram, state, reset)` (its checks,
              the call, the outputs to NumPy), the host histogram
              (`events.histogram.stacked_histogram`) given
  step        the in-process evaluation step on the same histograms,
              ready on the device (the program the file holds, the
              variables as arguments), outputs waited for
  predict     `evaluation.run_chunk` of the window's events, one window
              per call: `recording.predict_windows(seq_len=1)`'s path
              (collate, histogram in jit, the step, unpacking)
  histogram   the host histogram alone (the exported row's input)

and whether the exported detections equal `run_chunk`'s of the same
histograms to the bit. The first call's time depends on XLA's persistent
compilation cache (`JAX_COMPILATION_CACHE_DIR`; point it at an empty
folder for a cold compile).

  ./run.sh bench export --workdir=W          # a trained workdir
  ./run.sh bench export --random             # configs/joint.py's model
                                             # (the CPU recipe, 90x160),
                                             # random parameters
  ./run.sh bench export --random --onnx      # + try jax2onnx on it

Without either (as in `./run.sh bench all`) it says so and skips.
`--onnx` converts the same function with jax2onnx (when installed) and
prints where it stops; it runs last, as jax2onnx patches jax while it
traces.
"""

from __future__ import annotations

import os
import pathlib
import statistics
import tempfile
import time
import traceback

from absl import flags
import jax
import numpy as np

from data_pipeline import sources
from evdg.applications import exported
from evdg.core import command_line as cli
from evdg.evaluation import streaming as evaluation
from evdg.events import histogram
from evdg.events.types import make_events
from evdg.models import detector

FLAGS = flags.FlagValues()
cli.define_workdir(FLAGS, "A trained workdir.")
cli.define_checkpoint(FLAGS, "last")
flags.DEFINE_bool("random", False, "time configs/joint.py's model with "
                  "random parameters instead of a workdir", flag_values=FLAGS)
flags.DEFINE_integer("windows", 40, "windows of the synthetic recording",
                     flag_values=FLAGS)
flags.DEFINE_integer("rate", 100_000, "its events per second",
                     flag_values=FLAGS)
flags.DEFINE_bool("onnx", False, "also try jax2onnx on the function",
                  flag_values=FLAGS)

WINDOW_US = 50_000


def random_model():
  """(config, model, variables, (h, w)): the default CPU recipe's
  detector (configs/joint.py) at its dataset's size, random parameters."""
  from configs import joint  # pylint: disable=g-import-not-at-top
  config = joint.get_config()
  h, w = sources.from_config(config).frame_size()
  model = detector.from_config(config.model)
  x = np.zeros((1, 1, h, w, model.in_channels), np.float32)
  variables = jax.jit(lambda k: model.init(
      k, x, model.initial_state(1, h, w), np.ones((1, 1), bool),
      train=False))(jax.random.key(0))
  return config, model, variables, (h, w)


def recording_windows(n: int, rate: int, h: int, w: int, seed: int = 0):
  """n consecutive 50 ms windows of uniform random events."""
  rng = np.random.default_rng(seed)
  per = int(rate * WINDOW_US / 1e6)
  out = []
  for k in range(n):
    t = np.sort(rng.integers(k * WINDOW_US, (k + 1) * WINDOW_US, per))
    out.append((k * WINDOW_US, (k + 1) * WINDOW_US, make_events(
        t, rng.integers(0, w, per), rng.integers(0, h, per),
        rng.integers(0, 2, per))))
  return out


def _median_ms(times) -> float:
  return 1e3 * statistics.median(times)


def time_model(config, model, variables, h, w, windows, out_dir) -> dict:
  """The figures of the module docstring for one model."""
  d = config.data
  t0 = time.perf_counter()
  blob, meta = exported.export_model(model, variables, height=h, width=w,
                                     data_cfg=d, eval_cfg=config.eval)
  export_s = time.perf_counter() - t0
  path = exported.write(pathlib.Path(out_dir) / "model.jaxexport", blob,
                        meta)
  hists, host = [], []
  for t0_us, t1_us, ev in windows:
    t0 = time.perf_counter()
    hists.append(histogram.stacked_histogram(ev, h, w, t0_us, t1_us,
                                             d.n_bins, d.clip,
                                             d.binning)[None])
    host.append(time.perf_counter() - t0)
  det = exported.load(path)
  state = det.initial_state()
  t0 = time.perf_counter()
  det(hists[0], state, reset=True)
  first_s = time.perf_counter() - t0
  step = evaluation.eval_step_from_config(model, eval_cfg=config.eval,
                                          data_cfg=d, height=h, width=w)

  def exported_pass():
    s, times, dets = det.initial_state(), [], []
    for k, hist in enumerate(hists):
      t = time.perf_counter()
      out, s = det(hist, s, reset=k == 0)
      times.append(time.perf_counter() - t)
      dets.append(out)
    return times, dets

  def run_chunk_pass(from_events: bool):
    rnn = evaluation.initial_state(model, variables, 1, h, w)
    times, dets = [], []
    for k, ((t0_us, t1_us, ev), hist) in enumerate(zip(windows, hists)):
      f = {"t_start_us": t0_us, "t_end_us": t1_us, "config": "r",
           "frame_index": k, "boxes": np.zeros((0, 4), np.float32),
           "labels": np.zeros((0,), np.int32)}
      f.update({"events": ev} if from_events else {"histogram": hist[0]})
      t = time.perf_counter()
      out, rnn = evaluation.run_chunk(step, variables, rnn, [[f]],
                                      reset=k == 0, min_events=d.min_events)
      times.append(time.perf_counter() - t)
      dets.append(out[0][0])
    return times, dets

  # The step alone on ready device batches: the program the file holds.
  batches = [jax.device_put({"histograms": hist[None],
                             "reset": np.array([k == 0])})
             for k, hist in enumerate(hists)]

  def step_pass():
    rnn = evaluation.initial_state(model, variables, 1, h, w)
    times = []
    for b in batches:
      t = time.perf_counter()
      out = step(variables, rnn, b)
      jax.block_until_ready(out)
      times.append(time.perf_counter() - t)
      rnn = out[2]
    return times

  run_chunk_pass(True)  # compiles the in-process programs
  _, ref = run_chunk_pass(False)
  rows = {"exported": [], "step": [], "predict": []}
  for _ in range(3):  # interleaved passes: the machine's load hits all
    times, ours = exported_pass()
    rows["exported"] += times
    rows["step"] += step_pass()
    rows["predict"] += run_chunk_pass(True)[0]
  same = all(np.array_equal(o[k], r[i]) for o, r in zip(ours, ref)
             for i, k in enumerate(("boxes", "scores", "labels")))
  return {"export_s": export_s, "bytes": path.stat().st_size,
          "first_call_s": first_s, "same_bits": same,
          "histogram_ms": _median_ms(host),
          **{f"{k}_ms": _median_ms(v) for k, v in rows.items()},
          "detections": sum(len(o["scores"]) for o in ours),
          "params": detector.param_count(variables)}


def try_onnx(config, model, variables, h, w) -> str:
  """One line: jax2onnx's result on the exported function."""
  try:
    import jax2onnx  # pylint: disable=g-import-not-at-top
  except ImportError:
    return ("jax2onnx is not installed (docs/export.md, \"ONNX\", says "
            "how)")
  from importlib import metadata  # pylint: disable=g-import-not-at-top
  import logging  # pylint: disable=g-import-not-at-top
  # Its plugin registry logs every optional example it cannot import.
  logging.getLogger("jax2onnx").setLevel(logging.ERROR)
  fn, specs, _ = exported.streaming_function(
      model, variables, height=h, width=w, data_cfg=config.data,
      eval_cfg=config.eval)
  version = metadata.version("jax2onnx")
  try:
    proto = jax2onnx.to_onnx(fn, specs)
  except Exception as e:  # pylint: disable=broad-except
    frames = [f for f in traceback.extract_tb(e.__traceback__)
              if "evdg" in f.filename]
    where = (f" at {os.path.relpath(frames[-1].filename)}:"
             f"{frames[-1].lineno} ({frames[-1].line})" if frames else "")
    return (f"jax2onnx {version}: {type(e).__name__}: "
            f"{str(e).splitlines()[0][:200]}{where}")
  return f"jax2onnx {version}: converted, {proto.ByteSize()} bytes"


def main(argv=None):
  cli.parse(FLAGS, argv, prog="benchmarks/bench_export.py", doc=__doc__)
  a = FLAGS
  if not a.workdir and not a.random:
    # `./run.sh bench all` has no workdir to give: say so, do not fail.
    print("bench_export: skipped, needs --workdir=<a trained workdir> or "
          "--random")
    return
  if a.workdir:
    config, model, variables, _, (h, w), _ = sources.load_for_window(
        a.workdir, a.checkpoint, WINDOW_US)
    name = f"{a.workdir} ({config.model.name}, {w}x{h})"
  else:
    config, model, variables, (h, w) = random_model()
    name = (f"configs/joint.py {config.model.name}, {w}x{h}, random "
            "parameters")
  windows = recording_windows(a.windows, a.rate, h, w)
  with tempfile.TemporaryDirectory(prefix="evdg_bench_export_") as d:
    r = time_model(config, model, variables, h, w, windows, d)
  print(f"{name}: {r['params']} parameters, {a.windows} windows of 50 ms "
        f"at {a.rate} ev/s\n"
        f"  export {r['export_s']:.2f} s, file {r['bytes'] / 2**20:.2f} "
        f"MiB, first call (compiles) {r['first_call_s']:.2f} s\n"
        f"  per window, median ms: exported {r['exported_ms']:.2f}, "
        f"in-process step {r['step_ms']:.2f}, predict (events) "
        f"{r['predict_ms']:.2f}; host histogram {r['histogram_ms']:.2f}\n"
        f"  exported == run_chunk to the bit: {r['same_bits']} "
        f"({r['detections']} detections)")
  if a.onnx:
    print("  onnx: " + try_onnx(config, model, variables, h, w))


if __name__ == "__main__":
  main()
