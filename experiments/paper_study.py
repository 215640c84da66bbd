"""The paper's study: four models trained, evaluated and compared.

Trains RVT and SSMS, each static (E_base only, configs/static.py) and joint
(S_train, configs/joint.py), by running `python -m evdg.main` once per model
and seed (one workdir each under --base, sequentially; a finished run -- one
with results.json -- is skipped, a killed one resumes from its last
checkpoint). Then renders into <base>/study.md (and study.json):

  --seeds=1 (default): Tables 2 and 3 of the four side by side with a
      findings section, as single numbers (runs <base>/<model>).
  --seeds=N > 1: each model trained N times (runs <base>/<model>_s<k>,
      --config.seed=k for k = 0..N-1); the tables give the mean ± sample std
      over the seeds.
  Both: an "Error bars" section (experiments.study_stats): per (backbone,
      test set) the joint − static difference of the set-average AP with a
      95 % bootstrap interval (resampling the test sequences, paired across
      models and configurations, and the seeds), and one row per finding of
      the paper -- its figure, ours with its interval, and a verdict agrees /
      disagrees / inconclusive. With one seed only the test sequences are
      resampled. See docs/study.md.

and the figures into <base>/figures/ (of each model's lowest seed).

  python -m experiments.paper_study                       # --preset=cpu
  python -m experiments.paper_study --seeds=3             # with error bars
  python -m experiments.paper_study --preset=smoke --base=/tmp/study
  python -m experiments.paper_study --preset=paper --dry_run

Presets (the config argument after the colon, plus field overrides):
  cpu    The CPU-sized default configs (`small` dataset at 90x160, E = 16,
         batch 4 x L 3) with train.steps = CPU_STEPS = 5000 per model (the
         default main job trains longer; 12 runs of 5000 steps fit the
         study's 4-hour budget, see docs/study.md for the time per seed
         and the scaling); --steps sets another count.
  smoke  `:smoke` (tiny data and model, 3 steps): seconds per model, for
         tests.
  paper  `:paper`, the paper's recipe (RVT-B / SSMS-B, 720x1280, batch 8,
         L 5, lr 2e-4, 400k steps): documented for GPU users, far beyond a
         CPU. Build the `paper` dataset first (python -m
         data_pipeline.generate --preset=paper, ~65 min of sensor time per
         configuration; or convert real recordings).
"""

from __future__ import annotations

import ctypes
import importlib.util
import json
import os
import pathlib
import re
import signal
import subprocess
import sys
import time
from typing import Any, Sequence

from absl import flags

from evdg.core import command_line as cli
from evdg.core import errors
from evdg.core import workdir_lock
from experiments import study_archive
from experiments import study_stats

REPO = pathlib.Path(__file__).resolve().parents[1]

# (name, config file, config argument) of the paper's four models, then
# the continuous randomisation (configs/randomized.py), which the study
# trains when --models names it (or --models=all).
MODELS: tuple[tuple[str, str, str], ...] = (
    ("rvt_static", "configs/static.py", "backbone=rvt"),
    ("rvt_joint", "configs/joint.py", "backbone=rvt"),
    ("ssms_static", "configs/static.py", "backbone=ssms"),
    ("ssms_joint", "configs/joint.py", "backbone=ssms"),
    ("rvt_randomized", "configs/randomized.py", "backbone=rvt"),
    ("ssms_randomized", "configs/randomized.py", "backbone=ssms"),
)
DEFAULT_MODELS: tuple[str, ...] = study_stats.MODELS

# Steps per model of the cpu preset: the main job's recipe (B 4 x L 3, the
# same lr and one-cycle schedule) on a shorter schedule, so that twelve
# runs (4 models x 3 seeds) fit 4 hours on 2 cores.
CPU_STEPS = 5000

# The cpu preset's budget, time per seed and how to scale it to another
# machine: docs/study.md, "Budget".


PRESETS: dict[str, dict[str, Any]] = {
    # The study names its recipe, so that a change of the main job's
    # does not change the study's silently.
    # The study scores detections as RVT (class confidence, the papers'
    # protocol), although the main job ranks by objectness x class
    # confidence (configs/common.py).
    "cpu": {"arg": "", "overrides": {"train.steps": CPU_STEPS,
                                     "train.seq_len": 3,
                                     "train.eval_every": 2500,
                                     "eval.score": "class"}},
    "smoke": {"arg": "smoke", "overrides": {}},
    "paper": {"arg": "paper", "overrides": {}},
}


