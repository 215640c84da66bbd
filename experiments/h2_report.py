"""What the H2 regulariser did to trained SSMS runs.

  python -m experiments.h2_report --workdirs=workdirs/ssms_h2,workdirs/ssms_no_h2
      [--checkpoint=best] [--out=DIR]

For each workdir (an S5 backbone): the band-limited H2 energy
(1/π)∫_band ‖G(e^{jω})‖_F² dω of every S5 layer (`evdg.models.h2`, the
band the run's config names, `loss.h2_band`, rad per model step) and the
energy over the whole band [0, π], for the trained parameters and for the
same config's initial parameters (its seed); the band's share of the whole
energy; and, from `metrics.jsonl`, the weighted term's share of the
training loss (weight · train/h2 / train/total_loss) at the first and last
logged steps. Runs trained with weight 0 log no `train/h2`: their share is
0 and their band energy is computed here all the same, which is what a
with/without comparison needs.

Writes --out (default: the first workdir)/h2_report.json ({"records":
[...]}: one record per workdir: workdir, name, h2_weight, band, step,
val_AP (the chosen checkpoint's validation AP when logged), per_layer
{path: {"band", "full", "band_init", "full_init"}}, band / full / band_init
/ full_init (sums over the layers), band_share, loss_share_first,
loss_share_last) and prints one table row per workdir.
"""

from __future__ import annotations

import json
import pathlib
from typing import Any

from absl import flags
from absl import logging
import jax
import numpy as np

from evdg.core import command_line as cli
from evdg.models import detector
from evdg.models import h2 as h2_lib
from evdg.training import checkpoint as ckpt_lib
from evdg.training import metrics_log
from evdg.training import optim
from evdg.training import state as train_state_lib

# The module's own flags: it is imported beside other experiments (tests,
# notebooks) whose global flags share these names.
FLAGS = flags.FlagValues()
flags.DEFINE_list("workdirs", None, "SSMS training workdirs.",
                  flag_values=FLAGS)
cli.define_checkpoint(FLAGS)
flags.DEFINE_string("out", None, "Output folder (default: the first "
                    "workdir).", flag_values=FLAGS)
_PROG = "python -m experiments.h2_report"

FULL_BAND = (0.0, float(np.pi))


def _energies(params, config) -> dict[str, dict[str, float]]:
  """{layer path: {"band", "full"}} of the S5 layers in `params`."""
  s5 = config.model.backbone.get("s5", {})
  kw = dict(step_scale=float(s5.get("step_scale", 1.0)),
            discretization=s5.get("discretization", "bilinear"))
  band = h2_lib.h2_per_layer(params, tuple(config.loss.h2_band), **kw)
  full = h2_lib.h2_per_layer(params, FULL_BAND, **kw)
  return {k: {"band": float(band[k]), "full": float(full[k])} for k in band}


def initial_params(config, height: int, width: int):
  """The parameters the run started from (its config and seed)."""
  model = detector.from_config(config.model)
  tx, _ = optim.make_optimizer(config.optim, config.train.steps)
  state = train_state_lib.create_train_state(
      config, model, tx, jax.random.key_data(jax.random.key(config.seed)),
      height, width)
  return state.params


def loss_shares(rows: list[dict], weight: float) -> tuple[float, float]:
  """weight · train/h2 / train/total_loss at the first and last training
  rows of a metrics log (0, 0 when the run logged no H2 term)."""
  train = [r for r in rows if "train/total_loss" in r]
  share = []
  for r in (train[:1] + train[-1:]) if train else []:
    h2 = r.get("train/h2")
    total = r["train/total_loss"]
    share.append(weight * h2 / total if h2 is not None and total else 0.0)
  if not share:
    return 0.0, 0.0
  return share[0], share[-1]


def report(workdir, checkpoint: str = "best") -> dict[str, Any]:
  """The record of one workdir (see the module docstring).

  Raises:
    ValueError: the run's backbone has no S5 layers.
    errors.CheckpointError: no such checkpoint.
  """
  workdir = pathlib.Path(workdir)
  config, _, variables, step, (h, w) = ckpt_lib.load_trained(workdir,
                                                             checkpoint)
  trained = _energies(variables["params"], config)
  if not trained:
    raise ValueError(f"{workdir}: the model ({config.model.name}) has no S5 "
                     "layers; the H2 regulariser applies to SSMS runs only")
  init = _energies(initial_params(config, h, w), config)
  per_layer = {k: {"band": v["band"], "full": v["full"],
                   "band_init": init[k]["band"], "full_init": init[k]["full"]}
               for k, v in trained.items()}
  sums = {key: sum(v[key] for v in per_layer.values())
          for key in ("band", "full", "band_init", "full_init")}
  weight = float(config.loss.get("h2_weight", 0.0))
  rows = metrics_log.read_metrics(workdir / "metrics.jsonl")
  first, last = loss_shares(rows, weight)
  val = [r["val/AP"] for r in rows if r.get("step") == step and "val/AP" in r]
  return {"workdir": str(workdir), "name": config.name, "h2_weight": weight,
          "band": list(config.loss.h2_band), "step": int(step),
          "val_AP": val[-1] if val else None, "per_layer": per_layer, **sums,
          "band_share": sums["band"] / sums["full"] if sums["full"] else None,
          "loss_share_first": first, "loss_share_last": last}


def table(records) -> str:
  """A markdown table of the records, one row per workdir."""
  lines = ["| run | H2 weight | step | val AP | band energy (init -> "
           "trained) | whole band (init -> trained) | band share | H2 share "
           "of the loss (first -> last) |", "|---" * 8 + "|"]
  for r in records:
    ap = "–" if r["val_AP"] is None else f"{100 * r['val_AP']:.2f}"
    lines.append(
        f"| {r['name']} | {r['h2_weight']:g} | {r['step']} | {ap} | "
        f"{r['band_init']:.3g} -> {r['band']:.3g} | {r['full_init']:.3g} -> "
        f"{r['full']:.3g} | {r['band_share']:.3g} | "
        f"{r['loss_share_first']:.2%} -> {r['loss_share_last']:.2%} |")
  return "\n".join(lines)


def main(argv=None):
  cli.parse_flags_only(FLAGS, argv, prog=_PROG, doc=__doc__)
  logging.set_verbosity(logging.WARNING)
  if not FLAGS.workdirs:
    cli.usage_error(_PROG, "--workdirs is required")
  try:
    records = [report(wd, FLAGS.checkpoint) for wd in FLAGS.workdirs]
  except ValueError as e:
    cli.usage_error(_PROG, str(e))
  out = pathlib.Path(FLAGS.out or FLAGS.workdirs[0])
  out.mkdir(parents=True, exist_ok=True)
  path = out / "h2_report.json"
  path.write_text(json.dumps({"records": records}, indent=1))
  print(table(records))
  print(f"wrote {path}")


if __name__ == "__main__":
  main()
