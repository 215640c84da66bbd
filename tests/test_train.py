"""End-to-end training tests on an in-memory dataset.

The trainer is handed its data (`input_pipeline.Dataset`); these tests give
it random examples at the smoke preset's size (tests/in_memory_data.py),
so no dataset is generated. Each run is a few steps of the tiny model.
Training on the generated dataset through `data_pipeline.sources` is
tested by test_evaluate.py and test_distributed.py.
"""

import json
import os
import pathlib
import subprocess
import sys

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from configs import joint, static
from evdg.models import detector
from evdg.training import checkpoint
from evdg.training import loop as train
from evdg.training import metrics_log
from evdg.training import step as step_lib
from tests import in_memory_data
from tests import processes

SMOKE_CONFIGS = ("base", "e1", "e3", "e4", "e6", "e7", "e9")
TRAIN_KEYS = {
    "train/loss", "train/iou_loss", "train/conf_loss", "train/cls_loss",
    "train/num_fg", "train/total_loss", "train/lr", "train/l2_grads",
    "train/l2_params", "perf/data_fraction", "perf/frames_per_s"}
METRICS = {"AP", "AP50", "AP75", "AP_S", "AP_M", "AP_L"}


@pytest.fixture(autouse=True, scope="module")
def _fast_compiles():
  # A few steps of a tiny model: compile time dominates, so trade run speed
  # for compile speed (as flax's imagenet train test does).
  jax.config.update("jax_disable_most_optimizations", True)
  yield
  jax.config.update("jax_disable_most_optimizations", False)


@pytest.fixture(scope="module")
def smoke_data():
  return in_memory_data.dataset(SMOKE_CONFIGS)


def _config(module, arg, data, **overrides):
  del data  # handed to the trainer, not named by the config
  c = module.get_config(arg)
  c.data.build_if_missing = False
  c.progress = False
  for k, v in overrides.items():
    node = c
    *path, leaf = k.split(".")
    for p in path:
      node = node[p]
    node[leaf] = v
  return c


def _check_run(workdir, out, expect_keys):
  rows = metrics_log.read_metrics(pathlib.Path(workdir) / "metrics.jsonl")
  train_rows = [r for r in rows if "train/loss" in r]
  assert [r["step"] for r in train_rows] == [1, 2, 3]
  for r in train_rows[1:]:
    assert set(r) - {"step"} == expect_keys
    assert all(np.isfinite(v) for k, v in r.items())
  val_rows = [r for r in rows if "val/AP" in r]
  assert val_rows and 0 <= val_rows[-1]["val/AP"] <= 1
  res = json.loads((pathlib.Path(workdir) / "results.json").read_text())
  assert set(res["per_config"]) == {"base", "e3", "e9"}
  for m in res["per_config"].values():
    assert set(m) == METRICS
    assert all(v is None or 0 <= v <= 1 for v in m.values())
  assert set(res["test_sets"]) == {"1"}
  assert set(res["test_sets"]["1"]["AP"]) == {"mean", "std", "n"}
  assert (pathlib.Path(workdir) / "results.md").read_text().startswith("# ")
  assert (pathlib.Path(workdir) / "config.json").exists()
  assert out["final_step"] == 3
  assert (pathlib.Path(workdir) / "checkpoints" / "3").is_dir()


@pytest.fixture(scope="module")
def joint_run(smoke_data, tmp_path_factory):
  """(workdir, train_and_evaluate's output) of the joint smoke run (3
  steps, validation at 3, evaluation at the end): the reference of the
  resume and multi-device tests too, so it is trained once."""
  wd = tmp_path_factory.mktemp("joint") / "wd"
  out = train.train_and_evaluate(_config(joint, "smoke", smoke_data), str(wd),
                                 smoke_data)
  return wd, out


