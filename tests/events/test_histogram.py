"""Tests for evdg.events.histogram against an np.add.at reference."""

import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from evdg.events import histogram
from evdg.events import padding
from evdg.events.types import make_events

H, W = 12, 16


def _reference(events, height, width, t_start, t_end, n_bins, clip,
               binning):
  """Integer-arithmetic stacked histogram with np.add.at."""
  t = events["t"].astype(np.int64)
  sel = (t >= t_start) & (t < t_end)
  ev, dt = events[sel], t[sel] - t_start
  if binning == "window":
    b = dt * n_bins // (t_end - t_start)
  else:
    t0 = dt.min() if dt.size else 0
    t1 = dt.max() if dt.size else 0
    b = np.minimum((dt - t0) * n_bins // max(t1 - t0, 1), n_bins - 1)
  counts = np.zeros((2 * n_bins, height, width), np.int64)
  np.add.at(counts, (ev["p"].astype(np.int64) * n_bins + b,
                     ev["y"].astype(np.int64), ev["x"].astype(np.int64)), 1)
  return np.minimum(counts, clip).astype(np.uint8)


def _random_events(rng, n, t_lo, t_hi, height=H, width=W):
  return make_events(rng.integers(t_lo, t_hi, n), rng.integers(0, width, n),
                     rng.integers(0, height, n), rng.integers(0, 2, n))


@pytest.mark.parametrize("binning", ["window", "rvt"])
@pytest.mark.parametrize("n_bins,clip", [(10, 10), (3, 2)])
def test_matches_numpy_reference(binning, n_bins, clip):
  rng = np.random.default_rng(0)
  t_start, t_end = 1_000_000, 1_050_000
  # Unsorted, with events before and after the window.
  ev = _random_events(rng, 3000, t_start - 10_000, t_end + 10_000)
  # A hot pixel, so that the clip is exercised.
  hot = _random_events(rng, 40, t_start, t_start + 4000)
  hot["x"], hot["y"], hot["p"] = 5, 7, 1
  ev = np.concatenate([ev, hot])
  got = histogram.stacked_histogram(ev, H, W, t_start, t_end, n_bins=n_bins,
                                    clip=clip, binning=binning)
  want = _reference(ev, H, W, t_start, t_end, n_bins, clip, binning)
  assert got.dtype == np.uint8 and got.shape == (2 * n_bins, H, W)
  assert got.max() == clip  # the clip is exercised
  np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("binning", ["window", "rvt"])
def test_accumulators_agree(binning):
  rng = np.random.default_rng(1)
  n = 4096
  ev = padding.pad_events(_random_events(rng, 3000, 0, 20_000), n, 0)
  f = functools.partial(histogram.stacked_histogram_jax, height=H, width=W,
                        binning=binning)
  args = (ev["t"], ev["x"], ev["y"], ev["p"], ev["valid"], np.int32(20_000))
  sat = jax.jit(functools.partial(f, accumulate="saturate"))(*args)
  add = jax.jit(functools.partial(f, accumulate="int32"))(*args)
  np.testing.assert_array_equal(np.asarray(sat), np.asarray(add))


def test_window_edges_exact():
  # Events exactly on every bin edge, one before each edge, at t_start and
  # at t_end. span 999 999 us with 10 bins is a case where XLA's reciprocal
  # rewrite of `/ span` alone would put dt = 899 999 into bin 9, not 8.
  t_start, span, n_bins = 5_000_000, 999_999, 10
  edges = -(-np.arange(n_bins + 1) * span // n_bins)  # ceil(k * span / n)
  dt = np.unique(np.concatenate([edges, edges - 1, [0, 899_999, span]]))
  dt = dt[dt >= 0]
  ev = make_events(t_start + dt, np.arange(dt.size) % W,
                   np.arange(dt.size) // W % H, np.zeros(dt.size))
  got = histogram.stacked_histogram(ev, H, W, t_start, t_start + span,
                                    n_bins=n_bins, clip=255)
  want = _reference(ev, H, W, t_start, t_start + span, n_bins, 255, "window")
  np.testing.assert_array_equal(got, want)
  # Spelled out: t_start -> bin 0, an edge -> the later bin, t_end ignored.
  assert got[0, 0, 0] == 1
  assert got.sum() == dt.size - 1
  k = int(np.nonzero(dt == edges[9])[0][0])
  assert got[9, k // W % H, k % W] == 1
  k = int(np.nonzero(dt == 899_999)[0][0])
  assert got[8, k // W % H, k % W] == 1


@pytest.mark.parametrize("clip", [10, 255])
def test_no_wrap_in_one_cell(clip):
  # 300 events in one cell: a uint8 accumulator would wrap to 44 (and 256
  # to 0); the result must be the clip.
  n = 300
  ev = make_events(np.full(n, 10), np.full(n, 3), np.full(n, 2),
                   np.ones(n))
  for accumulate in ("saturate", "int32"):
    padded = padding.pad_events(ev, 512, 0)
    got = jax.jit(functools.partial(
        histogram.stacked_histogram_jax, height=H, width=W, n_bins=2,
        clip=clip, accumulate=accumulate))(
            padded["t"], padded["x"], padded["y"], padded["p"],
            padded["valid"], np.int32(1000))
    got = np.asarray(got)
    assert got[2, 2, 3] == clip
    assert got.sum() == clip


@pytest.mark.parametrize("binning", ["window", "rvt"])
def test_empty_window_is_zeros(binning):
  ev = make_events([5, 100], [1, 2], [1, 2], [0, 1])
  for events in (ev, ev[:0]):
    got = histogram.stacked_histogram(events, H, W, 10, 50, binning=binning)
    assert got.shape == (20, H, W) and not got.any()


def test_one_trace_for_every_window_and_count():
  n = 1024
  fn = jax.jit(chex.assert_max_traces(histogram.stacked_histogram_jax, n=1),
               static_argnames=("height", "width", "n_bins", "clip",
                                "binning", "accumulate"))
  rng = np.random.default_rng(2)
  for k, span in ((0, 50_000), (10, 20_000), (700, 33_333), (1024, 50_000)):
    ev = _random_events(rng, k, 0, span)
    p = padding.pad_events(ev, n, 0)
    got = fn(p["t"], p["x"], p["y"], p["p"], p["valid"],
             np.int32(span), height=H, width=W, binning="rvt")
    np.testing.assert_array_equal(
        np.asarray(got), _reference(ev, H, W, 0, span, 10, 10, "rvt"))
  # The host wrapper reuses its trace within a bucket, too.
  jitted = histogram._host_histogram_jit
  histogram.stacked_histogram(_random_events(rng, 5, 0, 10), H, W, 0, 10)
  size = jitted._cache_size()
  for k in (0, 7, 1000):
    histogram.stacked_histogram(_random_events(rng, k, 0, 99), H, W, 0,
                                100 + k)
  assert jitted._cache_size() == size


def test_vmap_over_batch_and_steps():
  rng = np.random.default_rng(3)
  b, l, n = 2, 3, 256
  spans = rng.integers(1_000, 60_000, (b, l))
  evs = [[_random_events(rng, int(rng.integers(0, n)), -500, spans[i, j]
                         + 500) for j in range(l)] for i in range(b)]
  pads = [[padding.pad_events(e, n, 0) for e in row] for row in evs]
  batch = {k: np.stack([np.stack([p[k] for p in row]) for row in pads])
           for k in pads[0][0]}
  got = np.asarray(jax.jit(functools.partial(
      histogram.stacked_histogram_batch, height=H, width=W, n_bins=4))(
          batch, spans.astype(np.int32)))
  assert got.shape == (b, l, 8, H, W)
  for i in range(b):
    for j in range(l):
      np.testing.assert_array_equal(
          got[i, j], _reference(evs[i][j], H, W, 0, spans[i, j], 4, 10,
                                "window"))


def test_jax_drops_out_of_image_and_bad_polarity():
  t = jnp.zeros(4, jnp.int32)
  got = jax.jit(functools.partial(
      histogram.stacked_histogram_jax, height=H, width=W))(
      t, jnp.array([W, 1, 1, 0]), jnp.array([0, H, 1, 0]),
      jnp.array([0, 0, 2, 1]), jnp.array([True, True, True, False]),
      jnp.int32(1000))
  assert not np.asarray(got).any()


def test_pad_events():
  ev = make_events([100, 250, 40], [1, 2, 3], [4, 5, 6], [1, 0, 1])
  out = padding.pad_events(ev, 8, 50)
  assert {k: v.dtype for k, v in out.items()} == {
      "t": np.int32, "x": np.uint16, "y": np.uint16, "p": np.uint8,
      "valid": np.bool_}
  np.testing.assert_array_equal(out["valid"], [1, 1, 1, 0, 0, 0, 0, 0])
  np.testing.assert_array_equal(out["t"], [50, 200, -10, 0, 0, 0, 0, 0])
  # Into given arrays (a batch row), without a copy.
  row = {k: np.zeros_like(v) for k, v in out.items()}
  assert padding.pad_events(ev, 8, 50, out=row) is row
  for k in out:
    np.testing.assert_array_equal(row[k], out[k])
  np.testing.assert_array_equal(out["x"], [1, 2, 3, 0, 0, 0, 0, 0])
  with pytest.raises(ValueError, match="do not fit"):
    padding.pad_events(ev, 2, 0)
  with pytest.raises(ValueError, match="within"):
    padding.pad_events(ev, 8, -(1 << 23))
  assert padding.bucket_size(0) == 1024
  assert padding.bucket_size(1025) == 2048
  assert padding.bucket_size(10, 4096) == 4096
  assert padding.bucket_size(5000, 4096) == 8192


def test_bad_input():
  ev = make_events([1, 2], [1, 2], [1, 2], [0, 1])
  hist = histogram.stacked_histogram
  with pytest.raises(ValueError, match="EVENT_DTYPE"):
    hist(np.zeros(3, np.int64), H, W, 0, 10)
  with pytest.raises(ValueError, match="outside"):
    hist(make_events([1], [W], [0], [0]), H, W, 0, 10)
  with pytest.raises(ValueError, match="outside"):
    hist(make_events([1], [0], [H], [0]), H, W, 0, 10)
  with pytest.raises(ValueError, match="polarity"):
    hist(make_events([1], [0], [0], [2]), H, W, 0, 10)
  with pytest.raises(ValueError, match="n_bins"):
    hist(ev, H, W, 0, 10, n_bins=0)
  with pytest.raises(ValueError, match="clip"):
    hist(ev, H, W, 0, 10, clip=256)
  with pytest.raises(ValueError, match="binning"):
    hist(ev, H, W, 0, 10, binning="linear")
  for t_end in (0, -5):
    with pytest.raises(ValueError, match="t_end_us"):
      hist(ev, H, W, 0, t_end)
  with pytest.raises(ValueError, match="too long"):
    hist(ev, H, W, 0, 10_000_000)


@pytest.mark.parametrize("binning", ["window", "rvt"])
def test_batch_channels_last_is_the_transposed_batch(binning):
  """One flat scatter over the whole batch straight into [..., H, W, C]
  gives the vmapped per-window histograms, transposed, exactly."""
  rng = np.random.default_rng(4)
  b, l, n = 2, 3, 512
  spans = rng.integers(1_000, 60_000, (b, l))
  evs = [[_random_events(rng, int(rng.integers(0, n)), -500, spans[i, j]
                         + 500) for j in range(l)] for i in range(b)]
  # Several events per cell, so clipping at 3 matters.
  pads = [[padding.pad_events(e, n, 0) for e in row] for row in evs]
  batch = {k: np.stack([np.stack([p[k] for p in row]) for row in pads])
           for k in pads[0][0]}
  kw = dict(height=H, width=W, n_bins=4, clip=3, binning=binning)
  first = jax.jit(functools.partial(histogram.stacked_histogram_batch,
                                    **kw))(batch, spans.astype(np.int32))
  last = jax.jit(functools.partial(histogram.stacked_histogram_batch,
                                   channels_last=True, **kw))(
                                       batch, spans.astype(np.int32))
  assert last.shape == (b, l, H, W, 8) and last.dtype == np.uint8
  np.testing.assert_array_equal(last, np.moveaxis(np.asarray(first), 2, -1))
  assert np.asarray(last).max() == 3


@pytest.mark.parametrize("binning", ["window", "rvt"])
@pytest.mark.parametrize("n_bins,clip", [(10, 10), (3, 2)])
def test_numpy_histogram_equals_the_jitted_one(binning, n_bins, clip):
  """The host's NumPy histogram (what the streaming evaluation hands its
  step) equals `stacked_histogram` on unsorted events, events outside the
  window, a clipped hot pixel, bin edges and an empty window."""
  rng = np.random.default_rng(7)
  t_start, span = 2_000_000, 999_999
  ev = _random_events(rng, 5000, t_start - 20_000, t_start + span + 20_000)
  hot = _random_events(rng, 60, t_start, t_start + 4000)
  hot["x"], hot["y"], hot["p"] = 3, 4, 0
  edges = t_start - (-np.arange(n_bins + 1) * span // n_bins)
  on_edges = make_events(np.concatenate([edges, edges - 1]),
                         np.arange(2 * n_bins + 2) % W,
                         np.arange(2 * n_bins + 2) // W % H,
                         np.ones(2 * n_bins + 2))
  ev = np.concatenate([ev, hot, on_edges])
  for events in (ev, ev[:0], hot):
    args = (events, H, W, t_start, t_start + span)
    kw = dict(n_bins=n_bins, clip=clip, binning=binning)
    got = histogram.stacked_histogram_numpy(*args, **kw)
    want = histogram.stacked_histogram(*args, **kw)
    assert got.dtype == np.uint8 and got.shape == want.shape
    np.testing.assert_array_equal(got, want)
  with pytest.raises(ValueError, match="must be >"):
    histogram.stacked_histogram_numpy(ev, H, W, 10, 10)
