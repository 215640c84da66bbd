"""Score_k, the paper's tables, results.json and the evaluation CLI.

The table checks use the paper's own numbers (paper.md §8): Score_k over its
Table 2 AP values must reproduce its Table 3 AP cells. The CLI runs on a
smoke-trained workdir made once per module (2 steps of the tiny model).
"""

import json
import os
import pathlib
import re
import shutil
import subprocess
import sys

import jax
import numpy as np
import pytest

from configs import static
from data_pipeline import generate
from data_pipeline import sources
from evdg.core import sensors
from evdg.evaluation import results
from evdg.training import loop as train
from experiments import study_stats

REPO = pathlib.Path(__file__).resolve().parents[1]
METRICS = {"AP", "AP50", "AP75", "AP_S", "AP_M", "AP_L"}

# Table 2 of the paper's four models (study_stats.PAPER_AP), as columns.
MODELS = {"RVT-B/E_base": "rvt_static", "RVT-B/S_train": "rvt_joint",
          "SSMS-B/E_base": "ssms_static", "SSMS-B/S_train": "ssms_joint"}


def _paper_columns():
  cols = {}
  for m, model in MODELS.items():
    per_config = {c: {"AP": v / 100}
                  for c, v in study_stats.PAPER_AP[model].items()}
    cols[m] = {"per_config": per_config,
               "test_sets": results.test_set_scores(per_config)}
  return cols


def _table_rows(md):
  return [[c.strip() for c in line.strip("|").split("|")]
          for line in md.splitlines()[2:]]


def test_mean_std_is_the_sample_std():
  s = results.mean_std([0.3392, 0.3422])
  assert s["n"] == 2
  assert round(100 * s["mean"], 2) == 34.07
  assert round(100 * s["std"], 2) == 0.21
  assert results.mean_std([None, 0.5]) == {"mean": 0.5, "std": 0.0, "n": 1}
  assert results.mean_std([None]) == {"mean": None, "std": None, "n": 0}


def test_score_k_reproduces_the_papers_table3_ap_cells():
  cols = _paper_columns()
  s = cols["RVT-B/E_base"]["test_sets"]
  assert set(s) == {"1", "2", "3", "4"}
  assert s["1"]["AP"]["n"] == 7  # S_test^1 includes E_base
  assert 100 * s["1"]["AP"]["mean"] == pytest.approx(34.63, abs=0.01)
  assert 100 * s["1"]["AP"]["std"] == pytest.approx(14.73, abs=0.01)
  rows = {r[0]: r[1:] for r in _table_rows(results.table3(cols))}
  assert list(rows) == ["Score_1", "Score_2", "Score_3", "Score_4"]
  ap = {k: v[:4] for k, v in rows.items()}  # the AP block, one per model
  # Table 3 of the paper (AP columns), the best of the four in bold.
  assert ap["Score_1"] == ["34.6 ± 14.7", "37.4 ± 10.7", "38.2 ± 16.6",
                           "**42.4 ± 13.1**"]
  assert ap["Score_2"] == ["37.5 ± 7.3", "39.4 ± 4.5", "39.9 ± 8.5",
                           "**44.8 ± 5.4**"]
  assert ap["Score_3"] == ["34.1 ± 0.2", "38.9 ± 1.6", "40.6 ± 0.1",
                           "**45.6 ± 3.5**"]
  assert ap["Score_4"] == ["30.6 ± 4.9", "34.2 ± 4.4", "33.3 ± 3.5",
                           "**39.1 ± 2.5**"]
  # Only AP was given: the other metrics' cells are empty.
  assert set(rows["Score_1"][4:]) == {"–"}


def test_table2_groups_by_test_set_with_bold_best_of_two():
  cols = _paper_columns()
  two = {m: cols[m] for m in ("RVT-B/E_base", "RVT-B/S_train")}
  rows = _table_rows(results.table2(two))
  assert len(rows) == 14 + 4  # every configuration plus 4 averages
  by = {}
  current = None
  for r in rows:
    current = r[0] or current
    by[(current, r[1])] = r[2:]
  assert by[("S_test^1", "E_base")] == ["**45.63**", "44.12"]
  assert by[("S_test^1", "E3")] == ["23.74", "**30.23**"]
  assert by[("S_test^1", "Avg.")] == ["34.63", "**37.41**"]
  assert by[("S_test^3", "Avg.")] == ["34.07", "**38.85**"]
  assert by[("S_test^4", "E13")] == ["27.09", "**31.03**"]
  # A single model: no bold anywhere.
  one = results.table2({"RVT-B/E_base": cols["RVT-B/E_base"]})
  assert "**" not in one and "| S_test^2 | E2 | 35.69 |" in one


