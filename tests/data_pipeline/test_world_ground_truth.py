"""Ground truth: boxes on the vehicles, occlusion rule, the box filter."""

import numpy as np
import pytest

from data_pipeline import world

H, W = 180, 320


def _inside(box, xs, ys, tol=1.0):
  x, y, w, h = box
  return ((xs + 0.5 >= x - tol) & (xs + 0.5 <= x + w + tol)
          & (ys + 0.5 >= y - tol) & (ys + 0.5 <= y + h + tol))


def test_boxes_sit_on_the_vehicles():
  n_boxes = n_full = 0
  for town, route, fov, t in ((0, 0, 90.0, 2.0), (4, 1, 65.0, 3.0),
                              (7, 2, 130.0, 1.0)):
    s = world.Scene.create(town=town, route=route, weather=0, duration_s=5.0)
    cam = world.Camera(W, H, fov)
    fr = world.render(s, cam, t)
    gt = world.ground_truth(s, cam, t, fr.instance)
    assert gt["boxes"].dtype == np.float32 and gt["labels"].dtype == np.int32
    assert set(gt["labels"].tolist()) <= {0, 1, 2}
    for box, tid, vf, vbox in zip(gt["boxes"], gt["track_ids"],
                                  gt["visible_fraction"],
                                  gt["visible_boxes"]):
      ys, xs = np.nonzero(fr.instance == tid)
      assert xs.size >= world.ground_truth_lib.MIN_VISIBLE_PX
      assert np.mean(_inside(box, xs, ys)) >= 0.99
      assert world.MIN_VISIBLE_FRACTION <= vf <= 1.0 + 1e-6
      n_boxes += 1
      if vf > 0.999:  # unoccluded: pixel box agrees with the 3D box
        np.testing.assert_allclose(vbox[:2], box[:2], atol=1.01)
        np.testing.assert_allclose(vbox[:2] + vbox[2:], box[:2] + box[2:],
                                   atol=1.01)
        n_full += 1
    # Every labelled track id is a vehicle visible in the frame.
    assert set(gt["track_ids"].tolist()) <= set(np.unique(fr.instance)) - {0}
  assert n_boxes >= 5 and n_full >= 3


def test_occlusion_rule_drops_hidden_vehicles():
  s = world.Scene.create(town=0, route=0, weather=0, duration_s=5.0)
  cam = world.Camera(W, H, 90.0)
  fr = world.render(s, cam, 2.0)
  gt = world.ground_truth(s, cam, 2.0, fr.instance)
  assert gt["boxes"].shape[0] > 0
  # With every vehicle hidden (all background), nothing is labelled.
  none = world.ground_truth(s, cam, 2.0, np.zeros((H, W), np.int32))
  assert none["boxes"].shape == (0, 4)
  # Hide all but a sliver of one vehicle: below the visible-fraction floor.
  tid = gt["track_ids"][np.argmax(gt["boxes"][:, 2] * gt["boxes"][:, 3])]
  inst = fr.instance.copy()
  ys, xs = np.nonzero(inst == tid)
  keep = max(world.ground_truth_lib.MIN_VISIBLE_PX, int(0.05 * xs.size))
  inst[ys[keep:], xs[keep:]] = 0
  part = world.ground_truth(s, cam, 2.0, inst)
  assert tid not in part["track_ids"]
  # ground_truth renders the frame itself when no buffer is given.
  auto = world.ground_truth(s, cam, 2.0)
  np.testing.assert_array_equal(auto["boxes"], gt["boxes"])


def test_ground_truth_checks_the_instance_shape():
  s = world.Scene.create(town=0, route=0, weather=0, duration_s=2.0)
  with pytest.raises(ValueError):
    world.ground_truth(s, world.Camera(W, H, 90.0), 1.0,
                       np.zeros((H, W + 1), np.int32))
  with pytest.raises(ValueError):
    world.ground_truth(s, world.Camera(W, H, 90.0), 1.0,
                       np.full((H, W), len(s.traffic) + 1, np.int32))


def test_filter_boxes_oracle():
  boxes = np.array([[0, 0, 20, 60], [0, 0, 19.9, 80], [0, 0, 40, 40],
                    [0, 0, 42.5, 42.5], [5, 5, 100, 20]], np.float32)
  # 720 x 1280: side >= 20 and diagonal >= 60.
  np.testing.assert_array_equal(world.filter_boxes(boxes, 720, 1280),
                                [True, False, False, True, True])
  # At half resolution both thresholds halve (10 px, 30 px).
  np.testing.assert_array_equal(world.filter_boxes(boxes / 2, 360, 640),
                                [True, False, False, True, True])
  assert world.filter_boxes(np.zeros((0, 4)), 180, 320).shape == (0,)
  with pytest.raises(ValueError):
    world.filter_boxes(boxes, 0, 320)
  with pytest.raises(ValueError):
    world.filter_boxes(boxes[:, :3], 180, 320)
