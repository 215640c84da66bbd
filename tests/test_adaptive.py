"""The closed-loop adaptive sensor (evdg.adaptive, evdg.applications.adaptive) on
the smoke preset's kept frames and a 2-step model (conftest `kept_run`)."""

import dataclasses
import json

import numpy as np
import pytest

from data_pipeline import presets
from data_pipeline import resimulation
from evdg.applications import adaptive as adaptive_eval
from evdg.cli import adaptive
from evdg.cli import evaluate
from evdg.core import sensors

pytestmark = pytest.mark.usefixtures("fast_compiles")

SMOKE = presets.get("smoke")
BASE = sensors.get("base")


def _base_rate(data) -> float:
  w = resimulation.resimulate_windows("smoke", "test", 0, "base", str(data))
  return np.mean([len(e) for e in w.events]) / (SMOKE.window_us / 1e6)


def test_controller_scales_both_thresholds_by_the_rate_ratio():
  c = adaptive_eval.RateController(1000.0, gain=0.5)
  up = c.next_setting(BASE, 200, 0.05)  # 4000 events/s: 4x the budget
  assert up.pos_threshold == pytest.approx(1.0)
  assert up.neg_threshold == pytest.approx(1.0)
  assert up.refractory_us == BASE.refractory_us
  assert up.fov_deg == BASE.fov_deg
  assert sensors.parse_setting(up.name) == dataclasses.replace(
      up, name="custom")
  # An asymmetric pair keeps its ratio; an empty window lowers both.
  asym = dataclasses.replace(BASE, pos_threshold=0.3, neg_threshold=0.9)
  down = c.next_setting(asym, 0, 0.05)
  assert down.pos_threshold == pytest.approx(0.3 * 0.5)
  assert down.neg_threshold / down.pos_threshold == pytest.approx(3.0)
  # The range clips the factor, not one threshold alone.
  top = adaptive_eval.RateController(1.0, gain=1.0, th_max=1.2)
  big = top.next_setting(asym, 10_000, 0.05)
  assert big.neg_threshold == pytest.approx(1.2)
  assert big.pos_threshold == pytest.approx(0.4)
  same = c.next_setting(BASE, 50, 0.05)  # on budget: unchanged values
  assert (same.pos_threshold, same.neg_threshold) == (0.5, 0.5)


@pytest.mark.parametrize("kwargs, match", [
    (dict(target_rate=0.0), "target_rate"),
    (dict(target_rate=float("nan")), "finite"),
    (dict(target_rate=1.0, gain=0.0), "gain"),
    (dict(target_rate=1.0, th_min=1.0, th_max=0.5), "th_min"),
])
def test_bad_controllers_are_refused(kwargs, match):
  with pytest.raises(ValueError, match=match):
    adaptive_eval.RateController(**kwargs)


def test_at_rate_interpolates_in_log_rate():
  pts = [(100.0, 0.1), (10_000.0, 0.3), (1000.0, None)]
  assert adaptive_eval.at_rate(pts[:2], 1000.0) == pytest.approx(0.2)
  assert adaptive_eval.at_rate(pts[:2], 50.0) is None
  assert adaptive_eval.at_rate(pts, 500.0) is None  # a None neighbour


def test_closed_loop_equals_its_replay_as_a_schedule(kept_run):
  """The events of the closed loop are those of a schedule that switches
  to each chosen setting at its window: the controller only decides, the
  simulator's state carries as at any switch."""
  data, _ = kept_run
  rate = _base_rate(data)
  c = adaptive_eval.RateController(rate / 3, gain=0.5)
  seen = []

  def choose(k, sensor, events):
    seen.append((k, sensor.pos_threshold, len(events)))
    return c.next_setting(sensor, len(events), SMOKE.window_us / 1e6)

  w, used = resimulation.resimulate_closed_loop(
      "smoke", "test", 0, BASE, choose, str(data))
  assert [k for k, _, _ in seen] == list(range(9))
  assert used[0] == BASE and used[-1].pos_threshold > 0.5  # it adapted
  schedule = [(0, BASE)] + [
      (k * SMOKE.label_period_us, s) for k, s in enumerate(used)
      if k and dataclasses.replace(s, name="x") != dataclasses.replace(
          used[k - 1], name="x")]
  assert len(schedule) > 2
  replay, _ = resimulation.resimulate_schedule("smoke", "test", 0, schedule,
                                               str(data))
  for a, b in zip(w.events, replay.events):
    np.testing.assert_array_equal(a, b)
  # No control: the plain resimulation, event for event.
  plain = resimulation.resimulate_windows("smoke", "test", 0, BASE, str(data))
  w0, _ = resimulation.resimulate_closed_loop("smoke", "test", 0, BASE,
                                              lambda k, s, e: s, str(data))
  for a, b in zip(plain.events, w0.events):
    np.testing.assert_array_equal(a, b)
  with pytest.raises(ValueError, match="keeps the FoV"):
    resimulation.resimulate_closed_loop("smoke", "test", 0, BASE,
                                        lambda k, s, e: "e9", str(data))


def test_cli_writes_the_comparison(kept_run, capsys):
  data, wd = kept_run
  rate = _base_rate(data)
  assert adaptive.main([f"--workdir={wd}", f"--target_rate={rate / 2:.0f}",
                        "--fixed=0.5,1.0", "--checkpoint=last",
                        "--name=t"]) == 0
  out = capsys.readouterr().out
  assert "adaptive: AP" in out
  res = json.loads((wd / "adaptive_t.json").read_text())
  a = res["adaptive"]
  assert a["windows"] == 10 and 0 <= a["AP"] <= 1
  assert a["th_max"] > 0.5  # over budget at 0.5: the thresholds went up
  assert [f["th"] for f in res["fixed"]] == [0.5, 1.0]
  # The fixed 0.5 run is the base configuration: the evaluation's AP.
  want = evaluate.evaluate_workdir(wd, "last", "base", "test",
                                   log=lambda *a: None)
  assert res["fixed"][0]["AP"] == want["per_config"]["base"]["AP"]
  assert res["fixed"][0]["events_per_s"] == pytest.approx(rate)
  assert res["fixed"][1]["events_per_s"] < res["fixed"][0]["events_per_s"]
  assert set(res["trace"]) == {"t11r00"}
  assert len(res["trace"]["t11r00"]["th_p"]) == 10
  assert res["meta"]["target_rate"] == pytest.approx(round(rate / 2))
  assert (wd / "adaptive_t.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_cli_errors(kept_run, tmp_path, capsys):
  _, wd = kept_run
  for bad in (["--target_rate=0"], ["--target_rate=100", "--gain=5"],
              ["--target_rate=100", "--th_range=1"],
              ["--target_rate=100", "--fixed=x"],
              ["--target_rate=100", "--initial=e99"]):
    with pytest.raises(SystemExit) as e:
      adaptive.main([f"--workdir={wd}"] + bad)
    assert e.value.code == 2, bad
    assert "error" in capsys.readouterr().err
  # No kept frames there: the build command that keeps them.
  assert adaptive.main([f"--workdir={wd}", "--target_rate=100",
                        f"--data_dir={tmp_path}"]) == 1
  assert "--keep_frames" in capsys.readouterr().err
