"""Writes that fail because of the disk, told apart from bugs.

A full disk, an exceeded quota or an I/O error surfaces from orbax,
TensorStore or a plain `open` as one of a dozen exception types. `disk_fault`
recognises them (by errno, or by the OS's message inside a library's), and
`storage_error` turns one into a one-line `StorageError` naming the
directory and the space left on its disk.
"""

from __future__ import annotations

import errno
import os
import shutil

from evdg.core import errors

# errno values and their messages as libraries quote them.
_DISK_ERRNOS = (errno.ENOSPC, errno.EDQUOT, errno.EIO, errno.EROFS)
_DISK_MESSAGES = tuple(os.strerror(e) for e in _DISK_ERRNOS)


def disk_fault(e: BaseException) -> str | None:
  """The OS's reason when `e` (or an exception it was raised from) is a
  disk fault (ENOSPC, EDQUOT, EIO, EROFS), else None."""
  seen = set()
  while e is not None and id(e) not in seen:
    seen.add(id(e))
    if isinstance(e, OSError) and e.errno in _DISK_ERRNOS:
      return os.strerror(e.errno)
    text = str(e)
    for message in _DISK_MESSAGES:
      if message in text:
        return message
    e = e.__cause__ or e.__context__
  return None


def free_space(path: str | os.PathLike) -> str:
  """The free space on the disk of `path` (or its nearest existing parent)
  as text, e.g. '12.3 MB'; 'unknown' when it cannot be read."""
  p = os.path.abspath(os.fspath(path))
  while not os.path.exists(p) and os.path.dirname(p) != p:
    p = os.path.dirname(p)
  try:
    free = shutil.disk_usage(p).free
  except OSError:
    return "unknown"
  for unit in ("B", "kB", "MB", "GB", "TB"):
    if free < 1000 or unit == "TB":
      return f"{free:.0f} {unit}" if unit == "B" else f"{free:.1f} {unit}"
    free /= 1000
  return "unknown"


def storage_error(what: str, directory: str | os.PathLike, reason: str,
                  fix: str) -> errors.StorageError:
  """A one-line StorageError: `what` failed in `directory` for `reason`
  (the OS's words), the space left there, and `fix`."""
  return errors.StorageError(
      f"{what} in {os.fspath(directory)} failed: {reason} "
      f"({free_space(directory)} free on that disk); {fix}")
