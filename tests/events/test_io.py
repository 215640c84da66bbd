"""Tests of evdg.events.io: DAT, box npy and CARLA DVS records."""

import numpy as np
import pytest

from evdg.events import io as evio
from evdg.events.types import EVENT_DTYPE, make_events


def _events(n=2000, seed=0, w=304, h=240, t_max=200_000, dup=True):
  rng = np.random.default_rng(seed)
  t = np.sort(rng.integers(0, t_max, n))
  if dup and n > 20:  # Repeated times exercise the window boundaries.
    t[10:20] = t[10]
  return make_events(t, rng.integers(0, w, n), rng.integers(0, h, n),
                     rng.integers(0, 2, n))


def _write(tmp_path, ev, w=304, h=240, name="a_td.dat"):
  path = tmp_path / name
  evio.write_dat(path, ev, w, h)
  return path


def test_ncars_sample_decodes_exactly(shared_dir):
  d = shared_dir / "data" / "prophesee"
  ref = np.load(d / "ncars_sample_decoded.npy")
  ev = evio.read_dat(d / "ncars_sample.dat")
  assert ev.dtype == EVENT_DTYPE
  assert ev.shape == ref.shape == (4407,)
  for k in "txyp":
    np.testing.assert_array_equal(ev[k].astype(np.int64),
                                  ref[k].astype(np.int64))
  hd = evio.dat_header(d / "ncars_sample.dat")
  assert (hd.width, hd.height, hd.version) == (None, None, "2")
  assert hd.ev_type == 0 and hd.ev_size == 8 and hd.num_events == 4407
  assert hd.data_offset + 8 * 4407 == hd.file_size
  # A window read on the real file equals filtering the full read.
  win = evio.read_dat(d / "ncars_sample.dat", 20_000, 60_000)
  sel = ref[(ref["t"] >= 20_000) & (ref["t"] < 60_000)]
  np.testing.assert_array_equal(win["t"], sel["t"])
  np.testing.assert_array_equal(win["x"], sel["x"])


def test_write_read_round_trip(tmp_path):
  ev = _events()
  path = _write(tmp_path, ev)
  back = evio.read_dat(path)
  np.testing.assert_array_equal(back, ev)
  hd = evio.dat_header(path)
  assert (hd.width, hd.height, hd.num_events) == (304, 240, ev.size)


def test_window_reads_equal_filtering_at_boundaries(tmp_path):
  ev = _events()
  path = _write(tmp_path, ev)
  t = ev["t"]
  cuts = [None, -5, 0, int(t[0]), int(t[10]), int(t[10]) + 1, int(t[500]),
          int(t[-1]), int(t[-1]) + 1, 10**9]
  for a in cuts:
    for b in cuts:
      got = evio.read_dat(path, a, b)
      lo = -np.inf if a is None else a
      hi = np.inf if b is None else b
      np.testing.assert_array_equal(got, ev[(t >= lo) & (t < hi)],
                                    err_msg=f"window [{a}, {b})")


def test_empty_file_and_headerless_file(tmp_path):
  path = _write(tmp_path, np.zeros(0, EVENT_DTYPE))
  assert evio.read_dat(path).size == 0
  assert evio.read_dat(path, 0, 10).size == 0
  # No header at all: type 0, size 8 assumed (toolbox behaviour), read only
  # with the sensor size given, since nothing else says it is a recording.
  ev = _events(50)
  full = _write(tmp_path, ev, name="b.dat")
  raw = full.read_bytes()[evio.dat_header(full).data_offset:]
  bare = tmp_path / "bare.dat"
  bare.write_bytes(raw)
  assert evio.dat_header(bare).data_offset == 0
  with pytest.raises(ValueError, match="no DAT header"):
    evio.read_dat(bare)
  np.testing.assert_array_equal(evio.read_dat(bare, width=304, height=240),
                                ev)


def test_partial_record_raises_or_truncates(tmp_path):
  ev = _events(100)
  path = _write(tmp_path, ev)
  size = path.stat().st_size
  with open(path, "ab") as f:
    f.write(b"\x01\x02\x03")
  with pytest.raises(ValueError, match=rf"{path.name}.*byte offset {size}"):
    evio.read_dat(path)
  np.testing.assert_array_equal(evio.read_dat(path, truncate=True), ev)


@pytest.mark.parametrize("pair,what", [((5, 8), "event type 5"),
                                       ((0, 16), "event size 16")])
def test_unknown_event_type_or_size(tmp_path, pair, what):
  path = _write(tmp_path, _events(10))
  off = evio.dat_header(path).data_offset - 2
  data = bytearray(path.read_bytes())
  data[off:off + 2] = bytes(pair)
  path.write_bytes(bytes(data))
  with pytest.raises(ValueError, match=rf"{path.name}.*{what}.*byte offset"):
    evio.read_dat(path)


def _patch_record(path, i, t=None, w=None):
  hd = evio.dat_header(path)
  data = bytearray(path.read_bytes())
  off = hd.data_offset + 8 * i
  if t is not None:
    data[off:off + 4] = np.uint32(t).tobytes()
  if w is not None:
    data[off + 4:off + 8] = np.uint32(w).tobytes()
  path.write_bytes(bytes(data))
  return off


