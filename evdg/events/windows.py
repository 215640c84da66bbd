"""A recording cut into consecutive fixed-length event windows, streamed.

`dat_windows` walks a Prophesee DAT file (`evdg.events.io.DatFile`) once,
front to back, and yields the events of every window [t0 + k w,
t0 + (k + 1) w) in turn, empty windows included. It reads the records in
blocks of `chunk_events` with plain file reads, so what it holds at any
time is one block plus one window, however long the recording: memory
stays flat (a memory-mapped pass would leave every page it touched mapped
into the process). The order of timestamps is checked across the whole
pass, block boundaries included (`DatFile.decode` checks each block with
its left neighbour).

Window grid: by default the windows lie on multiples of `w` from t = 0 us
(the clock of the recording, as Prophesee's label times use it), starting
with the window that holds the first event and ending with the one that
holds the last; `t_start_us` / `t_end_us` choose another span.
"""

from __future__ import annotations

import math
from typing import Iterator, Optional

import numpy as np

from evdg.events import io as evio
from evdg.events.types import empty_events

# Records per read: 8 MiB of raw records, ~15 MiB decoded.
DEFAULT_CHUNK_EVENTS = 1 << 20


def window_span(dat: evio.DatFile, window_us: int,
                t_start_us: Optional[int] = None,
                t_end_us: Optional[int] = None) -> tuple[int, int]:
  """(first window start in us, number of windows) of a recording.

  Args:
    dat: the opened recording.
    window_us: window length, microseconds (> 0).
    t_start_us: first window start (default: the multiple of window_us at
      or below the first event's time).
    t_end_us: end of the span, exclusive (default: just after the last
      event); the last window may extend past it.

  Returns:
    (t0, n): windows [t0 + k window_us, t0 + (k + 1) window_us), k < n;
    n = 0 for an empty recording without an explicit span.
  """
  window_us = int(window_us)
  if window_us <= 0:
    raise ValueError(f"window_us must be > 0, got {window_us}")
  n_ev = dat.num_events
  if t_start_us is None:
    if not n_ev:
      return 0, 0
    t_start_us = int(dat.times(0, 1)[0]) // window_us * window_us
  if t_end_us is None:
    t_end_us = int(dat.times(n_ev - 1, n_ev)[0]) + 1 if n_ev else t_start_us
  n = max(0, math.ceil((int(t_end_us) - int(t_start_us)) / window_us))
  return int(t_start_us), n


def dat_windows(dat: evio.DatFile, window_us: int, *,
                t_start_us: Optional[int] = None,
                t_end_us: Optional[int] = None,
                chunk_events: int = DEFAULT_CHUNK_EVENTS
                ) -> Iterator[tuple[int, int, np.ndarray]]:
  """Yields (t_start_us, t_end_us, events) for consecutive windows.

  Args:
    dat: the opened recording (its coordinate check applies to every
      block).
    window_us: window length, microseconds.
    t_start_us, t_end_us: the span (see `window_span`).
    chunk_events: records per file read (>= 1); any value gives the same
      windows.

  Yields:
    (t0, t1, events): int us bounds of the half-open window and its
    EVENT_DTYPE [N] events (t int64 us, absolute), N = 0 for an empty
    window.

  Raises:
    DataFileError: decreasing timestamps or coordinates outside the
      sensor, at the block where they occur (with the byte offset).
  """
  if chunk_events < 1:
    raise ValueError(f"chunk_events must be >= 1, got {chunk_events}")
  t0, n = window_span(dat, window_us, t_start_us, t_end_us)
  i, n_ev = (dat.search(t0) if n else 0), dat.num_events
  pending = empty_events()  # decoded events at or after the current window
  for k in range(n):
    a, b = t0 + k * int(window_us), t0 + (k + 1) * int(window_us)
    parts = []
    while True:
      cut = int(np.searchsorted(pending["t"], b, "left"))
      parts.append(pending[:cut])
      pending = pending[cut:]
      if pending.size or i >= n_ev:
        break  # the window ends inside this block, or the file did
      j = min(i + int(chunk_events), n_ev)
      pending = dat.decode(i, j, mapped=False)
      i = j
    yield a, b, parts[0] if len(parts) == 1 else np.concatenate(parts)
