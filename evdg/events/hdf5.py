"""HDF5 event files: Metavision's layout and the plain `events/{x,y,t,p}` one.

Two layouts are read (h5py; hdf5plugin registers the common filters):

* Metavision (the SDK's HDF5 export): a compound dataset `/CD/events`
  with fields x, y (uint16), p (int16), t (int64 us), root attributes
  `geometry` = "WxH", `version`, `format`; `/CD/indexes` (one entry per
  2 ms) is not needed and ignored. Metavision compresses `/CD/events` with
  Prophesee's ECF codec (HDF5 filter 36559): without a plugin that
  decodes it (hdf5plugin has none), such a file is refused with one line
  naming the codec; uncompressed and gzip files read as any other.
* Plain (DSEC, RVT's converted recordings): 1-D datasets `events/x`,
  `events/y`, `events/t` (us), `events/p`, of one length; the size from
  `events/width` / `events/height` (RVT) or `width` / `height`
  attributes of the file or the group; DSEC's `t_offset` (us) is added
  to t. Polarity p <= 0 is OFF (0 or -1), 1 ON.

Events are read by index ranges (`chunks`), a time window by bisection on
t (one chunk decompressed per probe). Errors name the file and the event
index (a compressed dataset has no byte offset per event).
"""

from __future__ import annotations

import os
from typing import Iterator, Optional

import numpy as np

from evdg.core import errors
from evdg.events import event_file as ef
from evdg.events.types import EVENT_DTYPE

DataFileError = errors.DataFileError

HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"
ECF_FILTER = 36559  # Prophesee's ECF codec (0x8ecf)
# The SDK's compound event type (16 bytes).
METAVISION_CD_DTYPE = np.dtype({"names": ["x", "y", "p", "t"],
                                "formats": ["<u2", "<u2", "<i2", "<i8"],
                                "offsets": [0, 2, 4, 8], "itemsize": 16})
_INDEX_DTYPE = np.dtype([("id", "<u8"), ("ts", "<i8")])
_INDEX_PERIOD_US = 2000
_CHUNK = 16384
LAYOUTS = ("metavision", "plain")
_KNOWN = ("Metavision's /CD/events (x, y, p, t) or plain events/x, events/y, "
          "events/t, events/p datasets")


def _h5py():
  # hdf5plugin registers blosc, zstd, lz4, ... with h5py on import.
  import h5py  # pylint: disable=g-import-not-at-top
  import hdf5plugin  # pylint: disable=g-import-not-at-top,unused-import
  return h5py


def _text(v) -> str:
  if isinstance(v, (bytes, np.bytes_)):
    return v.decode("latin-1")
  if isinstance(v, np.ndarray) and v.size == 1:
    return _text(v.reshape(-1)[0])
  return str(v)


def _int_attr(v, path: str, name: str) -> int:
  try:
    return int(np.asarray(v).reshape(-1)[0])
  except (TypeError, ValueError, IndexError):
    raise DataFileError(f"{path}: HDF5 {name} {v!r} is not an integer"
                        ) from None


def _filters(ds) -> list[tuple[int, str]]:
  """(filter id, name) of a dataset's filter pipeline."""
  plist = ds.id.get_create_plist()
  out = []
  for i in range(plist.get_nfilters()):
    fid, _, _, name = plist.get_filter(i)
    out.append((int(fid), _text(name)))
  return out


