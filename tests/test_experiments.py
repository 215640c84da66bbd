"""The experiment drivers: sweeps, the paper study's commands, the figures.

The figure functions run on synthetic results.json files; one smoke sweep
(2 runs of 2 steps) runs end to end and feeds the predictions figure.
"""

import json
import os
import pathlib
import subprocess
import sys

import matplotlib
import numpy as np
import pytest

from data_pipeline import generate
from evdg.core import sensors
from evdg.evaluation import coco
from evdg.evaluation import results
from experiments import figures
from experiments import paper_study

matplotlib.use("Agg")

REPO = pathlib.Path(__file__).resolve().parents[1]


def _run(module, *args, env=None, timeout=600):
  env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=str(REPO),
             **(env or {}))
  p = subprocess.run([sys.executable, "-m", module, *args], cwd=REPO,
                     env=env, capture_output=True, text=True,
                     timeout=timeout)
  assert p.returncode == 0, p.stderr[-3000:]
  return p.stdout


def _png_ok(path, min_pixels=200 * 200):
  import matplotlib.image as mpimg  # pylint: disable=g-import-not-at-top
  data = pathlib.Path(path).read_bytes()
  assert data[:8] == b"\x89PNG\r\n\x1a\n"
  img = mpimg.imread(path)
  assert img.shape[0] * img.shape[1] >= min_pixels
  # Not a blank canvas: several distinct colours were drawn.
  assert len(np.unique(img.reshape(-1, img.shape[-1]), axis=0)) > 10
  return img


# ---------------------------------------------------------------------------
# Commands.


def test_sweep_dry_run_lists_the_mixture_ablation_and_h2_runs(tmp_path):
  out = _run("experiments.sweep", "--config=configs/joint.py", "--arg=smoke",
             f"--base={tmp_path}", "--dry_run").strip().splitlines()
  names = [line.split("--workdir=")[1].split()[0] for line in out]
  assert [pathlib.Path(n).name for n in names] == [
      "mixture_joint", "mixture_static", "mixture_joint_no_fov",
      "mixture_joint_no_threshold", "h2_0", "h2_1", "h2_10",
      "h2_100"]
  assert "--config.mixture.names=base " in out[1] + " "
  assert "e7" not in out[2].split("mixture.names=")[1].split()[0]
  assert "e1," not in out[3].split("mixture.names=")[1].split()[0]
  for line in out[4:]:
    assert "configs/joint.py:smoke,backbone=ssms" in line
    assert "--config.loss.h2_weight=" in line
  assert not list(tmp_path.iterdir())  # a dry run writes nothing


def test_paper_study_dry_run_prints_four_commands(tmp_path):
  out = _run("experiments.paper_study", "--dry_run",
             f"--base={tmp_path}").strip().splitlines()
  assert len(out) == 4
  expect = [("configs/static.py:backbone=rvt", "rvt_static"),
            ("configs/joint.py:backbone=rvt", "rvt_joint"),
            ("configs/static.py:backbone=ssms", "ssms_static"),
            ("configs/joint.py:backbone=ssms", "ssms_joint")]
  for line, (cfg, name) in zip(out, expect):
    assert line.split()[1:3] == ["-m", "evdg.main"]
    assert f"--config={cfg} " in line
    assert f"--workdir={tmp_path / name} " in line
    assert f"--config.train.steps={paper_study.CPU_STEPS}" in line
  paper = _run("experiments.paper_study", "--dry_run", "--preset=paper",
               "--models=ssms_joint").strip().splitlines()
  assert len(paper) == 1
  assert "--config=configs/joint.py:backbone=ssms,paper " in paper[0] + " "
  assert "workdirs/study_paper/ssms_joint" in paper[0]
  assert "train.steps" not in paper[0]
  assert not list(tmp_path.iterdir())