def test_training_curves_go_to_tensorboard(joint_run, tmp_path):
  """The smoke run's scalars are in <workdir>/tensorboard/ as event files,
  the same values as metrics.jsonl (losses, learning rate, validation AP
  per configuration); log.tensorboard=False writes none."""
  from evdg.training import tensorboard  # pylint: disable=g-import-not-at-top
  wd, _ = joint_run
  assert list((wd / "tensorboard").glob("events.out.tfevents.*"))
  scalars = tensorboard.read_scalars(wd / "tensorboard")
  rows = metrics_log.read_metrics(wd / "metrics.jsonl")
  for key in ("train/total_loss", "train/lr", "val/AP"):
    want = [(r["step"], r[key]) for r in rows if key in r]
    got = scalars[key]
    assert want and [s for s, _ in got] == [s for s, _ in want], key
    # TensorBoard keeps float32 values.
    assert [v for _, v in got] == pytest.approx([v for _, v in want],
                                                rel=1e-6), key
  assert any(k.startswith("val/AP/") for k in scalars), sorted(scalars)
  quiet = metrics_log.MetricsWriter(tmp_path, tensorboard=False)
  quiet.write(1, {"train/loss": 1.0})
  quiet.close()
  assert not (tmp_path / "tensorboard").exists()


def _train_losses(workdir) -> list[float]:
  rows = metrics_log.read_metrics(pathlib.Path(workdir) / "metrics.jsonl")
  return [r["train/total_loss"] for r in rows if "train/total_loss" in r]


def test_smoke_rvt_joint(joint_run):
  wd, out = joint_run
  _check_run(wd, out, TRAIN_KEYS)
  # The saved config records the input size: the trained model restores
  # without its data.
  saved = checkpoint.load_config(wd)
  assert checkpoint.input_size(saved) == (in_memory_data.HEIGHT,
                                          in_memory_data.WIDTH)
  _, _, variables, step, size = checkpoint.load_trained(wd, "last")
  assert step == 3 and size == (in_memory_data.HEIGHT, in_memory_data.WIDTH)
  assert set(variables) == {"params", "batch_stats"}


# ~95 s on a slow day: the S5 layers and the H2 term have their own tests
# (tests/models/test_s5.py, test_h2.py) and the train step is the RVT one;
# run with ./run.sh test-slow.
@pytest.mark.slow
def test_smoke_ssms_static_with_h2(smoke_data, tmp_path):
  cfg = _config(static, "smoke,backbone=ssms", smoke_data)
  assert cfg.mixture.names == "base" and cfg.loss.h2_weight > 0
  out = train.train_and_evaluate(cfg, str(tmp_path), smoke_data)
  _check_run(tmp_path, out, TRAIN_KEYS | {"train/h2"})
  # The H2 report of the run: every S5 layer, trained and initial energies
  # from the same closed form the loss uses, the term's share of the loss.
  from evdg.models import h2 as h2_lib  # pylint: disable=g-import-not-at-top
  from experiments import h2_report  # pylint: disable=g-import-not-at-top
  rec = h2_report.report(tmp_path, "last")
  assert sorted(rec["per_layer"]) == [f"backbone/stage{i}/temporal/s5"
                                      for i in range(1, 5)]
  for v in rec["per_layer"].values():
    assert 0 < v["band"] < v["full"] and 0 < v["band_init"] < v["full_init"]
  _, _, variables, _, _ = checkpoint.load_trained(tmp_path, "last")
  s5c = cfg.model.backbone.s5
  want = h2_lib.h2_regularizer(variables["params"], tuple(cfg.loss.h2_band),
                               1.0, s5c.step_scale, s5c.discretization)
  np.testing.assert_allclose(rec["band"], float(want), rtol=1e-5)
  assert rec["band"] != rec["band_init"]  # training moved the poles
  rows = [r for r in metrics_log.read_metrics(tmp_path / "metrics.jsonl")
          if "train/h2" in r]
  np.testing.assert_allclose(rec["loss_share_last"], cfg.loss.h2_weight
                             * rows[-1]["train/h2"]
                             / rows[-1]["train/total_loss"], rtol=1e-6)
  assert "| " + cfg.name + " |" in h2_report.table([rec])


