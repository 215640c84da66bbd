"""Tests for evdg.data.augment: the transform, the boxes, RNG and jit."""

import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from evdg.data import augment

L, H, W, M = 3, 24, 40, 4
FLIP_ONLY = augment.AugmentConfig(prob_hflip=1.0, prob_zoom=0.0)
ZOOM_IN = augment.AugmentConfig(prob_zoom=1.0, zoom_out_weight=0.0)
ZOOM_OUT = augment.AugmentConfig(prob_zoom=1.0, zoom_in_weight=0.0)
SHIFT = augment.AugmentConfig(prob_zoom=0.0, prob_shift=1.0, shift_max=0.25)


def _boxes(rng):
  """Integer boxes inside the frame, one per channel, valid except one."""
  x = rng.integers(0, W - 6, M)
  y = rng.integers(0, H - 6, M)
  w = rng.integers(2, np.minimum(W - x, 20) + 1)
  h = rng.integers(2, np.minimum(H - y, 14) + 1)
  b = np.stack([x, y, w, h], -1).astype(np.float32)
  valid = np.ones((L, M), bool)
  valid[:-1, -1] = False  # boxes missing on some steps
  return np.broadcast_to(b, (L, M, 4)).copy(), valid


def _paint(boxes):
  """uint8 [L, H, W, M]: channel m = pixels of box m (same every step)."""
  hist = np.zeros((L, H, W, M), np.uint8)
  for m, (x, y, w, h) in enumerate(boxes[0].astype(int)):
    hist[:, y:y + h, x:x + w, m] = 1
  return hist


def _centres_in(box):
  cx = np.arange(W) + 0.5
  cy = np.arange(H) + 0.5
  x, y, w, h = box
  return (((cy >= y) & (cy < y + h))[:, None]
          & ((cx >= x) & (cx < x + w))[None, :])


def _on_border(box, tol=1e-3):
  """Pixels whose centre is within tol of the box's edges (float ties)."""
  cx = np.arange(W) + 0.5
  cy = np.arange(H) + 0.5
  x, y, w, h = box
  near_x = (np.abs(cx - x) < tol) | (np.abs(cx - x - w) < tol)
  near_y = (np.abs(cy - y) < tol) | (np.abs(cy - y - h) < tol)
  return near_y[:, None] | near_x[None, :]


@functools.lru_cache(maxsize=None)
def _batched(config):
  """`augment_sequence` over a batch, one transform per sequence."""
  def batch(key, hist, boxes, valid):
    keys = jax.random.split(key, hist.shape[0])
    return jax.vmap(lambda k, h, b, v: augment.augment_sequence(
        k, h, b, v, config))(keys, hist, boxes, valid)
  return jax.jit(batch)


@pytest.mark.parametrize("config", [augment.RANDOM_CONFIG, ZOOM_IN, ZOOM_OUT,
                                    SHIFT])
def test_boxes_follow_the_image(config):
  rng = np.random.default_rng(0)
  n = 16
  data = [_boxes(rng) for _ in range(n)]
  boxes = np.stack([d[0] for d in data])
  valid = np.stack([d[1] for d in data])
  hist = np.stack([_paint(b) for b in boxes])
  out, nb, nv = map(np.asarray, _batched(config)(
      jax.random.key(1), hist, boxes, valid))
  checked = 0
  for i in range(n):
    for t in range(L):
      for m in range(M):
        painted = out[i, t, :, :, m] > 0
        if not nv[i, t, m]:
          # Invalid: it was invalid before, or it shrank below 1 px.
          assert not valid[i, t, m] or painted.sum() <= max(H, W)
          np.testing.assert_array_equal(nb[i, t, m], 0)
          continue
        want = _centres_in(nb[i, t, m])
        diff = painted != want
        assert not (diff & ~_on_border(nb[i, t, m])).any(), (i, t, m)
        b = nb[i, t, m]
        assert b[0] >= 0 and b[1] >= 0 and b[2] >= 1 and b[3] >= 1
        assert b[0] + b[2] <= W + 1e-4 and b[1] + b[3] <= H + 1e-4
        checked += 1
  assert checked > n * L  # most boxes survive


def test_flip_twice_is_identity():
  rng = np.random.default_rng(1)
  boxes, valid = _boxes(rng)
  hist = rng.integers(0, 11, (L, H, W, 2)).astype(np.uint8)
  key = jax.random.key(0)
  f = jax.jit(lambda h, b, v: augment.augment_sequence(key, h, b, v,
                                                       FLIP_ONLY))
  h1, b1, v1 = f(hist, boxes, valid)
  assert not np.array_equal(np.asarray(h1), hist)
  np.testing.assert_array_equal(np.asarray(h1), hist[:, :, ::-1])
  h2, b2, v2 = f(h1, b1, v1)
  np.testing.assert_array_equal(np.asarray(h2), hist)
  np.testing.assert_allclose(np.asarray(b2), np.where(valid[..., None],
                                                      boxes, 0))
  np.testing.assert_array_equal(np.asarray(v2), valid)


