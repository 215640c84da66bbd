"""In-jit DVS simulation straight to stacked histograms (sim_histogram).

Every histogram is compared bit for bit with the host path: the event
simulator's events (`DVSSimulator`), binned to the stored grid, cut into
the dataset's windows and histogrammed (`stacked_histogram`); and, on the
smoke preset's kept frames, with the histograms of the events the dataset
stores, for all 14 configurations.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from data_pipeline import generate
from data_pipeline import layout
from data_pipeline import presets
from data_pipeline import reader
from evdg.core import sensors
from evdg.events import histogram
from evdg.events import sim_histogram as sh
from evdg.events import simulator

P, WINDOW_US, FRAME_US = 5, 50_000, 10_000
ASYMMETRIC = {"name": "asym", "pos_threshold": 0.2, "neg_threshold": 0.7,
              "refractory_us": 3000.0, "fov_deg": 90.0}


def _frames(n, hs, ws, seed=0, static_share=0.0):
  """uint8 [n, hs, ws]: a translating random texture with a dim region
  (many crossings per frame pair) and optionally a static part."""
  rng = np.random.default_rng(seed)
  base = rng.uniform(0, 255, (hs, ws + 2 * n))
  out = []
  for i in range(n):
    f = base[:, 2 * i:2 * i + ws] * (0.6 + 0.4 * np.sin(i / 3.0))
    f[:hs // 3] *= 0.05
    out.append(np.clip(f, 0, 255).astype(np.uint8))
  out = np.stack(out)
  if static_share:
    out[:, :, :int(ws * static_share)] = out[0, :, :int(ws * static_share)]
  return out


def _host(frames, sensor, scale, n_bins=10, clip=10):
  """The host path: uint8 [Wn, 2 n_bins, H, W] histograms of the windows."""
  s = sensors.get(sensor)
  times = np.arange(frames.shape[0], dtype=np.int64) * FRAME_US
  sim = simulator.DVSSimulator(s, frames.shape[1], frames.shape[2])
  sim.reset(simulator.log_intensity(frames[0], s.log_eps), 0)
  buf, out = None, []
  for k in range((frames.shape[0] - 1) // P):
    sl = slice(1 + k * P, 1 + (k + 1) * P)
    ev = generate.bin_events(
        sim.step(simulator.log_intensity(frames[sl], s.log_eps), times[sl]),
        scale)
    buf = ev if buf is None else np.concatenate([buf, ev])
    t_end = int(times[sl][-1])
    i0, i1 = np.searchsorted(buf["t"], [t_end - WINDOW_US, t_end])
    window, buf = buf[i0:i1], buf[i1:]
    out.append(histogram.stacked_histogram(
        window, frames.shape[1] // scale, frames.shape[2] // scale,
        t_end - WINDOW_US, t_end, n_bins=n_bins, clip=clip))
  return np.stack(out)


def _inputs(frames, first=0, windows=None, size=None):
  """(idx, val, times) of windows [first, first + windows) of a sequence."""
  wn = (frames.shape[0] - 1) // P if windows is None else windows
  a, b = first * P, (first + wn) * P
  idx, val, _ = sh.frame_deltas(frames[a:b + 1], size)
  times = (np.arange(a + 1, b + 1) * FRAME_US).astype(np.int32)
  return (jnp.asarray(idx.reshape(wn, P, -1)),
          jnp.asarray(val.reshape(wn, P, -1)),
          jnp.asarray(times.reshape(wn, P)))


@functools.lru_cache(maxsize=None)
def _jitted(scale, width, n_bins=10, clip=10, tail_size=None):
  return jax.jit(functools.partial(
      sh.simulate_windows, sensor_width=width, window_us=WINDOW_US,
      scale=scale, n_bins=n_bins, clip=clip, tail_size=tail_size))


def _device(frames, sensor, scale, **kw):
  table = jnp.asarray(sh.log_table())
  h, w = frames.shape[1] // scale, frames.shape[2] // scale
  state = sh.init_state(jnp.asarray(frames[0]), table, height=h, width=w)
  hist, state = _jitted(scale, frames.shape[2], **kw)(
      state, *_inputs(frames), sh.row_setting(sensor), table)
  return np.asarray(hist), state


@pytest.mark.parametrize("sensor", ["base", "e1", "e3", "e6", ASYMMETRIC])
def test_equals_the_event_simulator(sensor):
  # Scale 2: four sensor pixels per stored pixel, as the small preset's 4x4.
  frames = _frames(1 + 4 * P, 24, 32)
  got, _ = _device(frames, sensor, 2)
  want = _host(frames, sensor, 2)
  assert got.shape == want.shape == (4, 20, 12, 16)
  assert want.sum() > 1000
  np.testing.assert_array_equal(got, want)


def test_a_crossing_exactly_at_the_new_level_is_kept():
  # The float32 pre-test rounds. With the threshold the exact float64 gap
  # between gray levels g1 and g2, ref + threshold lands exactly on the new
  # level (the interval's closed end) in float64, up and down; for these
  # levels it misses it in float32. Its margin must keep those pixels.
  t32 = sh.log_table()
  t64 = t32.astype(np.float64)

  def misses(g1, g2):
    gap = t64[g2] - t64[g1]
    c = np.float32(gap)
    return (t64[g1] + gap == t64[g2] and t64[g2] - gap == t64[g1]
            and (np.float32(t32[g1] + c) > t32[g2]
                 or np.float32(t32[g2] - c) < t32[g1]))

  g1, g2 = next((a, b) for a in range(0, 256, 7) for b in range(a + 1, 256)
                if misses(a, b))
  gap = float(t64[g2] - t64[g1])
  frames = np.full((1 + P, 8, 12), g1, np.uint8)
  frames[1::2] = g2  # up, down, up, ...: one crossing per frame pair
  sensor = {"name": "edge", "pos_threshold": gap, "neg_threshold": gap,
            "refractory_us": 0.0, "fov_deg": 90.0}
  got, _ = _device(frames, sensor, 1)
  want = _host(frames, sensor, 1)
  # Every pixel at every frame pair; the last pair's events, at the
  # window's end, open the next window.
  assert want.sum() == 8 * 12 * (P - 1)
  np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("tail_size", [1, 32, 10_000])
def test_the_compaction_size_changes_nothing(tail_size):
  # tail_size 1 (one pixel per round) forces many rounds of the crossing
  # loop; 10 000 is above M (clamped to one round of every entry).
  frames = _frames(1 + 2 * P, 16, 24, seed=3)
  got, _ = _device(frames, "e1", 1, tail_size=tail_size)
  np.testing.assert_array_equal(got, _host(frames, "e1", 1))


@pytest.mark.parametrize("density", [0.0, 0.03, 0.5, 1.0])
def test_compact_lists_the_set_flags_in_order(density):
  rng = np.random.default_rng(int(density * 100))
  m, size = 32 * 37, 100
  flags = rng.random(m) < density
  with jax.enable_x64(True):
    order, rounds = jax.jit(sh._compact, static_argnums=1)(  # pylint: disable=protected-access
        jnp.asarray(flags), size)
  want = np.flatnonzero(flags)
  assert order.shape == (-(-m // size) * size,)
  np.testing.assert_array_equal(np.asarray(order)[:want.size], want)
  assert np.all(np.asarray(order)[want.size:] == m)  # the rest: past M
  assert int(rounds) == -(-want.size // size)


def test_change_bucket_steps_a_quarter_octave():
  assert sh.change_bucket(1) == sh.change_bucket(65_536) == 65_536
  assert sh.change_bucket(65_537) == 81_920  # 5 x 2^14
  assert sh.change_bucket(140_432) == 163_840  # 5 x 2^15
  assert sh.change_bucket(160_001) == 163_840
  assert sh.change_bucket(262_145) == 327_680
  for n in range(1, 300_000, 977):
    b = sh.change_bucket(n, 32)
    assert b >= n and b % sh.BLOCK == 0 and (b <= 1.25 * n or b == 32 or n <= 256)
  with pytest.raises(ValueError, match="multiple of 32"):
    sh.change_bucket(10, 100)


def test_other_bins_and_clip():
  frames = _frames(1 + 2 * P, 16, 24, seed=4)
  got, _ = _device(frames, "e2", 2, n_bins=3, clip=255)
  np.testing.assert_array_equal(got, _host(frames, "e2", 2, n_bins=3,
                                           clip=255))
  assert got.max() > 10  # the clip is really 255


def test_static_pixels_are_skipped_and_a_static_sequence_is_empty():
  frames = _frames(1 + 2 * P, 16, 24, seed=5, static_share=0.5)
  idx, _, n = sh.frame_deltas(frames)
  assert np.all(n <= 16 * 12)  # only the moving half changes
  got, _ = _device(frames, "base", 1)
  np.testing.assert_array_equal(got, _host(frames, "base", 1))
  still = np.repeat(frames[:1], 1 + P, axis=0)
  idx, _, n = sh.frame_deltas(still)
  assert idx.shape == (P, 0) and not n.any()
  got, _ = _device(still, "base", 1)
  assert got.shape == (1, 20, 16, 24) and not got.any()


def test_a_stream_in_chunks_equals_one_call_with_a_host_round_trip():
  """Windows fed in two chunks, the state carried (and copied to NumPy
  and back, as a checkpoint would), give the histograms of one call: an
  event at a chunk's last window end lands in the next chunk's first bin."""
  frames = _frames(1 + 4 * P, 24, 32, seed=1)
  table = jnp.asarray(sh.log_table())
  setting = sh.row_setting(ASYMMETRIC)
  f = _jitted(2, 32)
  whole, _ = _device(frames, ASYMMETRIC, 2)
  state = sh.init_state(jnp.asarray(frames[0]), table, height=12, width=16)
  h1, state = f(state, *_inputs(frames, 0, 3), setting, table)
  assert state.ref.dtype == np.uint32 and state.last.dtype == np.int32
  state = jax.tree.map(lambda a: jnp.asarray(np.asarray(a)), state)
  h2, state = f(state, *_inputs(frames, 3, 1), setting, table)
  np.testing.assert_array_equal(np.concatenate([h1, h2]), whole)
  assert int(state.time) == 4 * P * FRAME_US
  # The float64 state is exact: the reference levels are the host's.
  s = sensors.get(ASYMMETRIC)
  sim = simulator.DVSSimulator(s, 24, 32)
  sim.reset(simulator.log_intensity(frames[0], s.log_eps), 0)
  sim.step(simulator.log_intensity(frames[1:], s.log_eps),
           np.arange(1, frames.shape[0]) * FRAME_US)
  host = sim.state()
  np.testing.assert_array_equal(sh.bits_f64(state.ref).reshape(24, 32),
                                host["ref"])
  last = np.asarray(state.last).reshape(24, 32)
  np.testing.assert_array_equal(
      np.where(last == sh.NEVER, -np.inf, last), host["last_us"])


def test_rows_of_one_batch_have_their_own_settings():
  frames = _frames(1 + 2 * P, 16, 24, seed=2)
  names = ["base", "e1", ASYMMETRIC]
  table = jnp.asarray(sh.log_table())
  one = sh.init_state(jnp.asarray(frames[0]), table, height=8, width=12)
  states = jax.tree.map(lambda a: jnp.stack([a] * len(names)), one)
  idx, val, times = (jnp.stack([a] * len(names)) for a in _inputs(frames))
  run = jax.jit(functools.partial(sh.simulate_batch, sensor_width=24,
                                  window_us=WINDOW_US, scale=2))
  hist, _ = run(states, idx, val, times, sh.stack_settings(names), table)
  for row, name in enumerate(names):
    np.testing.assert_array_equal(hist[row], _host(frames, name, 2))
  # Different settings, one compiled computation: the setting is traced.
  assert not np.array_equal(hist[0], hist[1])


def test_rows_as_one_list_equal_each_row_simulated_alone():
  """`batch_deltas` + `simulate_rows`: rows of different sequences (one
  nearly still, so the rows change very different numbers of pixels), each
  with its own setting, in one flat list per frame, give each row's own
  histograms and states; the list is as long as the rows' changes
  together."""
  seqs = [_frames(1 + 2 * P, 16, 24, seed=7),
          _frames(1 + 2 * P, 16, 24, seed=8, static_share=0.9),
          _frames(1 + 2 * P, 16, 24, seed=9)]
  names = [ASYMMETRIC, "e3", "e1"]
  table = jnp.asarray(sh.log_table())
  idx, val, n = sh.batch_deltas(seqs)
  per_row = [sh.frame_deltas(f)[2] for f in seqs]
  np.testing.assert_array_equal(n, np.sum(per_row, axis=0))
  assert idx.shape == (2 * P, int(n.max()))
  assert np.all((idx < 3 * 16 * 24) == (np.arange(idx.shape[1]) < n[:, None]))
  states = jax.tree.map(lambda *a: jnp.stack(a), *[
      sh.init_state(jnp.asarray(f[0]), table, height=8, width=12)
      for f in seqs])
  times = jnp.stack([_inputs(f)[2] for f in seqs])
  run = jax.jit(functools.partial(sh.simulate_rows, sensor_width=24,
                                  window_us=WINDOW_US, scale=2))
  hist, out = run(states, jnp.asarray(idx.reshape(2, P, -1)),
                  jnp.asarray(val.reshape(2, P, -1)), times,
                  sh.stack_settings(names), table)
  assert hist.shape == (3, 2, 20, 8, 12)
  for row, (f, name) in enumerate(zip(seqs, names)):
    np.testing.assert_array_equal(hist[row], _host(f, name, 2))
    _, alone = _device(f, name, 2)
    for a, b in zip(jax.tree.leaves(alone),
                    jax.tree.leaves(jax.tree.map(lambda x: x[row], out))):
      np.testing.assert_array_equal(a, b)
  with pytest.raises(ValueError, match="one shape"):
    sh.batch_deltas([seqs[0], seqs[0][:, :8]])
  with pytest.raises(ValueError, match="below the largest"):
    sh.batch_deltas(seqs, 1)


def test_frame_deltas():
  frames = _frames(4, 6, 8, seed=6, static_share=0.25)
  idx, val, n = sh.frame_deltas(frames)
  flat = frames.reshape(4, -1)
  for k in range(3):
    want = np.flatnonzero(flat[k + 1] != flat[k])
    np.testing.assert_array_equal(idx[k, :n[k]], want)
    np.testing.assert_array_equal(val[k, :n[k]], flat[k + 1, want])
    assert np.all(idx[k, n[k]:] == 48) and np.all(val[k, n[k]:] == 0)
  assert sh.frame_deltas(frames, 64)[0].shape == (3, 64)
  with pytest.raises(ValueError, match="below the largest"):
    sh.frame_deltas(frames, 1)
  with pytest.raises(ValueError, match="uint8"):
    sh.frame_deltas(frames.astype(np.float32))
  with pytest.raises(ValueError, match="uint8"):
    sh.frame_deltas(frames[:1])


def test_bad_settings_and_shapes_are_refused():
  with pytest.raises(ValueError, match="noise-free"):
    sh.row_setting(dict(ASYMMETRIC, sigma_pos=0.03))
  with pytest.raises(ValueError):
    sh.row_setting(dict(ASYMMETRIC, pos_threshold=-1.0))
  frames = _frames(1 + P, 16, 24)
  table = jnp.asarray(sh.log_table())
  state = sh.init_state(jnp.asarray(frames[0]), table, height=16, width=24)
  with pytest.raises(ValueError, match="multiples of scale"):
    sh.simulate_windows(state, *_inputs(frames), sh.row_setting("base"),
                        table, sensor_width=24, window_us=WINDOW_US,
                        scale=5)
  assert sh.bits_f64(sh.f64_bits([0.2, -np.inf])).tolist() == [0.2, -np.inf]
  # A scalar is one value, not a list of one: uint32 [2].
  assert sh.f64_bits(0.5).shape == (2,)
  assert sh.row_setting("base").pos_threshold.shape == (2,)
  assert sh.stack_settings(["base", "e1"]).pos_threshold.shape == (2, 2)


@pytest.fixture(scope="module")
def kept(smoke_kept_all):
  return smoke_kept_all


def test_equals_the_stored_dataset_for_all_fourteen(kept):
  """The smoke dataset's stored events, histogrammed window by window,
  equal the in-jit simulation on its kept frames, for every configuration
  and every split's sequence: all 14 settings through one compiled
  computation, as batch rows."""
  smoke = presets.get("smoke")
  table = jnp.asarray(sh.log_table())
  run = jax.jit(functools.partial(
      sh.simulate_batch, sensor_width=smoke.sensor_width,
      window_us=smoke.window_us, scale=smoke.sensor_scale))
  checked = 0
  for split in presets.SPLITS:
    for town, route in smoke.sequences(split):
      rows = []
      for config in sensors.ALL_CONFIGS:
        s = sensors.get(config)
        path = layout.frames_path(layout.frames_dir(kept), "smoke",
                                  s.fov_deg, split, town, route)
        with layout.FramesReader(path) as r:
          gray = np.concatenate([r.chunk(c) for c in range(r.num_chunks)])
          times = r.times_us
        rows.append((config, gray, times))
      size = max(int(sh.frame_deltas(g)[2].max()) for _, g, _ in rows)
      wn = smoke.frames_per_sequence
      states, idx, val, ts = [], [], [], []
      for _, gray, times in rows:
        states.append(sh.init_state(jnp.asarray(gray[0]), table,
                                    height=smoke.height, width=smoke.width))
        d_idx, d_val, _ = sh.frame_deltas(gray, size)
        idx.append(d_idx.reshape(wn, smoke.substeps, -1))
        val.append(d_val.reshape(wn, smoke.substeps, -1))
        ts.append((times[1:] - times[0]).astype(np.int32).reshape(
            wn, smoke.substeps))
      states = jax.tree.map(lambda *a: jnp.stack(a), *states)
      hist, _ = run(states, jnp.asarray(np.stack(idx)),
                    jnp.asarray(np.stack(val)), jnp.asarray(np.stack(ts)),
                    sh.stack_settings(sensors.ALL_CONFIGS), table)
      hist = np.asarray(hist)
      for row, (config, _, times) in enumerate(rows):
        ds = reader.open_split("smoke", config, split, kept)
        sid, = [q for q in ds.sequence_ids
                if q.endswith(f"-t{town:02d}r{route:02d}")]
        recs = ds.__getitems__(ds.sequence_indices(sid))
        assert len(recs) == wn
        for k, rec in enumerate(recs):
          want = histogram.stacked_histogram(
              rec["events"], smoke.height, smoke.width, rec["t_start_us"],
              rec["t_end_us"])
          np.testing.assert_array_equal(hist[row, k], want,
                                        err_msg=f"{config} {split} {sid} {k}")
          checked += int(want.sum())
  assert checked > 0
