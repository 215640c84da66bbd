"""evdg.evaluation.matches: AP from per-image match records equals pycocotools.

Random synthetic GT and detections (1-2 classes, empty images, an image past
maxDets, tied scores): the records' AP / AP50 over all images, over subsets
and over multisets with repeats must equal pycocotools' stats[0] / stats[1]
on the same images (copies for repeats) to 1e-12.
"""

import numpy as np
import pytest

from evdg.evaluation import coco
from evdg.evaluation import matches as coco_matches

H, W = 180, 320


def _frames(rng, n=24, num_classes=2, ties=False):
  gt, det = [], []
  for f in range(n):
    m = int(rng.integers(0, 6)) if f % 7 else 0  # some images without GT
    xy = rng.uniform(0, [W - 60, H - 60], (m, 2))
    wh = rng.uniform(8, 120, (m, 2))
    gb = np.concatenate([xy, wh], 1)
    gl = rng.integers(0, num_classes, m)
    jit = gb + rng.normal(0, 4, gb.shape)
    n_extra = 130 if f == 3 else int(rng.integers(0, 5))  # f 3: > maxDets
    extra = np.concatenate([rng.uniform(0, 200, (n_extra, 2)),
                            rng.uniform(8, 80, (n_extra, 2))], 1)
    db = np.concatenate([jit, extra])
    ds = rng.uniform(0, 1, len(db))
    if ties:  # many equal scores: the stable tie order matters
      ds = np.round(ds, 1)
    dl = np.concatenate([gl, rng.integers(0, num_classes, n_extra)])
    if f % 5 == 4:  # an image with GT but no detection
      db, ds, dl = db[:0], ds[:0], dl[:0]
    gt.append((gb, gl))
    det.append((db, ds, dl))
  return gt, det


def _records(gt, det, num_classes, seqs=None):
  m, rec = coco.coco_metrics_and_matches(gt, det, H, W, num_classes,
                                         sequence_ids=seqs)
  assert m == coco.coco_metrics(gt, det, H, W, num_classes)
  return m, rec


@pytest.mark.parametrize("num_classes,ties", [(1, False), (2, False),
                                              (2, True)])
def test_all_images_and_subsets_equal_pycocotools(num_classes, ties):
  rng = np.random.default_rng(num_classes + 10 * ties)
  gt, det = _frames(rng, num_classes=num_classes, ties=ties)
  m, rec = _records(gt, det, num_classes)
  assert 0 < m["AP"] < 1
  assert rec.num_images == len(gt)
  mine = rec.metrics()
  assert mine["AP"] == pytest.approx(m["AP"], abs=1e-12, rel=0)
  assert mine["AP50"] == pytest.approx(m["AP50"], abs=1e-12, rel=0)
  for trial in range(4):
    keep = np.sort(rng.choice(len(gt), size=int(rng.integers(3, len(gt))),
                              replace=False))
    ref = coco.coco_metrics([gt[i] for i in keep], [det[i] for i in keep],
                            H, W, num_classes)
    w = np.zeros(len(gt))
    w[keep] = 1
    got = rec.metrics(w)
    sub = rec.subset(keep).metrics()
    for k in ("AP", "AP50"):
      assert got[k] == pytest.approx(ref[k], abs=1e-12, rel=0), (trial, k)
      assert sub[k] == pytest.approx(ref[k], abs=1e-12, rel=0), (trial, k)


def test_repeats_equal_pycocotools_on_copies_and_batches_agree(
    monkeypatch):
  rng = np.random.default_rng(5)
  gt, det = _frames(rng, n=16)
  _, rec = _records(gt, det, 2)
  weights = rng.integers(0, 4, (6, len(gt)))
  weights[0] = 1
  ap, ap50 = rec.ap_batch(weights)
  assert ap.shape == ap50.shape == (6,)
  assert len(set(ap.round(12))) == 6  # the multisets do differ
  monkeypatch.setattr(coco_matches, "_WORK_ELEMENTS", 1)  # 1 row a chunk
  chunked = rec.ap_batch(weights)
  np.testing.assert_array_equal(chunked[0], ap)
  np.testing.assert_array_equal(chunked[1], ap50)
  for b, w in enumerate(weights):
    idx = np.repeat(np.arange(len(gt)), w)  # copies adjacent, image order
    ref = coco.coco_metrics([gt[i] for i in idx], [det[i] for i in idx],
                            H, W, 2)
    assert ap[b] == pytest.approx(ref["AP"], abs=1e-12, rel=0), b
    assert ap50[b] == pytest.approx(ref["AP50"], abs=1e-12, rel=0), b
    one_ap, one_ap50 = rec.ap_batch(w)  # unbatched: the same numbers
    assert one_ap == pytest.approx(ap[b], abs=1e-15)
    assert one_ap50 == pytest.approx(ap50[b], abs=1e-15)


