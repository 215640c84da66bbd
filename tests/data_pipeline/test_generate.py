"""Generation driver: arguments, windows, render reuse, atomic shards, resume.

Uses the fake world/simulator of `fakes.py` (milliseconds); the real world and
simulator are exercised by test_dataset.py on the smoke preset.
"""

import dataclasses
import json
import os

import numpy as np
import pytest

from data_pipeline import generate
from data_pipeline import layout
from data_pipeline import presets
from data_pipeline import reader
from data_pipeline import schema
from evdg.core import sensors
from evdg.events.types import EVENT_DTYPE
from tests.data_pipeline import fakes

SMOKE = presets.get("smoke")


def _run(data_dir, configs, world=None, **kw):
  return generate.run("smoke", configs, str(data_dir), progress=False,
                      world=world or fakes.World(),
                      simulator=fakes.simulator, **kw)


def _read_all(data_dir, configs):
  out = {}
  for c in configs:
    for split in presets.SPLITS:
      ds = reader.open_split("smoke", c, split, str(data_dir))
      out[(c, split)] = [ds[i] for i in range(len(ds))]
  return out


def _assert_examples_equal(a, b):
  assert a.keys() == b.keys()
  for key in a:
    assert len(a[key]) == len(b[key]), key
    for x, y in zip(a[key], b[key]):
      for k in schema.SCALAR_FIELDS:
        assert x[k] == y[k], (key, k)
      np.testing.assert_array_equal(x["events"], y["events"])
      np.testing.assert_array_equal(x["boxes"], y["boxes"])
      np.testing.assert_array_equal(x["labels"], y["labels"])
      np.testing.assert_array_equal(x["track_ids"], y["track_ids"])
      np.testing.assert_array_equal(x["fine_labels"], y["fine_labels"])


@pytest.mark.parametrize("argv, message", [
    (["--preset=huge"], "unknown preset 'huge'"),
    (["--preset=smoke", "--configs=e14"], "unknown sensor configuration"),
    (["--preset=smoke", "--configs="], "comma-separated"),
    (["--preset=smoke", "--splits=dev"], "unknown split(s) 'dev'"),
    (["--preset=smoke", "--splits=train,,test"], "comma-separated split"),
])
def test_cli_bad_arguments(argv, message, capsys):
  with pytest.raises(SystemExit) as e:
    generate.main(argv)
  assert e.value.code == 2
  assert message in capsys.readouterr().err


def test_small_and_small_many_take_the_first_clear_routes_of_each_town():
  """small_many: per town the first <= 6 of routes 0..11 whose weather, as
  the world draws it, is neither fog nor night; small: the same in its
  validation towns, the first 12 such route seeds in its training towns and
  the first 24 in its test towns. small_many has small_driving's sensor and
  rates, small the standing camera at 1/8."""
  from data_pipeline import world  # pylint: disable=g-import-not-at-top
  many, small = presets.get("small_many"), presets.get("small")
  driving = presets.get("small_driving")
  for town in range(13):
    # Weather of the seeds up to the last one small uses (each Scene costs
    # ~50 ms to draw).
    last = max(12, max(small.routes[town]) + 1)
    kinds = [world.Scene.create(town, r, duration_s=0.5).weather.kind
             for r in range(last)]
    ok = [r for r, k in enumerate(kinds) if k not in ("fog", "night")]
    assert many.routes[town] == tuple(r for r in ok if r < 12)[:6], town
    want = (tuple(ok[:12]) if town in small.towns["train"] else
            tuple(ok[:presets.SMALL_TEST_ROUTES_PER_TOWN])
            if town in small.towns["test"] else many.routes[town])
    assert small.routes[town] == want, town
  assert [len(many.sequences(s)) for s in presets.SPLITS] == [52, 12, 12]
  assert [len(small.sequences(s)) for s in presets.SPLITS] == [108, 12, 48]
  # The test split holds 1.7.0's 12 test scenes and 36 more.
  assert set(many.sequences("test")) < set(small.sequences("test"))
  assert small.sequences("validation") == many.sequences("validation")
  for p in (many, small):
    assert p.frames_per_sequence == 10
  for field in ("height", "width", "render_hz", "sensor_scale", "towns",
                "ego_speed", "parking"):
    assert getattr(many, field) == getattr(driving, field), field
  # The standing camera: the same 360x640 sensor array, binned by 4.
  assert (small.height, small.width, small.sensor_scale) == (90, 160, 4)
  assert (small.sensor_height, small.sensor_width) == (
      driving.sensor_height, driving.sensor_width)
  assert small.ego_speed == (0.0, 0.0) and small.parking is False
  assert driving.ego_speed == (6.0, 13.0) and driving.parking is True


