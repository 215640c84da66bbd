"""Command line: export a trained streaming detector with `jax.export`.

  python -m evdg.export --workdir=DIR --out=FILE [--checkpoint=best]
      [--window_ms=<the trained window>] [--conf_threshold=0.001]
      [--platforms=cpu]

Restores the run (`data_pipeline.sources.load_for_window`: the input size
from its `config.json`, S5 steps scaled to the window) and writes FILE,
exactly that path: a zip of `model.jaxexport` (the serialised function
one window's uint8 stacked histogram [1, 2 n_bins, H, W] + reset flag +
recurrent state -> the window's detections after NMS + the new state,
parameters baked in) and `meta.json` (input size, n_bins, window, classes,
the state's order, thresholds, versions, the checkpoint step).
`evdg.applications.exported.load(FILE)` runs it with jax and NumPy only;
docs/export.md shows it without evdg at all.

--platforms=cpu,cuda lowers one module for both (no GPU needed to export);
the default is the CPU alone. A missing checkpoint, an --out that is a
directory or in a missing folder end with one line naming it and the fix.

This module is wiring only; the work is `evdg.applications.exported`.
"""

from __future__ import annotations

import math
import pathlib
import sys
import time
from typing import Sequence

from absl import flags
from absl import logging

from data_pipeline import prophesee
from data_pipeline import schema
from data_pipeline import sources
from evdg.applications import exported
from evdg.core import command_line as cli
from evdg.core import errors

FLAGS = flags.FlagValues()
cli.define_workdir(FLAGS)
cli.define_checkpoint(FLAGS)
flags.DEFINE_string("out", None, "The file to write (a zip; e.g. "
                    "model.jaxexport).", flag_values=FLAGS)
flags.DEFINE_float("window_ms", None, "Event window length in ms (default: "
                   "the trained window).", flag_values=FLAGS)
flags.DEFINE_float("conf_threshold", None, "Objectness x class confidence "
                   "before NMS (default: config.eval.conf_threshold).",
                   flag_values=FLAGS)
flags.DEFINE_list("platforms", ["cpu"], "Platforms to lower for, e.g. "
                  "cpu or cpu,cuda.", flag_values=FLAGS)

PROG = "python -m evdg.export"


def check_out(out: str) -> pathlib.Path:
  """--out as a path whose folder exists, or a usage error naming it."""
  path = pathlib.Path(out)
  if path.is_dir():
    cli.usage_error(PROG, f"--out={out} is a directory; give a file name, "
                    f"e.g. --out={path / 'model.jaxexport'}")
  if not path.parent.is_dir():
    cli.usage_error(PROG, f"--out={out}: folder {path.parent} does not "
                    f"exist; create it (mkdir -p {path.parent}) or write "
                    "elsewhere")
  return path


def window_us(window_ms: float) -> int:
  """--window_ms as whole microseconds (> 0), or a usage error."""
  us = round(window_ms * 1000) if math.isfinite(window_ms) else 0
  if us <= 0 or abs(us - window_ms * 1000) > 1e-6:
    cli.usage_error(PROG, f"--window_ms={window_ms:g} must be a positive "
                    "whole number of microseconds, e.g. --window_ms=50")
  return int(us)


def class_names(config) -> list[str]:
  """The run's class names by label id: the synthetic dataset's, or the
  Prophesee dataset's its mixture names; class_<k> where unknown."""
  n = int(config.model.num_classes)
  names = None
  if config.data.get("source", "synthetic") == "synthetic":
    names = schema.CLASS_NAMES
  else:
    for m in str(config.mixture.names).split(","):
      try:
        names = prophesee.get_spec(m.strip()).class_names
        break
      except ValueError:
        continue  # a mixture name that is no Prophesee dataset
  if names is None or len(names) != n:
    names = [f"class_{k}" for k in range(n)]
  return list(names)


def export_workdir(workdir, out, *, checkpoint="best", window=None,
                   conf_threshold=None, platforms=("cpu",)) -> dict:
  """Restores `workdir` and writes its export to `out`.

  Args:
    workdir: a training workdir.
    out: the file to write.
    checkpoint: best | last | a step.
    window: window length in us (None: the trained one).
    conf_threshold: overrides `config.eval.conf_threshold`.
    platforms: `exported.check_platforms`.

  Returns:
    The meta.json written, with `seconds` (the export's wall time) and
    `bytes` (the file's size) added.
  """
  from evdg.training import checkpoint as ckpt_lib  # pylint: disable=g-import-not-at-top
  trained_us = int(sources.from_config(
      ckpt_lib.load_config(workdir)).window_us())
  us = int(window or trained_us)
  config, model, variables, step, (h, w), _ = sources.load_for_window(
      workdir, checkpoint, us)
  if conf_threshold is not None:
    config.eval.conf_threshold = float(conf_threshold)
  t0 = time.perf_counter()
  blob, meta = exported.export_model(
      model, variables, height=h, width=w, data_cfg=config.data,
      eval_cfg=config.eval, platforms=platforms,
      meta={"window_us": us, "trained_window_us": trained_us,
            "classes": [{"id": k, "name": n}
                        for k, n in enumerate(class_names(config))],
            "checkpoint_step": int(step),
            "workdir": str(pathlib.Path(workdir).resolve()),
            "model": str(config.model.get("name", "")),
            "backbone": str(config.model.backbone.temporal)})
  path = exported.write(out, blob, meta)
  return dict(meta, seconds=time.perf_counter() - t0,
              bytes=path.stat().st_size)


def main(argv: Sequence[str] | None = None) -> int:
  """CLI entry point; `argv` without the program name."""
  cli.parse_flags_only(FLAGS, argv, prog=PROG, doc=__doc__)
  logging.set_verbosity(logging.WARNING)  # orbax logs each file at INFO
  f = FLAGS
  if not f.workdir or not f.out:
    cli.usage_error(PROG, "--workdir and --out are required")
  out = check_out(f.out)
  us = window_us(f.window_ms) if f.window_ms is not None else None
  c = f.conf_threshold
  if c is not None and not (math.isfinite(c) and 0.0 <= c <= 1.0):
    cli.usage_error(PROG, f"--conf_threshold={c:g} must be in [0, 1]")
  try:
    platforms = exported.check_platforms(f.platforms)
  except ValueError:
    cli.usage_error(PROG, f"--platforms={','.join(f.platforms)}: give "
                    f"distinct names of {', '.join(exported.PLATFORMS)}, "
                    "e.g. --platforms=cpu,cuda")
  try:
    meta = export_workdir(f.workdir, out, checkpoint=f.checkpoint,
                          window=us, conf_threshold=c, platforms=platforms)
  except (errors.EvdgError, FileNotFoundError) as e:
    # A missing workdir or checkpoint: the message names it.
    print(f"error: {e}", file=sys.stderr)
    return 1
  print(f"step {meta['checkpoint_step']} of {f.workdir} -> {out} "
        f"({meta['bytes'] / 2**20:.2f} MiB, {','.join(meta['platforms'])}, "
        f"exported in {meta['seconds']:.1f} s): input uint8 "
        f"{meta['input']['shape']} per {meta['window_us'] / 1e3:g} ms "
        f"window, {len(meta['state'])} state arrays, up to "
        f"{meta['max_detections']} detections")
  return 0


if __name__ == "__main__":
  sys.exit(main())
