"""Command line: evaluate a trained workdir, or compare evaluated ones.

  python -m evdg.evaluate --workdir=DIR [--checkpoint=best|last|STEP]
      [--configs=all|base,e3,...] [--split=test] [--window_ms=25]
      [--score=class|obj_class]
  python -m evdg.evaluate --compare DIR_A DIR_B ... [--out=FILE.md]

The first form restores the checkpoint (`evdg.training.checkpoint`), opens the
run's data source (`data_pipeline.sources`, building missing configurations when
the run's config allows it), streams every configuration through the detector
(`evdg.evaluation.streaming`) and writes `DIR/results.json` and `DIR/results.md`
(for `--split=train` or `validation`: `results_<split>.json/.md`, beside the
test results) with the per-image COCO match records
`DIR/matches/<split>_<config>.npz` (`evdg.evaluation.results`). With
`--window_ms=W` the sequences are re-cut into windows of W ms and an S5
backbone's step is scaled by W / the trained window
(`evdg.evaluation.window_length` has the protocol); the results go to
`results_windowWms.json/.md` and `matches/windowWms_<split>_<config>.npz`,
beside the default ones. With `--score=S` other than the run's `eval.score` the
detections are ranked by S (`class`: RVT's class confidence, the papers'
protocol; `obj_class`: YOLOX's objectness x class confidence) and the results go
to `results_score-S.json/.md` and `matches/score-S_<split>_<config>.npz`. The
second prints the paper's Tables 2 and 3 with one column per workdir.

This module is wiring only; the evaluation itself is
`evdg.evaluation.streaming`.
"""

from __future__ import annotations

import pathlib

from absl import flags

from data_pipeline import sources
from evdg.core import command_line as cli
from evdg.core import errors
from evdg.core import sensors
from evdg.core import workdir_lock
from evdg.data import input_pipeline
from evdg.evaluation import results as results_lib
from evdg.evaluation import streaming as evaluation
from evdg.evaluation import window_length as eval_windows
from evdg.models import detector
from evdg.models import postprocess as post_lib


def evaluate_workdir(workdir, checkpoint="best", configs="all",
                     split="test", log=print, window_ms=None,
                     data=None, score=None) -> dict:
  """Restores `checkpoint` of a training workdir and evaluates it on every
  configuration in `configs` (names or 'all'; for recordings, the run's
  sources); writes the results files and returns the results dict.

  `window_ms`: evaluate on windows of that many ms
  (`evdg.evaluation.window_length`); None = the dataset's own windows. `data`: a
  dataset ready to use (an `input_pipeline.Dataset`); default the run's
  `config.data` source, its missing configurations built first. `score`: rank
  the detections by this score (`models.postprocess.SCORES`); None = the run's
  `eval.score`.

  Raises:
    ValueError: an unknown `score`.
    WorkdirBusyError: a live process (a training run) owns the workdir.
  """
  with workdir_lock.hold(workdir, "evaluation", create=False):
    return _evaluate_workdir(workdir, checkpoint, configs, split, log,
                             window_ms, data, score)


