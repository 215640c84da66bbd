"""A recording cut into consecutive fixed-length event windows, streamed.

`event_windows` walks an event file of any format
(`evdg.events.event_file.EventFile`: DAT, RAW EVT 2.0 / 3.0, HDF5, AEDAT4;
`evdg.events.io.open_events` opens one) once, front to back, and yields
the events of every window [t0 + k w, t0 + (k + 1) w) in turn, empty
windows included. It takes the file's checked blocks of about
`chunk_events` events (`EventFile.chunks`: plain reads, the decoder state
of a RAW file carried from block to block), so what it holds at any time
is one block plus one window, however long the recording: memory stays
flat. The order of timestamps is checked across the whole pass, block
boundaries included. `dat_windows` is the same function under its
earlier name.

Window grid: by default the windows lie on multiples of `w` from t = 0 us
(the clock of the recording, as Prophesee's label times use it), starting
with the window that holds the first event and ending with the one that
holds the last; `t_start_us` / `t_end_us` choose another span.
"""

from __future__ import annotations

import math
from typing import Iterator, Optional

import numpy as np

from evdg.events import event_file as ef
from evdg.events.types import empty_events

# Events per read: 8 MiB of raw DAT records, ~15 MiB decoded.
DEFAULT_CHUNK_EVENTS = ef.DEFAULT_CHUNK_EVENTS


def window_span(events_file: ef.EventFile, window_us: int,
                t_start_us: Optional[int] = None,
                t_end_us: Optional[int] = None) -> tuple[int, int]:
  """(first window start in us, number of windows) of a recording.

  Args:
    events_file: the opened recording (`EventFile.time_range`; a RAW file
      is decoded once for it).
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
  span = None
  if t_start_us is None or t_end_us is None:
    span = events_file.time_range()
  if t_start_us is None:
    if span is None:
      return 0, 0
    t_start_us = span[0] // window_us * window_us
  if t_end_us is None:
    t_end_us = span[1] + 1 if span is not None else t_start_us
  n = max(0, math.ceil((int(t_end_us) - int(t_start_us)) / window_us))
  return int(t_start_us), n


def event_windows(events_file: ef.EventFile, window_us: int, *,
                  t_start_us: Optional[int] = None,
                  t_end_us: Optional[int] = None,
                  chunk_events: int = DEFAULT_CHUNK_EVENTS
                  ) -> Iterator[tuple[int, int, np.ndarray]]:
  """Yields (t_start_us, t_end_us, events) for consecutive windows.

  Args:
    events_file: the opened recording (its coordinate check applies to
      every block).
    window_us: window length, microseconds.
    t_start_us, t_end_us: the span (see `window_span`).
    chunk_events: events per file read (>= 1); any value gives the same
      windows.

  Yields:
    (t0, t1, events): int us bounds of the half-open window and its
    EVENT_DTYPE [N] events (t int64 us, absolute), N = 0 for an empty
    window.

  Raises:
    DataFileError: decreasing timestamps or coordinates outside the
      sensor, at the block where they occur (with the byte offset or event
      index).
  """
  if chunk_events < 1:
    raise ValueError(f"chunk_events must be >= 1, got {chunk_events}")
  t0, n = window_span(events_file, window_us, t_start_us, t_end_us)
  blocks = (events_file.chunks(int(chunk_events), t_start_us=t0) if n
            else iter(()))
  # The current block, its times as one contiguous column (a search on
  # the structured array's strided field would copy it every window), and
  # the first of its events not yet handed out.
  block, block_t, pos = empty_events(), np.zeros(0, np.int64), 0
  done = False
  for k in range(n):
    a, b = t0 + k * int(window_us), t0 + (k + 1) * int(window_us)
    parts = []
    while True:
      cut = pos + int(np.searchsorted(block_t[pos:], b, "left"))
      parts.append(block[pos:cut])
      pos = cut
      if pos < block.size or done:
        break  # the window ends inside this block, or the file did
      nxt = next(blocks, None)
      if nxt is None:
        done = True
      else:
        block, block_t, pos = nxt, np.ascontiguousarray(nxt["t"]), 0
    yield a, b, parts[0] if len(parts) == 1 else np.concatenate(parts)


dat_windows = event_windows
