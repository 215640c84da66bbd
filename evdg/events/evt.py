"""Prophesee RAW files: EVT 2.0 and EVT 3.0 event streams, read and written.

A RAW file (what a Metavision camera records) is an ASCII header of lines
`% key value` (ended by `% end` in files of SDK 2.x and later) followed by
the camera's event words, little-endian:

EVT 2.0, 32-bit words, type in bits 31-28:
  CD_OFF 0x0 / CD_ON 0x1: ts bits 27-22 (the 6 low bits of t), x 21-11,
    y 10-0; EVT_TIME_HIGH 0x8: bits 27-0 = t >> 6; EXT_TRIGGER 0xA,
    OTHERS 0xE, CONTINUED 0xF: no CD event (skipped).
EVT 3.0, 16-bit words, type in bits 15-12 (a state machine):
  EVT_ADDR_Y 0x0: y (bits 10-0); EVT_ADDR_X 0x2: one event at x (10-0),
  polarity bit 11; VECT_BASE_X 0x3: base x and polarity of the vectors
  that follow; VECT_12 0x4 / VECT_8 0x5: a 12 / 8-bit mask of events at
  base x + bit, then base x += 12 / 8; EVT_TIME_LOW 0x6: t bits 11-0;
  EVT_TIME_HIGH 0x8: t bits 23-12; CONTINUED_4 0x7, EXT_TRIGGER 0xA,
  OTHERS 0xE, CONTINUED_12 0xF: no CD event.

Time: t = TIME_HIGH << 6 | ts (EVT 2.0) or TIME_HIGH << 12 | TIME_LOW
(EVT 3.0), in us; the high part wraps (2^28 resp. 2^12 values) and every
wrap adds a period (2^34 resp. 2^24 us), as the Metavision SDK counts
them. A TIME_HIGH that falls by less than half its range is not a wrap
but damage and raises. Events before the first TIME_HIGH have no time
base and are skipped (as the SDK does).

The decoders are vectorised NumPy over a block of words: the state
(time high with its wraps, time low, y, vector base and polarity) is
forward-filled from the words that set it and carried from block to
block, so a file is read in bounded memory and any block size gives the
same events. Sensor size: `% geometry WxH` or `% format EVT3;height=H;
width=W`; a header without either gets the caller's size or an error.
"""

from __future__ import annotations

import dataclasses
import os
from typing import Iterator, Optional

import numpy as np

from evdg.core import errors
from evdg.events import event_file as ef
from evdg.events.types import EVENT_DTYPE

DataFileError = errors.DataFileError

EVT2, EVT3 = "EVT 2.0", "EVT 3.0"
FORMATS = (EVT2, EVT3)
WORD_BYTES = {EVT2: 4, EVT3: 2}
WORD_DTYPE = {EVT2: np.dtype("<u4"), EVT3: np.dtype("<u2")}
# Format names a header may use, and the names of formats evdg cannot read.
_NAMES = {"2.0": EVT2, "evt2": EVT2, "evt2.0": EVT2, "3.0": EVT3,
          "evt3": EVT3, "evt3.0": EVT3}
_UNSUPPORTED = {"2.1": "EVT 2.1", "evt21": "EVT 2.1", "evt2.1": "EVT 2.1",
                "4.0": "EVT 4.0", "evt4": "EVT 4.0"}
MAX_COORD = (1 << 11) - 1  # 11-bit x and y
HEADER_LIMIT = 1 << 16  # bytes a header may take
# Word types that carry no CD event (triggers, others, continuations).
_EVT2_SKIP = (0xA, 0xE, 0xF)
_EVT3_SKIP = (0x7, 0xA, 0xE, 0xF)
# EVT 3.0 word types.
_ADDR_Y, _ADDR_X, _VECT_BASE_X, _VECT_12, _VECT_8 = 0x0, 0x2, 0x3, 0x4, 0x5
_TIME_LOW, _TIME_HIGH = 0x6, 0x8


# ---------------------------------------------------------------------------
# Header.