def _evaluate_workdir(workdir, checkpoint, configs, split, log, window_ms,
                      data, score) -> dict:
  """`evaluate_workdir` while this process holds the workdir."""
  config, model, variables, step, (h, w) = sources.load_trained(
      workdir, checkpoint)
  own = evaluation.score_of(config.eval)
  rescore = None
  if score is not None and score != own:
    if score not in post_lib.SCORES:
      raise ValueError(f"--score must be one of {', '.join(post_lib.SCORES)}"
                       f", got {score!r}")
    rescore = score
    config.eval.score = score
  from_run = data is None
  if from_run:
    data = sources.from_config(config)
  try:
    names = (sensors.parse_names(configs) if data.names_are_sensors
             else evaluation.config_names(config, sensor_names=False))
  except ValueError as e:
    raise errors.ConfigError(f"--configs={configs!r}: {e}") from None
  if from_run:
    # Only the split evaluated: a configuration built with test only (as
    # the default run builds its evaluation-only ones) serves --split=test,
    # and --split=validation rebuilds it with validation added.
    sources.ensure(data, config, {n: (split,) for n in names}, log)
  source = input_pipeline.open_split(data, split, names,
                                     config.data.get("train_sequences", ""))
  windowed = {}
  if window_ms is not None:
    source, model_cfg, windowed = eval_windows.rewindow(
        source, names, config.model, window_ms)
    model = detector.from_config(model_cfg)  # same variables
  log(f"Evaluating {workdir} (step {step}, {checkpoint}) on the {split} "
      f"split{f' in {window_ms} ms windows' if windowed else ''}"
      f"{f', ranked by {rescore}' if rescore else ''}:")
  per_config = evaluation.evaluate_configs(
      model, variables, source, names, eval_cfg=config.eval,
      data_cfg=config.data, height=h, width=w,
      num_classes=config.model.num_classes, log=log)
  mixture = sensors.parse_mixture(config.mixture,
                                  validate_names=data.names_are_sensors)[0]
  return results_lib.write_results(workdir, per_config, {
      "name": config.name, "checkpoint": checkpoint, "step": int(step),
      "split": split, "preset": config.data.preset, "height": h, "width": w,
      "train_mixture": list(mixture),
      "score": evaluation.score_of(config.eval), **windowed,
      **({"rescore": rescore} if rescore else {})})


PROG = "python -m evdg.evaluate"
FLAGS = flags.FlagValues()
cli.define_workdir(FLAGS, "A training workdir to evaluate.")
cli.define_checkpoint(FLAGS)
flags.DEFINE_string("configs", "all",
                    "all, or comma-separated names (base,e1,...)",
                    flag_values=FLAGS)
cli.define_split(FLAGS, "test", "Dataset split to evaluate on.")
flags.DEFINE_integer("window_ms", None, "Evaluate on windows of this "
                     "many ms (e.g. 10, 25, 100; "
                     "evdg.evaluation.window_length); results go to "
                     "results_window<W>ms.json.", flag_values=FLAGS)
flags.DEFINE_bool("compare", False, "Render the tables of the evaluated "
                  "workdirs given as arguments side by side.",
                  flag_values=FLAGS)
flags.DEFINE_enum("score", None, list(post_lib.SCORES), "Rank the "
                  "detections by this score instead of the run's "
                  "eval.score (class: RVT's class confidence; obj_class: "
                  "objectness x class confidence); the results go to "
                  "results_score-<s>.json.", flag_values=FLAGS)
flags.DEFINE_string("out", None, "With --compare: also write the markdown "
                    "to this file.", flag_values=FLAGS)
cli.define_verbosity(FLAGS)


def main(argv=None) -> None:
  """The command: `argv` without the program name (None: sys.argv[1:])."""
  workdirs = cli.parse(FLAGS, argv, prog=PROG, doc=__doc__)
  cli.apply_verbosity(FLAGS)
  try:
    if FLAGS.compare:
      if not workdirs:
        cli.usage_error(PROG, "--compare needs at least one workdir")
      md = results_lib.compare(workdirs)
      if FLAGS.out:
        pathlib.Path(FLAGS.out).write_text(md)
      print(md)
      return
    if workdirs:
      cli.usage_error(PROG, f"unexpected arguments: {workdirs}")
    if not FLAGS.workdir:
      cli.usage_error(PROG, "--workdir (or --compare DIR ...) is required")
    res = evaluate_workdir(FLAGS.workdir, FLAGS.checkpoint, FLAGS.configs,
                           FLAGS.split, window_ms=FLAGS.window_ms,
                           score=FLAGS.score)
  except errors.EvdgError as e:
    # A damaged checkpoint or data file: the one-line message names it and
    # the fix (as evdg.main reports them).
    raise SystemExit(f"error: {e}") from None
  print(results_lib.results_markdown({res["meta"]["name"]: res},
                                     res["meta"]["name"]))


if __name__ == "__main__":
  main()
