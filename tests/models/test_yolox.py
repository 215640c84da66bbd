"""Tests of the YOLOX PAFPN, head, decoding and post-processing."""

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import linen as nn

from evdg.models.init import torch_bias_init, torch_kernel_init
from evdg.models import pafpn
from evdg.models import postprocess as pp
from evdg.models import yolox_head as yh


def _count(tree) -> int:
  return sum(x.size for x in jax.tree.leaves(tree))


# (E, FPN depth, FPN params, head params with 2 classes), models.md §5.
_SIZES = {"T": (32, 0.33, 0.711e6, 0.474e6),
          "S": (48, 0.33, 1.596e6, 1.065e6),
          "B": (64, 0.67, 3.861e6, 1.891e6)}


def _feat_specs(chans, n=1, h=32, w=40):
  return [jax.ShapeDtypeStruct((n, h >> k, w >> k, c), jnp.float32)
          for k, c in enumerate(chans)]


@pytest.mark.parametrize("size", ["T", "S", "B"])
def test_param_counts(size):
  e, depth, fpn_target, head_target = _SIZES[size]
  chans = (2 * e, 4 * e, 8 * e)
  feats = _feat_specs(chans)
  key = jax.random.key(0)
  v_fpn = jax.eval_shape(pafpn.YOLOPAFPN(chans, depth).init, key, feats)
  head = yh.YOLOXHead(2, chans[2] / 1024, chans)
  v_head = jax.eval_shape(head.init, key, feats)
  assert abs(_count(v_fpn["params"]) / fpn_target - 1) < 0.01
  assert abs(_count(v_head["params"]) / head_target - 1) < 0.01
  if size == "B":
    one = jax.eval_shape(yh.YOLOXHead(1, 0.5, chans).init, key, feats)
    assert abs(_count(one["params"]) / 1.8903e6 - 1) < 1e-4


def test_pafpn_shapes_and_bn_momentum():
  chans = (8, 16, 32)
  rng = np.random.default_rng(0)
  feats = [jnp.asarray(rng.normal(size=(2, 8 >> k, 12 >> k, c)), jnp.float32)
           for k, c in enumerate(chans)]
  # round(3 * 0.67) = 2 bottlenecks per CSP layer, round(3 * 0.33) = 1.
  deep = jax.eval_shape(pafpn.YOLOPAFPN(chans, depth=0.67).init,
                        jax.random.key(0), feats)["params"]["C3_p4"]
  assert "m_1" in deep and "m_2" not in deep
  model = pafpn.YOLOPAFPN(chans, depth=0.33)
  # Jitted (one cached program each) rather than eager op-by-op dispatch.
  variables = jax.jit(model.init)(jax.random.key(0), feats)
  assert "m_0" in variables["params"]["C3_n4"]
  assert "m_1" not in variables["params"]["C3_n4"]
  outs, _ = jax.jit(functools.partial(
      model.apply, train=True, mutable=["batch_stats"]))(variables, feats)
  assert [o.shape for o in outs] == [(2, 8, 12, 8), (2, 4, 6, 16),
                                     (2, 2, 3, 32)]
  # Shape errors surface at trace time.
  with pytest.raises(ValueError, match="halve"):
    jax.eval_shape(model.apply, variables,
                   [feats[0][:, :6], feats[1], feats[2]])
  with pytest.raises(ValueError, match="in_channels"):
    jax.eval_shape(model.apply, variables, feats[::-1])

  # PyTorch momentum 0.1: running = 0.9 * running + 0.1 * batch mean.
  conv = pafpn.BaseConv(4, 3)
  x = feats[0]
  v = jax.jit(conv.init)(jax.random.key(1), x)
  _, st = jax.jit(functools.partial(
      conv.apply, train=True, mutable=["batch_stats"]))(v, x)
  y = jax.lax.conv_general_dilated(
      x, v["params"]["conv"]["kernel"], (1, 1), ((1, 1), (1, 1)),
      dimension_numbers=("NHWC", "HWIO", "NHWC"))
  np.testing.assert_allclose(st["batch_stats"]["bn"]["mean"],
                             0.1 * y.mean(axis=(0, 1, 2)), rtol=1e-4,
                             atol=1e-6)


