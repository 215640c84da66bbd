"""Sensor switches mid-stream (`python -m evdg.switch`) on the smoke preset.

One module build of smoke base (90 deg) with --keep_frames and one static
smoke workdir trained 2 steps on it (as tests/test_sensitivity.py), one CLI
run of base@0;e3@0.25 shared by the tests. Schedule errors need neither.
"""

import json

import numpy as np
import pytest

from data_pipeline import generate
from data_pipeline import layout
from data_pipeline import presets
from data_pipeline import resimulation
from evdg.applications import switch as switch_eval
from evdg.cli import evaluate
from evdg.cli import switch
from evdg.core import sensors
from evdg.events import simulator as sim_lib
from evdg.events.types import empty_events

pytestmark = pytest.mark.usefixtures("fast_compiles")

SMOKE = presets.get("smoke")
PERIOD, DURATION = SMOKE.label_period_us, 500_000


@pytest.fixture(scope="module")
def built(kept_run):
  """(data dir, trained workdir): smoke base + e9 with kept frames."""
  return kept_run


@pytest.fixture(scope="module")
def switched(built):
  """The CLI's run of base@0;e3@0.25: switch_<name>.json's content."""
  _, wd = built
  assert switch.main([f"--workdir={wd}", "--schedule=base@0;e3@0.25",
                      "--checkpoint=last"]) == 0
  return json.loads((wd / "switch_base_0s-e3_0.25s.json").read_text())


def test_no_switch_gives_the_evaluations_ap(built):
  _, wd = built
  res, path, png = switch.switch_workdir(wd, "base@0", checkpoint="last",
                                         log=lambda *a: None)
  want = evaluate.evaluate_workdir(wd, "last", "base", "test",
                                   log=lambda *a: None)
  assert res["AP"] == want["per_config"]["base"]["AP"]
  assert res["AP50"] == want["per_config"]["base"]["AP50"]
  assert res["windows"] == 10 and path.endswith("switch_base_0s.json")
  assert len(res["switches"]) == 1 and res["switches"][0]["bins"]["pre"] is None


def _hand_run(data, switch_chunk, sensors_, carry):
  """Windows of the smoke test sequence, simulated by hand chunk by chunk:
  sensors_[0] before chunk `switch_chunk`, sensors_[1] from it on, the
  second simulator seeded with the first's state (carry) or reset on the
  frame at the switch (fresh)."""
  path = layout.frames_path(layout.frames_dir(str(data)), "smoke", 90.0,
                            "test", *SMOKE.sequences("test")[0])
  h, w = SMOKE.sensor_height, SMOKE.sensor_width
  eps = sensors_[0].log_eps
  out, pending = [], empty_events()
  with layout.FramesReader(path) as r:
    times, off = r.times_us, r.chunk_offsets
    sim = sim_lib.DVSSimulator(sensors_[0], h, w)
    sim.reset(sim_lib.log_intensity(r.chunk(0)[0], eps), int(times[0]))
    for c in range(1, r.num_chunks):
      if c == switch_chunk:
        new = sim_lib.DVSSimulator(sensors_[1], h, w)
        if carry:  # the state as it stands, put into the new sensor
          st = sim.state()
          new.reset(st["prev"], st["time_us"])
          new._ref = sim._ref  # pylint: disable=protected-access
          new._last = sim._last  # pylint: disable=protected-access
        else:
          new.reset(sim_lib.log_intensity(r.chunk(c - 1)[-1], eps),
                    int(times[off[c] - 1]))
          pending = empty_events()
        sim = new
      ts = times[off[c]:off[c + 1]]
      ev = generate.bin_events(
          sim.step(sim_lib.log_intensity(r.chunk(c), eps), ts),
          SMOKE.sensor_scale)
      pending = np.concatenate([pending, ev])
      t_end = int(ts[-1])
      i0, i1 = np.searchsorted(pending["t"], [t_end - SMOKE.window_us,
                                              t_end])
      out.append(pending[i0:i1])
      pending = pending[i1:]
  return out


def test_threshold_switch_carries_the_simulator_state(built):
  data, _ = built
  base, e3 = sensors.get("base"), sensors.get("e3")
  got, active = resimulation.resimulate_schedule(
      "smoke", "test", 0, [(0, base), (250_000, e3)], str(data))
  assert active.tolist() == [0] * 5 + [1] * 5
  carried = _hand_run(data, 6, (base, e3), carry=True)
  fresh = _hand_run(data, 6, (base, e3), carry=False)
  whole = resimulation.resimulate_windows("smoke", "test", 0, "base",
                                          str(data))
  for k in range(5):  # before the switch: the base events
    np.testing.assert_array_equal(got.events[k], whole.events[k])
  for k in range(10):
    np.testing.assert_array_equal(got.events[k], carried[k])
  after = np.concatenate(got.events[5:])
  fresh_after = np.concatenate(fresh[5:])
  assert after.size and (after.size != fresh_after.size
                         or not np.array_equal(after, fresh_after))


