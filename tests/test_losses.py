"""Tests of SimOTA assignment and the YOLOX loss (evdg.training.losses)."""

import functools
import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from evdg.core import boxes as boxes_lib
from evdg.models import yolox_head as yh
from evdg.training import losses

# A 64x64 input: 8x8 + 4x4 + 2x2 = 84 anchors.
_HW = ((8, 8), (4, 4), (2, 2))
_STRIDES = (8, 16, 32)
_GRIDS, _ASTRIDES = yh.make_grids(_HW, _STRIDES)
_A = _GRIDS.shape[0]
_C = 2
_M = 5


def _sigmoid(x):
  return 1.0 / (1.0 + np.exp(-x))


def _iou_np(g, p):
  """IoU of one cxcywh box g against rows p [K, 4]."""
  tl = np.maximum(g[:2] - g[2:] / 2, p[:, :2] - p[:, 2:] / 2)
  br = np.minimum(g[:2] + g[2:] / 2, p[:, :2] + p[:, 2:] / 2)
  inter = np.where(np.all(tl < br, 1), np.prod(br - tl, 1), 0.0)
  return inter / (g[2] * g[3] + p[:, 2] * p[:, 3] - inter)


def _simota_numpy(raw, gt_boxes, gt_labels, gt_valid):
  """Straightforward SimOTA of one frame, following YOLOX's code path.

  Works on the candidate subset with Python loops; float32 throughout as
  the reference. Returns (fg, matched_gt, cls_target, stats).
  """
  f32 = np.float32
  s = _ASTRIDES
  pred = np.concatenate([(raw[:, :2] + _GRIDS) * s[:, None],
                         np.exp(raw[:, 2:4]) * s[:, None]], 1).astype(f32)
  centers = ((_GRIDS + 0.5) * s[:, None]).astype(f32)
  gidx = np.nonzero(gt_valid)[0]
  fg = np.zeros(_A, bool)
  matched = np.zeros(_A, np.int64)
  cls_target = np.zeros((_A, _C), f32)
  stats = {"multi": 0, "k_gt1": 0, "invalid_taken": 0}
  if len(gidx) == 0:
    return fg, matched, cls_target, stats
  gts = gt_boxes[gidx]
  in_c = np.zeros((len(gidx), _A), bool)
  for g in range(len(gidx)):
    for a in range(_A):
      in_c[g, a] = (abs(centers[a, 0] - gts[g, 0]) < f32(1.5) * s[a]
                    and abs(centers[a, 1] - gts[g, 1]) < f32(1.5) * s[a])
  cidx = np.nonzero(in_c.any(0))[0]
  if len(cidx) == 0:
    return fg, matched, cls_target, stats
  ious = np.stack([_iou_np(g, pred[cidx]) for g in gts]).astype(f32)
  p = np.sqrt(_sigmoid(raw[cidx, 5:]) * _sigmoid(raw[cidx, 4:5])).astype(f32)
  cost = np.zeros((len(gidx), len(cidx)), f32)
  for g in range(len(gidx)):
    y = np.eye(_C, dtype=f32)[gt_labels[gidx[g]]]
    bce = -(y * np.maximum(np.log(p), -100)
            + (1 - y) * np.maximum(np.log(1 - p), -100))
    cost[g] = (bce.sum(1) + f32(3.0) * -np.log(ious[g] + f32(1e-8))
               + f32(1e6) * (~in_c[g, cidx]).astype(f32))
  matching = np.zeros(cost.shape, np.int64)
  n_k = min(10, len(cidx))
  for g in range(len(gidx)):
    k = max(1, int(np.sort(ious[g])[::-1][:n_k].sum()))
    stats["k_gt1"] += k > 1
    matching[g, np.argsort(cost[g], kind="stable")[:k]] = 1
  for a in range(len(cidx)):
    if matching[:, a].sum() > 1:
      stats["multi"] += 1
      matching[:, a] = 0
      matching[np.argmin(cost[:, a]), a] = 1
  for a in range(len(cidx)):
    if matching[:, a].any():
      g = int(np.argmax(matching[:, a]))
      anchor = cidx[a]
      fg[anchor] = True
      matched[anchor] = gidx[g]
      cls_target[anchor, gt_labels[gidx[g]]] = ious[g, a]
      stats["invalid_taken"] += not in_c[g, anchor]
  return fg, matched, cls_target, stats