class Hdf5File(ef.EventFile):
  """An HDF5 event recording (see the module docstring for the layouts).

  Args:
    path: the `.h5` / `.hdf5` file.
    width, height: the sensor size when the file declares none (must
      agree with a declared one).
    require_size: raise when no size is known.

  Raises:
    DataFileError: not an HDF5 file, truncated, an unknown layout, columns
      of different lengths, a codec no installed plugin decodes, no size
      (with `require_size`).
  """

  format = "HDF5"

  def __init__(self, path: ef.PathLike, *, width: Optional[int] = None,
               height: Optional[int] = None, require_size: bool = True):
    super().__init__(path)
    h5py = _h5py()
    size = os.path.getsize(self.path)
    try:
      self._f = h5py.File(self.path, "r")
    except OSError as e:
      raise DataFileError(
          f"{self.path}: not a readable HDF5 file ({size} bytes, the file "
          f"ends at byte offset {size}; {errors.brief(e, 200)}): truncated "
          "or damaged, copy or convert it again") from None
    try:
      self._open_layout(width, height, require_size)
    except BaseException:
      self._f.close()
      raise

  def _open_layout(self, width, height, require_size):
    f, path = self._f, self.path
    declared = [None, None]
    self._t_offset = 0
    if "CD" in f and "events" in f["CD"]:
      self.layout = "metavision"
      ds = f["CD"]["events"]
      names = ds.dtype.names or ()
      if not {"x", "y", "p", "t"} <= set(names):
        raise DataFileError(f"{path}: /CD/events has fields {names}, not "
                            "Metavision's x, y, p, t")
      self._columns = {k: (ds, k) for k in "xypt"}
      self._datasets = [ds]
      self._n = int(ds.shape[0])
      if "geometry" in f.attrs:
        g = _text(f.attrs["geometry"]).lower()
        w, sep, h = g.partition("x")
        if not sep or not w.strip().isdigit() or not h.strip().isdigit():
          raise DataFileError(f"{path}: HDF5 attribute geometry={g!r} is "
                              "not WxH")
        declared = [int(w), int(h)]
    elif "events" in f and all(k in f["events"] for k in "xytp"):
      self.layout = "plain"
      g = f["events"]
      self._datasets = [g[k] for k in "xytp"]
      lens = {k: g[k].shape for k in "xytp"}
      if len({s for s in lens.values()}) != 1 or len(lens["t"]) != 1:
        raise DataFileError(f"{path}: events/x, y, t, p have shapes {lens}; "
                            "they must be 1-D of one length")
      self._columns = {k: (g[k], None) for k in "xytp"}
      self._n = int(lens["t"][0])
      for i, name in enumerate(("width", "height")):
        for holder in (g, f):
          if name in holder and isinstance(holder[name], _h5py().Dataset):
            declared[i] = _int_attr(holder[name][()], path, f"events/{name}")
            break
          if name in holder.attrs:
            declared[i] = _int_attr(holder.attrs[name], path, name)
            break
      if "t_offset" in f:
        self._t_offset = _int_attr(f["t_offset"][()], path, "t_offset")
    else:
      raise DataFileError(
          f"{path}: unknown HDF5 event layout (top level: "
          f"{sorted(f.keys())}); known: {_KNOWN}")
    for ds in self._datasets:
      for fid, name in _filters(ds):
        if not _h5py().h5z.filter_avail(fid):
          codec = ("Prophesee's ECF codec" if fid == ECF_FILTER else
                   f"the codec {name or '?'}")
          raise DataFileError(
              f"{path}: {ds.name} is compressed with {codec} (HDF5 filter "
              f"{fid}), which no installed HDF5 plugin decodes (hdf5plugin "
              "has no ECF); install Prophesee's hdf5_ecf plugin and point "
              "HDF5_PLUGIN_PATH at it, or read the RAW file it was made "
              "from")
    self.size_hint = (
        "no geometry attribute" if self.layout == "metavision" else
        "no events/width, events/height datasets or width/height "
        "attributes")
    self.width, self.height, self.size_declared = ef.apply_size(
        path, f"HDF5 ({self.layout})", tuple(declared), width, height,
        require_size, self.size_hint)

  def close(self) -> None:
    if self._f:
      self._f.close()

  @property
  def num_events(self) -> int:
    return self._n

  def _column(self, k: str, i0: int, i1: int) -> np.ndarray:
    ds, field = self._columns[k]
    try:
      a = ds[i0:i1] if field is None else ds.fields(field)[i0:i1]
    except OSError as e:
      raise DataFileError(
          f"{self.path}: cannot read {ds.name} events {i0}..{i1 - 1} "
          f"({errors.brief(e)}): the file is damaged there") from None
    return a

  def _t_at(self, i: int) -> int:
    return int(self._column("t", i, i + 1)[0]) + self._t_offset

  def time_range(self) -> Optional[tuple[int, int]]:
    if not self._n:
      return None
    return self._t_at(0), self._t_at(self._n - 1)

  def search(self, t_us: int) -> int:
    """First event index with t >= t_us (bisection; t non-decreasing)."""
    lo, hi = 0, self._n
    while lo < hi:
      mid = (lo + hi) // 2
      if self._t_at(mid) < t_us:
        lo = mid + 1
      else:
        hi = mid
    return lo

  def decode(self, i0: int, i1: int) -> np.ndarray:
    """Events [i0, i1) as EVENT_DTYPE (polarity mapped, t offset added),
    unchecked."""
    if self.layout == "metavision":
      ds = self._columns["t"][0]
      try:
        rec = ds[i0:i1]
      except OSError as e:
        raise DataFileError(
            f"{self.path}: cannot read /CD/events {i0}..{i1 - 1} "
            f"({errors.brief(e)}): the file is damaged there") from None
      cols = {k: rec[k] for k in "xytp"}
    else:
      cols = {k: self._column(k, i0, i1) for k in "xytp"}
    p = cols["p"]
    if p.size and (p.min() < -1 or p.max() > 1):
      k = int(np.argmax((p < -1) | (p > 1)))
      raise DataFileError(
          f"{self.path}: polarity {int(p[k])} at event index {i0 + k}; "
          "expected 0 / -1 (OFF) or 1 (ON): the file is damaged or not "
          "events")
    for k in ("x", "y"):
      c = cols[k]
      if c.size and c.dtype.kind in "if" and (c.min() < 0
                                             or c.max() > 65535):
        j = int(np.argmax((c < 0) | (c > 65535)))
        raise DataFileError(f"{self.path}: {k}={c[j]} at event index "
                            f"{i0 + j} is no pixel coordinate")
    t = cols["t"]
    if t.dtype.kind == "f":
      raise DataFileError(f"{self.path}: events/t is {t.dtype}, not integer "
                          "microseconds")
    ev = np.empty(t.shape[0], EVENT_DTYPE)
    ev["t"] = t.astype(np.int64) + self._t_offset
    ev["x"], ev["y"] = cols["x"], cols["y"]
    ev["p"] = p > 0
    return ev

  def chunks(self, chunk_events: int = ef.DEFAULT_CHUNK_EVENTS,
             t_start_us: Optional[int] = None) -> Iterator[np.ndarray]:
    if chunk_events < 1:
      raise ValueError(f"chunk_events must be >= 1, got {chunk_events}")
    i = 0 if t_start_us is None else self.search(int(t_start_us))
    check = ef.BlockChecker(self.path, self.width, self.height)
    if i > 0:
      check.t_last = self._t_at(i - 1)
    while i < self._n:
      j = min(i + int(chunk_events), self._n)
      ev = self.decode(i, j)
      check(ev, lambda k, i=i: f"event index {i + k}")
      yield ev
      i = j