def test_study_runs_and_bad_input():
  runs = paper_study.study_runs("smoke", ["rvt_joint"], steps=5,
                                overrides={"data.data_dir": "/d"})
  assert runs == [{"name": "rvt_joint", "config": "configs/joint.py",
                   "arg": "backbone=rvt,smoke",
                   "overrides": {"train.steps": 5, "data.data_dir": "/d"},
                   "seed": 0}]
  with pytest.raises(ValueError, match="unknown preset"):
    paper_study.study_runs("gpu")
  with pytest.raises(ValueError, match="unknown or no models"):
    paper_study.study_runs("cpu", ["rvt_b"])
  with pytest.raises(ValueError, match="steps"):
    paper_study.study_runs("cpu", steps=-1)
  # The randomized models only when asked for (or all six).
  names = [r["name"] for r in paper_study.study_runs("cpu", ["all"])]
  assert names[4:] == ["rvt_randomized", "ssms_randomized"]
  r = paper_study.study_runs("smoke", ["ssms_randomized"])[0]
  assert (r["config"], r["arg"]) == ("configs/randomized.py",
                                     "backbone=ssms,smoke")


def test_study_runs_with_seeds_and_run_names(tmp_path):
  runs = paper_study.study_runs("smoke", ["rvt_static", "ssms_joint"],
                                seeds=2)
  assert [r["name"] for r in runs] == ["rvt_static_s0", "rvt_static_s1",
                                       "ssms_joint_s0", "ssms_joint_s1"]
  assert [r["overrides"]["seed"] for r in runs] == [0, 1, 0, 1]
  assert "seed" not in paper_study.study_runs("smoke")[0]["overrides"]
  with pytest.raises(ValueError, match="seeds"):
    paper_study.study_runs("smoke", seeds=0)
  for name, want in (("rvt_static", ("rvt_static", 0)),
                     ("ssms_static_s2", ("ssms_static", 2)),
                     ("ssms_joint_s10", ("ssms_joint", 10)),
                     ("custom_sx", ("custom_sx", 0))):
    assert paper_study.parse_run_name(name) == want
  assert paper_study.group_runs(["/a/rvt_joint_s1", "/a/rvt_joint_s0",
                                 "/b/ssms_joint"]) == {
                                     "rvt_joint": {1: "/a/rvt_joint_s1",
                                                   0: "/a/rvt_joint_s0"},
                                     "ssms_joint": {0: "/b/ssms_joint"}}
  with pytest.raises(ValueError, match="two runs"):
    paper_study.group_runs(["/a/rvt_joint", "/b/rvt_joint_s0"])
  out = _run("experiments.paper_study", "--dry_run", "--seeds=2",
             "--models=rvt_joint", f"--base={tmp_path}").strip().splitlines()
  assert len(out) == 2
  for k, line in enumerate(out):
    assert f"--workdir={tmp_path / f'rvt_joint_s{k}'} " in line
    assert line.endswith(f"--config.seed={k}")


# ---------------------------------------------------------------------------
# Figures and findings on synthetic results.


def _synthetic(tmp_path):
  """Four evaluated 'models' with known AP per configuration."""
  rng = np.random.default_rng(0)
  models = {"rvt_static": ["base"], "rvt_joint": list(sensors.TRAIN_SET),
            "ssms_static": ["base"], "ssms_joint": list(sensors.TRAIN_SET)}
  wds = []
  for i, (name, mix) in enumerate(models.items()):
    per_config = {}
    for c in sensors.ALL_CONFIGS:
      ap = float(np.clip(0.2 + 0.05 * i + 0.1 * rng.random(), 0, 1))
      per_config[c] = {"AP": ap, "AP50": min(1.0, 1.5 * ap),
                       "AP75": ap / 2, "AP_S": None, "AP_M": ap,
                       "AP_L": None if c == "e9" else ap}
    wd = tmp_path / name
    wd.mkdir()
    results.write_results(wd, per_config, {"name": name,
                                            "train_mixture": mix})
    wds.append(str(wd))
  return wds