def _problem(rng, clustered):
  """Random GTs (some padded) and predictions around them."""
  n_valid = rng.integers(0, _M + 1)
  gt_valid = np.arange(_M) < n_valid
  rng.shuffle(gt_valid)
  centre = rng.uniform(12, 52, (_M, 2))
  if clustered:  # Nearby GTs compete for the same anchors.
    centre = centre[:1] + rng.uniform(-6, 6, (_M, 2))
  gt_boxes = np.concatenate([centre, rng.uniform(6, 40, (_M, 2))], 1)
  gt_boxes = np.where(gt_valid[:, None], gt_boxes, 0.0).astype(np.float32)
  gt_labels = np.where(gt_valid, rng.integers(0, _C, _M), 0).astype(np.int32)
  raw = np.concatenate([
      rng.uniform(-0.5, 1.5, (_A, 2)),
      np.log(rng.uniform(6, 40, (_A, 2)) / _ASTRIDES[:, None]),
      rng.normal(0, 2, (_A, 1 + _C))], 1).astype(np.float32)
  return raw, gt_boxes, gt_labels, gt_valid


@jax.jit
def _assign(raw, gt_boxes, gt_labels, gt_valid):
  grids = jnp.asarray(_GRIDS)
  strides = jnp.asarray(_ASTRIDES)
  boxes = yh.decode_boxes(raw, grids, strides)
  centers = (grids + 0.5) * strides[:, None]
  return losses.simota_assign(boxes, raw[:, 4], raw[:, 5:], centers, strides,
                              gt_boxes, gt_labels, gt_valid)


def test_simota_matches_numpy_reference():
  rng = np.random.default_rng(0)
  totals = {"multi": 0, "k_gt1": 0, "invalid_taken": 0, "fg": 0}
  for trial in range(24):
    raw, gt_boxes, gt_labels, gt_valid = _problem(rng, trial % 2 == 1)
    fg, matched, cls_t, stats = _simota_numpy(raw, gt_boxes, gt_labels,
                                              gt_valid)
    got = jax.device_get(_assign(raw, gt_boxes, gt_labels, gt_valid))
    np.testing.assert_array_equal(got["fg"], fg, err_msg=f"trial {trial}")
    np.testing.assert_array_equal(got["matched_gt"][fg], matched[fg])
    np.testing.assert_allclose(got["cls_target"], cls_t, rtol=1e-5,
                               atol=1e-6)
    np.testing.assert_allclose(got["box_target"][fg],
                               gt_boxes[matched[fg]])
    assert got["num_fg"] == fg.sum()
    for k, v in stats.items():
      totals[k] += v
    totals["fg"] += fg.sum()
  # The random problems exercise every rule (conflicts, dynamic k > 1).
  assert totals["multi"] > 0 and totals["k_gt1"] > 0 and totals["fg"] > 0


def test_simota_geometry_cost_outside_the_centre_prior():
  # A GT centred left of the image has only 2 anchors inside its centre
  # prior; predictions centred on it with 0.9 x its size everywhere give
  # IoU 0.81 and dynamic k = floor(8.1) = 8, so it also takes 6 candidates
  # of the other GT at +1e6 cost.
  rng = np.random.default_rng(5)
  gt_boxes = np.zeros((_M, 4), np.float32)
  gt_boxes[0] = [-20.0, 30.0, 60.0, 40.0]
  gt_boxes[1] = [40.0, 40.0, 12.0, 12.0]
  gt_valid = np.arange(_M) < 2
  gt_labels = np.array([1, 0, 0, 0, 0], np.int32)
  raw = rng.normal(0, 2, (_A, 5 + _C)).astype(np.float32)
  raw[:, :2] = gt_boxes[0, :2] / _ASTRIDES[:, None] - _GRIDS
  raw[:, 2:4] = np.log(0.9 * gt_boxes[0, 2:] / _ASTRIDES[:, None])
  fg, matched, cls_t, stats = _simota_numpy(raw, gt_boxes, gt_labels,
                                            gt_valid)
  got = jax.device_get(_assign(raw, gt_boxes, gt_labels, gt_valid))
  assert stats["invalid_taken"] == 6
  np.testing.assert_array_equal(got["fg"], fg)
  np.testing.assert_array_equal(got["matched_gt"][fg], matched[fg])
  np.testing.assert_allclose(got["cls_target"], cls_t, rtol=1e-5, atol=1e-6)


