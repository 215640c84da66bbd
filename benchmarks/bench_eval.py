"""Streaming evaluation throughput: frames per second, model and COCO apart.

  ./run.sh bench eval --workdir=workdirs/study_cpu/rvt_joint_s0 [--configs=all]
      [--split=test] [--rounds=2] [--json]

Restores a trained run (its `best` checkpoint), opens its test split and
runs what the final evaluation of a training run runs
(`evdg.evaluation.streaming.evaluate_configs`): per configuration the
streamed prediction of every sequence and the COCO scoring with its match
records. A trained model matters: an untrained one sends hundreds of
low-score boxes per frame through NMS and COCO.

Prints per round the frames evaluated, the seconds spent in the model
(reading frames, histograms, detector, NMS) and in COCO, and frames/s;
then the medians over the rounds after the first (which compiles; the
first is reported apart), and with --json last a line
{"frames", "frames_per_s", "predict_s", "score_s", "first_round_s"}.
The same results as the run's own evaluation are checked against its
results.json (AP equal to 1e-12) so a faster evaluation cannot drift.
"""

from __future__ import annotations

import json
import statistics
import sys
import time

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
flags.DEFINE_integer("rounds", 2, "Evaluations timed (the first compiles).",
                     flag_values=FLAGS)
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
  rounds = []
  for r in range(max(1, f.rounds)):
    t0 = time.perf_counter()
    res = evaluation.evaluate_configs(
        model, variables, source, names, eval_cfg=config.eval,
        data_cfg=config.data, height=h, width=w,
        num_classes=config.model.num_classes, log=lambda *_: None)
    wall = time.perf_counter() - t0
    rounds.append(res)
    print(f"round {r}: {res.frames} frames, model {res.predict_s:.2f} s, "
          f"COCO {res.score_s:.2f} s, {res.frames_per_s:.1f} frames/s "
          f"(wall {wall:.2f} s)", flush=True)
  if f.split == "test":
    try:
      want = results_lib.load_results(f.workdir)["per_config"]
    except (OSError, ValueError, KeyError):
      want = {}
    for n in names:
      if n in want and want[n].get("AP") is not None:
        got = rounds[-1][n]["AP"]
        if abs(got - want[n]["AP"]) > 1e-12:
          raise SystemExit(f"{n}: AP {got} differs from results.json's "
                           f"{want[n]['AP']}")
  timed = rounds[1:] or rounds
  out = {"frames": rounds[-1].frames,
         "frames_per_s": round(statistics.median(
             r.frames_per_s for r in timed), 1),
         "predict_s": round(statistics.median(r.predict_s for r in timed), 3),
         "score_s": round(statistics.median(r.score_s for r in timed), 3),
         "first_round_s": round(rounds[0].predict_s + rounds[0].score_s, 3),
         "step": int(step)}
  print(f"median over {len(timed)} round(s): {out['frames_per_s']} frames/s "
        f"(model {out['predict_s']} s, COCO {out['score_s']} s for "
        f"{out['frames']} frames)")
  if f.json:
    print(json.dumps(out))


if __name__ == "__main__":
  main(sys.argv[1:])
