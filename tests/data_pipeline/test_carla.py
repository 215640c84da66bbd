"""Tests of data_pipeline.carla_collect on generated records (no CARLA)."""

import importlib.util
import json

import numpy as np
import pytest

from data_pipeline import carla_collect as cc
from data_pipeline import schema
from evdg.core import sensors
from evdg.events import io as evio
from evdg.events.types import make_events

W, H = 128, 72


def test_blueprint_attributes_follow_the_paper_configs():
  a = cc.dvs_blueprint_attributes("e6", 1280, 720)
  assert set(a) == {"positive_threshold", "negative_threshold",
                    "sigma_positive_threshold", "sigma_negative_threshold",
                    "refractory_period_ns", "use_log", "log_eps", "fov",
                    "image_size_x", "image_size_y"}
  assert a["refractory_period_ns"] == "50000000"
  assert float(a["positive_threshold"]) == 0.5 and a["fov"] == "90.0"
  assert cc.dvs_blueprint_attributes("base", 8, 8)["refractory_period_ns"] \
      == str(sensors.get("base").refractory_ns) == "10000"
  e13 = cc.dvs_blueprint_attributes("e13", 8, 8)
  assert (float(e13["positive_threshold"]),
          float(e13["negative_threshold"])) == (0.3, 0.9)


def test_instance_segmentation_boxes_and_depth():
  seg = np.zeros((H, W, 4), np.uint8)
  seg[10:30, 5:45, 2] = 14    # car tag ...
  seg[10:30, 5:45, 1] = 3     # ... instance 3
  seg[40:60, 70:100, 2] = 16  # bus, instance 300 = 44 + 256
  seg[40:60, 70:100, 1] = 44
  seg[40:60, 70:100, 0] = 1
  seg[0:5, 0:5, 2] = 12       # pedestrian: not a vehicle
  seg[0:5, 0:5, 1] = 9
  seg[70, 120, 2], seg[70, 120, 1] = 15, 5  # a 1-pixel truck: too small
  boxes, fine, ids = cc.boxes_from_instance_seg(seg)
  np.testing.assert_array_equal(ids, [3, 300])
  np.testing.assert_array_equal(fine, [0, 1])
  np.testing.assert_allclose(boxes, [[5, 10, 40, 20], [70, 40, 30, 20]])
  depth_raw = np.zeros((H, W, 4), np.uint8)
  depth_raw[..., 2] = 255     # R only: 255 / (2^24 - 1) * 1000 m
  depth_raw[40:60, 70:100, 0] = 255  # the bus is far away
  depth = cc.decode_carla_depth(depth_raw)
  np.testing.assert_allclose(depth[0, 0], 255 / (2**24 - 1) * 1000,
                             rtol=1e-6)
  _, _, near = cc.boxes_from_instance_seg(seg, depth, max_depth_m=100.0)
  np.testing.assert_array_equal(near, [3])


def _records(n=3000, seed=0, t0_ns=7_000_123_000):
  rng = np.random.default_rng(seed)
  t_ns = t0_ns + np.sort(rng.integers(0, 300_000_000, n))
  ev = make_events(t_ns // 1000, rng.integers(0, W, n),
                   rng.integers(0, H, n), rng.integers(0, 2, n))
  return ev, t_ns