def _targets(rng, n=3):
  boxes, labels = [], []
  for f in range(n):
    k = f  # frame 0 has no boxes
    xy = rng.uniform(4, 36, (k, 2))
    boxes.append(np.concatenate([xy, rng.uniform(10, 24, (k, 2))], 1))
    labels.append(rng.integers(0, _C, k))
  return _pad_targets(boxes, labels, _M)


def _pad_targets(boxes, labels, max_boxes):
  """Per-frame xywh boxes -> the loss's padded cxcywh targets."""
  n = len(boxes)
  gt_boxes = np.zeros((n, max_boxes, 4), np.float32)
  gt_labels = np.zeros((n, max_boxes), np.int32)
  gt_valid = np.zeros((n, max_boxes), bool)
  for f, (b, l) in enumerate(zip(boxes, labels)):
    b = np.asarray(b, np.float32).reshape(-1, 4)
    gt_boxes[f, :len(b)] = boxes_lib.xywh_to_cxcywh(b)
    gt_labels[f, :len(b)] = l
    gt_valid[f, :len(b)] = True
  return gt_boxes, gt_labels, gt_valid


def _good_raw(gt_boxes, gt_labels, gt_valid):
  """Raw outputs whose decoded boxes equal a GT on the anchors of its centre
  prior, with confident objectness and class there, background elsewhere."""
  n = gt_boxes.shape[0]
  raw = np.full((n, _A, 5 + _C), -8.0, np.float32)
  raw[..., :4] = 0.0
  centers = (_GRIDS + 0.5) * _ASTRIDES[:, None]
  for b in range(n):
    for g in np.nonzero(gt_valid[b])[0]:
      box = gt_boxes[b, g]
      near = np.all(np.abs(centers - box[:2]) < 1.5 * _ASTRIDES[:, None], 1)
      raw[b, near, :2] = box[:2] / _ASTRIDES[near, None] - _GRIDS[near]
      raw[b, near, 2:4] = np.log(box[2:] / _ASTRIDES[near, None])
      raw[b, near, 4] = 8.0
      raw[b, near, 5:] = np.where(np.arange(_C) == gt_labels[b, g], 8., -8.)
  return raw


_loss = jax.jit(losses.yolox_loss)


def test_loss_without_boxes_is_objectness_only():
  rng = np.random.default_rng(1)
  raw = rng.normal(0, 1, (2, _A, 5 + _C)).astype(np.float32)
  gt_boxes = np.zeros((2, _M, 4), np.float32)
  out = _loss(raw, _GRIDS, _ASTRIDES, gt_boxes, np.zeros((2, _M), np.int32),
              np.zeros((2, _M), bool))
  assert set(out) == {"loss", "iou_loss", "conf_loss", "cls_loss", "num_fg"}
  # N_fg clamps to 1: conf_loss = sum over anchors of BCE(obj, 0).
  expected = np.sum(np.log1p(np.exp(raw[..., 4].astype(np.float64))))
  np.testing.assert_allclose(out["conf_loss"], expected, rtol=1e-5)
  assert out["iou_loss"] == 0 and out["cls_loss"] == 0 and out["num_fg"] == 0
  np.testing.assert_allclose(out["loss"], expected, rtol=1e-5)


