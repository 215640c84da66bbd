"""Tests of data_pipeline.rvt_format (RVT's preprocessed layout)."""

import numpy as np
import pytest

from data_pipeline import rvt_format
from evdg.events import io as evio


def _boxes(t, rows):
  b = np.zeros(len(rows), evio.BBOX_DTYPE)
  for i, (x, y, w, h, c, tr) in enumerate(rows):
    b[i] = (t, x, y, w, h, c, tr, 0.5 + 0.1 * i)
  return b


def _write(tmp_path, downsampled=False):
  rng = np.random.default_rng(0)
  hist = rng.integers(0, 11, (5, 20, 12, 16)).astype(np.uint8)
  repr_t = np.arange(1, 6, dtype=np.int64) * 50_000
  frames = [_boxes(100_000, [(1, 2, 3, 4, 0, 7), (-2, 5, 6, 20, 1, 8)]),
            np.zeros(0, evio.BBOX_DTYPE),
            _boxes(250_000, [(3, 3, 5, 5, 2, 9)])]
  seq = rvt_format.write_rvt_sequence(
      tmp_path / "test" / "seq0", hist, repr_t, [1, 3, 4], frames,
      downsampled=downsampled)
  return seq, hist, frames


def test_round_trip(tmp_path):
  seq_dir, hist, frames = _write(tmp_path)
  seq = rvt_format.RVTSequence(seq_dir)
  assert len(seq) == 3
  assert (seq.height, seq.width, seq.channels) == (12, 16, 20)
  f0, f1, f2 = list(seq)
  np.testing.assert_array_equal(f0["histogram"], hist[1])
  assert f0["histogram"].dtype == np.uint8
  np.testing.assert_allclose(f0["boxes"], [[1, 2, 3, 4], [-2, 5, 6, 20]])
  np.testing.assert_array_equal(f0["labels"], [0, 1])
  np.testing.assert_array_equal(f0["track_ids"], [7, 8])
  np.testing.assert_allclose(f0["scores"], [0.5, 0.6])
  assert (f0["t_us"], f0["repr_index"], f0["repr_t_us"]) == (
      100_000, 1, 100_000)
  assert f1["boxes"].shape == (0, 4) and f1["t_us"] == 200_000
  np.testing.assert_array_equal(f2["histogram"], hist[4])
  assert f2["labels"].tolist() == [2]
  clamped = rvt_format.RVTSequence(seq_dir, clamp_boxes=True).frame(0)
  np.testing.assert_allclose(clamped["boxes"], [[1, 2, 3, 4], [0, 5, 4, 7]])
  assert rvt_format.list_sequences(tmp_path / "test") == [seq_dir]
  with pytest.raises(IndexError):
    seq.frame(3)


def test_ds2_name_and_compression(tmp_path):
  seq_dir, hist, _ = _write(tmp_path, downsampled=True)
  h5 = (seq_dir / "event_representations_v2" / rvt_format.DEFAULT_REPR /
        rvt_format.H5_NAMES[1])
  assert h5.is_file()
  import h5py  # pylint: disable=g-import-not-at-top
  with h5py.File(h5, "r") as f:
    assert f["data"].chunks == (1, 20, 12, 16)
    plist = f["data"].id.get_create_plist()
    filters = [plist.get_filter(i)[0] for i in range(plist.get_nfilters())]
    assert 32001 in filters  # the registered blosc filter id
  with pytest.raises(ValueError, match="none of"):
    rvt_format.RVTSequence(seq_dir, downsampled=False)
  seq = rvt_format.RVTSequence(seq_dir)
  np.testing.assert_array_equal(seq.histograms([0, 2]), hist[[0, 2]])


def test_inconsistent_layout_raises(tmp_path):
  seq_dir, _, _ = _write(tmp_path)
  rdir = seq_dir / "event_representations_v2" / rvt_format.DEFAULT_REPR
  np.save(rdir / "objframe_idx_2_repr_idx.npy", np.array([1, 3, 9]))
  with pytest.raises(ValueError, match="out of range"):
    rvt_format.RVTSequence(seq_dir)
  np.save(rdir / "objframe_idx_2_repr_idx.npy", np.array([1, 3]))
  with pytest.raises(ValueError, match="representation indices"):
    rvt_format.RVTSequence(seq_dir)
  np.save(rdir / "objframe_idx_2_repr_idx.npy", np.array([1, 3, 4]))
  np.save(seq_dir / "labels_v2" / "timestamps_us.npy",
          np.array([100_000, 200_000, 260_000]))
  with pytest.raises(ValueError, match="label frame 2 holds boxes"):
    rvt_format.RVTSequence(seq_dir)
