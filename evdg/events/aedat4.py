"""AEDAT4 files (iniVation DV): read by packets and written.

Layout (dv-processing's `io` module, which writes what this reads):

  "#!AER-DAT4.0\\r\\n", then a size-prefixed FlatBuffer `IOHeader`
  (identifier IOHE): compression (0 none, 1 LZ4, 2 LZ4 high, 3 Zstd, 4
  Zstd high), dataTablePosition (int64, -1 when absent) and infoNode,
  an XML text naming the streams (`<node name="outInfo">`, one node per
  stream id with `typeIdentifier` EVTS for events and `sizeX` / `sizeY`
  in its `info` node).
  Packets: int32 stream id, int32 size, then `size` bytes, each packet
  compressed on its own (an LZ4 or Zstd frame); decompressed, a
  size-prefixed FlatBuffer `EventPacket` (identifier EVTS) whose one field
  is a vector of 16-byte structs (int64 t us, int16 x, int16 y, bool
  polarity, 3 padding bytes).
  At dataTablePosition, a size-prefixed `FileDataTable` (FTAB, compressed
  as the packets are): per packet
  its byte offset, stream id, size, element count and first / last time,
  so that a time window starts at its packet without decoding the ones
  before.

The first event stream of the XML is read (its size is the sensor size);
packets of other streams (frames, IMU, triggers) are skipped. Without a
data table (an interrupted recording) the packets are found by walking
their headers. Errors name the byte offset of the packet, and of the
event inside it where the packet is uncompressed. Compressed packets need
the `lz4` / `zstandard` packages.
"""

from __future__ import annotations

import dataclasses
import os
import struct
from typing import Iterator, Optional
import xml.etree.ElementTree as ElementTree

import numpy as np

from evdg.core import errors
from evdg.events import event_file as ef
from evdg.events.types import EVENT_DTYPE

DataFileError = errors.DataFileError

MAGIC = b"#!AER-DAT4.0\r\n"
COMPRESSIONS = {0: "none", 1: "lz4", 2: "lz4_high", 3: "zstd",
                4: "zstd_high"}
# The FlatBuffer struct of one event.
AEDAT4_EVENT_DTYPE = np.dtype({"names": ["t", "x", "y", "on"],
                               "formats": ["<i8", "<i2", "<i2", "u1"],
                               "offsets": [0, 8, 10, 12], "itemsize": 16})
# Events per packet when writing (DV's own writer packs ~ this many).
PACKET_EVENTS = 4096


# ---------------------------------------------------------------------------
# FlatBuffer reading: the few tables of the format, by hand.


def _u16(b, o):
  return struct.unpack_from("<H", b, o)[0]


def _u32(b, o):
  return struct.unpack_from("<I", b, o)[0]


def _i32(b, o):
  return struct.unpack_from("<i", b, o)[0]


def _i64(b, o):
  return struct.unpack_from("<q", b, o)[0]


def _field(buf, table: int, i: int) -> int:
  """Position of field i of the table at `table`, 0 when absent."""
  vt = table - _i32(buf, table)
  vt_size = _u16(buf, vt)
  if 4 + 2 * i >= vt_size:
    return 0
  off = _u16(buf, vt + 4 + 2 * i)
  return table + off if off else 0


def _deref(buf, pos: int) -> int:
  return pos + _u32(buf, pos)


def _root(buf, ident: bytes) -> int:
  """Root table of a size-prefixed FlatBuffer starting at 0 of `buf`."""
  if len(buf) < 12 or bytes(buf[8:12]) != ident:
    raise ValueError(f"no {ident.decode()} FlatBuffer identifier")
  return 4 + _u32(buf, 4)


# ---------------------------------------------------------------------------
# Header.


