"""Command line: the gradient of the detection loss with respect to the sensor.

  python -m evdg.sensor_grad --workdir=DIR --split=validation
      --sensor=th_p=0.4,th_n=0.6,refractory_us=300,fov=90 [--batches=N]
      --out=F.json [--mode=straight_through|soft|secant]
      [--temperature=0.2] [--smooth_points=4|1|8] [--fd_step=0.15]
      [--secant_step=0.15]

Restores the checkpoint, simulates fixed batches of the split's kept
frames (a `--keep_frames` build) at the setting, and writes F.json:
{"loss", "grad": {"th_p", "th_n", "refractory_us"}, "fd": {...}, ...}:
the gradient of the detector's training loss (the detector frozen) through
the relaxed sensor, and central finite differences of the same loss under
the exact simulator, both per unit of log setting. The relaxation and the
choice of the difference step: docs/sensor_search.md.

This module is wiring only; the objective is
`evdg.applications.sensor_grad`.
"""

from __future__ import annotations

import json
import os
import sys
from typing import Sequence

from absl import flags

from data_pipeline import randomized_source
from data_pipeline import resimulated_source
from data_pipeline import sources
from evdg.applications import sensor_grad
from evdg.core import command_line as cli
from evdg.core import errors
from evdg.core import sensors
from evdg.core import storage
from evdg.events import secant_sim
from evdg.training import checkpoint as ckpt_lib

PROG = "python -m evdg.sensor_grad"
FLAGS = flags.FlagValues()
cli.define_workdir(FLAGS, "A trained workdir.")
cli.define_checkpoint(FLAGS)
cli.define_split(FLAGS, "validation", "Split whose kept frames make the "
                 "batches.")
flags.DEFINE_string("sensor", None, "The setting: th_p=..,th_n=..,"
                    "refractory_us=..,fov=.. (or a paper name).",
                    flag_values=FLAGS)


def define_batch_flags(flag_values, batches: int) -> None:
  """--batches (default `batches`), --batch_size, --seq_len: the probe's
  fixed batches (`open_probe`), for this command and sensor_search."""
  flags.DEFINE_integer("batches", batches, "Batches of the split (0 = "
                       "all).", flag_values=flag_values)
  flags.DEFINE_integer("batch_size", 4, "Sequences per batch.",
                       flag_values=flag_values)
  flags.DEFINE_integer("seq_len", 0, "Windows per sequence (0 = the run's "
                       "train.seq_len).", flag_values=flag_values)


define_batch_flags(FLAGS, 2)
flags.DEFINE_enum("mode", "straight_through", list(sensor_grad.MODES),
                  "soft: the "
                  "relaxed simulator forward and backward; straight_through:"
                  " the exact forward, the relaxed gradient; secant: the "
                  "exact forward, the exact histograms' secant as gradient.",
                  flag_values=FLAGS)
flags.DEFINE_float("secant_step", secant_sim.STEP, "The "
                   "secant's half-width, log units (--mode=secant).",
                   flag_values=FLAGS)
flags.DEFINE_float("temperature", 0.2, "Soft crossings' temperature "
                   "(thresholds).", flag_values=FLAGS)
flags.DEFINE_float("refractory_temperature", 0.1, "Soft refractory gate's "
                   "temperature (refractory periods).", flag_values=FLAGS)
flags.DEFINE_float("fd_step", sensor_grad.FD_STEP, "Central difference step "
                   "of the exact loss, log units.", flag_values=FLAGS)
flags.DEFINE_enum("smooth_points", "4",
                  [str(k) for k in sensor_grad.SMOOTHING_DESIGNS],
                  "Gradients averaged over a two-level design of half-width"
                  " fd_step / 2 around the setting (1: the setting's own).",
                  flag_values=FLAGS)
flags.DEFINE_string("out", None, "The JSON file to write.",
                    flag_values=FLAGS)
cli.define_data_dir(FLAGS, of_run=True)
cli.define_verbosity(FLAGS)


