"""Tests of data_pipeline.rvt_source (`data.source=rvt`): RVT's
preprocessed histograms served to the sampler as stored, and the errors of
a wrong config or a damaged file. Training on it: test_real_data_training.
"""

import numpy as np
import pytest

from data_pipeline import rvt_format
from data_pipeline import rvt_source
from data_pipeline import sources
from evdg.core import errors
from evdg.data import input_pipeline
from evdg.data import model_input
from evdg.events import io as evio
from tests import real_data
from tests.real_data import HEIGHT, WIDTH, rvt_config


@pytest.fixture(scope="module")
def rvt_dir(tmp_path_factory):
  root = tmp_path_factory.mktemp("rvt")
  return root, real_data.write_dataset(root)


def test_sampler_feeds_the_stored_histograms_exactly(rvt_dir):
  root, stored = rvt_dir
  c = rvt_config(root)
  sources.validate(c)
  data = sources.from_config(c)
  assert not data.names_are_sensors
  assert data.frame_size() == (HEIGHT, WIDTH)
  assert data.window_us() == 50_000  # the representation's dt
  src = data.split("train", ["gen1"])
  assert src.sequences("gen1") == ["train_seq0", "train_seq1"]
  assert data.split("validation", ["gen1"]).sequences("gen1") == [
      "val_seq0", "val_seq1"]  # RVT's val/ is the validation split
  sampler = input_pipeline.MixtureSampler(src, ["gen1"], [1.0], 2, 3,
                                          "mixed", seed=0)
  batches = input_pipeline.BatchIterator(src, sampler, max_boxes=4)
  for _ in range(3):
    slots, batch = next(batches)
    assert "events" not in batch
    assert batch["histograms"].shape == (2, 3, 20, HEIGHT, WIDTH)
    assert batch["histograms"].dtype == np.uint8
    for b, s in enumerate(slots):
      hist, frame_repr = stored[s.sequence_id]
      np.testing.assert_array_equal(
          batch["histograms"][b], hist[frame_repr[s.start:s.start + 3]])
    np.testing.assert_array_equal(batch["window_us"], 50_000)
    x = model_input.event_histograms(batch, height=HEIGHT, width=WIDTH,
                                     n_bins=10, clip=10, binning="window")
    np.testing.assert_array_equal(
        np.asarray(x), np.moveaxis(batch["histograms"], 2, -1))
  f = src.frame("gen1", "train_seq0", 2)
  assert f["t_end_us"] - f["t_start_us"] == 50_000
  assert f["repr_t_us"] == 1_000_000 + 50_000 * 6
  assert f["config"] == "gen1" and f["frame_index"] == 2
  with pytest.raises(ValueError, match="n_bins=5"):
    model_input.event_histograms(batch, height=HEIGHT, width=WIDTH,
                                 n_bins=5, clip=10, binning="window")


def test_config_problems_are_named(rvt_dir):
  root, _ = rvt_dir
  cases = [
      (dict(rvt_dir=""), "data.rvt_dir must name"),
      (dict(n_bins=5), r"data.n_bins=5 but data.rvt_repr"),
      (dict(rvt_repr="histo"), "not an RVT stacked-histogram folder"),
  ]
  for data, message in cases:
    with pytest.raises(errors.ConfigError, match=message):
      sources.validate(rvt_config(root, **data))
  c = rvt_config(root)
  c.mixture.names = "base"
  with pytest.raises(errors.ConfigError, match="gen1 or 1mpx"):
    sources.validate(c)
  # Files that disagree with the config: channels, trained size, classes.
  dirs = rvt_source.sequence_dirs(root, "test")
  with pytest.raises(errors.ConfigError, match=r"20 channels per histogram, data.n_bins=5 "):
    rvt_source.RVTSplit(dirs, "gen1", n_bins=5)
  with pytest.raises(errors.DataFileError, match="64x96 px where the run "
                     "uses 32x32"):
    rvt_source.RVTSplit(dirs, "gen1", size=(32, 32))
  with pytest.raises(errors.ConfigError, match="num_classes=1"):
    rvt_source.RVTSplit(dirs, "gen1", num_classes=1)


def test_missing_and_damaged_files_name_themselves(tmp_path, monkeypatch):
  hist = np.ones((2, 20, 8, 8), np.uint8)
  seq = rvt_format.write_rvt_sequence(
      tmp_path / "test" / "seq", hist, [50_000, 100_000], [1],
      [np.zeros(0, evio.BBOX_DTYPE)])
  with pytest.raises(errors.DataFileError, match=r"no RVT sequences .*val"):
    rvt_source.sequence_dirs(tmp_path, "validation")
  (h5,) = seq.rglob("*.h5")
  # Without the blosc filter (no hdf5plugin): the fix is named.
  monkeypatch.setattr(rvt_format, "blosc_available", lambda: False)
  with pytest.raises(errors.DataFileError,
                     match=rf"^{h5}: compressed with blosc.*pip install "
                           "hdf5plugin"):
    rvt_source.RVTSplit([seq], "gen1")
  monkeypatch.undo()
  # Truncated, then missing.
  good = h5.read_bytes()
  h5.write_bytes(good[:300])
  with pytest.raises(errors.DataFileError,
                     match=rf"^{h5}: unreadable HDF5 file"):
    rvt_source.RVTSplit([seq], "gen1")
  h5.unlink()
  with pytest.raises(errors.DataFileError, match=r"none of .*"
                     "event_representations.h5"):
    rvt_source.RVTSplit([seq], "gen1")
  h5.write_bytes(good)
  (seq / "labels_v2" / "labels.npz").write_bytes(b"not a zip")
  with pytest.raises(errors.DataFileError, match=r"labels.npz: unreadable"):
    rvt_format.RVTSequence(seq)
