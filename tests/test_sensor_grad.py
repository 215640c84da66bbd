"""`python -m evdg.sensor_grad` on the smoke preset: the relaxed gradient
of a frozen detector's loss and the exact finite differences, and the
one-line errors (a setting outside the range, no kept frames)."""

import dataclasses
import json
import math

import numpy as np
import pytest

from evdg.applications import sensor_grad
from evdg.cli import sensor_grad as sensor_grad_cli
from evdg.core import errors
from evdg.core import sensors

pytestmark = pytest.mark.usefixtures("fast_compiles")

SETTING = "th_p=0.3,th_n=0.45,refractory_us=200,fov=90"


@pytest.fixture(scope="module")
def probe(kept_run):
  data, wd = kept_run
  sensor = sensors.parse_setting(SETTING)
  return wd, sensor, sensor_grad_cli.open_probe(
      wd, sensor, checkpoint="last", batches=1, batch_size=1, seq_len=2,
      data_dir=str(data))


def test_the_command_writes_the_gradient_and_the_differences(kept_run,
                                                             tmp_path,
                                                             capsys):
  data, wd = kept_run
  out = tmp_path / "g.json"
  assert sensor_grad_cli.main([
      f"--workdir={wd}", f"--sensor={SETTING}", "--batch_size=1",
      "--batches=1", "--seq_len=2", "--checkpoint=last",
      f"--data_dir={data}", f"--out={out}"]) == 0
  res = json.loads(out.read_text())
  for key in ("grad", "fd"):
    assert set(res[key]) == {"th_p", "th_n", "refractory_us"}
    assert all(math.isfinite(v) for v in res[key].values())
  assert math.isfinite(res["loss"]) and math.isfinite(res["exact_loss"])
  assert res["fd_step"] == sensor_grad.FD_STEP
  assert res["setting"] == {"th_p": 0.3, "th_n": 0.45,
                            "refractory_us": 200.0, "fov": 90.0}
  assert res["frames"] == 2 and res["batches"] == 1
  assert "wrote" in capsys.readouterr().out


def test_relaxed_loss_tracks_the_exact_one_and_moves_with_the_setting(probe):
  _, sensor, p = probe
  v = sensor_grad.log_vector(sensor)
  loss, grad, rate = p.relaxed(v)
  exact, exact_rate = p.exact(v)
  # A soft count at a moderate temperature: the same loss to a few %.
  assert loss == pytest.approx(exact, rel=0.05)
  assert rate == pytest.approx(exact_rate, rel=0.2)
  assert np.all(np.isfinite(grad)) and np.any(grad != 0)
  # Doubling both thresholds makes fewer events, in both simulators.
  up = v + np.log([2.0, 2.0, 1.0])
  assert p.exact(up)[1] < exact_rate
  assert p.relaxed(up)[2] < rate
  fd = sensor_grad.finite_differences(p, v)
  assert fd.shape == (3,) and np.all(np.isfinite(fd))


def test_a_smoothed_gradient_is_the_mean_over_its_design(probe):
  _, sensor, p = probe
  v = sensor_grad.log_vector(sensor)
  r = 0.05
  smooth = dataclasses.replace(p, smooth_points=4, smooth_radius=r)
  loss, grad, rate = smooth.relaxed(v)
  own = p.relaxed(v)
  assert loss == own[0] and rate == own[2]
  want = np.mean([p.relaxed(v + r * np.asarray(u))[1]
                  for u in sensor_grad.SMOOTHING_DESIGNS[4]], axis=0)
  np.testing.assert_allclose(grad, want, rtol=1e-6)
  with pytest.raises(ValueError, match="smooth_points"):
    dataclasses.replace(p, smooth_points=3)


def test_the_secant_mode_is_the_exact_loss_with_the_exact_secant(probe):
  _, sensor, p = probe
  v = sensor_grad.log_vector(sensor)
  secant = dataclasses.replace(p, mode="secant")
  loss, grad, _ = secant.relaxed(v)
  assert loss == pytest.approx(p.exact(v)[0], rel=1e-6)
  assert np.all(np.isfinite(grad)) and np.any(grad != 0)