@dataclasses.dataclass(frozen=True)
class Aedat4Header:
  """Parsed AEDAT4 header.

  Attributes:
    path: the file.
    compression: "none", "lz4", "lz4_high", "zstd" or "zstd_high".
    data_table: byte offset of the data table, or -1.
    data_offset: byte offset of the first packet.
    streams: stream id -> (type identifier, width or None, height or None).
    event_stream: the id of the first event stream (None if none).
    file_size: total size in bytes.
  """

  path: str
  compression: str
  data_table: int
  data_offset: int
  streams: dict
  event_stream: Optional[int]
  file_size: int


def _parse_info(xml_text: str, path: str) -> dict:
  """The XML infoNode -> {stream id: (type, width, height)}."""
  try:
    root = ElementTree.fromstring(xml_text.rstrip("\x00"))
  except ElementTree.ParseError as e:
    raise DataFileError(f"{path}: AEDAT4 header's XML does not parse "
                        f"({e})") from None
  streams = {}
  for out in root.iter("node"):
    if out.get("name") != "outInfo":
      continue
    for node in out.findall("node"):
      if not (node.get("name") or "").isdigit():
        continue
      attrs = {a.get("key"): (a.text or "") for a in node.findall("attr")}
      info = {}
      for sub in node.findall("node"):
        if sub.get("name") == "info":
          info = {a.get("key"): (a.text or "") for a in sub.findall("attr")}
      size = []
      for k in ("sizeX", "sizeY"):
        v = info.get(k)
        size.append(int(v) if v is not None and v.strip().isdigit()
                    else None)
      streams[int(node.get("name"))] = (attrs.get("typeIdentifier", ""),
                                        size[0], size[1])
  return streams


def aedat4_header(path: ef.PathLike) -> Aedat4Header:
  """Parses an AEDAT4 file's header.

  Raises:
    DataFileError: no AEDAT4 magic, a truncated or malformed header.
  """
  path = os.fspath(path)
  size = os.path.getsize(path)
  with open(path, "rb") as f:
    head = f.read(len(MAGIC) + 4)
    if not head.startswith(MAGIC):
      raise DataFileError(f"{path}: no '#!AER-DAT4.0' line at byte offset "
                          "0: not an AEDAT4 file")
    if len(head) < len(MAGIC) + 4:
      raise DataFileError(f"{path}: file ends at byte offset {size} inside "
                          "the AEDAT4 header")
    n = _u32(head, len(MAGIC))
    body = f.read(n)
  start = len(MAGIC)
  if len(body) < n:
    raise DataFileError(
        f"{path}: AEDAT4 header of {n} bytes at byte offset {start} runs "
        f"past the end of the file at byte offset {size} (truncated)")
  buf = head[start:] + body
  try:
    t = _root(buf, b"IOHE")
    p = _field(buf, t, 0)
    comp = _i32(buf, p) if p else 0
    p = _field(buf, t, 1)
    table = _i64(buf, p) if p else -1
    p = _field(buf, t, 2)
    if p:
      s = _deref(buf, p)
      info = bytes(buf[s + 4:s + 4 + _u32(buf, s)]).decode("utf-8")
    else:
      info = ""
  except (ValueError, struct.error, UnicodeDecodeError) as e:
    raise DataFileError(f"{path}: malformed AEDAT4 header at byte offset "
                        f"{start} ({e})") from None
  if comp not in COMPRESSIONS:
    raise DataFileError(f"{path}: unknown AEDAT4 compression {comp} in the "
                        f"header; known: {COMPRESSIONS}")
  streams = _parse_info(info, path)
  events = sorted(k for k, v in streams.items() if v[0] == "EVTS")
  return Aedat4Header(path=path, compression=COMPRESSIONS[comp],
                      data_table=int(table), data_offset=start + 4 + n,
                      streams=streams,
                      event_stream=events[0] if events else None,
                      file_size=size)


# ---------------------------------------------------------------------------
# Packets.


@dataclasses.dataclass(frozen=True)
class _Packet:
  offset: int  # of the 8-byte packet header
  stream: int
  size: int  # payload bytes
  n: Optional[int] = None  # elements (from the data table)
  t_first: Optional[int] = None
  t_last: Optional[int] = None