def run_name(model: str, seed: int, seeds: int = 1) -> str:
  """A run's workdir name: the model's name with one seed (today's names),
  `<model>_s<seed>` with several."""
  return model if seeds == 1 else f"{model}_s{seed}"


def parse_run_name(name: str) -> tuple[str, int]:
  """(model, seed) of a run's workdir name (inverse of `run_name`; a name
  without `_s<k>` is seed 0)."""
  model, sep, k = name.rpartition("_s")
  if sep and model and k.isdigit():
    return model, int(k)
  return name, 0


ORDERS: tuple[str, ...] = ("seed", "model")


def study_runs(preset: str, models: Sequence[str] | None = None,
               steps: int = 0, overrides: dict[str, Any] | None = None,
               seeds: int = 1, order: str = "model"
               ) -> list[dict[str, Any]]:
  """The runs of the study.

  Args:
    preset: "cpu", "smoke" or "paper".
    models: names from MODELS to keep, in MODELS' order (None = the
      paper's four, DEFAULT_MODELS; ["all"] = all six).
    steps: train.steps for every run (0 = the preset's).
    overrides: extra dotted config fields for every run (e.g.
      {"data.data_dir": "/data"}).
    seeds: runs per model. 1: one run per model named after it, with the
      config's seed. N > 1: runs `<model>_s<k>` with `seed=k`, k = 0..N-1.
    order: "model" (every seed of one model, then the next model) or
      "seed" (seed 0 of every model, then seed 1, ...): a study stopped
      part-way then has the same seeds of every model, and each seed's
      models ran in one sitting, on one machine.

  Returns:
    One dict per run: name, config (file, relative to the repo), arg (the
    config argument) and overrides (dotted field -> value).
  """
  if seeds < 1:
    raise ValueError(f"seeds must be >= 1, got {seeds}")
  if preset not in PRESETS:
    raise ValueError(f"unknown preset {preset!r}; known: "
                     f"{', '.join(PRESETS)}")
  known = [m[0] for m in MODELS]
  models = (list(DEFAULT_MODELS) if models is None else
            known if list(models) == ["all"] else list(models))
  unknown = [m for m in models if m not in known]
  if unknown or not models:
    raise ValueError(f"unknown or no models {unknown or models}; known: "
                     f"{', '.join(known)}")
  if steps < 0:
    raise ValueError(f"steps must be >= 0, got {steps}")
  if order not in ORDERS:
    raise ValueError(f"order must be one of {', '.join(ORDERS)}, got "
                     f"{order!r}")
  p = PRESETS[preset]
  runs = []
  for name, config, arg in MODELS:
    if name not in models:
      continue
    for k in range(seeds):
      ov = dict(p["overrides"])
      if steps:
        ov["train.steps"] = int(steps)
      ov.update(overrides or {})
      if seeds > 1:
        ov["seed"] = k
      runs.append({"name": run_name(name, k, seeds), "config": config,
                   "arg": ",".join(a for a in (arg, p["arg"]) if a),
                   "overrides": ov, "seed": k})
  if order == "seed":
    runs.sort(key=lambda r: r["seed"])  # stable: models keep their order
  return runs


def command(run: dict[str, Any], base) -> list[str]:
  """The `python -m evdg.main` command line of one run (argv list)."""
  cmd = [sys.executable, "-m", "evdg.main",
         f"--config={run['config']}" + (f":{run['arg']}" if run["arg"]
                                        else ""),
         f"--workdir={pathlib.Path(base) / run['name']}"]
  return cmd + [f"--config.{k}={v}" for k, v in run["overrides"].items()]


is_finished = study_archive.is_finished

# Each finished run's wall time, written next to its results.json so that a
# study resumed over several invocations (or machines) still reports what
# its runs cost in all.
RUN_TIME_FILE = study_archive.RUN_TIME_FILE


# While a run trains, its record is rewritten every HEARTBEAT_S seconds with
# "complete": false, so a study killed mid-run (even by SIGKILL) loses at
# most that much of the run's time, and the invocation that resumes the run
# adds its own seconds to the earlier ones.
HEARTBEAT_S = 30.0


def _read_record(workdir) -> dict | None:
  f = pathlib.Path(workdir) / RUN_TIME_FILE
  try:
    rec = json.loads(f.read_text())
    rec["wall_s"] = float(rec["wall_s"])
    return rec
  except (OSError, ValueError, KeyError, TypeError):
    return None


