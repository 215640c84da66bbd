"""Generation driver: arguments, windows, render reuse, atomic shards, resume.

Uses the fake world/simulator of `fakes.py` (milliseconds); the real world and
simulator are exercised by test_dataset.py on the smoke preset.
"""

import os

import numpy as np
import pytest

from data_pipeline import generate
from data_pipeline import presets
from data_pipeline import reader
from data_pipeline import schema
from evdg import sensors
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


def test_parse_configs():
  assert generate.parse_configs("all") == list(sensors.ALL_CONFIGS)
  assert generate.parse_configs("base, E3,e7") == ["base", "e3", "e7"]
  with pytest.raises(ValueError, match="unknown sensor configuration"):
    generate.parse_configs("base,e99")
  with pytest.raises(ValueError, match="more than once"):
    generate.parse_configs("e1,e1")
  with pytest.raises(ValueError, match="comma-separated"):
    generate.parse_configs("base,,e1")


@pytest.mark.parametrize("argv, message", [
    (["--preset=huge"], "unknown preset 'huge'"),
    (["--preset=smoke", "--configs=e14"], "unknown sensor configuration"),
    (["--preset=smoke", "--configs="], "comma-separated"),
])
def test_cli_bad_arguments(argv, message, capsys):
  with pytest.raises(SystemExit) as e:
    generate.main(argv)
  assert e.value.code == 2
  assert message in capsys.readouterr().err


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
  units = generate.plan(SMOKE, generate.parse_configs("all"), str(tmp_path))
  # 6 distinct FoVs x 3 sequences, the 8-config 90 deg group first.
  assert len(units) == 6 * 3
  assert units[0].fov_deg == 90.0 and len(units[0].configs) == 8
  assert sorted({u.fov_deg for u in units}) == list(sensors.distinct_fovs())


def test_half_written_shard_never_reads_as_complete(tmp_path, monkeypatch):
  ex = generate.produce_group(SMOKE, 0, 0, [sensors.get("base")],
                              world=fakes.World(),
                              simulator=fakes.simulator)["base"]
  path = generate.shard_path(str(tmp_path), "smoke", "base", "train", 0, 0)

  def crash(f, **arrays):
    f.write(b"PK partial")
    raise OSError("disk full")

  monkeypatch.setattr(np, "savez", crash)
  with pytest.raises(OSError, match="disk full"):
    generate.write_shard(path, ex, {})
  assert not os.path.exists(path)
  assert generate.plan(SMOKE, ["base"], str(tmp_path))[0].configs == ("base",)
  monkeypatch.undo()
  generate.write_shard(path, ex, {})
  back = generate.read_shard(path)
  _assert_examples_equal({0: back}, {0: ex})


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
  assert generate.is_built("smoke", "base", str(part))
  assert not generate.is_built("smoke", "e7", str(part))
  with pytest.raises(reader.DatasetNotBuiltError):
    reader.open_split("smoke", "e7", "train", str(part))
  # Leftovers of a kill mid-write must not count as complete.
  town, route = SMOKE.sequences("train")[0]
  stale = generate.shard_path(str(part / "evdg_raw"), "smoke", "e7",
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