def open_probe(workdir, sensor: sensors.SensorConfig, *, checkpoint="best",
               split="validation", batches=2, batch_size=4, seq_len=0,
               mode="soft", temperature=0.1, refractory_temperature=0.1,
               secant_step=secant_sim.STEP, smooth_points=1,
               smooth_radius=sensor_grad.FD_STEP / 2,
               data_dir=None) -> sensor_grad.Probe:
  """The frozen detector of `workdir` and fixed batches of `split`'s kept
  frames at `sensor`'s FoV (`sensor_grad.Probe`).

  Raises:
    errors.EvdgError: no kept frames of the split and FoV (the message has
      the command that stores them), no built configuration for its boxes,
      an unusable checkpoint.
  """
  sensor_grad.check_setting(sensor)
  config = ckpt_lib.load_config(workdir)
  data = resimulated_source.ResimulatedDataset.from_config(config, data_dir)
  data.check(split, [sensor.fov_deg])
  config, model, variables, _, (h, w) = sources.load_trained(workdir,
                                                             checkpoint)
  frames = randomized_source.InStepFrames(data.preset, split, data.data_dir)
  grid = sensor_grad.sequence_rows(
      data.labels(split, sensor.fov_deg), frames, sensor,
      seq_len=seq_len or int(config.train.seq_len), batch_size=batch_size,
      batches=batches)
  return sensor_grad.Probe(
      model, variables, sensor_grad.collate_batches(
          grid, int(config.data.max_boxes)),
      frames.geometry([sensor]), int(config.data.n_bins),
      int(config.data.clip), h, w, temperature=temperature,
      refractory_temperature=refractory_temperature, mode=mode,
      secant_step=secant_step, smooth_points=smooth_points,
      smooth_radius=smooth_radius)


def write_json(path, obj) -> None:
  """Writes `obj` as JSON to `path` atomically (a full disk: one line)."""
  tmp = f"{path}.tmp"
  try:
    with open(tmp, "w") as fh:
      json.dump(obj, fh, indent=2)
    os.replace(tmp, path)
  except OSError as e:
    raise storage.storage_error(
        f"writing {path}", os.path.dirname(os.path.abspath(path)) or ".",
        e.strerror or str(e), "free space or write elsewhere (--out)"
    ) from None


def main(argv: Sequence[str] | None = None) -> int:
  """CLI entry point; `argv` without the program name. Returns the exit
  status: 0, 1 for missing data or checkpoints, 2 for usage errors."""
  cli.parse_flags_only(FLAGS, argv, prog=PROG, doc=__doc__)
  f = FLAGS
  cli.apply_verbosity(f)
  if not f.workdir:
    cli.usage_error(PROG, "--workdir is required")
  if not f.sensor:
    cli.usage_error(PROG, "--sensor is required (th_p=..,th_n=..,"
                    "refractory_us=..,fov=..)")
  if not f.out or not f.out.endswith(".json"):
    cli.usage_error(PROG, f"--out must name a .json file, got {f.out!r}")
  if not f.fd_step > 0 or not f.temperature > 0 or not (
      f.refractory_temperature > 0) or not f.secant_step > 0:
    cli.usage_error(PROG, "--fd_step, --temperature, "
                    "--refractory_temperature and --secant_step must be > 0")
  if f.batches < 0 or f.batch_size < 1 or f.seq_len < 0:
    cli.usage_error(PROG, "--batches >= 0, --batch_size >= 1 and --seq_len "
                    ">= 0 are required")
  try:
    sensor = sensors.parse_setting(f.sensor)
  except ValueError as e:
    cli.usage_error(PROG, f"--sensor: {e}")
  try:
    probe = open_probe(f.workdir, sensor, checkpoint=f.checkpoint,
                       split=f.split, batches=f.batches,
                       batch_size=f.batch_size, seq_len=f.seq_len,
                       mode=f.mode, temperature=f.temperature,
                       refractory_temperature=f.refractory_temperature,
                       secant_step=f.secant_step,
                       smooth_points=int(f.smooth_points),
                       smooth_radius=f.fd_step / 2,
                       data_dir=f.data_dir)
    res = sensor_grad.gradient_check(probe, sensor, f.fd_step)
    res.update(workdir=str(f.workdir), split=f.split,
               checkpoint=str(f.checkpoint))
    write_json(f.out, res)
  except (errors.EvdgError, FileNotFoundError) as e:
    print(f"{PROG}: error: {e}", file=sys.stderr)
    return 1
  g, d = res["grad"], res["fd"]
  print(f"loss {res['loss']:.4f} (exact {res['exact_loss']:.4f}); "
        + "; ".join(f"{k}: grad {g[k]:+.4f} fd {d[k]:+.4f}"
                    for k in sensor_grad.PARAMS)
        + f"; cosine {res['cosine']}; wrote {f.out}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