def test_parameter_sweeps_are_the_single_parameter_configs():
  assert figures.parameter_sweep("threshold") == [
      ("e1", 0.25), ("base", 0.5), ("e2", 0.75), ("e3", 1.0)]
  assert figures.parameter_sweep("refractory") == [
      ("base", 0.01), ("e4", 10.0), ("e5", 25.0), ("e6", 50.0)]
  assert figures.parameter_sweep("fov") == [
      ("e7", 45.0), ("base", 90.0), ("e8", 135.0), ("e9", 160.0)]
  with pytest.raises(ValueError, match="unknown parameter"):
    figures.parameter_sweep("bias")


def test_describe_backbone_and_training_set():
  res = lambda n, mix: {"meta": {"name": n, "train_mixture": mix}}
  assert figures.describe("x", res("ssms_static_smoke", ["base"])) == (
      "ssms", "static")
  assert figures.describe("x", res("rvt_joint", list(sensors.TRAIN_SET))) == (
      "rvt", "joint")
  assert figures.describe("run", res("custom", ["base", "e3"])) == (
      "model", "E_base+E3")


def test_figures_on_synthetic_results(tmp_path):
  wds = _synthetic(tmp_path)
  cols = results.load_columns(wds)
  bars = figures.ap_bars(cols, tmp_path / "out" / "bars.png",
                         workdirs=dict(zip(cols, wds)))
  _png_ok(bars)
  # Only some configurations: still a figure, missing points left out.
  for wd in wds[2:]:
    res = results.load_results(wd)
    results.write_results(wd, {c: res["per_config"][c] for c in
                                ("base", "e3", "e8")}, res["meta"])
  cols = results.load_columns(wds)
  _png_ok(figures.ap_vs_parameter(cols, tmp_path / "out" / "param.png"))
  # The CLI without the model-restoring figure.
  _run("experiments.figures", "--workdirs", *wds, "--out",
       str(tmp_path / "cli"), "--no_fig4")
  assert sorted(p.name for p in (tmp_path / "cli").iterdir()) == [
      "ap_bars.png", "ap_vs_parameter.png"]
  with pytest.raises(ValueError, match="no AP value"):
    figures.ap_bars({"a": {"per_config": {}}}, tmp_path / "x.png")


def test_findings_answer_the_papers_questions(tmp_path):
  wds = _synthetic(tmp_path)
  cols = results.load_columns(wds)
  text = paper_study.findings(cols).splitlines()
  assert len(text) == 4
  # joint vs static per backbone, then SSMS vs RVT per training set; each
  # verdict must agree with the numbers it prints.
  assert text[0].startswith("- RVT joint > RVT static")
  assert text[3].startswith("- SSMS joint > RVT joint")
  for line in text:
    for part in line.split(": ", 1)[1].split("; "):
      k = part.split(":")[0][-1]
      verdict, nums = part.split(": ")[1].split(" (")
      a, b = (float(x) for x in nums.split(",")[0].split(" vs "))
      assert verdict == ("yes" if a > b else "no" if a < b else "tie")
      assert k in "1234"
  a = cols["rvt_joint"]["test_sets"]["3"]["AP"]["mean"]
  b = cols["rvt_static"]["test_sets"]["3"]["AP"]["mean"]
  assert f"({100 * a:.2f} vs {100 * b:.2f}" in text[0]


def test_study_report_and_finished_runs_skipped(tmp_path):
  wds = _synthetic(tmp_path)
  runs = paper_study.study_runs("smoke")
  logs = []
  # Every run has results.json: nothing is started.
  times = paper_study.run_all(runs, tmp_path, log=logs.append)
  assert times == {n: None for n in ("rvt_static", "rvt_joint",
                                     "ssms_static", "ssms_joint")}
  assert all("skipped" in line for line in logs)
  md = paper_study.write_study(wds, tmp_path, "smoke", times, fig4=False,
                               log=logs.append)
  assert (tmp_path / "study.md").read_text() == md
  assert md.startswith("# The paper's study (smoke scale)")
  assert "| S_test^4 | E12 |" in md and "| E13 |" in md and "| Score_4 |" in md
  assert "- SSMS joint > RVT joint" in md
  assert "![ap_bars](figures/ap_bars.png)" in md
  meta = json.loads((tmp_path / "study.json").read_text())
  assert meta["preset"] == "smoke" and len(meta["figures"]) == 2
  for p in meta["figures"]:
    _png_ok(p)


