"""Command line: a trained workdir with a closed-loop adaptive sensor.

  python -m evdg.adaptive --workdir=DIR --target_rate=EVENTS_PER_S
      [--initial=base] [--gain=0.5] [--th_range=0.1,2.0]
      [--fixed=0.25,0.5,0.75,1.0] [--split=test] [--checkpoint=best]
      [--data_dir=DIR] [--name=NAME]

Streams every sequence of the split through the restored detector while a
rate controller (`evdg.applications.adaptive.RateController`) scales the
contrast thresholds after every window towards the event budget --target_rate
(events per second, counted on the stored grid), on events simulated again from
the frames a `--keep_frames` build stored; the DVS state carries across every
change. As baselines the same sequences run under fixed symmetric thresholds
(--fixed, the initial setting's refractory period and FoV). Writes
`DIR/adaptive_<name>.json` (AP, AP50, mean events/s of the adaptive run and of
each fixed setting, the fixed settings' AP at the adaptive run's mean rate,
per-window thresholds and rates) and `DIR/adaptive_<name>.png`.

This module is wiring only: the controller and the evaluation are
`evdg.applications.adaptive`, the events `data_pipeline.resimulation`
(docs/sensitivity.md).
"""

from __future__ import annotations

import os
import sys
from typing import Sequence

from absl import flags
from absl import logging

from data_pipeline import resimulated_source
from data_pipeline import sources
from evdg.applications import adaptive as adaptive_eval
from evdg.applications import sensitivity as maps_lib
from evdg.core import command_line as cli
from evdg.core import errors
from evdg.core import sensors
from evdg.training import checkpoint as ckpt_lib

FLAGS = flags.FlagValues()
cli.define_workdir(FLAGS)
flags.DEFINE_float("target_rate", None, "Event budget, events per second.",
                   flag_values=FLAGS)
flags.DEFINE_string("initial", "base", "Setting of every sequence's first "
                    "window: a paper name or 'th_p=..,th_n=..,"
                    "refractory_us=..,fov=..'.", flag_values=FLAGS)
flags.DEFINE_float("gain", 0.5, "Exponent of the rate ratio per window.",
                   flag_values=FLAGS)
flags.DEFINE_list("th_range", ["0.1", "2.0"], "Thresholds' range "
                  "(min,max), log-intensity units.", flag_values=FLAGS)
flags.DEFINE_list("fixed", ["0.25", "0.5", "0.75", "1.0"], "Symmetric "
                  "thresholds of the fixed baselines.", flag_values=FLAGS)
cli.define_checkpoint(FLAGS)
cli.define_split(FLAGS, "test", "Dataset split whose sequences are streamed.")
cli.define_data_dir(FLAGS, of_run=True)
flags.DEFINE_string("name", None, "Output name (default: rate<R>).",
                    flag_values=FLAGS)

PROG = "python -m evdg.adaptive"


def _numbers(values: Sequence[str], what: str) -> list[float]:
  try:
    return [float(v) for v in values]
  except ValueError:
    raise ValueError(f"--{what} takes numbers, got {','.join(values)!r}"
                     ) from None


def adaptive_workdir(workdir, target_rate: float, *, initial="base",
                     gain=0.5, th_range=(0.1, 2.0),
                     fixed=(0.25, 0.5, 0.75, 1.0), checkpoint="best",
                     split="test", data_dir=None, name=None,
                     log=print) -> tuple[dict, str, str]:
  """Evaluates a workdir with the controller in the loop; writes the JSON
  and the PNG.

  Returns:
    (result, json path, png path).

  Raises:
    ValueError: bad controller values, setting or fixed thresholds.
    errors.EvdgError: missing frames or boxes (the message has the build
      command), a damaged file, an unusable checkpoint.
  """
  controller = adaptive_eval.RateController(
      float(target_rate), float(gain), *(float(v) for v in th_range))
  start = sensors.parse_setting(initial)
  for th in fixed:
    if not 0 < th <= 10:
      raise ValueError(f"--fixed thresholds must be in (0, 10], got {th}")
  config = ckpt_lib.load_config(workdir)
  data = resimulated_source.ResimulatedDataset.from_config(config, data_dir)
  data.check(split, [start.fov_deg])
  config, model, variables, step, (h, w) = sources.load_trained(workdir,
                                                                checkpoint)
  log(f"Adaptive thresholds towards {target_rate:g} events/s on {workdir} "
      f"(step {step}, {checkpoint}), {split} split, starting at "
      f"{maps_lib.paper_config(start) or maps_lib.setting_name(start)}")
  res = adaptive_eval.run_adaptive(
      data, split, controller, start, fixed, model=model,
      variables=variables, eval_cfg=config.eval, data_cfg=config.data,
      height=h, width=w, num_classes=config.model.num_classes,
      train_sequences=config.data.get("train_sequences", ""), log=log)
  name = name or f"rate{target_rate:g}"
  res["meta"] = {
      "name": config.name, "target_rate": float(target_rate),
      "gain": float(gain), "th_range": [float(v) for v in th_range],
      "initial": maps_lib.setting_name(start), "checkpoint": checkpoint,
      "step": int(step), "split": split, "preset": data.preset.name,
      "data_dir": data.data_dir, "height": h, "width": w,
      "units": {"events_per_s": "events per second on the stored grid",
                "th": "log-intensity units", "AP": "COCO AP, 0..1"}}
  path = adaptive_eval.write_adaptive(workdir, name, res)
  png = adaptive_eval.plot_adaptive(res, os.path.join(
      workdir, f"adaptive_{name}.png"))
  return res, path, png


def main(argv: Sequence[str] | None = None) -> int:
  """CLI entry point; `argv` without the program name. Returns 0, 1 for
  missing or damaged data or checkpoints, 2 for usage errors."""
  rest = cli.parse(FLAGS, argv, prog=PROG, doc=__doc__)
  f = FLAGS
  logging.set_verbosity(logging.WARNING)
  if rest:
    cli.usage_error(PROG, f"unexpected arguments: {rest}")
  if not f.workdir or f.target_rate is None:
    cli.usage_error(PROG, "--workdir and --target_rate are required")
  try:
    th_range = _numbers(f.th_range, "th_range")
    if len(th_range) != 2:
      raise ValueError(f"--th_range takes min,max, got {f.th_range}")
    res, path, png = adaptive_workdir(
        f.workdir, f.target_rate, initial=f.initial, gain=f.gain,
        th_range=th_range, fixed=_numbers(f.fixed, "fixed"),
        checkpoint=f.checkpoint, split=f.split, data_dir=f.data_dir,
        name=f.name)
  except ValueError as e:
    cli.usage_error(PROG, str(e))
  except (errors.EvdgError, FileNotFoundError) as e:
    print(f"{PROG}: error: {e}", file=sys.stderr)
    return 1
  a, fx = res["adaptive"], res["fixed_at_rate"]
  pct = lambda v: "n/a" if v is None else f"{100 * v:.2f} %"
  print(f"adaptive: AP {pct(a['AP'])} at {a['events_per_s']:.0f} events/s "
        f"(thresholds {a['th_min']:.3g}-{a['th_max']:.3g}); fixed settings "
        f"at that rate: AP {pct(fx['AP'])}; wrote {path} and {png}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