@dataclasses.dataclass(frozen=True)
class RawHeader:
  """Parsed `% ...` header of a RAW file.

  Attributes:
    path: the file.
    format: EVT2 or EVT3, or None when the header names no format.
    width, height: the declared sensor size, None where absent.
    data_offset: byte offset of the first event word.
    file_size: total size in bytes.
    fields: header keys (lower case) -> values.
  """

  path: str
  format: Optional[str]
  width: Optional[int]
  height: Optional[int]
  data_offset: int
  file_size: int
  fields: dict


def _printable(line: bytes) -> bool:
  return all(32 <= b < 127 or b == 9 for b in line)


def header_lines(head: bytes) -> tuple[list[str], int, bool]:
  """The `% ` lines at the start of `head` (bytes of a file's start).

  Returns:
    (lines without "% ", byte offset after the header, saw `% end`). A line
    counts only if it is printable ASCII ended by a newline: a binary event
    word may start with the bytes of "% ".
  """
  lines, pos, ended = [], 0, False
  while head.startswith(b"% ", pos) or head.startswith(b"%\n", pos):
    nl = head.find(b"\n", pos)
    if nl < 0:
      break
    line = head[pos:nl].rstrip(b"\r")
    if not _printable(line):
      break
    text = line[2:].decode("ascii") if len(line) > 1 else ""
    pos = nl + 1
    if text.strip() == "end":
      ended = True
      break
    lines.append(text)
  return lines, pos, ended


def parse_fields(lines) -> dict:
  """`key value` header lines -> {key lower case: value} (first wins)."""
  fields = {}
  for ln in lines:
    key, _, value = ln.strip().partition(" ")
    fields.setdefault(key.lower(), value.strip())
  return fields


def format_of(fields: dict, path: str) -> Optional[str]:
  """The EVT format a header names (`% evt` or `% format`), or None.

  Raises:
    DataFileError: a format evdg does not decode, or two lines that
      disagree.
  """
  named = []
  if "evt" in fields:
    named.append(("evt", fields["evt"].strip().lower()))
  if "format" in fields:
    named.append(("format", fields["format"].split(";")[0].strip().lower()))
  found = set()
  for key, v in named:
    if v in _UNSUPPORTED:
      raise DataFileError(
          f"{path}: RAW file in {_UNSUPPORTED[v]} ('% {key} "
          f"{fields[key]}'), which evdg does not decode; known: EVT 2.0, "
          "EVT 3.0 (record in one of them, or convert the file with the "
          "Metavision SDK)")
    if v not in _NAMES:
      raise DataFileError(f"{path}: unknown RAW event format '% {key} "
                          f"{fields[key]}'; known: EVT 2.0, EVT 3.0")
    found.add(_NAMES[v])
  if len(found) > 1:
    raise DataFileError(f"{path}: the header names two formats ({fields})")
  return found.pop() if found else None


def _size_of(fields: dict, path: str) -> tuple[Optional[int], Optional[int]]:
  """(width, height) from `% geometry WxH` and `% format ...;width=;
  height=` (which must agree)."""
  sizes = []
  if "geometry" in fields:
    w, sep, h = fields["geometry"].lower().partition("x")
    if not sep or not w.strip().isdigit() or not h.strip().isdigit():
      raise DataFileError(f"{path}: bad header line '% geometry "
                          f"{fields['geometry']}' (expected WxH)")
    sizes.append((int(w), int(h)))
  if "format" in fields:
    kv = dict(part.partition("=")[::2] for part in
              fields["format"].split(";")[1:])
    if "width" in kv or "height" in kv:
      try:
        sizes.append((int(kv["width"]), int(kv["height"])))
      except (KeyError, ValueError):
        raise DataFileError(f"{path}: bad header line '% format "
                            f"{fields['format']}'") from None
  if len(set(sizes)) > 1:
    raise DataFileError(f"{path}: the header's sizes disagree ({sizes}: "
                        "'% geometry' against '% format')")
  if not sizes:
    return None, None
  w, h = sizes[0]
  for name, v in (("width", w), ("height", h)):
    if not 0 < v <= MAX_COORD + 1:
      raise DataFileError(f"{path}: header {name} {v} outside 1..2048 "
                          "(11-bit coordinates)")
  return w, h


