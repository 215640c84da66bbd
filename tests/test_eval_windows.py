"""Evaluation at another window length: `evdg.evaluation.window_length` and
`python -m evdg.evaluate --window_ms` (`evaluate.evaluate_workdir`).

The workdir is an untrained smoke model saved as a checkpoint (no train
step is compiled); the data are the in-memory smoke sequences (20 Hz
labels, 50 ms records that tile the time line).
"""

import json

import jax
import numpy as np
import pytest

from configs import joint, static
from evdg.cli import evaluate
from evdg.core import errors
from evdg.data import input_pipeline
from evdg.evaluation import results
from evdg.evaluation import streaming as evaluation
from evdg.evaluation import window_length as eval_windows
from evdg.models import detector
from evdg.training import checkpoint as ckpt_lib
from evdg.training import metrics_log
from evdg.training import optim
from evdg.training import state as train_state
from tests import in_memory_data

H, W = in_memory_data.HEIGHT, in_memory_data.WIDTH


@pytest.fixture(autouse=True, scope="module")
def _fast_compiles():
  jax.config.update("jax_disable_most_optimizations", True)
  yield
  jax.config.update("jax_disable_most_optimizations", False)


def _source(frames=5):
  recs = in_memory_data.sequence("base", "test", frames)
  return input_pipeline.InMemorySource(recs), recs, recs[0]["sequence_id"]


def test_shorter_windows_cut_each_record_and_score_its_last():
  src, recs, sid = _source()
  for ms in (25, 10):
    k = 50 // ms
    w = eval_windows.RewindowedSource(src, ms * 1000)
    assert w.period_us("base") == 50_000
    assert w.num_frames("base", sid) == k * len(recs)
    for i, rec in enumerate(recs):
      wins = [w.frame("base", sid, i * k + j) for j in range(k)]
      np.testing.assert_array_equal(
          np.concatenate([f["events"] for f in wins]), rec["events"])
      for j, f in enumerate(wins):
        assert f["t_start_us"] == rec["t_start_us"] + j * ms * 1000
        assert f["t_end_us"] - f["t_start_us"] == ms * 1000
        assert f["label_index"] == i
        assert np.all((f["events"]["t"] >= f["t_start_us"])
                      & (f["events"]["t"] < f["t_end_us"]))
      *between, last = wins
      assert last["scored"] and last["t_end_us"] == rec["t_end_us"]
      np.testing.assert_array_equal(last["boxes"], rec["boxes"])
      assert all(not f["scored"] and f["boxes"].shape == (0, 4)
                 and f["labels"].shape == (0,) for f in between)


def test_longer_windows_join_records_without_overlap():
  src, recs, sid = _source(frames=5)
  w = eval_windows.RewindowedSource(src, 100_000)
  assert w.num_frames("base", sid) == 2  # the 5th record is left over
  for j in range(2):
    f, a, b = w.frame("base", sid, j), recs[2 * j], recs[2 * j + 1]
    assert f["scored"] and f["label_index"] == 2 * j + 1
    assert (f["t_start_us"], f["t_end_us"]) == (a["t_start_us"],
                                                b["t_end_us"])
    np.testing.assert_array_equal(
        f["events"], np.concatenate([a["events"], b["events"]]))
    np.testing.assert_array_equal(f["boxes"], b["boxes"])


def test_windows_that_cannot_be_cut_are_refused():
  src, recs, sid = _source()
  with pytest.raises(errors.ConfigError, match="30 ms window does not tile "
                     "the 50 ms records"):
    eval_windows.RewindowedSource(src, 30_000).num_frames("base", sid)
  gap = [dict(r, t_start_us=r["t_start_us"] + 1_000_000 * (i > 2),
              t_end_us=r["t_end_us"] + 1_000_000 * (i > 2))
         for i, r in enumerate(recs)]
  w = eval_windows.RewindowedSource(input_pipeline.InMemorySource(gap),
                                    100_000)
  w.frame("base", sid, 0)
  with pytest.raises(errors.ConfigError, match="without gaps"):
    w.frame("base", sid, 1)
  given = input_pipeline.InMemorySource(
      [{k: v for k, v in r.items() if k != "events"} |
       {"histogram": np.zeros((20, H, W), np.uint8)} for r in recs])
  with pytest.raises(errors.ConfigError, match="ready histograms"):
    eval_windows.RewindowedSource(given, 25_000).period_us("base")


