"""Streaming recurrent evaluation and the paper's tables.

For every sensor configuration, each test sequence is streamed whole in
chunks of L frames with the recurrent state carried (reset at the sequence
start), predictions are made at every label frame, and COCO metrics are
computed over all frames of the configuration (`evdg.coco`). The per-test-set
score is the paper's Score_k: mean and sample standard deviation (ddof = 1)
over the set's configurations.

  python -m evdg.evaluate --workdir=DIR [--checkpoint=best|last|STEP]
      [--configs=all|base,e3,...] [--split=test]
  python -m evdg.evaluate --compare DIR_A DIR_B ... [--out=FILE.md]

writes `DIR/results.json` and `DIR/results.md` (for `--split=train` or
`validation`: `results_<split>.json/.md`, beside the test results), and the
per-image COCO match records of each configuration,
`DIR/matches/<split>_<config>.npz` (`evdg.coco_matches`: the AP of any
resampled set of test sequences, for the study's bootstrap intervals).
"""

from __future__ import annotations

import json
import math
import pathlib
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from evdg import boxes as boxes_lib
from evdg import coco
from evdg import eval_protocol
from evdg import input_pipeline
from evdg import model_input
from evdg import sensors
from evdg.models import postprocess as post_lib
from evdg.models import yolox_head

SCORE_METRICS = ("AP", "AP50", "AP75", "AP_L", "AP_M")


def make_eval_step(model, *, height, width, n_bins, clip, binning,
                   conf_thre, nms_thre, max_det, pre_nms_topk=1000):
  """The jitted streaming step `(variables, rnn, batch) -> (dets, valid,
  rnn)`: histograms, the detector over the chunk, decoding, NMS.

  dets: float32 [L, B, max_det, 7] rows (x1, y1, x2, y2, obj, cls_conf,
  cls) in input pixels; valid bool [L, B, max_det].
  """
  grids, strides = (jnp.asarray(a) for a in model.anchor_grids(height,
                                                               width))

  def step(variables, rnn, batch):
    x = model_input.event_histograms(batch, height=height, width=width,
                                   n_bins=n_bins, clip=clip, binning=binning)
    x = jnp.swapaxes(x, 0, 1)
    seq_len, b = x.shape[:2]
    reset = model_input.reset_mask(batch["reset"], seq_len)
    raw, new_rnn = model.apply(variables, x, rnn, reset, train=False)
    dec = yolox_head.decode_outputs(raw.reshape((-1,) + raw.shape[2:]),
                                    grids, strides)
    dets, valid = post_lib.postprocess(dec, conf_thre, nms_thre,
                                       pre_nms_topk, max_det)
    shape = (seq_len, b) + dets.shape[1:]
    return dets.reshape(shape), valid.reshape(shape[:3]), new_rnn

  return jax.jit(step)


