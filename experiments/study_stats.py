"""Error bars for the paper's study: seeds, bootstrap intervals, verdicts.

Pure functions over loaded results (AP per model, seed and configuration)
and, where saved, the per-image COCO match records (`evdg.evaluation.matches`);
experiments.paper_study loads the runs and renders what these return.

Units: every number these functions return is in AP points (COCO AP x 100,
the paper's "%").

The bootstrap (`bootstrap_ap`) draws, B times:
  * the test sequences, with replacement (all S of them, once per resample,
    the same draw for every model, seed and configuration: the test
    sequences are the same scenes in every configuration -- `scene_key`
    matches them across configurations -- so differences are paired), and
    recomputes every configuration's AP on the drawn sequences from the
    records;
  * per model, its seeds with replacement, averaging that model's AP over
    the drawn seeds.
A statistic (a set average, a difference of set averages, a configuration
minus E_base) is a fixed linear combination of the per-(model,
configuration) APs (`Stat`), evaluated on the observed data for the point
estimate and on each resample for the percentile interval.

Without records (an evaluation with engine='faster', or results from before
records were kept), or with a single test sequence, only seeds are
resampled; with one seed as well nothing is, and intervals are None.
"""

from __future__ import annotations

import dataclasses
import re
from typing import Any, Mapping, Sequence

import numpy as np

from evdg.core import sensors

# The paper's four models, under the study's run names.
MODELS = ("rvt_static", "rvt_joint", "ssms_static", "ssms_joint")
# Continuous randomisation (configs/randomized.py): not in the paper, so its
# findings have no paper figure.
RANDOMIZED_MODELS = ("rvt_randomized", "ssms_randomized")

# Table 2 of the paper, AP (%): RVT-B / SSMS-B trained on E_base (static) or
# S_train (joint).
_TABLE2 = {
    "base": (45.63, 44.12, 49.10, 50.58), "e1": (44.49, 45.94, 51.99, 53.90),
    "e3": (23.74, 30.23, 26.72, 33.01), "e4": (45.13, 44.72, 48.97, 50.55),
    "e6": (44.61, 44.13, 48.73, 50.05), "e7": (31.49, 35.61, 34.68, 41.31),
    "e9": (7.32, 17.10, 7.08, 17.58), "e2": (35.69, 37.69, 38.69, 42.03),
    "e5": (45.56, 44.48, 48.97, 50.98), "e8": (31.21, 35.95, 32.09, 41.27),
    "e10": (33.92, 40.00, 40.68, 48.14), "e11": (34.22, 37.70, 40.54, 43.13),
    "e12": (34.08, 37.30, 35.79, 40.86), "e13": (27.09, 31.03, 30.88, 37.26),
}
PAPER_AP: dict[str, dict[str, float]] = {
    m: {c: v[j] for c, v in _TABLE2.items()} for j, m in enumerate(MODELS)}

DROP_CONFIGS = ("e3", "e7", "e9")  # threshold 1.0, FoV 45 deg, FoV 160 deg
FLAT_CONFIGS = ("e4", "e5", "e6")  # refractory 10 / 25 / 50 ms
FLAT_TOLERANCE = 2.0  # AP points: "flat" = the interval inside +-this
LEVEL = 0.95
RESAMPLE = ("both", "seeds", "scenes")
VERDICTS = ("agrees", "disagrees", "inconclusive")


def _name(c: str) -> str:
  return sensors.DISPLAY_NAMES.get(c, c)


# ---------------------------------------------------------------------------
# Means and standard deviations over seeds.


def _mean_std(values: Sequence[float]) -> dict[str, Any]:
  v = np.asarray(values, np.float64)
  return {"mean": float(v.mean()) if len(v) else None,
          "std": float(v.std(ddof=1)) if len(v) > 1 else None,
          "n": int(len(v))}


