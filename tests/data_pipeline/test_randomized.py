"""Continuous randomisation: the setting distribution, its draws, the
randomized source (the discrete case equals the dataset), configs and a
smoke training run over drawn settings."""

import json
import math

import numpy as np
import pytest

from configs import randomized as randomized_config
from data_pipeline import randomized_source
from data_pipeline import reader
from data_pipeline import sources
from evdg.core import errors
from evdg.core import sensor_distribution as dist_lib
from evdg.core import sensors

RANDOMIZED = sensors.RANDOMIZED


# --- the distribution -------------------------------------------------------


def test_draws_cover_the_ranges_log_uniformly():
  d = dist_lib.SettingDistribution()
  rng = np.random.default_rng(0)
  s = [d.sample(rng) for _ in range(2000)]
  th_p = np.array([x.pos_threshold for x in s])
  th_n = np.array([x.neg_threshold for x in s])
  t_r = np.array([x.refractory_us for x in s])
  assert th_p.min() >= 0.25 and th_p.max() <= 1.0
  assert t_r.min() >= 10 and t_r.max() <= 50_000
  assert np.all(t_r == np.round(t_r))  # whole microseconds
  # Log-uniform: the median sits at the geometric middle of the range
  # (0.5 for [0.25, 1]; ~707 us for [10, 50000]), not the arithmetic one.
  assert abs(np.median(th_p) - 0.5) < 0.03
  assert abs(math.log(np.median(t_r)) - math.log(math.sqrt(10 * 50_000))) < 0.2
  # Independent thresholds: asymmetric pairs both ways, uncorrelated.
  assert np.mean(th_p > 1.5 * th_n) > 0.1 and np.mean(th_n > 1.5 * th_p) > 0.1
  assert abs(np.corrcoef(np.log(th_p), np.log(th_n))[0, 1]) < 0.1
  # The FoV with S_train's shares: 5 of 7 draws at 90 deg.
  fovs = np.array([x.fov_deg for x in s])
  assert set(fovs) == {45.0, 90.0, 160.0}
  assert abs(np.mean(fovs == 90.0) - 5 / 7) < 0.03
  assert abs(np.mean(fovs == 45.0) - 1 / 7) < 0.03


def test_a_drawn_setting_is_its_spec_exactly():
  rng = np.random.default_rng(3)
  d = dist_lib.SettingDistribution()
  for _ in range(50):
    s = d.sample(rng)
    back = sensors.parse_setting(s.name)
    assert back.replace(name=s.name) == s
  assert dist_lib.setting_spec(sensors.get("e11")) == "e11"
  custom = sensors.parse_setting("th_p=0.4,th_n=0.7,refractory_us=3000,fov=90")
  assert dist_lib.setting_spec(custom) == (
      "th_p=0.4,th_n=0.7,refractory_us=3000,fov=90")


def test_draws_depend_on_seed_sequence_and_index_only():
  d = dist_lib.SettingDistribution()
  a = dist_lib.draw(d, 0, 2, 0, 1)
  assert dist_lib.draw(d, 0, 2, 0, 1) == a
  others = {dist_lib.draw(d, 0, 2, 0, k) for k in (0, 2, 3)}
  others |= {dist_lib.draw(d, 1, 2, 0, 1), dist_lib.draw(d, 0, 3, 0, 1)}
  assert a not in others


def test_the_discrete_case_draws_the_named_settings():
  d = dist_lib.SettingDistribution(settings=sensors.TRAIN_SET)
  got = {dist_lib.draw(d, 0, 0, 0, k).name for k in range(200)}
  assert got == set(sensors.TRAIN_SET)
  assert d.fovs_drawn() == (45.0, 90.0, 160.0)


@pytest.mark.parametrize("kwargs,needle", [
    (dict(th_p=(0.5, 0.25)), "th_p range"),
    (dict(th_n=(0.0, 1.0)), "th_n range"),
    (dict(refractory_us=(-1.0, 10.0)), "refractory_us range"),
    (dict(fovs=(45.0, 65.0)), "unseen FoV"),
    (dict(fovs=(130.0,)), "unseen FoV"),
    (dict(fovs=(50.0,)), "rendered by no"),
    (dict(fovs=()), "at least one"),
    (dict(fov_weights=(1.0, 2.0)), "fov_weights"),
    (dict(settings=("base", "e99")), "e99"),
])
def test_bad_distributions_are_refused_with_the_reason(kwargs, needle):
  with pytest.raises(ValueError, match=needle):
    dist_lib.SettingDistribution(**kwargs)


