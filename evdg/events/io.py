"""Event file formats of real data: one entry point, DAT, box `.npy`, CARLA.

`read_events(path)` / `open_events(path)` read any event recording evdg
knows, choosing the decoder by the file's first bytes (the extension
only breaks ties): Prophesee DAT (below), Prophesee RAW EVT 2.0 / 3.0
(`evdg.events.evt`), HDF5 in Metavision's or the plain events/{x,y,t,p}
layout (`evdg.events.hdf5`) and AEDAT4 (`evdg.events.aedat4`). Each is an
`evdg.events.event_file.EventFile`: the sensor size from the header, the
first / last event time, checked blocks front to back (`chunks`) and
time-window reads; events are EVENT_DTYPE (t int64 us, x/y uint16, p uint8
0 = OFF, 1 = ON). A file of no known format, truncated, without a size
(unless width / height are given), with coordinates outside the sensor or
decreasing timestamps raises `DataFileError` with one line naming the file
and the byte offset (or event index).

Prophesee DAT (docs/events.md, "Real data formats"): text header lines starting with b"% ",
then (if there was a header) two bytes `ev_type`, `ev_size`, then 8-byte
little-endian records: uint32 t (us) and uint32 w with x = bits 0-13,
y = bits 14-27, p = bit 28 (1 = ON). The reader memory-maps the records
(`np.memmap`), finds a time window by binary search on the t column (touching
O(log N) pages), and decodes only that slice, vectorised.

Nothing is silently wrong: a file without a header (unless the caller gives
the sensor size), a payload that is not a multiple of the record size, an
unknown event type/size, decreasing timestamps or coordinates outside the
sensor raise `DataFileError` (a `ValueError`) naming the file, the byte
offset of the first bad record and the repair. Documented repairs are
opt-in: `truncate=True` drops a trailing partial record and
`repair='clip_time'` replaces t by its running maximum (as RVT's
preprocessing does).

A file that does not start with a `% ` line has no header, so nothing says
it is a recording at all: any 8 bytes decode as an event (a 16-byte text
file gives two, at x = 13620). Such files are refused unless the caller
passes `width` and `height`, which the coordinate check then enforces.

Box files (docs/events.md) come in two spellings (`ts`/`t`,
`confidence`/`class_confidence`); `read_boxes_npy` / `normalize_boxes` map
both to one `BBOX_DTYPE`, refusing what the conversion would silently bend:
non-numeric fields, non-integer or negative times, negative or non-integer
class and track ids, negative sizes and non-finite coordinates.

CARLA DVS records (docs/events.md) are 13-byte packed
(x u16, y u16, t i64 ns, pol bool); `decode_carla_dvs` converts them to
`EVENT_DTYPE` (t_us = t_ns // 1000, p = pol).
"""

from __future__ import annotations

import dataclasses
import os
from typing import Iterator, Optional, Union

import numpy as np

from evdg.core import errors
from evdg.events import aedat4
from evdg.events import event_file as ef
from evdg.events import evt
from evdg.events import hdf5
from evdg.events.types import EVENT_DTYPE

DataFileError = errors.DataFileError

PathLike = Union[str, os.PathLike]

DAT_RECORD_SIZE = 8
# Event types with the 8-byte (t, x|y|p) layout: 0 = Event2D (ATIS/Gen1),
# 12 = EventCD (Metavision name of the same CD record, used by newer files).
DAT_EVENT_TYPES = {0: "Event2D", 12: "EventCD"}
DAT_MAX_COORD = (1 << 14) - 1
_X_MASK, _Y_MASK, _P_MASK = 0x3FFF, 0x0FFFC000, 0x10000000
_REPAIRS = (None, "clip_time")

# The Prophesee evaluation box dtype (toolbox `src/io/box_loading.py`, RVT).
BBOX_DTYPE = np.dtype({
    "names": ["t", "x", "y", "w", "h", "class_id", "track_id",
              "class_confidence"],
    "formats": ["<i8", "<f4", "<f4", "<f4", "<f4", "<u4", "<u4", "<f4"],
    "offsets": [0, 8, 12, 16, 20, 24, 28, 32],
    "itemsize": 40,
})
# Accepted alternative field names -> BBOX_DTYPE names.
_BOX_ALIASES = {"ts": "t", "confidence": "class_confidence"}

# CARLA `DVSEvent`, `#pragma pack(1)`: never an aligned dtype.
CARLA_DVS_DTYPE = np.dtype([("x", "<u2"), ("y", "<u2"), ("t", "<i8"),
                            ("pol", "?")])
assert CARLA_DVS_DTYPE.itemsize == 13


# ---------------------------------------------------------------------------
# DAT header.