def write_hdf5(path: ef.PathLike, events: np.ndarray, width: int,
               height: int, *, layout: str = "metavision",
               compression: Optional[str] = None) -> None:
  """Writes EVENT_DTYPE events as an HDF5 event file.

  Args:
    path: output file.
    events: EVENT_DTYPE [N], sorted by t, x < width, y < height, p 0/1.
    width, height: the sensor size (`geometry` attribute, or
      events/width, events/height datasets).
    layout: "metavision" (/CD/events compound, /CD/indexes, root
      attributes as the SDK writes them, without its ECF codec) or
      "plain" (events/x, y, t, p as DSEC and RVT write them).
    compression: an h5py compression ("gzip", or None).
  """
  if layout not in LAYOUTS:
    raise ValueError(f"layout must be one of {LAYOUTS}, got {layout!r}")
  events = np.asarray(events)
  if events.dtype != EVENT_DTYPE or events.ndim != 1:
    raise ValueError(f"write_hdf5 wants 1-D EVENT_DTYPE events, got "
                     f"{events.dtype} {events.shape}")
  if events.size and (events["x"].max() >= width
                      or events["y"].max() >= height):
    raise ValueError(f"event coordinates outside {width}x{height}")
  h5py = _h5py()
  n = events.size
  chunks = (min(_CHUNK, n),) if n else None
  with h5py.File(path, "w") as f:
    if layout == "metavision":
      f.attrs["version"] = np.bytes_("1.0")
      f.attrs["geometry"] = np.bytes_(f"{int(width)}x{int(height)}")
      f.attrs["format"] = np.bytes_(compression or "none")
      f.attrs["camera_integrator_name"] = np.bytes_("evdg")
      cd = f.create_group("CD", track_order=True)
      rec = np.zeros(n, METAVISION_CD_DTYPE)
      for k in "xyt":
        rec[k] = events[k]
      rec["p"] = events["p"]
      cd.create_dataset("events", data=rec, maxshape=(None,), chunks=chunks,
                        compression=compression)
      t = events["t"]
      first = int(t[0]) if n else 0
      ts = first + _INDEX_PERIOD_US * np.arange(
          (int(t[-1]) - first) // _INDEX_PERIOD_US + 1 if n else 0)
      ids = np.searchsorted(t, ts, "left")
      idx = np.zeros(ts.size + 1, _INDEX_DTYPE)
      idx[0] = (0, -1)
      idx["id"][1:] = ids
      idx["ts"][1:] = t[np.minimum(ids, max(n - 1, 0))] - first if n else 0
      ids_ds = cd.create_dataset("indexes", data=idx, maxshape=(None,))
      ids_ds.attrs["offset"] = np.bytes_(str(-first))
      trig = f.create_group("EXT_TRIGGER", track_order=True)
      trig.create_dataset(
          "events", shape=(0,), maxshape=(None,),
          dtype=np.dtype({"names": ["p", "t", "id"],
                          "formats": ["<i2", "<i8", "<i2"],
                          "offsets": [0, 8, 16], "itemsize": 24}))
      trig.create_dataset("indexes", shape=(0,), maxshape=(None,),
                          dtype=_INDEX_DTYPE)
    else:
      g = f.create_group("events")
      for k, dt in (("x", "<u2"), ("y", "<u2"), ("t", "<i8"), ("p", "u1")):
        g.create_dataset(k, data=events[k].astype(dt), chunks=chunks,
                         compression=compression)
      g.create_dataset("width", data=np.int64(width))
      g.create_dataset("height", data=np.int64(height))