def raw_header(path: ef.PathLike) -> RawHeader:
  """Parses the header of a RAW file (reads at most its first 64 KiB).

  Raises:
    DataFileError: an empty file, a format evdg does not decode, bad or
      disagreeing size lines.
  """
  path = os.fspath(path)
  size = ef.nonempty_size(path, "a RAW recording")
  with open(path, "rb") as f:
    head = f.read(HEADER_LIMIT)
  lines, offset, _ = header_lines(head)
  fields = parse_fields(lines)
  w, h = _size_of(fields, path)
  return RawHeader(path=path, format=format_of(fields, path), width=w,
                   height=h, data_offset=offset, file_size=size,
                   fields=fields)


def header_text(fmt: str, width: int, height: int,
                date: str = "1970-01-01 00:00:00") -> str:
  """The header Metavision writes (the lines evdg reads, then `% end`)."""
  short = {EVT2: "EVT2", EVT3: "EVT3"}[fmt]
  return (f"% camera_integrator_name evdg\n% date {date}\n"
          f"% evt {fmt.split()[1]}\n"
          f"% format {short};height={int(height)};width={int(width)}\n"
          f"% geometry {int(width)}x{int(height)}\n% end\n")


# ---------------------------------------------------------------------------
# Decoders: one block of words at a time, the state carried.


def _wrapped_high(raw: np.ndarray, prev_raw: Optional[int], prev_abs: int,
                  bits: int, where) -> tuple[np.ndarray, int, int]:
  """Absolute TIME_HIGH values: each fall by at least half the range is a
  wrap (+2^bits), a smaller fall is damage.

  Args:
    raw: int64 [K] the words' values.
    prev_raw, prev_abs: the last value before the block (raw, absolute);
      prev_raw None before the first TIME_HIGH.
    bits: width of the field.
    where: index into raw -> "byte offset N" (for the error).

  Returns:
    (absolute values int64 [K], last raw, last absolute).
  """
  if not raw.size:
    return raw, prev_raw, prev_abs
  prev = np.concatenate([[raw[0] if prev_raw is None else prev_raw],
                         raw[:-1]])
  fall = prev - raw
  half = 1 << (bits - 1)
  bad = (fall > 0) & (fall < half)
  if bad.any():
    k = int(np.argmax(bad))
    raise DataFileError(
        f"timestamps decrease at {where(k)} (TIME_HIGH {int(raw[k])} after "
        f"{int(prev[k])}, a fall of less than half its range: not a wrap)")
  wraps = np.cumsum(fall >= half)
  base = prev_abs - (prev_raw if prev_raw is not None else 0)
  absolute = raw + base + (wraps << bits)
  return absolute, int(raw[-1]), int(absolute[-1])


class _Evt2State:
  __slots__ = ("th_raw", "th_abs")

  def __init__(self):
    self.th_raw, self.th_abs = None, 0

  def copy(self):
    s = _Evt2State()
    s.th_raw, s.th_abs = self.th_raw, self.th_abs
    return s


class _Evt3State:
  __slots__ = ("th_raw", "th_abs", "tl", "y", "base", "vpol")

  def __init__(self):
    self.th_raw, self.th_abs = None, 0
    self.tl = self.y = self.base = self.vpol = 0

  def copy(self):
    s = _Evt3State()
    for k in self.__slots__:
      setattr(s, k, getattr(self, k))
    return s


def _unknown_word(words, known, offset, width, fmt, path):
  k = int(np.argmax(~known))
  raise DataFileError(
      f"{path}: unknown {fmt} word 0x{int(words[k]):0{2 * width}x} (type "
      f"0x{int(words[k]) >> (8 * width - 4):x}) at byte offset "
      f"{offset + width * k}: the file is damaged there, or not "
      f"{fmt} (check its '% evt' header line)")


def _type_table(known_types) -> np.ndarray:
  lut = np.zeros(16, bool)
  lut[list(known_types)] = True
  return lut


_EVT2_KNOWN = _type_table((0x0, 0x1, 0x8) + _EVT2_SKIP)
_EVT3_KNOWN = _type_table((_ADDR_Y, _ADDR_X, _VECT_BASE_X, _VECT_12, _VECT_8,
                           _TIME_LOW, _TIME_HIGH) + _EVT3_SKIP)