@dataclasses.dataclass(frozen=True)
class DatHeader:
  """Parsed header of a Prophesee DAT file.

  Attributes:
    path: the file.
    width, height: declared sensor size in pixels, or None when the header
      has no `% Width` / `% Height` line (e.g. ATIS N-CARS files).
    version: the `% Version` value (None if absent).
    ev_type, ev_size: event type id and record size in bytes.
    data_offset: byte offset of the first record.
    num_events: number of whole records in the payload.
    trailing_bytes: payload bytes after the last whole record (0 when well
      formed).
    file_size: total size in bytes.
    lines: the raw header lines (decoded latin-1, without "% ").
  """

  path: str
  width: Optional[int]
  height: Optional[int]
  version: Optional[str]
  ev_type: int
  ev_size: int
  data_offset: int
  num_events: int
  trailing_bytes: int
  file_size: int
  lines: tuple[str, ...]

  @property
  def has_header(self) -> bool:
    """Whether the file starts with at least one `% ` header line."""
    return bool(self.lines)


def dat_header(path: PathLike) -> DatHeader:
  """Parses the header of a DAT file (reads only the header bytes).

  The header is every line starting with b"% "; it ends at the first line not
  starting with it. With at least one header line, two bytes (ev_type,
  ev_size) follow; without one, type 0 and size 8 are assumed (toolbox
  behaviour).

  Args:
    path: the `.dat` file.

  Returns:
    A `DatHeader`. Trailing bytes are reported, not rejected (`read_dat`
    decides).

  Raises:
    DataFileError: an empty file, unknown event type or size, a header
      without the type/size bytes, or unparsable Width/Height.
  """
  path = os.fspath(path)
  file_size = ef.nonempty_size(path, "a DAT recording")
  lines = []
  with open(path, "rb") as f:
    while True:
      pos = f.tell()
      if f.read(2) != b"% ":
        f.seek(pos)
        break
      f.seek(pos)
      line = f.readline()
      if not line.endswith(b"\n"):
        raise DataFileError(f"{path}: unterminated header line at byte offset "
                         f"{pos}")
      lines.append(line[2:].rstrip(b"\r\n").decode("latin-1"))
    if lines:
      type_offset = f.tell()
      pair = f.read(2)
      if len(pair) != 2:
        raise DataFileError(f"{path}: file ends at byte offset {type_offset} "
                         "before the event type/size bytes")
      ev_type, ev_size = pair[0], pair[1]
    else:
      type_offset, ev_type, ev_size = 0, 0, DAT_RECORD_SIZE
    data_offset = f.tell()
  if ev_type not in DAT_EVENT_TYPES:
    raise DataFileError(f"{path}: unknown DAT event type {ev_type} at byte "
                     f"offset {type_offset}; known: {DAT_EVENT_TYPES}: not "
                     "a Prophesee CD recording, or a damaged header")
  if ev_size != DAT_RECORD_SIZE:
    raise DataFileError(f"{path}: unsupported DAT event size {ev_size} at byte "
                     f"offset {type_offset + 1}; expected {DAT_RECORD_SIZE}")
  fields = {}
  for ln in lines:
    key, _, value = ln.partition(" ")
    fields.setdefault(key.lower(), value.strip())

  def size_field(name):
    if name not in fields:
      return None
    try:
      v = int(fields[name])
    except ValueError:
      raise DataFileError(f"{path}: bad header line '% {name.title()} "
                       f"{fields[name]}'") from None
    if not 0 < v <= DAT_MAX_COORD + 1:
      raise DataFileError(f"{path}: header {name} {v} outside 1..16384")
    return v

  payload = file_size - data_offset
  return DatHeader(
      path=path, width=size_field("width"), height=size_field("height"),
      version=fields.get("version"), ev_type=ev_type, ev_size=ev_size,
      data_offset=data_offset, num_events=payload // ev_size,
      trailing_bytes=payload % ev_size, file_size=file_size,
      lines=tuple(lines))


# ---------------------------------------------------------------------------
# DAT reading.


def _lower_bound(tcol: np.ndarray, value: int, lo: int, hi: int) -> int:
  """First index i in [lo, hi] with tcol[i] >= value (tcol non-decreasing).

  A hand-written bisection: `np.searchsorted` on a strided memmap view would
  first copy the whole column into memory.
  """
  while lo < hi:
    mid = (lo + hi) // 2
    if int(tcol[mid]) < value:
      lo = mid + 1
    else:
      hi = mid
  return lo