def test_same_transform_for_every_step_and_deterministic():
  rng = np.random.default_rng(2)
  n = 8
  frame = rng.integers(0, 11, (H, W, 2)).astype(np.uint8)
  hist = np.broadcast_to(frame, (n, L, H, W, 2))
  data = [_boxes(rng) for _ in range(n)]
  boxes = np.stack([d[0] for d in data])
  valid = np.ones((n, L, M), bool)
  f = _batched(augment.RANDOM_CONFIG)
  out, nb, _ = map(np.asarray, f(jax.random.key(3), hist, boxes, valid))
  for t in range(1, L):
    np.testing.assert_array_equal(out[:, t], out[:, 0])
    np.testing.assert_array_equal(nb[:, t], nb[:, 0])
  again = np.asarray(f(jax.random.key(3), hist, boxes, valid)[0])
  np.testing.assert_array_equal(again, out)
  other = np.asarray(f(jax.random.key(4), hist, boxes, valid)[0])
  assert not np.array_equal(other, out)
  # Sequences of one batch get different transforms.
  assert len({out[i].tobytes() for i in range(n)}) > 1


def test_one_trace_and_dtypes():
  fn = jax.jit(chex.assert_max_traces(
      lambda k, h, b, v: augment.augment_sequence(k, h, b, v), n=1))
  rng = np.random.default_rng(5)
  boxes, valid = _boxes(rng)
  for seed, dtype in ((0, np.float32), (1, np.float32)):
    hist = rng.random((L, H, W, 3)).astype(dtype)
    h, b, v = fn(jax.random.key(seed), hist, boxes, valid)
    assert h.shape == hist.shape and h.dtype == dtype
    assert b.shape == boxes.shape and b.dtype == jnp.float32
    assert v.shape == valid.shape and v.dtype == jnp.bool_


def test_probabilities_match_rvt():
  rng = np.random.default_rng(6)
  boxes, valid = _boxes(rng)
  n = 4000
  keys = jax.random.split(jax.random.key(7), n)
  sample = jax.jit(jax.vmap(lambda k: augment.sample_params(
      k, boxes, valid, H, W, augment.RANDOM_CONFIG)))
  p = jax.tree.map(np.asarray, sample(keys))
  tol = 4 * np.sqrt(0.25 / n)
  assert abs(p["flip"].mean() - 0.5) < tol
  assert abs((p["mode"] == augment.ZOOM_IN).mean() - 0.64) < tol
  assert abs((p["mode"] == augment.ZOOM_OUT).mean() - 0.16) < tol
  zin = p["mode"] == augment.ZOOM_IN
  zout = p["mode"] == augment.ZOOM_OUT
  # Window sizes from f in [1, 1.5] and [1, 1.2].
  assert p["win_w"][zin].min() >= np.floor(W / 1.5)
  assert p["win_w"][zout].min() >= np.floor(W / 1.2)
  assert np.all(p["win_w"][~(zin | zout)] == W)
  # Windows lie inside the frame.
  assert np.all(p["x0"] >= 0) and np.all(p["x0"] + p["win_w"] <= W)
  assert np.all(p["y0"] >= 0) and np.all(p["y0"] + p["win_h"] <= H)


def test_zoom_in_window_contains_a_latest_box():
  rng = np.random.default_rng(8)
  boxes, valid = _boxes(rng)
  valid[-1] = [True, False, False, False]  # the latest labelled step
  keys = jax.random.split(jax.random.key(9), 200)
  cfg = augment.AugmentConfig(prob_hflip=0.0, prob_zoom=1.0,
                              zoom_out_weight=0.0)
  sample = jax.jit(jax.vmap(lambda k, b, v: augment.sample_params(
      k, b, v, H, W, cfg), in_axes=(0, None, None)))
  p = jax.tree.map(np.asarray, sample(keys, boxes, valid))
  x, y, w, h = boxes[-1, 0]
  assert np.all(p["mode"] == augment.ZOOM_IN)
  fits = (w <= p["win_w"]) & (h <= p["win_h"])
  assert fits.any()
  assert np.all(~fits | ((p["x0"] <= x) & (x + w <= p["x0"] + p["win_w"])
                         & (p["y0"] <= y) & (y + h <= p["y0"] + p["win_h"])))
  # Without any box, zoom-in is skipped (RVT warns and returns the input).
  p = jax.tree.map(np.asarray, sample(keys, boxes, np.zeros_like(valid)))
  assert np.all(p["mode"] == augment.NONE)