def common_configs(ap: Mapping[str, Mapping[Any, Mapping[str, Any]]],
                   model: str) -> list[str]:
  """Configurations with an AP in every seed of `model` (ALL_CONFIGS order,
  then any others)."""
  seeds = list(ap[model].values())
  names = set.intersection(*[{c for c, v in s.items() if v is not None}
                             for s in seeds]) if seeds else set()
  order = [c for c in sensors.ALL_CONFIGS if c in names]
  return order + sorted(names - set(order))


def set_configs(ap, models: Sequence[str], k: int | str) -> list[str]:
  """The configurations of test set k evaluated (with an AP in every seed)
  for all of `models`."""
  have = set.intersection(*[set(common_configs(ap, m)) for m in models])
  return [c for c in sensors.TEST_SETS[int(k)] if c in have]


def seed_summary(ap: Mapping[str, Mapping[Any, Mapping[str, Any]]]
                 ) -> dict[str, dict[str, Any]]:
  """Mean and sample std (ddof = 1) over seeds, per model.

  Args:
    ap: {model: {seed: {configuration: AP in [0, 1] or None}}}.

  Returns:
    {model: {"per_config": {configuration: {mean, std, n}},
             "test_sets": {"k": {mean, std, n, configs, per_seed}}}}, AP
    points. A test set's value per seed is the mean over its configurations
    evaluated in every seed (listed in `configs`); std is None with one
    seed.
  """
  out = {}
  for m, by_seed in ap.items():
    seeds = sorted(by_seed)
    cfgs = common_configs(ap, m)
    per_config = {c: _mean_std([100 * by_seed[s][c] for s in seeds])
                  for c in cfgs}
    sets = {}
    for k in sensors.TEST_SETS:
      names = [c for c in sensors.TEST_SETS[k] if c in cfgs]
      if not names:
        continue
      per_seed = [float(np.mean([100 * by_seed[s][c] for c in names]))
                  for s in seeds]
      sets[str(k)] = dict(_mean_std(per_seed), configs=names,
                          per_seed=per_seed)
    out[m] = {"per_config": per_config, "test_sets": sets}
  return out


# ---------------------------------------------------------------------------
# Statistics as linear combinations of per-(model, configuration) AP.


@dataclasses.dataclass(frozen=True)
class Stat:
  """A linear statistic: sum of coef x (model's AP on configuration),
  each AP the mean over the model's seeds.

  Attributes:
    coefs: ((model, configuration), coefficient) pairs.
  """
  coefs: tuple[tuple[tuple[str, str], float], ...]

  def __sub__(self, other: "Stat") -> "Stat":
    acc: dict[tuple[str, str], float] = {}
    for key, c in self.coefs:
      acc[key] = acc.get(key, 0.0) + c
    for key, c in other.coefs:
      acc[key] = acc.get(key, 0.0) - c
    return Stat(tuple(acc.items()))


def set_average(model: str, configs: Sequence[str]) -> Stat:
  """The mean AP of `model` over `configs`."""
  return Stat(tuple(((model, c), 1.0 / len(configs)) for c in configs))


def config_ap(model: str, config: str) -> Stat:
  return Stat((((model, config), 1.0),))


def point_estimate(stat: Stat, ap) -> float:
  """The statistic on the observed data (AP points): each model's AP
  averaged over all its seeds."""
  total = 0.0
  for (m, c), coef in stat.coefs:
    total += coef * 100 * float(np.mean([s[c] for s in ap[m].values()]))
  return total


# ---------------------------------------------------------------------------
# The bootstrap.