class DatFile(ef.EventFile):
  """A memory-mapped DAT file: header, time column and slice decoding.

  Nothing is read at construction beyond the header; `times()` and
  `decode(i0, i1)` touch only what they return. Use `read_dat` for the common
  one-shot case. An `EventFile`: `chunks` reads blocks with plain reads
  (the time order checked across their boundaries), `read` a time window
  by binary search.

  Args:
    path: the `.dat` file.
    truncate: drop a trailing partial record instead of raising.
    width, height: sensor size used for the coordinate check when the header
      declares none (an explicit value must agree with the header's). A
      file without any header is read only when both are given.

  Raises:
    DataFileError: no header and no size given, a partial trailing record
      (without `truncate`), a size that disagrees with the header, or a bad
      header (see `dat_header`).
  """

  format = "DAT"
  size_hint = "no '% Width' / '% Height' lines"

  def __init__(self, path: PathLike, *, truncate: bool = False,
               width: Optional[int] = None, height: Optional[int] = None):
    super().__init__(path)
    self.header = h = dat_header(path)
    self.path = h.path
    self.self_describing = h.has_header
    self.size_declared = h.width is not None and h.height is not None
    if not h.has_header and (width is None or height is None):
      raise DataFileError(
          f"{self.path}: no DAT header (the file does not start with '% ' "
          "lines), so it may not be a Prophesee recording at all; if it is a "
          "headerless one, pass width= and height= of its sensor so its "
          "events can be checked")
    if h.trailing_bytes and not truncate:
      raise DataFileError(
          f"{self.path}: payload of {h.file_size - h.data_offset} bytes is "
          f"not a multiple of the {h.ev_size}-byte record; partial record at "
          f"byte offset {h.data_offset + h.num_events * h.ev_size} "
          "(pass truncate=True to drop it)")
    for name, given, declared in (("width", width, h.width),
                                  ("height", height, h.height)):
      if given is not None and declared is not None and given != declared:
        raise DataFileError(f"{self.path}: {name}={given} disagrees with the "
                            f"header's {declared}; pass the header's size "
                            "or none")
    self.width = h.width if h.width is not None else width
    self.height = h.height if h.height is not None else height
    self._num_events = h.num_events
    if self.num_events:
      # Plain uint32 pairs (t, w): slicing copies are then a memcpy, which a
      # structured dtype is not.
      self._rec = np.memmap(self.path, "<u4", mode="r",
                            offset=h.data_offset, shape=(self.num_events, 2))
    else:
      self._rec = np.zeros((0, 2), "<u4")
    self._t = self._rec[:, 0]

  @property
  def num_events(self) -> int:
    """Whole records in the file."""
    return self._num_events

  def time_range(self) -> Optional[tuple[int, int]]:
    n = self._num_events
    if not n:
      return None
    return int(self._t[0]), int(self._t[n - 1])

  def chunks(self, chunk_events: int = ef.DEFAULT_CHUNK_EVENTS,
             t_start_us: Optional[int] = None) -> Iterator[np.ndarray]:
    if chunk_events < 1:
      raise ValueError(f"chunk_events must be >= 1, got {chunk_events}")
    i = 0 if t_start_us is None else self.search(t_start_us)
    while i < self._num_events:
      j = min(i + int(chunk_events), self._num_events)
      yield self.decode(i, j, mapped=False)
      i = j

  def read(self, t_start_us: Optional[int] = None,
           t_end_us: Optional[int] = None,
           chunk_events: int = ef.DEFAULT_CHUNK_EVENTS) -> np.ndarray:
    """Events with t_start_us <= t < t_end_us: the slice found by binary
    search, its order checked with both neighbours (`read_dat`)."""
    del chunk_events  # one slice of the map
    n = self._num_events
    i0 = 0 if t_start_us is None else self.search(t_start_us)
    i1 = n if t_end_us is None else self.search(t_end_us)
    i1 = max(i0, i1)
    ev = self.decode(i0, i1)  # Checks the slice and its left neighbour.
    # The right neighbour too: a bisection over unsorted data must not pass.
    if 0 < i1 < n:
      self.check_times(self.times(i1 - 1, i1 + 1), i1 - 1)
    return ev

  def offset_of(self, i: int) -> int:
    """Byte offset in the file of record i."""
    return self.header.data_offset + int(i) * DAT_RECORD_SIZE

  def times(self, i0: int = 0, i1: Optional[int] = None) -> np.ndarray:
    """Raw uint32 timestamps (us) of records [i0, i1), as an int64 copy."""
    return np.asarray(self._t[i0:i1], np.int64)

  def search(self, t_us: int) -> int:
    """Index of the first record with t >= t_us (binary search; assumes the
    file's timestamps are non-decreasing, which `decode` verifies locally)."""
    return _lower_bound(self._t, int(t_us), 0, self._num_events)

  def check_times(self, t: np.ndarray, i0: int,
                  t_before: Optional[int] = None) -> None:
    """Raises if times `t` (of records i0.., any integer dtype), preceded by
    the record before i0 (its time `t_before`, read from the map when not
    given), decrease anywhere."""
    if i0 > 0 and t.size and t_before is None:
      t_before = int(self._t[i0 - 1])
    if i0 > 0 and t.size and t_before > int(t[0]):
      bad = i0
    elif t.size > 1 and np.any(t[1:] < t[:-1]):
      bad = i0 + int(np.argmax(t[1:] < t[:-1])) + 1
    else:
      return
    prev = int(self._t[bad - 1])
    raise DataFileError(
        f"{self.path}: timestamps decrease at byte offset "
        f"{self.offset_of(bad)} (record {bad}: t={int(self._t[bad])} "
        f"us after t={prev} us); pass repair='clip_time' for RVT's running "
        "maximum")

  def check_coords(self, ev: np.ndarray, i0: int) -> None:
    """Raises if decoded events (records i0..) fall outside width x height."""
    if not ev.size:
      return
    # Reductions first: the index search runs only on failure.
    over_x = self.width is not None and int(ev["x"].max()) >= self.width
    over_y = self.height is not None and int(ev["y"].max()) >= self.height
    if not (over_x or over_y):
      return
    bad_mask = np.zeros(ev.shape, bool)
    if over_x:
      bad_mask |= ev["x"] >= self.width
    if over_y:
      bad_mask |= ev["y"] >= self.height
    k = int(np.argmax(bad_mask))
    raise DataFileError(
        f"{self.path}: event (x={int(ev['x'][k])}, y={int(ev['y'][k])}) "
        f"at byte offset {self.offset_of(i0 + k)} is outside the declared "
        f"{self.width}x{self.height} sensor: the file is damaged from there "
        "on, or the sensor size is wrong")

  def _read_records(self, i0: int, i1: int) -> np.ndarray:
    """Records [i0, i1) as uint32 [i1 - i0, 2], read with one `pread`.

    Unlike a slice of the memory map, the pages read this way are not
    left mapped into the process: a pass over a long recording keeps its
    resident memory at one slice.
    """
    n = max(i1 - i0, 0)
    return ef.pread_array(self.path, self.offset_of(i0), 2 * n,
                          "<u4").reshape(n, 2)

  def decode(self, i0: int, i1: int, t: Optional[np.ndarray] = None, *,
             mapped: bool = True) -> np.ndarray:
    """Decodes records [i0, i1) into EVENT_DTYPE, checking coordinates.

    Args:
      i0, i1: record range.
      t: optional int64 [i1 - i0] replacement times (e.g. repaired); by
        default the stored times, which are then checked for order.
      mapped: copy the slice from the memory map (default; cheapest for
        random windows) or read it from the file (`_read_records`; for
        sequential passes whose memory must stay flat).
    """
    # One contiguous copy of the slice as uint32 pairs: column access on it
    # is cheaper than on the structured memmap.
    t_before = None
    if mapped:
      raw = np.array(self._rec[i0:i1])
    else:
      # The record before i0 in the same read: touching the map for it
      # would map the kernel's whole read-ahead around it, every block.
      lo = max(i0 - 1, 0) if t is None else i0
      raw = self._read_records(lo, i1)
      if lo < i0:
        t_before, raw = int(raw[0, 0]), raw[1:]
    if t is None:
      t = raw[:, 0]
      self.check_times(t, i0, t_before)
    w = raw[:, 1]
    ev = np.empty(raw.shape[0], EVENT_DTYPE)
    ev["t"] = t
    ev["x"] = w & _X_MASK
    ev["y"] = (w & _Y_MASK) >> 14
    ev["p"] = (w & _P_MASK) >> 28
    self.check_coords(ev, i0)
    return ev