def recorded_time(workdir) -> float | None:
  """The wall seconds `run_all` recorded for a finished run, summed over
  the invocations that trained it (None if it ran outside the study, before
  the record existed, or its record is incomplete: the run is unfinished)."""
  rec = _read_record(workdir)
  if rec is None or not rec.get("complete", True):
    return None
  return rec["wall_s"]


def _earlier_seconds(workdir) -> tuple[float, int]:
  """(seconds, invocations) that earlier, interrupted invocations spent on
  an unfinished run (0, 0 without a record)."""
  rec = _read_record(workdir)
  if rec is None or rec.get("complete", True):
    # No record, or a complete one left by a run whose results.json was
    # since removed: the run starts its account again.
    return 0.0, 0
  return rec["wall_s"], int(rec.get("invocations", 1))


def _write_record(workdir, wall_s: float, invocations: int,
                  complete: bool) -> None:
  wd = pathlib.Path(workdir)
  wd.mkdir(parents=True, exist_ok=True)
  tmp = wd / (RUN_TIME_FILE + ".tmp")
  tmp.write_text(json.dumps({
      "wall_s": wall_s, "complete": complete, "invocations": invocations,
      "finished" if complete else "updated":
          time.strftime("%Y-%m-%d %H:%M:%S %Z"),
      "cpu": study_archive.cpu_name(), "isa": study_archive.cpu_isa(),
      "cores": os.cpu_count()}))
  tmp.replace(wd / RUN_TIME_FILE)  # atomic: a kill never leaves half a file


def _die_with_parent() -> None:
  """In a run's child process, before it starts: the kernel kills it when
  the study's process dies, however it dies (kill -9 included), so no
  trainer outlives its study (Linux; elsewhere a no-op)."""
  try:
    libc = ctypes.CDLL(None, use_errno=True)
    libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL)
  except (OSError, AttributeError):
    pass


_PR_SET_PDEATHSIG = 1  # <linux/prctl.h>


def trained_steps(workdir) -> int | None:
  """train.steps of the run a workdir holds (its config.json), or None for
  a workdir that has not started."""
  try:
    return int(json.loads((pathlib.Path(workdir) / "config.json")
                          .read_text())["train"]["steps"])
  except (OSError, ValueError, KeyError, TypeError):
    return None


def intended_steps(run: dict[str, Any]) -> int:
  """train.steps that a run of `study_runs` trains for."""
  if "train.steps" in run["overrides"]:
    return int(run["overrides"]["train.steps"])
  spec = importlib.util.spec_from_file_location(
      "study_config", REPO / run["config"])
  module = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(module)
  return int(module.get_config(run["arg"] or None).train.steps)


def check_steps(runs: Sequence[dict[str, Any]], base) -> None:
  """Raises StudyError when a run's workdir was trained (or started) for
  another step count than the study asks: its results would not be the
  study's, and resuming it would change its schedule."""
  for r in runs:
    wd = pathlib.Path(base) / r["name"]
    have, want = trained_steps(wd), intended_steps(r)
    if have is not None and have != want:
      raise StudyError(
          f"run {r['name']} in {wd} was trained for {have} steps "
          f"(config.json), this study asks for {want}: rerun with "
          f"--steps={have}, or move {wd} away to train it for {want}")


class StudyError(Exception):
  """A study that cannot go on as asked; the message says why and what to
  do."""


def _run_timed(cmd, workdir, env, heartbeat_s: float = HEARTBEAT_S) -> float:
  """Runs `cmd` to completion, keeping `workdir`'s time record current.

  Returns the run's wall seconds over all its invocations (this one plus
  the interrupted earlier ones).

  Raises:
    subprocess.CalledProcessError: the command failed (its seconds stay in
      the record, marked incomplete).
  """
  earlier, n = _earlier_seconds(workdir)
  t0 = time.perf_counter()
  proc = subprocess.Popen(cmd, cwd=REPO, env=env,
                          preexec_fn=_die_with_parent)
  try:
    while True:
      try:
        rc = proc.wait(timeout=heartbeat_s)
        break
      except subprocess.TimeoutExpired:
        _write_record(workdir, earlier + time.perf_counter() - t0, n + 1,
                      complete=False)
  finally:
    if proc.poll() is None:  # interrupted here (e.g. Ctrl-C): stop the run
      proc.terminate()
      proc.wait()
    wall = earlier + time.perf_counter() - t0
    _write_record(workdir, wall, n + 1, complete=proc.returncode == 0)
  if rc != 0:
    raise subprocess.CalledProcessError(rc, cmd)
  return wall


