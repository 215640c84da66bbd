"""The interface every event file format implements, and its shared checks.

An `EventFile` is an opened recording of one format (Prophesee DAT,
Prophesee RAW EVT 2.0 / 3.0, HDF5, AEDAT4): its sensor size, the time of
its first and last event, and its events as EVENT_DTYPE (t int64 us, x/y
uint16, p uint8 0 = OFF / 1 = ON), read front to back in blocks
(`chunks`, bounded memory however long the file) or for one time window
(`read`). Every block is checked before it is handed out: coordinates
inside the sensor and timestamps that never decrease, across block
boundaries too; a violation raises `DataFileError` with one line naming
the file and where (a byte offset, or an event index where the container
has no byte position per event, as compressed HDF5).

`evdg.events.io.open_events` chooses the format; the modules evt, hdf5,
aedat4 and io (DAT) implement it. This module imports none of them.
"""

from __future__ import annotations

import abc
import os
from typing import Callable, Iterator, Optional, Union

import numpy as np

from evdg.core import errors
from evdg.events.types import EVENT_DTYPE, empty_events

DataFileError = errors.DataFileError
PathLike = Union[str, os.PathLike]

# Events per block of a sequential pass: ~15 MiB decoded.
DEFAULT_CHUNK_EVENTS = 1 << 20

# Where an event of a block lies in its file, for error messages: index in
# the block -> "byte offset N" / "event index N".
Locator = Callable[[int], str]


def nonempty_size(path: str, what: str) -> int:
  """The size of the file at `path` in bytes; an empty file raises
  DataFileError, `what` naming what it should have been ("a DAT
  recording")."""
  size = os.path.getsize(path)
  if size == 0:
    raise errors.DataFileError(f"{path}: empty file (0 bytes, nothing at "
                               f"byte offset 0): not {what}")
  return size


class EventFile(abc.ABC):
  """An opened event recording (base class; see the module docstring).

  Attributes:
    path: the file.
    format: the format's name, e.g. "DAT", "EVT 3.0", "HDF5", "AEDAT4".
    width, height: the sensor size used for the coordinate check (pixels):
      the header's, or the one the caller gave when the header has none;
      None when neither (then nothing is checked).
    size_declared: whether the file itself declares its size.
    self_describing: whether the file has a header naming its format
      (False for a headerless DAT or RAW read with an explicit format).
  """

  format = "?"
  # Where the header would declare the size (for the "no size" error).
  size_hint = "none declared"

  def __init__(self, path: PathLike):
    self.path = os.fspath(path)
    self.width: Optional[int] = None
    self.height: Optional[int] = None
    self.size_declared = False
    self.self_describing = True

  # -- what each format implements -----------------------------------------

  @property
  @abc.abstractmethod
  def num_events(self) -> int:
    """Number of events in the file (may cost a pass over a RAW file)."""

  @abc.abstractmethod
  def time_range(self) -> Optional[tuple[int, int]]:
    """(t of the first event, t of the last event) in us, None if empty."""

  @abc.abstractmethod
  def chunks(self, chunk_events: int = DEFAULT_CHUNK_EVENTS,
             t_start_us: Optional[int] = None) -> Iterator[np.ndarray]:
    """Yields the events, front to back, in checked blocks.

    Args:
      chunk_events: about this many events (DAT records, RAW words, HDF5
        rows, AEDAT4 packets' events) per read; any value gives the same
        events.
      t_start_us: skip the events before this time (us).

    Yields:
      EVENT_DTYPE [N] blocks (possibly empty), in file order.
    """

  # -- shared ---------------------------------------------------------------

  def read(self, t_start_us: Optional[int] = None,
           t_end_us: Optional[int] = None,
           chunk_events: int = DEFAULT_CHUNK_EVENTS) -> np.ndarray:
    """The events with t_start_us <= t < t_end_us (None: unbounded).

    Returns:
      EVENT_DTYPE [N] in file order.
    """
    parts = []
    for ev in self.chunks(chunk_events, t_start_us=t_start_us):
      if t_end_us is not None and ev.size and ev["t"][-1] >= t_end_us:
        parts.append(ev[:int(np.searchsorted(ev["t"], t_end_us, "left"))])
        break
      parts.append(ev)
    if not parts:
      return empty_events()
    return parts[0] if len(parts) == 1 else np.concatenate(parts)

  def close(self) -> None:
    """Releases the file (a no-op for formats that keep nothing open)."""

  def __enter__(self):
    return self

  def __exit__(self, *exc):
    self.close()

  def describe(self) -> str:
    """One line: format, size, events (for logs)."""
    size = (f"{self.width}x{self.height}" if self.width and self.height
            else "size not declared")
    return f"{self.path}: {self.format}, {size}"


