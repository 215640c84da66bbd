"""Event file formats: RAW EVT 2.0 / 3.0, HDF5, AEDAT4 and the dispatch.

Each format: a written file reads back to the same events (and to the
DAT file's), streaming in blocks equals the whole read, time windows equal
filtering, and bad files (unknown, truncated, no size, outside the sensor,
decreasing times) give one-line errors with the byte offset or event
index. The registry's readers (expelliarmus, evlib, aedat,
dv-processing) decode the same bytes where they are right; a test skips
when its library is not installed.
"""

import struct

import numpy as np
import pytest

from evdg.core import errors
from evdg.events import aedat4
from evdg.events import evt
from evdg.events import hdf5
from evdg.events import io as evio
from evdg.events import windows as windows_lib
from evdg.events.types import make_events

W, H = 320, 240

# (write_events format, writer options, file name)
CONTAINERS = [
    ("dat", {}, "rec_td.dat"),
    ("evt2", {}, "rec_td.raw"),
    ("evt3", {}, "rec3_td.raw"),
    ("evt3", {"vectors": False}, "rec3x_td.raw"),
    ("hdf5", {"layout": "metavision"}, "rec_mv.h5"),
    ("hdf5", {"layout": "plain", "compression": "gzip"}, "rec_plain.h5"),
    ("aedat4", {}, "rec.aedat4"),
    ("aedat4", {"compression": "lz4", "data_table": False}, "rec_lz4.aedat4"),
    ("aedat4", {"compression": "zstd"}, "rec_zstd.aedat4"),
]


def _events(n=6000, duration_us=20_000_000, seed=0, w=W, h=H):
  """Sorted random events over 20 s (past EVT 3.0's 16.7 s wrap), with
  rows of same-time events (vector words) and repeated times."""
  rng = np.random.default_rng(seed)
  t = np.sort(rng.integers(0, duration_us, n))
  x = rng.integers(0, w, n)
  y = rng.integers(0, h, n)
  p = rng.integers(0, 2, n)
  for s in range(100, n - 40, 500):  # a burst on one row at one time
    t[s:s + 30] = t[s]
    y[s:s + 30], p[s:s + 30] = y[s], 1
    x[s:s + 30] = np.sort(rng.choice(w, 30, replace=False))
  order = np.argsort(t, kind="stable")
  return make_events(t[order], x[order], y[order], p[order])


@pytest.fixture(scope="module")
def recordings(tmp_path_factory):
  d = tmp_path_factory.mktemp("formats")
  ev = _events()
  paths = {}
  for fmt, kw, name in CONTAINERS:
    evio.write_events(d / name, ev, W, H, fmt, **kw)
    paths[name] = d / name
  return ev, paths


@pytest.mark.parametrize("name", [c[2] for c in CONTAINERS])
def test_every_container_reads_back_the_same_events(recordings, name):
  ev, paths = recordings
  path = paths[name]
  with evio.open_events(path) as f:
    assert (f.width, f.height, f.size_declared) == (W, H, True)
    assert f.num_events == ev.size
    assert f.time_range() == (int(ev["t"][0]), int(ev["t"][-1]))
    np.testing.assert_array_equal(f.read(), ev)
    # Blocks of any size give the same events.
    for chunk in (7, 1000):
      np.testing.assert_array_equal(np.concatenate(list(f.chunks(chunk))),
                                    ev)
    # Time windows equal filtering, at repeated times and past the end.
    t = ev["t"]
    for a, b in ((None, 5_000_000), (int(t[100]), int(t[130]) + 1),
                 (16_700_000, 17_000_000), (int(t[-1]), None),
                 (10**9, None)):
      lo = -1 if a is None else a
      hi = np.inf if b is None else b
      np.testing.assert_array_equal(f.read(a, b),
                                    ev[(t >= lo) & (t < hi)],
                                    err_msg=f"[{a}, {b})")
  np.testing.assert_array_equal(evio.read_events(path), ev)


@pytest.mark.parametrize("name", ["rec3_td.raw", "rec_plain.h5",
                                  "rec_lz4.aedat4"])