def run_all(runs: Sequence[dict[str, Any]], base, log=print,
            archive=None) -> dict[str, float | None]:
  """Runs every unfinished run (sequentially, in a subprocess each).

  Each run started here keeps `<workdir>/study_run_time.json` (its wall
  seconds summed over the invocations that trained it, the date and the
  CPU) current while it trains; later invocations read it back. The
  invocation is recorded as a sitting (`study_archive.Sitting`).

  Args:
    runs: `study_runs`' list.
    base: the study folder.
    log: progress messages.
    archive: a folder that keeps each finished run's report files
      (`study_archive`): runs finished there are restored into `base`
      first, and every run finished here is archived, or None.

  Returns:
    {run name: wall seconds of the run -- measured now, or recorded when an
    earlier invocation ran it; None for a finished run without a record}.

  Raises:
    subprocess.CalledProcessError: a run failed (the finished ones stay;
      re-running the study resumes the failed one).
    StudyError: a run's workdir holds a run of another step count.
  """
  base = pathlib.Path(base)
  base.mkdir(parents=True, exist_ok=True)
  env = dict(os.environ)
  env["PYTHONPATH"] = os.pathsep.join(
      [str(REPO)] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep)
                     if p])
  if archive:
    for name in study_archive.restore_runs(archive, base,
                                           [r["name"] for r in runs]):
      log(f"[study] {name}: restored from the archive {archive}")
    study_archive.sync_sittings(base, archive)
  check_steps(runs, base)
  times = {}
  sitting = None
  try:
    for r in runs:
      wd = base / r["name"]
      if is_finished(wd):
        log(f"[study] {r['name']}: finished, skipped ({wd}/results.json)")
        times[r["name"]] = recorded_time(wd)
        if archive and not is_finished(pathlib.Path(archive) / r["name"]):
          study_archive.archive_run(wd, archive)
        continue
      if sitting is None:
        sitting = study_archive.Sitting(base, archive)
      cmd = command(r, base.resolve())
      log("[study] " + " ".join(cmd))
      times[r["name"]] = _run_timed(cmd, wd, env)
      if archive:
        study_archive.archive_run(wd, archive)
      sitting.finished(r["name"])
      log(f"[study] {r['name']}: {times[r['name']] / 60:.1f} min")
  finally:
    if sitting is not None:
      sitting.close()
  return times


def report_runs(runs: Sequence[dict[str, Any]], base, archive=None
                ) -> dict[str, float | None]:
  """The finished runs among `runs` (restored from `archive` first), as
  `run_all` returns them, without training any: what a report of a study
  still under way covers.

  Raises:
    StudyError: no run is finished.
  """
  base = pathlib.Path(base)
  if archive:
    base.mkdir(parents=True, exist_ok=True)
    study_archive.restore_runs(archive, base, [r["name"] for r in runs])
    study_archive.sync_sittings(base, archive)
  times = {r["name"]: recorded_time(base / r["name"]) for r in runs
           if is_finished(base / r["name"])}
  if not times:
    raise StudyError(f"no run of this study is finished in {base}"
                     + (f" nor in {archive}" if archive else "")
                     + ": train some first (without --report_only)")
  return times


def time_summary(times: dict[str, float | None]) -> str:
  """One markdown paragraph: the runs' summed wall time and how many runs
  have no record (e.g. trained outside the study)."""
  known = [t for t in times.values() if t is not None]
  missing = sorted(n for n, t in times.items() if t is None)
  total = sum(known)
  text = (f"Time: {len(known)} of {len(times)} runs recorded, "
          f"{int(total // 3600)} h {int(total % 3600 // 60):02d} min of "
          "training and evaluation in all (summed over the runs, whichever "
          "invocation ran them; the dataset build is not included).")
  per_model = {}
  for n, t in times.items():
    if t is not None:
      # Seeded runs are named <model>_s<seed> (`study_runs`).
      m = re.sub(r"_s\d+$", "", n)
      k, total_m = per_model.get(m, (0, 0.0))
      per_model[m] = (k + 1, total_m + t)
  if len(per_model) > 1:
    text += " Per model: " + ", ".join(
        f"{m} {k} run{'s' if k > 1 else ''} {t / 60:.0f} min"
        for m, (k, t) in per_model.items()) + "."
  if missing:
    text += " No record: " + ", ".join(missing) + "."
  return text


