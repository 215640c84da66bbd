"""Faults of long, parallel and shared runs: a dead peer, a full disk, two
writers on one directory, a study rerun with another step count.

Each test produces the fault for real where it can (a process killed with
SIGKILL, a second process holding a lock, a tmpfs that fills up) and checks
the one-line answer and that nothing already written is lost.
"""

import json
import os
import pathlib
import signal
import subprocess
import sys
import time

import pytest

from evdg.core import errors
from evdg.core import workdir_lock
from tests import processes

REPO = pathlib.Path(__file__).resolve().parents[1]

# A smoke training on in-memory data in a process of its own, one process
# of a 2-process job: argv = WORKDIR ADDRESS PROCESS_ID STEP_DELAY_S. Each
# step waits STEP_DELAY_S first, so that a test can kill a process mid-run.
_PEER = r"""
import os, sys
sys.path.insert(0, os.getcwd())
import jax
jax.config.update("jax_platforms", "cpu")
jax.config.update("jax_disable_most_optimizations", True)
from configs import joint
from evdg.training import loop as train
from evdg.training import sharding
from tests import in_memory_data
from tests.test_train import SMOKE_CONFIGS
assert sharding.initialize_distributed("", sys.argv[2], 2, int(sys.argv[3]))
from tests import slow_steps
slow_steps.install(float(sys.argv[4]))
data = in_memory_data.dataset(SMOKE_CONFIGS)
c = joint.get_config("smoke")
c.data.build_if_missing = False
c.progress = False
c.num_devices = 2
c.train.steps = 12
c.train.checkpoint_every = 2
c.train.eval_every = 0
c.train.peer_timeout_s = 6.0
c.eval.at_end = False
res = train.train_and_evaluate(c, sys.argv[1], data)
print("final", res["final_step"])
"""


def _start_pair(workdir, port, delay, cache):
  env = [dict(processes.env(1, port), JAX_COMPILATION_CACHE_DIR=str(cache))
         for _ in range(2)]
  return [subprocess.Popen(
      [sys.executable, "-c", _PEER, str(workdir), f"127.0.0.1:{port}",
       str(i), str(delay)], cwd=REPO, env=env[i], stdout=subprocess.PIPE,
      stderr=subprocess.PIPE, text=True) for i in range(2)]


def _committed(workdir) -> list[int]:
  d = pathlib.Path(workdir) / "checkpoints"
  return sorted(int(p.name) for p in d.iterdir() if p.name.isdigit()) if (
      d.is_dir()) else []


# ~3.5 min on 2 cores (two pairs of processes start and compile): slow.
@pytest.mark.slow
def test_a_dead_peer_stops_the_others_in_one_line_and_all_resume(tmp_path):
  """Process 1 of 2 killed with SIGKILL mid-run: process 0 ends within the
  peer timeout (6 s here, 30 s by default) with one line naming process 1
  and the last committed step, instead of a transport abort ~80 s later;
  both restarted resume from that step and finish."""
  wd, cache = tmp_path / "run", tmp_path / "cache"
  procs = _start_pair(wd, processes.free_port(), 0.5, cache)
  try:
    deadline = time.monotonic() + 300
    while not _committed(wd):
      assert time.monotonic() < deadline, procs[0].stderr.read()[-3000:]
      assert all(p.poll() is None for p in procs)
      time.sleep(0.2)
    procs[1].send_signal(signal.SIGKILL)
    t_kill = time.monotonic()
    _, err = procs[0].communicate(timeout=120)
    waited = time.monotonic() - t_kill
  finally:
    for p in procs:
      if p.poll() is None:
        p.kill()
  assert procs[0].returncode == 1, err[-3000:]
  last = err.strip().splitlines()[-1]
  assert last.startswith("error: process 1 of 2 stopped (no heartbeat "), last
  assert "Restart all 2 processes with the same command" in last, last
  step = int(last.split("committed is step ")[1].split()[0])
  assert step in _committed(wd) and step >= 2, (last, _committed(wd))
  assert waited < 60, waited
  # Restarted, both resume from the committed step and finish.
  outs = processes.wait(_start_pair(wd, processes.free_port(), 0.0, cache),
                        600)
  assert all(o.strip().splitlines()[-1] == "final 12" for o in outs), outs
  rows = [json.loads(line) for line in (wd / "metrics.jsonl").read_text()
          .splitlines()]
  assert [r["step"] for r in rows if "train/loss" in r][-1] == 12