def test_multisets_without_gt_are_undefined_and_empty_evaluations():
  gt = [(np.zeros((0, 4)), np.zeros(0, int)),
        (np.array([[10, 10, 40, 30.0]]), np.array([0]))]
  det = [(np.array([[5, 5, 20, 20.0]]), np.array([0.9]), np.array([0])),
         (np.array([[10, 10, 40, 30.0]]), np.array([0.8]), np.array([0]))]
  _, rec = _records(gt, det, 1, seqs=["a", "b"])
  ap, _ = rec.ap_batch(np.array([[1, 0], [0, 1], [2, 1]]))
  assert np.isnan(ap[0]) and ap[1] == pytest.approx(1.0)
  # The GT-less image's detection (0.9) ranks first: precision 1/2 at the
  # only recall, whichever the weights.
  assert ap[2] == pytest.approx(coco.coco_metrics(
      [gt[0], gt[0], gt[1]], [det[0], det[0], det[1]], H, W)["AP"])
  assert rec.metrics(np.array([1, 0])) == {"AP": None, "AP50": None}
  m, none = coco.coco_metrics_and_matches(gt[:1], det[:1], H, W,
                                          sequence_ids=["a"])
  assert m["AP"] is None and none.num_images == 1
  assert none.metrics() == {"AP": None, "AP50": None}
  _, fast = coco.coco_metrics_and_matches(gt, det, H, W, engine="faster")
  assert fast is None  # faster-coco-eval keeps no per-image records
  with pytest.raises(ValueError, match="sequence ids"):
    coco.coco_metrics_and_matches(gt, det, H, W, sequence_ids=["a"])
  with pytest.raises(ValueError, match="images"):
    rec.ap_batch(np.ones(3))
  with pytest.raises(ValueError, match=">= 0"):
    rec.ap_batch(np.array([1, -1]))


def test_sequence_weights_and_save_load(tmp_path):
  rng = np.random.default_rng(2)
  gt, det = _frames(rng, n=9)
  seqs = ["s0"] * 4 + ["s1"] * 3 + ["s2"] * 2
  _, rec = _records(gt, det, 2, seqs=seqs)
  w = rec.sequence_weights(["s1", "s0", "s9"], np.array([[2, 1, 5],
                                                         [0, 0, 1]]))
  np.testing.assert_array_equal(
      w, [[1, 1, 1, 1, 2, 2, 2, 0, 0], [0] * 9])
  keyed = rec.sequence_weights(["a", "b"], np.array([3, 1]),
                               image_keys=["a"] * 5 + ["b"] * 4)
  np.testing.assert_array_equal(keyed, [3] * 5 + [1] * 4)
  with pytest.raises(ValueError, match="image keys"):
    rec.sequence_weights(["a"], np.array([1]), image_keys=["a"])
  path = coco_matches.save(tmp_path / "m" / "test_base.npz", rec)
  back = coco_matches.load(path)
  for f in ("iou_thrs", "rec_thrs", "category_ids", "sequence_id",
            "frame_index", "num_gt", "det_category", "det_image",
            "det_score", "det_matched", "det_ignore"):
    np.testing.assert_array_equal(getattr(back, f), getattr(rec, f))
  assert back.sequence_id.tolist() == seqs
  assert back.metrics() == rec.metrics()
  assert not list((tmp_path / "m").glob("*.tmp*"))
  np.savez(tmp_path / "old.npz", format_version=np.int64(0))
  with pytest.raises(ValueError, match="format"):
    coco_matches.load(tmp_path / "old.npz")


_FIELDS = ("iou_thrs", "rec_thrs", "category_ids", "sequence_id",
           "frame_index", "num_gt", "det_category", "det_image", "det_score",
           "det_matched", "det_ignore")


@pytest.mark.parametrize("num_classes,ties,seed", [(1, False, 0),
                                                   (2, False, 1),
                                                   (2, True, 2),
                                                   (1, True, 3)])
def test_own_matching_gives_pycocotools_records_and_numbers(num_classes,
                                                            ties, seed):
  """engine="fast": faster-coco-eval's numbers, evdg's own matching: the
  numbers and every record field equal pycocotools' (tied scores, an
  image past maxDets, images without GT or detections, boxes the filter
  drops, overlapping GT boxes that compete for one detection)."""
  rng = np.random.default_rng(seed)
  gt, det = _frames(rng, n=40, num_classes=num_classes, ties=ties)
  # Two GT boxes with the same IoU to one detection (the later one wins in
  # pycocotools) and a box below the filter.
  gt.append((np.array([[10, 10, 20, 20.0], [20, 10, 20, 20.0],
                       [100, 100, 2, 2.0]]), np.array([0, 0, 0])))
  det.append((np.array([[15, 10, 20, 20.0], [15, 10, 20, 20.0]]),
              np.array([0.5, 0.5]), np.array([0, 0])))
  seqs = [f"s{i // 4}" for i in range(len(gt))]
  kw = dict(sequence_ids=seqs, min_side=3.0, min_diag=6.0,
            frame_indices=list(range(len(gt))))
  m_ref, ref = coco.coco_metrics_and_matches(gt, det, H, W, num_classes,
                                             **kw)
  m_own, own = coco.coco_metrics_and_matches(gt, det, H, W, num_classes,
                                             engine="fast", **kw)
  # faster-coco-eval sums in another order: equal to the last digits.
  assert m_own.keys() == m_ref.keys()
  for k, v in m_ref.items():
    assert (m_own[k] is None) if v is None else (
        m_own[k] == pytest.approx(v, abs=1e-12, rel=0)), k
  for f in _FIELDS:
    a, b = getattr(ref, f), getattr(own, f)
    assert a.shape == b.shape and np.array_equal(a, b), f
  # maxDets below the detections of an image.
  _, ref = coco.coco_metrics_and_matches(gt, det, H, W, num_classes,
                                         max_dets=3, **kw)
  _, own = coco.coco_metrics_and_matches(gt, det, H, W, num_classes,
                                         engine="fast", max_dets=3, **kw)
  for f in _FIELDS:
    assert np.array_equal(getattr(ref, f), getattr(own, f)), f