# ---------------------------------------------------------------------------
# Findings: the paper's two questions answered from the numbers.


def _avg_ap(res: dict[str, Any], k: str) -> float | None:
  return res.get("test_sets", {}).get(k, {}).get("AP", {}).get("mean")


def findings(columns: dict[str, dict[str, Any]]) -> str:
  """Does joint beat static on each test set's average AP, per backbone?
  Does SSMS beat RVT, per training set? (markdown bullet lines).

  Args:
    columns: {model name: results dict} with keys among MODELS' names.

  Returns:
    Markdown; a comparison whose models are missing is left out, one with
    a missing number says so.
  """
  lines = []

  def cmp(a, b, label_a, label_b):
    out = []
    for k in ("1", "2", "3", "4"):
      va, vb = _avg_ap(columns[a], k), _avg_ap(columns[b], k)
      if va is None or vb is None:
        out.append(f"S_test^{k}: n/a")
        continue
      verdict = "yes" if va > vb else "no" if va < vb else "tie"
      out.append(f"S_test^{k}: {verdict} ({100 * va:.2f} vs "
                 f"{100 * vb:.2f}, {100 * (va - vb):+.2f})")
    wins = sum(o.split(": ")[1].startswith("yes") for o in out)
    return (f"- {label_a} > {label_b} on the set average AP in {wins} of 4 "
            "test sets: " + "; ".join(out))

  for bb in ("rvt", "ssms"):
    a, b = f"{bb}_joint", f"{bb}_static"
    if a in columns and b in columns:
      lines.append(cmp(a, b, f"{bb.upper()} joint", f"{bb.upper()} static"))
  for tr in ("static", "joint"):
    a, b = f"ssms_{tr}", f"rvt_{tr}"
    if a in columns and b in columns:
      lines.append(cmp(a, b, f"SSMS {tr}", f"RVT {tr}"))
  if not lines:
    return ("- (no static/joint pair of one backbone, nor RVT/SSMS pair of "
            "one training set, among the models)")
  return "\n".join(lines)


def group_runs(workdirs: Sequence[str]) -> dict[str, dict[int, str]]:
  """{model: {seed: workdir}} from the workdirs' folder names
  (`parse_run_name`), models in the order first seen."""
  groups: dict[str, dict[int, str]] = {}
  for wd in workdirs:
    model, seed = parse_run_name(pathlib.Path(wd).name)
    if seed in groups.setdefault(model, {}):
      raise ValueError(f"two runs of {model} seed {seed}: "
                       f"{groups[model][seed]} and {wd}")
    groups[model][seed] = str(wd)
  return groups


def load_study(groups: dict[str, dict[int, str]]):
  """(ap, records) of grouped runs: ap {model: {seed: {config: AP}}} from
  results.json, records {model: {seed: {config: MatchRecords}}} from
  <workdir>/matches/ (a configuration without a record file is absent)."""
  from evdg.evaluation import results as results_lib  # pylint: disable=g-import-not-at-top
  ap, records = {}, {}
  for model, by_seed in groups.items():
    ap[model], records[model] = {}, {}
    for seed, wd in sorted(by_seed.items()):
      res = results_lib.load_results(wd)
      ap[model][seed] = {c: m.get("AP") for c, m in
                         res["per_config"].items()}
      records[model][seed] = results_lib.load_matches(
          wd, list(ap[model][seed]))
  return ap, records


def verdict_counts(rows) -> str:
  """The verdicts' summary line(s) of the findings table: the paper's
  findings counted apart from the rows the paper has no figure for (the
  randomized models), whose "agrees" only means that the interval clears 0
  in the row's direction."""
  def count(sel):
    return ", ".join(f"{sum(r['verdict'] == v for r in sel)} {v}"
                     for v in study_stats.VERDICTS)
  paper = [r for r in rows if r["paper"] is not None]
  other = [r for r in rows if r["paper"] is None]
  out = f"\nVerdicts on the paper's findings: {count(paper)}.\n"
  if other:
    out += (f"Rows not in the paper (\"agrees\": the interval clears 0 in "
            f"the row's direction): {count(other)}.\n")
  return out