def test_study_time_recorded_per_run_survives_resumption(tmp_path):
  wds = _synthetic(tmp_path)
  # As if an earlier invocation had trained two of the runs.
  for name, wall in (("rvt_static", 1800.0), ("ssms_joint", 2700.0)):
    (tmp_path / name / paper_study.RUN_TIME_FILE).write_text(
        json.dumps({"wall_s": wall, "finished": "x", "cpu": "y"}))
  (tmp_path / "rvt_joint" / paper_study.RUN_TIME_FILE).write_text("{bad")
  times = paper_study.run_all(paper_study.study_runs("smoke"), tmp_path,
                              log=lambda _: None)
  assert times == {"rvt_static": 1800.0, "rvt_joint": None,
                   "ssms_static": None, "ssms_joint": 2700.0}
  text = paper_study.time_summary(times)
  assert text.startswith("Time: 2 of 4 runs recorded, 1 h 15 min ")
  assert "Per model: rvt_static 1 run 30 min, ssms_joint 1 run 45 min." in text
  assert text.endswith("No record: rvt_joint, ssms_static.")
  # Seeds of one model are summed under the model's name.
  seeded = paper_study.time_summary({"rvt_joint_s0": 600.0,
                                     "rvt_joint_s1": 660.0,
                                     "ssms_joint_s0": 900.0})
  assert "Per model: rvt_joint 2 runs 21 min, ssms_joint 1 run 15 min." in (
      seeded)
  md = paper_study.write_study(wds, tmp_path, "smoke", times, figures=False,
                               log=lambda _: None)
  assert text in md
  assert json.loads((tmp_path / "study.json").read_text())[
      "run_seconds"] == times


def test_study_run_time_adds_interrupted_invocations(tmp_path):
  """A run's time record is kept current while it trains (so a kill loses
  at most a heartbeat) and the invocation that resumes it adds its seconds
  to the earlier ones; a failed run stays incomplete, not reported."""
  wd = tmp_path / "run"
  rec = wd / paper_study.RUN_TIME_FILE
  # The child checks that the heartbeat wrote an incomplete record while it
  # was still running, and exits 3 otherwise.
  probe = [sys.executable, "-c",
           "import json, sys, time; time.sleep(0.6); "
           f"r = json.load(open({str(rec)!r})); "
           "sys.exit(0 if r['complete'] is False else 3)"]
  # As if an earlier invocation was killed after 100 s.
  wd.mkdir()
  rec.write_text(json.dumps({"wall_s": 100.0, "complete": False,
                             "invocations": 1}))
  assert paper_study.recorded_time(wd) is None
  wall = paper_study._run_timed(probe, wd, dict(os.environ), heartbeat_s=0.1)
  assert 100.6 <= wall < 130
  r = json.loads(rec.read_text())
  assert r["complete"] and r["invocations"] == 2 and r["wall_s"] == wall
  assert paper_study.recorded_time(wd) == wall
  # A complete record left by a run whose results were removed: the new
  # run starts its account from zero.
  fail = [sys.executable, "-c", "import sys, time; time.sleep(0.2); "
          "sys.exit(5)"]
  with pytest.raises(subprocess.CalledProcessError):
    paper_study._run_timed(fail, wd, dict(os.environ), heartbeat_s=0.05)
  r = json.loads(rec.read_text())
  assert not r["complete"] and r["invocations"] == 1
  assert 0.2 <= r["wall_s"] < 30
  assert paper_study.recorded_time(wd) is None


