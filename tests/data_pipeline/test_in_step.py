"""Simulation inside the training step (`randomize.in_step`).

The training source hands the step its rows' kept frames instead of events
(`randomized_source.InStepFrames`), and the step simulates them with each
row's setting and carried simulator state (`model_input.
simulated_histograms`). A stream row is then exactly the offline
simulation: its histograms equal those of the dataset's stored events,
chunk after chunk, and a run trains on the same numbers as the run that
simulated its draws ahead.
"""

import functools
import json

import jax
import ml_collections
import numpy as np
import pytest

from configs import randomized as randomized_config
from data_pipeline import generate
from data_pipeline import randomized_source
from data_pipeline import reader
from data_pipeline import sources
from evdg.core import errors
from evdg.core import sensor_distribution as dist_lib
from evdg.core import sensors
from evdg.data import input_pipeline
from evdg.data import model_input
from evdg.events import histogram
from evdg.events import sim_histogram as sh
from evdg.events import simulator
from tests import in_step_runs

RANDOMIZED = sensors.RANDOMIZED
SETTINGS = ("e3", "e9", "base")


@pytest.fixture(scope="module")
def kept(smoke_kept_all):
  return smoke_kept_all


def _split(kept, settings=SETTINGS, in_step=True, **kw):
  data = randomized_source.RandomizedDataset(
      sources.SyntheticDataset("smoke", kept),
      dist_lib.SettingDistribution(settings=settings),
      draws_per_sequence=len(settings), seed=5, in_step=in_step, **kw)
  return data.split("train", [RANDOMIZED])


def _simulate(geometry):
  return jax.jit(functools.partial(model_input.simulated_histograms,
                                   geometry=geometry, n_bins=10, clip=10))


def test_stream_rows_equal_the_stored_dataset_chunk_after_chunk(kept):
  """Three rows (e3 / e9 / base draws of the smoke training scene) streamed
  in chunks of 4 windows, the simulator state carried by the step: every
  window's histogram equals the stacked histogram of the events the
  dataset stores for that configuration."""
  src = _split(kept)
  g = src.sim_geometry
  assert (g.sensor_height, g.sensor_width, g.scale) == (90, 160, 1)
  draws = src.sequences(RANDOMIZED)
  n = src.num_frames(RANDOMIZED, draws[0])
  run = _simulate(g)
  states = sh.blank_states(len(draws), sensor_height=g.sensor_height,
                           sensor_width=g.sensor_width, scale=g.scale)
  stored = {}
  for sid in draws:
    name = src.setting(sid).name
    ds = reader.open_split("smoke", name, "train", kept)
    stored[sid] = ds.__getitems__(
        ds.sequence_indices(ds.sequence_ids[0]).tolist())
  L, checked = 4, 0
  for pos in range(0, n - L + 1, L):
    frames = [[src.frame(RANDOMIZED, sid, pos + l) for l in range(L)]
              for sid in draws]
    assert "events" not in frames[0][0]
    batch = input_pipeline.collate(frames, 8, {RANDOMIZED: 0})
    assert "events" not in batch and "histograms" not in batch
    hist, states = run(states, batch["sim"],
                       np.full(len(draws), pos == 0))
    hist = np.asarray(hist)
    assert hist.shape == (3, L, 20, 90, 160) and hist.dtype == np.uint8
    for b, sid in enumerate(draws):
      for l in range(L):
        r = stored[sid][pos + l]
        want = histogram.stacked_histogram(r["events"], 90, 160,
                                           r["t_start_us"], r["t_end_us"])
        np.testing.assert_array_equal(hist[b, l], want)
        checked += int(want.sum() > 0)
  assert checked >= 3 * 6  # windows with events, of every row


def test_a_row_that_starts_mid_sequence_starts_its_sensor_there(kept):
  """A reset row at window k begins with the sensor switched on at the
  frame before window k: the host simulator reset on that frame gives the
  same histograms."""
  src = _split(kept, settings=("e1",))
  g = src.sim_geometry
  sid = src.sequences(RANDOMIZED)[0]
  k, L = 5, 3
  frames = [[src.frame(RANDOMIZED, sid, k + l) for l in range(L)]]
  batch = input_pipeline.collate(frames, 8, {RANDOMIZED: 0})
  hist, _ = _simulate(g)(sh.blank_states(1, sensor_height=90,
                                         sensor_width=160, scale=1),
                         batch["sim"], np.ones(1, bool))
  s = sensors.get("e1")
  sim = simulator.DVSSimulator(s, 90, 160)
  first = frames[0][0]
  sim.reset(simulator.log_intensity(first["prior_frame"], s.log_eps),
            first["prior_time_us"])
  buf = None
  for l, f in enumerate(frames[0]):
    ev = generate.bin_events(sim.step(
        simulator.log_intensity(f["frames"], s.log_eps),
        f["frame_times_us"]), 1)
    buf = ev if buf is None else np.concatenate([buf, ev])
    t0 = int(f["frame_times_us"][-1]) - g.window_us
    t1 = int(f["frame_times_us"][-1])
    i0, i1 = np.searchsorted(buf["t"], [t0, t1])
    want = histogram.stacked_histogram(buf[i0:i1], 90, 160, t0, t1)
    buf = buf[i1:]
    np.testing.assert_array_equal(np.asarray(hist[0, l]), want)
  assert np.asarray(hist).sum() > 0


