"""Tests of data_pipeline.prophesee: Gen1 / 1 Mpx conversion."""

import numpy as np
import pytest

from data_pipeline import prophesee
from data_pipeline import schema
from evdg.events import io as evio
from evdg.events.types import make_events

OLD_BOX = np.dtype([("ts", "<u8"), ("x", "<f4"), ("y", "<f4"), ("w", "<f4"),
                    ("h", "<f4"), ("class_id", "u1"), ("confidence", "<f4"),
                    ("track_id", "<u4")])
LABEL_T = (250_000, 500_000, 750_000, 1_000_000)


def _gen1_pair(d, name="seq_a", n=6000, seed=0):
  rng = np.random.default_rng(seed)
  t = np.sort(rng.integers(0, 1_100_000, n))
  t[100:104] = LABEL_T[0]          # events exactly at a label time
  t[200:203] = LABEL_T[0] - 50_000  # ... and exactly at a window start
  t = np.sort(t)
  ev = make_events(t, rng.integers(0, 304, n), rng.integers(0, 240, n),
                   rng.integers(0, 2, n))
  evio.write_dat(d / f"{name}_td.dat", ev, 304, 240)
  rows = []
  for k, ts in enumerate(LABEL_T):
    rows += [(ts, 10 + k, 20, 40, 30, 0, 0.9, 1),     # car, kept
             (ts, 100, 50, 12, 30, 1, 0.8, 2),        # pedestrian, kept
             (ts, 50, 50, 5, 40, 0, 1.0, 3),          # side 5: dropped
             (ts, -10, 100, 50, 30, 0, 1.0, 4),       # cropped to x=0, w=40
             (ts, 5, 5, 290, 200, 0, 1.0, 5),         # huge: train drops
             (ts, 60, 60, 40, 40, 2, 1.0, 6)]         # class 2: not Gen1
  np.save(d / f"{name}_bbox.npy", np.array(rows, OLD_BOX))
  return ev


def _assert_same_examples(got, want):
  """Two lists of converted examples are equal, array field by field."""
  assert len(got) == len(want)
  for a, b in zip(got, want):
    for k in ("events", "boxes", "labels", "track_ids"):
      np.testing.assert_array_equal(a[k], b[k])
    for k in schema.SCALAR_FIELDS:
      assert a[k] == b[k], k


def test_gen1_conversion_end_to_end(tmp_path):
  ev = _gen1_pair(tmp_path)
  exs = prophesee.convert_sequence(tmp_path / "seq_a_td.dat",
                                   tmp_path / "seq_a_bbox.npy", "gen1",
                                   split="test")
  assert len(exs) == len(LABEL_T)
  for k, (ex, t) in enumerate(zip(exs, LABEL_T)):
    schema.validate_example(ex)
    assert (ex["t_start_us"], ex["t_end_us"]) == (t - 50_000, t)
    assert ex["frame_index"] == k and ex["config"] == "gen1"
    assert (ex["height"], ex["width"], ex["town"]) == (240, 304, -1)
    sel = ev[(ev["t"] >= t - 50_000) & (ev["t"] < t)]
    np.testing.assert_array_equal(ex["events"], sel)
    np.testing.assert_array_equal(ex["labels"], [0, 1, 0, 0])
    np.testing.assert_array_equal(ex["track_ids"], [1, 2, 4, 5])
    np.testing.assert_allclose(ex["boxes"], [[10 + k, 20, 40, 30],
                                             [100, 50, 12, 30],
                                             [0, 100, 40, 30],
                                             [5, 5, 290, 200]])
  # The half-open window excludes events at t and includes those at t-50ms.
  assert not np.any(exs[0]["events"]["t"] == LABEL_T[0])
  assert np.sum(exs[0]["events"]["t"] == LABEL_T[0] - 50_000) >= 3
  train = prophesee.convert_sequence(tmp_path / "seq_a_td.dat",
                                     tmp_path / "seq_a_bbox.npy", "gen1",
                                     split="train")
  np.testing.assert_array_equal(train[0]["track_ids"], [1, 2, 4])
  rvt = prophesee.convert_sequence(tmp_path / "seq_a_td.dat",
                                   tmp_path / "seq_a_bbox.npy", "gen1",
                                   inclusive_end=True)
  t = LABEL_T[0]
  assert rvt[0]["t_end_us"] == t + 1
  np.testing.assert_array_equal(
      rvt[0]["events"], ev[(ev["t"] >= t - 50_000) & (ev["t"] <= t)])


def test_cli_writes_npz_that_reads_back(tmp_path):
  src = tmp_path / "src" / "train"
  src.mkdir(parents=True)
  _gen1_pair(src, "seq_a", seed=1)
  _gen1_pair(src, "seq_b", seed=2)
  out = tmp_path / "out"
  assert prophesee.main(["--src", str(tmp_path / "src"), "--out", str(out),
                         "--dataset", "gen1"]) == 0
  files = sorted((out / "train").glob("*.npz"))
  assert [f.name for f in files] == ["seq_a.npz", "seq_b.npz"]
  back, names = prophesee.read_sequence_npz(files[0])
  assert names == ("car", "pedestrian")
  direct = prophesee.convert_sequence(src / "seq_a_td.dat",
                                      src / "seq_a_bbox.npy", "gen1",
                                      split="train")
  _assert_same_examples(back, direct)