# The base x increment of each EVT 3.0 word type (VECT_12 12, VECT_8 8).
_EVT3_INC = np.zeros(16, np.int32)
_EVT3_INC[_VECT_12], _EVT3_INC[_VECT_8] = 12, 8


def _count_upto(mask: np.ndarray) -> np.ndarray:
  """int32 [N]: how many of mask[0..i] are set (the index of the last
  setter + 1, 0 before the first: a forward fill by gather)."""
  return np.cumsum(mask, dtype=np.int32)


def decode_evt2(words: np.ndarray, state: _Evt2State, offset: int = 0,
                path: str = "EVT 2.0 words"
                ) -> tuple[np.ndarray, np.ndarray]:
  """Decodes EVT 2.0 words, advancing `state`.

  Args:
    words: uint32 [N] little-endian words of one block.
    state: the decoder state before the block (updated in place).
    offset: byte offset of words[0] in the file (for messages).
    path: the file (for messages).

  Returns:
    (events EVENT_DTYPE [E], src int64 [E] the word index of each event).
  """
  w = np.asarray(words, np.uint32)
  typ = (w >> 28).astype(np.uint8)
  known = _EVT2_KNOWN[typ]
  if not known.all():
    _unknown_word(w, known, offset, 4, EVT2, path)
  is_th = typ == 8
  th_pos = np.flatnonzero(is_th)
  try:
    th_abs, state_raw, state_abs = _wrapped_high(
        (w[th_pos] & 0x0FFFFFFF).astype(np.int64), state.th_raw,
        state.th_abs, 28, lambda k: f"byte offset {offset + 4 * th_pos[k]}")
  except DataFileError as e:
    raise DataFileError(f"{path}: {e}") from None
  src = np.flatnonzero(typ <= 1)
  k = _count_upto(is_th)[src]
  if state.th_raw is None and src.size:
    # No time base yet: skip the events before the first TIME_HIGH.
    keep = k > 0
    src, k = src[keep], k[keep]
  high = np.concatenate([[state.th_abs], th_abs])[k]
  state.th_raw, state.th_abs = state_raw, state_abs
  cd = w[src]
  ev = np.empty(src.size, EVENT_DTYPE)
  ev["t"] = (high << 6) | ((cd >> 22) & 0x3F)
  ev["x"] = (cd >> 11) & 0x7FF
  ev["y"] = cd & 0x7FF
  ev["p"] = cd >> 28
  return ev, src


# Bit positions of every 12-bit mask, and its number of set bits.
_BITPOS = np.zeros((4096, 12), np.uint16)
_POPCOUNT = np.zeros(4096, np.int64)
for _m in range(4096):
  _bits = [b for b in range(12) if _m >> b & 1]
  _BITPOS[_m, :len(_bits)] = _bits
  _POPCOUNT[_m] = len(_bits)
del _m, _bits