def _config(kept, in_step):
  return in_step_runs.three_step_run(randomized_config.get_config(
      "smoke,discrete" + (",in_step" if in_step else "")), kept)


def _losses(workdir):
  return [(m["step"], m["train/total_loss"]) for m in map(
      json.loads, (workdir / "metrics.jsonl").read_text().splitlines())
          if "train/total_loss" in m]


def test_training_in_the_step_equals_training_on_simulated_events(
    kept, tmp_path):
  """Stream rows over S_train's draws: three steps with the simulation in
  the step give the losses of the run whose events were simulated ahead
  (the same histograms); a run killed after its step-2 checkpoint resumes
  with the simulator state it saved and ends with the same loss."""
  from evdg.training import loop as train  # pylint: disable=g-import-not-at-top
  out = {}
  # Compiled without most optimisations (both runs alike): a third of the
  # compile time, the same comparison.
  jax.config.update("jax_disable_most_optimizations", True)
  try:
    for in_step in (False, True):
      c = _config(kept, in_step)
      data = sources.from_config(c)
      wd = tmp_path / f"in_step_{in_step}"
      res = train.train_and_evaluate(c, str(wd), data)
      assert res["final_step"] == 3
      out[in_step] = _losses(wd)
    assert [s for s, _ in out[True]] == [1, 2, 3]
    np.testing.assert_allclose([v for _, v in out[True]],
                               [v for _, v in out[False]], rtol=1e-6)
    # Resume: keep the step-2 checkpoint only, train again to step 3.
    c = _config(kept, True)
    wd = tmp_path / "in_step_True"
    in_step_runs.resume_from_step_2(wd, c)
  finally:
    jax.config.update("jax_disable_most_optimizations", False)
  np.testing.assert_allclose(_losses(wd)[-1][1], out[True][-1][1],
                             rtol=1e-6)


def test_decoded_frames_are_kept_within_the_memory_budget(kept):
  """cache_mb bounds the decoded chunks (beyond a floor of MIN_CHUNKS); the
  examples do not depend on what is cached."""
  small = _split(kept, settings=("e1",))
  big = _split(kept, settings=("e1",), frames_cache_mb=64.0)
  sid = small.sequences(RANDOMIZED)[0]
  n = small.num_frames(RANDOMIZED, sid)
  for src in (small, big):
    src._frames.MIN_CHUNKS = 2  # pylint: disable=protected-access
  for _ in range(2):  # the second pass reads the chunks big has kept
    for k in range(n):
      a, b = (s.frame(RANDOMIZED, sid, k) for s in (small, big))
      np.testing.assert_array_equal(a["frames"], b["frames"])
      np.testing.assert_array_equal(a["prior_frame"], b["prior_frame"])
  # pylint: disable=protected-access
  held = {s: list(s._frames._chunks.values()) for s in (small, big)}
  assert len(held[small]) == 2
  # Every chunk's frames, and the changes of every window's chunk.
  assert sum(isinstance(c, np.ndarray) for c in held[big]) == n + 1
  assert sum(isinstance(c, tuple) for c in held[big]) == n
  for s in (small, big):
    assert s._frames.cached_bytes == sum(
        randomized_source._nbytes(c) for c in held[s])
  # pylint: enable=protected-access
  # The kept changes give the sim block that listing the frames gives, for
  # rows of consecutive windows and (falling back) for a row that is not.
  rows = [[big.frame(RANDOMIZED, sid, k + l) for l in range(3)]
          for k in (0, 4)]
  rows.append([rows[0][0], rows[1][1], rows[1][2]])
  for grid in (rows[:2], rows):
    plain = [[{k: v for k, v in f.items() if k != "frame_changes"}
              for f in row] for row in grid]
    a, b = (input_pipeline.collate(g, 8, {RANDOMIZED: 0})["sim"]
            for g in (grid, plain))
    for k in a:
      np.testing.assert_array_equal(a[k], b[k])
  c = randomized_config.get_config("smoke,in_step")
  c.randomize.frames_cache_mb = -1.0
  assert any("frames_cache_mb" in p for p in
             randomized_source.RandomizedDataset.problems(c))