def test_loss_terms_and_gradients():
  rng = np.random.default_rng(2)
  gt_boxes, gt_labels, gt_valid = _targets(rng)
  raw = rng.normal(0, 1, (3, _A, 5 + _C)).astype(np.float32)

  loss_fn = lambda r: losses.yolox_loss(r, _GRIDS, _ASTRIDES, gt_boxes,
                                        gt_labels, gt_valid)["loss"]
  out = _loss(raw, _GRIDS, _ASTRIDES, gt_boxes, gt_labels, gt_valid)
  grad = np.asarray(jax.jit(jax.grad(loss_fn))(raw))
  assert all(np.isfinite(float(v)) for v in out.values())
  assert np.all(np.isfinite(grad))
  np.testing.assert_allclose(
      out["loss"], out["iou_loss"] + out["conf_loss"] + out["cls_loss"],
      rtol=1e-6)

  # Recompute the terms from the assignment by hand.
  assign = jax.device_get(jax.vmap(_assign)(raw, gt_boxes, gt_labels,
                                            gt_valid))
  fg = assign["fg"]
  assert fg[0].sum() == 0 and fg.sum() > 0
  n_fg = fg.sum()
  assert out["num_fg"] == n_fg
  pred = np.asarray(yh.decode_boxes(raw, _GRIDS, _ASTRIDES))
  iou = np.array([_iou_np(t, p[None])[0] for t, p in
                  zip(assign["box_target"][fg], pred[fg])])
  np.testing.assert_allclose(out["iou_loss"],
                             5.0 * np.sum(1 - iou ** 2) / n_fg, rtol=1e-4)
  bce = lambda x, y: np.maximum(x, 0) - x * y + np.log1p(np.exp(-abs(x)))
  np.testing.assert_allclose(out["conf_loss"],
                             bce(raw[..., 4], fg).sum() / n_fg, rtol=1e-4)
  np.testing.assert_allclose(
      out["cls_loss"], bce(raw[..., 5:][fg], assign["cls_target"][fg]).sum()
      / n_fg, rtol=1e-4)

  # Box and class gradients reach foreground anchors only; objectness
  # gradients reach every anchor.
  assert np.all(grad[~fg][:, :4] == 0) and np.all(grad[~fg][:, 5:] == 0)
  assert np.all(np.abs(grad[fg][:, :4]).sum(-1) > 0)
  assert np.all(grad[..., 4] != 0)


def test_l1_term_by_hand_and_zero_at_the_ground_truth():
  rng = np.random.default_rng(5)
  gt_boxes, gt_labels, gt_valid = _targets(rng)
  raw = rng.normal(0, 1, (3, _A, 5 + _C)).astype(np.float32)
  off = _loss(raw, _GRIDS, _ASTRIDES, gt_boxes, gt_labels, gt_valid)
  on = jax.jit(functools.partial(losses.yolox_loss, l1_weight=2.0))(
      raw, _GRIDS, _ASTRIDES, gt_boxes, gt_labels, gt_valid)
  assert "l1_loss" not in off
  # The other terms do not change; the total gains the L1 term.
  for k in ("iou_loss", "conf_loss", "cls_loss", "num_fg"):
    np.testing.assert_allclose(on[k], off[k], rtol=1e-6)
  np.testing.assert_allclose(on["loss"], off["loss"] + on["l1_loss"],
                             rtol=1e-6)
  assign = jax.device_get(jax.vmap(_assign)(raw, gt_boxes, gt_labels,
                                            gt_valid))
  fg, tgt = assign["fg"], assign["box_target"]
  s = np.broadcast_to(_ASTRIDES[None, :, None], tgt[..., :2].shape)
  t = np.concatenate([tgt[..., :2] / s - _GRIDS, np.log(tgt[..., 2:] / s)],
                     -1)
  want = 2.0 * np.abs(raw[..., :4] - t)[fg].sum() / fg.sum()
  np.testing.assert_allclose(on["l1_loss"], want, rtol=1e-4)
  # Raw outputs that decode to the ground truth have no L1 loss.
  good = _good_raw(gt_boxes, gt_labels, gt_valid)
  at_gt = jax.jit(functools.partial(losses.yolox_loss, l1_weight=1.0))(
      good, _GRIDS, _ASTRIDES, gt_boxes, gt_labels, gt_valid)
  assert float(at_gt["l1_loss"]) < 1e-4


