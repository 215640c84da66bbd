"""Tests for the training utilities: schedule, checkpoints, metrics, config
argument parsing."""

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
import pytest

from configs import common
from evdg.training import checkpoint
from evdg.training import metrics_log
from evdg.training import optim


def test_onecycle_matches_rvt():
  s = optim.onecycle_schedule(2e-4, 400_000, 1999)
  assert float(s(0)) == pytest.approx(1e-5, rel=1e-5)
  assert float(s(1999)) == pytest.approx(2e-4, rel=1e-5)
  assert float(s(399_999)) == pytest.approx(2e-8, rel=1e-3)
  # Linear in both phases.
  assert float(s(1000)) == pytest.approx(
      1e-5 + (2e-4 - 1e-5) * 1000 / 1999, rel=1e-5)


def test_clip_is_by_value():
  cfg = ml_collections.ConfigDict(dict(
      lr=1.0, warmup_steps=1, div_factor=1.0,
      final_div_factor=1.0, clip_value=1.0, b1=0.9, b2=0.999, eps=1e-8))
  tx, _ = optim.make_optimizer(cfg, total_steps=10)
  params = {"w": jnp.zeros(3)}
  st = tx.init(params)
  # clip(1.0) clamps each element; first Adam step moves by ~lr*sign(g).
  upd, _ = tx.update({"w": jnp.array([5.0, -0.5, 0.0])}, st, params)
  np.testing.assert_allclose(upd["w"], [-1.0, 1.0, 0.0], atol=1e-4)


def test_weight_decay_shrinks_kernels_only():
  cfg = ml_collections.ConfigDict(dict(
      lr=0.1, warmup_steps=1, div_factor=1.0, final_div_factor=1.0,
      clip_value=1.0, b1=0.9, b2=0.999, eps=1e-8, weight_decay=0.5))
  tx, _ = optim.make_optimizer(cfg, total_steps=10)
  params = {"kernel": jnp.full((2, 3), 2.0), "bias": jnp.full(3, 2.0)}
  zero = jax.tree.map(jnp.zeros_like, params)
  upd, _ = tx.update(zero, tx.init(params), params)
  # No gradient: the kernel decays by lr * wd * p, the bias stays.
  np.testing.assert_allclose(upd["kernel"], -0.1 * 0.5 * 2.0, rtol=1e-6)
  np.testing.assert_array_equal(upd["bias"], 0.0)
  # weight_decay 0 (and configs without the field) is plain Adam.
  cfg.weight_decay = 0.0
  a, _ = optim.make_optimizer(cfg, total_steps=10)
  del cfg.weight_decay
  b, _ = optim.make_optimizer(cfg, total_steps=10)
  ref = optax.chain(optax.clip(1.0),
                    optax.adam(optim.onecycle_schedule(0.1, 10, 1)))
  for tx in (a, b):
    assert (jax.tree.structure(tx.init(params))
            == jax.tree.structure(ref.init(params)))


def test_checkpoint_keeps_latest_and_best(tmp_path):
  ck = checkpoint.Checkpointer(tmp_path, keep=1)
  tx = optax.adam(1e-3)
  state = {"p": jnp.arange(3.0), "opt": tx.init({"a": jnp.ones(2)}),
           "step": jnp.int32(0)}
  aps = {2: 0.1, 4: 0.5, 6: 0.2, 8: None}
  for step, ap in aps.items():
    st = dict(state, step=jnp.int32(step))
    ck.save(step, st, {"sampler": step},
            metrics=None if ap is None else {"val/AP": ap})
  assert ck.latest_step() == 8
  assert ck.best_step() == 4
  assert set(ck.all_steps()) == {4, 8}
  restored, meta = ck.restore(ck.resolve("best"), state)
  assert meta == {"sampler": 4} and int(restored["step"]) == 4
  # Optax containers survive the round trip.
  assert type(restored["opt"][0]).__name__ == "ScaleByAdamState"
  with pytest.raises(ValueError, match="no checkpoint at step 3"):
    ck.resolve(3)
  ck.close()


def test_metrics_jsonl(tmp_path):
  w = metrics_log.MetricsWriter(tmp_path)
  for s in range(4):
    w.write(s, {"train/loss": jnp.float32(s), "nan": float("nan")})
  with (tmp_path / "metrics.jsonl").open("a") as f:
    f.write('{"step": 9, "trunc')  # a line cut by a kill
  rows = metrics_log.read_metrics(tmp_path / "metrics.jsonl")
  assert [r["step"] for r in rows] == [0, 1, 2, 3]
  assert rows[2]["train/loss"] == 2.0 and rows[0]["nan"] == "nan"
  w.truncate_after(1)
  assert [r["step"] for r in metrics_log.read_metrics(w.path)] == [0, 1]


def test_parse_arg():
  a = common.parse_arg("backbone=ssms,smoke,steps=7", backbone="rvt",
                       smoke=False, paper=False, steps=100)
  assert (a.backbone, a.smoke, a.paper, a.steps) == ("ssms", True, False, 7)
  assert common.parse_arg(None, x=1).x == 1
  with pytest.raises(ValueError, match="unknown config argument"):
    common.parse_arg("bakbone=rvt", backbone="rvt")
  with pytest.raises(ValueError, match="expected int"):
    common.parse_arg("steps=abc", steps=1)
  with pytest.raises(ValueError, match="needs a value"):
    common.parse_arg("steps", steps=1)


def test_mixtures():
  assert common.MIXTURES["joint_no_fov"] == ("base", "e1", "e3", "e4", "e6")
  assert common.MIXTURES["joint_no_threshold"] == (
      "base", "e4", "e6", "e7", "e9")
  with pytest.raises(ValueError):
    common.mixture("nope")