def test_shift_moves_whole_pixels_onto_zeros():
  """A shift moves the frame by its signed (y0, x0) whole pixels, zeros
  where nothing moves in, boxes by the same offsets (clipped); the offsets
  stay within round(shift_max * size) and take both signs; with
  prob_shift = 0 (the default) the draws are RVT's, key for key."""
  rng = np.random.default_rng(11)
  boxes, valid = _boxes(rng)
  hist = rng.integers(1, 11, (L, H, W, 2)).astype(np.uint8)
  cfg = augment.AugmentConfig(prob_hflip=0.0, prob_zoom=0.0, prob_shift=1.0,
                              shift_max=0.25)
  seen = set()
  for seed in range(12):
    key = jax.random.key(seed)
    p = augment.sample_params(key, boxes, valid, H, W, cfg)
    assert int(p["mode"]) == augment.SHIFT
    dy, dx = int(p["y0"]), int(p["x0"])
    assert abs(dy) <= round(0.25 * H) and abs(dx) <= round(0.25 * W)
    seen.add((np.sign(dy), np.sign(dx)))
    out, nb, nv = map(np.asarray, augment.augment_sequence(
        key, hist, boxes, valid, cfg))
    want = np.zeros_like(hist)
    ys, yd = slice(max(0, -dy), min(H, H - dy)), slice(max(0, dy),
                                                       min(H, H + dy))
    xs, xd = slice(max(0, -dx), min(W, W - dx)), slice(max(0, dx),
                                                       min(W, W + dx))
    want[:, yd, xd] = hist[:, ys, xs]
    np.testing.assert_array_equal(out, want)
    x0 = np.clip(boxes[..., 0] + dx, 0, W)
    x1 = np.clip(boxes[..., 0] + boxes[..., 2] + dx, 0, W)
    y0 = np.clip(boxes[..., 1] + dy, 0, H)
    y1 = np.clip(boxes[..., 1] + boxes[..., 3] + dy, 0, H)
    keep = valid & (x1 - x0 >= 1) & (y1 - y0 >= 1)
    np.testing.assert_array_equal(nv, keep)
    np.testing.assert_allclose(
        nb, np.where(keep[..., None],
                     np.stack([x0, y0, x1 - x0, y1 - y0], -1), 0))
  assert {1, -1} <= {s[1] for s in seen}
  # Off by default, and then every other draw is unchanged.
  for seed in range(4):
    key = jax.random.key(seed)
    a = augment.sample_params(key, boxes, valid, H, W, augment.RANDOM_CONFIG)
    b = augment.sample_params(key, boxes, valid, H, W, augment.AugmentConfig(
        prob_shift=0.0, shift_max=0.2))
    assert all(np.array_equal(a[k], b[k]) for k in a)
  # A zoom wins: shifts only replace "no zoom".
  p = augment.sample_params(jax.random.key(0), boxes, valid, H, W,
                            augment.AugmentConfig(prob_zoom=1.0,
                                                  prob_shift=1.0,
                                                  shift_max=0.2))
  assert int(p["mode"]) in (augment.ZOOM_IN, augment.ZOOM_OUT)


def test_disabled_is_identity():
  rng = np.random.default_rng(10)
  boxes, valid = _boxes(rng)
  hist = rng.integers(0, 11, (L, H, W, 2)).astype(np.uint8)
  out = augment.augment_sequence(jax.random.key(0), hist, boxes, valid,
                                 augment.EVAL_CONFIG)
  assert out[0] is hist and out[1] is boxes and out[2] is valid


def test_bad_config():
  with pytest.raises(ValueError, match="prob_hflip"):
    augment.AugmentConfig(prob_hflip=1.5)
  with pytest.raises(ValueError, match="zoom_in"):
    augment.AugmentConfig(zoom_in_min=0.5)
  with pytest.raises(ValueError, match="weight"):
    augment.AugmentConfig(zoom_in_weight=-1.0)
  with pytest.raises(ValueError, match="prob_shift"):
    augment.AugmentConfig(prob_shift=-0.1)
  with pytest.raises(ValueError, match="shift_max"):
    augment.AugmentConfig(shift_max=1.0)
  with pytest.raises(ValueError, match="unknown"):
    augment.AugmentConfig.from_dict({"prob_flip": 0.5})
  assert augment.AugmentConfig.from_dict({"prob_zoom": 0.5}).prob_zoom == 0.5
