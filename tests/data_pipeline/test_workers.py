"""The build's pool workers die with their parent."""

import os
import subprocess
import sys
import textwrap
import time

import pytest

# A parent that starts a spawned pool with the initializer, reports the pid
# of a worker that is busy for a minute, then kills itself with SIGKILL
# (no cleanup of any kind runs).
_PARENT = textwrap.dedent("""
    import concurrent.futures as cf, multiprocessing, os, signal, sys, time
    from data_pipeline import workers
    if __name__ == "__main__":
      with cf.ProcessPoolExecutor(
          1, mp_context=multiprocessing.get_context("spawn"),
          initializer=workers.exit_with_parent,
          initargs=(os.getpid(), 0.05)) as ex:
        print(ex.submit(os.getpid).result(), flush=True)
        ex.submit(time.sleep, 60)
        time.sleep(0.3)
        os.kill(os.getpid(), signal.SIGKILL)
""")


def _alive(pid: int) -> bool:
  """True while `pid` runs (a zombie waiting to be reaped counts as dead)."""
  try:
    with open(f"/proc/{pid}/stat") as f:
      return f.read().rsplit(")", 1)[1].split()[0] != "Z"
  except OSError:
    return False


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="/proc")
def test_worker_exits_when_its_parent_is_killed(tmp_path):
  repo = os.path.dirname(os.path.dirname(os.path.dirname(
      os.path.abspath(__file__))))
  env = dict(os.environ, PYTHONPATH=repo)
  # Output to a file, not a pipe: a surviving worker would hold a pipe open.
  log = tmp_path / "parent.log"
  with open(log, "w") as f:
    rc = subprocess.run([sys.executable, "-c", _PARENT], env=env, stdout=f,
                        stderr=subprocess.STDOUT, timeout=60).returncode
  assert rc == -9, log.read_text()
  worker = int(log.read_text().split()[0])
  deadline = time.monotonic() + 10
  while _alive(worker) and time.monotonic() < deadline:
    time.sleep(0.05)
  assert not _alive(worker), f"worker {worker} outlived its parent"
