"""Tests for evdg.evaluation.coco: perfect/empty predictions, filters, engine parity."""

import numpy as np
import pytest

from evdg.core import boxes
from evdg.evaluation import coco


def _random_frames(rng, n=30, height=180, width=320):
  gt, det = [], []
  for _ in range(n):
    m = int(rng.integers(0, 6))
    xy = rng.uniform(0, [width - 60, height - 60], (m, 2))
    wh = rng.uniform(8, 120, (m, 2))
    gb = np.concatenate([xy, wh], 1)
    gl = rng.integers(0, 2, m)
    jit = gb + rng.normal(0, 3, gb.shape)
    extra = np.concatenate([rng.uniform(0, 200, (3, 2)),
                            rng.uniform(8, 80, (3, 2))], 1)
    db = np.concatenate([jit, extra])
    ds = rng.uniform(0, 1, len(db))
    dl = np.concatenate([gl, rng.integers(0, 2, 3)])
    gt.append((gb, gl))
    det.append((db, ds, dl))
  return gt, det


def test_perfect_and_empty_predictions():
  gt = [(np.array([[10, 10, 50, 40.0]]), np.array([0]))] * 3
  perfect = [(b, np.ones(len(b)), l) for b, l in gt]
  m = coco.coco_metrics(gt, perfect, 180, 320)
  assert m["AP"] == pytest.approx(1.0) and m["AP50"] == pytest.approx(1.0)
  assert m["AP_S"] is None  # no small GT: undefined, not 0
  empty = [(np.zeros((0, 4)), np.zeros(0), np.zeros(0))] * 3
  assert coco.coco_metrics(gt, empty, 180, 320)["AP"] == 0.0
  none = coco.coco_metrics([(np.zeros((0, 4)), np.zeros(0))] * 3, empty, 9, 9)
  assert all(v is None for v in none.values())


def test_filter_applies_to_both():
  gt = [(np.array([[0, 0, 5, 5.0], [20, 20, 40, 40]]), np.array([0, 0]))]
  det = [(np.array([[0, 0, 5, 5.0]]), np.array([0.9]), np.array([0]))]
  # Unfiltered: one of two GT found. Filtered (side >= 10): the small GT
  # and the small detection both vanish -> nothing left to find but the big
  # GT, which has no detection.
  assert coco.coco_metrics(gt, det, 100, 100)["AP50"] == pytest.approx(
      0.5, abs=0.01)
  assert coco.coco_metrics(gt, det, 100, 100, min_side=10)["AP50"] == 0.0
  np.testing.assert_array_equal(
      boxes.size_mask(np.array([[0, 0, 30, 30], [0, 0, 9, 50],
                                     [0, 0, 20, 20]]), 10, 30),
      [True, False, False])


def test_faster_coco_eval_matches_pycocotools():
  gt, det = _random_frames(np.random.default_rng(0))
  a = coco.coco_metrics(gt, det, 180, 320, num_classes=2)
  b = coco.coco_metrics(gt, det, 180, 320, num_classes=2, engine="faster")
  assert a == b
  assert 0 < a["AP"] < 1


def test_bad_input():
  with pytest.raises(ValueError, match="GT frames"):
    coco.coco_metrics([], [(np.zeros((0, 4)), [], [])], 1, 1)
  with pytest.raises(ValueError, match="unknown COCO engine"):
    coco.coco_metrics([(np.ones((1, 4)), [0])],
                      [(np.ones((1, 4)), [1], [0])], 9, 9, engine="x")


def test_coco_scores_the_top_max_dets_detections_per_image():
  """Every detection goes to COCO, which keeps the highest-scoring
  `max_dets` (its maxDets, 100) per image: a true detection ranked 101st
  does not count, ranked 100th it does (at precision 1/100)."""
  gt = [(np.array([[10., 10., 20., 20.]]), np.array([0]))]
  false = np.array([[200. + 3 * i, 50., 10., 10.] for i in range(100)])
  for n_false, want in ((99, 0.01), (100, 0.0)):
    boxes = np.concatenate([false[:n_false], gt[0][0]])
    scores = np.concatenate([np.linspace(0.9, 0.5, n_false), [0.1]])
    det = [(boxes, scores, np.zeros(n_false + 1, int))]
    ap50 = coco.coco_metrics(gt, det, 300, 600)["AP50"]
    assert ap50 == pytest.approx(want, abs=1e-6), (n_false, ap50)
  # A larger limit keeps it again, ranked 101st.
  assert coco.coco_metrics(gt, det, 300, 600, max_dets=101)[
      "AP50"] == pytest.approx(1 / 101, abs=1e-6)