def read_dat(path: PathLike, t_start_us: Optional[int] = None,
             t_end_us: Optional[int] = None, *, repair: Optional[str] = None,
             truncate: bool = False, width: Optional[int] = None,
             height: Optional[int] = None) -> np.ndarray:
  """Reads the events of a Prophesee DAT file in a half-open time window.

  Without `repair`, the window is found by binary search on the
  memory-mapped time column and only its records are decoded; the order of
  timestamps is verified over the decoded slice and its left neighbour (a
  full read verifies the whole file). With `repair='clip_time'` the whole
  time column (4 bytes per event) is read once to form the running maximum,
  so a window read costs a scan of the column.

  Args:
    path: the `.dat` file.
    t_start_us: window start in us, inclusive (None: from the first event).
    t_end_us: window end in us, exclusive (None: to the last event).
    repair: None (strict) or 'clip_time': t <- running max of t (RVT's
      preprocessing), so decreasing timestamps are accepted and the window is
      selected on the repaired times.
    truncate: drop a trailing partial record instead of raising.
    width, height: sensor size for the coordinate check when the header has
      no Width/Height lines (must agree with the header otherwise).

  Returns:
    EVENT_DTYPE [N]: t int64 us, x/y uint16, p uint8 (0 OFF, 1 ON), in file
    order, with t_start_us <= t < t_end_us.

  Raises:
    DataFileError: no header (without `width`/`height`), partial trailing
      record (without `truncate`), unknown event type/size, decreasing
      timestamps (without `repair`), coordinates outside the declared size;
      messages name the file and the byte offset.
    ValueError: an unknown `repair`.
  """
  if repair not in _REPAIRS:
    raise ValueError(f"repair must be one of {_REPAIRS}, got {repair!r}")
  dat = DatFile(path, truncate=truncate, width=width, height=height)
  n = dat.num_events
  if repair == "clip_time":
    t_all = np.maximum.accumulate(dat.times()) if n else np.zeros(0, np.int64)
    i0 = 0 if t_start_us is None else int(
        np.searchsorted(t_all, t_start_us, "left"))
    i1 = n if t_end_us is None else int(
        np.searchsorted(t_all, t_end_us, "left"))
    i1 = max(i0, i1)
    return dat.decode(i0, i1, t=t_all[i0:i1])
  return dat.read(t_start_us, t_end_us)


