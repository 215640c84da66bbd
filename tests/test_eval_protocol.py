"""Tests of evdg.evaluation.protocol (Prophesee / RVT filter and time matching)."""

import numpy as np
import pytest

from evdg.evaluation import protocol as ep


def test_presets():
  g1 = ep.get_protocol("gen1")
  assert (g1.skip_us, g1.min_diag, g1.min_side) == (500_000, 30, 10)
  assert (g1.height, g1.width) == (240, 304)
  g4 = ep.get_protocol("gen4")
  assert (g4.min_diag, g4.min_side, g4.height) == (60, 20, 720)
  ds2 = ep.get_protocol("gen4", half_resolution=True)
  assert (ds2.min_diag, ds2.min_side, ds2.height, ds2.width) == (
      30, 10, 360, 640)
  # The halved presets by name (what a config string can select).
  assert ep.get_protocol("gen4_ds2") == ds2
  assert ep.get_protocol("gen1_ds2") == ep.get_protocol(
      "gen1", half_resolution=True)
  assert (ep.get_protocol("gen1_ds2").min_diag,
          ep.get_protocol("gen1_ds2").height) == (15, 120)
  p = ep.get_protocol("paper")
  assert (p.skip_us, p.min_diag, p.min_side) == (-1, 60, 20)
  p360 = ep.get_protocol("paper", height=360, width=640)
  assert (p360.min_diag, p360.min_side) == (30, 10)
  assert ep.get_protocol("paper", skip_us=500_000).skip_us == 500_000
  with pytest.raises(ValueError, match="unknown.*gen4_ds2"):
    ep.get_protocol("dsec")
  with pytest.raises(Exception):
    g1.skip_us = 0  # frozen


def test_filter_boxes_boundaries():
  cfg = ep.get_protocol("gen1")
  boxes = np.array([
      [0, 0, 18, 24],    # diag exactly 30, sides >= 10: kept
      [0, 0, 17.9, 24],  # diag < 30
      [0, 0, 10, 40],    # side exactly 10: kept
      [0, 0, 9.99, 40],  # side < 10
      [5, 5, 50, 50],    # kept, but see the time test below
  ], np.float32)
  t = np.array([600_000] * 4 + [500_000])
  np.testing.assert_array_equal(ep.filter_boxes(boxes, t, cfg),
                                [True, False, True, False, False])
  # Scalar time (a frame); t must be strictly later than the skip.
  assert ep.filter_boxes(boxes[4:], 500_001, cfg).tolist() == [True]
  assert ep.filter_boxes(np.zeros((0, 4)), 0, cfg).shape == (0,)
  paper = ep.get_protocol("paper")
  assert ep.filter_boxes([[0, 0, 36, 48]], 0, paper).tolist() == [True]
  assert ep.filter_boxes([[0, 0, 19, 80]], 0, paper).tolist() == [False]


def test_match_detections_inclusive_tolerance():
  gt_t = np.array([200_000, 100_000, 100_000, 400_000])
  det_t = np.array([50_000, 49_999, 150_000, 150_001, 100_000, 350_000,
                    450_000, 450_001, 250_000])
  m = ep.match_detections(gt_t, det_t)
  assert [ts for ts, _, _ in m] == [100_000, 200_000, 400_000]
  (_, g0, d0), (_, g1, d1), (_, g2, d2) = m
  np.testing.assert_array_equal(g0, [1, 2])
  np.testing.assert_array_equal(d0, [0, 2, 4])  # 50 000 and 150 000 in
  np.testing.assert_array_equal(g1, [0])
  np.testing.assert_array_equal(d1, [2, 3, 8])  # a detection may serve two
  np.testing.assert_array_equal(g2, [3])
  np.testing.assert_array_equal(d2, [5, 6])
  assert ep.match_detections([], det_t) == []
  (_, g, d), = ep.match_detections([7], [], time_tol_us=0)
  assert g.tolist() == [0] and d.size == 0


def test_config_check_accepts_exactly_the_presets():
  from evdg.training import config_check  # pylint: disable=g-import-not-at-top
  rule = config_check.RULES["eval.protocol"]
  assert all(rule(n) is None for n in ep.NAMES)
  assert rule("gen4_ds4") is not None
  assert rule("gen4_ds4").removeprefix("one of ").split(", ") == list(
      ep.NAMES)