def decode_evt3(words: np.ndarray, state: _Evt3State, offset: int = 0,
                path: str = "EVT 3.0 words"
                ) -> tuple[np.ndarray, np.ndarray]:
  """Decodes EVT 3.0 words, advancing `state` (see `decode_evt2`).

  Returns:
    (events EVENT_DTYPE [E], src int64 [E] the word index of each event;
    a vector word yields its events in increasing x).
  """
  w = np.asarray(words, np.uint16)
  typ = (w >> 12).astype(np.uint8)
  known = _EVT3_KNOWN[typ]
  if not known.all():
    _unknown_word(w, known, offset, 2, EVT3, path)
  low11 = w & 0x7FF
  # Time high, with its wraps.
  is_th = typ == _TIME_HIGH
  th_pos = np.flatnonzero(is_th)
  try:
    th_abs, th_raw_last, th_abs_last = _wrapped_high(
        (w[th_pos] & 0xFFF).astype(np.int64), state.th_raw, state.th_abs, 12,
        lambda k: f"byte offset {offset + 2 * th_pos[k]}")
  except DataFileError as e:
    raise DataFileError(f"{path}: {e}") from None
  is_x = typ == _ADDR_X
  is_v12 = typ == _VECT_12
  is_v8 = typ == _VECT_8
  is_base = typ == _VECT_BASE_X
  is_y = typ == _ADDR_Y
  is_tl = typ == _TIME_LOW
  ew = np.flatnonzero(is_x | is_v12 | is_v8)  # event-carrying words
  if state.th_raw is None and ew.size:
    # No time base yet: skip the events before the first TIME_HIGH.
    ew = ew[ew > th_pos[0]] if th_pos.size else ew[:0]
  y_pos, tl_pos, b_pos = (np.flatnonzero(m) for m in (is_y, is_tl, is_base))
  # The state at each event word, by gather from the last setter.
  high = np.concatenate([[state.th_abs], th_abs])[_count_upto(is_th)[ew]]
  low = np.concatenate([[state.tl], (w[tl_pos] & 0xFFF).astype(np.int64)]
                       )[_count_upto(is_tl)[ew]]
  ys = np.concatenate([[state.y], low11[y_pos].astype(np.int64)]
                      )[_count_upto(is_y)[ew]]
  # Vector base: the last VECT_BASE_X plus 12 / 8 per vector word since.
  inc = np.cumsum(_EVT3_INC[typ], dtype=np.int64)  # up to and with word i
  nb = _count_upto(is_base)
  base_val = np.concatenate([[state.base], low11[b_pos].astype(np.int64)])
  base_inc = np.concatenate([[0], inc[b_pos]])
  bpol = np.concatenate([[state.vpol], (w[b_pos] >> 11) & 1]).astype(np.uint8)
  j = nb[ew]
  e_w = w[ew]
  e_v = ~is_x[ew]
  # Before its own increment: the base this vector word starts from.
  own = _EVT3_INC[typ[ew]]
  ebase = np.where(e_v, base_val[j] + inc[ew] - own - base_inc[j],
                   low11[ew])
  epol = np.where(e_v, bpol[j], ((e_w >> 11) & 1).astype(np.uint8))
  emask = np.where(is_x[ew], 1, np.where(is_v12[ew], e_w & 0xFFF,
                                         e_w & 0xFF)).astype(np.intp)
  cnt = _POPCOUNT[emask]
  if cnt.size and (cnt == 1).all() and not e_v.any():
    rows = np.arange(ew.size)
    cols = np.zeros(ew.size, np.int64)
  else:
    rows = np.repeat(np.arange(ew.size), cnt)
    first = np.cumsum(cnt) - cnt
    cols = _BITPOS[emask[rows], np.arange(rows.size) - first[rows]]
  t = (high << 12) | low
  ev = np.empty(rows.size, EVENT_DTYPE)
  ev["t"] = t[rows]
  ev["x"] = ebase[rows] + cols
  ev["y"] = ys[rows]
  ev["p"] = epol[rows]
  # The state after the block.
  state.th_raw, state.th_abs = th_raw_last, th_abs_last
  if tl_pos.size:
    state.tl = int(w[tl_pos[-1]] & 0xFFF)
  if y_pos.size:
    state.y = int(low11[y_pos[-1]])
  if w.size:
    total = int(inc[-1])
    if b_pos.size:
      state.base = int(low11[b_pos[-1]]) + total - int(inc[b_pos[-1]])
      state.vpol = int(w[b_pos[-1]] >> 11) & 1
    else:
      state.base += total
  return ev, ew[rows]


_DECODERS = {EVT2: (decode_evt2, _Evt2State), EVT3: (decode_evt3, _Evt3State)}


def decode_words(fmt: str, words: np.ndarray) -> np.ndarray:
  """All events of a whole stream of `fmt` words (no checks): a helper for
  tests and benchmarks."""
  decode, state = _DECODERS[fmt]
  return decode(words, state())[0]


# ---------------------------------------------------------------------------
# Encoders.


def _check_encodable(events: np.ndarray, width: int, height: int,
                     t_limit: int, what: str) -> None:
  if events.dtype != EVENT_DTYPE or events.ndim != 1:
    raise ValueError(f"{what} wants 1-D EVENT_DTYPE events, got "
                     f"{events.dtype} {events.shape}")
  for name, v in (("width", width), ("height", height)):
    if not 0 < int(v) <= MAX_COORD + 1:
      raise ValueError(f"{name}={v} outside 1..2048")
  if not events.size:
    return
  t = events["t"]
  if t.min() < 0 or t.max() >= t_limit:
    raise ValueError(f"{what}: timestamps must lie in [0, {t_limit}) us")
  if np.any(t[1:] < t[:-1]):
    raise ValueError("events must be sorted by t")
  if events["x"].max() >= width or events["y"].max() >= height:
    raise ValueError(f"event coordinates outside {width}x{height}")
  if events["p"].max() > 1:
    raise ValueError("polarity must be 0 or 1")