def test_in_step_needs_the_randomized_mixture_alone_and_one_device(kept):
  c = randomized_config.get_config("smoke,in_step")
  assert c.randomize.in_step and c.name.endswith("_in_step")
  c.mixture.names, c.mixture.weights = f"{RANDOMIZED},e1", "1,1"
  bad = randomized_source.RandomizedDataset.problems(c)
  assert any("alone" in p for p in bad)
  as_text = c.to_dict()
  as_text["randomize"]["in_step"] = "yes"
  assert any("must be a bool" in p for p in
             randomized_source.RandomizedDataset.problems(
                 ml_collections.ConfigDict(as_text)))
  frames = randomized_source.InStepFrames(None, "train", kept)
  with pytest.raises(ValueError, match="threshold noise"):
    frames.geometry([sensors.get("e1").replace(sigma_pos=0.03)])
  with pytest.raises(ValueError, match="one log_eps"):
    frames.geometry([sensors.get("e1"), sensors.get("e1").replace(
        log_eps=1e-2)])
  from evdg.training import step as step_lib  # pylint: disable=g-import-not-at-top
  g = _split(kept, settings=("e1",)).sim_geometry
  step_lib.check_in_step_devices(g, 1, 1)
  step_lib.check_in_step_devices(None, 4, 2)  # events: any mesh
  with pytest.raises(errors.ConfigError, match="one device"):
    step_lib.check_in_step_devices(g, 2, 1)
  with pytest.raises(errors.ConfigError, match="one device"):
    step_lib.check_in_step_devices(g, 1, 2)


# An in-step training run of `_config` in a process of its own: argv =
# KEPT WORKDIR STEP_DELAY_S (each step waits that long first, so that a
# test can kill the run while its prefetched batches wait in the queue).
_IN_STEP_RUN = r"""
import os, sys
sys.path.insert(0, os.getcwd())
import jax
jax.config.update("jax_platforms", "cpu")
jax.config.update("jax_disable_most_optimizations", True)
from data_pipeline import sources
from evdg.training import loop as train
from tests.data_pipeline.test_in_step import _config
from tests import slow_steps
slow_steps.install(float(sys.argv[3]))
c = _config(sys.argv[1], True)
c.train.steps = 8
c.train.prefetch = 2
train.train_and_evaluate(c, sys.argv[2], sources.from_config(c))
"""


# ~2-3 min on 2 cores (three runs in processes of their own): slow.
@pytest.mark.slow
def test_an_in_step_run_killed_mid_queue_resumes_to_the_same_losses(
    kept, tmp_path):
  """kill -9 of an in-step run after its step-4 checkpoint, with batches 5
  to 7 made ahead in the prefetch queue: the checkpoint holds the sampler
  state of the batches trained on, so the resumed run trains on batch 5
  next and ends with the uninterrupted run's losses to the last digit."""
  import signal  # pylint: disable=g-import-not-at-top
  import subprocess  # pylint: disable=g-import-not-at-top
  import sys  # pylint: disable=g-import-not-at-top
  import time  # pylint: disable=g-import-not-at-top
  from tests import processes  # pylint: disable=g-import-not-at-top

  def start(wd, delay):
    return subprocess.Popen(
        [sys.executable, "-c", _IN_STEP_RUN, kept, str(wd), str(delay)],
        cwd=processes.REPO, env=dict(processes.env(1),
                                     JAX_COMPILATION_CACHE_DIR=str(
                                         tmp_path / "cache")),
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

  ref = start(tmp_path / "ref", 0.0)
  processes.wait([ref], 600)
  run = start(tmp_path / "run", 1.0)
  ck = tmp_path / "run" / "checkpoints"
  deadline = time.monotonic() + 600
  while not (ck / "4").is_dir():
    assert run.poll() is None, run.communicate()[1][-3000:]
    assert time.monotonic() < deadline
    time.sleep(0.05)
  run.send_signal(signal.SIGKILL)
  run.wait()
  done = [int(p.name) for p in ck.iterdir() if p.name.isdigit()]
  assert max(done) == 4, done  # killed before the run ended
  processes.wait([start(tmp_path / "run", 0.0)], 600)
  assert [s for s, _ in _losses(tmp_path / "run")] == list(range(1, 9))
  assert _losses(tmp_path / "run") == _losses(tmp_path / "ref")
