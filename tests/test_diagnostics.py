"""AP by bins of a per-box quantity, and events counted in boxes."""

import numpy as np
import pytest

from evdg.evaluation import coco
from evdg.evaluation import diagnostics


def test_events_in_boxes_matches_a_direct_count():
  rng = np.random.default_rng(0)
  x = rng.integers(0, 64, 500)
  y = rng.integers(0, 48, 500)
  boxes = np.array([[0, 0, 64, 48], [10.5, 3.2, 7.1, 20.0], [60, 40, 10, 10],
                    [5, 5, 0, 0]])
  got = diagnostics.events_in_boxes(x, y, boxes)
  want = [np.sum((x >= bx) & (x < bx + bw) & (y >= by) & (y < by + bh))
          for bx, by, bw, bh in boxes]
  np.testing.assert_array_equal(got, want)
  assert got[0] == 500
  assert diagnostics.events_in_boxes(x[:0], y[:0], boxes).tolist() == [0] * 4


def _frames(n=6):
  """Per frame: one big box detected exactly, one small box missed."""
  gt, det = [], []
  for _ in range(n):
    gt.append((np.array([[10., 10., 40., 40.], [70., 70., 6., 6.]]),
               np.array([0, 0])))
    det.append((np.array([[10., 10., 40., 40.]]), np.array([0.9]),
                np.array([0])))
  return gt, det


def test_bins_separate_found_and_missed_boxes():
  gt, det = _frames()
  gv = [np.sqrt(g[0][:, 2] * g[0][:, 3]) for g in gt]
  dv = [np.sqrt(d[0][:, 2] * d[0][:, 3]) for d in det]
  bins = (("small", 0, 12), ("big", 12, 1e9))
  out = diagnostics.ap_by_bins(gt, det, gv, dv, bins, height=96, width=96)
  assert out["big"]["AP"] == pytest.approx(1.0)
  assert out["small"]["AP"] == pytest.approx(0.0)
  assert out["big"]["n_gt"] == out["small"]["n_gt"] == 6
  # One bin covering everything is the plain COCO AP.
  whole = diagnostics.ap_by_bins(gt, det, gv, dv, (("all", 0, 1e9),),
                                 height=96, width=96)
  plain = coco.coco_metrics(gt, det, 96, 96)
  assert whole["all"]["AP"] == pytest.approx(plain["AP"])


def test_empty_bin_is_none():
  gt, det = _frames(2)
  vals = [np.array([100.0, 100.0])] * 2
  out = diagnostics.ap_by_bins(gt, det, vals, [np.array([100.0])] * 2,
                               (("none", 0, 10), ("all", 10, 1e9)),
                               height=96, width=96)
  assert out["none"] == {"AP": None, "AP50": None, "n_gt": 0}
  assert out["all"]["AP"] is not None