def test_loss_decreases_towards_the_ground_truth():
  rng = np.random.default_rng(3)
  gt_boxes, gt_labels, gt_valid = _targets(rng)
  rand = rng.normal(0, 1, (3, _A, 5 + _C)).astype(np.float32)
  good = _good_raw(gt_boxes, gt_labels, gt_valid)
  values = []
  for alpha in (0.0, 0.5, 1.0):
    mix = ((1 - alpha) * rand + alpha * good).astype(np.float32)
    values.append(_loss(mix, _GRIDS, _ASTRIDES, gt_boxes, gt_labels,
                        gt_valid))
  totals = [float(v["loss"]) for v in values]
  assert totals[0] > totals[1] > totals[2]
  assert float(values[2]["iou_loss"]) < 1e-3


def test_one_trace_and_determinism():
  rng = np.random.default_rng(4)

  @jax.jit
  @chex.assert_max_traces(n=1)
  def step(raw, boxes, labels, valid):
    return losses.yolox_loss(raw, _GRIDS, _ASTRIDES, boxes, labels, valid)

  outs = []
  for _ in range(2):
    tg = _targets(rng)
    raw = rng.normal(0, 1, (3, _A, 5 + _C)).astype(np.float32)
    outs.append(step(raw, *tg))
    np.testing.assert_array_equal(step(raw, *tg)["loss"], outs[-1]["loss"])
  assert float(outs[0]["loss"]) != float(outs[1]["loss"])


def test_bad_target_shapes():
  with pytest.raises(ValueError, match="grids"):
    losses.yolox_loss(jnp.zeros((1, _A, 7)), _GRIDS[:-1], _ASTRIDES[:-1],
                      jnp.zeros((1, 2, 4)), jnp.zeros((1, 2), jnp.int32),
                      jnp.zeros((1, 2), bool))


def test_materialise_is_exact():
  """The product with the identity returns its input bit for bit inside
  jit (normal values, zeros, the smallest normal and huge magnitudes; the
  sign of a zero may change); subnormals are flushed to 0 by XLA:CPU."""
  rng = np.random.default_rng(3)
  x = rng.normal(0, 100, (3, 7, 6)).astype(np.float32)
  x[0, 0, :4] = [0.0, -0.0, np.finfo(np.float32).tiny, 3e38]
  x[1, 0, 0] = 1e-40  # subnormal
  y = np.asarray(jax.jit(losses._materialize)(x))  # pylint: disable=protected-access
  assert y[1, 0, 0] == 0
  x[1, 0, 0] = 0.0
  np.testing.assert_array_equal(y.view(np.uint32) & 0x7FFFFFFF,
                                x.view(np.uint32) & 0x7FFFFFFF)


def test_materialised_targets_change_nothing(monkeypatch):
  """Computing the targets once (a product with the identity) gives the
  same losses, bit for bit, and the same gradients to float32 rounding, as
  feeding them straight in -- also when the targets are themselves
  computed inside the jitted function, the case XLA would otherwise fuse
  per anchor. (The two graphs fuse differently: on an Intel Xeon one
  gradient element in 1 764 differed by 7e-7 relative; on AMD EPYC none.)"""
  rng = np.random.default_rng(7)
  gt_boxes, gt_labels, gt_valid = _targets(rng)
  raw = rng.normal(0, 1, (3, _A, 5 + _C)).astype(np.float32)

  def loss_fn(r, scale):
    boxes = gt_boxes * scale  # element-wise targets inside the jit
    out = losses.yolox_loss(r, _GRIDS, _ASTRIDES, boxes, gt_labels,
                            gt_valid & (boxes[..., 2] > 0))
    return out["loss"], out

  results = {}
  for flag in (True, False):
    monkeypatch.setattr(losses, "MATERIALIZE_TARGETS", flag)
    f = jax.jit(jax.value_and_grad(loss_fn, has_aux=True))
    (_, out), grad = f(raw, np.float32(1.0))
    results[flag] = jax.device_get((out, grad))
  (out_a, grad_a), (out_b, grad_b) = results[True], results[False]
  for k in out_a:
    np.testing.assert_array_equal(out_a[k], out_b[k])
  np.testing.assert_allclose(grad_a, grad_b, rtol=4e-6, atol=1e-9)
  assert out_a["num_fg"] > 0
