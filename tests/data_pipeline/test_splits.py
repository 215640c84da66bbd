"""Building a subset of the splits: planning, packing, reading, rebuilding.

With the fake world and simulator of `fakes.py` (the smoke preset in
seconds); test_dataset.py checks on the real world that a split built alone
equals the same split of a full build.
"""

import json
import os

import pytest

from data_pipeline import generate
from data_pipeline import layout
from data_pipeline import presets
from data_pipeline import reader
from data_pipeline import sources
from data_pipeline import stats
from evdg.core import sensors
from tests.data_pipeline import fakes

SMOKE = presets.get("smoke")
# The fake world renders frame 0 plus every substep of every label frame.
RENDERS_PER_UNIT = SMOKE.frames_per_sequence * SMOKE.substeps + 1


def _run(data_dir, configs, world=None, **kw):
  kw.setdefault("log", lambda _: None)
  return generate.run("smoke", configs, str(data_dir), progress=False,
                      world=world or fakes.World(),
                      simulator=fakes.simulator, **kw)


def _quiet(line):
  del line


@pytest.fixture
def fake_build(monkeypatch):
  """Builds started by `sources` (no world argument) use the fakes."""
  monkeypatch.setattr(generate, "default_world", fakes.World)
  monkeypatch.setattr(generate, "default_simulator", lambda: fakes.simulator)


def _split_files(data_dir, config):
  d = layout.built_dir("smoke", config, str(data_dir))
  return sorted({f.split("-")[1].split(".")[0] for f in os.listdir(d)
                 if ".array_record" in f})


def test_parse_splits_and_needs():
  assert presets.parse_splits("all") == presets.SPLITS
  assert presets.parse_splits("test,train") == ("train", "test")
  assert presets.parse_splits(["validation"]) == ("validation",)
  for bad in ("", "dev", "train,,test"):
    with pytest.raises(ValueError, match="split"):
      presets.parse_splits(bad)
  assert layout.split_needs("base,E3", "test") == {"base": ("test",),
                                                   "e3": ("test",)}
  assert layout.split_needs({"e12": "test", "base": "all"}) == {
      "e12": ("test",), "base": presets.SPLITS}
  with pytest.raises(ValueError, match="not both"):
    layout.split_needs({"e12": "test"}, "train")
  assert layout.merge_needs({"base": ("train",), "e2": ("test",)},
                            {"base": ("test",)}) == {
                                "base": ("train", "test"), "e2": ("test",)}
  assert layout.build_commands("smoke", {"base": presets.SPLITS,
                                         "e1": presets.SPLITS,
                                         "e2": ("test",)}) == (
      "python -m data_pipeline.generate --preset=smoke --configs=base,e1 && "
      "python -m data_pipeline.generate --preset=smoke --configs=e2 "
      "--splits=test")


def test_plan_skips_what_no_configuration_needs(tmp_path):
  """On `small`, the default run's needs (train + validation + test of
  S_train, test of the rest) plan 648 of the 1008 rendering passes and
  1512 of the 2352 simulated (config, sequence) pairs of a full build."""
  small = presets.get("small")
  seqs = {s: len(small.sequences(s)) for s in presets.SPLITS}
  assert seqs == {"train": 108, "validation": 12, "test": 48}
  names = list(sensors.ALL_CONFIGS)
  full = generate.plan(small, names, str(tmp_path))
  needs = layout.merge_needs({n: ("train", "validation")
                              for n in sensors.TRAIN_SET},
                             {n: ("test",) for n in names})
  part = generate.plan(small, names, str(tmp_path), splits=needs)
  count = lambda units: (len(units), sum(len(u.configs) for u in units))
  assert count(full) == (6 * 168, 14 * 168)
  assert count(part) == (3 * 168 + 3 * 48, 7 * 168 + 7 * 48)
  # FoVs 135, 65, 130 (e8, e12, e13 only) are rendered for test alone;
  # at 90 and 45 deg the test-only configurations are simulated on test.
  for u in part:
    if u.split != "test":
      assert u.fov_deg in (90.0, 45.0, 160.0)
      assert set(u.configs) <= set(sensors.TRAIN_SET)
  # A configuration already built needs nothing.
  assert generate.plan(small, ["e12"], str(tmp_path), built=["e12"],
                       splits={"e12": ("test",)}) == []