def _synthetic_seeded(tmp_path, seeds=2, models=None):
  """Four models x `seeds` evaluated runs with match records: a detector
  that finds the one box of each frame in some sequences (more for joint
  models, fewer for configurations far from E_base), none in others."""
  wds = []
  for i, name in enumerate(models or paper_study_models()):
    for k in range(seeds):
      per_config, matches = {}, {}
      for j, c in enumerate(("base", "e3", "e9", "e12")):
        hits = 5 - j + (i % 2) + k  # of 8 sequences
        gt, det, seqs = [], [], []
        for s in range(8):
          for f in range(3):
            box = np.array([[10.0 + 3 * f, 10.0, 40.0, 30.0]])
            gt.append((box, np.array([0])))
            found = s < hits
            det.append((box if found else np.zeros((0, 4)),
                        np.array([0.9 - 0.1 * f] if found else []),
                        np.array([0] if found else [], int)))
            seqs.append(f"evdg-smoke-{c}-t11r{s:02d}")  # as generate names
        per_config[c], matches[c] = coco.coco_metrics_and_matches(
            gt, det, 90, 160, sequence_ids=seqs)
      wd = tmp_path / f"{name}_s{k}"
      wd.mkdir()
      results.write_results(wd, per_config, {"name": name}, matches)
      wds.append(str(wd))
  return wds


def paper_study_models():
  return list(paper_study.DEFAULT_MODELS)


def test_study_with_seeds_reports_error_bars(tmp_path):
  wds = _synthetic_seeded(tmp_path)
  assert (pathlib.Path(wds[0]) / "matches" / "test_e12.npz").exists()
  logs = []
  md = paper_study.write_study(wds, tmp_path, "smoke", figures=False,
                               n_boot=200, log=logs.append)
  assert md.startswith("# The paper's study (smoke scale, 2 seeds)")
  assert "mean ± sample std over seeds" in md
  # Static RVT on E_base: seed 0 finds 5 of 8 sequences (AP = 63 of 101
  # recall points), seed 1 6 of 8 (76 of 101).
  assert "| S_test^1 | E_base | 68.81 ± 9.10 |" in md
  assert "## Error bars" in md and "B = 200 resamples" in md
  assert "test sequences (the same draw of scenes for every model" in md
  assert "| RVT | S_test^1 |" in md and "| SSMS | S_test^4 |" in md
  assert "| RVT static drops: E3 − E_base | 45.6 → 23.7 (-21.9) |" in md
  assert "on the set average AP in" not in md  # single-number findings
  meta = json.loads((tmp_path / "study.json").read_text())
  assert meta["seeds"] == 2 and meta["units"].startswith("AP points")
  assert meta["bootstrap"]["resampled"] == "sequences+seeds"
  # The machine-readable record: runs (AP as fractions), differences and
  # findings (points) with intervals.
  runs = {(r["model"], r["seed"]): r for r in meta["runs"]}
  assert {m for m, _ in runs} == set(paper_study_models())
  assert {k for m, k in runs if m == "rvt_joint"} == {0, 1}
  assert runs["rvt_joint", 1]["per_config"]["base"]["AP"] == pytest.approx(
      results.load_results(wds[3])["per_config"]["base"]["AP"])
  assert set(runs["rvt_joint", 1]["per_config"]["base"]) == {"AP", "AP50"}
  assert meta["test_scenes"] == 8
  rows = {r["finding"]: r for r in meta["findings"]}
  # Joint finds one more sequence everywhere: joint > static agrees
  # wherever the interval clears 0.
  j4 = rows["RVT joint > static: S_test^4 average, ours over E12"]
  assert j4["mean"] > 0 and j4["verdict"] in ("agrees", "inconclusive")
  assert j4["ci"][0] <= j4["mean"] <= j4["ci"][1] and j4["paper"] is not None
  assert {r["verdict"] for r in meta["findings"]} <= set(
      ("agrees", "disagrees", "inconclusive"))
  kinds = {(d["kind"], d.get("backbone", d.get("training")), d["test_set"])
           for d in meta["differences"]}
  assert ("joint-static", "rvt", "4") in kinds
  assert ("ssms-rvt", "joint", "1") in kinds
  # Each interval split into its seed and scene parts.
  assert "### Where the interval width comes from" in md
  parts = meta["decomposition"]
  assert len(parts) == len(meta["differences"])
  for r in parts:
    assert r["both"] is not None and r["seeds"] is not None
    assert r["scenes"] is not None and 0 <= r["seed_share"] <= 1
  d = meta["joint_static"][0]
  assert d["backbone"] == "rvt" and d["test_set"] == "1"
  assert d["difference"]["lo"] <= d["difference"]["value"] <= (
      d["difference"]["hi"])
  assert any("bootstrap (sequences+seeds" in line for line in logs)
  # One seed, today's layout, and still intervals from the sequences.
  md1 = paper_study.write_study([w for w in wds if w.endswith("_s0")],
                                tmp_path, "smoke", figures=False, n_boot=50)
  assert md1.startswith("# The paper's study (smoke scale)\n")
  assert "on the set average AP in" in md1 and "## Error bars" in md1
  assert "; one seed per model" in md1
  # Stale records (results rewritten without them) are not used.
  res = results.load_results(wds[0])
  results.write_results(wds[0], res["per_config"], res["meta"])
  assert not list((pathlib.Path(wds[0]) / "matches").iterdir())
  paper_study.write_study(wds, tmp_path, "smoke", figures=False, n_boot=20)
  meta = json.loads((tmp_path / "study.json").read_text())
  assert meta["bootstrap"]["resampled"] == "seeds"
  assert "no match records for rvt_static seed 0" in meta["bootstrap"]["note"]