def test_head_layout_and_prior_bias():
  chans = (8, 16, 32)
  feats = [jnp.ones((2, 4 >> k, 6 >> k, c)) for k, c in enumerate(chans)]
  head = yh.YOLOXHead(num_classes=2, width=16 / 256, in_channels=chans)
  v = jax.jit(head.init)(jax.random.key(0), feats)
  p = v["params"]
  prior = -math.log(99.0)
  for l in range(3):
    np.testing.assert_allclose(p[f"obj_preds_{l}"]["bias"], prior, rtol=1e-6)
    np.testing.assert_allclose(p[f"cls_preds_{l}"]["bias"], prior, rtol=1e-6)
    assert p[f"stems_{l}"]["conv"]["kernel"].shape == (1, 1, chans[l], 16)
  # Zero the prediction kernels: every anchor then outputs the biases, in
  # the order [reg(4), obj, cls(C)].
  p = jax.tree_util.tree_map(lambda x: x, p)
  for l in range(3):
    for name, bias in (("reg", [1., 2., 3., 4.]), ("obj", [5.]),
                       ("cls", [6., 7.])):
      leaf = p[f"{name}_preds_{l}"]
      leaf["kernel"] = jnp.zeros_like(leaf["kernel"])
      leaf["bias"] = jnp.asarray(bias)
  raw = jax.jit(head.apply)({**v, "params": p}, feats)
  assert raw.shape == (2, 24 + 6 + 1, 7)
  np.testing.assert_array_equal(raw, np.broadcast_to(np.arange(1., 8.),
                                                     raw.shape))
  with pytest.raises(ValueError, match="channels"):
    jax.eval_shape(head.apply, v, feats[::-1])


def test_grids_and_decoding_by_hand():
  grids, strides = yh.make_grids(((2, 3), (1, 2)), (8, 16))
  np.testing.assert_array_equal(
      grids, [[0, 0], [1, 0], [2, 0], [0, 1], [1, 1], [2, 1], [0, 0], [1, 0]])
  np.testing.assert_array_equal(strides, [8] * 6 + [16] * 2)
  assert yh.feature_hw_for_input(250, 320) == ((32, 40), (16, 20), (8, 10))

  raw = np.zeros((1, 8, 6), np.float32)
  raw[0, 4] = [0.25, -0.5, math.log(2.0), 0.0, 0.0, math.log(3.0)]
  raw[0, 7] = [0.5, 0.5, 0.0, math.log(0.5), -math.log(3.0), 0.0]
  dec = np.asarray(yh.decode_outputs(jnp.asarray(raw), grids, strides))
  # Anchor 4: cell (j, i) = (1, 1), stride 8; no +0.5 offset.
  np.testing.assert_allclose(dec[0, 4], [10.0, 4.0, 16.0, 8.0, 0.5, 0.75],
                             rtol=1e-6)
  # Anchor 7: cell (1, 0), stride 16.
  np.testing.assert_allclose(dec[0, 7], [24.0, 8.0, 16.0, 8.0, 0.25, 0.5],
                             rtol=1e-6)
  # Anchor 0 with zero outputs: box at the cell corner, w = h = stride.
  np.testing.assert_allclose(dec[0, 0, :4], [0.0, 0.0, 8.0, 8.0])
  with pytest.raises(ValueError, match="anchor counts"):
    yh.decode_outputs(jnp.asarray(raw[:, :7]), grids, strides)


# One compiled program per static size (cached across runs).
_postprocess = jax.jit(pp.postprocess,
                       static_argnames=("pre_nms_topk", "max_det"))


def _numpy_nms(dec, conf_thre, nms_thre, topk):
  """Plain greedy class-aware NMS, the reference semantics (+ top-k cap)."""
  boxes = np.concatenate([dec[:, :2] - dec[:, 2:4] / 2,
                          dec[:, :2] + dec[:, 2:4] / 2], axis=1)
  class_conf = dec[:, 5:].max(1)
  class_pred = dec[:, 5:].argmax(1)
  score = dec[:, 4] * class_conf
  order = [i for i in np.argsort(-score, kind="stable")
           if score[i] >= conf_thre][:topk]
  kept = []
  for i in order:
    ok = True
    for k in kept:
      if class_pred[k] != class_pred[i]:
        continue
      lt = np.maximum(boxes[i, :2], boxes[k, :2])
      rb = np.minimum(boxes[i, 2:], boxes[k, 2:])
      inter = np.prod(np.clip(rb - lt, 0, None))
      area = lambda b: (b[2] - b[0]) * (b[3] - b[1])
      if inter / (area(boxes[i]) + area(boxes[k]) - inter) > nms_thre:
        ok = False
        break
    if ok:
      kept.append(i)
  rows = [np.r_[boxes[i], dec[i, 4], class_conf[i], class_pred[i]]
          for i in kept]
  return np.asarray(rows, np.float32).reshape(-1, 7)