def test_the_config_block_reads_back():
  cd = dist_lib.config_dict(th_p_min=0.3, fovs="90", fov_weights="")
  d = dist_lib.SettingDistribution.from_config(cd)
  assert d.th_p == (0.3, 1.0) and d.fovs == (90.0,)
  assert dist_lib.SettingDistribution.from_config(None) == (
      dist_lib.SettingDistribution())
  with pytest.raises(KeyError, match="unknown randomize field"):
    dist_lib.config_dict(th_min=0.1)
  with pytest.raises(ValueError, match="comma-separated numbers"):
    dist_lib.SettingDistribution.from_config(dist_lib.config_dict(fovs="a"))


# --- configs ----------------------------------------------------------------


def test_config_file_and_its_arguments():
  c = randomized_config.get_config("smoke,backbone=ssms,draws=3")
  assert c.mixture.names == RANDOMIZED and c.name == "ssms_randomized_smoke"
  assert c.randomize.draws_per_sequence == 3 and c.randomize.settings == ""
  d = randomized_config.get_config("discrete")
  assert d.randomize.settings == ",".join(sensors.TRAIN_SET)
  assert d.name == "rvt_randomized_discrete"
  with pytest.raises(ValueError, match="unknown config argument"):
    randomized_config.get_config("draw=3")
  sources.validate(c)  # fine as written


def test_bad_randomize_fields_fail_validation_in_one_message():
  c = randomized_config.get_config("smoke")
  c.randomize.th_p_min = 2.0
  c.randomize.fovs = "65"
  c.randomize.draws_per_sequence = 0
  c.randomize.prefetch_workers = 0
  with pytest.raises(errors.ConfigError) as e:
    sources.validate(c)
  msg = str(e.value)
  assert "th_p range" in msg and "unseen FoV" in msg
  assert "draws_per_sequence=0" in msg and "prefetch_workers=0" in msg


def test_mixture_may_name_randomized_beside_paper_configs():
  names, w = sensors.parse_mixture(
      sensors.mixture_config_dict([RANDOMIZED, "e3"], [3, 1]))
  assert names == (RANDOMIZED, "e3") and w == (0.75, 0.25)
  with pytest.raises(ValueError):
    sensors.parse_names([RANDOMIZED])  # never an evaluated configuration


# --- the source on the smoke dataset ----------------------------------------


@pytest.fixture(scope="module")
def kept(smoke_kept_all):
  return smoke_kept_all


def _data(kept, **kw):
  kw.setdefault("dist", dist_lib.SettingDistribution())
  return randomized_source.RandomizedDataset(
      sources.SyntheticDataset("smoke", kept), **kw)


def test_discrete_draws_equal_the_dataset_records(kept):
  data = _data(kept, dist=dist_lib.SettingDistribution(
      settings=("e3", "e9", "e6")), draws_per_sequence=3, seed=5)
  src = data.split("train", [RANDOMIZED])
  draws = src.sequences(RANDOMIZED)
  assert draws == ["t02r00#0", "t02r00#1", "t02r00#2"]
  for sid in draws:
    name = src.setting(sid).name
    ds = reader.open_split("smoke", name, "train", kept)
    rows = ds.__getitems__(ds.sequence_indices(ds.sequence_ids[0]).tolist())
    assert src.num_frames(RANDOMIZED, sid) == len(rows)
    for i in (0, len(rows) - 1):
      ex = src.frame(RANDOMIZED, sid, i)
      assert ex["config"] == RANDOMIZED and ex["sequence_id"] == sid
      assert ex["setting"] == name
      np.testing.assert_array_equal(ex["events"], rows[i]["events"])
      np.testing.assert_array_equal(ex["boxes"], rows[i]["boxes"])
      assert ex["t_end_us"] == rows[i]["t_end_us"]


def test_continuous_draws_and_mixed_names(kept):
  data = _data(kept, draws_per_sequence=4)
  src = data.split("train", [RANDOMIZED, "e1"])
  assert src.sequences("e1") == ["evdg-smoke-e1-t02r00"]
  settings = [src.setting(s) for s in src.sequences(RANDOMIZED)]
  assert len({s.name for s in settings}) == 4
  # Each draw is its own simulation: the event counts differ with the
  # thresholds.
  counts = [len(src.frame(RANDOMIZED, s, 5)["events"])
            for s in src.sequences(RANDOMIZED)]
  assert len(set(counts)) > 1
  plain = reader.open_split("smoke", "e1", "train", kept)
  np.testing.assert_array_equal(src.frame("e1", "evdg-smoke-e1-t02r00",
                                          2)["events"],
                                plain[2]["events"])
  # A draw is reproducible from its spec alone (the resimulate CLI's
  # --sensor): a fresh dataset gives the same events.
  again = _data(kept, draws_per_sequence=4).split("train", [RANDOMIZED])
  sid = src.sequences(RANDOMIZED)[2]
  np.testing.assert_array_equal(again.frame(RANDOMIZED, sid, 5)["events"],
                                src.frame(RANDOMIZED, sid, 5)["events"])