@dataclasses.dataclass
class Bootstrap:
  """Resampled per-(model, configuration) AP.

  Attributes:
    ap: {model: float64 [B, C_model]} AP points, the mean over the drawn
      seeds on the drawn sequences (NaN where undefined on a draw).
    configs: {model: [C_model] configuration names}.
    resampled: what was drawn: "sequences+seeds", "sequences" (one seed
      per model), "seeds" (no usable records, or one test sequence) or
      "none" (then every resample is the observed data).
    n_boot: B.
    seed: the generator seed.
    note: why sequences were not resampled ('' when they were).
    paired: the sequences were drawn as scenes common to every model and
      configuration (`scene_key`); False when some configuration's test
      scenes differ (then drawn from their union).
  """
  ap: dict[str, np.ndarray]
  configs: dict[str, list[str]]
  resampled: str
  n_boot: int
  seed: int
  note: str = ""
  paired: bool = False

  def samples(self, stat: Stat) -> np.ndarray:
    """float64 [B]: the statistic on every resample (AP points)."""
    out = np.zeros(self.n_boot)
    for (m, c), coef in stat.coefs:
      out += coef * self.ap[m][:, self.configs[m].index(c)]
    return out


def scene_key(sequence_id: str, config: str) -> str:
  """The scene of a test sequence, shared by every configuration: its id
  with the configuration's name taken out of the '-' / '/' separated parts
  (evdg's `evdg-small-e3-t11r00` -> `evdg-small--t11r00`, CARLA's
  `carla/town11/route0/e3` -> `carla/town11/route0/`)."""
  parts = re.split(r"([-/])", str(sequence_id))
  return "".join("" if p == config else p for p in parts)


def check_records(ap, records) -> str:
  """'' when `records` cover every (model, seed, configuration) of `ap`
  and reproduce its AP (to 1e-9), else the first problem found."""
  if records is None:
    return "no match records"
  for m, by_seed in ap.items():
    for s, per_config in by_seed.items():
      for c in common_configs(ap, m):
        rec = records.get(m, {}).get(s, {}).get(c)
        if rec is None:
          return f"no match records for {m} seed {s} {_name(c)}"
        got = rec.metrics()["AP"]
        if got is None or abs(got - per_config[c]) > 1e-9:
          return (f"match records of {m} seed {s} {_name(c)} give AP {got}, "
                  f"results.json {per_config[c]} (stale records?)")
  return ""


