"""Streaming evaluation throughput: frames per second, model and COCO apart.

  ./run.sh bench eval --workdir=workdirs/study_cpu/rvt_joint_s0 [--configs=all]
      [--split=test] [--rounds=3] [--json]

Restores a trained run (its `best` checkpoint), opens its test split and
runs what the final evaluation of a training run runs
(`evdg.evaluation.streaming.evaluate_configs`): per configuration the
streamed prediction of every sequence and the COCO scoring with its match
records. A trained model matters: an untrained one sends hundreds of
low-score boxes per frame through NMS and COCO.

Two evaluations in interleaved rounds, after one round of each that
compiles: "before" (pycocotools, the step making the histograms from
events padded to data.min_events) and "after" (the default: engine
"fast", histograms made on the host). Prints per round the frames, the
seconds in the model (reading frames, histograms, detector, NMS) and in
COCO, and frames/s; then per variant the medians and the ratio; with
--json last a line {"frames", "before": {...}, "after": {...},
"speedup"}. Both must give the run's results.json APs (to 1e-12) and the
same match records, so a faster evaluation cannot drift.
"""

from __future__ import annotations

import json
import statistics
import sys
import time

import numpy as np

from absl import flags

from data_pipeline import sources
from evdg.core import command_line as cli
from evdg.core import sensors
from evdg.data import input_pipeline
from evdg.evaluation import results as results_lib
from evdg.evaluation import streaming as evaluation

FLAGS = flags.FlagValues()
cli.define_workdir(FLAGS, "A trained, evaluated run.")
flags.DEFINE_string("configs", "all", "Configurations to evaluate.",
                    flag_values=FLAGS)
cli.define_split(FLAGS, "test", "Split to evaluate on.")
flags.DEFINE_integer("rounds", 3, "Timed rounds of each variant (after one "
                     "that compiles).", flag_values=FLAGS)
flags.DEFINE_bool("json", False, "Print a JSON line last.", flag_values=FLAGS)


def main(argv=None) -> None:
  cli.parse_flags_only(FLAGS, argv, prog="benchmarks/bench_eval.py",
                       doc=__doc__)
  f = FLAGS
  if not f.workdir:
    raise SystemExit("--workdir is required: a trained run")
  config, model, variables, step, (h, w) = sources.load_trained(
      f.workdir, "best")
  data = sources.from_config(config)
  names = sensors.parse_names(f.configs)
  source = input_pipeline.open_split(data, f.split, names,
                                     config.data.get("train_sequences", ""))
  variants = {"before": dict(engine="pycocotools", host_histograms=False),
              "after": dict(engine="fast", host_histograms=True)}
  got: dict[str, list] = {k: [] for k in variants}
  for r in range(max(1, f.rounds) + 1):  # round 0 compiles
    for name, v in variants.items():
      eval_cfg = config.eval.copy_and_resolve_references()
      eval_cfg.engine = v["engine"]
      t0 = time.perf_counter()
      res = evaluation.evaluate_configs(
          model, variables, source, names, eval_cfg=eval_cfg,
          data_cfg=config.data, height=h, width=w,
          num_classes=config.model.num_classes, log=lambda *_: None,
          host_histograms=v["host_histograms"])
      wall = time.perf_counter() - t0
      got[name].append(res)
      print(f"round {r} {name}: {res.frames} frames, model "
            f"{res.predict_s:.2f} s, COCO {res.score_s:.2f} s, "
            f"{res.frames_per_s:.1f} frames/s (wall {wall:.2f} s)",
            flush=True)
  _check(got, names, f.workdir if f.split == "test" else None)
  out = {"frames": got["after"][-1].frames, "rounds": max(1, f.rounds),
         "step": int(step)}
  for name, rs in got.items():
    timed = rs[1:]
    out[name] = {
        "frames_per_s": round(statistics.median(r.frames_per_s
                                                for r in timed), 1),
        "predict_s": round(statistics.median(r.predict_s for r in timed), 3),
        "score_s": round(statistics.median(r.score_s for r in timed), 3)}
    print(f"{name}: median {out[name]['frames_per_s']} frames/s (model "
          f"{out[name]['predict_s']} s, COCO {out[name]['score_s']} s for "
          f"{out['frames']} frames)")
  out["speedup"] = round(out["after"]["frames_per_s"]
                         / out["before"]["frames_per_s"], 2)
  print(f"after / before: {out['speedup']}x frames/s")
  if f.json:
    print(json.dumps(out))


def _check(got, names, workdir) -> None:
  """Both variants give the same APs and match records (and those of the
  run's results.json, for the test split)."""
  want = {}
  if workdir is not None:
    try:
      want = results_lib.load_results(workdir)["per_config"]
    except (OSError, ValueError, KeyError):
      want = {}
  a, b = got["before"][-1], got["after"][-1]
  for n in names:
    for ref in ([want[n]["AP"]] if n in want else []) + [a[n]["AP"]]:
      if ref is not None and abs(b[n]["AP"] - ref) > 1e-12:
        raise SystemExit(f"{n}: AP {b[n]['AP']} differs from {ref}")
    ra, rb = a.matches[n], b.matches[n]
    if (ra is None) != (rb is None) or (ra is not None and not all(
        np.array_equal(getattr(ra, k), getattr(rb, k))
        for k in ("det_score", "det_matched", "num_gt", "det_image"))):
      raise SystemExit(f"{n}: the match records differ between the "
                       "variants")


if __name__ == "__main__":
  main(sys.argv[1:])
