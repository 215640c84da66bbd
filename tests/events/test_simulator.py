"""The DVS simulator against the scalar CARLA port and closed-form oracles.

Oracles (../shared/spec/events.md §9): identical event sets to the scalar
reference over thresholds, asymmetric pairs and refractory periods; static
scene -> nothing; log-linear ramp -> evenly spaced events (thinned by the
refractory period, boundary >=); 8-bit flicker 1 <-> 2; sub-step / cap
invariance; the cap never drops events; streaming == one shot.
"""

import numpy as np
import pytest

from evdg.core import sensors
from evdg.events import reference
from evdg.events import simulator
from evdg.events.types import EVENT_DTYPE

H, W = 12, 16


def _sensor(cp=0.5, cn=None, tr=0.0, **kw):
  return sensors.SensorConfig(name="t", pos_threshold=cp,
                              neg_threshold=cp if cn is None else cn,
                              refractory_us=tr, fov_deg=90.0, **kw)


def _video_8bit(seed=0, n=8, h=H, w=W):
  """Random 8-bit frames (large and tiny log steps, dark-level flicker)."""
  rng = np.random.default_rng(seed)
  base = rng.integers(0, 256, (h, w))
  walk = np.cumsum(rng.integers(-40, 41, (n, h, w)), axis=0)
  gray = np.clip(base + walk, 0, 255).astype(np.uint8)
  gray[n // 2:, :, :2] = rng.integers(0, 4, (n - n // 2, h, 2))  # dark flicker
  times = np.cumsum(rng.integers(1, 9000, n)).astype(np.int64)
  return simulator.log_intensity(gray), times


def _video_float(seed=1, n=7, h=H, w=W):
  """Continuous random log intensity (no quantisation)."""
  rng = np.random.default_rng(seed)
  frames = np.cumsum(rng.normal(0.0, 0.6, (n, h, w)), axis=0) - 3.0
  times = 1000 * np.arange(n, dtype=np.int64) + rng.integers(0, 999, n)
  return frames.astype(np.float32), np.sort(times)


def _same_events(a, b):
  assert a.dtype == EVENT_DTYPE and b.dtype == EVENT_DTYPE
  assert np.all(np.diff(a["t"]) >= 0), "not sorted by t"
  assert a.shape == b.shape, (a.shape, b.shape)
  np.testing.assert_array_equal(np.sort(a), np.sort(b))


# ---------------------------------------------------------------------------
# Preprocessing.


def test_log_intensity_and_gray():
  g = np.array([0, 1, 2, 128, 255], np.uint8)
  got = simulator.log_intensity(g)
  assert got.dtype == np.float32
  np.testing.assert_allclose(got, np.log(1e-3 + g / 255.0), rtol=1e-7)
  # One gray level in the dark is a big log step (events.md §1.3).
  np.testing.assert_allclose(np.diff(got)[:2], [1.594, 0.586], atol=1e-3)
  np.testing.assert_allclose(simulator.log_intensity(g, eps=0.5),
                             np.log(0.5 + g / 255.0), rtol=1e-6)
  rgb = np.array([[255, 0, 0], [0, 255, 0], [0, 0, 255], [10, 20, 30]],
                 np.uint8)
  gray = simulator.rgb_to_gray(rgb)
  assert gray.dtype == np.float32
  np.testing.assert_allclose(
      gray, [0.2989 * 255, 0.587 * 255, 0.114 * 255,
             0.2989 * 10 + 0.587 * 20 + 0.114 * 30], rtol=1e-6)
  # The float gray goes straight into the log, as in CARLA.
  np.testing.assert_allclose(simulator.log_intensity(gray),
                             np.log(1e-3 + gray / 255.0), rtol=1e-6)


# ---------------------------------------------------------------------------
# Against the scalar reference.


@pytest.mark.parametrize("cp,cn", [(0.25, 0.25), (0.5, 0.5), (0.75, 0.75),
                                   (1.0, 1.0), (1.0, 0.5), (0.3, 0.9)])
def test_matches_reference(cp, cn):
  videos = [_video_8bit(), _video_float()]
  for tr in (0.0, 10.0, 10_000.0, 25_000.0, 50_000.0):
    sensor = _sensor(cp, cn, tr)
    for frames, times in videos:
      fast = simulator.simulate(frames, times, sensor)
      _same_events(fast, reference.simulate_reference(frames, times, sensor))
  # Not vacuous: the 8-bit video fires plenty, both polarities.
  ev = simulator.simulate(*videos[0], _sensor(cp, cn))
  assert len(ev) > 200 and 0 < ev["p"].mean() < 1


def test_noise_matches_reference_and_is_fixed_pattern():
  sensor = _sensor(0.3, 0.5, 10.0, sigma_pos=0.1, sigma_neg=0.3,
                   noise_seed=7)
  frames, times = _video_8bit(seed=3)
  _same_events(simulator.simulate(frames, times, sensor),
               reference.simulate_reference(frames, times, sensor))
  cp, cn = simulator.threshold_maps(sensor, H, W)
  cp2, _ = simulator.threshold_maps(sensor, H, W)
  cp3, _ = simulator.threshold_maps(sensor.replace(noise_seed=8), H, W)
  np.testing.assert_array_equal(cp, cp2)
  assert not np.array_equal(cp, cp3)
  assert cp.shape == (H, W) and cn.min() >= simulator.MIN_THRESHOLD
  assert np.any(cn == simulator.MIN_THRESHOLD)  # sigma 0.3 around 0.5
  # Without noise the thresholds are the plain values.
  assert simulator.threshold_maps(_sensor(0.3, 0.9), H, W) == (0.3, 0.9)


def test_float64_input_matches_reference():
  frames, times = _video_float(seed=4)
  frames = frames.astype(np.float64) + 1e-9  # not representable in float32
  sensor = _sensor(0.25, 0.5, 10.0)
  _same_events(simulator.simulate(frames, times, sensor),
               reference.simulate_reference(frames, times, sensor))


# ---------------------------------------------------------------------------
# Closed-form oracles.


def test_static_scene_and_first_frame():
  frames = np.full((5, H, W), -2.0, np.float32)
  times = np.arange(5, dtype=np.int64) * 5000
  assert len(simulator.simulate(frames, times, _sensor(0.25))) == 0
  # The first frame only sets the reference, whatever it is.
  one = simulator.simulate(frames[:1] - 5.0, times[:1], _sensor(0.25))
  assert one.dtype == EVENT_DTYPE and len(one) == 0
  # Changes within CARLA's 1e-6 tolerance of the frame pair are skipped.
  tiny = frames + np.arange(5, dtype=np.float32)[:, None, None] * 9e-7
  assert len(simulator.simulate(tiny, times, _sensor(1e-7 * 5))) == 0


def _ramp(n_frames, step_l, frame_us=5000, t_start=0):
  """L = -2 + a t at every pixel; all values exact in binary."""
  lvl = -2.0 + step_l * np.arange(n_frames)
  frames = np.broadcast_to(lvl[:, None, None], (n_frames, 2, 3))
  times = t_start + frame_us * np.arange(n_frames, dtype=np.int64)
  return frames.astype(np.float32), times


@pytest.mark.parametrize("tr,period", [(0.0, 1000), (999.0, 1000),
                                       (1000.0, 1000), (1001.0, 2000),
                                       (2000.0, 2000), (2500.0, 3000)])
def test_log_linear_ramp(tr, period):
  # a = 1.25 per 5 ms and C = 0.25: a crossing every C / a = 1 ms at every
  # pixel; with T_r the kept ones are m * C / a apart, m = ceil(T_r a / C)
  # (T_r = 1000 and 2000 sit exactly on the >= boundary).
  frames, times = _ramp(5, 1.25)
  ev = simulator.simulate(frames, times, _sensor(0.25, 0.25, tr))
  want_t = np.arange(1000, 20_001, period)
  assert len(ev) == 6 * len(want_t) and np.all(ev["p"] == 1)
  for x in range(3):
    for y in range(2):
      np.testing.assert_array_equal(
          ev["t"][(ev["x"] == x) & (ev["y"] == y)], want_t)
  # OFF ramp with an asymmetric pair: only C- matters.
  down = simulator.simulate(frames[::-1].copy(), times,
                            _sensor(0.1, 0.25, tr))
  assert np.all(down["p"] == 0)
  np.testing.assert_array_equal(np.unique(down["t"]), want_t)


def test_refractory_never_fired_sentinel_at_time_zero():
  # The first crossing lands exactly on t = 0 and counts as fired; CARLA's
  # `last == 0` test would call the pixel "never fired" and keep t = 500
  # (then drop t = 1000) instead.
  lvl = np.array([-2.0, -1.75, -1.25])  # C = 0.25: crossings at 0, 500, 1000
  frames = np.broadcast_to(lvl[:, None, None], (3, 2, 2)).astype(np.float32)
  times = np.array([-1000, 0, 1000], np.int64)
  sensor = _sensor(0.25, 0.25, 1000.0)
  ev = simulator.simulate(frames, times, sensor)
  np.testing.assert_array_equal(ev["t"], [0] * 4 + [1000] * 4)
  _same_events(ev, reference.simulate_reference(frames, times, sensor))


def test_flicker_8bit():
  # Gray 1 <-> 2: |dL| = 0.586 (events.md §9 oracle 7).
  gray = np.ones((9, 3, 4), np.uint8)
  gray[1::2] = 2
  frames = simulator.log_intensity(gray)
  times = np.arange(9, dtype=np.int64) * 5000
  ev = simulator.simulate(frames, times, _sensor(0.5))
  assert len(ev) == 8 * 12  # one event per transition and pixel
  px = ev[(ev["x"] == 1) & (ev["y"] == 2)]
  np.testing.assert_array_equal(px["p"], [1, 0] * 4)  # alternating
  assert np.all((px["t"] > times[:-1]) & (px["t"] <= times[1:]))
  _same_events(ev, reference.simulate_reference(frames, times, _sensor(0.5)))
  assert len(simulator.simulate(frames, times, _sensor(0.6))) == 0


# ---------------------------------------------------------------------------
# The cap K, sub-steps and rounds.


def test_substep_and_cap_invariance():
  frames, times = _video_8bit(seed=5)
  sensor = _sensor(0.25, 0.3, 10.0)
  want = simulator.simulate(frames, times, sensor)
  for k_cap, max_s, dense_k in [(1, 1, 1), (1, 4, 2), (3, 2, 1), (8, 1, 3)]:
    sim = simulator.DVSSimulator(sensor, H, W, k_cap=k_cap,
                                 max_substeps=max_s, dense_k=dense_k)
    got = sim.reset(frames[0], times[0]).step(frames[1:], times[1:])
    # Identical arrays, order included: the round schedule changes nothing.
    np.testing.assert_array_equal(got, want)
    assert sim.tail_rounds > 0 and sim.overflow_rounds == 0


def _video_sparse(seed=7, n=10, h=32, w=48):
  """8-bit frames where a small patch moves (a standing camera watching a
  car), a pair with no change, and one pair where every pixel changes."""
  rng = np.random.default_rng(seed)
  gray = np.broadcast_to(rng.integers(0, 256, (h, w)), (n, h, w)).copy()
  for i in range(n):
    gray[i, 10:16, 3 + 2 * i:9 + 2 * i] = rng.integers(0, 256, (6, 6))
  gray[4] = gray[3]  # nothing changes
  gray[7] = rng.integers(0, 256, (h, w))  # everything changes
  times = np.cumsum(rng.integers(1, 9000, n)).astype(np.int64)
  return simulator.log_intensity(gray.astype(np.uint8)), times


@pytest.mark.parametrize("sparse_pair", [0, 8, 1 << 30])
def test_sparse_pairs_give_the_dense_events(monkeypatch, sparse_pair):
  # A first round compacted over the changed pixels (few changed) must give
  # the dense round's events and state: 0 = always compacted, 8 = the
  # default choice per pair, 2^30 = dense unless nothing changed.
  frames, times = _video_sparse()
  sensor = _sensor(0.25, 0.4, 3000.0, sigma_pos=0.03, sigma_neg=0.03,
                   noise_seed=3)
  want = reference.simulate_reference(frames, times, sensor)
  monkeypatch.setattr(simulator, "SPARSE_PAIR", sparse_pair)
  sim = simulator.DVSSimulator(sensor, 32, 48).reset(frames[0], times[0])
  got = np.concatenate([sim.step(frames[1:5], times[1:5]),
                        sim.step(frames[5:], times[5:])])
  _same_events(got, want)
  # Pairs 6-7 and 7-8 change everywhere; pair 3-4 nowhere.
  assert {0: 9, 8: 7, 1 << 30: 1}[sparse_pair] == sim.sparse_pairs
  dense = simulator.DVSSimulator(sensor, 32, 48).reset(frames[0], times[0])
  monkeypatch.setattr(simulator, "SPARSE_PAIR", 1 << 30)
  dense.step(frames[1:], times[1:])
  for k in ("ref", "last_us", "prev"):
    np.testing.assert_array_equal(sim.state()[k], dense.state()[k])
  # A NaN in a sparse pair is still caught.
  monkeypatch.setattr(simulator, "SPARSE_PAIR", 0)
  bad = frames[1:3].copy()
  bad[1, 0, 0] = np.nan
  with pytest.raises(ValueError, match="NaN"):
    simulator.DVSSimulator(sensor, 32, 48).reset(frames[0], times[0]).step(
        bad, times[1:3])


def test_cap_overflow_never_drops_events():
  # Black -> white in one frame pair: ln(1.001 / 0.001) = 6.909, i.e. 27
  # crossings of C = 0.25 at once, far over K = 1 per round.
  gray = np.zeros((3, 4, 5), np.uint8)
  gray[1:] = 255
  gray[2, :2] = 1  # back down by 20.6 thresholds: 20 OFF events
  frames = simulator.log_intensity(gray)
  times = np.array([0, 5000, 10000], np.int64)
  sensor = _sensor(0.25)
  sim = simulator.DVSSimulator(sensor, 4, 5, k_cap=1, max_substeps=1,
                               dense_k=1)
  ev = sim.reset(frames[0], times[0]).step(frames[1:], times[1:])
  assert sim.tail_rounds >= 26
  on, off = ev[ev["p"] == 1], ev[ev["p"] == 0]
  assert len(on) == 27 * 20 and len(off) == 20 * 10
  _same_events(ev, reference.simulate_reference(frames, times, sensor))
  np.testing.assert_array_equal(ev, simulator.simulate(frames, times,
                                                       sensor))


# ---------------------------------------------------------------------------
# Streaming.


def test_streaming_equals_one_shot():
  frames, times = _video_8bit(seed=6, n=9)
  sensor = _sensor(0.3, 0.5, 25_000.0)
  want = simulator.simulate(frames, times, sensor)
  sim = simulator.DVSSimulator(sensor, H, W).reset(frames[0], times[0])
  got = [sim.step(frames[a:b], times[a:b]) for a, b in [(1, 2), (2, 5),
                                                        (5, 9)]]
  np.testing.assert_array_equal(np.concatenate(got), want)
  assert sim.time_us == times[-1]
  state = sim.state()
  np.testing.assert_array_equal(state["prev"], frames[-1])
  assert state["ref"].dtype == np.float64
  # The last kept time of each pixel is its latest event (-inf: none).
  latest = np.full((H, W), -np.inf)
  np.maximum.at(latest, (want["y"], want["x"]), want["t"].astype(float))
  np.testing.assert_array_equal(state["last_us"], latest)
  assert np.isneginf(latest).any() and np.isfinite(latest).any()
  # CARLA's invariant (events.md §1.5): ref within (L - C+, L + C-).
  gap = state["ref"] - frames[-1]
  assert np.all(gap > -0.3 - 1e-5) and np.all(gap < 0.5 + 1e-5)
  # Each chunk's events lie in its own time span.
  assert got[1]["t"].min() >= times[1] and got[1]["t"].max() <= times[4]
  # The same simulator object restarts cleanly.
  again = sim.reset(frames[0], times[0]).step(frames[1:], times[1:])
  np.testing.assert_array_equal(again, want)


# ---------------------------------------------------------------------------
# Bad input.


def test_bad_inputs():
  frames, times = _video_float(n=4)
  s = _sensor()
  bad = [
      (frames[0], times, "must be \\[T, H, W\\]"),
      (frames[:0], times[:0], "at least one frame"),
      (frames.astype(np.int32), times, "floating"),
      (frames, times[:3], "one entry per frame"),
      (frames, times[::-1], "strictly increasing"),
      (frames, np.array([0, 10, 10, 20]), "strictly increasing"),
      (frames, times + 0.5, "whole microseconds"),
      (frames, times.astype(str), "integer microseconds"),
      (frames, np.array([0, 10, 2**31, 2**31 + 1]), "apart"),
  ]
  for f, t, msg in bad:
    with pytest.raises(ValueError, match=msg):
      simulator.simulate(f, t, s)
  for value in (np.nan, np.inf):
    for i in (0, 2):
      f = frames.copy()
      f[i, 3, 4] = value
      with pytest.raises(ValueError, match="NaN or inf"):
        simulator.simulate(f, times, s)
  # A bad frame mid-stream leaves the simulator needing a reset.
  sim = simulator.DVSSimulator(s, H, W).reset(frames[0], times[0])
  f = frames.copy()
  f[2, 0, 0] = np.nan
  with pytest.raises(ValueError, match="NaN or inf"):
    sim.step(f[1:], times[1:])
  with pytest.raises(ValueError, match="not reset"):
    sim.step(frames[1:], times[1:])
  # Whole-microsecond floats are fine.
  simulator.simulate(frames, times.astype(np.float64), s)
  sim = simulator.DVSSimulator(s, H, W)
  with pytest.raises(ValueError, match="not reset"):
    sim.step(frames, times)
  sim.reset(frames[0], times[0])
  with pytest.raises(ValueError, match="simulator is 12x16"):
    sim.step(frames[:, :5], times)
  with pytest.raises(ValueError, match="strictly increasing"):
    sim.step(frames[1:], times[:3])  # starts at the reset time
  with pytest.raises(ValueError, match="height"):
    simulator.DVSSimulator(s, 0, W)
  with pytest.raises(ValueError, match="unknown sensor"):
    simulator.simulate(frames, times, "e99")
  with pytest.raises(ValueError, match="eps"):
    simulator.log_intensity(np.zeros(3, np.uint8), eps=0.0)
  with pytest.raises(ValueError, match="\\[0, 255\\]"):
    simulator.log_intensity(np.array([-1.0, 300.0]))
  with pytest.raises(ValueError, match="last axis"):
    simulator.rgb_to_gray(np.zeros((4, 5), np.uint8))


# ---------------------------------------------------------------------------
# Larger sizes (excluded from the default run).


@pytest.mark.slow
def test_matches_reference_larger():
  rng = np.random.default_rng(11)
  h, w, n = 40, 56, 12
  y, x = np.mgrid[:h, :w]
  gray = np.stack([
      np.clip(128 + 100 * np.sin((x + 3 * i) / 4.0) * np.cos(y / 5.0)
              + rng.normal(0, 3, (h, w)), 0, 255) for i in range(n)])
  frames = simulator.log_intensity(np.round(gray).astype(np.uint8))
  times = np.arange(n, dtype=np.int64) * 5000
  for name in sensors.ALL_CONFIGS:
    sensor = sensors.get(name)
    _same_events(simulator.simulate(frames, times, sensor),
                 reference.simulate_reference(frames, times, sensor))
