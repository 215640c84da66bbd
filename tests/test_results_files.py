"""Results files: evaluating some configurations again at the same step
adds to a run's results; another step replaces them."""

import json

from evdg.evaluation import results


def _m(ap):
  return {"AP": ap, "AP50": ap, "AP75": ap, "AP_S": ap, "AP_M": ap,
          "AP_L": None}


def test_same_step_keeps_the_other_configurations(tmp_path):
  meta = {"name": "run", "step": 1500, "height": 90, "width": 160,
          "split": "test"}
  results.write_results(tmp_path, {"base": _m(0.1), "e3": _m(0.02),
                                   "e9": _m(0.05)}, dict(meta, steps=1500))
  (tmp_path / "matches").mkdir(exist_ok=True)
  kept = tmp_path / "matches" / "test_e3.npz"
  kept.write_bytes(b"records of e3")
  stale = tmp_path / "matches" / "test_base.npz"
  stale.write_bytes(b"old records of base")
  # One configuration again (as experiments.frequency at the trained
  # window does): the others and their match records stay.
  res = results.write_results(tmp_path, {"base": _m(0.2)},
                              dict(meta, checkpoint="best"))
  on_disk = json.loads((tmp_path / "results.json").read_text())
  assert on_disk == res
  assert sorted(res["per_config"]) == ["base", "e3", "e9"]
  assert res["per_config"]["base"]["AP"] == 0.2
  assert res["per_config"]["e3"]["AP"] == 0.02
  assert kept.exists() and not stale.exists()
  assert res["test_sets"]  # scores over the merged configurations
  # Another step: the file is replaced whole.
  res = results.write_results(tmp_path, {"base": _m(0.3)},
                              dict(meta, step=2000))
  assert list(res["per_config"]) == ["base"] and not kept.exists()
  # Another window has its own file and never merges into this one.
  results.write_results(tmp_path, {"e9": _m(0.4)},
                        dict(meta, step=2000, window_ms=25))
  assert list(json.loads((tmp_path / "results.json").read_text())
              ["per_config"]) == ["base"]


def test_files_without_a_step_are_replaced(tmp_path):
  results.write_results(tmp_path, {"base": _m(0.1), "e3": _m(0.2)},
                        {"name": "run"})
  res = results.write_results(tmp_path, {"e3": _m(0.3)}, {"name": "run"})
  assert list(res["per_config"]) == ["e3"]