def test_presets_are_valid_and_split_by_town():
  for p in presets.PRESETS.values():
    towns = [set(p.towns[s]) for s in presets.SPLITS]
    assert not (towns[0] & towns[1] or towns[0] & towns[2]
                or towns[1] & towns[2])
    assert p.label_times_us()[0] == p.label_period_us
  paper = presets.get("paper")
  assert (paper.height, paper.width) == (720, 1280)
  assert [len(paper.towns[s]) for s in presets.SPLITS] == [9, 2, 2]
  assert paper.num_sequences() == 13 * 12 and paper.frames_per_sequence == 500
  assert paper.render_hz == 200 and paper.label_hz == 20
  every = {t: (0,) for t in range(13)}
  with pytest.raises(ValueError, match="multiple of label_hz"):
    presets.Preset(name="x", height=9, width=16, towns=presets.PAPER_TOWNS,
                   routes=every, duration_s=1.0, render_hz=30)
  with pytest.raises(ValueError, match="subset"):
    presets.Preset(name="x", height=9, width=16,
                   towns={"train": (9,), "validation": (10,), "test": (11,)},
                   routes={9: (0,), 10: (0,), 11: (0,)}, duration_s=1.0)
  with pytest.raises(ValueError, match="routes must name exactly"):
    presets.Preset(name="x", height=9, width=16, towns=presets.PAPER_TOWNS,
                   routes={0: (0,)}, duration_s=1.0)


def test_windows_partition_the_event_stream():
  """Windows are [t_end - 50 ms, t_end) at each label frame; together they
  hold exactly the events of one uninterrupted simulation in [0, T)."""
  world = fakes.World()
  sc = sensors.get("e1")
  got = generate.produce_group(SMOKE, 0, 0, [sc], world=world,
                               simulator=fakes.simulator)["e1"]
  assert [e["frame_index"] for e in got] == list(range(10))
  assert [e["t_end_us"] for e in got] == SMOKE.label_times_us()
  for e in got:
    assert e["t_end_us"] - e["t_start_us"] == 50_000
    schema.validate_example(e)
  # Oracle: the whole sequence fed in one call.
  times = generate._render_times_us(SMOKE)  # pylint: disable=protected-access
  assert len(times) == SMOKE.frames_per_sequence * SMOKE.substeps + 1
  scene = fakes.Scene(0, 0)
  cam = fakes.Camera(SMOKE.width, SMOKE.height, sc.fov_deg)
  logs = [fakes.log_intensity(world.render(scene, cam, t / 1e6).gray, 1e-3)
          for t in times]
  sim = fakes.DVSSimulator(sc, SMOKE.height, SMOKE.width)
  sim.reset(logs[0], 0)
  ref = sim.step(logs[1:], times[1:])
  ref = ref[ref["t"] < times[-1]]
  cat = np.concatenate([e["events"] for e in got])
  assert len(cat) > 0
  np.testing.assert_array_equal(cat, ref)
  # Boxes: the fake's class route % 3 = 0 (car) merges into "vehicle" = 0.
  assert all(e["labels"].tolist() == [0] for e in got)