def test_killed_run_resumes_to_the_same_numbers(smoke_data, joint_run,
                                                 tmp_path, monkeypatch):
  ref_dir, ref = joint_run
  run = lambda wd: train.train_and_evaluate(
      _config(joint, "smoke", smoke_data), str(wd), smoke_data)
  # Kill the run in the middle of step 3 (after the step-2 save).
  calls = {"n": 0}
  orig = train.input_pipeline.BatchIterator.__next__

  def dying_next(self):
    calls["n"] += 1
    if calls["n"] == 3:
      raise KeyboardInterrupt("killed")
    return orig(self)

  monkeypatch.setattr(train.input_pipeline.BatchIterator, "__next__",
                      dying_next)
  with pytest.raises(KeyboardInterrupt):
    run(tmp_path / "run")
  monkeypatch.setattr(train.input_pipeline.BatchIterator, "__next__", orig)
  assert sorted(int(p.name) for p in (tmp_path / "run" / "checkpoints")
                .iterdir() if p.name.isdigit()) == [2]
  resumed = run(tmp_path / "run")
  # Same numbers exactly (timing figures aside): training, validation and
  # the final evaluation.
  strip = lambda d: {k: v for k, v in d.items() if not k.startswith("perf")}
  assert strip(resumed["train"]) == strip(ref["train"])
  assert resumed["results"]["per_config"] == ref["results"]["per_config"]
  rows = [strip(r) for r in metrics_log.read_metrics(
      tmp_path / "run" / "metrics.jsonl")]
  assert rows == [strip(r) for r in metrics_log.read_metrics(
      ref_dir / "metrics.jsonl")]
  assert [r["step"] for r in rows if "train/loss" in r] == [1, 2, 3]


@pytest.mark.parametrize("key,what", [("train/total_loss", "loss"),
                                      ("train/l2_grads", "gradient norm")])
def test_non_finite_loss_stops_and_keeps_last_good(smoke_data, tmp_path,
                                                   monkeypatch, key, what):
  orig = step_lib.jit_train_step

  def poisoned(*a, **k):
    # The compiled step is the joint run's (no new program to compile);
    # its loss from step 2 on is replaced outside it.
    compiled = orig(*a, **k)

    def fn(state, batch):
      poison = int(state.step) >= 2  # read before the state is donated
      new, m = compiled(state, batch)
      if poison:
        m = dict(m, **{key: jnp.float32(jnp.nan)})
      return new, m
    return fn

  monkeypatch.setattr(step_lib, "jit_train_step", poisoned)
  cfg = _config(joint, "smoke", smoke_data, **{"train.eval_every": 0})
  with pytest.raises(train.NonFiniteLossError) as e:
    train.train_and_evaluate(cfg, str(tmp_path), smoke_data)
  # The update that made state step 3 diverged; step 2 is the last good
  # checkpoint, named once, with the batch and the setting to lower.
  msg = str(e.value)
  assert f"non-finite {what} nan at training step 3 (batch: " in msg, msg
  assert "the last checkpoint, step 2 in " in msg, msg
  assert "--config.optim.lr=" in msg and len(msg.splitlines()) == 1, msg
  ck = sorted(p.name for p in (tmp_path / "checkpoints").iterdir()
              if p.name.isdigit())
  assert ck == ["2"]


# One training run of the joint smoke config on in-memory data, in a process
# of its own: argv = WORKDIR [ADDRESS NUM_PROCESSES PROCESS_ID] (the last
# three join a multi-process job). Prints process 0's training losses.
_TRAIN_PROCESS = r"""
import os, sys, json
sys.path.insert(0, os.getcwd())
import jax
jax.config.update("jax_platforms", "cpu")
jax.config.update("jax_disable_most_optimizations", True)
from configs import joint
from evdg.training import loop as train
from evdg.training import metrics_log
from evdg.training import sharding
from tests import in_memory_data
from tests.test_train import SMOKE_CONFIGS
if len(sys.argv) > 2:
  assert sharding.initialize_distributed("", sys.argv[2], int(sys.argv[3]),
                                         int(sys.argv[4]))
assert len(jax.devices()) == 2, jax.devices()
data = in_memory_data.dataset(SMOKE_CONFIGS)
c = joint.get_config("smoke")
c.data.build_if_missing = False
c.progress = False
c.num_devices = 2
c.train.eval_every = 0  # training only: the losses are compared
c.eval.at_end = False
train.train_and_evaluate(c, sys.argv[1], data)
if jax.process_index() == 0:
  rows = metrics_log.read_metrics(os.path.join(sys.argv[1], "metrics.jsonl"))
  print(json.dumps([r["train/total_loss"] for r in rows
                    if "train/total_loss" in r]))
else:
  print("null")
"""