def test_tables_skip_missing_rows_and_render_none_as_dash():
  per_config = {"base": {"AP": 0.5, "AP50": None},
                "e3": {"AP": None, "AP50": None}}
  res = {"per_config": per_config,
         "test_sets": results.test_set_scores(per_config)}
  t2 = results.table2({"a": res})
  assert "| S_test^1 | E_base | 50.00 |" in t2
  # A row without any value (E3 here) is left out.
  assert "E3" not in t2 and "E1" not in t2 and "S_test^2" not in t2
  t3 = results.table3({"a": res})
  assert len(_table_rows(t3)) == 1
  assert _table_rows(t3)[0][:3] == ["Score_1", "50.0 ± 0.0", "–"]


def test_write_results_schema(tmp_path):
  per_config = {
      "base": {"AP": 0.4, "AP50": 0.6, "AP75": 0.3, "AP_S": 0.1,
               "AP_M": 0.45, "AP_L": None},
      "e1": {"AP": 0.2, "AP50": 0.5, "AP75": 0.1, "AP_S": 0.0,
             "AP_M": 0.25, "AP_L": None},
      "e12": {"AP": 0.3, "AP50": 0.4, "AP75": 0.2, "AP_S": 0.1,
              "AP_M": 0.35, "AP_L": 0.5},
  }
  results.write_results(tmp_path, per_config, {"name": "m"})
  res = json.loads((tmp_path / "results.json").read_text())
  assert set(res) == {"per_config", "test_sets", "meta"}
  assert res["per_config"] == per_config
  assert set(res["test_sets"]) == {"1", "4"}
  for scores in res["test_sets"].values():
    assert set(scores) == METRICS
    for v in scores.values():
      assert set(v) == {"mean", "std", "n"}
  one = res["test_sets"]["1"]
  assert one["AP"]["mean"] == pytest.approx(0.3)
  assert one["AP"]["std"] == pytest.approx(0.1 * 2 ** 0.5)
  assert one["AP_L"] == {"mean": None, "std": None, "n": 0}
  assert res["test_sets"]["4"]["AP_L"] == {"mean": 0.5, "std": 0.0, "n": 1}
  md = (tmp_path / "results.md").read_text()
  assert md.startswith("# Results: m") and "Score_4" in md
  assert results.load_results(tmp_path) == res
  with pytest.raises(FileNotFoundError, match="evdg.evaluate"):
    results.load_results(tmp_path / "nothing")
  # Another split's results go beside the test results, never over them.
  results.write_results(tmp_path, {"base": per_config["base"]},
                         {"name": "m", "split": "train"})
  assert results.load_results(tmp_path) == res
  train = json.loads((tmp_path / "results_train.json").read_text())
  assert set(train["per_config"]) == {"base"}
  assert (tmp_path / "results_train.md").exists()


def test_load_columns_names_and_duplicates(tmp_path):
  for d in ("a", "b"):
    (tmp_path / d).mkdir()
    results.write_results(tmp_path / d, {"base": {"AP": 0.1}},
                           {"name": "same"})
  cols = results.load_columns([tmp_path / "a", tmp_path / "b"])
  assert list(cols) == ["a", "b"]  # repeated config names -> folder names
  with pytest.raises(ValueError, match="same name"):
    results.load_columns([tmp_path / "a", tmp_path / "a"])


# ---------------------------------------------------------------------------
# The CLI on a smoke-trained workdir.


@pytest.fixture(scope="module")
def smoke_workdir(tmp_path_factory):
  jax.config.update("jax_disable_most_optimizations", True)
  try:
    d = tmp_path_factory.mktemp("eval_smoke")
    generate.run("smoke", ["base", "e3"], str(d / "data"), progress=False)
    c = static.get_config("smoke")
    c.data.data_dir = str(d / "data")
    c.data.build_if_missing = False
    c.progress = False
    c.train.steps = 2
    c.train.eval_every = 0
    c.eval.configs = "base,e3"
    c.eval.at_end = False  # the CLI evaluates
    out = train.train_and_evaluate(c, str(d / "wd"),
                                   sources.from_config(c))
    assert out["final_step"] == 2 and out["results"] is None
  finally:
    jax.config.update("jax_disable_most_optimizations", False)
  return d / "wd"