def test_nms_matches_numpy_greedy():
  rng = np.random.default_rng(0)
  n, a, c = 4, 80, 3
  cxcy = rng.uniform(0, 100, (n, a, 2))
  wh = rng.uniform(5, 40, (n, a, 2))
  probs = rng.uniform(0, 1, (n, a, 1 + c))
  dec = np.concatenate([cxcy, wh, probs], -1).astype(np.float32)
  for topk in (a, 30):
    dets, valid = _postprocess(jnp.asarray(dec), conf_thre=0.05,
                                 nms_thre=0.45, pre_nms_topk=topk,
                                 max_det=topk)
    dets, valid = np.asarray(dets), np.asarray(valid)
    assert dets.shape == (n, topk, 7)
    suppressed = 0
    for b in range(n):
      ref = _numpy_nms(dec[b], 0.05, 0.45, topk)
      got = dets[b][valid[b]]
      np.testing.assert_allclose(got, ref, rtol=1e-5, atol=1e-4)
      assert np.all(dets[b][~valid[b]] == 0)
      score = dec[b, :, 4] * dec[b, :, 5:].max(1)
      suppressed += min(topk, int(np.sum(score >= 0.05))) - len(ref)
    assert suppressed > 0  # the problem actually exercises suppression.
  # max_det below the survivors keeps the best ones by obj * class_conf.
  dets3, valid3 = _postprocess(jnp.asarray(dec), 0.05, 0.45,
                               pre_nms_topk=a, max_det=3)
  assert dets3.shape == (n, 3, 7) and np.all(valid3)
  np.testing.assert_allclose(dets3[0], _numpy_nms(dec[0], 0.05, 0.45, a)[:3],
                             rtol=1e-5, atol=1e-4)


def test_nms_is_class_aware_and_thresholds():
  # Two identical boxes of different classes both survive; a same-class
  # duplicate is suppressed; a low-score box is dropped by conf_thre.
  dec = np.array([[[50, 50, 20, 20, 0.9, 0.9, 0.1],
                   [50, 50, 20, 20, 0.8, 0.1, 0.9],
                   [51, 50, 20, 20, 0.7, 0.8, 0.2],
                   [10, 10, 5, 5, 0.1, 0.5, 0.4]]], np.float32)
  dets, valid = _postprocess(jnp.asarray(dec), conf_thre=0.1)
  assert dets.shape == (1, 4, 7)
  np.testing.assert_array_equal(valid[0], [True, True, False, False])
  np.testing.assert_allclose(dets[0, 0], [40, 40, 60, 60, 0.9, 0.9, 0])
  np.testing.assert_allclose(dets[0, 1], [40, 40, 60, 60, 0.8, 0.9, 1])
  with pytest.raises(ValueError):
    pp.postprocess(jnp.asarray(dec[0]))



def test_detection_scores_rank_as_rvt_or_as_yolox():
  # Rows (x1, y1, x2, y2, obj, class_conf, class): a background-like box
  # with a confident class output but low objectness, and a true-looking
  # one. RVT's score ranks the first higher, YOLOX's the second.
  rows = np.array([[0, 0, 4, 4, 0.05, 0.9, 0],
                   [8, 8, 16, 16, 0.8, 0.6, 0]], np.float32)
  np.testing.assert_allclose(pp.detection_scores(rows, "class"), [0.9, 0.6])
  np.testing.assert_allclose(pp.detection_scores(rows, "obj_class"),
                             [0.045, 0.48], rtol=1e-6)
  # Leading axes pass through, JAX arrays too.
  got = pp.detection_scores(jnp.asarray(rows)[None], "obj_class")
  assert got.shape == (1, 2)
  with pytest.raises(ValueError, match="obj_class"):
    pp.detection_scores(rows, "objectness")


def test_config_check_knows_exactly_the_scores():
  from evdg.training import config_check  # pylint: disable=g-import-not-at-top
  rule = config_check.RULES["eval.score"]
  assert all(rule(n) is None for n in pp.SCORES)
  assert rule("objectness").removeprefix("one of ").split(", ") == list(
      pp.SCORES)

@pytest.mark.parametrize("use_bias", [False, True])
def test_pointwise_conv_is_nn_conv(use_bias):
  """PointwiseConv (a matrix product) has nn.Conv's parameters, initial
  values and outputs, and the same input and kernel gradients."""
  x = jnp.asarray(np.random.default_rng(3).normal(size=(2, 5, 7, 12)),
                  jnp.float32)
  kw = dict(use_bias=use_bias, kernel_init=torch_kernel_init,
            bias_init=torch_bias_init(12))
  ours = pafpn.PointwiseConv(8, **kw)
  ref = nn.Conv(8, (1, 1), **kw)
  v = ours.init(jax.random.key(1), x)
  v_ref = ref.init(jax.random.key(1), x)
  assert jax.tree.map(jnp.shape, v) == jax.tree.map(jnp.shape, v_ref)
  for a, b in zip(jax.tree.leaves(v), jax.tree.leaves(v_ref)):
    np.testing.assert_array_equal(a, b)

  def grads(module):
    return jax.grad(lambda v, x: jnp.sum(jnp.sin(module.apply(v, x))),
                    argnums=(0, 1))(v, x)

  np.testing.assert_allclose(ours.apply(v, x), ref.apply(v, x), atol=1e-6)
  for a, b in zip(jax.tree.leaves(grads(ours)), jax.tree.leaves(grads(ref))):
    np.testing.assert_allclose(a, b, atol=1e-5)
  assert isinstance(pafpn.conv(8, 1), pafpn.PointwiseConv)
  assert isinstance(pafpn.conv(8, 3), nn.Conv)
  assert isinstance(pafpn.conv(8, 1, stride=2), nn.Conv)