def _decompressor(kind: str, path: str):
  if kind == "none":
    return lambda b: b
  try:
    if kind.startswith("lz4"):
      import lz4.frame  # pylint: disable=g-import-not-at-top
      return lz4.frame.decompress
    import zstandard  # pylint: disable=g-import-not-at-top
    return lambda b: zstandard.ZstdDecompressor().decompressobj().decompress(b)
  except ImportError:
    raise DataFileError(
        f"{path}: AEDAT4 packets compressed with {kind}, which needs the "
        f"'{'lz4' if kind.startswith('lz4') else 'zstandard'}' package "
        "(pip install it, or export the file uncompressed)") from None


class Aedat4File(ef.EventFile):
  """An AEDAT4 recording's first event stream, read by packets.

  Args:
    path: the `.aedat4` file.
    width, height: the sensor size when the XML declares none (must
      agree with a declared one).
    require_size: raise when no size is known.

  Raises:
    DataFileError: see `aedat4_header`; no event stream, a packet that runs
      past the end of the file (truncated), a damaged data table, no size.
  """

  format = "AEDAT4"
  size_hint = "no sizeX / sizeY in the event stream's info node"

  def __init__(self, path: ef.PathLike, *, width: Optional[int] = None,
               height: Optional[int] = None, require_size: bool = True):
    super().__init__(path)
    self.header = h = aedat4_header(path)
    if h.event_stream is None:
      raise DataFileError(
          f"{self.path}: AEDAT4 file without an event stream (streams: "
          f"{ {k: v[0] for k, v in h.streams.items()} }); evdg reads the "
          "EVTS stream")
    _, w, hh = h.streams[h.event_stream]
    self.width, self.height, self.size_declared = ef.apply_size(
        self.path, "AEDAT4", (w, hh), width, height, require_size,
        self.size_hint)
    self._decompress = _decompressor(h.compression, self.path)
    self._packets = self._table() if h.data_table >= 0 else None
    if self._packets is None:
      self._packets = self._walk()
    self._packets = [p for p in self._packets if p.stream == h.event_stream]
    self._n = None

  def _walk(self) -> list[_Packet]:
    """The packets, by their headers (no data table)."""
    h, out = self.header, []
    end = (min(h.data_table, h.file_size) if h.data_table >= 0
           else h.file_size)
    pos = h.data_offset
    with open(self.path, "rb") as f:
      while pos < end:
        f.seek(pos)
        head = f.read(8)
        if len(head) < 8:
          raise DataFileError(
              f"{self.path}: AEDAT4 packet header at byte offset {pos} cut "
              f"off by the end of the file at byte offset {h.file_size} "
              "(truncated)")
        stream, size = struct.unpack("<ii", head)
        if size < 0 or pos + 8 + size > end:
          raise DataFileError(
              f"{self.path}: AEDAT4 packet at byte offset {pos} declares "
              f"{size} bytes, past the end of the file at byte offset "
              f"{end} (truncated or damaged)")
        out.append(_Packet(pos, stream, size))
        pos += 8 + size
    return out

  def _table(self) -> Optional[list[_Packet]]:
    """The packets from the data table; None when it is unreadable (then
    the headers are walked)."""
    h = self.header
    if h.data_table >= h.file_size:
      return None
    with open(self.path, "rb") as f:
      f.seek(h.data_table)
      buf = f.read()
    try:
      # The table is compressed as the packets are.
      buf = self._decompress(buf)
      root = _root(buf, b"FTAB")
      vec = _deref(buf, _field(buf, root, 0))
      out = []
      for i in range(_u32(buf, vec)):
        e = _deref(buf, vec + 4 + 4 * i)
        fo, fi, fn, fs, fe = (_field(buf, e, k) for k in range(5))
        stream, size = struct.unpack_from("<ii", buf, fi)
        off = _i64(buf, fo) - 8  # the table points past the packet header
        out.append(_Packet(off, stream, size, _i64(buf, fn) if fn else None,
                           _i64(buf, fs) if fs else None,
                           _i64(buf, fe) if fe else None))
    except Exception:  # pylint: disable=broad-except
      # Any failure (lz4 / zstandard raise their own types): walk instead.
      return None
    with open(self.path, "rb") as f:
      for p in out[:1] + out[-1:]:  # the table's offsets, spot-checked
        f.seek(max(p.offset, 0))
        if f.read(8) != struct.pack("<ii", p.stream, p.size):
          return None
    for p in out:
      if p.offset < h.data_offset or p.offset + 8 + p.size > h.data_table:
        raise DataFileError(
            f"{self.path}: AEDAT4 data table names a packet at byte offset "
            f"{p.offset} of {p.size} bytes, outside the packets (damaged or "
            "truncated file)")
    return out

  def _decode_packet(self, p: _Packet, f) -> tuple[np.ndarray, int]:
    """(the packet's events, byte offset of its first event or -1)."""
    f.seek(p.offset + 8)
    raw = f.read(p.size)
    if len(raw) < p.size:
      raise DataFileError(f"{self.path}: file ended inside the AEDAT4 packet "
                          f"at byte offset {p.offset} (truncated)")
    try:
      buf = self._decompress(raw)
      root = _root(buf, b"EVTS")
      fpos = _field(buf, root, 0)
      if not fpos:
        return np.zeros(0, AEDAT4_EVENT_DTYPE), -1
      vec = _deref(buf, fpos)
      n = _u32(buf, vec)
      if vec + 4 + 16 * n > len(buf):
        raise ValueError(f"{n} events do not fit the packet")
      rec = np.frombuffer(buf, AEDAT4_EVENT_DTYPE, n, vec + 4)
    except Exception as e:  # pylint: disable=broad-except
      # lz4 / zstandard raise their own types; any failure is a bad packet.
      raise DataFileError(
          f"{self.path}: damaged AEDAT4 packet at byte offset {p.offset} "
          f"({errors.brief(e)})") from None
    first = (p.offset + 8 + vec + 4) if self.header.compression == "none" \
        else -1
    return rec, first

  def _events(self, rec: np.ndarray) -> np.ndarray:
    ev = np.empty(rec.size, EVENT_DTYPE)
    ev["t"] = rec["t"]
    ev["x"], ev["y"] = rec["x"], rec["y"]
    ev["p"] = rec["on"] != 0
    return ev

  def _passes(self, packets) -> Iterator[tuple[np.ndarray, list]]:
    """(events, [(packet, first byte or -1, rec)]) per packet."""
    with open(self.path, "rb") as f:
      for p in packets:
        rec, first = self._decode_packet(p, f)
        if rec.size and (rec["x"].min() < 0 or rec["y"].min() < 0):
          k = int(np.argmax((rec["x"] < 0) | (rec["y"] < 0)))
          raise DataFileError(
              f"{self.path}: event (x={int(rec['x'][k])}, "
              f"y={int(rec['y'][k])}) at {self._where(p, first, k)} has a "
              "negative coordinate (damaged packet)")
        yield self._events(rec), p, first

  def _where(self, p: _Packet, first: int, k: int) -> str:
    if first >= 0:
      return f"byte offset {first + 16 * k}"
    return (f"event {k} of the {self.header.compression} packet at byte "
            f"offset {p.offset}")

  @property
  def num_events(self) -> int:
    if self._n is None:
      if all(p.n is not None for p in self._packets):
        self._n = sum(p.n for p in self._packets)
      else:
        self._n = sum(ev.size for ev, _, _ in self._passes(self._packets))
    return self._n

  def time_range(self) -> Optional[tuple[int, int]]:
    ps = [p for p in self._packets if p.n is None or p.n > 0]
    if not ps:
      return None
    if all(p.t_first is not None for p in ps):
      return int(ps[0].t_first), int(ps[-1].t_last)
    first = last = None
    for ev, _, _ in self._passes(ps):
      if ev.size:
        first = int(ev["t"][0])
        break
    for ev, _, _ in self._passes(ps[::-1]):
      if ev.size:
        last = int(ev["t"][-1])
        break
    return None if first is None else (first, last)

  def chunks(self, chunk_events: int = ef.DEFAULT_CHUNK_EVENTS,
             t_start_us: Optional[int] = None) -> Iterator[np.ndarray]:
    if chunk_events < 1:
      raise ValueError(f"chunk_events must be >= 1, got {chunk_events}")
    packets = self._packets
    if t_start_us is not None:
      k = 0
      while (k < len(packets) and packets[k].t_last is not None
             and packets[k].t_last < t_start_us):
        k += 1
      packets = packets[k:]
    check = ef.BlockChecker(self.path, self.width, self.height)
    parts, where, n = [], [], 0
    for ev, p, first in self._passes(packets):
      size = ev.size
      ev = ef.trim_before(ev, t_start_us)
      parts.append(ev)
      where.append((n, p, first, ev.size, size - ev.size))
      n += ev.size
      if n >= chunk_events:
        yield self._checked(parts, where, check)
        parts, where, n = [], [], 0
    if parts:
      yield self._checked(parts, where, check)

  def _checked(self, parts, where, check) -> np.ndarray:
    ev = parts[0] if len(parts) == 1 else np.concatenate(parts)

    def locate(k):
      for start, p, first, size, skipped in where:
        if k < start + size:
          return self._where(p, first, k - start + skipped)
      return "the end"

    return check(ev, locate)