def test_renders_once_per_fov():
  world = fakes.World()
  group = [sensors.get(n) for n in ("base", "e1", "e4", "e11")]
  out = generate.produce_group(SMOKE, 0, 0, group, world=world,
                               simulator=fakes.simulator)
  assert world.renders == SMOKE.frames_per_sequence * SMOKE.substeps + 1
  assert set(out) == {"base", "e1", "e4", "e11"}
  with pytest.raises(ValueError, match="share the FoV"):
    generate.produce_group(SMOKE, 0, 0, [sensors.get("base"),
                                         sensors.get("e7")], world=world,
                           simulator=fakes.simulator)


def test_plan_groups_by_fov(tmp_path):
  units = generate.plan(SMOKE, sensors.parse_names("all"), str(tmp_path))
  # 6 distinct FoVs x 3 sequences, the 8-config 90 deg group first.
  assert len(units) == 6 * 3
  assert units[0].fov_deg == 90.0 and len(units[0].configs) == 8
  assert sorted({u.fov_deg for u in units}) == list(sensors.distinct_fovs())


def test_half_written_shard_never_reads_as_complete(tmp_path, monkeypatch):
  ex = generate.produce_group(SMOKE, 0, 0, [sensors.get("base")],
                              world=fakes.World(),
                              simulator=fakes.simulator)["base"]
  path = layout.shard_path(str(tmp_path), "smoke", "base", "train", 0, 0)

  def crash(f, **arrays):
    f.write(b"PK partial")
    raise OSError("disk full")

  monkeypatch.setattr(np, "savez", crash)
  with pytest.raises(OSError, match="disk full"):
    layout.write_shard(path, ex, {})
  assert not os.path.exists(path)
  assert generate.plan(SMOKE, ["base"], str(tmp_path))[0].configs == ("base",)
  monkeypatch.undo()
  layout.write_shard(path, ex, {})
  back = layout.read_shard(path)
  _assert_examples_equal({0: back}, {0: ex})


def test_shards_of_another_world_or_duration_are_rendered_again(tmp_path):
  ex = generate.produce_group(SMOKE, 2, 0, [sensors.get("base")],
                              world=fakes.World(),
                              simulator=fakes.simulator)["base"]
  path = layout.shard_path(str(tmp_path), "smoke", "base", "train", 2, 0)
  layout.write_shard(path, ex, {"world_version": generate.WORLD_VERSION})
  assert generate.shard_is_current(path, SMOKE)
  done = lambda: ("train", 2, 0) not in [
      (u.split, u.town, u.route)
      for u in generate.plan(SMOKE, ["base"], str(tmp_path))]
  assert done()
  longer = dataclasses.replace(SMOKE, duration_s=2 * SMOKE.duration_s)
  assert not generate.shard_is_current(path, longer)
  with np.load(path) as z:
    arrays = {k: z[k] for k in z.files}
  meta = json.loads(str(arrays["meta"]))
  arrays["meta"] = np.array(json.dumps(dict(meta, world_version=1)))
  np.savez(path, **arrays)
  assert not generate.shard_is_current(path, SMOKE)
  assert not done()
  with open(path, "wb") as f:
    f.write(b"not a zip")
  assert not generate.shard_is_current(path, SMOKE)


class _Killed(Exception):
  pass


