"""Command line: a trained workdir under sensor switches mid-stream.

  python -m evdg.switch --workdir=DIR --schedule='base@0;e3@0.25'
      [--split=test] [--bin_ms=50] [--checkpoint=best] [--data_dir=DIR]
      [--name=NAME]

Streams every sequence of the split through the restored detector with the
sensor changed at the schedule's times (`;`-separated `SETTING@SECONDS`,
SETTING a paper name or "th_p=..,th_n=..,refractory_us=..,fov=..";
`evdg.applications.switch.parse_schedule`), on events simulated again from the
frames a `--keep_frames` build stored. The recurrent state carries across
every switch; the DVS state (reference levels, last-event times) carries
across a threshold / refractory switch, and a FoV switch starts a fresh
simulator on that FoV's frames. Writes `DIR/switch_<name>.json` (AP, AP50,
events/s per `--bin_ms` bin of time since each switch, pooled over
sequences, for the switched run and the runs that stay on the pre-switch
setting / start on the post-switch one) and `DIR/switch_<name>.png`.

This module is wiring only: the schedule and the bins are
`evdg.applications.switch`, the events `data_pipeline.resimulated_source`
(docs/sensitivity.md).
"""

from __future__ import annotations

import functools
import os
import sys
from typing import Sequence

from absl import flags
from absl import logging

from data_pipeline import resimulated_source
from data_pipeline import sources
from evdg.applications import switch as switch_eval
from evdg.core import command_line as cli
from evdg.core import errors
from evdg.training import checkpoint as ckpt_lib

FLAGS = flags.FlagValues()
cli.define_workdir(FLAGS)
flags.DEFINE_string("schedule", None, "';'-separated SETTING@SECONDS, the "
                    "first at 0, e.g. 'base@0;e3@0.25'.", flag_values=FLAGS)
cli.define_checkpoint(FLAGS)
cli.define_split(FLAGS, "test", "Dataset split whose sequences are streamed.")
flags.DEFINE_float("bin_ms", 50.0, "Bin width of the time since a switch, "
                   "ms.", flag_values=FLAGS)
cli.define_data_dir(FLAGS, of_run=True)
flags.DEFINE_string("name", None, "Output name (default: from the "
                    "schedule, e.g. base_0s-e3_0.25s).", flag_values=FLAGS)

PROG = "python -m evdg.switch"


def switch_workdir(workdir, schedule: str, *, checkpoint="best",
                   split="test", bin_ms=50.0, data_dir=None, name=None,
                   log=print) -> tuple[dict, str, str]:
  """Evaluates a workdir under a schedule; writes the JSON and the PNG.

  Returns:
    (result, json path, png path).

  Raises:
    ValueError: a bad schedule or bin width.
    errors.EvdgError: missing frames or boxes (the message has the build
      command), a damaged file, an unusable checkpoint.
  """
  if not bin_ms > 0:
    raise ValueError(f"--bin_ms must be > 0, got {bin_ms}")
  switch_eval.parse_schedule(schedule)  # syntax and names, before loading
  config = ckpt_lib.load_config(workdir)
  data = resimulated_source.ResimulatedDataset.from_config(config, data_dir)
  p = data.preset
  parse = functools.partial(switch_eval.parse_schedule,
                            period_us=p.label_period_us,
                            duration_us=p.frames_per_sequence
                            * p.label_period_us)
  entries = parse(schedule)
  data.check(split, sorted({e.sensor.fov_deg for e in entries}))
  scheduled = resimulated_source.ScheduledDataset(
      data, lambda text: [(e.t_us, e.sensor) for e in parse(text)])
  config, model, variables, step, (h, w) = sources.load_trained(workdir,
                                                                checkpoint)
  log(f"Switch schedule {switch_eval.schedule_text(entries)} on {workdir} "
      f"(step {step}, {checkpoint}), {split} split")
  res = switch_eval.run_switch(
      scheduled, entries, split=split, model=model, variables=variables,
      eval_cfg=config.eval, data_cfg=config.data, height=h, width=w,
      num_classes=config.model.num_classes,
      bin_us=int(round(bin_ms * 1e3)),
      train_sequences=config.data.get("train_sequences", ""), log=log)
  name = name or switch_eval.schedule_name(entries)
  res["meta"] = {
      "name": config.name, "schedule": switch_eval.schedule_text(entries),
      "checkpoint": checkpoint, "step": int(step), "split": split,
      "bin_ms": float(bin_ms), "preset": p.name, "data_dir": data.data_dir,
      "height": h, "width": w, "units": switch_eval.UNITS}
  path = switch_eval.write_switch(workdir, name, res)
  png = switch_eval.plot_switch(res, os.path.join(workdir,
                                                  f"switch_{name}.png"))
  return res, path, png


def main(argv: Sequence[str] | None = None) -> int:
  """CLI entry point; `argv` without the program name. Returns 0, 1 for
  missing or damaged data or checkpoints, 2 for usage errors (a bad
  schedule included)."""
  rest = cli.parse(FLAGS, argv, prog=PROG, doc=__doc__)
  f = FLAGS
  logging.set_verbosity(logging.WARNING)
  if rest:
    cli.usage_error(PROG, f"unexpected arguments: {rest}")
  if not f.workdir or not f.schedule:
    cli.usage_error(PROG, "--workdir and --schedule are required")
  try:
    res, path, png = switch_workdir(
        f.workdir, f.schedule, checkpoint=f.checkpoint, split=f.split,
        bin_ms=f.bin_ms, data_dir=f.data_dir, name=f.name)
  except ValueError as e:
    cli.usage_error(PROG, str(e))
  except (errors.EvdgError, FileNotFoundError) as e:
    print(f"{PROG}: error: {e}", file=sys.stderr)
    return 1
  ap = res["AP"]
  print(f"AP {'n/a' if ap is None else f'{100 * ap:.2f} %'} over "
        f"{res['windows']} windows; wrote {path} and {png}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