# ---------------------------------------------------------------------------
# Writing.


def _event_packet(rec: np.ndarray) -> bytes:
  """A size-prefixed EventPacket FlatBuffer holding `rec`."""
  n = rec.size
  # As dv-processing lays it out: vtable at 14, the structs 8-aligned.
  head = struct.pack("<II4sH", 28 + 16 * n, 16, b"EVTS", 0)
  head += struct.pack("<HHH", 6, 8, 4)      # vtable at 14
  head += struct.pack("<iI", 6, 4)          # table at 20: soffset, uoffset
  head += struct.pack("<I", n)              # vector length at 28
  return head + rec.tobytes()               # elements at 32


def _io_header(compression: int, data_table: int, info: str) -> bytes:
  """The size-prefixed IOHeader FlatBuffer."""
  text = info.encode("utf-8")
  buf = bytearray(struct.pack("<II4s", 0, 24, b"IOHE"))
  buf += b"\x00" * 6                              # to the vtable at 18
  buf += struct.pack("<HHHHH", 10, 20, 4, 12, 8)  # vtable, ends at 28
  buf += struct.pack("<iiIq", 10, compression, 12, data_table)  # table 28
  buf += struct.pack("<I", len(text)) + text + b"\x00"          # at 48
  buf += b"\x00" * (-len(buf) % 8)
  struct.pack_into("<I", buf, 0, len(buf) - 4)
  return bytes(buf)