def write_dat(path: PathLike, events: np.ndarray, width: int, height: int,
              *, date: str = "1970-01-01 00:00:00") -> None:
  """Writes EVENT_DTYPE events as a Prophesee DAT file (Event2D, 8 bytes).

  Args:
    path: output file.
    events: EVENT_DTYPE [N], t non-decreasing in [0, 2**32) us, x < width,
      y < height, p in {0, 1}.
    width, height: sensor size written to the header (1..16384).
    date: the `% Date` header value.

  Raises:
    ValueError: events that the format cannot hold or that are out of order.
  """
  events = np.asarray(events)
  if events.dtype != EVENT_DTYPE or events.ndim != 1:
    raise ValueError(f"write_dat wants 1-D EVENT_DTYPE events, got "
                     f"{events.dtype} {events.shape}")
  for name, v in (("width", width), ("height", height)):
    if not 0 < int(v) <= DAT_MAX_COORD + 1:
      raise ValueError(f"{name}={v} outside 1..16384")
  t = events["t"]
  if events.size:
    if t.min() < 0 or t.max() >= 1 << 32:
      raise ValueError("DAT timestamps must lie in [0, 2**32) us")
    if np.any(np.diff(t) < 0):
      raise ValueError("events must be sorted by t")
    if events["x"].max() >= width or events["y"].max() >= height:
      raise ValueError(f"event coordinates outside {width}x{height}")
    if events["p"].max() > 1:
      raise ValueError("polarity must be 0 or 1")
  rec = np.empty((events.shape[0], 2), "<u4")
  rec[:, 0] = t
  rec[:, 1] = (events["x"].astype(np.uint32)
               | (events["y"].astype(np.uint32) << 14)
               | (events["p"].astype(np.uint32) << 28))
  header = ("% Data file containing Event2D events.\n% Version 2\n"
            f"% Date {date}\n% Height {int(height)}\n% Width {int(width)}\n")
  with open(path, "wb") as f:
    f.write(header.encode("latin-1"))
    f.write(bytes([0, DAT_RECORD_SIZE]))
    f.write(rec.tobytes())


# ---------------------------------------------------------------------------
# Any event file: the format from the content.

# --format names -> the formats; "auto" looks at the file.
FORMATS = {"dat": "DAT", "evt2": evt.EVT2, "evt3": evt.EVT3, "hdf5": "HDF5",
           "aedat4": "AEDAT4"}
FORMAT_CHOICES = ("auto", *FORMATS)
_KNOWN_FORMATS = (
    "Prophesee DAT ('% ' header lines, .dat), Prophesee RAW EVT 2.0 / 3.0 "
    "('% evt' / '% format' header, .raw), HDF5 (Metavision /CD/events or "
    "events/x,y,t,p; .h5, .hdf5), AEDAT4 ('#!AER-DAT4.0', .aedat4)")
_HDF5_SIGNATURE_AT = (0, 512, 1024, 2048)  # after a user block
_EXTENSIONS = {".dat": "dat", ".raw": "raw", ".h5": "hdf5", ".hdf5": "hdf5",
               ".hdf": "hdf5", ".aedat4": "aedat4"}


def _first_bytes(head: bytes) -> str:
  show = head[:16]
  text = "".join(chr(b) if 32 <= b < 127 else "." for b in show)
  return f"{show.hex(' ')} '{text}'"


def detect_format(path: PathLike) -> str:
  """The format of an event file, by its first bytes (`FORMATS` key).

  AEDAT4 and HDF5 by their signatures; `% ` header lines naming an EVT
  format (`% evt 3.0`, `% format EVT3;...`) are RAW, other `% ` headers
  DAT; a file without a header only by its extension (.dat: a headerless
  DAT; the reader then wants the sensor size).

  Raises:
    DataFileError: an empty file, a format evdg does not read (naming its
      first bytes and the formats known), a RAW header that names no or an
      undecoded EVT format.
  """
  path = os.fspath(path)
  ef.nonempty_size(path, "an event recording")
  with open(path, "rb") as f:
    head = f.read(evt.HEADER_LIMIT)
  ext = _EXTENSIONS.get(os.path.splitext(path)[1].lower())
  if head.startswith(aedat4.MAGIC):
    return "aedat4"
  if head.startswith(b"#!AER-DAT"):
    version = head[9:12].decode("latin-1", "replace")
    raise DataFileError(f"{path}: AEDAT {version} file (first bytes "
                        f"{_first_bytes(head)}); evdg reads AEDAT4 only "
                        "(convert it with DV)")
  for at in _HDF5_SIGNATURE_AT:
    if head[at:at + 8] == hdf5.HDF5_SIGNATURE:
      return "hdf5"
  lines, _, _ = evt.header_lines(head)
  if lines:
    fmt = evt.format_of(evt.parse_fields(lines), path)
    if fmt is not None:
      return {evt.EVT2: "evt2", evt.EVT3: "evt3"}[fmt]
    if ext == "raw":
      raise DataFileError(
          f"{path}: RAW file whose header has no '% evt' or '% format' "
          "line, so its event format is unknown; pass format='evt3' (or "
          "'evt2'), --format=evt3 on the command line")
    return "dat"
  if ext == "dat":
    return "dat"  # a headerless DAT: `DatFile` wants the size
  if ext == "raw":
    raise DataFileError(
        f"{path}: RAW file without a '% ' header (first bytes "
        f"{_first_bytes(head)}); pass format='evt3' (or 'evt2'), "
        "--format=evt3 on the command line, and the sensor size")
  raise DataFileError(
      f"{path}: unknown event file format (first bytes "
      f"{_first_bytes(head)}); known: {_KNOWN_FORMATS}")