def error_bars(ap, records, n_boot: int = 1000, boot_seed: int = 0,
               tolerance: float = study_stats.FLAT_TOLERANCE, log=print
               ) -> tuple[str, dict[str, Any]]:
  """The study's "Error bars" markdown section and its study.json part."""
  t0 = time.perf_counter()
  boot = study_stats.bootstrap_ap(ap, records, n_boot, boot_seed, log=log)
  diffs = study_stats.differences(ap, boot)
  rows = study_stats.findings(ap, boot, tolerance)
  versus = {f"{a}_vs_{b}": study_stats.versus(ap, boot, a, b)
            for a, b in (("randomized", "joint"), ("randomized", "static"))}
  log(f"[study] bootstrap ({boot.resampled}, B = {n_boot}): "
      f"{time.perf_counter() - t0:.1f} s")
  md = (f"\n## Error bars\n\n{study_stats.describe(boot, tolerance)}\n\n"
        "### Joint − static, set-average AP (points; static / joint: mean "
        "± sample std over seeds)\n\n"
        + (study_stats.differences_table(diffs) if diffs else
           "(no static/joint pair of one backbone among the models)")
        + "\n\n### The paper's findings\n\n"
        + (study_stats.findings_table(rows) if rows else
           "(no finding is testable with these models and configurations)")
        + "\n")
  md += verdict_counts(rows)
  for key, vrows in versus.items():
    if vrows:
      a, b = key.split("_vs_")
      md += (f"\n### {a.capitalize()} − {b}, set-average AP (points; mean "
             "± sample std over seeds)\n\n"
             + study_stats.versus_table(vrows, a, b) + "\n")
  differences, found = study_stats.record_rows(rows)
  parts = (study_stats.decomposition(ap, records, rows, n_boot, boot_seed,
                                     log=log)
           if boot.resampled == "sequences+seeds" else [])
  if parts:
    md += ("\n### Where the interval width comes from (half-widths, AP "
           "points)\n\nThe same bootstrap with the test scenes held fixed "
           "(seeds alone) and with every seed kept once (scenes alone).\n\n"
           + study_stats.decomposition_table(parts) + "\n")
  part = {"units": "AP points (COCO AP x 100) in differences, findings "
                   "and summary; AP as fractions in runs",
          "bootstrap": {"n_boot": n_boot, "seed": boot_seed,
                        "level": study_stats.LEVEL,
                        "resampled": boot.resampled, "note": boot.note},
          "flat_tolerance": tolerance,
          "summary": study_stats.seed_summary(ap),
          "differences": differences, "findings": found,
          "verdicts": {v: sum(r["verdict"] == v for r in found
                              if r["paper"] is not None)
                       for v in study_stats.VERDICTS},
          "joint_static": diffs, "finding_rows": rows,
          "decomposition": parts,
          **{k: v for k, v in versus.items() if v}}
  return md, part


def run_records(groups: dict[str, dict[int, str]]) -> list[dict[str, Any]]:
  """One record per run: model, seed, steps, the CPU it trained on, and
  per configuration its AP and AP50 (fractions, from results.json)."""
  from evdg.evaluation import results as results_lib  # pylint: disable=g-import-not-at-top
  out = []
  for model, by_seed in groups.items():
    for seed, wd in sorted(by_seed.items()):
      res = results_lib.load_results(wd)
      rec = _read_record(wd) or {}
      out.append({
          "model": model, "seed": int(seed), "workdir": str(wd),
          "steps": res.get("meta", {}).get("steps"),
          "cpu": rec.get("cpu"), "isa": rec.get("isa"),
          "per_config": {c: {"AP": m.get("AP"), "AP50": m.get("AP50")}
                         for c, m in res["per_config"].items()}})
  return out


def test_scenes(records) -> int | None:
  """The number of test scenes the runs were evaluated on: the distinct
  scenes of the first run's E_base records (None without records)."""
  for by_seed in (records or {}).values():
    for per_config in by_seed.values():
      rec = per_config.get("base")
      if rec is not None:
        return len({study_stats.scene_key(sid, "base")
                    for sid in rec.sequence_id})
  return None


