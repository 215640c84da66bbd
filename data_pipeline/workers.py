"""Helpers for the spawned worker pools of the dataset build.

The build (`data_pipeline.generate`) and the resimulated source render and
simulate in `concurrent.futures.ProcessPoolExecutor` workers started with
`spawn` (JAX must not be forked).
"""

from __future__ import annotations

import os
import threading
import time


def exit_with_parent(parent_pid: int, poll_s: float = 1.0) -> None:
  """Pool initializer: ends this worker within `poll_s` seconds of its
  parent's death.

  A build killed by SIGTERM or SIGKILL (a stopped training run that was
  building its data) would otherwise leave its workers rendering and
  simulating work units nobody collects, taking the cores from whatever
  runs next. A daemon thread polls the parent's pid: once the worker is
  re-parented, it exits at once (the unit's raw shard is incomplete and is
  redone by the next build, as after any interruption)."""
  def watch():
    while os.getppid() == parent_pid:
      time.sleep(poll_s)
    os._exit(1)  # pylint: disable=protected-access
  threading.Thread(target=watch, daemon=True,
                   name="exit-with-parent").start()