def predict_split(model, variables, source, config_name: str, *, eval_cfg,
                  data_cfg, height: int, width: int, eval_step=None):
  """Streams every sequence of one configuration; returns per-frame GT and
  detections in a stable order (sequence id, frame index).

  Returns:
    (frames, eval_step): frames is a list of dicts with `sequence_id`,
    `frame_index`, `t_end_us`, `gt_boxes` [M, 4] xywh, `gt_labels` [M],
    `det_boxes` [K, 4] xywh, `det_scores` [K] (class confidence),
    `det_labels` [K].
  """
  if eval_step is None:
    eval_step = make_eval_step(
        model, height=height, width=width, n_bins=data_cfg.n_bins,
        clip=data_cfg.clip, binning=data_cfg.binning,
        conf_thre=eval_cfg.conf_threshold, nms_thre=eval_cfg.nms_threshold,
        max_det=eval_cfg.max_detections)
  seq_len, slots = eval_cfg.seq_len, eval_cfg.batch_size
  seqs = list(source.sequences(config_name))
  out = []
  for g in range(0, len(seqs), slots):
    group = seqs[g:g + slots]
    lengths = [source.num_frames(config_name, s) for s in group]
    rnn = model.initial_state(slots, height, width)
    n_chunks = math.ceil(max(lengths) / seq_len)
    for c in range(n_chunks):
      frames = []
      for b in range(slots):
        row = []
        for l in range(seq_len):
          s = group[b] if b < len(group) else group[0]
          i = min(c * seq_len + l, source.num_frames(config_name, s) - 1)
          row.append(source.frame(config_name, s, i))
        frames.append(row)
      batch = input_pipeline.collate(frames, max_boxes=1, config_index={
          config_name: 0}, min_events=data_cfg.min_events)
      batch["reset"] = np.full((slots,), c == 0)
      batch = {k: batch[k] for k in ("events", "window_us", "reset")}
      dets, valid, rnn = eval_step(variables, rnn, batch)
      dets, valid = np.asarray(dets), np.asarray(valid)
      for b, s in enumerate(group):
        for l in range(seq_len):
          i = c * seq_len + l
          if i >= lengths[b]:
            continue  # padding past the end of a shorter sequence
          f = source.frame(config_name, s, i)
          d = dets[l, b][valid[l, b]]
          out.append({
              "sequence_id": s, "frame_index": i, "t_end_us": f["t_end_us"],
              "gt_boxes": f["boxes"], "gt_labels": f["labels"],
              "det_boxes": boxes_lib.xyxy_to_xywh(d[:, :4]),
              "det_scores": d[:, 5], "det_labels": d[:, 6].astype(np.int32)})
  return out, eval_step


def frame_metrics(frames, *, height, width, num_classes, protocol,
                  skip_empty_frames=True, engine="pycocotools",
                  return_matches=False):
  """COCO metrics of predicted frames under an evaluation protocol.

  The protocol's box filter (and initial skip) applies to GT and
  detections alike. With `skip_empty_frames`, frames whose filtered GT is
  empty are not evaluated (RVT/Prophesee: timestamps without GT are not
  COCO images).

  Args:
    frames: `predict_split` output.
    return_matches: also return the evaluation's per-image match records.

  Returns:
    {AP, AP50, ...} as `evdg.coco.coco_metrics`; with `return_matches`,
    (metrics, records): records an `evdg.coco_matches.MatchRecords` over the
    evaluated frames, each image tagged with its `sequence_id` and
    `frame_index` (None with engine='faster').
  """
  gt, det, seqs, idx = [], [], [], []
  for f in frames:
    gk = eval_protocol.filter_boxes(f["gt_boxes"], f["t_end_us"], protocol)
    if skip_empty_frames and not gk.any():
      continue
    dk = eval_protocol.filter_boxes(f["det_boxes"], f["t_end_us"], protocol)
    gt.append((f["gt_boxes"][gk], f["gt_labels"][gk]))
    det.append((f["det_boxes"][dk], f["det_scores"][dk], f["det_labels"][dk]))
    seqs.append(f.get("sequence_id", ""))
    idx.append(int(f.get("frame_index", len(idx))))
  metrics, records = coco.coco_metrics_and_matches(
      gt, det, height, width, num_classes, engine=engine, sequence_ids=seqs,
      frame_indices=idx)
  return (metrics, records) if return_matches else metrics


class ConfigResults(dict):
  """{configuration: metrics}, as `evaluate_configs` returns it, with the
  evaluation's match records beside the numbers.

  A plain dict for every existing use (JSON, comparisons); `matches` holds
  {configuration: MatchRecords or None} and is what `write_results` saves.
  """

  def __init__(self, *args, matches=None, **kwargs):
    super().__init__(*args, **kwargs)
    self.matches = dict(matches or {})