def bootstrap_ap(ap: Mapping[str, Mapping[Any, Mapping[str, Any]]],
                 records: Mapping[str, Mapping[Any, Mapping[str, Any]]]
                 | None = None, n_boot: int = 1000, seed: int = 0,
                 log=lambda *_: None, resample: str = "both") -> Bootstrap:
  """Bootstrap resamples of every model's per-configuration AP.

  Args:
    ap: {model: {seed: {configuration: AP in [0, 1] or None}}} (from
      results.json).
    records: {model: {seed: {configuration: MatchRecords}}} of the same
      evaluations, or None. Used only when they cover every (model, seed,
      configuration) and reproduce `ap` (`check_records`); otherwise only
      seeds are resampled.
    n_boot: B, the number of resamples.
    seed: generator seed (the result is a deterministic function of the
      inputs and this seed).
    log: progress messages.
    resample: "both" (test scenes and seeds), "seeds" (every scene kept
      once) or "scenes" (every seed kept once): the last two split an
      interval into what each source of variation contributes.

  Returns:
    A Bootstrap over each model's `common_configs`.
  """
  if n_boot < 1:
    raise ValueError(f"n_boot must be >= 1, got {n_boot}")
  if resample not in RESAMPLE:
    raise ValueError(f"resample must be one of {RESAMPLE}, got {resample!r}")
  rng = np.random.default_rng(seed)
  models = list(ap)
  configs = {m: common_configs(ap, m) for m in models}
  note = check_records(ap, records)
  if resample == "seeds":
    note = note or "scenes held fixed (the seed part of the interval)"
  use_records = not note
  counts = seq_ids = None
  paired = True
  if use_records:
    keys = {(m, s, c): [scene_key(q, c) for q in r.sequence_id.tolist()]
            for m in models for s, by_c in records[m].items()
            for c, r in by_c.items() if c in configs[m]}
    seq_ids = sorted({q for k in keys.values() for q in k})
    # Paired when the configurations share their scenes (the draw then
    # holds scene difficulty fixed across the compared models and
    # configurations): no more scenes in all than in the fullest record (a
    # record can lack a scene whose frames all lost their GT to the box
    # filter, e.g. at E9).
    paired = len(seq_ids) == max((len(set(k)) for k in keys.values()),
                                 default=0)
    if len(seq_ids) < 2:  # every draw would be the observed data
      note, use_records = "one test sequence only", False
  if use_records:
    # S draws with replacement from S sequences = multinomial counts.
    counts = rng.multinomial(len(seq_ids), np.full(len(seq_ids),
                                                   1.0 / len(seq_ids)),
                             size=n_boot)
  out = {}
  for m in models:
    seeds = sorted(ap[m])
    draws = (np.tile(np.arange(len(seeds)), (n_boot, 1))
             if resample == "scenes" else
             rng.integers(0, len(seeds), (n_boot, len(seeds))))
    seed_counts = np.stack([np.bincount(d, minlength=len(seeds))
                            for d in draws])  # [B, n_seeds]
    per_seed = np.zeros((len(seeds), n_boot, len(configs[m])))
    for i, s in enumerate(seeds):
      for j, c in enumerate(configs[m]):
        if use_records:
          rec = records[m][s][c]
          per_seed[i, :, j] = rec.ap_batch(rec.sequence_weights(
              seq_ids, counts, keys[(m, s, c)]))[0]
        else:
          per_seed[i, :, j] = ap[m][s][c]
    log(f"[stats] {m}: {len(seeds)} seed(s) x {len(configs[m])} configs "
        "resampled")
    # A seed drawn 0 times contributes nothing, even where its AP is NaN.
    w = seed_counts.T[:, :, None].astype(np.float64)  # [n_seeds, B, 1]
    total = np.where(w > 0, w * per_seed, 0.0).sum(axis=0)
    out[m] = 100 * total / len(seeds)
  several_seeds = (max((len(ap[m]) for m in models), default=1) > 1
                   and resample != "scenes")
  resampled = "+".join(x for x, on in (("sequences", use_records),
                                       ("seeds", several_seeds)) if on)
  return Bootstrap(ap=out, configs=configs, resampled=resampled or "none",
                   n_boot=n_boot, seed=seed, note=note,
                   paired=paired and use_records)


def interval(samples: np.ndarray, level: float = LEVEL
             ) -> tuple[float, float] | None:
  """The percentile interval of the finite samples (AP points), or None
  when none is finite."""
  s = np.asarray(samples, np.float64)
  s = s[np.isfinite(s)]
  if not len(s):
    return None
  lo, hi = np.percentile(s, [50 * (1 - level), 50 * (1 + level)])
  return float(lo), float(hi)


def estimate(stat: Stat, ap, boot: Bootstrap | None,
             level: float = LEVEL) -> dict[str, Any]:
  """{value, lo, hi, n_undefined}: the point estimate and its bootstrap
  interval (None bounds when nothing was resampled), AP points."""
  value = point_estimate(stat, ap)
  if boot is None or boot.resampled == "none":
    return {"value": value, "lo": None, "hi": None, "n_undefined": 0}
  s = boot.samples(stat)
  ci = interval(s, level)
  return {"value": value, "lo": None if ci is None else ci[0],
          "hi": None if ci is None else ci[1],
          "n_undefined": int((~np.isfinite(s)).sum())}


# ---------------------------------------------------------------------------
# Verdicts.


def sign_verdict(lo: float | None, hi: float | None, direction: int) -> str:
  """agrees: the interval excludes 0 on the paper's side (direction +1:
  above, -1: below); disagrees: it excludes 0 on the other side; else
  (or without an interval) inconclusive."""
  if lo is None or hi is None:
    return "inconclusive"
  if direction not in (1, -1):
    raise ValueError(f"direction must be +1 or -1, got {direction}")
  lo, hi = direction * lo, direction * hi
  lo, hi = min(lo, hi), max(lo, hi)
  if lo > 0:
    return "agrees"
  if hi < 0:
    return "disagrees"
  return "inconclusive"


