"""A multi-process run's processes watch each other, and stop together.

When one process of a job dies, the others block in the next collective
until a transport timeout ends them with a C++ abort and no word of which
process died. `PeerWatch` runs beside training in every process: it bumps
a heartbeat key in JAX's coordination service (the key-value store
`jax.distributed` already runs) every `interval_s` and reads the others'.
A peer whose heartbeat stops for `timeout_s`, one that reports an error,
or a coordination service that stops answering ends this process at once
with one line: which process was lost, at which step, and the last
checkpoint every process committed, from which a restart of all of them
resumes.
"""

from __future__ import annotations

import os
import pathlib
import sys
import threading
import time
from typing import Callable

import jax

# Heartbeats every INTERVAL_S; a peer is lost after TIMEOUT_S without one
# (compilation and execution release the GIL, so the beat goes on in both).
INTERVAL_S = 2.0
TIMEOUT_S = 30.0
_PREFIX = "evdg/peers"


def committed_step(checkpoint_dir: str | os.PathLike) -> int | None:
  """The newest checkpoint step that was committed (its folder renamed from
  orbax's temporary name), or None."""
  d = pathlib.Path(checkpoint_dir)
  steps = [int(p.name) for p in d.iterdir() if p.name.isdigit()] if (
      d.is_dir()) else []
  return max(steps) if steps else None


def _client():
  from jax._src import distributed  # pylint: disable=g-import-not-at-top
  return distributed.global_state.client


class PeerWatch:
  """Watches the other processes of this job (a no-op with one process).

  Args:
    checkpoint_dir: the run's checkpoints, for the message's last step.
    interval_s, timeout_s: heartbeat period and how long a silent peer may
      be silent (seconds).
    on_lost: called with the one-line message instead of printing it and
      ending the process (tests).
  """

  def __init__(self, checkpoint_dir: str | os.PathLike, *,
               interval_s: float = INTERVAL_S, timeout_s: float = TIMEOUT_S,
               on_lost: Callable[[str], None] | None = None):
    self.checkpoint_dir = pathlib.Path(checkpoint_dir)
    self.interval_s, self.timeout_s = float(interval_s), float(timeout_s)
    self.on_lost = on_lost or _exit_with
    self.n, self.me = jax.process_count(), jax.process_index()
    self.step = 0
    self._stop = threading.Event()
    self._lost_peer = threading.Event()
    self._thread = None

  def start(self) -> "PeerWatch":
    """Starts the heartbeat thread (multi-process runs only)."""
    if self.n > 1 and self._thread is None:
      self._thread = threading.Thread(target=self._run, daemon=True,
                                      name="evdg-peer-watch")
      self._thread.start()
    return self

  def note_step(self, step: int) -> None:
    """The training step this process has reached (for the message)."""
    self.step = int(step)

  def await_verdict(self) -> bool:
    """After an error in this process: waits (at most the peer timeout)
    for the watch to find a lost peer, the likely cause when a collective
    failed. True when one was found (`on_lost` has then run)."""
    if self._thread is None:
      return False
    return self._lost_peer.wait(self.timeout_s * 2 + 2 * self.interval_s)

  def finish(self, error: BaseException | None = None) -> None:
    """Stops watching; tells the peers this process ended on purpose (or
    with `error`, which they then report instead of waiting)."""
    if self._thread is None:
      return
    self._stop.set()
    self._thread.join()
    self._thread = None
    state = "done" if error is None else "failed: " + (
        str(error).splitlines()[0][:300] if str(error) else
        type(error).__name__)
    try:
      _client().key_value_set(f"{_PREFIX}/end/{self.me}", state,
                              allow_overwrite=True)
    except Exception:  # pylint: disable=broad-except
      pass  # the service is gone: the peers notice that themselves

  def _lost(self, who: str, why: str, at_step: int | str) -> None:
    self._lost_peer.set()
    last = committed_step(self.checkpoint_dir)
    kept = (f"the last checkpoint every process committed is step {last} "
            f"in {self.checkpoint_dir}" if last is not None else
            "no checkpoint was committed yet")
    self.on_lost(
        f"{who} of {self.n} {why} (at training step ~{at_step}); process "
        f"{self.me} stops too: {kept}. Restart all {self.n} processes with "
        "the same command to resume")

  def _run(self) -> None:
    client = _client()
    seen: dict[int, tuple[str, float]] = {}
    beat = 0
    while not self._stop.wait(self.interval_s):
      beat += 1
      now = time.monotonic()
      try:
        client.key_value_set(f"{_PREFIX}/beat/{self.me}",
                             f"{beat} {self.step}", allow_overwrite=True)
      except Exception:  # pylint: disable=broad-except
        self._lost("process 0 (the coordinator)", "stopped answering",
                   self.step)
        return
      for p in range(self.n):
        if p == self.me:
          continue
        end = _try_get(client, f"{_PREFIX}/end/{p}")
        if end == "done":
          continue
        if end is not None:
          self._lost(f"process {p}", f"stopped with an error ({end[8:]})",
                     seen.get(p, ("0 0", 0))[0].split()[1])
          return
        value = _try_get(client, f"{_PREFIX}/beat/{p}") or "0 0"
        # A peer that has not beaten yet may still be starting up.
        limit = self.timeout_s * (2 if value == "0 0" else 1)
        if p not in seen or seen[p][0] != value:
          seen[p] = (value, now)
        elif now - seen[p][1] > limit:
          self._lost(f"process {p}",
                     f"stopped (no heartbeat for {limit:.0f} s)",
                     value.split()[1])
          return


def _try_get(client, key: str) -> str | None:
  try:
    return client.key_value_try_get(key)
  except Exception:  # pylint: disable=broad-except
    return None  # NOT_FOUND: not written yet


def _exit_with(message: str) -> None:
  """Ends the process with `error: message` (a collective may be blocking
  the main thread, so nothing else could end it)."""
  print(f"error: {message}", file=sys.stderr, flush=True)
  os._exit(1)  # pylint: disable=protected-access