def _cli(*args):
  env = dict(os.environ, JAX_PLATFORMS="cpu",
             JAX_DISABLE_MOST_OPTIMIZATIONS="true",
             PYTHONPATH=str(REPO))
  p = subprocess.run([sys.executable, "-m", "evdg.evaluate", *args],
                     cwd=REPO, env=env, capture_output=True, text=True,
                     timeout=600)
  assert p.returncode == 0, p.stderr[-3000:]
  return p.stdout


def test_cli_evaluates_a_workdir_and_compares(smoke_workdir, tmp_path):
  assert not (smoke_workdir / "results.json").exists()
  out = _cli(f"--workdir={smoke_workdir}", "--checkpoint=last",
             "--configs=base,E3")
  res = json.loads((smoke_workdir / "results.json").read_text())
  assert set(res["per_config"]) == {"base", "e3"}
  for m in res["per_config"].values():
    assert set(m) == METRICS
    assert all(v is None or 0 <= v <= 1 for v in m.values())
    assert m["AP"] is not None  # the smoke test towns have boxes
  assert set(res["test_sets"]) == {"1"}
  assert set(res["test_sets"]["1"]) == METRICS
  ap = res["test_sets"]["1"]["AP"]
  assert ap["n"] == 2 and 0 <= ap["mean"] <= 1 and ap["std"] >= 0
  assert res["meta"]["step"] == 2 and res["meta"]["checkpoint"] == "last"
  assert res["meta"]["train_mixture"] == ["base"]
  # The per-image match records beside the results reproduce their AP.
  recs = results.load_matches(smoke_workdir, ["base", "e3", "e9"])
  assert set(recs) == {"base", "e3"}
  for c, r in recs.items():
    assert r.metrics()["AP"] == pytest.approx(res["per_config"][c]["AP"],
                                              abs=1e-12)
    assert all(c in s for s in r.sequence_id.tolist())
  md = (smoke_workdir / "results.md").read_text()
  assert "Table 2 layout" in md and "Table 3 layout" in md
  assert "| S_test^1 | E_base |" in md and "| Score_1 |" in md
  assert "| S_test^1 | E_base |" in out

  # A second model: the same numbers under another name, one AP changed.
  other = tmp_path / "other"
  other.mkdir()
  res2 = json.loads(json.dumps(res))
  res2["meta"]["name"] = "other_model"
  res2["per_config"]["base"]["AP"] = 1.0
  (other / "results.json").write_text(json.dumps(res2))
  out_md = tmp_path / "cmp.md"
  out = _cli("--compare", str(smoke_workdir), str(other), f"--out={out_md}")
  assert out_md.read_text().strip() == out.strip()
  name = res["meta"]["name"]
  assert out.startswith(f"# Comparison: {name}, other_model")
  row = re.search(r"^\| S_test\^1 \| E_base \| (.*) \|$", out, re.M)
  assert row.group(1).split(" | ")[1] == "**100.00**"


def test_another_score_writes_beside_the_runs_own(smoke_workdir):
  # The smoke recipe ranks by objectness x class confidence; RVT's class
  # confidence alone goes to results_score-class.*, the run's own files
  # stay as they are.
  from evdg.cli import evaluate  # pylint: disable=g-import-not-at-top
  own = results.results_stem("test")
  before = {p.name: p.stat().st_mtime_ns for p in smoke_workdir.glob(
      f"{own}.*")}
  logs = []
  res = evaluate.evaluate_workdir(smoke_workdir, "last", "base",
                                  log=logs.append, score="class")
  assert res["meta"]["score"] == "class"
  assert res["meta"]["rescore"] == "class"
  assert "ranked by class" in logs[0]
  assert (smoke_workdir / "results_score-class.json").exists()
  assert (smoke_workdir / "results_score-class.md").exists()
  assert before == {p.name: p.stat().st_mtime_ns for p in smoke_workdir.glob(
      f"{own}.*")}
  mine = evaluate.evaluate_workdir(smoke_workdir, "last", "base",
                                   log=logs.append, score="obj_class")
  assert mine["meta"]["score"] == "obj_class" and "rescore" not in mine[
      "meta"]
  # The same detections, their scores times the objectness (< 1).
  config, model, variables, _, (h, w) = sources.load_trained(smoke_workdir,
                                                             "last")
  from evdg.data import input_pipeline  # pylint: disable=g-import-not-at-top
  from evdg.evaluation import streaming as evaluation  # pylint: disable=g-import-not-at-top
  source = input_pipeline.open_split(sources.from_config(config), "test",
                                     ["base"], "")
  dets = {}
  for score in ("class", "obj_class"):
    ec = config.eval.copy_and_resolve_references()
    ec.score = score
    # A 2-step model keeps the prior's scores (~1e-4): let all through.
    ec.conf_threshold = 0.0
    dets[score] = evaluation.predict_split(
        model, variables, source, "base", eval_cfg=ec, data_cfg=config.data,
        height=h, width=w)[0]
  n = 0
  for a, b in zip(dets["class"], dets["obj_class"]):
    np.testing.assert_array_equal(a["det_boxes"], b["det_boxes"])
    assert np.all(b["det_scores"] < a["det_scores"])
    n += a["det_scores"].size
  assert n > 0
  with pytest.raises(ValueError, match="--score"):
    evaluate.evaluate_workdir(smoke_workdir, "last", "base", log=logs.append,
                              score="objectness")


