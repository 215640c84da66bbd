"""Where a trained detector loses its AP: by box size, by events per box.

  python -m experiments.diagnose --workdir=W [--configs=base]
      [--split=validation] [--checkpoint=best] [--out=W/diagnostics]

Restores the checkpoint, streams the split of each configuration as the
evaluation does, and writes to --out:
  diagnostics.json   per configuration: COCO AP / AP50 in bins of box size
                     (sqrt(w h), px) and of events inside the box in its
                     window, the share of GT boxes with < 10 events, and
                     the run's validation AP against step (metrics.jsonl);
  ap_by_size.png, ap_by_events.png, val_ap.png   the same as figures.
Design choices are made on the validation split (the default); the test
split is for the final numbers only.
"""

from __future__ import annotations

import json
import pathlib

from absl import flags
from absl import logging

from data_pipeline import sources
from evdg.applications import plotting
from evdg.core import command_line as cli
from evdg.core import sensors
from evdg.data import input_pipeline
from evdg.evaluation import diagnostics
from evdg.evaluation import protocol as eval_protocol
from evdg.evaluation import streaming as evaluation
from evdg.training import metrics_log

PROG = "python -m experiments.diagnose"
FLAGS = flags.FlagValues()
_WORKDIR = cli.define_workdir(FLAGS)
_CONFIGS = flags.DEFINE_string("configs", "base",
                               "all, or comma-separated names.",
                               flag_values=FLAGS)
_SPLIT = cli.define_split(FLAGS, "validation", "Split.")
_CHECKPOINT = cli.define_checkpoint(FLAGS)
_OUT = flags.DEFINE_string("out", None, "Output dir (default W/diagnostics).",
                           flag_values=FLAGS)


def diagnose(workdir, configs, split="validation", checkpoint="best"):
  """Breakdown per configuration (see the module docstring)."""
  config, model, variables, step, (h, w) = sources.load_trained(
      workdir, checkpoint)
  source = input_pipeline.open_split(sources.from_config(config), split,
                                     configs,
                                     config.data.get("train_sequences", ""))
  protocol = eval_protocol.get_protocol(config.eval.protocol, height=h,
                                        width=w)
  out = {"workdir": str(workdir), "split": split, "step": int(step),
         "configs": {}}
  eval_step = None
  for name in configs:
    frames, eval_step = evaluation.predict_split(
        model, variables, source, name, eval_cfg=config.eval,
        data_cfg=config.data, height=h, width=w, eval_step=eval_step)
    events = [source.frame(name, f["sequence_id"], f["frame_index"])["events"]
              for f in frames]
    out["configs"][name] = diagnostics.breakdown(
        frames, events, height=h, width=w, protocol=protocol,
        num_classes=config.model.num_classes)
  rows = metrics_log.read_metrics(pathlib.Path(workdir) / "metrics.jsonl")
  out["val_ap"] = [(r["step"], r["val/AP"]) for r in rows if "val/AP" in r]
  return out


def _pct(v) -> str:
  return "-" if v is None else f"{100 * v:.1f} %"


def _bars(result, key, bins, path, title):
  plt = plotting.pyplot()
  names = list(result["configs"])
  fig, ax = plt.subplots(figsize=(6.4, 3.6))
  width = 0.8 / max(len(names), 1)
  for i, name in enumerate(names):
    b = result["configs"][name][key]
    vals = [100 * (b[n]["AP"] or 0.0) for n, _, _ in bins]
    xs = [j + i * width for j in range(len(bins))]
    ax.bar(xs, vals, width, label=name)
    for x, n in zip(xs, (b[n]["n_gt"] for n, _, _ in bins)):
      ax.text(x, 0.5, str(n), ha="center", va="bottom", fontsize=7,
              rotation=90)
  ax.set_xticks([j + 0.4 - width / 2 for j in range(len(bins))])
  ax.set_xticklabels([n for n, _, _ in bins])
  ax.set_ylabel("AP (%)")
  ax.set_title(title + " (numbers: GT boxes)", fontsize=9)
  ax.legend(fontsize=8)
  fig.tight_layout()
  plotting.save(fig, path)


def _val_curve(result, path):
  plt = plotting.pyplot()
  fig, ax = plt.subplots(figsize=(5, 3.2))
  if result["val_ap"]:
    s, ap = zip(*result["val_ap"])
    ax.plot(s, [100 * a for a in ap], "o-")
  ax.set_xlabel("step")
  ax.set_ylabel("validation AP (%)")
  ax.grid(alpha=0.3)
  fig.tight_layout()
  plotting.save(fig, path)


def main(argv=None) -> None:
  """The command: `argv` without the program name (None: sys.argv[1:])."""
  cli.parse_flags_only(FLAGS, argv, prog=PROG, doc=__doc__)
  logging.set_verbosity(logging.WARNING)
  if not _WORKDIR.value:
    cli.usage_error(PROG, "--workdir is required")
  configs = sensors.parse_names(_CONFIGS.value)
  res = diagnose(_WORKDIR.value, configs, _SPLIT.value, _CHECKPOINT.value)
  out = pathlib.Path(_OUT.value or pathlib.Path(_WORKDIR.value) /
                     "diagnostics")
  out.mkdir(parents=True, exist_ok=True)
  (out / "diagnostics.json").write_text(json.dumps(res, indent=1))
  split = res["split"]
  _bars(res, "size", diagnostics.SIZE_BINS, out / "ap_by_size.png",
        f"AP by box size, {split}")
  _bars(res, "events", diagnostics.EVENT_BINS, out / "ap_by_events.png",
        f"AP by events in the box per window, {split}")
  _val_curve(res, out / "val_ap.png")
  for name, r in res["configs"].items():
    print(f"{name}: {r['n_gt']} GT boxes, "
          f"{100 * r['share_gt_lt10_events']:.1f} % with < 10 events")
    for key in ("size", "events"):
      print("  AP by " + key + ": " + "  ".join(
          f"{b}: {_pct(v['AP'])} ({v['n_gt']} GT)"
          for b, v in r[key].items()))
  print(f"wrote {out}")


if __name__ == "__main__":
  main()
