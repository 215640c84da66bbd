"""The study's figures (PNG, matplotlib Agg).

  python -m experiments.figures --workdirs DIR ... --out DIR
      [--fig4_configs=base,e3,e8] [--checkpoint=best] [--no_fig4]

- `ap_bars`: AP per configuration as grouped bars, one panel per backbone,
  one bar per model of that backbone (static vs joint), configurations
  grouped by test set (from results.json).
- `ap_vs_parameter`: AP against each swept parameter -- contrast threshold
  (E1, E_base, E2, E3), refractory period (E_base, E4-E6) and FoV (E7,
  E_base, E8, E9): the configurations that differ from E_base in that
  parameter only, E_base as the common point; one line per model (from
  results.json).
- `predictions_figure`: Figure-4 style: for a few test frames of E_base, E3
  and E8 (configurable; configurations whose data is not built are
  skipped), the event frame with predicted boxes (blue) and ground truth
  (red), one row per model (restores the trained models).
"""

from __future__ import annotations

import pathlib
import sys
from typing import Any, Sequence

from absl import flags
import numpy as np

from evdg.applications import plotting
from evdg.core import command_line as cli
from evdg.core import sensors
from evdg.evaluation import results as results_lib
from evdg.evaluation import streaming as evaluation

# The three swept parameters: which SensorConfig fields each one is, the
# x-axis value of a configuration and its label.
PARAMETERS: dict[str, dict[str, Any]] = {
    "threshold": {"fields": ("pos_threshold", "neg_threshold"),
                  "x": lambda c: c.pos_threshold,
                  "label": "contrast threshold C+ = C- (log units)"},
    "refractory": {"fields": ("refractory_us",),
                   "x": lambda c: c.refractory_us / 1000.0,
                   "label": "refractory period (ms)"},
    "fov": {"fields": ("fov_deg",), "x": lambda c: c.fov_deg,
            "label": "horizontal field of view (deg)"},
}
_SWEPT_FIELDS = tuple(f for p in PARAMETERS.values() for f in p["fields"])


def parameter_sweep(parameter: str) -> list[tuple[str, float]]:
  """The configurations varying only `parameter` from E_base, with E_base.

  Args:
    parameter: "threshold", "refractory" or "fov".

  Returns:
    (config name, x value) pairs sorted by x: E1/E_base/E2/E3 (threshold,
    symmetric thresholds only), E_base/E4/E5/E6 (refractory, ms),
    E7/E_base/E8/E9 (FoV, deg).
  """
  if parameter not in PARAMETERS:
    raise ValueError(f"unknown parameter {parameter!r}; known: "
                     f"{', '.join(PARAMETERS)}")
  p = PARAMETERS[parameter]
  base = sensors.get("base")
  out = []
  for name, c in sensors.PAPER_CONFIGS.items():
    others_equal = all(getattr(c, f) == getattr(base, f)
                       for f in _SWEPT_FIELDS if f not in p["fields"])
    symmetric = c.pos_threshold == c.neg_threshold
    if others_equal and (parameter != "threshold" or symmetric):
      out.append((name, float(p["x"](c))))
  return sorted(out, key=lambda nx: nx[1])


def describe(name: str, res: dict[str, Any],
             workdir: str | None = None) -> tuple[str, str]:
  """(backbone, training set) of an evaluated model.

  The backbone comes from the workdir's config.json (`model.name`, e.g.
  "ssms_cpu") when there is one, else from the run name's prefix; the
  training set is "static" for an E_base-only mixture, "joint" for S_train,
  else the mixture's configurations.
  """
  backbone = None
  if workdir is not None and (pathlib.Path(workdir) / "config.json").exists():
    from evdg.training import checkpoint  # pylint: disable=g-import-not-at-top
    backbone = str(checkpoint.load_config(workdir).model.name).split("_")[0]
  if backbone is None:
    head = str(res.get("meta", {}).get("name", name)).split("_")[0].lower()
    backbone = head if head in ("rvt", "ssms") else "model"
  mix = tuple(res.get("meta", {}).get("train_mixture") or ())
  if mix == ("base",):
    training = "static"
  elif set(mix) == set(sensors.TRAIN_SET) and len(mix) == len(
      sensors.TRAIN_SET):
    training = "joint"
  elif mix:
    training = "+".join(sensors.DISPLAY_NAMES.get(m, m) for m in mix)
  else:
    training = name
  return backbone, training