def test_partial_build_has_only_the_asked_splits(tmp_path):
  world = fakes.World()
  s = _run(tmp_path, ["base", "e12"], world=world, splits="test")
  assert sorted(s["built"]) == ["base", "e12"]
  assert s["splits"] == {"base": ("test",), "e12": ("test",)}
  # One render per (test sequence, FoV): 90 and 65 deg.
  assert len(s["unit_seconds"]) == 2 and {
      u.split for u, _ in s["unit_seconds"]} == {"test"}
  assert world.renders == 2 * RENDERS_PER_UNIT
  for name in ("base", "e12"):
    assert layout.built_splits("smoke", name, str(tmp_path)) == ("test",)
    assert _split_files(tmp_path, name) == ["test"]
    with open(os.path.join(layout.built_dir("smoke", name, str(tmp_path)),
                           "dataset_info.json")) as f:
      assert [x["name"] for x in json.load(f)["splits"]] == ["test"]
    assert layout.is_built("smoke", name, str(tmp_path), ("test",))
    assert layout.is_built("smoke", name, str(tmp_path), ())
    assert not layout.is_built("smoke", name, str(tmp_path))
  ds = reader.open_split("smoke", "e12", "test", str(tmp_path))
  assert len(ds) == SMOKE.frames_per_sequence
  # Nothing more to do for the same request.
  again = _run(tmp_path, "base,e12", splits="test")
  assert again["built"] == [] and again["skipped"] == ["base", "e12"]


def test_reading_a_split_not_built_names_the_command(tmp_path):
  _run(tmp_path, ["e12"], splits="test")
  with pytest.raises(reader.DatasetNotBuiltError) as e:
    reader.open_split("smoke", "e12", "validation", str(tmp_path))
  msg = str(e.value)
  assert "built with the test split(s) only, not validation" in msg
  assert ("python -m data_pipeline.generate --preset=smoke --configs=e12 "
          f"--splits=validation --data_dir={tmp_path}") in msg
  assert "rebuilds e12 with validation, test" in msg
  assert "Traceback" not in msg and "tensorflow" not in msg.lower()
  # Never built at all: the plain build command, as before.
  with pytest.raises(reader.DatasetNotBuiltError, match="is not built"):
    reader.open_split("smoke", "e2", "test", str(tmp_path))


def test_split_built_alone_equals_a_full_builds(tmp_path):
  _run(tmp_path / "full", ["base", "e7"])
  _run(tmp_path / "part", {"base": "test", "e7": "train,validation"})
  full = stats.split_checksums("smoke", "base,e7", str(tmp_path / "full"))
  lines = []
  part = stats.split_checksums("smoke", "base,e7", str(tmp_path / "part"),
                               log=lines.append)
  assert part == {"base": {"test": full["base"]["test"]},
                  "e7": {k: full["e7"][k] for k in ("train", "validation")}}
  assert lines == [
      "smoke/base: built without train, validation (generate --splits): "
      "skipped, digest over test only",
      "smoke/e7: built without test (generate --splits): skipped, digest "
      "over train, validation only"]
  # The digest of a full configuration is the one of before (all splits).
  whole = stats.dataset_checksums("smoke", "base", str(tmp_path / "full"))
  assert len(whole["base"]) == 64 and whole["base"] not in full[
      "base"].values()


def test_asking_for_a_missing_split_rebuilds_with_the_union(tmp_path):
  _run(tmp_path, ["e12"], splits="test")
  before = stats.split_checksums("smoke", "e12", str(tmp_path))
  lines = []
  world = fakes.World()
  s = _run(tmp_path, {"e12": ["validation"]}, world=world, log=lines.append)
  assert s["rebuilt"] == ["e12"] and s["built"] == ["e12"]
  assert s["splits"]["e12"] == ("validation", "test")
  assert len(lines) == 1 and "rebuilding it with validation, test" in lines[0]
  assert "cannot gain splits" in lines[0]
  # The test shards were deleted after the first packing: rendered again.
  assert world.renders == 2 * RENDERS_PER_UNIT
  assert layout.built_splits("smoke", "e12", str(tmp_path)) == (
      "validation", "test")
  assert _split_files(tmp_path, "e12") == ["test", "validation"]
  after = stats.split_checksums("smoke", "e12", str(tmp_path))
  assert after["e12"]["test"] == before["e12"]["test"]
  # No leftovers of the swap.
  assert os.listdir(os.path.dirname(layout.built_dir(
      "smoke", "e12", str(tmp_path)))) == [layout.DATASET_VERSION]


class _Killed(Exception):
  pass


def _kill_after(n):
  done = []

  def kill(unit):
    done.append(unit)
    if len(done) == n:
      raise _Killed()
  return kill


def test_killed_partial_build_and_rebuild_resume(tmp_path):
  # A partial build killed after its first unit resumes to the same data.
  with pytest.raises(_Killed):
    _run(tmp_path / "a", ["base", "e12"], splits="test",
         after_unit=_kill_after(1))
  world = fakes.World()
  s = _run(tmp_path / "a", ["base", "e12"], splits="test", world=world)
  assert world.renders == RENDERS_PER_UNIT
  assert sorted(s["built"]) == ["base", "e12"]
  _run(tmp_path / "b", ["base", "e12"], splits="test")
  assert (stats.split_checksums("smoke", "base,e12", str(tmp_path / "a"))
          == stats.split_checksums("smoke", "base,e12", str(tmp_path / "b")))
  # A rebuild killed before packing leaves the old build readable, and
  # resumes to the union.
  with pytest.raises(_Killed):
    _run(tmp_path / "a", {"e12": "train"}, after_unit=_kill_after(1))
  assert layout.built_splits("smoke", "e12", str(tmp_path / "a")) == (
      "test",)
  assert len(reader.open_split("smoke", "e12", "test", str(tmp_path / "a")))
  s = _run(tmp_path / "a", {"e12": "train"})
  assert s["rebuilt"] == ["e12"] and s["splits"]["e12"] == ("train", "test")