def test_decreasing_timestamps_raise_and_clip_time_repairs(tmp_path):
  ev = _events(200, dup=False)
  path = _write(tmp_path, ev)
  bad_t = int(ev["t"][100]) - 7_000
  off = _patch_record(path, 120, t=bad_t)
  with pytest.raises(ValueError,
                     match=rf"{path.name}.*decrease.*byte offset {off}"):
    evio.read_dat(path)
  # A window containing the bad record also fails.
  with pytest.raises(ValueError, match="decrease"):
    evio.read_dat(path, int(ev["t"][110]), int(ev["t"][130]))
  fixed = evio.read_dat(path, repair="clip_time")
  want = np.maximum.accumulate(np.where(np.arange(200) == 120, bad_t,
                                        ev["t"]))
  np.testing.assert_array_equal(fixed["t"], want)
  win = evio.read_dat(path, int(want[100]), int(want[150]),
                      repair="clip_time")
  np.testing.assert_array_equal(
      win, fixed[(want >= want[100]) & (want < want[150])])
  with pytest.raises(ValueError, match="repair"):
    evio.read_dat(path, repair="sort")


def test_coordinates_outside_declared_size(tmp_path):
  ev = _events(100)
  path = _write(tmp_path, ev, w=304, h=240)
  off = _patch_record(path, 42, w=304 | (5 << 14))
  with pytest.raises(ValueError, match=rf"x=304.*byte offset {off}"):
    evio.read_dat(path)
  off = _patch_record(path, 42, w=3 | (240 << 14))
  with pytest.raises(ValueError, match=rf"y=240.*byte offset {off}"):
    evio.read_dat(path)
  # Headers without a size: a caller-given size is checked.
  d = tmp_path / "bare.dat"
  good = _write(tmp_path, ev, name="g.dat")
  d.write_bytes(good.read_bytes()[evio.dat_header(good).data_offset:])
  with pytest.raises(ValueError, match="outside the declared 100x240"):
    evio.read_dat(d, width=100, height=240)
  with pytest.raises(ValueError, match="disagrees"):
    evio.read_dat(good, width=640)


def test_write_dat_rejects_bad_events(tmp_path):
  ev = _events(10)
  with pytest.raises(ValueError, match="coordinates"):
    evio.write_dat(tmp_path / "x.dat", ev, 10, 10)
  with pytest.raises(ValueError, match="sorted"):
    evio.write_dat(tmp_path / "x.dat", ev[::-1].copy(), 304, 240)


def test_bbox_both_spellings_normalise_identically(tmp_path):
  old = np.dtype([("ts", "<u8"), ("x", "<f4"), ("y", "<f4"), ("w", "<f4"),
                  ("h", "<f4"), ("class_id", "u1"), ("confidence", "<f4"),
                  ("track_id", "<u4")])
  new = np.dtype([("t", "<u8"), ("x", "<f4"), ("y", "<f4"), ("w", "<f4"),
                  ("h", "<f4"), ("class_id", "u1"),
                  ("class_confidence", "<f4"), ("track_id", "<u4")])
  rows = [(250_000, 1.5, 2.0, 30.0, 20.0, 1, 0.5, 7),
          (500_000, -3.0, 4.0, 10.0, 12.0, 0, 1.0, 9)]
  a, b = np.array(rows, old), np.array(rows, new)
  np.save(tmp_path / "old_bbox.npy", a)
  np.save(tmp_path / "new_bbox.npy", b)
  ra = evio.read_boxes_npy(tmp_path / "old_bbox.npy")
  rb = evio.read_boxes_npy(tmp_path / "new_bbox.npy")
  assert ra.dtype == rb.dtype == evio.BBOX_DTYPE
  assert evio.BBOX_DTYPE.itemsize == 40
  np.testing.assert_array_equal(ra, rb)
  assert ra["t"].tolist() == [250_000, 500_000]
  assert ra["class_confidence"].tolist() == [0.5, 1.0]
  assert ra["track_id"].tolist() == [7, 9]
  both = np.zeros(1, [("t", "<u8"), ("ts", "<u8"), ("x", "<f4"),
                      ("y", "<f4"), ("w", "<f4"), ("h", "<f4"),
                      ("class_id", "u1")])
  with pytest.raises(ValueError, match="both"):
    evio.normalize_boxes(both)
  with pytest.raises(ValueError, match=r"lacks fields \['class_id'\]"):
    evio.normalize_boxes(np.zeros(1, [("t", "<u8"), ("x", "<f4"),
                                      ("y", "<f4"), ("w", "<f4"),
                                      ("h", "<f4")]))


def test_carla_records_round_trip():
  ev = _events(300)
  t_ns = ev["t"] * 1000 + np.arange(300) % 1000  # sub-us parts are dropped
  raw = evio.encode_carla_dvs(ev, t_ns=t_ns)
  assert len(raw) == 13 * 300
  rec = np.frombuffer(raw, evio.CARLA_DVS_DTYPE)
  np.testing.assert_array_equal(rec["t"], t_ns)
  back = evio.decode_carla_dvs(raw, width=304, height=240)
  np.testing.assert_array_equal(back, ev)
  with pytest.raises(ValueError, match="byte offset 3887"):
    evio.decode_carla_dvs(raw[:-3])
  with pytest.raises(ValueError, match="x=.*>= width 100"):
    evio.decode_carla_dvs(raw, width=100)