def flat_verdict(lo: float | None, hi: float | None,
                 tolerance: float = FLAT_TOLERANCE) -> str:
  """agrees: the interval lies inside [-tolerance, +tolerance]; disagrees:
  it lies entirely outside that band; else (or without an interval)
  inconclusive."""
  if lo is None or hi is None:
    return "inconclusive"
  if tolerance < 0:
    raise ValueError(f"tolerance must be >= 0, got {tolerance}")
  if -tolerance <= lo and hi <= tolerance:
    return "agrees"
  if lo > tolerance or hi < -tolerance:
    return "disagrees"
  return "inconclusive"


# ---------------------------------------------------------------------------
# The differences and the findings.


def _paper_set_average(model: str, k: int | str) -> float:
  return float(np.mean([PAPER_AP[model][c] for c in
                        sensors.TEST_SETS[int(k)]]))


def differences(ap, boot: Bootstrap | None, level: float = LEVEL
                ) -> list[dict[str, Any]]:
  """Joint - static of the set-average AP, per (backbone, test set).

  Returns:
    One row per (backbone, test set) with both models: backbone, test_set,
    configs (those averaged), static / joint (seed mean and std), the
    difference (value, lo, hi, n_undefined) and the paper's difference.
  """
  return [{"backbone": r["backbone"], "test_set": r["test_set"],
           "configs": r["configs"], "static": r["b_ap"], "joint": r["a_ap"],
           "difference": r["difference"],
           "paper": (_paper_set_average(r["a"], r["test_set"])
                     - _paper_set_average(r["b"], r["test_set"]))}
          for r in versus(ap, boot, "joint", "static", level)]


def findings(ap, boot: Bootstrap | None, tolerance: float = FLAT_TOLERANCE,
             level: float = LEVEL) -> list[dict[str, Any]]:
  """One row per finding of the paper that the models present can test.

  Findings (AP points; the paper's values from its Table 2):
    drop:   static model, E3 / E7 / E9 minus E_base < 0.
    flat:   static model, E4 / E5 / E6 minus E_base within +-tolerance.
    joint:  joint minus static, set-average AP per test set > 0.
    ssms:   SSMS minus RVT, set-average AP per test set and training set
            > 0 (the paper: SSMS >= RVT).

  Returns:
    Rows {finding, label, paper (the paper's difference), paper_text,
    value, lo, hi, n_undefined, configs, verdict}.
  """
  rows = []

  def add(finding, label, stat, paper, paper_text, verdict_fn, configs,
          **which):
    # paper: the paper's difference, None for models the paper lacks;
    # which: the models compared (a - b) and the test set, for pairs.
    e = estimate(stat, ap, boot, level)
    rows.append(dict(finding=finding, label=label, paper=paper,
                     paper_text=paper_text, configs=list(configs),
                     verdict=verdict_fn(e["lo"], e["hi"]), **e, **which))

  for bb in ("rvt", "ssms"):
    st = f"{bb}_static"
    if st not in ap:
      continue
    have = set(common_configs(ap, st))
    if "base" not in have:
      continue
    p = PAPER_AP[st]
    for kind, cfgs in (("drop", DROP_CONFIGS), ("flat", FLAT_CONFIGS)):
      for c in cfgs:
        if c not in have:
          continue
        verdict_fn = ((lambda lo, hi: sign_verdict(lo, hi, -1))
                      if kind == "drop" else
                      (lambda lo, hi: flat_verdict(lo, hi, tolerance)))
        what = ("static drops" if kind == "drop" else
                f"refractory flat (±{tolerance:g})")
        add(kind, f"{bb.upper()} {what}: {_name(c)} − E_base",
            config_ap(st, c) - config_ap(st, "base"), p[c] - p["base"],
            f"{p['base']:.1f} → {p[c]:.1f} ({p[c] - p['base']:+.1f})",
            verdict_fn, ("base", c))
  pairs = [("joint", f"{bb}_joint", f"{bb}_static",
            f"{bb.upper()} joint > static") for bb in ("rvt", "ssms")]
  pairs += [("ssms", f"ssms_{tr}", f"rvt_{tr}", f"SSMS ≥ RVT ({tr})")
            for tr in ("static", "joint")]
  # The randomisation question: does a continuous range of settings beat
  # the paper's seven (and static training)?
  pairs += [("randomized", f"{bb}_randomized", f"{bb}_{tr}",
             f"{bb.upper()} randomized > {tr}")
            for bb in ("rvt", "ssms") for tr in ("joint", "static")]
  for finding, a, b, what in pairs:
    if a not in ap or b not in ap:
      continue
    for k in sensors.TEST_SETS:
      cfgs = set_configs(ap, (a, b), k)
      if not cfgs:
        continue
      part = ("" if len(cfgs) == len(sensors.TEST_SETS[k]) else
              f", ours over {', '.join(_name(c) for c in cfgs)}")
      if a in PAPER_AP and b in PAPER_AP:
        pa, pb = _paper_set_average(a, k), _paper_set_average(b, k)
        paper, text = pa - pb, f"{pb:.1f} → {pa:.1f} ({pa - pb:+.1f})"
      else:
        paper, text = None, "not in the paper"
      add(finding, f"{what}: S_test^{k} average{part}",
          set_average(a, cfgs) - set_average(b, cfgs), paper, text,
          lambda lo, hi: sign_verdict(lo, hi, 1), cfgs, a=a, b=b,
          test_set=str(k))
  return rows