def apply_size(path: str, fmt: str, declared: tuple[Optional[int],
                                                    Optional[int]],
               width: Optional[int], height: Optional[int],
               require_size: bool, size_source: str
               ) -> tuple[Optional[int], Optional[int], bool]:
  """Combines a header's size with the caller's.

  Args:
    path, fmt: the file and its format (for messages).
    declared: (width, height) from the header, None where absent.
    width, height: the caller's size (must agree with a declared one).
    require_size: raise when neither gives a size.
    size_source: where the header would say it (for the message).

  Returns:
    (width, height, size_declared).
  """
  out = []
  for name, given, dec in (("width", width, declared[0]),
                           ("height", height, declared[1])):
    if given is not None and dec is not None and int(given) != int(dec):
      raise DataFileError(f"{path}: {name}={given} disagrees with the "
                          f"header's {dec}; pass the header's size or none")
    out.append(int(dec) if dec is not None else
               (int(given) if given is not None else None))
  if require_size and (out[0] is None or out[1] is None):
    raise DataFileError(
        f"{path}: {fmt} header without a sensor size ({size_source}); pass "
        "width= and height= (the sensor's, in pixels) so its events can be "
        "checked")
  declared_both = declared[0] is not None and declared[1] is not None
  return out[0], out[1], declared_both


class BlockChecker:
  """Checks consecutive blocks of one pass: coordinates and time order.

  Args:
    path: the file (for messages).
    width, height: the sensor size (None: that axis is not checked).
  """

  def __init__(self, path: str, width: Optional[int],
               height: Optional[int]):
    self.path, self.width, self.height = path, width, height
    self.t_last: Optional[int] = None

  def __call__(self, ev: np.ndarray, locate: Locator,
               hint: str = "") -> np.ndarray:
    """Raises unless `ev` (EVENT_DTYPE) lies inside the sensor and its
    times continue the previous block's without decreasing; returns it.

    Args:
      ev: the block.
      locate: block index -> "byte offset N" / "event index N".
      hint: appended to the time-order message (a repair, if any).
    """
    if not ev.size:
      return ev
    check_coords(ev, self.width, self.height, self.path, locate)
    t = ev["t"]
    bad = None
    if self.t_last is not None and int(t[0]) < self.t_last:
      bad, prev = 0, self.t_last
    elif t.size > 1:
      # Reduction first: the index search runs only on failure.
      if bool((t[1:] < t[:-1]).any()):
        bad = int(np.argmax(t[1:] < t[:-1])) + 1
        prev = int(t[bad - 1])
    if bad is not None:
      raise DataFileError(
          f"{self.path}: timestamps decrease at {locate(bad)} (t="
          f"{int(t[bad])} us after t={prev} us){hint}")
    self.t_last = int(t[-1])
    return ev


def check_coords(ev: np.ndarray, width: Optional[int], height: Optional[int],
                 path: str, locate: Locator) -> None:
  """Raises if events fall outside width x height (None: not checked)."""
  if not ev.size:
    return
  over_x = width is not None and int(ev["x"].max()) >= width
  over_y = height is not None and int(ev["y"].max()) >= height
  if not (over_x or over_y):
    return
  bad = np.zeros(ev.shape, bool)
  if over_x:
    bad |= ev["x"] >= width
  if over_y:
    bad |= ev["y"] >= height
  k = int(np.argmax(bad))
  raise DataFileError(
      f"{path}: event (x={int(ev['x'][k])}, y={int(ev['y'][k])}) at "
      f"{locate(k)} is outside the declared {width}x{height} sensor: the "
      "file is damaged from there on, or the sensor size is wrong")


def events_from_columns(t, x, y, p) -> np.ndarray:
  """Packs decoded columns (already in range) into EVENT_DTYPE [N]."""
  ev = np.empty(len(t), EVENT_DTYPE)
  ev["t"], ev["x"], ev["y"], ev["p"] = t, x, y, p
  return ev


def trim_before(ev: np.ndarray, t_start_us: Optional[int]) -> np.ndarray:
  """The events of a time-ordered block with t >= t_start_us."""
  if t_start_us is None or not ev.size or ev["t"][0] >= t_start_us:
    return ev
  return ev[int(np.searchsorted(ev["t"], t_start_us, "left")):]


def pread_array(path: str, offset: int, count: int, dtype) -> np.ndarray:
  """`count` items of `dtype` at byte `offset`, read with `pread`.

  Plain reads, not a memory map: the pages read are not left mapped into
  the process, so a pass over a long file keeps its memory at one block.

  Raises:
    DataFileError: the file ends before them (truncated since opened).
  """
  out = np.empty(max(int(count), 0), dtype)
  if out.size:
    fd = os.open(path, os.O_RDONLY)
    try:
      view, done = memoryview(out).cast("B"), 0
      while done < view.nbytes:  # pread may return short reads
        got = os.preadv(fd, [view[done:]], offset + done)
        if got <= 0:
          raise DataFileError(f"{path}: file ended at byte offset "
                              f"{offset + done} while reading (truncated "
                              "since it was opened)")
        done += got
    finally:
      os.close(fd)
  return out