# ~85 s on 2 cores (three processes compiling at once; the persistent
# compilation cache does not carry over: the pair's keys differ).
def test_two_devices_and_two_processes_give_the_same_loss(joint_run,
                                                          tmp_path):
  """The joint smoke run on a 2-device mesh has the 1-device run's losses,
  whether the 2 devices are virtual CPUs of one process or 2 processes of
  one device each (gloo over loopback, each process feeding its half of
  the batch: a 2-host job in miniature)."""
  port = processes.free_port()
  pipe = dict(cwd=processes.REPO, stdout=subprocess.PIPE,
              stderr=subprocess.PIPE, text=True)
  # All three at once: the 2-device process compiles while the pair does.
  procs = [subprocess.Popen([sys.executable, "-c", _TRAIN_PROCESS,
                             str(tmp_path / "one")],
                            env=processes.env(2), **pipe)]
  procs += [subprocess.Popen(
      [sys.executable, "-c", _TRAIN_PROCESS, str(tmp_path / "two"),
       f"127.0.0.1:{port}", "2", str(i)], env=processes.env(1, port), **pipe)
      for i in range(2)]
  two_devices, pair0, pair1 = [json.loads(o.strip().splitlines()[-1])
                               for o in processes.wait(procs, 900)]
  one = _train_losses(joint_run[0])
  assert len(one) == len(two_devices) == 3
  assert two_devices == pytest.approx(one, rel=1e-4)
  # The same mesh shape and global batch: the same numbers exactly.
  assert pair0 == two_devices
  # Metrics come from process 0 only: one writer, no doubled rows.
  assert pair1 is None
  assert _train_losses(tmp_path / "two") == pair0


def test_bfloat16_and_ema_options_train(smoke_data, joint_run, tmp_path):
  """Two options in one run (one compile). train.compute_dtype=bfloat16
  (evdg.training.precision): the step trains, its first loss is the float32
  run's to bfloat16 rounding, and what it saves (parameters, optimizer state,
  batch statistics, the average) stays float32. optim.ema_decay: the saved
  average follows ema <- d ema + (1 - d) params with the warm-up
  d = min(decay, (1 + t) / (10 + t)), and restored models get it."""
  decay = 0.9
  c = _config(joint, "smoke", smoke_data, **{
      "train.compute_dtype": "bfloat16", "train.eval_every": 0,
      "train.checkpoint_every": 1, "train.keep_checkpoints": 3,
      "eval.at_end": False, "optim.ema_decay": decay})
  wd = tmp_path / "options"
  train.train_and_evaluate(c, str(wd), smoke_data)
  low, ref = _train_losses(wd), _train_losses(joint_run[0])
  assert len(low) == len(ref) == 3 and all(np.isfinite(low))
  # Step 1 starts from the same parameters: the difference is rounding
  # only (later steps follow their own parameters).
  assert low[0] == pytest.approx(ref[0], rel=0.05)
  assert low[0] != ref[0]

  ck = checkpoint.Checkpointer(wd, keep=3)
  try:
    model = detector.from_config(c.model)
    tx, _ = train.optim.make_optimizer(c.optim, c.train.steps)
    abstract = jax.eval_shape(lambda: train.train_state_lib.create_train_state(
        c, model, tx, jax.random.key_data(jax.random.key(0)),
        in_memory_data.HEIGHT, in_memory_data.WIDTH))
    states = {k: ck.restore(k, abstract)[0] for k in (1, 2, 3)}
  finally:
    ck.close()
  for st in states.values():
    assert {a.dtype for a in jax.tree.leaves(
        (st.params, st.opt_state, st.batch_stats, st.ema))
            if jnp.issubdtype(a.dtype, jnp.floating)} == {np.dtype("float32")}
  for k in (2, 3):
    d = min(decay, k / (9.0 + k))  # t = k - 1 steps taken before step k
    want = jax.tree.map(lambda e, p, d=d: d * e + (1 - d) * p,
                        states[k - 1].ema, states[k].params)
    chex.assert_trees_all_close(states[k].ema, want, rtol=1e-5, atol=1e-7)
  assert not np.allclose(jax.tree.leaves(states[3].ema)[0],
                         jax.tree.leaves(states[3].params)[0])
  _, _, variables, step, _ = checkpoint.load_trained(wd, "last")
  assert step == 3
  chex.assert_trees_all_equal(variables["params"], states[3].ema)
