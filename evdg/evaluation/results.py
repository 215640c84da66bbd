"""Evaluation results: Score_k, the paper's tables, and the files on disk.

Per test set k the paper reports Score_k, the mean and sample standard
deviation (ddof = 1) of a metric over the set's configurations; `table2`
and `table3` render the paper's Table 2 (AP per configuration) and Table 3
(Score_k) layouts in markdown.

Files in a workdir: `results.json` / `results.md` for the test split
(`results_<split>.*` for the others), and the per-image COCO match records
of each configuration in `matches/<split>_<config>.npz`
(`evdg.evaluation.matches`: the AP of any resampled set of sequences, for the
study's bootstrap intervals). An evaluation at another window length
(`meta['window_ms']`, `evdg.evaluation.window_length`) writes beside them, never
over
them: `results_window25ms.json`, `results_validation_window25ms.json`,
`matches/window25ms_<split>_<config>.npz`. So does an evaluation that ranks
detections by another score than the run's `eval.score` (`meta['rescore']`,
`python -m evdg.evaluate --score=...`): `results_score-class.json`,
`matches/score-class_<split>_<config>.npz`.
"""

from __future__ import annotations

import json
import pathlib
from typing import Any, Sequence

import numpy as np

from evdg.core import errors
from evdg.core import sensors
from evdg.evaluation import matches as coco_matches

SCORE_METRICS = ("AP", "AP50", "AP75", "AP_L", "AP_M")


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


def results_stem(split: str = "test", window_ms: int | None = None,
                 rescore: str | None = None) -> str:
  """File stem of a split's results: `results` for the test split (what
  `--compare` and the study read), `results_<split>` for the others, so that
  evaluating a training or validation split never replaces the test
  results; `_window<w>ms` appended for an evaluation at another window
  length, `_score-<s>` for one ranked by another score than the run's."""
  stem = "results" if split == "test" else f"results_{split}"
  if window_ms is not None:
    stem += f"_window{int(window_ms)}ms"
  return stem if rescore is None else f"{stem}_score-{rescore}"


def _matches_prefix(split: str, window_ms: int | None,
                    rescore: str | None = None) -> str:
  # The variants go first: `test_*` must not match windowed records.
  p = split if window_ms is None else f"window{int(window_ms)}ms_{split}"
  return p if rescore is None else f"score-{rescore}_{p}"


def matches_path(workdir, split: str, config: str,
                 window_ms: int | None = None,
                 rescore: str | None = None) -> pathlib.Path:
  """Where the match records of one evaluated configuration live:
  `<workdir>/matches/<split>_<config>.npz` (with `window_ms`:
  `window<w>ms_<split>_<config>.npz`; with `rescore`:
  `score-<s>_<...>.npz`)."""
  return (pathlib.Path(workdir) / "matches" /
          f"{_matches_prefix(split, window_ms, rescore)}_{config}.npz")


def _same_step_results(path: pathlib.Path, meta: dict) -> dict:
  """The per-configuration results of an existing results file that was
  written for the same checkpoint step (and model input) as `meta`: an
  evaluation of some configurations adds to them instead of dropping the
  others. {} when there is no such file, or it is of another step."""
  if not path.exists() or meta.get("step") is None:
    return {}
  try:
    old = json.loads(path.read_text())
  except (OSError, ValueError):
    return {}
  om = old.get("meta", {})
  same = all(om.get(k) == meta.get(k) for k in ("step", "name", "height",
                                                 "width", "window_ms"))
  # Files from before `eval.score` existed were ranked by class confidence.
  same = same and om.get("score", "class") == meta.get("score", "class")
  return dict(old.get("per_config", {})) if same else {}


def write_results(workdir, per_config: dict, meta: dict,
                  matches: dict | None = None) -> dict:
  """Writes <stem>.json and <stem>.md into `workdir` (see results_stem;
  the split is `meta['split']`, default test).

  Also writes the per-image match records, one file per configuration
  (`matches_path`), from `matches` ({configuration: MatchRecords or None})
  or, when None, from `per_config.matches` (a `ConfigResults`). The split's
  older record files are removed first: records on disk always belong to
  the results beside them.

  An existing file of the same checkpoint step (`meta["step"]`, same run
  name, input size and window) keeps the configurations this evaluation
  does not cover, with their record files: evaluating one configuration
  again (e.g. `experiments.frequency` at the trained window) adds to a
  run's results instead of dropping the rest. A file of another step is
  replaced whole.
  """
  workdir = pathlib.Path(workdir)
  split, window_ms = meta.get("split", "test"), meta.get("window_ms")
  rescore = meta.get("rescore")
  stem = results_stem(split, window_ms, rescore)
  path = workdir / f"{stem}.json"
  kept = _same_step_results(path, meta)
  if matches is None:
    matches = getattr(per_config, "matches", None) or {}
  prefix = _matches_prefix(split, window_ms, rescore)
  kept = {k: v for k, v in kept.items() if k not in per_config}
  for old in (workdir / "matches").glob(f"{prefix}_*.npz"):
    # Records of the configurations kept from the file stay with them.
    if old.stem[len(prefix) + 1:] not in kept:
      old.unlink()
  for name, records in matches.items():
    if records is not None and name in per_config:
      coco_matches.save(matches_path(workdir, split, name, window_ms,
                                     rescore), records)
  per_config = {**kept, **dict(per_config)}
  res = {"per_config": per_config, "test_sets": test_set_scores(per_config),
         "meta": meta}
  path.write_text(json.dumps(res, indent=2))
  (workdir / f"{stem}.md").write_text(results_markdown(
      {meta.get("name", workdir.name): res},
      f"Results: {meta.get('name', workdir.name)}"))
  return res


def load_matches(workdir, configs: Sequence[str], split: str = "test",
                 window_ms: int | None = None,
                 rescore: str | None = None) -> dict[str, Any]:
  """The saved match records of `configs` ({configuration: MatchRecords});
  configurations without a record file (an evaluation with
  engine='faster', or one from before records were kept) are left out."""
  out = {}
  for name in configs:
    path = matches_path(workdir, split, name, window_ms, rescore)
    if path.exists():
      out[name] = coco_matches.load(path)
  return out


def load_results(workdir) -> dict[str, Any]:
  path = pathlib.Path(workdir) / "results.json"
  if not path.exists():
    raise FileNotFoundError(f"{path} not found: run python -m evdg.evaluate "
                            f"--workdir={workdir} first")
  return json.loads(path.read_text())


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
    raise errors.ConfigError(
        f"workdirs with the same name cannot be compared: "
        f"{[str(p) for p, _ in loaded]} (give each workdir once)")
  return dict(zip(names, (r for _, r in loaded)))


def compare(workdirs: Sequence[str]) -> str:
  """Tables 2 and 3 side by side for several evaluated workdirs."""
  columns = load_columns(workdirs)
  return results_markdown(columns, "Comparison: " + ", ".join(columns))