def difference_kind(a: str, b: str) -> dict[str, str]:
  """The record's name of the difference a - b of two study models:
  {"kind": "joint-static", "backbone": "rvt"}, {"kind": "ssms-rvt",
  "training": "joint"}, {"kind": "randomized-joint", "backbone": ...}."""
  (ba, ta), (bb, tb) = a.split("_", 1), b.split("_", 1)
  if ba == bb:
    return {"kind": f"{ta}-{tb}", "backbone": ba}
  return {"kind": f"{ba}-{bb}", "training": ta}


def record_rows(rows: Sequence[Mapping[str, Any]]
                ) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
  """(differences, findings) of the study's machine-readable record from
  `findings` rows: every set-average difference of two models as
  {kind, backbone | training, test_set, mean, ci: [lo, hi], paper}, and
  every finding as {finding, paper, verdict, mean, ci, label} (points;
  `paper` None where the paper has no such models)."""
  diffs, found = [], []
  for r in rows:
    ci = [r["lo"], r["hi"]]
    if "a" in r:
      diffs.append({**difference_kind(r["a"], r["b"]),
                    "test_set": r["test_set"], "mean": r["value"], "ci": ci,
                    "paper": r["paper"], "configs": r["configs"]})
    found.append({"finding": r["label"], "kind": r["finding"],
                  "paper": r["paper"], "verdict": r["verdict"],
                  "mean": r["value"], "ci": ci})
  return diffs, found


def half_width(ci: Sequence[float | None]) -> float | None:
  """Half the width of an interval [lo, hi] (None if either is None)."""
  lo, hi = ci
  return None if lo is None or hi is None else (hi - lo) / 2


