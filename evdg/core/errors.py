"""The errors a user meets, as opposed to bugs.

Each of these carries a one-line message that says what is wrong, where
(the file, the checkpoint, the config key) and what to do about it. The
entry points (`python -m evdg.main`, `python -m evdg.evaluate`) print such a
message alone, without a traceback: the traceback of a damaged file says
nothing the message does not. Any other exception is a bug and keeps its
traceback.

The classes also derive from ValueError, the type these faults raised
before they had their own classes, so existing `except ValueError` sites
(and tests) keep working.
"""

from __future__ import annotations


class EvdgError(Exception):
  """Base of the errors whose message is the whole story."""


class ConfigError(EvdgError, ValueError):
  """A config value, key or file that cannot be used; raised before
  anything is written."""


class DataFileError(EvdgError, ValueError):
  """An input file (recording, box file, dataset shard, ...) that is
  damaged or not what it claims to be; the message names the file and the
  way to repair or rebuild it."""


class CheckpointError(EvdgError, ValueError):
  """No usable checkpoint where one is needed (none readable, or the one
  asked for is missing or damaged)."""


class StorageError(EvdgError, OSError):
  """A write that the disk refused (full, quota, I/O error); the message
  names the directory and the space left. What was written before stays
  usable."""


class WorkdirBusyError(EvdgError, RuntimeError):
  """A directory that a live process owns (a training run, a study, a
  dataset build); the message names the owner's process id."""


class PeerLostError(EvdgError, RuntimeError):
  """A process of a multi-process run stopped; the message names it and
  the last checkpoint every process committed."""


def brief(e: BaseException, limit: int = 160) -> str:
  """`TypeName: first line of the message`, cut to about `limit` chars.

  Used to quote a library's error (orbax, tensorstore, riegeli, h5py) inside
  a one-line message: their messages can run to several kilobytes.
  """
  text = str(e).strip().splitlines()
  # A first line ending in ":" introduces details on the next lines.
  line = text[0].strip().rstrip(":") if text else ""
  if len(line) > limit:
    line = line[:limit - 3].rstrip() + "..."
  return f"{type(e).__name__}: {line}" if line else type(e).__name__