# ---------------------------------------------------------------------------
# A sweep end to end on the smoke preset (the one long default test).

_SWEEP_FILE = '''
from configs import common


def get_config(arg=None):
  c = common.base_config(arg, "static", "static")
  c.train.steps = 2
  c.train.eval_every = 0  # no validation pass: the test split only
  c.eval.configs = "base,e3"
  c.data.build_if_missing = False
  c.progress = False
  return c


def sweep(add, arg=None):
  del arg
  # Only the seed differs: the second run reuses the compiled programs.
  add(name="seed_0", **{"seed": 0})
  add(name="seed_1", **{"seed": 1})
'''


# Two full `python -m evdg.main` subprocesses (~1.5-2.5 min on 2 cores):
# kept out of the default run; `./run.sh test-slow` includes it.
@pytest.mark.slow
def test_smoke_sweep_end_to_end_then_figures(tmp_path):
  data = tmp_path / "data"
  generate.run("smoke", ["base", "e3"], str(data), progress=False)
  cfg = tmp_path / "tiny_sweep.py"
  cfg.write_text(_SWEEP_FILE)
  base = tmp_path / "sweep"
  env = {"EVDG_DATA_DIR": str(data), "JAX_DISABLE_MOST_OPTIMIZATIONS": "true"}
  out = _run("experiments.sweep", f"--config={cfg}", "--arg=smoke",
             f"--base={base}", env=env)
  for name in ("seed_0", "seed_1"):
    res = json.loads((base / name / "results.json").read_text())
    assert set(res["per_config"]) == {"base", "e3"}
    assert all(v is None or 0 <= v <= 1
               for m in res["per_config"].values() for v in m.values())
  summary = (base / "summary.md").read_text()
  assert summary.startswith("# Comparison: seed_0, seed_1")
  assert "| S_test^1 | E_base |" in summary and "| E3 |" in summary
  assert summary.strip() in out
  # Finished runs are skipped: a second call only re-renders the summary.
  mtime = (base / "seed_0" / "results.json").stat().st_mtime
  _run("experiments.sweep", f"--config={cfg}", "--arg=smoke",
       f"--base={base}", "--only=seed_0", env=env)
  assert (base / "seed_0" / "results.json").stat().st_mtime == mtime
  # One run: its column is named after its config.
  assert (base / "summary.md").read_text().startswith(
      "# Comparison: rvt_static_smoke\n")

  # Figure 4 from the trained runs: E8 is not built and is skipped.
  logs = []
  os.environ["EVDG_DATA_DIR"] = str(data)
  try:
    png = figures.predictions_figure(
        [str(base / "seed_0"), str(base / "seed_1")],
        tmp_path / "fig" / "predictions.png", frames_per_config=2,
        checkpoint="last", log=logs.append)
  finally:
    del os.environ["EVDG_DATA_DIR"]
  assert any("E8" in line and "skipped" in line for line in logs)
  img = _png_ok(png)
  assert img.shape[1] > img.shape[0]  # 2 rows x 4 panels of 160x90 frames