def encode_evt2(events: np.ndarray) -> np.ndarray:
  """EVENT_DTYPE events (sorted, t < 2^34 us) -> EVT 2.0 words.

  A TIME_HIGH word precedes every event whose t >> 6 differs from the
  previous event's (and the first).

  Returns:
    uint32 [M] words.
  """
  t = events["t"].astype(np.int64)
  th = t >> 6
  new = np.ones(t.size, bool)
  new[1:] = th[1:] != th[:-1]
  pos = np.arange(t.size) + np.cumsum(new)
  out = np.empty(t.size + int(new.sum()), np.uint32)
  out[pos[new] - 1] = (8 << 28) | th[new].astype(np.uint32)
  out[pos] = ((events["p"].astype(np.uint32) << 28)
              | ((t & 0x3F).astype(np.uint32) << 22)
              | (events["x"].astype(np.uint32) << 11)
              | events["y"].astype(np.uint32))
  return out


def encode_evt3(events: np.ndarray, vectors: bool = True) -> np.ndarray:
  """EVENT_DTYPE events (sorted) -> EVT 3.0 words, as a sensor writes them.

  Every step of t >> 12 gets its TIME_HIGH word (so that the 24-bit wraps
  are seen), a TIME_LOW precedes a new time, an ADDR_Y a new row.
  Consecutive events of one time, row and polarity with increasing x in
  one 12-pixel span become VECT_BASE_X + VECT_12 (VECT_8 when the span
  fits 8 pixels; the base word is left out when the previous vector
  already advanced to it); lone events are ADDR_X.

  Args:
    events: EVENT_DTYPE [N], t non-decreasing.
    vectors: False writes every event as ADDR_X.

  Returns:
    uint16 [M] words.
  """
  n = events.size
  if not n:
    return np.zeros(0, np.uint16)
  t = events["t"].astype(np.int64)
  x = events["x"].astype(np.int64)
  y = events["y"].astype(np.int64)
  p = events["p"].astype(np.int64)
  same = np.zeros(n, bool)  # same (t, y, p) as the event before
  same[1:] = (t[1:] == t[:-1]) & (y[1:] == y[:-1]) & (p[1:] == p[:-1])
  if vectors:
    cont = np.zeros(n, bool)
    cont[1:] = same[1:] & (x[1:] > x[:-1]) & (x[1:] // 12 == x[:-1] // 12)
  else:
    cont = np.zeros(n, bool)
  starts = np.flatnonzero(~cont)  # groups of events
  size = np.diff(np.append(starts, n))
  g_t, g_y, g_p, g_x = t[starts], y[starts], p[starts], x[starts]
  g_base = g_x // 12 * 12
  is_vec = size > 1
  mask = np.zeros(starts.size, np.int64)
  if is_vec.any():
    rel = x - np.repeat(g_base, size)
    mask = np.bitwise_or.reduceat(np.left_shift(1, rel), starts)
  span = np.zeros(starts.size, np.int64)
  if is_vec.any():
    last_x = x[np.append(starts[1:], n) - 1]
    span = last_x - g_base
  v8 = is_vec & (span < 8)
  # Words per group: TIME_HIGH steps, TIME_LOW, ADDR_Y, base, body.
  high = g_t >> 12
  n_th = np.empty(starts.size, np.int64)
  n_th[0] = 1
  n_th[1:] = high[1:] - high[:-1]
  th_start = np.empty(starts.size, np.int64)
  th_start[0] = high[0]
  th_start[1:] = high[:-1] + 1
  n_tl = np.ones(starts.size, np.int64)
  n_tl[1:] = (g_t[1:] != g_t[:-1]) | (n_th[1:] > 0)
  n_y = np.ones(starts.size, np.int64)
  n_y[1:] = g_y[1:] != g_y[:-1]
  # No base word after a VECT_12 of the same (t, y, p) ending at our base.
  chained = np.zeros(starts.size, bool)
  chained[1:] = (is_vec[1:] & is_vec[:-1] & ~v8[:-1]
                 & same[starts[1:]] & (g_base[1:] == g_base[:-1] + 12))
  n_base = (is_vec & ~chained).astype(np.int64)
  count = n_th + n_tl + n_y + n_base + 1
  off = np.cumsum(count) - count
  out = np.empty(int(count.sum()), np.uint16)
  # TIME_HIGH runs.
  g_of = np.repeat(np.arange(starts.size), n_th)
  within = np.arange(g_of.size) - np.repeat(np.cumsum(n_th) - n_th, n_th)
  out[off[g_of] + within] = (_TIME_HIGH << 12) | (
      (th_start[g_of] + within) & 0xFFF)
  pos = off + n_th
  tl = n_tl > 0
  out[pos[tl]] = (_TIME_LOW << 12) | (g_t[tl] & 0xFFF)
  pos = pos + n_tl
  ny = n_y > 0
  out[pos[ny]] = (_ADDR_Y << 12) | g_y[ny]
  pos = pos + n_y
  nb = n_base > 0
  out[pos[nb]] = (_VECT_BASE_X << 12) | (g_p[nb] << 11) | g_base[nb]
  pos = pos + n_base
  body = np.where(
      ~is_vec, (_ADDR_X << 12) | (g_p << 11) | g_x,
      np.where(v8, (_VECT_8 << 12) | (mask & 0xFF),
               (_VECT_12 << 12) | (mask & 0xFFF)))
  out[pos] = body
  return out


def write_raw(path: ef.PathLike, events: np.ndarray, width: int, height: int,
              fmt: str = EVT3, *, vectors: bool = True,
              date: str = "1970-01-01 00:00:00") -> None:
  """Writes EVENT_DTYPE events as a RAW file: Metavision's header, then
  `encode_evt2` / `encode_evt3` words.

  Args:
    path: output file.
    events: EVENT_DTYPE [N], sorted by t, x < width, y < height, p 0/1.
    width, height: the sensor size for the header (1..2048).
    fmt: EVT2 or EVT3.
    vectors: EVT 3.0 only: use vector words (see `encode_evt3`).
    date: the `% date` value.

  Raises:
    ValueError: events the format cannot hold.
  """
  if fmt not in FORMATS:
    raise ValueError(f"fmt must be one of {FORMATS}, got {fmt!r}")
  events = np.asarray(events)
  _check_encodable(events, width, height, 1 << 34 if fmt == EVT2 else 1 << 62,
                   "write_raw")
  words = (encode_evt2(events) if fmt == EVT2 else
           encode_evt3(events, vectors=vectors))
  with open(path, "wb") as f:
    f.write(header_text(fmt, width, height, date).encode("ascii"))
    f.write(words.astype(WORD_DTYPE[fmt]).tobytes())


# ---------------------------------------------------------------------------
# The file.


@dataclasses.dataclass
class _Block:
  """Where a block of the first pass starts and what it held."""
  word: int
  state: object
  n_events: int
  t_first: Optional[int]
  t_last: Optional[int]


class RawFile(ef.EventFile):
  """A RAW EVT 2.0 / 3.0 recording, decoded block by block.

  Opening reads the header only. `num_events` and `time_range` need a
  pass over the file (decoding it, keeping nothing but each block's
  start state and times); after it, `chunks(t_start_us=...)` starts at
  the block holding that time instead of the file's start.

  Args:
    path: the `.raw` file.
    width, height: the sensor size when the header declares none (must
      agree with a declared one).
    require_size: raise when no size is known.
    truncate: drop a trailing partial word instead of raising.
    format: EVT2 / EVT3 for a file whose header names none (a headerless
      one included).

  Raises:
    DataFileError: see `raw_header`; no format named, a partial word, no
      size (with `require_size`).
  """

  def __init__(self, path: ef.PathLike, *, width: Optional[int] = None,
               height: Optional[int] = None, require_size: bool = True,
               truncate: bool = False, format: Optional[str] = None):  # pylint: disable=redefined-builtin
    super().__init__(path)
    self.header = h = raw_header(path)
    fmt = h.format
    if format is not None:
      if format not in FORMATS:
        raise ValueError(f"format must be one of {FORMATS}, got {format!r}")
      if fmt is not None and fmt != format:
        raise DataFileError(f"{self.path}: the header says {fmt}, not the "
                            f"{format} asked for")
      fmt = format
    if fmt is None:
      raise DataFileError(
          f"{self.path}: RAW header without an '% evt' or '% format' line, "
          "so the event format is unknown; pass format='EVT 3.0' (or "
          "'EVT 2.0'), --format=evt3 on the command line")
    self.format = fmt
    self.self_describing = h.format is not None
    self.size_hint = ("no '% geometry WxH' or '% format ...;height=H;"
                      "width=W' line")
    self._ws = WORD_BYTES[fmt]
    payload = h.file_size - h.data_offset
    self._n_words = payload // self._ws
    if payload % self._ws and not truncate:
      raise DataFileError(
          f"{self.path}: {fmt} payload of {payload} bytes is not a multiple "
          f"of the {self._ws}-byte word; partial word at byte offset "
          f"{h.data_offset + self._n_words * self._ws} (a truncated "
          "recording; pass truncate=True / --truncate to drop it)")
    self.width, self.height, self.size_declared = ef.apply_size(
        self.path, fmt, (h.width, h.height), width, height, require_size,
        self.size_hint)
    self._index: Optional[list[_Block]] = None

  def offset_of_word(self, i: int) -> int:
    """Byte offset in the file of word i."""
    return self.header.data_offset + int(i) * self._ws

  def _passes(self, block_words: int, start: int = 0, state=None
              ) -> Iterator[tuple[int, object, np.ndarray]]:
    """(first word, state before, checked events) per block from word
    `start` with `state` (default: the file's start)."""
    decode, new_state = _DECODERS[self.format]
    state = new_state() if state is None else state.copy()
    check = ef.BlockChecker(self.path, self.width, self.height)
    i = start
    while i < self._n_words:
      j = min(i + block_words, self._n_words)
      words = ef.pread_array(self.path, self.offset_of_word(i), j - i,
                             WORD_DTYPE[self.format])
      before = state.copy()
      ev, src = decode(words, state, self.offset_of_word(i), self.path)
      check(ev, lambda k, src=src, i=i:
            f"byte offset {self.offset_of_word(i + int(src[k]))}")
      yield i, before, ev
      i = j

  def _scan(self) -> list[_Block]:
    if self._index is None:
      index = []
      for i, before, ev in self._passes(ef.DEFAULT_CHUNK_EVENTS):
        index.append(_Block(i, before, ev.size,
                            int(ev["t"][0]) if ev.size else None,
                            int(ev["t"][-1]) if ev.size else None))
      self._index = index
    return self._index

  @property
  def num_events(self) -> int:
    return sum(b.n_events for b in self._scan())

  def time_range(self) -> Optional[tuple[int, int]]:
    firsts = [b.t_first for b in self._scan() if b.n_events]
    lasts = [b.t_last for b in self._index if b.n_events]
    return (firsts[0], lasts[-1]) if firsts else None

  def chunks(self, chunk_events: int = ef.DEFAULT_CHUNK_EVENTS,
             t_start_us: Optional[int] = None) -> Iterator[np.ndarray]:
    if chunk_events < 1:
      raise ValueError(f"chunk_events must be >= 1, got {chunk_events}")
    start, state = 0, None
    if t_start_us is not None and self._index is not None:
      for b in self._index:  # the first block that reaches t_start_us
        if b.n_events and b.t_last >= t_start_us:
          start, state = b.word, b.state
          break
      else:
        return
    for _, _, ev in self._passes(int(chunk_events), start, state):
      yield ef.trim_before(ev, t_start_us)


def read_raw(path: ef.PathLike, t_start_us: Optional[int] = None,
             t_end_us: Optional[int] = None, **kwargs) -> np.ndarray:
  """The events of a RAW file in [t_start_us, t_end_us) (see `RawFile`
  for the keyword arguments).

  Returns:
    EVENT_DTYPE [N] in file order.
  """
  return RawFile(path, **kwargs).read(t_start_us, t_end_us)
