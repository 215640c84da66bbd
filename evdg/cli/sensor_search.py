"""Command line: the sensor setting a detector sees best under an event budget.

  python -m evdg.sensor_search --workdir=DIR --split=validation --fov=90
      --max_events_per_s=R [--init=base] [--steps=10] [--lr=0.3]
      [--smooth_points=4] [--batches=0] --out=F.json

Restores the checkpoint and runs projected gradient steps on
(th_p, th_n, T_r) at the FoV (`evdg.applications.sensor_search`: the
exact loss, the relaxed sensor's gradient, the budget kept by raising the
thresholds) on fixed batches of the split's kept frames, then measures the
best setting with the exact simulator on the whole split. Writes F.json:
{"setting": {...}, "AP", "AP50", "events_per_s", "evaluations",
"trajectory": [{"setting", "loss", "events_per_s"}], ...}: AP and
events_per_s of the final setting over the split; `evaluations` the
settings evaluated over the whole split (one), `loss_evaluations` the
gradient steps on the batches. docs/sensor_search.md.

This module is wiring only.
"""

from __future__ import annotations

import sys
from typing import Sequence

from absl import flags

from data_pipeline import resimulated_source
from evdg.applications import sensitivity as maps_lib
from evdg.applications import sensor_grad
from evdg.applications import sensor_search
from evdg.cli import sensor_grad as sensor_grad_cli
from evdg.core import command_line as cli
from evdg.core import errors
from evdg.core import sensors
from evdg.data import input_pipeline
from evdg.training import checkpoint as ckpt_lib

PROG = "python -m evdg.sensor_search"
FLAGS = flags.FlagValues()
cli.define_workdir(FLAGS, "A trained workdir.")
cli.define_checkpoint(FLAGS)
cli.define_split(FLAGS, "validation", "Split whose kept frames are searched "
                 "and evaluated.")
flags.DEFINE_float("fov", 90.0, "Field of view (deg): one the dataset "
                   "renders.", flag_values=FLAGS)
flags.DEFINE_float("max_events_per_s", None, "The event-rate budget "
                   "(events per second of sensor time).", flag_values=FLAGS)
flags.DEFINE_string("init", "base", "Starting thresholds and refractory "
                    "period: a paper name or th_p=..,th_n=..,"
                    "refractory_us=..,fov=.. (its FoV is replaced by "
                    "--fov).", flag_values=FLAGS)
flags.DEFINE_integer("steps", 10, "Gradient steps.", flag_values=FLAGS)
flags.DEFINE_float("lr", 0.3, "First step's length, log units.",
                   flag_values=FLAGS)
sensor_grad_cli.define_batch_flags(FLAGS, 0)
flags.DEFINE_float("temperature", 0.2, "Soft crossings' temperature.",
                   flag_values=FLAGS)
flags.DEFINE_enum("smooth_points", "4",
                  [str(k) for k in sensor_grad.SMOOTHING_DESIGNS],
                  "Gradients averaged per step over a two-level design "
                  "around the setting (1: the setting's own).",
                  flag_values=FLAGS)
flags.DEFINE_string("out", None, "The JSON file to write.",
                    flag_values=FLAGS)
cli.define_data_dir(FLAGS, of_run=True)
cli.define_verbosity(FLAGS)


def search_workdir(f, init: sensors.SensorConfig, log=print) -> dict:
  """The search of the flags' values `f` from `init`, its best setting
  measured over the split (the result JSON's content)."""
  probe = sensor_grad_cli.open_probe(
      f.workdir, init, checkpoint=f.checkpoint, split=f.split,
      batches=f.batches, batch_size=f.batch_size, seq_len=f.seq_len,
      mode="straight_through", temperature=f.temperature,
      smooth_points=int(f.smooth_points),
      smooth_radius=sensor_grad.FD_STEP / 2, data_dir=f.data_dir)
  config = ckpt_lib.load_config(f.workdir)
  data = resimulated_source.ResimulatedDataset.from_config(config,
                                                           f.data_dir)
  sequences = config.data.get("train_sequences", "")

  def split_rate(v) -> float:
    # Events per second over the split at a log setting (no detector).
    name = maps_lib.setting_name(sensor_grad.setting_of(v, init.fov_deg))
    src = input_pipeline.open_split(data, f.split, [name], sequences)
    return maps_lib.events_per_second(src, name)[0]

  res = sensor_search.search(probe, init, f.max_events_per_s,
                             steps=f.steps, lr=f.lr, log=log,
                             split_rate=split_rate)
  best = sensor_search.best_sensor(res)
  got, cost, _ = maps_lib.evaluate_setting(
      maps_lib.setting_name(best), data, split=f.split, model=probe.model,
      variables=probe.variables, eval_cfg=config.eval, data_cfg=config.data,
      height=probe.height, width=probe.width,
      num_classes=config.model.num_classes, train_sequences=sequences)
  res.update(AP=got["AP"], AP50=got["AP50"],
             events_per_s=got["events_per_s"], evaluations=1,
             evaluation_seconds=round(cost["events_s"] + cost["evaluate_s"],
                                      2),
             workdir=str(f.workdir), split=f.split)
  return res


def main(argv: Sequence[str] | None = None) -> int:
  """CLI entry point; `argv` without the program name. Returns the exit
  status: 0, 1 for missing data, an unreachable budget or checkpoints, 2
  for usage errors."""
  cli.parse_flags_only(FLAGS, argv, prog=PROG, doc=__doc__)
  f = FLAGS
  cli.apply_verbosity(f)
  if not f.workdir:
    cli.usage_error(PROG, "--workdir is required")
  if f.max_events_per_s is None:
    cli.usage_error(PROG, "--max_events_per_s is required")
  if not f.out or not f.out.endswith(".json"):
    cli.usage_error(PROG, f"--out must name a .json file, got {f.out!r}")
  if f.steps < 0 or not f.lr > 0 or not f.temperature > 0:
    cli.usage_error(PROG, "--steps >= 0, --lr > 0 and --temperature > 0 "
                    "are required")
  try:
    init = sensors.parse_setting(f.init).replace(name="init",
                                                 fov_deg=float(f.fov))
  except ValueError as e:
    cli.usage_error(PROG, f"--init / --fov: {e}")
  try:
    res = search_workdir(f, init)
    sensor_grad_cli.write_json(f.out, res)
  except (errors.EvdgError, FileNotFoundError) as e:
    print(f"{PROG}: error: {e}", file=sys.stderr)
    return 1
  s = res["setting"]
  ap = res["AP"]
  print(f"th_p {s['th_p']:.3f}, th_n {s['th_n']:.3f}, refractory "
        f"{s['refractory_us']:.0f} us at {s['fov']:g} deg: AP "
        f"{'n/a' if ap is None else f'{100 * ap:.2f} %'}, "
        f"{res['events_per_s']:.4g} events/s (budget "
        f"{res['budget']:.4g}); wrote {f.out}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