def decomposition(ap, records, rows, n_boot: int = 1000, seed: int = 0,
                  level: float = LEVEL, log=lambda *_: None
                  ) -> list[dict[str, Any]]:
  """How much of each difference's interval the seeds and the test scenes
  make: the half-width with both resampled (`rows`, from `findings`), with
  the seeds alone (scenes fixed) and with the scenes alone (seeds fixed),
  and the seeds' share of the two parts' variance (half-width squared).

  Returns:
    One row per difference row of `findings`: its record name
    (`difference_kind`), test_set, and half-widths `both`, `seeds`,
    `scenes` (points; None where undefined) and `seed_share` in [0, 1].
  """
  parts = {}
  for mode in ("seeds", "scenes"):
    boot = bootstrap_ap(ap, records, n_boot, seed, log=log, resample=mode)
    parts[mode] = {r["label"]: r for r in findings(ap, boot, level=level)
                   if "a" in r}
  out = []
  for r in rows:
    if "a" not in r:
      continue
    hw = {"both": half_width([r["lo"], r["hi"]])}
    for mode, by_label in parts.items():
      q = by_label.get(r["label"])
      hw[mode] = None if q is None else half_width([q["lo"], q["hi"]])
    share = None
    if hw["seeds"] is not None and hw["scenes"] is not None and (
        hw["seeds"] + hw["scenes"] > 0):
      share = hw["seeds"] ** 2 / (hw["seeds"] ** 2 + hw["scenes"] ** 2)
    out.append({**difference_kind(r["a"], r["b"]), "test_set": r["test_set"],
                **hw, "seed_share": share})
  return out


def decomposition_table(rows: list[dict[str, Any]]) -> str:
  """Markdown of `decomposition`."""
  def f(v):
    return "–" if v is None else f"±{v:.2f}"
  lines = ["| difference | test set | interval | seeds alone | scenes alone "
           "| seeds' share of the variance |", "|---|---|---|---|---|---|"]
  for r in rows:
    who = r.get("backbone", r.get("training"))
    share = "–" if r["seed_share"] is None else f"{100 * r['seed_share']:.0f} %"
    lines.append(f"| {r['kind']} ({who}) | S_test^{r['test_set']} | "
                 f"{f(r['both'])} | {f(r['seeds'])} | {f(r['scenes'])} | "
                 f"{share} |")
  return "\n".join(lines)


def versus(ap, boot: Bootstrap | None, a: str, b: str,
           level: float = LEVEL) -> list[dict[str, Any]]:
  """Training set `a` minus training set `b` (e.g. "randomized", "joint")
  of the set-average AP, per (backbone, test set) with both models.

  Returns:
    Rows: backbone, test_set, configs (those averaged), a / b (the model
    names), a_ap / b_ap (seed mean and std, AP points), difference
    (value, lo, hi, n_undefined).
  """
  rows = []
  for bb in ("rvt", "ssms"):
    ma, mb = f"{bb}_{a}", f"{bb}_{b}"
    if ma not in ap or mb not in ap:
      continue
    for k in sensors.TEST_SETS:
      cfgs = set_configs(ap, (ma, mb), k)
      if not cfgs:
        continue
      d = estimate(set_average(ma, cfgs) - set_average(mb, cfgs), ap, boot,
                   level)
      seeds = {m: _mean_std([float(np.mean([100 * s[c] for c in cfgs]))
                             for s in ap[m].values()]) for m in (ma, mb)}
      rows.append({"backbone": bb, "test_set": str(k), "configs": cfgs,
                   "a": ma, "b": mb, "a_ap": seeds[ma], "b_ap": seeds[mb],
                   "difference": d})
  return rows


# ---------------------------------------------------------------------------
# Markdown.


def _f(v: float, sign: bool = False) -> str:
  v = round(v, 2) + 0.0  # no "-0.00" from a -1e-15 rounding residue
  return f"{v:+.2f}" if sign else f"{v:.2f}"


def _pm(v: dict[str, Any]) -> str:
  if v.get("mean") is None:
    return "–"
  if v.get("std") is None:
    return _f(v["mean"])
  return f"{_f(v['mean'])} ± {_f(v['std'])}"


