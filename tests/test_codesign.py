"""Detector-sensor co-design (`configs/codesign.py`, evdg.training.codesign).

The sensor's setting is a trained parameter: its gradient (the exact
simulator's secant contracted with the loss's gradient in the histograms,
plus the event-rate budget's), its update and range, the config's checks,
and a smoke run that moves the setting, resumes to the same numbers and
restores its detector for evaluation.
"""

import json
import math

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest

from configs import codesign as codesign_file
from data_pipeline import sources
from evdg.core import errors
from evdg.events import relaxed_sim
from evdg.events import sim_histogram
from evdg.training import codesign
from evdg.training import codesign_config
from evdg.training import config_check
from tests import in_step_runs


def _cc(**kw):
  c = codesign_config.config_dict(**kw)
  c.start_step = 0
  return c


def _tiny_update(cc, g_hist):
  """The sensor update's gradient on the relaxation tests' tiny scene
  (two rows, three windows), and the scene."""
  from tests.events import test_relaxed_sim as scene  # pylint: disable=g-import-not-at-top
  exact, _, idx, val, times = scene._scenes()["blobs"]
  geometry = sim_histogram.SimGeometry(scene.HS, scene.WS, scene.SCALE,
                                       scene.WINDOW_US)
  data = ml_collections.ConfigDict({"n_bins": 10, "clip": 10})
  update = codesign.make_sensor_update(geometry, data, cc)
  sensor = codesign.init_state(cc)
  logs = jnp.stack([sensor.log, sensor.log + jnp.asarray([0.1, -0.2, 0.3])])
  sim = {"idx": idx, "val": val, "times": times}
  events = jnp.float32(3e5)
  _, grad, terms = update(sensor, exact, sim, logs, events,
                          jnp.asarray(g_hist), jnp.int32(0))
  return np.asarray(grad, np.float64), terms, (scene, exact, sim, logs)


def _relaxed_objective(scene, exact, sim, logs, weights, clip):
  """sum(weights * min(relaxed histograms, clip)) and the relaxed rate
  (events per second) at the rows' settings `logs` [2, 3]."""
  hist, _ = relaxed_sim.relaxed_rows(
      relaxed_sim.relaxed_state_from_exact(exact), sim["idx"], sim["val"],
      sim["times"], relaxed_sim.LogSetting(*(logs[:, i] for i in range(3))),
      jnp.asarray(sim_histogram.log_table()), temperature=0.2,
      refractory_temperature=0.1, clip=255, **scene.STATIC)
  hist = np.asarray(hist, np.float64)
  rate = hist.sum() / (2 * hist.shape[1] * scene.WINDOW_US * 1e-6)
  return float((weights * np.minimum(hist, clip)).sum()), rate


def test_the_sensor_gradient_pulls_the_loss_back_through_the_relaxation():
  """Its detection part is the relaxed histograms' derivative weighted by
  the loss's gradient in them (clipped cells pass none), its budget part
  2 w excess d log(rate) / dv with the exact rate and the relaxed slope;
  both against central differences of the relaxed simulator, every row
  moving with v."""
  # Weights per polarity, the same in every time bin: a mass that moves
  # across a bin edge (the bins are hard) changes nothing.
  g_hist = np.zeros((2, 3, 20, 8, 12), np.float32)
  g_hist[:, :, :10], g_hist[:, :, 10:] = 0.7, -1.3  # OFF, ON
  cc = _cc(init="th_p=0.3,th_n=0.4,refractory_us=15000", temperature=0.2,
           refractory_temperature=0.1)
  grad, terms, (scene, exact, sim, logs) = _tiny_update(cc, g_hist)
  assert float(terms["rate_penalty"]) == 0
  h = 2e-3
  for i in range(3):
    e = np.zeros(3, np.float32)
    e[i] = h
    plus = _relaxed_objective(scene, exact, sim, logs + e, g_hist, 10)[0]
    minus = _relaxed_objective(scene, exact, sim, logs - e, g_hist, 10)[0]
    fd = (plus - minus) / (2 * h)
    assert grad[i] == pytest.approx(fd, rel=0.05, abs=0.05), (i, grad, fd)
  w, budget = 10.0, 1e5
  cc.update(dict(max_events_per_s=budget, rate_weight=w))
  grad, terms, _ = _tiny_update(cc, np.zeros_like(g_hist))
  excess = math.log(3e5 / budget)
  assert float(terms["rate_penalty"]) == pytest.approx(w * excess ** 2,
                                                       rel=1e-5)
  for i in range(3):
    e = np.zeros(3, np.float32)
    e[i] = h
    slope = (_relaxed_objective(scene, exact, sim, logs + e, g_hist, 10)[1]
             - _relaxed_objective(scene, exact, sim, logs - e, g_hist,
                                  10)[1]) / (2 * h)
    want = 2 * w * excess * slope / 3e5
    assert grad[i] == pytest.approx(want, rel=0.05, abs=1e-3), (i, grad,
                                                                 want)
  assert grad[0] < 0 and grad[1] < 0  # higher thresholds: fewer events