def test_interrupted_run_resumes_to_the_same_result(tmp_path):
  configs = ["base", "e1", "e3", "e7", "e10"]
  _run(tmp_path / "full", configs)
  full = _read_all(tmp_path / "full", configs)

  # Kill after the 4th rendering pass: the 90 deg group (the larger one, so
  # first) is built
  # after 3 passes, the 45 deg group (e7, e10) has 1 of 3 sequences.
  done = []

  def kill(unit):
    done.append(unit)
    if len(done) == 4:
      raise _Killed()

  part = tmp_path / "part"
  with pytest.raises(_Killed):
    _run(part, configs, after_unit=kill)
  assert layout.is_built("smoke", "base", str(part))
  assert not layout.is_built("smoke", "e7", str(part))
  with pytest.raises(reader.DatasetNotBuiltError):
    reader.open_split("smoke", "e7", "train", str(part))
  # Leftovers of a kill mid-write must not count as complete.
  town, route = SMOKE.sequences("train")[0]
  stale = layout.shard_path(str(part / "evdg_raw"), "smoke", "e7",
                              "train", town, route) + ".tmp-999.npz"
  with open(stale, "wb") as f:
    f.write(b"garbage")
  stale_tfds = part / "evdg_dataset" / "smoke_e7" / "incomplete.XYZ_1.0.0"
  stale_tfds.mkdir(parents=True)
  world = fakes.World()
  s = _run(part, configs, world=world)
  assert s["skipped"] == ["base", "e1", "e3"] and sorted(s["built"]) == ["e10",
                                                                    "e7"]
  # Only the 2 unfinished 45 deg sequences were rendered again.
  assert world.renders == 2 * (SMOKE.frames_per_sequence * SMOKE.substeps
                               + 1)
  assert not os.path.exists(stale) and not stale_tfds.exists()
  _assert_examples_equal(_read_all(part, configs), full)
  # A third run has nothing to do.
  s = _run(part, configs)
  assert s["built"] == [] and len(s["skipped"]) == 5


def _example(**kw):
  ev = np.zeros((2,), EVENT_DTYPE)
  ev["t"], ev["x"], ev["y"], ev["p"] = [1000, 2000], [3, 4], [5, 6], [0, 1]
  args = dict(events=ev, boxes=[[1, 2, 3, 4], [5, 6, 7, 8]], labels=[0, 0],
              track_ids=[7, 9], config="base", town=1, route=2,
              sequence_id="s", frame_index=3, t_start_us=0, t_end_us=50_000,
              height=10, width=20)
  args.update(kw)
  return schema.make_example(**args)


def test_schema_fine_labels_round_trip():
  ex = _example(fine_labels=[2, 1])
  assert ex["fine_labels"].dtype == np.int32
  back = schema.from_record(schema.to_record(ex))
  for k in ("boxes", "labels", "track_ids", "fine_labels"):
    np.testing.assert_array_equal(back[k], ex[k])
    assert back[k].dtype == ex[k].dtype, k
  np.testing.assert_array_equal(back["events"], ex["events"])
  assert {k: back[k] for k in schema.SCALAR_FIELDS} == {
      k: ex[k] for k in schema.SCALAR_FIELDS}
  # Unknown by default (real data), and in records older than the field.
  np.testing.assert_array_equal(_example()["fine_labels"], [-1, -1])
  old = schema.to_record(ex)
  del old["fine_labels"]
  np.testing.assert_array_equal(schema.from_record(old)["fine_labels"],
                                [-1, -1])
  old["fine_labels"] = None  # how TFDS decodes a key the record lacks
  np.testing.assert_array_equal(schema.from_record(old)["fine_labels"],
                                [-1, -1])
  with pytest.raises(ValueError, match="fine_labels must be -1"):
    _example(fine_labels=[0, 3])
  with pytest.raises(ValueError, match="fine_labels must be -1"):
    _example(fine_labels=[-2, 0])
  with pytest.raises(ValueError, match="disagree"):
    _example(fine_labels=[0])
  bad = dict(ex)
  del bad["fine_labels"]
  with pytest.raises(ValueError, match="missing field 'fine_labels'"):
    schema.validate_example(bad)


def test_generated_fine_labels_match_the_world():
  """The fake world's class is route % 3 (car, bus, truck): stored unmerged
  as `fine_labels`, merged through FINE_TO_MERGED as `labels`, and carried
  through the raw shards."""
  for route in range(len(schema.FINE_CLASSES)):
    got = generate.produce_group(SMOKE, 0, route, [sensors.get("base")],
                                 world=fakes.World(),
                                 simulator=fakes.simulator)["base"]
    for e in got:
      assert e["fine_labels"].tolist() == [route]
      assert e["labels"].tolist() == [schema.FINE_TO_MERGED[route]]