def evaluate_configs(model, variables, source, config_names, *, eval_cfg,
                     data_cfg, height, width, num_classes,
                     log=print) -> dict[str, dict[str, float | None]]:
  """Metrics per configuration (streamed prediction + COCO).

  Returns:
    A `ConfigResults`: {configuration: {AP, AP50, ...}}, with the per-image
    match records of each configuration in `.matches` (saved by
    `write_results`; extracting them costs well under 1 % of the COCO
    evaluation).
  """
  protocol = eval_protocol.get_protocol(eval_cfg.protocol, height=height,
                                        width=width)
  results, step = ConfigResults(), None
  for name in config_names:
    frames, step = predict_split(model, variables, source, name,
                                 eval_cfg=eval_cfg, data_cfg=data_cfg,
                                 height=height, width=width, eval_step=step)
    results[name], results.matches[name] = frame_metrics(
        frames, height=height, width=width, num_classes=num_classes,
        protocol=protocol, skip_empty_frames=eval_cfg.skip_empty_frames,
        engine=eval_cfg.engine, return_matches=True)
    ap = results[name]["AP"]
    log(f"  {sensors.DISPLAY_NAMES.get(name, name):>7}: AP "
        f"{'n/a' if ap is None else f'{ap:.4f}'}")
  return results


# ---------------------------------------------------------------------------
# Score_k and the tables.


def mean_std(values: Sequence[float | None]) -> dict[str, float | None]:
  """Mean and sample std (ddof = 1, as the paper's ±); None-safe."""
  v = [x for x in values if x is not None]
  if not v:
    return {"mean": None, "std": None, "n": 0}
  std = float(np.std(v, ddof=1)) if len(v) > 1 else 0.0
  return {"mean": float(np.mean(v)), "std": std, "n": len(v)}


def test_set_scores(per_config: dict[str, dict]) -> dict[str, dict]:
  """Score_k per test set k = 1..4 over the configurations present."""
  scores = {}
  for k, names in sensors.TEST_SETS.items():
    present = [n for n in names if n in per_config]
    if not present:
      continue
    metrics = per_config[present[0]].keys()
    scores[str(k)] = {m: mean_std([per_config[n][m] for n in present])
                      for m in metrics}
  return scores


def _pct(v):
  return "–" if v is None else f"{100 * v:.2f}"


def table2(columns: dict[str, dict[str, dict]]) -> str:
  """Table-2 layout: AP (%) per configuration grouped by test set, with the
  set average; one column per model, bold for the best of each row."""
  names = list(columns)
  lines = ["| test set | config | " + " | ".join(names) + " |",
           "|---|---|" + "---|" * len(names)]
  for k, cfgs in sensors.TEST_SETS.items():
    rows = [(sensors.DISPLAY_NAMES[c], [columns[n]["per_config"].get(c, {})
                                        .get("AP") for n in names])
            for c in cfgs]
    avg = [mean_std([columns[n]["per_config"].get(c, {}).get("AP")
                     for c in cfgs])["mean"] for n in names]
    rows.append(("Avg.", avg))
    for i, (label, vals) in enumerate(rows):
      if all(v is None for v in vals):
        continue
      best = max((v for v in vals if v is not None), default=None)
      cells = [(f"**{_pct(v)}**" if len(vals) > 1 and v == best else _pct(v))
               for v in vals]
      lines.append(f"| {'S_test^' + str(k) if i == 0 else ''} | {label} | "
                   + " | ".join(cells) + " |")
  return "\n".join(lines)


def table3(columns: dict[str, dict[str, dict]]) -> str:
  """Table-3 layout: Score_k (mean ± sample std, %) per metric and model."""
  names = list(columns)
  head = " | ".join(f"{m} {n}" for m in SCORE_METRICS for n in names)
  lines = [f"| Score_k | {head} |",
           "|---|" + "---|" * (len(SCORE_METRICS) * len(names))]
  for k in ("1", "2", "3", "4"):
    cells = []
    for m in SCORE_METRICS:
      vals = [columns[n]["test_sets"].get(k, {}).get(m, {}) for n in names]
      means = [v.get("mean") for v in vals]
      best = max((x for x in means if x is not None), default=None)
      for v, mu in zip(vals, means):
        if mu is None:
          cells.append("–")
          continue
        s = f"{100 * mu:.1f} ± {100 * v['std']:.1f}"
        cells.append(f"**{s}**" if len(names) > 1 and mu == best else s)
    if any(c != "–" for c in cells):
      lines.append(f"| Score_{k} | " + " | ".join(cells) + " |")
  return "\n".join(lines)