def test_a_rebuild_killed_between_its_renames_gets_the_old_build_back(
    tmp_path):
  _run(tmp_path, ["e12"], splits="test")
  final = layout.built_dir("smoke", "e12", str(tmp_path))
  os.replace(final, f"{final}.replaced-4242")  # as `pack` mid-swap
  assert not layout.is_built("smoke", "e12", str(tmp_path), ())
  s = _run(tmp_path, ["e12"], splits="test")
  assert s["skipped"] == ["e12"] and not os.path.exists(
      f"{final}.replaced-4242")
  assert layout.built_splits("smoke", "e12", str(tmp_path)) == ("test",)


def test_sources_missing_and_ensure(tmp_path, fake_build):
  _run(tmp_path, ["e12"], splits="test")
  data = sources.SyntheticDataset("smoke", str(tmp_path))
  assert data.missing({"e12": ["test"]}) == {}
  assert data.missing({"e12": ["validation"], "e2": ["test"]}) == {
      "e12": ("validation",), "e2": ("test",)}
  # A list of names needs every split (as before).
  assert data.missing(["e12", "e12"]) == {"e12": presets.SPLITS}
  from configs import joint  # pylint: disable=g-import-not-at-top
  c = joint.get_config("smoke")
  c.data.preset, c.data.data_dir, c.progress = "smoke", str(tmp_path), False
  c.data.build_if_missing = False
  with pytest.raises(reader.DatasetNotBuiltError) as e:
    sources.ensure(data, c, {"e12": ["validation"]}, log=_quiet)
  assert "lacks e12 (validation)" in str(e.value)
  assert "--configs=e12 --splits=validation" in str(e.value)
  c.data.build_if_missing = True
  logs = []
  sources.ensure(data, c, {"e12": ["validation"]}, log=logs.append)
  assert layout.built_splits("smoke", "e12", str(tmp_path)) == (
      "validation", "test")
  assert logs and "e12 (validation)" in logs[0]


def test_run_needs_of_the_default_run():
  """The default run (configs/joint.py): train + validation of S_train for
  training, test of all 14 for the final evaluation."""
  from configs import joint  # pylint: disable=g-import-not-at-top
  from evdg.evaluation import streaming as evaluation  # pylint: disable=g-import-not-at-top
  c = joint.get_config()
  mixture, _ = sensors.parse_mixture(c.mixture)
  needs = sources.run_needs(c, mixture, evaluation.config_names(c))
  assert list(needs) == list(sensors.TRAIN_SET) + [
      n for n in sensors.ALL_CONFIGS if n not in sensors.TRAIN_SET]
  for n in sensors.ALL_CONFIGS:
    assert needs[n] == (presets.SPLITS if n in sensors.TRAIN_SET
                        else ("test",)), n
  c.eval.split = "validation"
  needs = sources.run_needs(c, mixture, evaluation.config_names(c))
  assert needs["base"] == ("train", "validation") and needs["e12"] == (
      "validation",)
  msg = sources.SyntheticDataset("small", "/nonexistent").build_command(
      sources.run_needs(c, ["base"], ["base", "e2"]))
  assert msg == ("python -m data_pipeline.generate --preset=small "
                 "--configs=base --splits=train,validation && python -m "
                 "data_pipeline.generate --preset=small --configs=e2 "
                 "--splits=validation")
  # A run that skips the final evaluation reads no test (or other
  # eval.split) scenes, so none are built for it.
  c.eval.at_end = False
  needs = sources.run_needs(c, mixture, evaluation.config_names(c))
  assert needs == {n: presets.SPLITS[:2] for n in sensors.TRAIN_SET}


def test_stats_skip_configurations_without_the_split(tmp_path, capsys):
  _run(tmp_path, {"base": "all", "e12": "test"})
  capsys.readouterr()  # TFDS's lines
  lines = []
  st = stats.dataset_stats("smoke", "base,e12", "train", str(tmp_path),
                           log=lines.append)
  assert list(st["configs"]) == ["base"] and st["skipped"] == ["e12"]
  assert lines == ["smoke/e12: built without the train split (generate "
                   "--splits); skipped"]
  with pytest.raises(reader.DatasetNotBuiltError, match="--splits=train"):
    stats.dataset_stats("smoke", "e12", "train", str(tmp_path),
                        log=lines.append)
  assert stats.main(["--preset=smoke", "--configs=base,e12", "--checksum",
                     "--per_split", f"--data_dir={tmp_path}"]) == 0
  out, err = capsys.readouterr()
  assert [line.split()[0] for line in out.splitlines()] == [
      "smoke/base/train", "smoke/base/validation", "smoke/base/test",
      "smoke/e12/test"]
  assert "smoke/e12: built without train, validation" in err