def test_the_setting_moves_from_the_start_step_and_stays_in_range():
  cc = _cc(lr=0.5, every=1)
  cc.start_step = 2
  sensor = codesign.init_state(cc)
  g = jnp.asarray([1.0, -1.0, 1.0], jnp.float32)
  same = codesign.update(sensor, g, cc, jnp.int32(1))
  np.testing.assert_array_equal(same.log, sensor.log)
  moved = codesign.update(sensor, g, cc, jnp.int32(2))
  # Adam's first step: lr against the gradient's sign.
  np.testing.assert_allclose(np.asarray(moved.log - sensor.log),
                             [-0.5, 0.5, -0.5], rtol=1e-4)
  far = codesign.update(sensor, jnp.asarray([-1.0, -1.0, 1.0]),
                        _cc(lr=100.0, every=1), jnp.int32(0))
  v = codesign.setting_of(far.log)
  assert v["th_p"] == pytest.approx(codesign_config.THRESHOLD_RANGE[1], rel=1e-5)
  assert v["refractory_us"] == pytest.approx(
      codesign_config.REFRACTORY_RANGE_US[0], rel=1e-5)
  cc.every = 3
  assert [bool(codesign.active(cc, jnp.int32(t))) for t in range(2, 7)] == [
      False, True, False, False, True]


def test_bad_codesign_settings_are_one_line_each():
  c = codesign_file.get_config("smoke")
  assert config_check.problems(c) == []
  c.codesign.init = "th_p=9,th_n=0.5,refractory_us=10"
  c.codesign.lr = 0.0
  c.codesign.max_events_per_s = -1.0
  c.randomize.fovs = "45,90"
  bad = config_check.problems(c)
  assert any("th_p=9" in b and "[0.05, 4]" in b for b in bad), bad
  assert any("codesign.lr=0.0 must be > 0" in b for b in bad), bad
  assert any("max_events_per_s=-1.0" in b for b in bad), bad
  assert any("randomize.fovs=90" in b for b in bad), bad
  c = codesign_file.get_config("smoke")
  c.randomize.in_step = False
  with pytest.raises(errors.ConfigError, match="randomize.in_step=True"):
    config_check.validate(c)
  c = codesign_file.get_config("smoke")
  c.codesign.init = "nonsense"
  assert any("codesign.init='nonsense'" in b
             for b in config_check.problems(c))


def _config(kept, **codesign_fields):
  c = in_step_runs.three_step_run(codesign_file.get_config("smoke"), kept)
  c.codesign.update(dict(start_fraction=0.0, **codesign_fields))
  return c


def _metrics(workdir):
  return [m for m in map(json.loads, (workdir / "metrics.jsonl").read_text()
                         .splitlines()) if "train/total_loss" in m]


def test_a_codesign_run_moves_its_setting_resumes_and_restores(
    smoke_kept_all, tmp_path):
  """A budget far below the base setting's rate: the penalty dominates and
  both thresholds rise at every step (Adam: by ~lr; `every` = 1 here). Killed after its
  step-2 checkpoint, the run resumes to the same loss and setting; its
  detector restores for evaluation without the run's sensor state."""
  from evdg.training import loop as train  # pylint: disable=g-import-not-at-top
  from evdg.training import checkpoint as ckpt_lib  # pylint: disable=g-import-not-at-top
  c = _config(smoke_kept_all, max_events_per_s=1e3, lr=0.05, every=1)
  wd = tmp_path / "codesign"
  jax.config.update("jax_disable_most_optimizations", True)
  try:
    res = train.train_and_evaluate(c, str(wd), sources.from_config(c))
    assert res["final_step"] == 3
    first = _metrics(wd)
    th_p = [m["train/sensor/th_p"] for m in first]
    th_n = [m["train/sensor/th_n"] for m in first]
    assert th_p[0] > 0.5 and th_n[0] > 0.5  # base: 0.5 / 0.5
    assert np.all(np.diff(th_p) > 0) and np.all(np.diff(th_n) > 0)
    assert all(m["train/sensor/rate_penalty"] > 0 for m in first)
    assert all(m["train/sensor/events_per_s"] > 1e3 for m in first)
    in_step_runs.resume_from_step_2(wd, c)
  finally:
    jax.config.update("jax_disable_most_optimizations", False)
  again = _metrics(wd)
  for key in ("train/total_loss", "train/sensor/th_p", "train/sensor/th_n",
              "train/sensor/refractory_us"):
    np.testing.assert_allclose(again[-1][key], first[-1][key], rtol=1e-6)
  _, _, variables, step, _ = ckpt_lib.load_trained(str(wd), "last")
  assert step == 3 and "params" in variables
