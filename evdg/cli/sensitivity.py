"""Command line: sensitivity maps of a trained workdir over sensor settings.

  python -m evdg.sensitivity --workdir=DIR [--grid=default|small]
      [--thresholds=0.1,0.25,...] [--refractory_us=10,1000,...]
      [--fovs=stored|45,90,...] [--maps=th_tr,thp_thn] [--split=test]
      [--checkpoint=best] [--data_dir=DIR]
  python -m evdg.sensitivity --compare DIR_A DIR_B ... [--out=FILE.png]

The first form restores the checkpoint, evaluates it on the split's
sequences for every setting of the grid -- symmetric threshold th x
refractory period T_r at each FoV (default: every FoV with kept frames),
and th_p x th_n at E_base's T_r (10 us) and FoV (90 deg) -- on events
simulated again from the frames a `--keep_frames` build stored
(`data_pipeline.resimulated_source`), scored by the evaluation's own COCO
protocol, and writes `DIR/sensitivity.json` (one record per cell: th_p,
th_n, refractory_us, fov_deg, AP, AP50, events_per_s; meta: split,
checkpoint, grid, preset) and `DIR/sensitivity_<map>.png`
(`sensitivity_th_tr_fov90.png`, ..., `sensitivity_thp_thn.png`).
The second draws the maps of several such workdirs side by side.

This module is wiring only; the maps are `evdg.applications.sensitivity`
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
from evdg.applications import sensitivity as maps_lib
from evdg.core import command_line as cli
from evdg.core import errors
from evdg.training import checkpoint as ckpt_lib

FLAGS = flags.FlagValues()
cli.define_workdir(FLAGS)
cli.define_checkpoint(FLAGS)
cli.define_split(FLAGS, "test", "Dataset split whose sequences are evaluated.")
flags.DEFINE_string("grid", "default", "default (5 x 5 per map) | small "
                    "(2 x 2: tests, quick looks): the values not given by "
                    "--thresholds / --refractory_us.", flag_values=FLAGS)
flags.DEFINE_string("thresholds", None, "Contrast thresholds, log units "
                    "(default grid: 0.1,0.25,0.5,0.75,1).", flag_values=FLAGS)
flags.DEFINE_string("refractory_us", None, "Refractory periods, us (default "
                    "grid: 10,1000,10000,25000,50000).", flag_values=FLAGS)
flags.DEFINE_string("fovs", "stored", "FoVs (deg) of the th x T_r maps: "
                    "'stored' (every FoV with kept frames) or a list.",
                    flag_values=FLAGS)
flags.DEFINE_string("maps", "th_tr,thp_thn", "Which maps: th_tr, thp_thn.",
                    flag_values=FLAGS)
cli.define_data_dir(FLAGS, of_run=True)
flags.DEFINE_bool("compare", False, "Draw the sensitivity maps of the "
                  "workdirs given as arguments side by side.",
                  flag_values=FLAGS)
flags.DEFINE_string("out", "sensitivity_compare.png", "With --compare: the "
                    "PNG to write.", flag_values=FLAGS)

PROG = "python -m evdg.sensitivity"


def _grid(f, fovs):
  """The grid of the flags (`maps_lib.make_grid`; ValueError if bad)."""
  return maps_lib.make_grid(
      f.grid, fovs=fovs, thresholds=f.thresholds,
      refractory_us=f.refractory_us,
      maps=[m.strip() for m in f.maps.split(",") if m.strip()])


def _fovs(f):
  """--fovs: None for 'stored', else the FoVs (ValueError if bad)."""
  if f.fovs.strip() == "stored":
    return None
  return maps_lib.parse_values(f.fovs, "--fovs")


def sensitivity_workdir(workdir, grid_flags, *, checkpoint="best",
                        split="test", data_dir=None, log=print) -> dict:
  """Evaluates a workdir over the grid of `grid_flags` (the flag values
  grid, thresholds, refractory_us, fovs, maps); writes sensitivity.json
  and the PNGs; returns the sensitivity.json content.

  Raises:
    ValueError: invalid grid values.
    errors.EvdgError: missing frames or boxes (the message has the build
      command), a damaged file, an unusable checkpoint.
  """
  f = grid_flags
  explicit = _fovs(f)
  _grid(f, explicit or (maps_lib.BASE.fov_deg,))  # refuse bad values first
  config = ckpt_lib.load_config(workdir)
  data = resimulated_source.ResimulatedDataset.from_config(config, data_dir)
  fovs = explicit
  if fovs is None:
    data.check(split, ())  # no frames at all: the command that keeps them
    fovs = data.stored_fovs(split)
  grid = _grid(f, fovs)
  data.check(split, grid.needed_fovs())
  config, model, variables, step, (h, w) = sources.load_trained(workdir,
                                                                checkpoint)
  n = len(maps_lib.cells(grid))
  log(f"Sensitivity of {workdir} (step {step}, {checkpoint}) on the {split} "
      f"split: {n} cells, grid {grid.name}, FoVs "
      f"{', '.join(f'{v:g}' for v in grid.needed_fovs())} deg")
  records, timing = maps_lib.run_grid(
      grid, data, split=split, model=model, variables=variables,
      eval_cfg=config.eval, data_cfg=config.data, height=h, width=w,
      num_classes=config.model.num_classes,
      train_sequences=config.data.get("train_sequences", ""), log=log)
  result = maps_lib.sensitivity_result(records, grid, {
      "name": config.name, "checkpoint": checkpoint, "step": int(step),
      "split": split, "preset": data.preset.name, "data_dir": data.data_dir,
      "height": h, "width": w, **timing})
  maps_lib.write_sensitivity(workdir, result)
  maps_lib.write_heatmaps(workdir, result)
  return result


def main(argv: Sequence[str] | None = None) -> int:
  """CLI entry point; `argv` without the program name. Returns the exit
  status: 0, 1 for missing or damaged data or checkpoints, 2 for usage
  errors (bad grid values included)."""
  rest = cli.parse(FLAGS, argv, prog=PROG, doc=__doc__)
  f = FLAGS
  logging.set_verbosity(logging.WARNING)  # orbax logs every file at INFO
  try:
    if f.compare:
      if not rest:
        cli.usage_error(PROG, "--compare needs at least one workdir")
      results = {}
      for d in rest:
        res = maps_lib.load_sensitivity(d)
        title = res["meta"].get("name") or d
        results[title if title not in results
                else os.path.basename(os.path.normpath(d))] = res
      print(maps_lib.compare_figure(results, f.out))
      return 0
    if rest:
      cli.usage_error(PROG, f"unexpected arguments: {rest}")
    if not f.workdir:
      cli.usage_error(PROG, "--workdir (or --compare DIR ...) is required")
    try:  # bad grid values are usage errors, found before anything loads
      _fovs(f)
      _grid(f, _fovs(f) or (maps_lib.BASE.fov_deg,))
    except ValueError as e:
      cli.usage_error(PROG, str(e))
    res = sensitivity_workdir(f.workdir, f, checkpoint=f.checkpoint,
                              split=f.split, data_dir=f.data_dir)
  except (errors.EvdgError, FileNotFoundError) as e:
    # The message names the file and the command that fixes it.
    print(f"{PROG}: error: {e}", file=sys.stderr)
    return 1
  print(maps_lib.markdown(res))
  print(f"wrote {os.path.join(f.workdir, maps_lib.SENSITIVITY_FILE)} and "
        f"{len(res['meta']['maps'])} maps (sensitivity_<map>.png); "
        f"{res['meta']['settings']} settings in "
        f"{res['meta']['seconds']:.1f} s")
  return 0


if __name__ == "__main__":
  sys.exit(main())