def write_study(workdirs: Sequence[str], base, preset: str,
                times: dict[str, float | None] | None = None,
                figures: bool = True, fig4: bool = True, log=print,
                n_boot: int = 1000, boot_seed: int = 0,
                flat_tolerance: float = study_stats.FLAT_TOLERANCE,
                planned: Sequence[str] = ()) -> str:
  """Writes <base>/study.md (tables, findings, error bars), study.json and
  figures.

  Args:
    workdirs: the evaluated run workdirs (results.json in each), named as
      `run_name` makes them (`<model>` or `<model>_s<k>`).
    base: the study folder.
    preset: the preset name (printed as the scale the study ran at).
    times: wall seconds per run (`run_all`'s; None = no record).
    figures: also write the PNG figures into <base>/figures/ (of each
      model's lowest seed).
    fig4: include the predictions figure (restores the trained models).
    log: progress messages.
    n_boot: bootstrap resamples B.
    boot_seed: the bootstrap's generator seed.
    flat_tolerance: the refractory finding's band, AP points.
    planned: the names of all the study's runs, when `workdirs` are only
      those finished so far (the report then says that it is partial).

  Returns:
    The markdown written.
  """
  from evdg.evaluation import results as results_lib  # pylint: disable=g-import-not-at-top
  base = pathlib.Path(base)
  groups = group_runs(workdirs)
  n_seeds = max(len(v) for v in groups.values())
  first = [by_seed[min(by_seed)] for by_seed in groups.values()]
  columns = results_lib.load_columns(first)
  meta = next(iter(columns.values())).get("meta", {})
  steps = meta.get("steps", meta.get("step"))
  scale = f"preset `{preset}`"
  if meta.get("preset"):
    scale += (f": dataset `{meta['preset']}` at {meta.get('height')}x"
              f"{meta.get('width')}")
  if steps is not None:
    scale += f", {steps} training steps per model"
  ap, records = load_study(groups)
  if n_seeds == 1:
    md = results_lib.results_markdown(columns, f"The paper's study ({preset} "
                                   "scale)")
    md += (f"\n## Findings (computed from the numbers above)\n\nScale: "
           f"{scale}.\n\n{findings(columns)}\n")
  else:
    seeds_of = "; ".join(f"{m}: {', '.join(str(k) for k in sorted(v))}"
                         for m, v in groups.items())
    md = (f"# The paper's study ({preset} scale, {n_seeds} seeds)\n\n"
          f"Scale: {scale}. Seeds: {seeds_of}.\n\n"
          "## AP (points) per configuration and test-set average, mean ± "
          "sample std over seeds (Table 2 layout)\n\n"
          f"{study_stats.seed_tables(study_stats.seed_summary(ap))}\n")
  run_rows = run_records(groups)
  sittings = study_archive.read_sittings(base)
  md += "\n" + study_archive.sittings_summary(sittings, run_rows) + "\n"
  done = {pathlib.Path(w).name for w in workdirs}
  todo = [n for n in planned if n not in done]
  if todo:
    md += (f"\n**A study under way**: {len(done)} of {len(done) + len(todo)}"
           f" runs finished; still to train: {', '.join(todo)}.\n")
  if times:
    md += "\n" + time_summary(times) + "\n"
  bars_md, stats = error_bars(ap, records, n_boot, boot_seed,
                              flat_tolerance, log=log)
  md += bars_md
  pngs = []
  if figures:
    from experiments import figures as fig_lib  # pylint: disable=g-import-not-at-top
    pngs = fig_lib.make_all(first, base / "figures", fig4=fig4, log=log)
    md += ("\n## Figures" + (" (seed-0 runs)" if n_seeds > 1 else "")
           + "\n\n" + "\n".join(
               f"![{pathlib.Path(p).stem}](figures/{pathlib.Path(p).name})"
               for p in pngs) + "\n")
  (base / "study.md").write_text(md)
  (base / "study.json").write_text(json.dumps(dict({
      "preset": preset, "test_scenes": test_scenes(records),
      "workdirs": [str(w) for w in workdirs],
      "seeds": n_seeds, "run_seconds": times or {},
      "figures": [str(p) for p in pngs], "runs": run_rows,
      "sittings": sittings},
                                                 **stats), indent=2))
  return md


PROG = "python -m experiments.paper_study"
FLAGS = flags.FlagValues()
flags.DEFINE_enum("preset", "cpu", list(PRESETS), "Study scale.",
                  flag_values=FLAGS)
flags.DEFINE_string("base", "", "Parent of the four run workdirs "
                    "(default workdirs/study_<preset>).", flag_values=FLAGS)