def ap_bars(columns: dict[str, dict[str, Any]], out_path,
            metric: str = "AP", workdirs: dict[str, str] | None = None,
            title: str = "") -> str:
  """Grouped bars of `metric` (%) per configuration, a panel per backbone.

  Args:
    columns: {model name: results dict (results.json)}.
    out_path: PNG path.
    metric: a metric of results.json's per_config entries.
    workdirs: {model name: workdir} (for `describe`), optional.
    title: figure title.

  Returns:
    out_path.
  """
  plt = plotting.pyplot()
  groups: dict[str, list[tuple[str, str]]] = {}
  for name, res in columns.items():
    bb, tr = describe(name, res, (workdirs or {}).get(name))
    groups.setdefault(bb, []).append((name, tr))
  order = [c for k in sensors.TEST_SETS for c in sensors.TEST_SETS[k]
           if k > 1 or c in sensors.TEST_SETS[1]]
  # Configurations without a number in any model are dropped.
  order = [c for c in dict.fromkeys(order)
           if any(r["per_config"].get(c, {}).get(metric) is not None
                  for r in columns.values())]
  if not order:
    raise ValueError(f"no {metric} value in any of {list(columns)}")
  fig, axes = plt.subplots(len(groups), 1, squeeze=False,
                           figsize=(max(6.0, 0.65 * len(order)),
                                    2.8 * len(groups) + 0.6))
  x = np.arange(len(order))
  for ax, (bb, models) in zip(axes[:, 0], groups.items()):
    width = 0.8 / len(models)
    for i, (name, tr) in enumerate(models):
      vals = [columns[name]["per_config"].get(c, {}).get(metric)
              for c in order]
      ys = np.array([np.nan if v is None else 100 * v for v in vals])
      ax.bar(x - 0.4 + width * (i + 0.5), np.nan_to_num(ys), width,
             label=f"{tr} ({name})")
    # Test-set separators and labels.
    start = 0
    for k, cfgs in sensors.TEST_SETS.items():
      n = sum(c in cfgs for c in order)
      if n:
        ax.axvline(start - 0.5, color="0.7", lw=0.8)
        ax.text(start - 0.4, 0.98, f"$S_{{test}}^{k}$", va="top", fontsize=7,
                color="0.3", transform=ax.get_xaxis_transform())
      start += n
    ax.set_xticks(x, [sensors.DISPLAY_NAMES[c] for c in order], fontsize=8)
    ax.set_xlim(-0.6, len(order) - 0.4)
    # Headroom above the tallest bar for the test-set labels and legend.
    top = max((100 * v for r in columns.values()
               for v in (r["per_config"].get(c, {}).get(metric)
                         for c in order) if v is not None), default=0.0)
    ax.set_ylim(0, max(1.0, 1.3 * top))
    ax.set_ylabel(f"{metric} (%)")
    ax.set_title(bb.upper(), fontsize=9)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(0.0, 0.92),
              ncol=len(models))
  if title:
    fig.suptitle(title, fontsize=9)
  fig.tight_layout()
  return plotting.save(fig, out_path)


def ap_vs_parameter(columns: dict[str, dict[str, Any]], out_path,
                    metric: str = "AP", title: str = "") -> str:
  """`metric` (%) against each swept parameter, one line per model.

  Args:
    columns: {model name: results dict (results.json)}.
    out_path: PNG path.
    metric: a metric of results.json's per_config entries.
    title: figure title.

  Returns:
    out_path. Points without a value are left out of a line; training
    configurations (S_train) are drawn filled, unseen ones hollow.
  """
  plt = plotting.pyplot()
  fig, axes = plt.subplots(1, len(PARAMETERS), figsize=(12.0, 3.4))
  plotted = 0
  for ax, param in zip(axes, PARAMETERS):
    sweep = parameter_sweep(param)
    for i, (name, res) in enumerate(columns.items()):
      pts = [(x, 100 * res["per_config"][c][metric], c) for c, x in sweep
             if res["per_config"].get(c, {}).get(metric) is not None]
      if not pts:
        continue
      color = f"C{i % 10}"
      xs, ys, names = zip(*pts)
      ax.plot(xs, ys, "-", color=color, label=name)
      for x, y, c in pts:
        seen = c in sensors.TRAIN_SET
        ax.plot([x], [y], "o", color=color, mfc=color if seen else "white")
      plotted += 1
    ax.set_xticks([x for _, x in sweep],
                  [f"{sensors.DISPLAY_NAMES[c]}\n{x:g}" for c, x in sweep],
                  fontsize=7)
    ax.set_xlabel(PARAMETERS[param]["label"], fontsize=8)
    ax.set_ylabel(f"{metric} (%)")
    ax.grid(alpha=0.3)
  if not plotted:
    raise ValueError(f"no {metric} value of a swept configuration in "
                     f"{list(columns)}")
  axes[-1].legend(fontsize=7)
  fig.suptitle(title or f"{metric} against each sensor parameter (filled: "
               "in S_train, hollow: unseen)", fontsize=9)
  fig.tight_layout()
  return plotting.save(fig, out_path)