def test_missing_box_file_is_an_error(tmp_path):
  _gen1_pair(tmp_path)
  (tmp_path / "seq_a_bbox.npy").unlink()
  with pytest.raises(ValueError, match="box files missing"):
    prophesee.find_pairs(tmp_path)


def test_gen4_classes_filters_and_half_resolution(tmp_path):
  rng = np.random.default_rng(3)
  n = 4000
  t = np.sort(rng.integers(0, 300_000, n))
  ev = make_events(t, rng.integers(0, 1280, n), rng.integers(0, 720, n),
                   rng.integers(0, 2, n))
  evio.write_dat(tmp_path / "m_td.dat", ev, 1280, 720)
  new = np.dtype([("t" if a == "ts" else
                   "class_confidence" if a == "confidence" else a,
                   OLD_BOX[a].str) for a in OLD_BOX.names])
  rows = [(200_000, 100, 100, 80, 60, 2, 0.9, 1),   # car
          (200_000, 300, 100, 4, 60, 0, 0.9, 2),    # w < 5: conservative
          (200_000, 400, 100, 30, 60, 3, 0.9, 3),   # truck: class > 2
          (200_000, 1250, 700, 80, 60, 1, 0.9, 4)]  # cropped to 30 x 20
  np.save(tmp_path / "m_bbox.npy", np.array(rows, new))
  full = prophesee.convert_sequence(tmp_path / "m_td.dat",
                                    tmp_path / "m_bbox.npy", "gen4")
  (ex,) = full
  np.testing.assert_array_equal(ex["labels"], [2, 1])
  np.testing.assert_allclose(ex["boxes"], [[100, 100, 80, 60],
                                           [1250, 700, 30, 20]])
  (half,) = prophesee.convert_sequence(tmp_path / "m_td.dat",
                                       tmp_path / "m_bbox.npy", "gen4",
                                       downsample=True)
  assert (half["height"], half["width"]) == (360, 640)
  np.testing.assert_allclose(half["boxes"], ex["boxes"] / 2)
  src = ex["events"]
  odd = src[(src["x"] % 2 == 1) & (src["y"] % 2 == 1)]
  np.testing.assert_array_equal(half["events"]["x"], odd["x"] // 2)
  np.testing.assert_array_equal(half["events"]["y"], odd["y"] // 2)
  np.testing.assert_array_equal(half["events"]["t"], odd["t"])
  (pool,) = prophesee.convert_sequence(tmp_path / "m_td.dat",
                                       tmp_path / "m_bbox.npy", "gen4",
                                       downsample=True,
                                       downsample_mode="pool")
  np.testing.assert_array_equal(pool["events"]["x"], src["x"] // 2)
  custom = prophesee.GEN4.replace(class_names=("vehicle",),
                                  class_map={2: 0, 3: 0})
  (cx,) = prophesee.convert_sequence(tmp_path / "m_td.dat",
                                     tmp_path / "m_bbox.npy", custom)
  np.testing.assert_array_equal(cx["track_ids"], [1, 3])


def test_rvt_label_times():
  # 60 Hz labels starting at 50 ms: base period 6 x 16 667 ~ 100 ms.
  t = (50_000 + np.round(np.arange(60) * 1e6 / 60)).astype(np.int64)
  kept = prophesee.rvt_label_times(t, prophesee.GEN4)
  assert kept[0] == t[t >= 100_000][0]
  np.testing.assert_allclose(np.diff(kept), 100_000, atol=2)
  g1 = np.arange(0, 2_000_001, 50_000)
  np.testing.assert_array_equal(
      prophesee.rvt_label_times(g1, prophesee.GEN1),
      np.arange(100_000, 2_000_001, 250_000))


@pytest.mark.parametrize("fmt,suffix,kw", [
    ("evt2", "_td.raw", {}), ("evt3", "_td.raw", {}),
    ("hdf5", "_td.h5", {"layout": "plain"}),
    ("aedat4", "_td.aedat4", {"compression": "lz4"})])
def test_any_event_format_converts_to_the_same_examples(tmp_path, fmt, suffix,
                                                        kw):
  ev = _gen1_pair(tmp_path)
  other = tmp_path / "other"
  other.mkdir()
  evio.write_events(other / f"seq_a{suffix}", ev, 304, 240, fmt, **kw)
  (other / "seq_a_bbox.npy").write_bytes(
      (tmp_path / "seq_a_bbox.npy").read_bytes())
  assert prophesee.find_pairs(other) == [(other / f"seq_a{suffix}",
                                          other / "seq_a_bbox.npy")]
  for opts in ({}, {"inclusive_end": True, "frames": "all"}):
    ref = prophesee.convert_sequence(tmp_path / "seq_a_td.dat",
                                     tmp_path / "seq_a_bbox.npy", "gen1",
                                     **opts)
    got = prophesee.convert_sequence(other / f"seq_a{suffix}",
                                     other / "seq_a_bbox.npy", "gen1",
                                     **opts)
    assert len(ref) == len(LABEL_T)
    _assert_same_examples(got, ref)


def test_one_recording_in_two_formats_is_an_error(tmp_path):
  ev = _gen1_pair(tmp_path)
  evio.write_events(tmp_path / "seq_a_td.raw", ev, 304, 240, "evt3")
  with pytest.raises(ValueError, match="one recording in two event files"):
    prophesee.find_pairs(tmp_path)
  with pytest.raises(ValueError, match="for DAT files"):
    prophesee.convert_sequence(tmp_path / "seq_a_td.raw",
                               tmp_path / "seq_a_bbox.npy", "gen1",
                               repair="clip_time")
