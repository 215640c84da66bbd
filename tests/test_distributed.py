"""Multi-process training on one machine: 2 CPU processes over gloo.

The processes find each other through JAX's coordinator on a free loopback
port; each has one CPU device, so the 2-device mesh spans both processes
exactly as a 2-host GPU job would. The reference is one process with two
(virtual) CPU devices: the same mesh shape, the same global batch.
"""

import json
import subprocess
import sys

import numpy as np
import pytest

from data_pipeline import generate
from evdg.training import metrics_log
from evdg.training import sharding
from tests import processes

REPO = processes.REPO
# base and e3 share the 90 deg render: one rendering pass builds both.
MIXTURE = "base,e3"


# ---------------------------------------------------------------------------
# Launch arguments (no processes).


def test_distributed_args_from_flags_and_env():
  assert sharding.distributed_args(environ={}) is None
  assert sharding.distributed_args(
      "", "h:1", 2, 1, environ={}) == {"coordinator_address": "h:1",
                                       "num_processes": 2, "process_id": 1}
  env = {sharding.ENV_COORDINATOR: "h:2", sharding.ENV_NUM_PROCESSES: "4",
         sharding.ENV_PROCESS_ID: "3"}
  assert sharding.distributed_args(environ=env) == {
      "coordinator_address": "h:2", "num_processes": 4, "process_id": 3}
  # Flags win over the environment; process 0 is a given id, not "unset".
  assert sharding.distributed_args("", None, None, 0, environ=env)[
      "process_id"] == 0
  assert sharding.distributed_args("off", environ=env) is None
  # auto passes only what is known: JAX detects the rest (SLURM, ...).
  assert sharding.distributed_args("auto", environ={}) == {}
  assert sharding.distributed_args("auto", num_processes=8,
                                   environ={}) == {"num_processes": 8}
  assert sharding.distributed_args("", "h:1", 1, 0, environ={}) is None


@pytest.mark.parametrize("args, match", [
    (("", "h:1", None, None), "needs --num_processes"),
    (("", None, 2, 0), "need --coordinator_address"),
    (("", "h:1", 2, 2), r"process_id must be in \[0, 2\)"),
    (("", "h:1", 0, 0), "num_processes must be >= 1"),
    (("yes", None, None, None), "--distributed must be one of"),
])
def test_distributed_args_refuses_incomplete_launches(args, match):
  with pytest.raises(ValueError, match=match):
    sharding.distributed_args(*args, environ={})


def test_distributed_args_bad_env_value():
  with pytest.raises(ValueError, match="JAX_NUM_PROCESSES"):
    sharding.distributed_args(environ={sharding.ENV_COORDINATOR: "h:1",
                                       sharding.ENV_NUM_PROCESSES: "two"})


# ---------------------------------------------------------------------------
# Two processes: the helpers and a checkpoint round trip (~10 s).


def test_two_processes_share_batch_values_and_checkpoints(tmp_path):
  port = processes.free_port()
  procs = [subprocess.Popen(
      [sys.executable, str(REPO / "tests" / "multiprocess_worker.py"),
       f"127.0.0.1:{port}", "2", str(i), str(tmp_path)], cwd=REPO,
      env=processes.env(1, port), stdout=subprocess.PIPE,
      stderr=subprocess.PIPE, text=True) for i in range(2)]
  outs = [json.loads(o.strip().splitlines()[-1])
          for o in processes.wait(procs, 300)]
  for i, o in enumerate(outs):
    assert (o["process"], o["count"], o["devices"]) == (i, 2, 2)
    # Process i holds rows [2i, 2i + 2) of the global batch of 4.
    assert o["rows"] == [2 * i, 2 * i + 2]
    # sum_b b * (1 + b) over b = 0..3: the global batch is in row order.
    assert o["total"] == 20.0
    assert o["max"] == 20
    # Bit-exact float64 through the gather (1/3 is not a float32).
    assert o["gathered"] == [[(1 / 3).hex(), "nan"],
                             [(1 / 3 + 1).hex(), "nan"]]
    assert o["host_w"] == o["restored_w"] == [[0, 1, 2], [3, 4, 5]]
    # best.json is process 0's, yet every process resolves it at once.
    assert o["best"] == o["step"] == 1
    assert o["meta"] == {"sampler": {"step": 1}}
    assert o["restored_rows"] == o["placed_rows"] == [
        [[4 * i, 4 * i + 1], [4 * i + 2, 4 * i + 3]]]
  ck = tmp_path / "checkpoints"
  assert json.loads((ck / "best.json").read_text())["step"] == 1
  assert sorted(p.name for p in ck.iterdir()) == ["1", "best.json"]


# ---------------------------------------------------------------------------
# Training: 2 processes x 1 device == 1 process x 2 devices, bit for bit.


@pytest.fixture(scope="module")
def mixture_data(tmp_path_factory):
  d = tmp_path_factory.mktemp("dist_data")
  generate.run("smoke", MIXTURE, str(d), progress=False)
  return str(d)


def _main_cmd(data_dir, workdir):
  return [sys.executable, "-m", "evdg.main",
          "--config=configs/joint.py:smoke", f"--workdir={workdir}",
          "--compilation_cache=", f"--config.data.data_dir={data_dir}",
          "--config.data.build_if_missing=False", "--config.progress=False",
          f"--config.mixture.names={MIXTURE}", "--config.mixture.weights=",
          "--config.eval.configs=base", "--config.eval.at_end=False",
          # 2 steps, validation (split over the processes) and a save at 2.
          "--config.train.steps=2", "--config.train.eval_every=2",
          "--config.train.checkpoint_every=2"]


# The whole command line end to end (evdg.main's launch flags, the dataset
# read per process, validation split over the processes, one checkpoint
# writer): three processes compiling train and validation steps at once,
# ~1.5 min alone on 2 cores, so run with ./run.sh test-slow. The default
# run trains 2 processes against 1 and 2 devices on in-memory data
# (tests/test_train.py::test_two_devices_and_two_processes_give_the_same_loss).
@pytest.mark.slow
def test_two_processes_train_like_one_process(mixture_data, tmp_path):
  port = processes.free_port()
  pipe = dict(cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
              text=True)
  # All three at once: the reference compiles while the pair does.
  procs = [subprocess.Popen(_main_cmd(mixture_data, tmp_path / "one"),
                            env=processes.env(2), **pipe)]
  procs += [subprocess.Popen(
      _main_cmd(mixture_data, tmp_path / "two") + [
          f"--coordinator_address=127.0.0.1:{port}", "--num_processes=2",
          f"--process_id={i}"], env=processes.env(1, port), **pipe)
      for i in range(2)]
  processes.wait(procs)

  def rows(name):
    out = metrics_log.read_metrics(tmp_path / name / "metrics.jsonl")
    return [{k: v for k, v in r.items() if not k.startswith("perf/")}
            for r in out]

  one, two = rows("one"), rows("two")
  assert [r["step"] for r in one] == [1, 2, 2]  # train, train, val/AP
  # The same numbers exactly: same mesh, same batch, same reductions.
  assert two == one
  assert np.isfinite(one[1]["train/total_loss"])
  assert "val/AP" in one[2]
  # One checkpoint directory, written once, with process 0's best.json.
  ck = tmp_path / "two" / "checkpoints"
  assert sorted(p.name for p in ck.iterdir()) == ["2", "best.json"]