def results_markdown(columns: dict[str, dict], title: str) -> str:
  return (f"# {title}\n\n## AP (%) per configuration (Table 2 layout)\n\n"
          f"{table2(columns)}\n\n## Score_k, mean ± sample std over the "
          f"test set's configurations (Table 3 layout)\n\n{table3(columns)}\n")


def results_stem(split: str = "test") -> str:
  """File stem of a split's results: `results` for the test split (what
  `--compare` and the study read), `results_<split>` for the others, so that
  evaluating a training or validation split never replaces the test
  results."""
  return "results" if split == "test" else f"results_{split}"


def matches_path(workdir, split: str, config: str) -> pathlib.Path:
  """Where the match records of one evaluated configuration live:
  `<workdir>/matches/<split>_<config>.npz`."""
  return pathlib.Path(workdir) / "matches" / f"{split}_{config}.npz"


def write_results(workdir, per_config: dict, meta: dict,
                  matches: dict | None = None) -> dict:
  """Writes <stem>.json and <stem>.md into `workdir` (see results_stem;
  the split is `meta['split']`, default test).

  Also writes the per-image match records, one file per configuration
  (`matches_path`), from `matches` ({configuration: MatchRecords or None})
  or, when None, from `per_config.matches` (a `ConfigResults`). The split's
  older record files are removed first: records on disk always belong to
  the results beside them.
  """
  from evdg import coco_matches  # pylint: disable=g-import-not-at-top
  workdir = pathlib.Path(workdir)
  split = meta.get("split", "test")
  if matches is None:
    matches = getattr(per_config, "matches", None) or {}
  for old in (workdir / "matches").glob(f"{split}_*.npz"):
    old.unlink()
  for name, records in matches.items():
    if records is not None and name in per_config:
      coco_matches.save(matches_path(workdir, split, name), records)
  per_config = dict(per_config)
  res = {"per_config": per_config, "test_sets": test_set_scores(per_config),
         "meta": meta}
  stem = results_stem(split)
  (workdir / f"{stem}.json").write_text(json.dumps(res, indent=2))
  (workdir / f"{stem}.md").write_text(results_markdown(
      {meta.get("name", workdir.name): res},
      f"Results: {meta.get('name', workdir.name)}"))
  return res


def load_matches(workdir, configs: Sequence[str], split: str = "test"
                 ) -> dict[str, Any]:
  """The saved match records of `configs` ({configuration: MatchRecords});
  configurations without a record file (an evaluation with
  engine='faster', or one from before records were kept) are left out."""
  from evdg import coco_matches  # pylint: disable=g-import-not-at-top
  out = {}
  for name in configs:
    path = matches_path(workdir, split, name)
    if path.exists():
      out[name] = coco_matches.load(path)
  return out


def load_results(workdir) -> dict[str, Any]:
  path = pathlib.Path(workdir) / "results.json"
  if not path.exists():
    raise FileNotFoundError(f"{path} not found: run python -m evdg.evaluate "
                            f"--workdir={workdir} first")
  return json.loads(path.read_text())


# ---------------------------------------------------------------------------
# CLI.


