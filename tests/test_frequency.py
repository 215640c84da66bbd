"""experiments.frequency: AP against the evaluation rate of trained runs."""

import json
import shutil

import pytest

from evdg.cli import evaluate
from experiments import frequency
from tests import in_memory_data

pytestmark = pytest.mark.usefixtures("fast_compiles")


def test_parse_windows():
  assert frequency.parse_windows(["50", " 25", "100"]) == [25, 50, 100]
  for bad, match in ((["0"], "> 0"), (["x"], "integers"),
                     (["25", "25"], "twice")):
    with pytest.raises(ValueError, match=match):
      frequency.parse_windows(bad)


def test_curve_matches_the_evaluations_and_reuses_them(trained_workdir,
                                                       tmp_path, monkeypatch):
  # A copy: the evaluations write their results into the workdir, which
  # other tests share.
  wd = tmp_path / "wd"
  shutil.copytree(trained_workdir, wd)
  trained_workdir = wd
  data = in_memory_data.dataset(["base", "e3"])
  recs = frequency.run_curve(trained_workdir, [25, 50], ["base", "e3"],
                             "last", data=data, log=lambda *a: None)
  assert [(r["config"], r["window_ms"]) for r in recs] == [
      ("base", 25), ("e3", 25), ("base", 50), ("e3", 50)]
  assert {r["trained_window_ms"] for r in recs} == {50.0}
  assert [r["rate_hz"] for r in recs] == [40.0, 40.0, 20.0, 20.0]
  # Each point is the evaluation's own number: the windowed file for 25 ms,
  # the default results for the trained 50 ms.
  w25 = json.loads((trained_workdir / "results_window25ms.json").read_text())
  default = json.loads((trained_workdir / "results.json").read_text())
  assert recs[0]["AP"] == w25["per_config"]["base"]["AP"]
  assert recs[3]["AP50"] == default["per_config"]["e3"]["AP50"]
  assert recs[0]["step"] == 2 and recs[0]["model"].startswith("rvt")
  # A second call finds both on disk and evaluates nothing.
  def no_eval(*a, **k):
    raise AssertionError("evaluated again")
  monkeypatch.setattr(evaluate, "evaluate_workdir", no_eval)
  again = frequency.run_curve(trained_workdir, [25, 50], ["base", "e3"],
                              "last", data=data, log=lambda *a: None)
  assert again == recs
  png = frequency.plot(recs, tmp_path / "f.png")
  assert open(png, "rb").read(8) == b"\x89PNG\r\n\x1a\n"


def test_validation_curve_is_kept_apart_from_the_test_one(trained_workdir,
                                                          tmp_path):
  # Recipes (the H2 weight) are chosen on validation: its evaluations go to
  # results_validation*, the test files are neither read nor written.
  wd = tmp_path / "wd"
  shutil.copytree(trained_workdir, wd)
  before = sorted(p.name for p in wd.glob("results*"))
  data = in_memory_data.dataset(["base"])
  recs = frequency.run_curve(wd, [25, 50], ["base"], "last", data=data,
                             split="validation", log=lambda *a: None)
  assert {r["split"] for r in recs} == {"validation"}
  w25 = json.loads((wd / "results_validation_window25ms.json").read_text())
  default = json.loads((wd / "results_validation.json").read_text())
  assert w25["meta"]["split"] == default["meta"]["split"] == "validation"
  assert recs[0]["AP"] == w25["per_config"]["base"]["AP"]
  assert recs[1]["AP"] == default["per_config"]["base"]["AP"]
  after = sorted(p.name for p in wd.glob("results*"))
  assert set(before) <= set(after)
  assert all("validation" in n for n in set(after) - set(before))