def open_events(path: PathLike, *, format: Optional[str] = None,  # pylint: disable=redefined-builtin
                width: Optional[int] = None, height: Optional[int] = None,
                default_size: Optional[tuple[int, int]] = None,
                require_size: bool = True,
                truncate: bool = False) -> ef.EventFile:
  """Opens an event recording of any known format (reads its header).

  Args:
    path: the file.
    format: a `FORMATS` key, or None / "auto" for `detect_format`.
    width, height: the sensor size; must agree with a size the header
      declares, and is the size when it declares none.
    default_size: (width, height) used only when neither the header nor
      `width` / `height` give one (e.g. a model's trained frame).
    require_size: raise when no size is known at all.
    truncate: drop a trailing partial record (DAT) or word (RAW).

  Returns:
    The `EventFile` (DatFile, evt.RawFile, hdf5.Hdf5File or
    aedat4.Aedat4File); `width` / `height` are its coordinate check.

  Raises:
    DataFileError: see `detect_format` and the format's reader; a header
      without a size when none is given (with `require_size`).
  """
  path = os.fspath(path)
  kind = detect_format(path) if format in (None, "auto") else format
  if kind not in FORMATS:
    raise ValueError(f"format must be one of {FORMAT_CHOICES}, got "
                     f"{format!r}")
  w, h = width, height
  if default_size is not None:
    w = default_size[0] if w is None else w
    h = default_size[1] if h is None else h
  if kind == "dat":
    hd = dat_header(path)
    if hd.width is not None or hd.height is not None:
      w, h = width, height  # the header's size wins over the default
    f = DatFile(path, truncate=truncate, width=w, height=h)
  elif kind in ("evt2", "evt3"):
    f = evt.RawFile(path, truncate=truncate, format=FORMATS[kind],
                    width=width, height=height, require_size=False)
  elif kind == "hdf5":
    f = hdf5.Hdf5File(path, width=width, height=height, require_size=False)
  else:
    f = aedat4.Aedat4File(path, width=width, height=height,
                          require_size=False)
  if default_size is not None:
    f.width = default_size[0] if f.width is None else f.width
    f.height = default_size[1] if f.height is None else f.height
  if require_size and (f.width is None or f.height is None):
    f.close()
    raise DataFileError(
        f"{path}: {f.format} header without a sensor size "
        f"({getattr(f, 'size_hint', 'none declared')}); pass width= and "
        "height= (the sensor's, in pixels) so its events can be checked")
  return f


def read_events(path: PathLike, t_start_us: Optional[int] = None,
                t_end_us: Optional[int] = None, **kwargs) -> np.ndarray:
  """The events of any known event file in [t_start_us, t_end_us).

  Args:
    path: the file (format from its content, `detect_format`).
    t_start_us, t_end_us: the time window in us (None: unbounded).
    **kwargs: `open_events`'s (format, width, height, truncate, ...).

  Returns:
    EVENT_DTYPE [N]: t int64 us, x/y uint16, p uint8 (0 OFF, 1 ON), in
    file order.

  Raises:
    DataFileError: as `open_events`, and for the events: coordinates
      outside the sensor, decreasing timestamps, damaged blocks (one line,
      the file and the byte offset or event index).
  """
  with open_events(path, **kwargs) as f:
    return f.read(t_start_us, t_end_us)


def write_events(path: PathLike, events: np.ndarray, width: int,
                 height: int, format: str, **kwargs) -> None:  # pylint: disable=redefined-builtin
  """Writes EVENT_DTYPE events in one of `FORMATS` (tests, benchmarks).

  Args:
    path: output file.
    events: EVENT_DTYPE [N], sorted, inside width x height, p 0/1.
    width, height: the sensor size for the header.
    format: "dat", "evt2", "evt3", "hdf5" or "aedat4".
    **kwargs: the format's writer's options (`evt.write_raw`,
      `hdf5.write_hdf5`, `aedat4.write_aedat4`).
  """
  if format == "dat":
    write_dat(path, events, width, height, **kwargs)
  elif format in ("evt2", "evt3"):
    evt.write_raw(path, events, width, height, FORMATS[format], **kwargs)
  elif format == "hdf5":
    hdf5.write_hdf5(path, events, width, height, **kwargs)
  elif format == "aedat4":
    aedat4.write_aedat4(path, events, width, height, **kwargs)
  else:
    raise ValueError(f"format must be one of {list(FORMATS)}, got "
                     f"{format!r}")


