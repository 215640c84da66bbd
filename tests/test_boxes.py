"""Tests of evdg.core.boxes: formats, the two IoU rules, the paper's filter."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from evdg.core import boxes


def test_conversions_round_trip_numpy_and_jax():
  xywh = np.array([[10., 20., 4., 6.], [0., 0., 2., 2.]], np.float32)
  cxcywh = boxes.xywh_to_cxcywh(xywh)
  assert isinstance(cxcywh, np.ndarray)
  np.testing.assert_allclose(cxcywh, [[12., 23., 4., 6.], [1., 1., 2., 2.]])
  xyxy = boxes.cxcywh_to_xyxy(cxcywh)
  np.testing.assert_allclose(xyxy, [[10., 20., 14., 26.], [0., 0., 2., 2.]])
  np.testing.assert_allclose(boxes.xyxy_to_xywh(xyxy), xywh)
  j = boxes.xywh_to_cxcywh(jnp.asarray(xywh))
  assert isinstance(j, jax.Array)
  np.testing.assert_allclose(j, cxcywh)
  assert isinstance(boxes.xyxy_to_xywh(boxes.cxcywh_to_xyxy(j)), jax.Array)
  # Any leading axes.
  assert boxes.xywh_to_cxcywh(np.zeros((2, 3, 4))).shape == (2, 3, 4)


def test_iou_rules_agree_on_ordinary_boxes():
  rng = np.random.default_rng(0)
  c = rng.uniform(10, 50, (6, 2))
  wh = rng.uniform(2, 20, (6, 2))
  a = np.concatenate([c, wh], 1).astype(np.float32)
  b = np.concatenate([c[::-1] + 1.5, wh[::-1]], 1).astype(np.float32)
  yolox = np.asarray(boxes.pairwise_iou_cxcywh(jnp.asarray(a),
                                               jnp.asarray(b)))
  tv = np.asarray(boxes.pairwise_iou_xyxy(boxes.cxcywh_to_xyxy(
      jnp.asarray(a)), boxes.cxcywh_to_xyxy(jnp.asarray(b))))
  np.testing.assert_allclose(yolox, tv, rtol=1e-5, atol=1e-6)
  assert yolox.shape == (6, 6) and (yolox > 0).any() and (yolox == 0).any()
  # Elementwise rows are the pairwise diagonal.
  diag = np.asarray(boxes.iou_cxcywh(jnp.asarray(a), jnp.asarray(b)))
  np.testing.assert_array_equal(diag, np.diagonal(yolox))


def test_iou_known_values_and_degenerate_boxes():
  one = jnp.array([[1., 1., 2., 2.]])  # cxcywh: the square [0, 2]^2
  half = jnp.array([[2., 1., 2., 2.]])  # shifted by 1: IoU 2 / 6
  assert float(boxes.pairwise_iou_cxcywh(one, half)[0, 0]) == pytest.approx(
      1 / 3)
  # Touching boxes do not overlap (strict rule) in either flavour.
  touch = jnp.array([[3., 1., 2., 2.]])
  assert float(boxes.pairwise_iou_cxcywh(one, touch)[0, 0]) == 0.0
  xyxy = boxes.cxcywh_to_xyxy
  assert float(boxes.pairwise_iou_xyxy(xyxy(one), xyxy(touch))[0, 0]) == 0.0
  # Zero-area pairs: torchvision's rule gives 0, YOLOX's divides by zero
  # unless an epsilon is added.
  point = jnp.zeros((1, 4))
  assert float(boxes.pairwise_iou_xyxy(point, point)[0, 0]) == 0.0
  assert np.isnan(float(boxes.iou_cxcywh(point, point)[0]))
  assert float(boxes.iou_cxcywh(point, point, eps=1e-16)[0]) == 0.0


def test_size_mask_limits_are_inclusive():
  b = np.array([[0, 0, 30, 30], [0, 0, 9, 50], [0, 0, 20, 20],
                [0, 0, 18, 24]], np.float32)
  np.testing.assert_array_equal(boxes.size_mask(b, 10, 30),
                                [True, False, False, True])
  assert boxes.size_mask(np.zeros((0, 4))).shape == (0,)
  assert boxes.size_mask(b).all()


def test_paper_filter_scales_with_the_height():
  assert boxes.paper_limits(720) == (20.0, 60.0)
  assert boxes.paper_limits(180) == (5.0, 15.0)
  assert boxes.paper_limits(90) == (2.5, 7.5)
  b = np.array([[0, 0, 20, 60], [0, 0, 19.9, 80], [0, 0, 40, 40],
                [0, 0, 42.5, 42.5], [5, 5, 100, 20]], np.float32)
  want = [True, False, False, True, True]
  np.testing.assert_array_equal(boxes.paper_mask(b, 720), want)
  np.testing.assert_array_equal(boxes.paper_mask(b / 4, 180), want)
  # For 16:9 images the height rule is the area rule of the world's old
  # filter, sqrt(H W / (720 * 1280)), exactly.
  for h, w in ((90, 160), (180, 320), (720, 1280)):
    s = np.sqrt(h * w / (720 * 1280))
    assert boxes.paper_limits(h) == (20.0 * s, 60.0 * s)
