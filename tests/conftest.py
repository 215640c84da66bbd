"""Test-wide setup: CPU only, a private compilation cache, shared fixtures."""

import os
import pathlib

# Must happen before jax initialises a backend anywhere in the test process.
os.environ["JAX_PLATFORMS"] = "cpu"
os.environ.setdefault(
    "JAX_COMPILATION_CACHE_DIR",
    str(pathlib.Path(__file__).resolve().parents[1] / ".cache" / "jax"))

import jax  # pylint: disable=g-import-not-at-top
import pytest  # pylint: disable=g-import-not-at-top

jax.config.update("jax_platforms", "cpu")
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)

REPO = pathlib.Path(__file__).resolve().parents[1]
# The shared reference data lives beside the checkout (../shared), never
# inside it.
SHARED = REPO.parent / "shared"


@pytest.fixture
def shared_dir() -> pathlib.Path:
  if not SHARED.is_dir():
    pytest.skip(f"shared reference data not found at {SHARED}")
  return SHARED


@pytest.fixture(scope="module")
def fast_compiles():
  """Compile speed over run speed, for modules of a few tiny-model calls
  (as flax's imagenet train test does); `pytestmark =
  pytest.mark.usefixtures("fast_compiles")`."""
  jax.config.update("jax_disable_most_optimizations", True)
  yield
  jax.config.update("jax_disable_most_optimizations", False)


@pytest.fixture(scope="session")
def trained_workdir(tmp_path_factory) -> pathlib.Path:
  """A workdir of the tiny smoke RVT model trained 2 steps on the
  in-memory dataset (90x160, 50 ms windows), made once per session for
  the tests that restore a trained model (predictions, videos)."""
  from configs import static  # pylint: disable=g-import-not-at-top
  from evdg import train  # pylint: disable=g-import-not-at-top
  from tests import in_memory_data  # pylint: disable=g-import-not-at-top
  jax.config.update("jax_disable_most_optimizations", True)
  try:
    d = tmp_path_factory.mktemp("trained") / "wd"
    c = static.get_config("smoke")
    c.data.build_if_missing = False
    c.progress = False
    c.train.steps = 2
    c.train.eval_every = 0
    c.eval.at_end = False
    c.eval.batch_size = 1  # one recording = one row (exact comparisons)
    out = train.train_and_evaluate(c, str(d),
                                   in_memory_data.dataset(["base", "e3"]))
    assert out["final_step"] == 2
  finally:
    jax.config.update("jax_disable_most_optimizations", False)
  return d