def test_bad_settings_and_missing_frames_are_one_line(kept_run, tmp_path,
                                                      capsys):
  data, wd = kept_run
  for spec, words in (("th_p=9,th_n=0.5,refractory_us=10,fov=90",
                       "th_p=9 is outside"),
                      ("th_p=0.5,th_n=0.5,refractory_us=0,fov=90",
                       "refractory_us=0 is outside")):
    with pytest.raises(errors.ConfigError, match=words):
      sensor_grad.check_setting(sensors.parse_setting(spec))
    assert sensor_grad_cli.main([
        f"--workdir={wd}", f"--sensor={spec}", f"--out={tmp_path}/x.json",
        f"--data_dir={data}"]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and words in err
  # A data dir without kept frames: the command that stores them.
  empty = tmp_path / "empty"
  empty.mkdir()
  assert sensor_grad_cli.main([
      f"--workdir={wd}", f"--sensor={SETTING}", f"--out={tmp_path}/x.json",
      f"--data_dir={empty}"]) == 1
  err = capsys.readouterr().err.strip()
  assert len(err.splitlines()) == 1 and "--keep_frames" in err
  # Usage errors: exit status 2.
  with pytest.raises(SystemExit) as e:
    sensor_grad_cli.main([f"--workdir={wd}", f"--sensor={SETTING}",
                          "--out=x.txt"])
  assert e.value.code == 2


def test_search_keeps_the_budget_and_measures_its_setting(kept_run, tmp_path,
                                                         capsys):
  """`python -m evdg.sensor_search` on the smoke model: every trajectory
  point within the budget (half of E_base's rate on the batches), the
  final setting's AP and rate measured over the split, one line for an
  unreachable budget."""
  from evdg.applications import sensor_search  # pylint: disable=g-import-not-at-top
  from evdg.cli import sensor_search as search_cli  # pylint: disable=g-import-not-at-top
  data, wd = kept_run
  base = sensors.get("base")
  p = sensor_grad_cli.open_probe(wd, base, checkpoint="last", batches=1,
                                 batch_size=1, seq_len=2,
                                 mode="straight_through",
                                 data_dir=str(data))
  rate0 = p.exact_rate(sensor_grad.log_vector(base))
  assert rate0 > 0
  budget = 0.5 * rate0
  v, rate, n = sensor_search.project(p.exact_rate,
                                     sensor_grad.log_vector(base), budget)
  assert rate <= budget and n > 2
  assert v[0] > np.log(base.pos_threshold) and v[2] == pytest.approx(
      np.log(base.refractory_us))
  out = tmp_path / "s.json"
  assert search_cli.main([
      f"--workdir={wd}", "--checkpoint=last", "--fov=90",
      f"--max_events_per_s={budget}", "--steps=2", "--batch_size=1",
      "--batches=1", "--seq_len=2", f"--data_dir={data}",
      f"--out={out}"]) == 0
  res = json.loads(out.read_text())
  assert set(res["setting"]) == {"th_p", "th_n", "refractory_us", "fov"}
  assert len(res["trajectory"]) == 3 and res["evaluations"] == 1
  assert all(t["events_per_s"] <= budget * (1 + 1e-9)
             for t in res["trajectory"])
  assert res["events_per_s"] > 0 and "AP" in res and "AP50" in res
  # The split's own rate keeps the budget too (the batches' is scaled).
  assert res["events_per_s"] <= budget * (1 + 1e-9)
  assert res["rate_scale"] > 0 and res["split_rate_evaluations"] >= 2
  assert "wrote" in capsys.readouterr().out
  # A budget that is no rate: one line naming it.
  assert search_cli.main([
      f"--workdir={wd}", "--checkpoint=last", "--max_events_per_s=0",
      "--steps=1", "--batch_size=1", "--batches=1", "--seq_len=2",
      f"--data_dir={data}", f"--out={out}"]) == 1
  err = capsys.readouterr().err.strip()
  assert len(err.splitlines()) == 1 and "max_events_per_s=0" in err

  # A budget below what the highest thresholds and the longest refractory
  # period make (a scene that always fires): the least rate and the fix.
  class Busy:
    def exact_rate(self, v):
      return 5e5 - 1e4 * float(np.sum(v))
  with pytest.raises(errors.ConfigError, match="below what any setting "
                     "reaches.*raise --max_events_per_s"):
    sensor_search.project(Busy().exact_rate, sensor_grad.log_vector(base),
                          1e3)