def _data_table(rows) -> bytes:
  """The size-prefixed FileDataTable of rows (payload offset, stream,
  size, n, t first, t last)."""
  n = len(rows)
  buf = bytearray(struct.pack("<II4sH", 0, 16, b"FTAB", 0))
  buf += struct.pack("<HHH", 6, 8, 4)             # vtable at 14
  buf += struct.pack("<iI", 6, 4)                 # table at 20
  buf += struct.pack("<I", n)                     # vector at 28
  vec = len(buf)
  buf += b"\x00" * (4 * n)                        # element offsets
  for i, (off, stream, size, count, t0, t1) in enumerate(rows):
    buf += b"\x00" * (-(len(buf) - 6) % 8)  # the table at 8k + 4
    vt = len(buf)
    buf += struct.pack("<HHHHHHH", 14, 44, 12, 4, 20, 28, 36)  # 14 bytes
    table = len(buf)  # 8k + 4: the int64 fields land on 8k
    buf += struct.pack("<iiiqqqq", table - vt, stream, size, off, count, t0,
                       t1)
    struct.pack_into("<I", buf, vec + 4 * i, table - (vec + 4 * i))
  buf += b"\x00" * (-len(buf) % 8)
  struct.pack_into("<I", buf, 0, len(buf) - 4)
  return bytes(buf)