def test_records_to_examples_windows_and_boxes():
  t0 = 7_000_123_000
  ev, t_ns = _records(t0_ns=t0)
  raw = evio.encode_carla_dvs(ev, t_ns=t_ns)
  label_ns = t0 + np.array([50, 100, 150, 200, 250]) * 1_000_000
  big = ([[10, 10, 40, 30], [0, 0, 8, 1.5]], [2, 0], [11, 12])
  frames = [big] * 5
  exs = cc.records_to_examples(raw, label_ns, frames, config="e6", town=3,
                               route=4, width=W, height=H, t_origin_ns=t0)
  rel = (t_ns - t0) // 1000
  for k, ex in enumerate(exs):
    schema.validate_example(ex)
    t = (k + 1) * 50_000
    assert (ex["t_start_us"], ex["t_end_us"]) == (t - 50_000, t)
    sel = (rel >= t - 50_000) & (rel < t)
    np.testing.assert_array_equal(ex["events"]["t"], rel[sel])
    np.testing.assert_array_equal(ex["events"]["x"], ev["x"][sel])
    # The paper filter scaled to 72 rows (side 2, diagonal 6) drops the
    # 8 x 1.5 box; truck -> vehicle (0).
    np.testing.assert_array_equal(ex["labels"], [0])
    np.testing.assert_array_equal(ex["track_ids"], [11])
    np.testing.assert_array_equal(ex["fine_labels"], [2])  # a truck
    assert ex["sequence_id"] == "carla/town3/route4/e6"
  assert sum(len(ex["events"]) for ex in exs) == np.sum(rel < 250_000)
  with pytest.raises(ValueError, match="outside|width"):
    cc.records_to_examples(raw, label_ns, frames, config="e6", town=0,
                           route=0, width=W // 2, height=H, t_origin_ns=t0)
  with pytest.raises(ValueError, match="13-byte"):
    cc.records_to_examples(raw[:-1], label_ns, frames, config="e6", town=0,
                           route=0, width=W, height=H, t_origin_ns=t0)


def test_recording_folder_round_trip(tmp_path):
  t0 = 1_000_000_000
  configs = ["base", "e7"]  # two FoVs: 90 and 45 degrees
  for i, c in enumerate(configs):
    ev, t_ns = _records(seed=i, t0_ns=t0)
    (tmp_path / f"dvs_{c}.bin").write_bytes(
        evio.encode_carla_dvs(ev, t_ns=t_ns))
  label_ns = t0 + np.array([50, 100]) * 1_000_000
  for fov, w in ((90.0, 40), (45.0, 60)):
    frames = [([[1, 1, w, 30]], [0], [5]), ([], [], [])]
    cc.write_label_file(tmp_path / f"labels_fov{fov:g}.npz", label_ns,
                        frames)
  cc.write_meta(tmp_path, town=2, route=1, width=W, height=H,
                configs=configs, tick_s=0.005, label_period_s=0.05,
                t_origin_ns=t0)
  meta = json.loads((tmp_path / "meta.json").read_text())
  assert meta["configs"]["e7"]["fov"] == "45.0"
  out = cc.convert_recording(tmp_path)
  assert set(out) == set(configs)
  np.testing.assert_allclose(out["base"][0]["boxes"], [[1, 1, 40, 30]])
  np.testing.assert_allclose(out["e7"][0]["boxes"], [[1, 1, 60, 30]])
  assert out["e7"][1]["boxes"].shape == (0, 4)
  assert out["e7"][0]["config"] == "e7" and out["e7"][0]["town"] == 2
  with pytest.raises(ValueError, match="not recorded"):
    cc.convert_recording(tmp_path, ["e3"])


@pytest.mark.skipif(importlib.util.find_spec("carla") is not None,
                    reason="carla is installed")
def test_collect_without_carla_explains(tmp_path):
  with pytest.raises(ImportError, match="CARLA Python client"):
    cc.collect(tmp_path / "rec")
  assert not (tmp_path / "rec").exists()


def test_collect_records_a_route_with_a_fake_client(tmp_path, monkeypatch):
  """`collect` against tests/data_pipeline/fake_carla.py: the folder it
  writes converts back, and the client is left as it was found."""
  from tests.data_pipeline import fake_carla  # pylint: disable=g-import-not-at-top
  monkeypatch.setattr(cc, "_import_carla", lambda: fake_carla)
  rec = cc.collect(tmp_path / "rec", configs=["base", "e7"], width=32,
                   height=16, num_labels=3, label_every=2, save_rgb=True,
                   timeout_s=1.0)
  world = fake_carla.Client.worlds[-1]
  assert all(a.destroyed for a in world.actors) and len(world.actors) == 9
  assert not world.settings.synchronous_mode  # original settings back
  meta = json.loads((rec / "meta.json").read_text())
  assert meta["tick_s"] == 0.005 and meta["label_period_s"] == 0.01
  assert sorted(p.name for p in (rec / "rgb_fov45").iterdir()) == [
      "00000.npy", "00001.npy", "00002.npy"]
  out = cc.convert_recording(rec)
  assert set(out) == {"base", "e7"}
  for name, examples in out.items():
    assert [e["frame_index"] for e in examples] == [0, 1, 2]
    # The vehicle's visible pixels, 12 x 4 px, moving right 1 px per tick:
    # label steps 2, 4, 6 are frames 3, 5, 7.
    np.testing.assert_allclose(
        np.concatenate([e["boxes"] for e in examples]),
        [[5, 2, 12, 4], [7, 2, 12, 4], [9, 2, 12, 4]])
    assert sum(len(e["events"]) for e in examples) > 0, name
