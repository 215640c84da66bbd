"""Kept frames (`generate --keep_frames`) and resimulation on them.

One build of the smoke preset with --keep_frames for all 14 configurations
(~30 s on two loaded cores; conftest's `smoke_kept_all`, shared with the
dataset tests), and one plain build of base and e9 (two FoVs) to show that
the flag leaves the records alone.
The resume and planning tests use the fake world of `fakes.py`.
"""

import os
import shutil

import numpy as np
import pytest

from data_pipeline import generate
from data_pipeline import layout
from data_pipeline import presets
from data_pipeline import reader
from data_pipeline import resimulate as resimulate_cli
from data_pipeline import resimulation
from data_pipeline import schema
from data_pipeline import stats
from evdg.core import errors
from evdg.core import sensors
from evdg.events.types import EVENT_DTYPE
from tests.data_pipeline import fakes

SMOKE = presets.get("smoke")
ASYMMETRIC = "th_p=0.4,th_n=0.7,refractory_us=3000,fov=90"


@pytest.fixture(scope="module")
def kept(smoke_kept_all):
  """The smoke preset, all 14 configurations, built with keep_frames
  (shared with the dataset tests: read only)."""
  return smoke_kept_all


@pytest.fixture(scope="module")
def plain(tmp_path_factory):
  """base (90 deg) and e9 (160 deg) built without keep_frames."""
  d = tmp_path_factory.mktemp("evdg_plain")
  generate.run("smoke", ["base", "e9"], str(d), progress=False)
  return str(d)


def _records(data_dir, config, split):
  ds = reader.open_split("smoke", config, split, data_dir)
  return ds, ds.__getitems__(range(len(ds)))


def _copy_frames(kept, data_dir):
  """The fov90 train frames of `kept` in a data dir of their own."""
  town, route = SMOKE.sequences("train")[0]
  src = layout.frames_path(layout.frames_dir(kept), "smoke", 90.0, "train",
                           town, route)
  dst = layout.frames_path(layout.frames_dir(str(data_dir)), "smoke", 90.0,
                           "train", town, route)
  os.makedirs(os.path.dirname(dst))
  shutil.copy(src, dst)
  return dst