def _info_xml(width: int, height: int, compression: str) -> str:
  return (
      '<dv version="2.0">\n    <node name="outInfo" path="/outInfo/">\n'
      '        <node name="0" path="/outInfo/0/">\n'
      f'            <attr key="compression" type="string">'
      f'{compression.upper()}</attr>\n'
      '            <attr key="originalModuleName" type="string">evdg</attr>\n'
      '            <attr key="originalOutputName" type="string">events'
      '</attr>\n'
      '            <attr key="typeIdentifier" type="string">EVTS</attr>\n'
      '            <node name="info" path="/outInfo/0/info/">\n'
      f'                <attr key="sizeX" type="int">{int(width)}</attr>\n'
      f'                <attr key="sizeY" type="int">{int(height)}</attr>\n'
      '                <attr key="source" type="string">evdg</attr>\n'
      '            </node>\n        </node>\n    </node>\n</dv>\n')


def write_aedat4(path: ef.PathLike, events: np.ndarray, width: int,
                 height: int, *, compression: str = "none",
                 packet_events: int = PACKET_EVENTS,
                 data_table: bool = True) -> None:
  """Writes EVENT_DTYPE events as an AEDAT4 file of one event stream.

  Args:
    path: output file.
    events: EVENT_DTYPE [N], sorted by t, x < width, y < height (< 32768).
    width, height: the sensor size (sizeX, sizeY of the stream).
    compression: "none", "lz4" or "zstd" (each packet its own frame).
    packet_events: events per packet.
    data_table: write the data table (False: as an interrupted recording).
  """
  codes = {"none": 0, "lz4": 1, "zstd": 3}
  if compression not in codes:
    raise ValueError(f"compression must be one of {list(codes)}, got "
                     f"{compression!r}")
  events = np.asarray(events)
  if events.dtype != EVENT_DTYPE or events.ndim != 1:
    raise ValueError(f"write_aedat4 wants 1-D EVENT_DTYPE events, got "
                     f"{events.dtype} {events.shape}")
  if events.size and (events["x"].max() >= min(width, 32768)
                      or events["y"].max() >= min(height, 32768)):
    raise ValueError(f"event coordinates outside {width}x{height}")
  if compression == "lz4":
    import lz4.frame  # pylint: disable=g-import-not-at-top
    compress = lambda b: lz4.frame.compress(b, store_size=False)
  elif compression == "zstd":
    import zstandard  # pylint: disable=g-import-not-at-top
    compress = zstandard.ZstdCompressor().compress
  else:
    compress = lambda b: b
  info = _info_xml(width, height, compression)
  # The header's size does not depend on the table position's value.
  header = _io_header(codes[compression], 0, info)
  rows, pos = [], len(MAGIC) + len(header)
  with open(path, "wb") as f:
    f.write(MAGIC + header)
    for i in range(0, events.size, int(packet_events)):
      part = events[i:i + int(packet_events)]
      rec = np.zeros(part.size, AEDAT4_EVENT_DTYPE)
      rec["t"], rec["x"], rec["y"] = part["t"], part["x"], part["y"]
      rec["on"] = part["p"]
      payload = compress(_event_packet(rec))
      f.write(struct.pack("<ii", 0, len(payload)) + payload)
      rows.append((pos + 8, 0, len(payload), part.size, int(part["t"][0]),
                   int(part["t"][-1])))
      pos += 8 + len(payload)
    if data_table:
      f.write(compress(_data_table(rows)))
    f.seek(len(MAGIC))
    f.write(_io_header(codes[compression], pos if data_table else -1, info))