# ---------------------------------------------------------------------------
# Box files.


_BOX_FORMAT = ("a Prophesee box array has the fields t|ts (us), x, y, w, h "
               "(px), class_id and optionally class_confidence|confidence, "
               "track_id")
# Integer fields of BBOX_DTYPE and the values they can hold.
_BOX_INT_RANGE = {"t": (0, np.iinfo(np.int64).max),
                  "class_id": (0, np.iinfo(np.uint32).max),
                  "track_id": (0, np.iinfo(np.uint32).max)}


def _box_column(boxes: np.ndarray, field: str, target: str,
                source: str) -> np.ndarray:
  """One source column, checked to convert exactly to BBOX_DTYPE[target].

  Integer targets (t, class_id, track_id) accept integer columns and float
  columns of whole values, within range; float targets accept any finite
  real; w and h must be >= 0. A cast would otherwise wrap (class_id -1 ->
  4294967295) or truncate (t 1.5 -> 1) without a word.
  """
  col = boxes[field]
  if col.ndim != 1 or col.dtype.kind not in "iuf":
    raise DataFileError(
        f"{source}: box field {field!r} has dtype {col.dtype}"
        f"{'' if col.ndim == 1 else f' and shape {col.shape[1:]} per row'}, "
        f"not a number; {_BOX_FORMAT}")
  if not col.size:
    return col
  if target in _BOX_INT_RANGE:
    lo, hi = _BOX_INT_RANGE[target]
    if col.dtype.kind == "f":
      bad = ~np.isfinite(col) | (col != np.floor(col))
      if bad.any():
        k = int(np.argmax(bad))
        what = ("times are whole microseconds" if target == "t" else
                "ids are integers")
        raise DataFileError(
            f"{source}: box field {field!r} holds the non-integer value "
            f"{col[k].item()!r} at row {k}; box {what} (fix the file or "
            "round it explicitly before converting)")
    # NumPy compares its integer scalars with Python ints exactly (no cast
    # of the bound to the column's dtype).
    if col.min() < lo or col.max() > hi:
      k = int(np.argmax((col < lo) | (col > hi)))
      what = "time" if target == "t" else "id"
      raise DataFileError(
          f"{source}: box field {field!r} holds {col[k].item()!r} at row "
          f"{k}, outside [{lo}, {hi}]: a negative or overflowing {what} "
          "(the file is damaged or not a box file)")
  else:
    bad = ~np.isfinite(col)
    if target in ("w", "h"):
      bad |= col < 0
    if bad.any():
      k = int(np.argmax(bad))
      what = ("negative" if np.isfinite(col[k]) else "non-finite")
      raise DataFileError(
          f"{source}: {what} box field {field!r} = {col[k].item()!r} at "
          f"row {k}; sizes must be >= 0 and coordinates finite (the file is "
          "damaged or not a box file)")
  return col


def normalize_boxes(boxes: np.ndarray, *, source: str = "boxes") -> np.ndarray:
  """Maps a Prophesee box array of either spelling onto `BBOX_DTYPE`.

  Accepts `ts` or `t` (us) and `confidence` or `class_confidence`; a missing
  confidence becomes 1 and a missing track_id 0 (GT files always have them).
  Every value must convert exactly (see `_box_column`); boxes may extend
  beyond the frame (negative x, y are fine).

  Args:
    boxes: structured array [M] with at least t|ts, x, y, w, h, class_id.
    source: name used in error messages (e.g. the file).

  Returns:
    BBOX_DTYPE [M]: t int64 us, x/y/w/h float32 px (top-left, size),
    class_id/track_id uint32, class_confidence float32.

  Raises:
    DataFileError: not a structured array, both spellings present, a
      required field missing, a non-numeric field, negative or non-integer
      times, ids that are negative or non-integer, negative sizes or
      non-finite values; the message names the field and the row.
  """
  boxes = np.asarray(boxes)
  names = boxes.dtype.names
  if names is None or boxes.ndim != 1:
    raise DataFileError(f"{source}: expected a 1-D structured box array, got "
                        f"{boxes.dtype} {boxes.shape}; {_BOX_FORMAT}")
  mapping = {}
  for n in names:
    target = _BOX_ALIASES.get(n, n)
    if target in mapping:
      raise DataFileError(f"{source}: both {mapping[target]!r} and {n!r} "
                          "present; keep one spelling")
    mapping[target] = n
  missing = [k for k in ("t", "x", "y", "w", "h", "class_id")
             if k not in mapping]
  if missing:
    raise DataFileError(f"{source}: box array lacks fields {missing} "
                        f"(has {list(names)}); {_BOX_FORMAT}")
  out = np.zeros(boxes.shape, BBOX_DTYPE)
  out["class_confidence"] = 1.0
  for k in BBOX_DTYPE.names:
    if k in mapping:
      out[k] = _box_column(boxes, mapping[k], k, source)
  if boxes.size:
    # float64 values beyond float32's range become inf in the cast.
    xywh = np.stack([out[k] for k in "xywh"], -1)
    if not np.all(np.isfinite(xywh)):
      bad = int(np.flatnonzero(~np.isfinite(xywh).all(-1))[0])
      raise DataFileError(f"{source}: non-finite box at row {bad} (values "
                          "beyond float32's range)")
  return out