def _ci(e: dict[str, Any]) -> str:
  s = _f(e["value"], True)
  if e.get("lo") is not None:
    s += f" [{_f(e['lo'], True)}, {_f(e['hi'], True)}]"
  return s


def seed_tables(summary: dict[str, dict[str, Any]]) -> str:
  """AP per configuration (Table 2 layout) and per test set, mean ± sample
  std over seeds (AP points), one column per model."""
  names = list(summary)
  lines = ["| test set | config | " + " | ".join(names) + " |",
           "|---|---|" + "---|" * len(names)]
  for k, cfgs in sensors.TEST_SETS.items():
    first = True
    for c in list(cfgs) + ["avg"]:
      if c == "avg":
        cells = [summary[n]["test_sets"].get(str(k), {}) for n in names]
      else:
        cells = [summary[n]["per_config"].get(c, {}) for n in names]
      if all(v.get("mean") is None for v in cells):
        continue
      label = "Avg." if c == "avg" else _name(c)
      lines.append(f"| {'S_test^' + str(k) if first else ''} | {label} | "
                   + " | ".join(_pm(v) for v in cells) + " |")
      first = False
  return "\n".join(lines)


def differences_table(rows: list[dict[str, Any]]) -> str:
  lines = ["| backbone | test set | static | joint | joint − static "
           "[95 % CI] | paper |", "|---|---|---|---|---|---|"]
  for r in rows:
    lines.append(f"| {r['backbone'].upper()} | S_test^{r['test_set']} | "
                 f"{_pm(r['static'])} | {_pm(r['joint'])} | "
                 f"{_ci(r['difference'])} | {_f(r['paper'], True)} |")
  return "\n".join(lines)


def versus_table(rows: list[dict[str, Any]], a: str, b: str) -> str:
  """Markdown of `versus` rows (training sets `a`, `b`)."""
  lines = [f"| backbone | test set | {b} | {a} | {a} − {b} [95 % CI] |",
           "|---|---|---|---|---|"]
  for r in rows:
    lines.append(f"| {r['backbone'].upper()} | S_test^{r['test_set']} | "
                 f"{_pm(r['b_ap'])} | {_pm(r['a_ap'])} | "
                 f"{_ci(r['difference'])} |")
  return "\n".join(lines)


def findings_table(rows: list[dict[str, Any]]) -> str:
  lines = ["| finding | paper | ours [95 % CI] | verdict |",
           "|---|---|---|---|"]
  for r in rows:
    lines.append(f"| {r['label']} | {r['paper_text']} | {_ci(r)} | "
                 f"{r['verdict']} |")
  return "\n".join(lines)


def describe(boot: Bootstrap | None, tolerance: float,
             level: float = LEVEL) -> str:
  """One paragraph: what the intervals resample."""
  pct = f"{100 * level:g} %"
  if boot is None or boot.resampled == "none":
    why = boot.note if boot is not None and boot.note else "no match records"
    return (f"No intervals: one seed per model and {why}, so there is "
            "nothing to resample; every verdict is inconclusive.")
  if boot.resampled.startswith("sequences"):
    what = ("the test sequences (" + (
        "the same draw of scenes for every model and configuration)"
        if boot.paired else "not paired: the configurations' test scenes "
        "differ, drawn from their union)") + (" and, per model, its seeds"
                                if boot.resampled.endswith("seeds") else
                                "; one seed per model"))
  else:
    what = f"the seeds of each model only ({boot.note})"
  return (f"Values are AP points (COCO AP x 100). Intervals: {pct} "
          f"percentile bootstrap, B = {boot.n_boot} resamples (seed "
          f"{boot.seed}) of {what}. A sign finding agrees when its interval "
          "excludes 0 on the paper's side, disagrees when it excludes 0 on "
          "the other, else inconclusive; the refractory finding agrees when "
          f"its interval lies inside ±{tolerance:g} AP points, disagrees "
          "when it lies entirely outside.")