# ---------------------------------------------------------------------------
# A full disk: a real tmpfs that one checkpoint fits and two do not, and an
# injected ENOSPC for the metrics file.


def _toy_state(step: int):
  import jax.numpy as jnp  # pylint: disable=g-import-not-at-top
  import optax  # pylint: disable=g-import-not-at-top
  from evdg.training import state as train_state  # pylint: disable=g-import-not-at-top
  params = {"w": jnp.arange(65536, dtype=jnp.float32) * (step + 1)}
  return train_state.TrainState(
      step=jnp.int32(step), params=params, batch_stats={},
      opt_state=optax.adam(1e-3).init(params),
      rng=jnp.array([0, step], jnp.uint32), rnn={"h": jnp.ones((2, 5))})


def _du(root: pathlib.Path) -> int:
  """Bytes a tree takes on tmpfs (whole 4 KiB pages per file)."""
  return sum(-(-p.stat().st_size // 4096) * 4096
             for p in root.rglob("*") if p.is_file())


@pytest.fixture
def small_disk(tmp_path):
  """A tmpfs that holds one toy checkpoint and not two (skips where this
  process may not mount one)."""
  from evdg.training import checkpoint as ckpt_lib  # pylint: disable=g-import-not-at-top
  probe = tmp_path / "probe"
  ck = ckpt_lib.Checkpointer(probe, keep=3)
  ck.save(1, _toy_state(1), {"sampler": {}})
  ck.close()
  size = _du(probe / "checkpoints")
  mnt = tmp_path / "disk"
  mnt.mkdir()
  p = subprocess.run(["mount", "-t", "tmpfs", "-o",
                      f"size={int(size * 1.5) // 4096 * 4096}", "tmpfs",
                      str(mnt)], capture_output=True, text=True)
  if p.returncode:
    pytest.skip(f"cannot mount a tmpfs here: {p.stderr.strip()}")
  try:
    yield mnt
  finally:
    subprocess.run(["umount", "-l", str(mnt)], check=False)


def test_a_full_disk_stops_checkpointing_in_one_line(small_disk):
  """The second checkpoint does not fit: one StorageError line naming the
  directory and the space left; its partial files are gone, the first
  checkpoint restores."""
  from evdg.training import checkpoint as ckpt_lib  # pylint: disable=g-import-not-at-top
  ck = ckpt_lib.Checkpointer(small_disk, keep=3)
  try:
    ck.save(1, _toy_state(1), {"sampler": {"at": 1}})
    with pytest.raises(errors.StorageError) as e:
      ck.save(2, _toy_state(2), {"sampler": {"at": 2}})
    msg = str(e.value)
    assert "\n" not in msg, msg
    assert msg.startswith(f"saving checkpoint step 2 in {small_disk}"), msg
    assert "No space left on device (" in msg and " free on that disk)" in msg
    assert "step 1 stays restorable" in msg, msg
    left = sorted(p.name for p in (small_disk / "checkpoints").iterdir())
    assert left == ["1"], left
    state, meta = ck.restore(1, _toy_state(0))
    assert int(state.step) == 1 and meta["sampler"] == {"at": 1}
  finally:
    ck.close()


def test_an_injected_enospc_while_checkpointing_is_one_line(tmp_path,
                                                           monkeypatch):
  """Where no tmpfs can be mounted: orbax's save raising ENOSPC (as it does
  from TensorStore) gives the same line, and the earlier step restores."""
  import errno  # pylint: disable=g-import-not-at-top
  from evdg.training import checkpoint as ckpt_lib  # pylint: disable=g-import-not-at-top
  ck = ckpt_lib.Checkpointer(tmp_path, keep=3)
  try:
    ck.save(1, _toy_state(1), {"sampler": {"at": 1}})

    def full(*a, **k):
      (tmp_path / "checkpoints" / "2.orbax-checkpoint-tmp-1").mkdir()
      raise ValueError("Error writing local file: [OS error 28: "
                       f"{os.strerror(errno.ENOSPC)}]")

    monkeypatch.setattr(ck.manager, "save", full)
    with pytest.raises(errors.StorageError, match=(
        r"^saving checkpoint step 2 in .*: No space left on device \(.* "
        r"free on that disk\); step 1 stays restorable")):
      ck.save(2, _toy_state(2), {"sampler": {"at": 2}})
    monkeypatch.undo()
    assert sorted(p.name for p in (tmp_path / "checkpoints").iterdir()) == [
        "1"]
    assert int(ck.restore(1, _toy_state(0))[0].step) == 1
  finally:
    ck.close()


def test_a_metrics_write_that_fails_keeps_the_file_parseable(tmp_path,
                                                             monkeypatch):
  """ENOSPC in the middle of a row: one StorageError line, and the file is
  cut back to its whole rows."""
  import errno  # pylint: disable=g-import-not-at-top
  from evdg.training import metrics_log  # pylint: disable=g-import-not-at-top
  w = metrics_log.MetricsWriter(tmp_path)
  w.write(1, {"train/loss": 1.0})

  class Full:
    def __init__(self, f):
      self.f = f

    def __enter__(self):
      return self

    def __exit__(self, *a):
      self.f.close()

    def write(self, b):
      self.f.write(b[:7])  # half a row reaches the disk
      raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    def flush(self):
      pass

  real_open = pathlib.Path.open
  monkeypatch.setattr(pathlib.Path, "open", lambda self, mode="r", *a, **k:
                      Full(real_open(self, mode, *a, **k)) if mode == "ab"
                      else real_open(self, mode, *a, **k))
  with pytest.raises(errors.StorageError) as e:
    w.write(2, {"train/loss": 2.0})
  monkeypatch.undo()
  assert "\n" not in str(e.value)
  assert str(e.value).startswith(
      f"writing step 2's metrics to metrics.jsonl in {tmp_path} failed: "
      "No space left on device ("), str(e.value)
  assert metrics_log.read_metrics(tmp_path / "metrics.jsonl") == [
      {"step": 1, "train/loss": 1.0}]
  assert (tmp_path / "metrics.jsonl").read_text().endswith("}\n")


# ---------------------------------------------------------------------------
# One writer per directory.

_HOLD = r"""
import sys, time
sys.path.insert(0, ".")
from evdg.core import workdir_lock
workdir_lock.acquire(sys.argv[1], "training")
print("held", flush=True)
time.sleep(600)
"""


def _holder(directory):
  p = subprocess.Popen([sys.executable, "-c", _HOLD, str(directory)],
                       cwd=REPO, stdout=subprocess.PIPE, text=True)
  assert p.stdout.readline().strip() == "held"
  return p


def test_a_live_owner_is_refused_and_a_dead_ones_lock_taken_over(tmp_path):
  holder = _holder(tmp_path)
  try:
    with pytest.raises(errors.WorkdirBusyError) as e:
      workdir_lock.acquire(tmp_path, "training")
    msg = str(e.value)
    assert "\n" not in msg
    assert f"{tmp_path} is in use by process {holder.pid} on " in msg, msg
    assert "(training since " in msg and f"kill {holder.pid}" in msg, msg
  finally:
    holder.kill()  # SIGKILL: no cleanup runs; the kernel drops the lock
    holder.wait()
  with workdir_lock.hold(tmp_path, "training"):
    with workdir_lock.hold(tmp_path, "evaluation"):  # re-entrant
      pass
    rec = json.loads((tmp_path / workdir_lock.LOCK_NAME).read_text())
    assert rec["pid"] == os.getpid() and rec["what"] == "training"


def test_a_second_training_on_a_busy_workdir_is_refused(tmp_path):
  """`python -m evdg.main` on a workdir another process trains in: one
  line naming that process, before any data is built."""
  holder = _holder(tmp_path / "wd")
  try:
    p = subprocess.run(
        [sys.executable, "-m", "evdg.main", "--config=configs/joint.py:smoke",
         f"--workdir={tmp_path / 'wd'}",
         f"--config.data.data_dir={tmp_path / 'data'}"],
        cwd=REPO, env=processes.env(1), capture_output=True, text=True,
        timeout=300)
  finally:
    holder.kill()
    holder.wait()
  assert p.returncode == 1, p.stderr[-2000:]
  err = p.stderr.strip().splitlines()
  assert len(err) == 1 and err[0].startswith(
      f"error: {tmp_path / 'wd'} is in use by process {holder.pid}"), err
  assert not (tmp_path / "data").exists()


def test_a_dataset_build_into_a_busy_data_dir_is_refused(tmp_path):
  from data_pipeline import generate  # pylint: disable=g-import-not-at-top
  holder = _holder(tmp_path)
  try:
    with pytest.raises(errors.WorkdirBusyError, match=(
        f"in use by process {holder.pid} ")):
      generate.run("smoke", "base", str(tmp_path), progress=False)
  finally:
    holder.kill()
    holder.wait()


# ---------------------------------------------------------------------------
# The study.


def _study(base, *args, wait=True):
  cmd = [sys.executable, "-m", "experiments.paper_study", "--preset=smoke",
         f"--base={base}", "--models=rvt_static", "--nofigures", *args]
  if not wait:
    return subprocess.Popen(cmd, cwd=REPO, env=processes.env(1),
                            stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
  return subprocess.run(cmd, cwd=REPO, env=processes.env(1),
                        capture_output=True, text=True, timeout=300)


def test_a_study_rerun_with_another_step_count_is_refused(tmp_path):
  run = tmp_path / "rvt_static"
  run.mkdir()
  (run / "config.json").write_text(json.dumps({"train": {"steps": 3}}))
  p = _study(tmp_path, "--steps=5")
  assert p.returncode == 1, p.stderr[-2000:]
  assert p.stderr.strip().splitlines()[-1] == (
      f"error: run rvt_static in {run} was trained for 3 steps "
      "(config.json), this study asks for 5: rerun with --steps=3, or move "
      f"{run} away to train it for 5")


def test_a_failed_run_ends_the_study_in_one_line(tmp_path):
  p = _study(tmp_path, "--override=optim.lr=-1")
  assert p.returncode == 1
  lines = p.stderr.strip().splitlines()
  assert lines[-1] == (
      "error: run rvt_static failed (exit status 1; its own message is "
      "above); the finished runs are kept: fix it and rerun the same "
      "command to resume"), lines[-3:]
  assert "Traceback" not in p.stderr, p.stderr[-2000:]


def test_the_trainer_dies_with_a_killed_study(tmp_path):
  """kill -9 of the study: its trainer (the process that holds the run's
  workdir lock) goes too, and a rerun is not refused by a stale lock."""
  study = _study(tmp_path, wait=False)
  lock = tmp_path / "rvt_static" / workdir_lock.LOCK_NAME
  try:
    deadline = time.monotonic() + 120
    while not (lock.exists() and lock.read_text()):
      assert time.monotonic() < deadline and study.poll() is None
      time.sleep(0.1)
    trainer = json.loads(lock.read_text())["pid"]
    assert trainer != study.pid
    study.kill()
    study.wait()
    deadline = time.monotonic() + 20
    while True:
      try:
        os.kill(trainer, 0)
      except ProcessLookupError:
        break
      assert time.monotonic() < deadline, "the trainer outlived its study"
      time.sleep(0.1)
  finally:
    if study.poll() is None:
      study.kill()
  workdir_lock.acquire(tmp_path / "rvt_static", "check")
  workdir_lock.release(tmp_path / "rvt_static")