def test_draws_simulated_ahead_in_processes_equal_those_on_first_use(kept):
  lazy = _data(kept, draws_per_sequence=3).split("train", [RANDOMIZED])
  ahead = _data(kept, draws_per_sequence=3, prefetch_workers=2).split(
      "train", [RANDOMIZED])
  assert len(ahead._resim._windows) == 3  # pylint: disable=protected-access
  for sid in lazy.sequences(RANDOMIZED):
    for i in (0, 9):
      np.testing.assert_array_equal(ahead.frame(RANDOMIZED, sid, i)["events"],
                                    lazy.frame(RANDOMIZED, sid, i)["events"])


def test_validation_runs_on_the_fixed_settings(kept):
  data = _data(kept, validate_on=("base", "e3"))
  assert data.validation_names([RANDOMIZED, "e3", "e9"]) == ["base", "e3",
                                                              "e9"]
  with pytest.raises(ValueError, match="training only"):
    data.split("validation", [RANDOMIZED])


def test_what_is_missing_names_the_kept_frames(kept, tmp_path):
  data = _data(kept)
  needs = sources.run_needs(randomized_config.get_config("smoke"),
                            [RANDOMIZED], ["base"])
  assert data.missing(needs) == {}
  empty = _data(str(tmp_path))
  missing = empty.missing(needs)
  assert missing[RANDOMIZED] == ("train",)
  # The boxes of each drawn FoV come from its reference configuration.
  assert {"base", "e7", "e9"} <= set(missing)
  cmd = empty.build_command(missing)
  # One build, kept frames included: base is also evaluated (test).
  assert "--configs=base --keep_frames" in cmd
  assert ("--configs=e7,e9 --splits=train,validation --keep_frames"
          in cmd)
  assert "--configs=e1,e3,e4,e6 --splits=validation --keep_frames" in cmd
  with pytest.raises(ValueError, match="training only"):
    empty.missing({RANDOMIZED: ("test",)})


def test_training_over_drawn_settings(kept, tmp_path):
  """Two steps of the smoke config over drawn settings, validated on a
  fixed one, then evaluated; the drawn settings reach the batches
  (from_config)."""
  from evdg.training import loop as train  # pylint: disable=g-import-not-at-top
  import jax  # pylint: disable=g-import-not-at-top
  c = randomized_config.get_config("smoke")
  c.data.data_dir = kept
  c.data.build_if_missing = False
  c.progress = False
  c.randomize.validate_on = "base"
  c.randomize.draws_per_sequence = 3
  c.eval.configs = "base"
  c.train.steps = c.train.eval_every = c.train.checkpoint_every = 2
  data = sources.from_config(c)
  assert isinstance(data, randomized_source.RandomizedDataset)
  assert data.missing(sources.run_needs(c, [RANDOMIZED], ["base"])) == {}
  jax.config.update("jax_disable_most_optimizations", True)
  try:
    out = train.train_and_evaluate(c, str(tmp_path / "wd"), data)
  finally:
    jax.config.update("jax_disable_most_optimizations", False)
  assert out["final_step"] == 2
  assert np.isfinite(out["train"]["train/loss"])
  logged = [json.loads(line) for line in
            (tmp_path / "wd" / "metrics.jsonl").read_text().splitlines()]
  assert [m["step"] for m in logged if "val/AP" in m] == [2]
  data.write_draws(tmp_path / "draws.json")
  got = json.loads((tmp_path / "draws.json").read_text())
  assert [d["sequence"] for d in got["draws"]] == [
      "t02r00#0", "t02r00#1", "t02r00#2"]
  first = got["draws"][0]
  assert sensors.parse_setting(first["setting"]).pos_threshold == first["th_p"]
  assert set(out["results"]["per_config"]) == {"base"}


def test_build_makes_the_frames_and_boxes_a_draw_needs(tmp_path):
  """`build` of what `missing` lists leaves nothing missing: the
  reference configuration of the drawn FoV built with kept frames."""
  data = randomized_source.RandomizedDataset(
      sources.SyntheticDataset("smoke", str(tmp_path)),
      dist_lib.SettingDistribution(fovs=(90.0,)),
      validate_on=("base",))
  needs = {RANDOMIZED: ("train", "validation")}
  missing = data.missing(needs)
  assert missing == {"base": ("train", "validation"), RANDOMIZED: ("train",)}
  data.build(missing, progress=False)
  assert data.missing(needs) == {}
  src = data.split("train", [RANDOMIZED])
  assert len(src.frame(RANDOMIZED, "t02r00#0", 3)["events"]) > 0