def test_shards_carry_fine_labels_and_read_format_1(tmp_path):
  ex = generate.produce_group(SMOKE, 0, 2, [sensors.get("base")],
                              world=fakes.World(),
                              simulator=fakes.simulator)["base"]
  path = layout.shard_path(str(tmp_path), "smoke", "base", "train", 0, 2)
  layout.write_shard(path, ex, {})
  back = layout.read_shard(path)
  assert all(b["fine_labels"].tolist() == [2] for b in back)
  _assert_examples_equal({0: back}, {0: ex})
  # A shard written before `fine_labels` (format 1) still reads, as -1.
  with np.load(path) as z:
    arrays = {k: z[k] for k in z.files if k != "fine_labels"}
  meta = json.loads(str(arrays["meta"]))
  arrays["meta"] = np.array(json.dumps(dict(meta, shard_format=1)))
  np.savez(path, **arrays)
  old = layout.read_shard(path)
  assert all(o["fine_labels"].tolist() == [-1] for o in old)
  np.testing.assert_array_equal(old[3]["labels"], ex[3]["labels"])
  arrays["meta"] = np.array(json.dumps(dict(meta, shard_format=99)))
  np.savez(path, **arrays)
  with pytest.raises(ValueError, match="shard format 99"):
    layout.read_shard(path)


def test_dataset_built_before_fine_labels_still_reads(tmp_path,
                                                      monkeypatch):
  """A configuration packed by the code before `fine_labels` existed (no such
  feature in its features.json) reads with the same version, as -1."""
  from data_pipeline.evdg_dataset import evdg_dataset_builder as builder
  new_features, new_to_record = builder.features, schema.to_record

  def old_to_record(ex):
    rec = new_to_record(ex)
    del rec["fine_labels"]
    return rec

  monkeypatch.setattr(builder, "features",
                      lambda fine_labels=True: new_features(False))
  monkeypatch.setattr(schema, "to_record", old_to_record)
  _run(tmp_path, ["base"])
  monkeypatch.undo()
  ds = reader.open_split("smoke", "base", "train", str(tmp_path))
  assert len(ds) == SMOKE.frames_per_sequence
  for ex in ds.__getitems__(range(len(ds))):
    assert ex["fine_labels"].tolist() == [-1] * len(ex["labels"])
  # A new build of another configuration stores them (fake class: car).
  _run(tmp_path, ["e1"])
  ds = reader.open_split("smoke", "e1", "train", str(tmp_path))
  assert all(ex["fine_labels"].tolist() == [0] for ex in
             ds.__getitems__(range(len(ds))))


def test_sensor_scale_bins_a_finer_sensor():
  """sensor_scale = 2 is the 2x-finer sensor with its events and boxes
  expressed on the stored grid: x // 2, y // 2 and boxes / 2, exactly."""
  fine = dataclasses.replace(SMOKE, duration_s=0.1)           # 90 x 160
  coarse = dataclasses.replace(SMOKE, height=45, width=80, sensor_scale=2,
                               duration_s=0.1)
  assert (coarse.sensor_height, coarse.sensor_width) == (90, 160)
  sc = sensors.get("base")
  a = generate.produce_group(fine, 2, 0, [sc])["base"]
  b = generate.produce_group(coarse, 2, 0, [sc])["base"]
  assert len(a) == len(b) == 2
  n_boxes = 0
  for ea, eb in zip(a, b):
    schema.validate_example(eb)
    assert (eb["height"], eb["width"]) == (45, 80)
    assert len(eb["events"]) > 0
    assert eb["events"]["x"].max() < 80 and eb["events"]["y"].max() < 45
    np.testing.assert_array_equal(generate.bin_events(ea["events"], 2),
                                  eb["events"])
    np.testing.assert_array_equal(eb["boxes"], ea["boxes"] / 2)
    np.testing.assert_array_equal(eb["track_ids"], ea["track_ids"])
    n_boxes += len(eb["boxes"])
  assert n_boxes > 0
  with pytest.raises(ValueError, match="sensor_scale"):
    dataclasses.replace(SMOKE, sensor_scale=0)