def test_the_recipes_score_as_recorded():
  from configs import joint  # pylint: disable=g-import-not-at-top
  assert joint.get_config().eval.score == "obj_class"  # the CPU recipe
  assert joint.get_config("smoke").eval.score == "obj_class"
  assert joint.get_config("paper").eval.score == "class"  # RVT's protocol


def test_cli_window_ms_writes_beside_the_default(smoke_workdir):
  """--window_ms on the generated dataset: the trained window is the
  preset's 50 ms; the default results are left as they are."""
  before = {p.name: p.read_bytes() for p in smoke_workdir.glob("results*")}
  _cli(f"--workdir={smoke_workdir}", "--checkpoint=last", "--configs=base",
       "--window_ms=25")
  res = json.loads((smoke_workdir / "results_window25ms.json").read_text())
  assert list(res["per_config"]) == ["base"]
  assert res["meta"]["window_ms"] == 25
  assert res["meta"]["trained_window_ms"] == 50  # the smoke preset's
  assert res["meta"]["step_scale"] is None  # RVT
  assert (smoke_workdir / "matches" / "window25ms_test_base.npz").exists()
  for name, data in before.items():
    assert (smoke_workdir / name).read_bytes() == data


def test_evaluating_a_split_not_built_builds_it_or_names_the_command(
    smoke_workdir, tmp_path, monkeypatch):
  """`--split=validation` on a configuration built with test only (as the
  default run builds its evaluation-only ones): with building off, the
  error names the command; with it on, the configuration is rebuilt with
  both splits before the evaluation opens it (fake world: seconds; the
  evaluation itself is stopped there, the CLI tests above cover it)."""
  from data_pipeline import layout  # pylint: disable=g-import-not-at-top
  from data_pipeline import reader  # pylint: disable=g-import-not-at-top
  from evdg.cli import evaluate  # pylint: disable=g-import-not-at-top
  from tests.data_pipeline import fakes  # pylint: disable=g-import-not-at-top
  monkeypatch.setattr(generate, "default_world", fakes.World)
  monkeypatch.setattr(generate, "default_simulator",
                      lambda: fakes.simulator)
  data = tmp_path / "data"
  generate.run("smoke", {"e12": "test"}, str(data), progress=False,
               log=lambda _: None)
  wd = tmp_path / "wd"
  shutil.copytree(smoke_workdir, wd)
  cfg = json.loads((wd / "config.json").read_text())
  cfg["data"]["data_dir"] = str(data)
  (wd / "config.json").write_text(json.dumps(cfg))
  with pytest.raises(reader.DatasetNotBuiltError) as e:
    evaluate.evaluate_workdir(wd, "last", "e12", "validation",
                              log=lambda *_: 0)
  assert "lacks e12 (validation)" in str(e.value)
  assert "--configs=e12 --splits=validation" in str(e.value)
  cfg["data"]["build_if_missing"] = True
  (wd / "config.json").write_text(json.dumps(cfg))
  opened = []

  def open_split(data, split, names, train_sequences=""):
    del train_sequences
    opened.append((split, list(names), layout.built_splits(
        "smoke", "e12", data.data_dir)))
    raise _Opened()

  monkeypatch.setattr(evaluate.input_pipeline, "open_split", open_split)
  with pytest.raises(_Opened):
    evaluate.evaluate_workdir(wd, "last", "e12", "validation",
                              log=lambda *_: 0)
  assert opened == [("validation", ["e12"], ("validation", "test"))]


class _Opened(Exception):
  pass