def read_boxes_npy(path: PathLike) -> np.ndarray:
  """Reads a `*_bbox.npy` file into `BBOX_DTYPE` [M] (see `normalize_boxes`).

  Raises:
    DataFileError: not a readable `.npy` file (text, pickle, truncated), or
      as `normalize_boxes`; the message names the file.
  """
  path = os.fspath(path)
  try:
    boxes = np.load(path, allow_pickle=False)
  except FileNotFoundError:
    raise
  except (OSError, ValueError, EOFError) as e:
    raise DataFileError(
        f"{path}: not a readable .npy box file ({errors.brief(e)}); "
        f"{_BOX_FORMAT}, saved with np.save") from None
  if not isinstance(boxes, np.ndarray):  # an .npz archive
    boxes.close()
    raise DataFileError(f"{path}: is an .npz archive, not an .npy box "
                        f"array; {_BOX_FORMAT}")
  return normalize_boxes(boxes, source=path)


# ---------------------------------------------------------------------------
# CARLA DVS records.


def decode_carla_dvs(raw, *, width: Optional[int] = None,
                     height: Optional[int] = None,
                     source: str = "CARLA DVS records") -> np.ndarray:
  """CARLA `DVSEventArray` bytes (or a CARLA_DVS_DTYPE array) -> events.

  Args:
    raw: bytes-like raw_data of a `carla.DVSEventArray` (13 bytes per event)
      or a CARLA_DVS_DTYPE [N] array.
    width, height: optional sensor size to check coordinates against.
    source: name used in error messages.

  Returns:
    EVENT_DTYPE [N] in record order: t = t_ns // 1000 (us, sub-us dropped),
    p = uint8(pol).

  Raises:
    DataFileError: a byte length not a multiple of 13, negative times or
      coordinates outside the given size, naming `source` and the byte
      offset.
  """
  if isinstance(raw, np.ndarray) and raw.dtype == CARLA_DVS_DTYPE:
    rec = raw.reshape(-1)
  else:
    buf = memoryview(raw).cast("B")
    if len(buf) % CARLA_DVS_DTYPE.itemsize:
      raise DataFileError(
          f"{source}: {len(buf)} bytes is not a multiple of the 13-byte DVS "
          f"record; partial record at byte offset "
          f"{len(buf) // 13 * 13} (an interrupted recording: cut it to that "
          "many bytes to keep the whole records, or record it again)")
    rec = np.frombuffer(buf, CARLA_DVS_DTYPE)
  ev = np.empty(rec.shape, EVENT_DTYPE)
  t_ns = rec["t"]
  if rec.size and t_ns.min() < 0:
    k = int(np.argmax(t_ns < 0))
    raise DataFileError(f"{source}: negative timestamp at byte offset "
                        f"{13 * k} (the records are damaged from there on, "
                        "or t_origin_ns is later than the recording)")
  ev["t"] = t_ns // 1000
  ev["x"], ev["y"] = rec["x"], rec["y"]
  ev["p"] = rec["pol"].astype(np.uint8)
  for name, lim, col in (("width", width, "x"), ("height", height, "y")):
    if lim is not None and rec.size and ev[col].max() >= lim:
      k = int(np.argmax(ev[col] >= lim))
      raise DataFileError(f"{source}: {col}={int(ev[col][k])} >= {name} "
                          f"{lim} at byte offset {13 * k} (the records are "
                          "damaged from there on, or meta.json has the "
                          "wrong sensor size)")
  return ev


def encode_carla_dvs(events: np.ndarray, *, t_ns: Optional[np.ndarray] = None
                     ) -> bytes:
  """EVENT_DTYPE events -> CARLA's 13-byte packed records (for tests).

  Args:
    events: EVENT_DTYPE [N].
    t_ns: optional int64 [N] nanosecond times (default t_us * 1000), to
      exercise the sub-microsecond truncation.

  Returns:
    N * 13 bytes, the layout of `carla.DVSEventArray.raw_data`.
  """
  rec = np.empty(events.shape, CARLA_DVS_DTYPE)
  rec["x"], rec["y"] = events["x"], events["y"]
  rec["t"] = events["t"].astype(np.int64) * 1000 if t_ns is None else t_ns
  rec["pol"] = events["p"] > 0
  return rec.tobytes()