def test_frames_files_are_laid_out_per_fov_and_sequence(kept):
  root = layout.frames_dir(kept)
  for fov in sensors.distinct_fovs():
    for split in presets.SPLITS:
      for town, route in SMOKE.sequences(split):
        path = layout.frames_path(root, "smoke", fov, split, town, route)
        assert generate.frames_are_current(path, SMOKE, split, town, route,
                                           fov), path
        with layout.FramesReader(path) as r:
          # 0, 10, ..., 500 ms at 100 Hz: frame 0 and 10 label periods.
          n = SMOKE.frames_per_sequence * SMOKE.substeps + 1
          np.testing.assert_array_equal(
              r.times_us, np.arange(n) * (1_000_000 // SMOKE.render_hz))
          assert r.times_us.dtype == np.int64 and r.times_us[-1] == 500_000
          assert r.num_chunks == SMOKE.frames_per_sequence + 1
          assert r.chunk(1).dtype == np.uint8
          assert r.chunk(1).shape == (SMOKE.substeps, SMOKE.sensor_height,
                                      SMOKE.sensor_width)
        with np.load(path) as z:  # an ordinary .npz as well
          assert z["frames_00000"].shape == (1, 90, 160)
  # Nothing temporary is left behind.
  left = [f for _, _, fs in os.walk(root) for f in fs if ".tmp-" in f]
  assert not left


@pytest.mark.parametrize("config", sensors.ALL_CONFIGS)
def test_resimulation_equals_the_dataset(kept, config):
  """Every configuration, every split's sequence: the events resimulated on
  the kept frames are the dataset's events, window by window and
  concatenated, bit for bit."""
  total = 0
  for split in presets.SPLITS:
    ds, recs = _records(kept, config, split)
    for i, sid in enumerate(ds.sequence_ids):
      frames = [recs[j] for j in ds.sequence_indices(sid)]
      w = resimulation.resimulate_windows("smoke", split, i, config, kept)
      assert len(w.events) == len(frames) == SMOKE.frames_per_sequence
      np.testing.assert_array_equal(w.t_start_us,
                                    [f["t_start_us"] for f in frames])
      np.testing.assert_array_equal(w.t_end_us,
                                    [f["t_end_us"] for f in frames])
      for got, f in zip(w.events, frames):
        assert got.dtype == EVENT_DTYPE
        for field in EVENT_DTYPE.names:
          assert np.array_equal(got[field], f["events"][field]), (
              split, sid, f["frame_index"], field)
      cat = resimulation.resimulate("smoke", split, sid, config, kept)
      want = np.concatenate([f["events"] for f in frames])
      for field in EVENT_DTYPE.names:
        assert np.array_equal(cat[field], want[field]), (split, sid, field)
      total += len(want)
  assert total > 0


def test_keep_frames_leaves_the_records_unchanged(kept, plain):
  """The decoded records (every field) are the same with and without the
  flag. (The array_record files themselves differ between any two builds:
  the feature map of a serialised record comes out in varying order.)"""
  for config in ("base", "e9"):
    for split in presets.SPLITS:
      _, a = _records(kept, config, split)
      _, b = _records(plain, config, split)
      assert len(a) == len(b) > 0
      for x, y in zip(a, b):
        for k in schema.SCALAR_FIELDS:
          assert x[k] == y[k], (config, split, k)
        for k in ("events", "boxes", "labels", "track_ids", "fine_labels"):
          assert np.array_equal(x[k], y[k]), (config, split, k)
  assert (stats.dataset_checksums("smoke", "base,e9", kept)
          == stats.dataset_checksums("smoke", "base,e9", plain))
  assert not os.path.exists(layout.frames_dir(plain))


def test_a_setting_outside_the_fourteen(kept):
  """An asymmetric setting no build has: it runs, the windows hold valid
  events, and it fires differently from base."""
  for split in presets.SPLITS:
    w = resimulation.resimulate_windows("smoke", split, 0, ASYMMETRIC, kept)
    for ev, t0, t1 in zip(w.events, w.t_start_us, w.t_end_us):
      schema.make_example(events=ev, boxes=np.zeros((0, 4)), labels=[],
                          config="custom", town=0, route=0, sequence_id="s",
                          frame_index=0, t_start_us=int(t0), t_end_us=int(t1),
                          height=SMOKE.height, width=SMOKE.width)
  ev = resimulation.resimulate("smoke", "train", 0, ASYMMETRIC, kept)
  base = resimulation.resimulate("smoke", "train", 0, "base", kept)
  assert len(ev) > 0 and len(ev) != len(base)
  # An OFF threshold of 0.7 (base: 0.5) and a 3 ms refractory period (base:
  # 10 us): fewer OFF events.
  assert np.count_nonzero(ev["p"] == 0) < np.count_nonzero(base["p"] == 0)


def test_cli_writes_the_events(kept, tmp_path):
  out = tmp_path / "ev.npz"
  sid = layout.sequence_id("smoke", "e3", *SMOKE.sequences("validation")[0])
  assert resimulate_cli.main([
      "--preset=smoke", "--split=validation", f"--sequence={sid}",
      f"--sensor={ASYMMETRIC}", f"--out={out}", f"--data_dir={kept}"]) == 0
  want = resimulation.resimulate_windows("smoke", "validation", 0,
                                         ASYMMETRIC, kept)
  cat = np.concatenate(want.events)
  with np.load(out) as z:
    assert [k for k in z.files if k in EVENT_DTYPE.names] == ["t", "x", "y",
                                                                "p"]
    for field in EVENT_DTYPE.names:
      assert z[field].dtype == EVENT_DTYPE[field]
      assert np.array_equal(z[field], cat[field])
    off = z["window_offsets"]
    assert off[-1] == len(cat) and len(off) == SMOKE.frames_per_sequence + 1
    np.testing.assert_array_equal(z["t_end_us"], SMOKE.label_times_us())
    assert '"pos_threshold": 0.4' in str(z["meta"])


def test_sequences_are_named_as_the_dataset_names_them(kept):
  ds = reader.open_split("smoke", "e7", "test", kept)
  town, route = SMOKE.sequences("test")[0]
  for name in (0, "0", f"t{town:02d}r{route:02d}", ds.sequence_ids[0],
               layout.sequence_id("smoke", "base", town, route)):
    assert resimulation.parse_sequence("smoke", "test", name) == (town,
                                                                   route)
  for bad, message in ((1, "out of range"), ("t00r00", "not in the split"),
                       ("evdg-small-base-t11r00", "of preset 'small'"),
                       ("evdg-smoke-e99-t11r00", "unknown sensor"),
                       ("seq", "neither an index")):
    with pytest.raises(ValueError, match=message):
      resimulation.parse_sequence("smoke", "test", bad)


def test_an_unstored_fov_lists_the_stored_ones(kept, tmp_path):
  # A FoV no configuration renders.
  with pytest.raises(resimulation.FramesNotStoredError) as e:
    resimulation.resimulate("smoke", "train", 0,
                            "th_p=0.5,th_n=0.5,refractory_us=10,fov=100",
                            kept)
  msg = str(e.value)
  assert "stored FoVs of this sequence: 45, 65, 90, 130, 135, 160" in msg
  assert "the build cannot store them" in msg
  # A FoV the build renders, absent from this data dir: the command.
  _copy_frames(kept, tmp_path)
  np.testing.assert_array_equal(
      resimulation.resimulate("smoke", "train", 0, "e4", str(tmp_path)),
      resimulation.resimulate("smoke", "train", 0, "e4", kept))
  with pytest.raises(resimulation.FramesNotStoredError) as e:
    resimulation.resimulate("smoke", "train", 0, "e7", str(tmp_path))
  msg = str(e.value)
  assert "stored FoVs of this sequence: 90;" in msg
  assert ("python -m data_pipeline.generate --preset=smoke --configs=e7,e10 "
          f"--keep_frames --data_dir={tmp_path}") in msg
  # The command line: exit status 1, the message alone.
  assert resimulate_cli.main([
      "--preset=smoke", "--split=train", "--sequence=0", "--sensor=e7",
      f"--out={tmp_path / 'x.npz'}", f"--data_dir={tmp_path}"]) == 1
  assert not (tmp_path / "x.npz").exists()


@pytest.mark.parametrize("setting, message", [
    ("th_p=-0.5,th_n=0.5,refractory_us=10,fov=90", "pos_threshold=-0.5 is "
     "invalid"),
    ("th_p=0.5,th_n=0.5,refractory_us=-1,fov=90", "refractory_us >= 0"),
    ("th_p=0.5,th_n=0.5,refractory_us=10,fov=180", "0 < fov_deg < 180"),
    ("th_p=0.5,th_n=0.5,fov=90", "lacks refractory_us"),
    ("th_p=0.5,th_n=0.5,refractory_us=10,fov=90,gain=2", "'gain=2'"),
    ("th_p=half,th_n=0.5,refractory_us=10,fov=90", "'half' is not a number"),
    ("e14", "unknown sensor configuration"),
])
def test_an_invalid_setting_is_refused(kept, tmp_path, capsys, setting,
                                       message):
  with pytest.raises(ValueError, match=message):
    resimulation.resimulate("smoke", "train", 0, setting, kept)
  with pytest.raises(SystemExit) as e:
    resimulate_cli.main(["--preset=smoke", f"--sensor={setting}",
                         f"--out={tmp_path / 'x.npz'}", f"--data_dir={kept}"])
  assert e.value.code == 2
  assert message in capsys.readouterr().err


@pytest.mark.parametrize("damage", ["truncated", "flipped", "empty",
                                    "missing"])
def test_a_damaged_frames_file_names_itself_and_the_fix(kept, tmp_path,
                                                        damage):
  path = _copy_frames(kept, tmp_path)
  data = open(path, "rb").read()
  if damage == "truncated":
    data = data[:len(data) // 2]
  elif damage == "flipped":  # inside a compressed chunk: the CRC fails
    data = bytearray(data)
    i = len(data) // 3
    data[i:i + 8] = bytes(b ^ 0xFF for b in data[i:i + 8])
    data = bytes(data)
  elif damage == "empty":
    data = b""
  if damage == "missing":
    os.remove(path)
  else:
    with open(path, "wb") as f:
      f.write(data)
  kind = (resimulation.FramesNotStoredError if damage == "missing"
          else errors.DataFileError)
  with pytest.raises(kind) as e:
    resimulation.resimulate("smoke", "train", 0, "base", str(tmp_path))
  msg = str(e.value)
  assert path in msg
  assert ("python -m data_pipeline.generate --preset=smoke --configs=base,"
          "e1,e2,e3,e4,e5,e6,e11 --keep_frames") in msg
  if damage != "missing":
    assert f"rm {path} && " in msg
    # A truncated file reads as missing to the build, which renders it
    # again; damage inside a chunk needs the rm of the message.
    assert generate.frames_are_current(
        path, SMOKE, "train", *SMOKE.sequences("train")[0],
        90.0) == (damage == "flipped")


# ---------------------------------------------------------------------------
# The build's side, on the fake world (milliseconds).


def _fake_run(data_dir, configs, world=None, **kw):
  return generate.run("smoke", configs, str(data_dir), progress=False,
                      world=world or fakes.World(),
                      simulator=fakes.simulator, **kw)


def _frames_files(data_dir):
  root = layout.frames_dir(str(data_dir))
  return sorted(os.path.relpath(os.path.join(d, f), root)
                for d, _, fs in os.walk(root) for f in fs)


class _Killed(Exception):
  pass


def test_keep_frames_resumes_and_fills_in_built_configs(tmp_path):
  renders_per_seq = SMOKE.frames_per_sequence * SMOKE.substeps + 1
  # Built without frames first: keep_frames then only renders, 1 pass per
  # (sequence, FoV), and leaves the records alone.
  _fake_run(tmp_path, ["base", "e7"])
  before = stats.dataset_checksums("smoke", "base,e7", str(tmp_path))
  world = fakes.World()
  s = _fake_run(tmp_path, ["base", "e7"], world=world, keep_frames=True)
  assert s["built"] == [] and [u.configs for u, _ in s["unit_seconds"]] == [
      ()] * 6
  assert world.renders == 6 * renders_per_seq
  assert len(_frames_files(tmp_path)) == 6
  assert stats.dataset_checksums("smoke", "base,e7", str(tmp_path)) == before
  assert _fake_run(tmp_path, ["base", "e7"], keep_frames=True)[
      "unit_seconds"] == []
  # A build killed after 2 passes: the rerun renders only what is missing.
  part = tmp_path / "part"
  done = []

  def kill(unit):
    done.append(unit)
    if len(done) == 2:
      raise _Killed()

  with pytest.raises(_Killed):
    _fake_run(part, ["base", "e7"], keep_frames=True, after_unit=kill)
  assert len(_frames_files(part)) == 2
  stale = layout.frames_path(layout.frames_dir(str(part)), "smoke", 45.0,
                             "test", 11, 0) + ".tmp-999.npz"
  os.makedirs(os.path.dirname(stale), exist_ok=True)
  with open(stale, "wb") as f:
    f.write(b"half a zip")
  world = fakes.World()
  s = _fake_run(part, ["base", "e7"], world=world, keep_frames=True)
  assert world.renders == 4 * renders_per_seq
  assert all(u.frames for u, _ in s["unit_seconds"])
  assert not os.path.exists(stale)
  assert _frames_files(part) == _frames_files(tmp_path)
  for rel in _frames_files(part):
    with layout.FramesReader(os.path.join(layout.frames_dir(str(part)),
                                          rel)) as a, layout.FramesReader(
        os.path.join(layout.frames_dir(str(tmp_path)), rel)) as b:
      np.testing.assert_array_equal(a.times_us, b.times_us)
      for c in range(a.num_chunks):
        np.testing.assert_array_equal(a.chunk(c), b.chunk(c))
  assert (stats.dataset_checksums("smoke", "base,e7", str(part))
          == before)


def test_frames_of_another_world_are_rendered_again(tmp_path, monkeypatch):
  _fake_run(tmp_path, ["base"], keep_frames=True)
  town, route = SMOKE.sequences("train")[0]
  path = layout.frames_path(layout.frames_dir(str(tmp_path)), "smoke", 90.0,
                            "train", town, route)
  assert generate.frames_are_current(path, SMOKE, "train", town, route, 90.0)
  monkeypatch.setattr(generate, "WORLD_VERSION", generate.WORLD_VERSION + 1)
  assert not generate.frames_are_current(path, SMOKE, "train", town, route,
                                         90.0)
  with pytest.raises(errors.DataFileError, match="frames of another "
                     "rendering: world_version"):
    resimulation.resimulate("smoke", "train", 0, "base", str(tmp_path),
                            simulator=fakes.simulator)
  assert len(generate.plan(SMOKE, ["base"], layout.raw_dir(str(tmp_path)),
                           ["base"], layout.frames_dir(str(tmp_path)))) == 3
  monkeypatch.undo()
  assert generate.plan(SMOKE, ["base"], layout.raw_dir(str(tmp_path)),
                       ["base"], layout.frames_dir(str(tmp_path))) == []


def test_frames_writer_is_atomic(tmp_path):
  path = str(tmp_path / "f" / "t00r00.npz")
  with pytest.raises(RuntimeError, match="render failed"):
    with layout.FramesWriter(path, {}) as w:
      w.add(np.zeros((1, 4, 6), np.uint8), [0])
      raise RuntimeError("render failed")
  assert os.listdir(tmp_path / "f") == []
  with layout.FramesWriter(path, {"a": 1}) as w:
    w.add(np.zeros((1, 4, 6), np.uint8), [0])
    w.add(np.full((2, 4, 6), 7, np.uint8), [10, 20])
    with pytest.raises(ValueError, match="after chunks"):
      w.add(np.zeros((1, 4, 5), np.uint8), [30])
  with layout.FramesReader(path) as r:
    assert r.meta["a"] == 1 and r.num_chunks == 2
    np.testing.assert_array_equal(r.times_us, [0, 10, 20])
    np.testing.assert_array_equal(r.chunk(1), np.full((2, 4, 6), 7))