@pytest.mark.slow
def test_smoke_study_end_to_end(tmp_path):
  """The four models on the smoke preset (~4 min on 2 cores)."""
  base = tmp_path / "study"
  _run("experiments.paper_study", "--preset=smoke", f"--base={base}",
       "--steps=2", f"--data_dir={tmp_path / 'data'}",
       "--override=train.eval_every=0",
       env={"JAX_DISABLE_MOST_OPTIMIZATIONS": "true"}, timeout=1800)
  md = (base / "study.md").read_text()
  for name in ("rvt_static", "rvt_joint", "ssms_static", "ssms_joint"):
    res = json.loads((base / name / "results.json").read_text())
    assert set(res["per_config"]) == {"base", "e3", "e9"}
    assert f"{name}_smoke" in md
  assert md.count("on the set average AP in") == 4
  meta = json.loads((base / "study.json").read_text())
  assert all(t is not None and t > 0 for t in meta["run_seconds"].values())
  assert [pathlib.Path(p).name for p in meta["figures"]] == [
      "ap_bars.png", "ap_vs_parameter.png", "predictions.png"]
  for p in meta["figures"]:
    _png_ok(p)


def test_study_with_randomized_models_compares_them(tmp_path):
  wds = _synthetic_seeded(tmp_path, models=paper_study_models()
                          + ["rvt_randomized"])
  md = paper_study.write_study(wds, tmp_path, "smoke", figures=False,
                               n_boot=100, log=lambda *_: None)
  assert "### Randomized − joint, set-average AP" in md
  assert "### Randomized − static, set-average AP" in md
  assert "| RVT randomized > joint: S_test^1 average, ours over" in md
  assert "| not in the paper |" in md
  meta = json.loads((tmp_path / "study.json").read_text())
  assert [r["a"] for r in meta["randomized_vs_joint"]] == ["rvt_randomized"] * 2
  assert "rvt_randomized" in {r["model"] for r in meta["runs"]}
  assert ("randomized-joint", "rvt", "1") in {
      (d["kind"], d["backbone"], d["test_set"]) for d in meta["differences"]
      if "backbone" in d}


def test_verdict_counts_keep_rows_without_a_paper_figure_apart():
  """The summary counts the paper's findings alone; the randomized rows
  (no paper figure) get their own line, so their "agrees" never reads as
  agreement with the paper."""
  rows = ([{"paper": -21.9, "verdict": "agrees"}] * 3
          + [{"paper": 2.8, "verdict": "inconclusive"}]
          + [{"paper": None, "verdict": "agrees"},
             {"paper": None, "verdict": "inconclusive"},
             {"paper": None, "verdict": "inconclusive"}])
  text = paper_study.verdict_counts(rows)
  assert ("Verdicts on the paper's findings: 3 agrees, 0 disagrees, "
          "1 inconclusive.") in text
  assert "Rows not in the paper" in text
  assert text.rstrip().endswith("1 agrees, 0 disagrees, 2 inconclusive.")
  only_paper = paper_study.verdict_counts(rows[:4])
  assert "not in the paper" not in only_paper