def test_s5_step_scale_follows_the_window():
  ssms = joint.get_config("smoke,backbone=ssms").model
  for ms, scale in ((25, 0.5), (10, 0.2), (100, 2.0), (50, 1.0)):
    out, s = eval_windows.scaled_model_config(ssms, ms * 1000, 50_000)
    assert s == pytest.approx(scale)
    assert out.backbone.s5.step_scale == pytest.approx(scale)
  assert ssms.backbone.s5.step_scale == 1.0  # the trained block is kept
  rvt = joint.get_config("smoke").model
  assert eval_windows.scaled_model_config(rvt, 25_000, 50_000) == (rvt, None)


def _untrained_workdir(path, config):
  """A workdir with config.json and an initialised (untrained) checkpoint:
  what `evaluate_workdir` restores, without compiling a train step."""
  model = detector.from_config(config.model)
  tx, _ = optim.make_optimizer(config.optim, config.train.steps)
  state = train_state.create_train_state(
      config, model, tx, jax.random.key_data(jax.random.key(0)), H, W)
  path.mkdir(parents=True, exist_ok=True)
  metrics_log.write_config(path, ckpt_lib.with_input_size(config, H, W))
  ckpt = ckpt_lib.Checkpointer(path)
  try:
    ckpt.save(1, state, {"sampler": {}, "mixture": ["base"]})
  finally:
    ckpt.close()
  return path


def test_window_evaluation_keeps_the_default_and_its_label_frames(tmp_path):
  c = static.get_config("smoke")
  c.progress = False
  c.eval.configs = "base"
  data = in_memory_data.dataset(["base"], frames=6)
  wd = _untrained_workdir(tmp_path / "wd", c)

  def run(window_ms=None):
    return evaluate.evaluate_workdir(wd, "last", "base", log=lambda *_: 0,
                                     window_ms=window_ms, data=data)

  default = run()
  default_json = (wd / "results.json").read_text()
  same = run(50)
  assert same["per_config"] == default["per_config"]  # exactly
  short = run(25)
  assert (wd / "results.json").read_text() == default_json  # kept
  saved = json.loads((wd / "results_window25ms.json").read_text())
  assert saved["meta"]["window_ms"] == 25
  assert saved["meta"]["trained_window_ms"] == 50
  assert saved["meta"]["step_scale"] is None  # RVT: no time step
  assert short["per_config"]["base"]["AP"] is not None
  recs = {w: results.load_matches(wd, ["base"], window_ms=w)["base"]
          for w in (None, 50, 25)}
  for w in (50, 25):  # the same labelled frames are scored
    np.testing.assert_array_equal(recs[w].frame_index,
                                  recs[None].frame_index)
    np.testing.assert_array_equal(recs[w].sequence_id,
                                  recs[None].sequence_id)
  assert len(recs[None].frame_index) == 6


def test_ssms_window_evaluation_passes_the_step_scale(tmp_path, monkeypatch):
  c = static.get_config("smoke,backbone=ssms")
  c.eval.configs = "base"
  saved = ckpt_lib.with_input_size(c, H, W)
  monkeypatch.setattr(evaluate.sources, "load_trained",
                      lambda wd, which: (saved, None, None, 3, (H, W)))
  seen = {}

  def spy(model, variables, source, names, **kwargs):
    del variables, kwargs
    seen["model"], seen["frames"] = model, source.num_frames(
        "base", source.sequences("base")[0])
    return evaluation.ConfigResults({n: {"AP": 0.5} for n in names})

  monkeypatch.setattr(evaluate.evaluation, "evaluate_configs", spy)
  res = evaluate.evaluate_workdir(
      tmp_path, "last", "base", log=lambda *_: 0, window_ms=25,
      data=in_memory_data.dataset(["base"], frames=4))
  assert seen["model"].s5_kwargs["step_scale"] == pytest.approx(0.5)
  assert seen["frames"] == 8  # two 25 ms windows per 50 ms label frame
  assert res["meta"]["step_scale"] == pytest.approx(0.5)
  on_disk = json.loads((tmp_path / "results_window25ms.json").read_text())
  assert on_disk["meta"]["step_scale"] == pytest.approx(0.5)