def test_windows_stream_the_same_events_as_the_whole_read(recordings, name):
  ev, paths = recordings
  with evio.open_events(paths[name]) as f:
    t0, n = windows_lib.window_span(f, 250_000)
    assert (t0, n) == (0, int(ev["t"][-1]) // 250_000 + 1)
    wins = list(windows_lib.event_windows(f, 250_000, chunk_events=333))
  with evio.open_events(paths["rec_td.dat"]) as dat:
    ref = list(windows_lib.dat_windows(dat, 250_000))
  assert [w[:2] for w in wins] == [r[:2] for r in ref]
  for (_, _, a), (_, _, b) in zip(wins, ref):
    np.testing.assert_array_equal(a, b)
  assert sum(len(w[2]) for w in wins) == ev.size


def test_detect_format_by_content_not_name(recordings, tmp_path):
  _, paths = recordings
  expect = {"rec_td.dat": "dat", "rec_td.raw": "evt2", "rec3_td.raw": "evt3",
            "rec_mv.h5": "hdf5", "rec.aedat4": "aedat4"}
  for name, kind in expect.items():
    assert evio.detect_format(paths[name]) == kind
    renamed = tmp_path / f"{name}.bin"  # the extension does not decide
    renamed.write_bytes(paths[name].read_bytes())
    assert evio.detect_format(renamed) == kind


def _hand_evt3():
  """EVT 3.0 words written by hand from the format's description."""
  th, tl, y, x = 0x8000, 0x6000, 0x0000, 0x2000
  base, v12, v8 = 0x3000, 0x4000, 0x5000
  words = [
      x | 5,                 # before any TIME_HIGH: skipped
      th | 1, tl | 10, y | 7,
      x | (1 << 11) | 100,   # (100, 7) ON at 4096 + 10
      base | 200,            # vectors of OFF events from x = 200
      v12 | 0b100000000101,  # 200, 202, 211; base -> 212
      v8 | 0b00000011,       # 212, 213; base -> 220
      0xA000 | 1,            # EXT_TRIGGER: no CD event
      tl | 4095, y | 8,
      base | (1 << 11) | 50, v12 | 1,  # (50, 8) ON at 4096 + 4095
      th | 2, tl | 0,        # t = 8192: TIME_LOW reset after TIME_HIGH
      x | 3,
      th | 4095, tl | 5, x | 4,  # t = 4095 * 4096 + 5
      th | 0, tl | 6, x | 6,     # a wrap: t = 2^24 + 6
  ]
  expected = [(4106, 100, 7, 1), (4106, 200, 7, 0), (4106, 202, 7, 0),
              (4106, 211, 7, 0), (4106, 212, 7, 0), (4106, 213, 7, 0),
              (8191, 50, 8, 1), (8192, 3, 8, 0),
              (4095 * 4096 + 5, 4, 8, 0), ((1 << 24) + 6, 6, 8, 0)]
  return np.asarray(words, np.uint16), expected


def test_evt3_state_machine_on_hand_written_words(tmp_path):
  words, expected = _hand_evt3()
  ev = evt.decode_words(evt.EVT3, words)
  assert [tuple(int(v) for v in e) for e in ev] == expected
  # Written as a file, read in blocks of every size: the state carries.
  path = tmp_path / "hand.raw"
  path.write_bytes(evt.header_text(evt.EVT3, 640, 480).encode()
                   + words.tobytes())
  f = evt.RawFile(path)
  for chunk in (1, 2, 3, 5, 100):
    got = np.concatenate(list(f.chunks(chunk)))
    assert [tuple(int(v) for v in e) for e in got] == expected, chunk


def test_evt2_words_and_wraps():
  th, on, off = 8 << 28, 1 << 28, 0
  cd = lambda kind, lsb, x, y: kind | (lsb << 22) | (x << 11) | y
  words = np.asarray([cd(on, 1, 9, 9),  # before TIME_HIGH: skipped
                      th | 5, cd(on, 3, 10, 20), cd(off, 63, 2047, 0),
                      0xA << 28, th | 6, cd(off, 0, 1, 1),
                      th | ((1 << 28) - 1), cd(on, 2, 3, 3),
                      th | 0, cd(on, 1, 4, 4)], np.uint32)
  ev = evt.decode_words(evt.EVT2, words)
  assert [tuple(int(v) for v in e) for e in ev] == [
      (5 * 64 + 3, 10, 20, 1), (5 * 64 + 63, 2047, 0, 0), (6 * 64, 1, 1, 0),
      ((((1 << 28) - 1) << 6) + 2, 3, 3, 1), ((1 << 34) + 1, 4, 4, 1)]


def _one_line_error(match, fn, *args, **kwargs):
  with pytest.raises(errors.DataFileError, match=match) as e:
    fn(*args, **kwargs)
  assert "\n" not in str(e.value)
  return str(e.value)


def test_unknown_format_and_empty_files(tmp_path):
  junk = tmp_path / "notes.bin"
  junk.write_bytes(b"<?xml version='1.0'?><a/>" + bytes(range(40)))
  msg = _one_line_error("unknown event file format", evio.read_events, junk)
  assert str(junk) in msg and "3c 3f 78 6d" in msg and "AEDAT4" in msg
  (tmp_path / "empty.raw").write_bytes(b"")
  _one_line_error("empty file", evio.read_events, tmp_path / "empty.raw")
  old = tmp_path / "old.aedat"
  old.write_bytes(b"#!AER-DAT3.1\r\n" + bytes(20))
  _one_line_error("AEDAT 3.1 file", evio.read_events, old)
  evt21 = tmp_path / "v21.raw"
  evt21.write_bytes(b"% evt 2.1\n% geometry 640x480\n% end\n" + bytes(16))
  _one_line_error("EVT 2.1", evio.read_events, evt21)
  nofmt = tmp_path / "nofmt.raw"
  nofmt.write_bytes(b"% geometry 640x480\n% end\n" + bytes(16))
  _one_line_error("no '% evt' or '% format' line", evio.read_events, nofmt)
  # With the format given, the same bytes read (16 zero words: EVT 3.0
  # ADDR_Y words, no events).
  assert evio.read_events(nofmt, format="evt3").size == 0


def test_truncated_files_name_the_byte_offset(recordings, tmp_path):
  ev, paths = recordings
  raw = paths["rec3_td.raw"].read_bytes()
  cut = tmp_path / "cut.raw"
  cut.write_bytes(raw[:-1])
  msg = _one_line_error("partial word at byte offset", evio.read_events, cut)
  assert f"byte offset {len(raw) - 2}" in msg
  # --truncate drops the partial word; the events before it remain.
  assert evio.read_events(cut, truncate=True).size <= ev.size
  data = paths["rec_mv.h5"].read_bytes()
  cut = tmp_path / "cut.h5"
  cut.write_bytes(data[:len(data) // 2])
  _one_line_error(f"ends at byte offset {len(data) // 2}", evio.read_events,
                  cut)
  for name in ("rec.aedat4", "rec_lz4.aedat4"):
    data = paths[name].read_bytes()
    cut = tmp_path / f"cut_{name}"
    # Cut inside the packets (the data table, if any, is lost with them).
    cut.write_bytes(data[:len(data) // 2])
    _one_line_error(r"AEDAT4 packet at byte offset \d+ declares \d+ bytes",
                    evio.read_events, cut)
  cut.write_bytes(data[:20])
  _one_line_error("AEDAT4 header", evio.read_events, cut)


def test_headers_without_a_size(tmp_path):
  ev = _events(200)
  raw = tmp_path / "nosize.raw"
  raw.write_bytes(b"% evt 3.0\n% end\n" + evt.encode_evt3(ev).tobytes())
  msg = _one_line_error("header without a sensor size", evio.read_events,
                        raw)
  assert "pass width= and height=" in msg and "geometry" in msg
  np.testing.assert_array_equal(evio.read_events(raw, width=W, height=H), ev)
  h5 = tmp_path / "nosize.h5"
  hdf5.write_hdf5(h5, ev, W, H, layout="plain")
  import h5py  # pylint: disable=g-import-not-at-top
  with h5py.File(h5, "a") as f:
    del f["events/width"], f["events/height"]
  _one_line_error("HDF5 header without a sensor size",
                  evio.read_events, h5)
  np.testing.assert_array_equal(evio.read_events(h5, width=W, height=H), ev)
  ae = tmp_path / "nosize.aedat4"
  aedat4.write_aedat4(ae, ev, W, H)
  data = ae.read_bytes()
  # The same length keeps the header's layout: sizeX -> sizeQ.
  ae.write_bytes(data.replace(b'key="sizeX"', b'key="sizeQ"')
                 .replace(b'key="sizeY"', b'key="sizeR"'))
  _one_line_error("AEDAT4 header without a sensor size", evio.read_events,
                  ae)
  # A size that disagrees with the header's is refused.
  _one_line_error("width=100 disagrees", evio.open_events,
                  _written(tmp_path, ev, "evt2"), width=100, height=H)


_SUFFIX = {"dat": "dat", "evt2": "raw", "evt3": "raw", "hdf5": "h5",
           "aedat4": "aedat4"}


def _written(d, ev, fmt, w=W, h=H, **kw):
  path = d / f"w_{fmt}.{_SUFFIX[fmt]}"
  evio.write_events(path, ev, w, h, fmt, **kw)
  return path


@pytest.mark.parametrize("fmt", ["dat", "evt2", "evt3", "hdf5", "aedat4"])
def test_coordinates_outside_the_sensor(tmp_path, fmt):
  ev = _events(500)
  inside = ev[(ev["x"] < 100) & (ev["y"] < 100)]
  path = _written(tmp_path, ev, fmt)
  small = tmp_path / ("small_" + path.name)
  # The same events under a header that declares a smaller sensor.
  if fmt in ("evt2", "evt3"):
    raw = path.read_bytes().replace(f"height={H};width={W}".encode(),
                                    b"height=100;width=100")
    small.write_bytes(raw.replace(f"geometry {W}x{H}".encode(),
                                  b"geometry 100x100"))
  elif fmt == "aedat4":
    small.write_bytes(path.read_bytes()
                      .replace(f'"sizeX" type="int">{W}<'.encode(),
                               b'"sizeX" type="int">100<')
                      .replace(f'"sizeY" type="int">{H}<'.encode(),
                               b'"sizeY" type="int">100<'))
  elif fmt == "hdf5":
    small = path
    import h5py  # pylint: disable=g-import-not-at-top
    with h5py.File(path, "a") as f:
      f.attrs["geometry"] = np.bytes_("100x100")
  else:
    small.write_bytes(path.read_bytes()
                      .replace(f"% Height {H}".encode(), b"% Height 100")
                      .replace(f"% Width {W}".encode(), b"% Width 100"))
  msg = _one_line_error("outside the declared 100x100 sensor",
                        evio.read_events, small)
  k = int(np.argmax((ev["x"] >= 100) | (ev["y"] >= 100)))
  bad = ev[k]
  assert f"(x={bad['x']}, y={bad['y']})" in msg
  assert ("event index" if fmt == "hdf5" else "byte offset") in msg
  assert inside.size  # some events do fit


def test_decreasing_timestamps(tmp_path):
  ev = _events(400, duration_us=100_000)
  for fmt in ("evt2", "evt3", "hdf5", "aedat4"):
    path = _written(tmp_path, ev, fmt)
    if fmt == "hdf5":
      import h5py  # pylint: disable=g-import-not-at-top
      with h5py.File(path, "a") as f:
        rec = f["CD/events"][...]
        rec["t"][300] = rec["t"][299] - 5
        f["CD/events"][...] = rec
      where = "event index 300"
    elif fmt == "aedat4":
      data = bytearray(path.read_bytes())
      first = aedat4.Aedat4File(path)._packets[0].offset + 8 + 32
      off = first + 16 * 300
      struct.pack_into("<q", data, off, int(ev["t"][299]) - 5)
      path.write_bytes(bytes(data))
      where = f"byte offset {off}"
    else:
      # One event 1 us before its predecessor, encoded as it is.
      bad = ev.copy()
      assert bad["t"][299] % 4096  # the same EVT 3.0 TIME_HIGH
      bad["t"][300] = bad["t"][299] - 1
      words = (evt.encode_evt2(bad) if fmt == "evt2" else
               evt.encode_evt3(bad))
      path.write_bytes(evt.header_text(evio.FORMATS[fmt], W, H).encode()
                       + words.tobytes())
      where = "byte offset"
    msg = _one_line_error("timestamps decrease", evio.read_events, path)
    assert where in msg, msg


def test_ncars_sample_in_every_container(shared_dir, tmp_path):
  src = shared_dir / "data" / "prophesee" / "ncars_sample.dat"
  if not src.exists():
    pytest.skip(f"{src} not found")
  ev = evio.read_dat(src)
  w, h = int(ev["x"].max()) + 1, int(ev["y"].max()) + 1
  for fmt in ("dat", "evt2", "evt3", "hdf5", "aedat4"):
    path = _written(tmp_path, ev, fmt, w, h)
    np.testing.assert_array_equal(evio.read_events(path), ev, err_msg=fmt)
  # Its header declares no size: read_events asks for one.
  _one_line_error("DAT header without a sensor size", evio.read_events, src)


# ---------------------------------------------------------------------------
# The registry's readers on the same bytes.


def _columns_equal(got: dict, ev: np.ndarray) -> None:
  for k in "txyp":
    np.testing.assert_array_equal(np.asarray(got[k]).astype(np.int64),
                                  ev[k].astype(np.int64), err_msg=k)


def test_expelliarmus_agrees_on_dat_and_evt2(recordings):
  expelliarmus = pytest.importorskip("expelliarmus")
  ev, paths = recordings
  for enc, name in (("DAT", "rec_td.dat"), ("EVT2", "rec_td.raw")):
    arr = expelliarmus.Wizard(encoding=enc).read(paths[name])
    _columns_equal({k: arr[k] for k in "txyp"}, ev)


def test_evlib_agrees_on_evt2_evt3_plain_hdf5_and_aedat4(recordings):
  # (evlib 0.13.2 reads no Zstd AEDAT4 packets and no uncompressed
  # Metavision HDF5: "Dataset does not use ECF compression".)
  evlib = pytest.importorskip("evlib")
  ev, paths = recordings
  for name in ("rec_td.raw", "rec3_td.raw", "rec3x_td.raw", "rec_plain.h5",
               "rec.aedat4", "rec_lz4.aedat4"):
    df = evlib.load_events(str(paths[name]), sort=False).collect()
    _columns_equal({"t": df["t"].dt.total_microseconds().to_numpy(),
                    "x": df["x"].to_numpy(), "y": df["y"].to_numpy(),
                    "p": df["polarity"].to_numpy() > 0}, ev)


def test_aedat_and_dv_processing_read_our_aedat4_and_we_theirs(recordings,
                                                               tmp_path):
  aedat = pytest.importorskip("aedat")
  dv = pytest.importorskip("dv_processing")
  ev, paths = recordings
  for name in ("rec.aedat4", "rec_lz4.aedat4", "rec_zstd.aedat4"):
    dec = aedat.Decoder(str(paths[name]))
    assert dec.id_to_stream()[0]["width"] == W
    arr = np.concatenate([p["events"] for p in dec if "events" in p])
    _columns_equal({"t": arr["t"], "x": arr["x"], "y": arr["y"],
                    "p": arr["on"]}, ev)
    rec = dv.io.MonoCameraRecording(str(paths[name]))
    assert tuple(rec.getEventResolution()) == (W, H)
    parts = []
    while rec.isRunning():
      batch = rec.getNextEventBatch()
      if batch is not None:
        parts.append(batch.numpy())
    arr = np.concatenate(parts)
    _columns_equal({"t": arr["timestamp"], "x": arr["x"], "y": arr["y"],
                    "p": arr["polarity"]}, ev)
  # dv-processing's own files, each compression.
  small = ev[:1500]
  for comp in ("NONE", "LZ4", "ZSTD"):
    path = tmp_path / f"dv_{comp}.aedat4"
    cfg = dv.io.MonoCameraWriter.EventOnlyConfig(
        "evdg_test", (W, H), getattr(dv.CompressionType, comp))
    writer = dv.io.MonoCameraWriter(str(path), cfg)
    store = dv.EventStore()
    for e in small:
      store.push_back(int(e["t"]), int(e["x"]), int(e["y"]), bool(e["p"]))
    writer.writeEvents(store)
    del writer  # closing writes the data table
    with evio.open_events(path) as f:
      assert (f.width, f.height) == (W, H)
      np.testing.assert_array_equal(f.read(), small)
