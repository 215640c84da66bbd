"""Test-wide setup: CPU only, a private compilation cache, shared fixtures."""

import contextlib
import fcntl
import os
import pathlib
import shutil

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
  from evdg.training import loop as train  # pylint: disable=g-import-not-at-top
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


def _once_per_run(tmp_path_factory, name: str, build) -> pathlib.Path:
  """A directory `build(dir)` fills once per test run, shared by all
  xdist workers: the first worker to ask builds it under a file lock,
  the others wait for it and reuse it (a failed build is retried by the
  next worker that asks)."""
  if "PYTEST_XDIST_WORKER" not in os.environ:
    d = tmp_path_factory.mktemp(name)
    build(d)
    return d
  # Each worker's basetemp is <run dir>/popen-gwN: the run dir is shared.
  root = tmp_path_factory.getbasetemp().parent / name
  with open(f"{root}.lock", "w") as lock:
    fcntl.flock(lock, fcntl.LOCK_EX)
    try:
      if not (root / ".complete").exists():
        shutil.rmtree(root, ignore_errors=True)
        root.mkdir()
        build(root)
        (root / ".complete").touch()
    finally:
      fcntl.flock(lock, fcntl.LOCK_UN)
  return root


@contextlib.contextmanager
def _fast_compiles_now():
  jax.config.update("jax_disable_most_optimizations", True)
  try:
    yield
  finally:
    jax.config.update("jax_disable_most_optimizations", False)


def _build_smoke_kept_all(d: pathlib.Path) -> None:
  from data_pipeline import generate  # pylint: disable=g-import-not-at-top
  assert generate.main(["--preset=smoke", "--configs=all", f"--data_dir={d}",
                        "--no_progress", "--keep_frames"]) == 0


@pytest.fixture(scope="session")
def smoke_kept_all(tmp_path_factory) -> str:
  """A data dir with the smoke preset's 14 configurations built with kept
  frames (the records do not depend on keeping them: tested), made once
  per test run for the dataset and resimulation tests. Read only."""
  return str(_once_per_run(tmp_path_factory, "smoke_kept_all",
                           _build_smoke_kept_all))


def _build_kept_run(d: pathlib.Path) -> None:
  from configs import static  # pylint: disable=g-import-not-at-top
  from data_pipeline import generate  # pylint: disable=g-import-not-at-top
  from data_pipeline import sources  # pylint: disable=g-import-not-at-top
  from evdg.training import loop as train  # pylint: disable=g-import-not-at-top
  data = d / "data"
  generate.run("smoke", ["base", "e9"], str(data), progress=False,
               keep_frames=True)
  c = static.get_config("smoke")
  c.data.data_dir = str(data)
  c.data.build_if_missing = False
  c.progress = False
  c.train.steps = 2
  c.train.eval_every = 0
  c.eval.at_end = False
  c.eval.configs = "base"
  # Every candidate reaches NMS: a 2-step model scores no candidate above
  # the usual 0.001, which would make every AP a trivial 0.
  c.eval.conf_threshold = 0.0
  with _fast_compiles_now():
    out = train.train_and_evaluate(c, str(d / "wd"), sources.from_config(c))
  assert out["final_step"] == 2


@pytest.fixture(scope="session")
def kept_run(tmp_path_factory) -> tuple[pathlib.Path, pathlib.Path]:
  """(data dir, workdir): the smoke preset's base (90 deg) and e9
  (160 deg) built with kept frames, and the tiny static RVT trained 2
  steps on base (confidence threshold 0). Made once per test run for
  the sensitivity-map and sensor-switch tests; they write only their own
  result files into the workdir."""
  d = _once_per_run(tmp_path_factory, "kept_run", _build_kept_run)
  return d / "data", d / "wd"
