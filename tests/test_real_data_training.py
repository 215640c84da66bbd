"""Real-data paths end to end, each trained on for a few smoke steps and
evaluated with the Prophesee protocol: a generated Gen1-like directory (DAT
+ bbox npy) converted to npz, and a tiny dataset in RVT's preprocessed
layout (data.source=rvt, the histograms given)."""

import json

import jax
import pytest

from data_pipeline import prophesee
from data_pipeline import sources
from evdg.training import loop as train
from tests.data_pipeline.test_prophesee import _gen1_pair
from tests import real_data


@pytest.fixture(autouse=True)
def _fast_compiles():
  jax.config.update("jax_disable_most_optimizations", True)
  yield
  jax.config.update("jax_disable_most_optimizations", False)


def _train_and_check(c, workdir) -> dict:
  """Trains and evaluates as evdg.main does; checks the Gen1 results file
  and returns it."""
  r = train.train_and_evaluate(c, str(workdir), sources.from_config(c))
  assert r["final_step"] == c.train.steps
  res = json.loads((workdir / "results.json").read_text())
  assert list(res["per_config"]) == ["gen1"]
  m = res["per_config"]["gen1"]
  assert set(m) == {"AP", "AP50", "AP75", "AP_S", "AP_M", "AP_L"}
  assert m["AP"] is not None and 0 <= m["AP"] <= 1
  return res


def test_gen1_directory_converts_trains_and_evaluates(tmp_path):
  src, out = tmp_path / "gen1", tmp_path / "converted"
  for i, split in enumerate(("train", "val", "test")):
    (src / split).mkdir(parents=True)
    _gen1_pair(src / split, name=f"rec_{split}", seed=i)
  files = prophesee.convert_directory(src, out, "gen1")
  assert sorted(f.parent.name for f in files) == ["test", "train", "val"]
  c = real_data.gen1_config("npz", npz_dir=str(out))
  assert c.train.steps == 3
  _train_and_check(c, tmp_path / "run")


def test_rvt_preprocessed_data_trains_and_evaluates(tmp_path):
  """data.source=rvt: RVT's stored histograms through the same sampler,
  train step and streaming evaluation (train_and_evaluate, as evdg.main)."""
  real_data.write_dataset(tmp_path / "rvt")
  c = real_data.rvt_config(tmp_path / "rvt")
  # No validation pass (the val/ -> validation mapping is tested in
  # test_rvt_source): compiling the evaluation twice costs ~10 s here.
  c.train.steps, c.train.eval_every, c.eval.checkpoint = 2, 0, "last"
  sources.validate(c)
  res = _train_and_check(c, tmp_path / "run")
  assert res["meta"]["train_mixture"] == ["gen1"]
  assert (res["meta"]["height"], res["meta"]["width"]) == (
      real_data.HEIGHT, real_data.WIDTH)