def evaluate_workdir(workdir, checkpoint="best", configs="all",
                     split="test", log=print) -> dict:
  """Restores `checkpoint` of a training workdir and evaluates it on every
  configuration in `configs` (names or 'all'); writes results.json/.md."""
  from data_pipeline import layout  # pylint: disable=g-import-not-at-top
  from evdg import train as train_lib  # pylint: disable=g-import-not-at-top
  config, model, variables, step, (h, w) = train_lib.load_trained(
      workdir, checkpoint)
  if train_lib.is_real_data(config):
    names = train_lib.eval_config_names(config)
  else:
    names = sensors.parse_names(configs)
  data_dir = config.data.data_dir or layout.default_data_dir()
  with config.unlocked():
    config.eval.configs = ",".join(names)
  train_lib.ensure_dataset(config, names, log)
  source = train_lib.open_source(config, split, names, data_dir)
  log(f"Evaluating {workdir} (step {step}, {checkpoint}) on the {split} "
      f"split:")
  per_config = evaluate_configs(
      model, variables, source, names, eval_cfg=config.eval,
      data_cfg=config.data, height=h, width=w,
      num_classes=config.model.num_classes, log=log)
  return write_results(workdir, per_config, {
      "name": config.name, "checkpoint": checkpoint, "step": int(step),
      "split": split, "preset": config.data.preset, "height": h, "width": w,
      "train_mixture": list(train_lib.mixture_of(config)[0])})


def load_columns(workdirs: Sequence[str]) -> dict[str, dict[str, Any]]:
  """The results.json of several workdirs, keyed by a unique column name.

  Args:
    workdirs: evaluated workdirs (each holds results.json).

  Returns:
    {name: results dict}, in the order given. The name is the run's config
    name (`meta.name`), or the workdir's folder name when config names
    repeat (e.g. the runs of one sweep).
  """
  loaded = [(pathlib.Path(wd), load_results(wd)) for wd in workdirs]
  names = [r.get("meta", {}).get("name", p.name) for p, r in loaded]
  if len(set(names)) < len(names):  # e.g. sweep runs of one config
    names = [p.name for p, _ in loaded]
  if len(set(names)) < len(names):
    raise ValueError(f"workdirs with the same name cannot be compared: "
                     f"{[str(p) for p, _ in loaded]}")
  return dict(zip(names, (r for _, r in loaded)))


def compare(workdirs: Sequence[str]) -> str:
  """Tables 2 and 3 side by side for several evaluated workdirs."""
  columns = load_columns(workdirs)
  return results_markdown(columns, "Comparison: " + ", ".join(columns))


_FLAGS = None


def _define_flags():
  from absl import flags  # pylint: disable=g-import-not-at-top
  flags.DEFINE_string("workdir", None, "A training workdir to evaluate.")
  flags.DEFINE_string("checkpoint", "best", "best | last | STEP")
  flags.DEFINE_string("configs", "all",
                      "all, or comma-separated names (base,e1,...)")
  flags.DEFINE_enum("split", "test", ["train", "validation", "test"],
                    "Dataset split to evaluate on.")
  flags.DEFINE_bool("compare", False, "Render the tables of the evaluated "
                    "workdirs given as arguments side by side.")
  flags.DEFINE_string("out", None, "With --compare: also write the markdown "
                      "to this file.")
  return flags.FLAGS


def main(argv) -> None:
  from absl import logging  # pylint: disable=g-import-not-at-top
  flags = _FLAGS
  if not flags["verbosity"].present:
    # orbax and TFDS log every file they touch at INFO; keep the console to
    # the results unless -v is given (as evdg.main does).
    logging.set_verbosity(logging.WARNING)
  from evdg import errors  # pylint: disable=g-import-not-at-top
  try:
    if flags.compare:
      if len(argv) < 2:
        raise SystemExit("--compare needs at least one workdir")
      md = compare(argv[1:])
      if flags.out:
        pathlib.Path(flags.out).write_text(md)
      print(md)
      return
    if len(argv) > 1:
      raise SystemExit(f"unexpected arguments: {argv[1:]}")
    if not flags.workdir:
      raise SystemExit("--workdir (or --compare DIR ...) is required")
    res = evaluate_workdir(flags.workdir, flags.checkpoint, flags.configs,
                           flags.split)
  except errors.EvdgError as e:
    # A damaged checkpoint or data file: the one-line message names it and
    # the fix (as evdg.main reports them).
    raise SystemExit(f"error: {e}") from None
  print(results_markdown({res["meta"]["name"]: res}, res["meta"]["name"]))


if __name__ == "__main__":
  from absl import app  # pylint: disable=g-import-not-at-top
  _FLAGS = _define_flags()
  app.run(main)