# ---------------------------------------------------------------------------
# Figure 4: predictions on event frames.


def choose_frames(frames: Sequence[dict[str, Any]], source, config: str,
                  k: int) -> list[int]:
  """Positions in `frames` (a `predict_split` stream) of the k frames shown.

  Only the second half of each sequence is eligible, where the recurrent
  state has seen enough history; among those the frames with the most GT
  boxes, then the most events, win (ties keep time order).

  Args:
    frames: per-frame dicts of `evaluation.predict_split`.
    source: the FrameSource the frames came from.
    config: their configuration name.
    k: number of frames (>= 1).

  Returns:
    Up to k positions, ascending.
  """
  if not frames:
    raise ValueError(f"no frames of {config} to choose from")
  length = {}
  for f in frames:
    length[f["sequence_id"]] = max(length.get(f["sequence_id"], 0),
                                   f["frame_index"] + 1)
  cand = [i for i, f in enumerate(frames)
          if f["frame_index"] >= length[f["sequence_id"]] // 2]
  n_ev = [source.frame(config, frames[i]["sequence_id"],
                       frames[i]["frame_index"])["events"].size for i in cand]
  key = [(-len(frames[i]["gt_boxes"]), -e) for i, e in zip(cand, n_ev)]
  order = sorted(range(len(cand)), key=lambda j: key[j])  # stable
  return sorted(cand[j] for j in order[:k])


def predictions_figure(workdirs: Sequence[str], out_path,
                       configs: Sequence[str] = ("base", "e3", "e8"),
                       frames_per_config: int = 1, checkpoint: str = "best",
                       split: str = "test", min_score: float = 0.3,
                       log=print) -> str | None:
  """Figure-4 style: event frames with predictions (blue) and GT (red).

  One row per model (workdir), one column per (configuration, frame). The
  frames are the same for every model: the label frames with the most GT
  boxes (then events) in the second half of the sequences
  (`choose_frames`).

  Args:
    workdirs: trained workdirs (same dataset preset).
    out_path: PNG path.
    configs: configuration names; those whose data is not built are
      skipped (with a log line).
    frames_per_config: frames shown per configuration.
    checkpoint: "best" | "last" | a step, as
    `evdg.training.checkpoint.load_trained`.
    split: dataset split.
    min_score: detections below this class confidence are not drawn (the
      evaluation keeps everything down to conf 0.001).
    log: progress printer.

  Returns:
    out_path, or None when no configuration has data.
  """
  from data_pipeline import layout  # pylint: disable=g-import-not-at-top
  from data_pipeline import reader  # pylint: disable=g-import-not-at-top
  from data_pipeline import sources  # pylint: disable=g-import-not-at-top
  from data_pipeline import visualize  # pylint: disable=g-import-not-at-top
  from matplotlib import patches  # pylint: disable=g-import-not-at-top
  if frames_per_config < 1:
    raise ValueError(f"frames_per_config must be >= 1, got "
                     f"{frames_per_config}")
  names = [sensors.get(c).name for c in configs]
  rows = []  # (model label, {config: frames})
  shown = None  # [(config, position in the prediction stream)]
  source = None
  for wd in workdirs:
    config, model, variables, step, (h, w) = sources.load_trained(
        wd, checkpoint)
    data_dir = config.data.data_dir or layout.default_data_dir()
    if shown is None:
      have = [n for n in names
              if layout.is_built(config.data.preset, n, data_dir, (split,))]
      for n in names:
        if n not in have:
          log(f"[figures] {sensors.DISPLAY_NAMES[n]}: no "
              f"{config.data.preset!r} {split} data in {data_dir}, skipped")
      if not have:
        return None
      source = reader.FrameSource(config.data.preset, split, have, data_dir)
    per_config, eval_step = {}, None
    for n in (have if shown is None else dict.fromkeys(c for c, _ in shown)):
      per_config[n], eval_step = evaluation.predict_split(
          model, variables, source, n, eval_cfg=config.eval,
          data_cfg=config.data, height=h, width=w, eval_step=eval_step)
    if shown is None:
      shown = []
      for n in have:
        shown += [(n, i) for i in choose_frames(per_config[n], source, n,
                                                frames_per_config)]
    rows.append((f"{config.name}\n(step {step})", per_config))
  plt = plotting.pyplot()
  first = rows[0][1][shown[0][0]][shown[0][1]]
  ex0 = source.frame(shown[0][0], first["sequence_id"], first["frame_index"])
  h, w = ex0["height"], ex0["width"]
  fig, axes = plt.subplots(len(rows), len(shown), squeeze=False,
                           figsize=(3.2 * len(shown),
                                    3.2 * len(rows) * h / w + 0.8))
  for r, (label, preds) in enumerate(rows):
    for c, (n, i) in enumerate(shown):
      f = preds[n][i]
      ex = source.frame(n, f["sequence_id"], f["frame_index"])
      ax = axes[r, c]
      ax.imshow(visualize.event_frame(ex["events"], h, w), cmap="gray",
                vmin=0, vmax=255, interpolation="nearest")
      keep = f["det_scores"] >= min_score
      for (x, y, bw, bh) in f["gt_boxes"]:
        ax.add_patch(patches.Rectangle((x - 0.5, y - 0.5), bw, bh,
                                       fill=False, lw=1.0, ec="red"))
      for (x, y, bw, bh) in f["det_boxes"][keep]:
        ax.add_patch(patches.Rectangle((x - 0.5, y - 0.5), bw, bh,
                                       fill=False, lw=1.0, ec="blue"))
      ax.set_xlim(-0.5, w - 0.5)
      ax.set_ylim(h - 0.5, -0.5)
      ax.set_xticks([])
      ax.set_yticks([])
      if r == 0:
        ax.set_title(f"{sensors.DISPLAY_NAMES[n]}, frame "
                     f"{f['frame_index']}", fontsize=8)
      if c == 0:
        ax.set_ylabel(label, fontsize=7)
      ax.text(1, h - 2, f"{int(keep.sum())} det >= {min_score:g}, "
              f"{len(f['gt_boxes'])} GT", color="yellow", fontsize=6)
  fig.suptitle("predictions (blue) vs ground truth (red)", fontsize=9)
  fig.tight_layout()
  return plotting.save(fig, out_path)


def make_all(workdirs: Sequence[str], out_dir, *, fig4: bool = True,
             fig4_configs: Sequence[str] = ("base", "e3", "e8"),
             checkpoint: str = "best", log=print) -> list[str]:
  """Writes every figure of evaluated workdirs into `out_dir`.

  Returns:
    The PNG paths written: ap_bars.png, ap_vs_parameter.png (when a swept
    configuration has a value) and predictions.png (with `fig4`, when a
    configuration of `fig4_configs` has data).
  """
  out_dir = pathlib.Path(out_dir)
  columns = results_lib.load_columns(workdirs)
  by_name = dict(zip(columns, workdirs))
  out = [ap_bars(columns, out_dir / "ap_bars.png", workdirs=by_name)]
  try:
    out.append(ap_vs_parameter(columns, out_dir / "ap_vs_parameter.png"))
  except ValueError as e:  # e.g. only E_base and E3 evaluated
    log(f"[figures] ap_vs_parameter skipped: {e}")
  if fig4:
    p = predictions_figure(workdirs, out_dir / "predictions.png",
                           fig4_configs, checkpoint=checkpoint, log=log)
    if p:
      out.append(p)
  for p in out:
    log(f"[figures] wrote {p}")
  return out


FLAGS = flags.FlagValues()
flags.DEFINE_list("workdirs", [],
                  "evaluated training workdirs (results.json): --workdirs "
                  "A,B or --workdirs A B", flag_values=FLAGS)
flags.DEFINE_string("out", None, "output folder", flag_values=FLAGS)
flags.DEFINE_string("fig4_configs", "base,e3,e8",
                    "configurations of the predictions figure",
                    flag_values=FLAGS)
cli.define_checkpoint(FLAGS)
flags.DEFINE_bool("no_fig4", False,
                  "skip the predictions figure (no model restore)",
                  flag_values=FLAGS)
flags.mark_flags_as_required(["out"], flag_values=FLAGS)


def main(argv: Sequence[str] | None = None) -> int:
  """CLI entry point; `argv` without the program name. Arguments after
  --workdirs that are not flags are more workdirs."""
  prog = "python -m experiments.figures"
  rest = cli.parse(FLAGS, argv, prog=prog, doc=__doc__)
  f = FLAGS
  workdirs = list(f.workdirs) + list(rest)
  if not workdirs:
    cli.usage_error(prog, "--workdirs names no workdir")
  from absl import logging  # pylint: disable=g-import-not-at-top
  logging.set_verbosity(logging.WARNING)  # orbax logs every file at INFO
  try:
    make_all(workdirs, f.out, fig4=not f.no_fig4,
             fig4_configs=sensors.parse_names(f.fig4_configs),
             checkpoint=f.checkpoint)
  except (ValueError, FileNotFoundError) as e:
    cli.usage_error(prog, str(e))
  return 0


if __name__ == "__main__":
  sys.exit(main())