flags.DEFINE_string("models", "", "Comma-separated subset of "
                    + ", ".join(m[0] for m in MODELS) + ", or all "
                    "(default: the paper's four, "
                    + ", ".join(DEFAULT_MODELS) + ").", flag_values=FLAGS)
flags.DEFINE_integer("steps", 0, "train.steps per model (0 = preset's).",
                     flag_values=FLAGS)
flags.DEFINE_string("data_dir", "", "Dataset root passed to every run.",
                    flag_values=FLAGS)
flags.DEFINE_multi_string("override", [], "Extra field=value config "
                          "override for every run (repeatable).",
                          flag_values=FLAGS)
flags.DEFINE_integer("seeds", 1, "Training runs per model: 1 = one run "
                     "named after the model; N > 1 = runs <model>_s<k> "
                     "with --config.seed=k, k = 0..N-1.", flag_values=FLAGS)
flags.DEFINE_integer("n_boot", 1000, "Bootstrap resamples for the "
                     "intervals.", flag_values=FLAGS)
flags.DEFINE_integer("boot_seed", 0, "Seed of the bootstrap's draws.",
                     flag_values=FLAGS)
flags.DEFINE_float("flat_tolerance", study_stats.FLAT_TOLERANCE,
                   "AP points: the refractory-is-flat finding agrees when "
                   "its interval lies inside +-this.", flag_values=FLAGS)
flags.DEFINE_bool("figures", True, "Also write the PNG figures.",
                  flag_values=FLAGS)
flags.DEFINE_bool("dry_run", False, "Print the commands only.",
                  flag_values=FLAGS)
flags.DEFINE_enum("order", "seed", list(ORDERS), "Run order: seed = seed 0 "
                  "of every model, then seed 1, ... (a study stopped part-way "
                  "has the same seeds of every model); model = all seeds of "
                  "one model, then the next.", flag_values=FLAGS)
flags.DEFINE_string("archive", "", "Folder that keeps each finished run's "
                    "report files (results, match records, logs; no "
                    "checkpoints), small enough to commit: runs finished "
                    "there are restored, so a study continues on another "
                    "machine.", flag_values=FLAGS)
flags.DEFINE_bool("report_only", False, "Write the report from the runs "
                  "finished so far (restored from --archive too) without "
                  "training.", flag_values=FLAGS)


def main(argv=None) -> None:
  """The command: `argv` without the program name (None: sys.argv[1:])."""
  cli.parse_flags_only(FLAGS, argv, prog=PROG, doc=__doc__)
  f = FLAGS
  overrides = {}
  if f.data_dir:
    overrides["data.data_dir"] = f.data_dir
  for item in f.override:
    k, sep, v = item.partition("=")
    if not sep or not k:
      raise SystemExit(f"--override wants field=value, got {item!r}")
    overrides[k] = v
  models = [m.strip() for m in f.models.split(",") if m.strip()] or None
  try:
    runs = study_runs(f.preset, models, f.steps, overrides, f.seeds,
                      f.order)
  except ValueError as e:
    raise SystemExit(str(e)) from e
  base = pathlib.Path(f.base or f"workdirs/study_{f.preset}")
  if f.dry_run:
    for r in runs:
      print(" ".join(command(r, base)))
    return
  archive = pathlib.Path(f.archive) if f.archive else None
  try:
    with workdir_lock.hold(base, "study"):
      if f.report_only:
        times = report_runs(runs, base, archive)
      else:
        times = run_all(runs, base, archive=archive)
  except (StudyError, errors.EvdgError) as e:
    raise SystemExit(f"error: {e}") from None
  except subprocess.CalledProcessError as e:
    run = next(pathlib.Path(a.split("=", 1)[1]).name for a in e.cmd
               if a.startswith("--workdir="))
    raise SystemExit(
        f"error: run {run} failed (exit status {e.returncode}; its own "
        "message is above); the finished runs are kept: fix it and rerun "
        "the same command to resume") from None
  md = write_study([str(base / r["name"]) for r in runs
                    if r["name"] in times], base, f.preset,
                   times, figures=f.figures, n_boot=f.n_boot,
                   boot_seed=f.boot_seed, flat_tolerance=f.flat_tolerance,
                   planned=[r["name"] for r in runs])
  print(md)


if __name__ == "__main__":
  main()
