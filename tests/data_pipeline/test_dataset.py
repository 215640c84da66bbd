"""The smoke preset built end to end with the real world and simulator.

One module-scoped build of `python -m data_pipeline.generate --preset=smoke
--configs=all` (into a temporary data dir) serves every test here.
"""

import os

import numpy as np
import pytest

from data_pipeline import generate
from data_pipeline import layout
from data_pipeline import presets
from data_pipeline import reader
from data_pipeline import schema
from data_pipeline import stats
from data_pipeline import visualize
from evdg.core import sensors

SMOKE = presets.get("smoke")


@pytest.fixture(scope="module")
def smoke_dir(smoke_kept_all):
  """All 14 smoke configurations (built once per run, with kept frames,
  which leave the records as they are)."""
  return smoke_kept_all


def test_smoke_builds_all_configs_in_sequence_order(smoke_dir):
  fine, merged = [], []
  for name in sensors.ALL_CONFIGS:
    assert layout.is_built("smoke", name, smoke_dir)
    for split in presets.SPLITS:
      ds = reader.open_split("smoke", name, split, smoke_dir)
      seqs = SMOKE.sequences(split)
      assert len(ds) == len(seqs) * SMOKE.frames_per_sequence
      assert ds.sequence_ids == [layout.sequence_id("smoke", name, t, r)
                                 for t, r in seqs]
      for sid, (town, route) in zip(ds.sequence_ids, seqs):
        frames = ds.__getitems__(ds.sequence_indices(sid).tolist())
        assert [f["frame_index"] for f in frames] == list(
            range(SMOKE.frames_per_sequence))
        assert [f["t_end_us"] for f in frames] == SMOKE.label_times_us()
        for f in frames:
          schema.validate_example(f)
          assert (f["config"], f["town"], f["route"], f["sequence_id"]) == (
              name, town, route, sid)
          assert (f["height"], f["width"]) == (SMOKE.height, SMOKE.width)
          assert f["t_end_us"] - f["t_start_us"] == 50_000
          fine.append(f["fine_labels"])
          merged.append(f["labels"])
  # The real world's fine classes are stored, unmerged and all known.
  fine, merged = np.concatenate(fine), np.concatenate(merged)
  assert fine.size and fine.min() >= 0 and fine.max() < len(
      schema.FINE_CLASSES)
  np.testing.assert_array_equal(
      merged, [schema.FINE_TO_MERGED[int(c)] for c in fine])
  # No raw shards remain once packed.
  assert not os.listdir(os.path.join(smoke_dir, layout.RAW_DIRNAME,
                                     "smoke"))
  # Windows of L consecutive frames for the [B, L] sampler.
  ds = reader.open_split("smoke", "base", "train", smoke_dir)
  w = ds.windows(5)
  assert len(w) == SMOKE.frames_per_sequence - 4 and w[0] == (
      ds.sequence_ids[0], 0)


def test_frame_source_for_the_input_pipeline(smoke_dir):
  src = reader.FrameSource("smoke", "train", ["base", "e9"], smoke_dir)
  assert src.configs() == ["base", "e9"]
  sid = src.sequences("e9")[0]
  assert src.num_frames("e9", sid) == SMOKE.frames_per_sequence
  f = src.frame("e9", sid, 3)
  assert (f["config"], f["frame_index"]) == ("e9", 3)
  with pytest.raises(ValueError, match="not opened"):
    src.sequences("e1")


def test_frame_cache_returns_the_stored_frames_read_only(smoke_dir):
  plain = reader.FrameSource("smoke", "train", ["base"], smoke_dir)
  cached = reader.FrameSource("smoke", "train", ["base"], smoke_dir,
                              cache_mb=64)
  sid = plain.sequences("base")[0]
  first = cached.frame("base", sid, 2)
  assert cached.frame("base", sid, 2) is first  # the second read is a hit
  want = plain.frame("base", sid, 2)
  for k in ("events", "boxes", "labels", "track_ids", "fine_labels"):
    np.testing.assert_array_equal(first[k], want[k])
  assert first["frame_index"] == want["frame_index"] == 2
  with pytest.raises(ValueError, match="read-only"):
    first["events"]["x"][0] = 1
  assert plain.frame("base", sid, 2)["events"].flags.writeable
  # A budget smaller than one frame keeps nothing and still reads.
  tiny = reader.FrameSource("smoke", "train", ["base"], smoke_dir,
                            cache_mb=1e-6)
  np.testing.assert_array_equal(tiny.frame("base", sid, 2)["events"],
                                want["events"])
  assert (tiny.cached_frames, cached.cached_frames) == (0, 1)
  with pytest.raises(ValueError, match="cache_mb"):
    reader.FrameSource("smoke", "train", ["base"], smoke_dir, cache_mb=-1)
  # `data.cache_mb` reaches the splits a run opens.
  from configs import joint  # pylint: disable=g-import-not-at-top
  from data_pipeline import sources  # pylint: disable=g-import-not-at-top
  c = joint.get_config("smoke")
  c.data.data_dir, c.data.cache_mb = smoke_dir, 8.0
  src = sources.from_config(c).split("train", ["base"])
  src.frame("base", sid, 0)
  assert src.cached_frames == 1


