"""Real-data path end to end: a generated Gen1-like directory (DAT + bbox
npy) is converted, trained on for a few smoke steps and evaluated with the
Prophesee protocol."""

import json

import jax
import pytest

from configs import joint
from data_pipeline import prophesee
from data_pipeline import sources
from evdg import train
from tests.data_pipeline.test_prophesee import _gen1_pair


@pytest.fixture(autouse=True)
def _fast_compiles():
  jax.config.update("jax_disable_most_optimizations", True)
  yield
  jax.config.update("jax_disable_most_optimizations", False)


def test_gen1_directory_converts_trains_and_evaluates(tmp_path):
  src, out = tmp_path / "gen1", tmp_path / "converted"
  for i, split in enumerate(("train", "val", "test")):
    (src / split).mkdir(parents=True)
    _gen1_pair(src / split, name=f"rec_{split}", seed=i)
  files = prophesee.convert_directory(src, out, "gen1")
  assert sorted(f.parent.name for f in files) == ["test", "train", "val"]

  c = joint.get_config("smoke")
  c.progress = False
  c.data.source = "npz"
  c.data.npz_dir = str(out)
  c.mixture.names, c.mixture.weights = "gen1", "1.0"
  c.model.num_classes = 2  # Gen1: car, pedestrian
  c.eval.protocol = "gen1"  # skip 0.5 s, min diagonal 30, min side 10
  r = train.train_and_evaluate(c, str(tmp_path / "run"),
                               sources.from_config(c))
  assert r["final_step"] == 3
  res = json.loads((tmp_path / "run" / "results.json").read_text())
  assert list(res["per_config"]) == ["gen1"]
  m = res["per_config"]["gen1"]
  assert set(m) == {"AP", "AP50", "AP75", "AP_S", "AP_M", "AP_L"}
  assert m["AP"] is not None and 0 <= m["AP"] <= 1