def test_switch_writes_bins_baselines_and_png(built, switched):
  _, wd = built
  res = switched
  assert res["meta"]["schedule"] == "base@0;e3@0.25"
  assert res["meta"]["bin_ms"] == 50.0 and res["windows"] == 10
  sw = res["switches"]
  assert [s["index"] for s in sw] == [0, 1]
  s = sw[1]
  assert s["from"] == "base" and s["to"] == "e3" and s["time_s"] == 0.25
  assert s["carried"] == "simulator+model"
  for key in ("switched", "pre", "post"):
    bins = s["bins"][key]
    assert [b["t0_ms"] for b in bins] == [-250, -200, -150, -100, -50, 0, 50,
                                          100, 150, 200]
    for b in bins:
      assert set(b) == {"t0_ms", "t1_ms", "windows", "AP", "AP50",
                        "events_per_s"}
      assert b["windows"] == 1 and b["events_per_s"] >= 0
      assert b["AP"] is None or 0 <= b["AP"] <= 1
  # Before the switch the switched run is the pre-switch run; after it, a
  # higher threshold makes fewer events than base.
  pre, sw1 = s["bins"]["pre"], s["bins"]["switched"]
  post = s["bins"]["post"]
  for a, b in zip(pre[:5], sw1[:5]):
    assert a == b and a["events_per_s"] > 0
  for a, b in zip(pre[5:], sw1[5:]):
    assert b["events_per_s"] < a["events_per_s"]
  assert all(b["windows"] == 1 for b in post)
  png = wd / "switch_base_0s-e3_0.25s.png"
  assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize("text, match", [
    ("", "empty schedule"),
    ("base", "not SETTING@SECONDS"),
    ("base@0;nope@0.25", "unknown"),
    ("base@0;e3@x", "not a number"),
    ("e3@0.1", "first schedule entry must be at 0"),
    ("base@0;e3@0.3;e4@0.25", "increase strictly"),
    ("base@0;e3@0.5", "outside the sequence"),
    ("base@0;e3@0.26", "not on a window boundary.*0.25 s or 0.3 s"),
    ("base@0;th_p=0.3,th_n=0.3,refractory_us=10@0.25", "missing|fov"),
])
def test_bad_schedules_are_refused(text, match):
  with pytest.raises(ValueError, match=match):
    switch_eval.parse_schedule(text, period_us=PERIOD, duration_us=DURATION)


def test_setting_entries_keep_their_commas():
  s = switch_eval.parse_schedule(
      "base@0; th_p=0.3,th_n=0.4,refractory_us=1000,fov=90@0.1",
      period_us=PERIOD, duration_us=DURATION)
  assert s[1].t_us == 100_000 and s[1].sensor.neg_threshold == 0.4
  text = switch_eval.schedule_text(s)
  assert switch_eval.parse_schedule(text) == s
  assert "," not in switch_eval.schedule_name(s)


def test_cli_errors(built, tmp_path, capsys):
  _, wd = built
  with pytest.raises(SystemExit) as e:
    switch.main([f"--workdir={wd}", "--schedule=base@0;e3@0.6"])
  assert e.value.code == 2 and "outside the sequence" in capsys.readouterr().err
  with pytest.raises(SystemExit) as e:
    switch.main([f"--workdir={wd}", "--schedule=base@0;bogus@0.1"])
  assert e.value.code == 2 and "unknown" in capsys.readouterr().err.lower()
  # Kept frames missing: the build command that keeps them.
  assert switch.main([f"--workdir={wd}", "--schedule=base@0;e3@0.25",
                      f"--data_dir={tmp_path}"]) == 1
  err = capsys.readouterr().err
  assert "no kept frames" in err and "--keep_frames" in err
  # A FoV switch to frames that were not kept (45 deg: e7's).
  assert switch.main([f"--workdir={wd}", "--schedule=base@0;e7@0.25"]) == 1
  assert "FoV 45 deg" in capsys.readouterr().err


def test_switch_sensor_keeps_state_and_refuses_another_fov():
  sim = sim_lib.DVSSimulator("base", 4, 4)
  sim.reset(np.zeros((4, 4), np.float32), 0)
  sim.step(np.full((1, 4, 4), 0.7, np.float32), [1000])
  before = sim.state()
  sim.switch_sensor("e3")
  after = sim.state()
  assert sim.sensor.pos_threshold == 1.0
  for k in ("prev", "ref", "last_us"):
    np.testing.assert_array_equal(before[k], after[k])
  with pytest.raises(ValueError, match="fov_deg must stay"):
    sim.switch_sensor("e9")