def test_same_seed_same_numbers(smoke_dir):
  """Generating a sequence again gives exactly the stored examples."""
  town, route = SMOKE.sequences("test")[0]
  again = generate.produce_group(SMOKE, town, route, [sensors.get("e1")])
  ds = reader.open_split("smoke", "e1", "test", smoke_dir)
  for a, b in zip(again["e1"], ds.__getitems__(range(len(ds)))):
    np.testing.assert_array_equal(a["events"], b["events"])
    np.testing.assert_array_equal(a["boxes"], b["boxes"])
    np.testing.assert_array_equal(a["track_ids"], b["track_ids"])
    np.testing.assert_array_equal(a["fine_labels"], b["fine_labels"])


def test_paper_premise_on_smoke(smoke_dir):
  st = stats.dataset_stats("smoke", "all", "train", smoke_dir)
  ev = {n: s["events_per_window"]["mean"] for n, s in st["configs"].items()}
  assert ev["base"] > 0
  # Lower threshold -> more events (0.25 > 0.5 > 0.75 > 1.0).
  assert ev["e1"] > ev["base"] > ev["e2"] > ev["e3"]
  # Longer refractory -> fewer events (0.01 < 10 < 25 < 50 ms).
  assert ev["base"] > ev["e4"] > ev["e5"] > ev["e6"]
  # Wider FoV -> smaller boxes: the same vehicle at the same frame shrinks
  # by f_fov / f_90 exactly (a pinhole about the same centre).
  assert all(s["box_size_px"]["n"] > 0 for s in st["fov"].values())
  scale = {float(f): s["scale_vs_90"] for f, s in st["fov"].items()
           if "scale_vs_90" in s}
  assert sorted(scale) == [45.0, 65.0, 130.0, 135.0, 160.0]
  for fov, sc in scale.items():
    if fov != 160.0:  # at 160 deg the smoke boxes may all touch the border
      assert sc["matched"] > 0, fov
    if sc["matched"]:
      assert sc["median"] == pytest.approx(sc["pinhole"], rel=0.02), fov
      assert (sc["median"] < 1) == (fov > 90), fov


def test_boxes_sit_on_the_vehicles(smoke_dir):
  """Each stored box contains its vehicle's pixels in the ID buffer."""
  from data_pipeline import world  # pylint: disable=g-import-not-at-top
  checked = 0
  for name in ("base", "e7", "e9"):
    ds = reader.open_split("smoke", name, "train", smoke_dir)
    for i in (0, len(ds) - 1):
      ex = ds[i]
      inst = visualize.render_instance(SMOKE, ex, sensors.get(name).fov_deg,
                                       world)
      for (x, y, w, h), tid in zip(ex["boxes"], ex["track_ids"]):
        ys, xs = np.nonzero(inst == tid)
        assert xs.size > 0, (name, i, tid)
        # The visible pixels lie inside the (projected 3D) box.
        assert xs.min() >= np.floor(x) - 1 and xs.max() <= np.ceil(x + w)
        assert ys.min() >= np.floor(y) - 1 and ys.max() <= np.ceil(y + h)
        checked += 1
  assert checked > 0


def test_visualize_writes_figure2(smoke_dir, tmp_path):
  out = tmp_path / "fig2.png"
  assert visualize.main(["--preset=smoke", "--configs=base,e9",
                         "--split=train", "--frame=9", f"--out={out}",
                         f"--data_dir={smoke_dir}"]) == 0
  import matplotlib.image  # pylint: disable=g-import-not-at-top
  img = matplotlib.image.imread(str(out))
  assert img.ndim == 3 and img.shape[0] > 100 and img.shape[1] > 200
  with pytest.raises(SystemExit):
    visualize.main(["--preset=smoke", "--frame=99", f"--out={out}",
                    f"--data_dir={smoke_dir}"])


def test_a_split_built_alone_equals_the_full_builds(smoke_dir, tmp_path):
  """`--splits=test` builds e12's test split only, with the records of the
  full build's; asking for validation later rebuilds e12 with both, the
  test split unchanged (real world and simulator)."""
  d, quiet = str(tmp_path), lambda _: None
  assert generate.main(["--preset=smoke", "--configs=e12", "--splits=test",
                        f"--data_dir={d}", "--no_progress"]) == 0
  full = stats.split_checksums("smoke", "e12", smoke_dir)["e12"]
  assert stats.split_checksums("smoke", "e12", d, log=quiet) == {
      "e12": {"test": full["test"]}}
  s = generate.run("smoke", {"e12": "validation"}, d, progress=False,
                   log=quiet)
  assert s["rebuilt"] == ["e12"]
  assert stats.split_checksums("smoke", "e12", d, log=quiet) == {
      "e12": {"validation": full["validation"], "test": full["test"]}}


def test_reading_a_never_built_dataset_names_the_command(tmp_path):
  with pytest.raises(reader.DatasetNotBuiltError) as e:
    reader.open_split("smoke", "e3", "train", str(tmp_path))
  msg = str(e.value)
  assert "not built" in msg
  assert f"python -m data_pipeline.generate --preset=smoke --configs=e3 " \
         f"--data_dir={tmp_path}" in msg
  with pytest.raises(ValueError, match="unknown split"):
    reader.open_split("smoke", "e3", "dev", str(tmp_path))
  with pytest.raises(ValueError, match="unknown preset"):
    reader.open_split("tiny", "e3", "train", str(tmp_path))
