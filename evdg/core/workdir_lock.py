"""One writer per directory: a lock that a training run, an evaluation, a
study or a dataset build holds on the directory it writes.

The lock is `fcntl.flock` on `<directory>/.evdg.lock`: the kernel drops it
when its process ends, however it ends (kill -9 included), so a lock left by
a dead process is taken over without a stale-lock rule. The file also
records who holds it (process id, host, what, since when) for the message
of the process it refuses. Locks are per process and re-entrant: a run that
takes its workdir's lock twice (the command, then the library) holds it
once.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import socket
import time
from typing import Iterator

from evdg.core import errors

LOCK_NAME = ".evdg.lock"

# realpath of a locked directory -> [file descriptor, depth].
_HELD: dict[str, list[int]] = {}


def _owner(path: str) -> str:
  try:
    with open(path, encoding="utf-8") as f:
      o = json.load(f)
    return (f"process {o['pid']} on {o['host']} ({o['what']} since "
            f"{o['since']})")
  except (OSError, ValueError, KeyError):
    return "another process"


def acquire(directory: str | os.PathLike, what: str) -> None:
  """Takes the lock of `directory` (created if missing) for `what` (e.g.
  "training"), or raises WorkdirBusyError naming the live owner."""
  d = os.path.realpath(os.fspath(directory))
  if d in _HELD:
    _HELD[d][1] += 1
    return
  os.makedirs(d, exist_ok=True)
  path = os.path.join(d, LOCK_NAME)
  fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
  try:
    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
  except BlockingIOError:
    os.close(fd)
    owner = _owner(path)
    pid = owner.split()[1] if owner.startswith("process ") else "its owner"
    raise errors.WorkdirBusyError(
        f"{d} is in use by {owner}; wait for it to finish, stop it (kill "
        f"{pid}), or use another directory") from None
  record = json.dumps({"pid": os.getpid(), "host": socket.gethostname(),
                       "what": what,
                       "since": time.strftime("%Y-%m-%d %H:%M:%S")})
  os.ftruncate(fd, 0)
  os.pwrite(fd, record.encode(), 0)
  _HELD[d] = [fd, 1]


def release(directory: str | os.PathLike) -> None:
  """Gives back one `acquire` of `directory` (the lock goes with the last)."""
  d = os.path.realpath(os.fspath(directory))
  held = _HELD.get(d)
  if held is None:
    return
  held[1] -= 1
  if held[1] == 0:
    del _HELD[d]
    fcntl.flock(held[0], fcntl.LOCK_UN)
    os.close(held[0])


@contextlib.contextmanager
def hold(directory: str | os.PathLike, what: str,
         create: bool = True) -> Iterator[None]:
  """`acquire` for the duration of a `with` block. With `create=False` a
  missing directory is not made (nor locked): the caller's own check then
  reports it."""
  if not create and not os.path.isdir(directory):
    yield
    return
  acquire(directory, what)
  try:
    yield
  finally:
    release(directory)
