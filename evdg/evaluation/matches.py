"""COCO AP of any multiset of images, recomputed from per-image match records.

`COCOeval.evaluate()` matches detections to ground truth image by image; the
AP of a set of images depends only on those per-image matches (which do not
depend on the other images). So, once an evaluation has run, the AP of any
subset -- or multiset, with repeats, as a bootstrap draws -- can be
recomputed exactly without pycocotools, from records of

  per (category, image), area range 'all', maxDets 100:
    the detections' scores (sorted, at most 100), `dtMatches != 0` [T, D],
    `dtIgnore` [T, D], and the number of non-ignored GT boxes.

`ap_batch` re-implements `COCOeval.accumulate()` + `summarize()` (stats[0],
stats[1]) on those records: detections of the chosen images concatenated in
image order, stably sorted by -score (mergesort), cumulative TP/FP,
precision made monotone, sampled at the recall thresholds (searchsorted,
side='left'), AP = mean of the defined values over IoU thresholds, recall
points and categories. Over a subset of the images (kept in their order) the
result equals pycocotools run on that subset (tested to 1e-12).

Repeats are weights: an image drawn k times counts its detections and GT k
times. This equals pycocotools on a dataset holding k copies of the image,
except where two different detections have exactly the same score (then the
copies' interleaving, an arbitrary tie order, can move AP slightly).

The records of one evaluation are saved as an .npz (`save` / `load`), one
per (split, configuration): `<workdir>/matches/<split>_<config>.npz` (see
evdg.evaluate). Each image carries its `sequence_id`, so a bootstrap can
resample whole test sequences.
"""

from __future__ import annotations

import dataclasses
import functools
import pathlib
from typing import Any, Sequence

import numpy as np

FORMAT_VERSION = 1
# Elements of one [B, P] work array of `ap_batch` (B multisets x P TPs).
_WORK_ELEMENTS = 2_000_000


@dataclasses.dataclass(frozen=True, eq=False)
class MatchRecords:
  """Per-image COCO match records of one evaluation.

  Images are indexed 0..I-1 in evaluation order (pycocotools' image order);
  detections are stored category by category, within a category image by
  image, within an image by descending score (pycocotools' `evalImgs` order),
  at most maxDets = 100 per (image, category), area range 'all'
  (what summarize() uses for stats[0] and stats[1]).

  Attributes:
    iou_thrs: float64 [T] IoU thresholds (0.50:0.05:0.95).
    rec_thrs: float64 [R] recall thresholds (0:0.01:1).
    category_ids: int64 [K] COCO category ids (class + 1).
    sequence_id: str [I] the test sequence of each image.
    frame_index: int64 [I] the image's label frame within its sequence.
    num_gt: int64 [K, I] non-ignored GT boxes per category and image.
    det_category: int64 [N] index into `category_ids`.
    det_image: int64 [N] image index.
    det_score: float64 [N] detection score.
    det_matched: bool [T, N] matched to a GT box at each IoU threshold
      (`dtMatches != 0`).
    det_ignore: bool [T, N] pycocotools' `dtIgnore` (matched to an ignored
      GT, or unmatched and outside the area range).
  """
  iou_thrs: np.ndarray
  rec_thrs: np.ndarray
  category_ids: np.ndarray
  sequence_id: np.ndarray
  frame_index: np.ndarray
  num_gt: np.ndarray
  det_category: np.ndarray
  det_image: np.ndarray
  det_score: np.ndarray
  det_matched: np.ndarray
  det_ignore: np.ndarray

  def __post_init__(self):
    t, k, i, n = (len(self.iou_thrs), len(self.category_ids),
                  len(self.sequence_id), len(self.det_score))
    shapes = {"frame_index": (i,), "num_gt": (k, i), "det_category": (n,),
              "det_image": (n,), "det_matched": (t, n), "det_ignore": (t, n)}
    for name, shape in shapes.items():
      if np.shape(getattr(self, name)) != shape:
        raise ValueError(f"MatchRecords.{name} has shape "
                         f"{np.shape(getattr(self, name))}, expected {shape}")

  @property
  def num_images(self) -> int:
    return len(self.sequence_id)

  @functools.cached_property
  def _tp_lists(self) -> list[list[tuple[np.ndarray, Any]]]:
    """Per category k and IoU threshold t: (image of each TP [P], FP counts
    [P, I]) in the order accumulate() visits the detections over all images.

    A stable sort of the whole category's detections restricted to a subset
    of the images is the stable sort of that subset (ties keep image order),
    so this one order serves every multiset. Only TP points are kept: the
    precision sampled at a recall threshold is the largest precision at or
    after the first point reaching that recall, and precision only rises at
    a TP, so FPs matter only through how many precede each TP -- row j of
    the counts holds, per image, the FPs between TP j-1 and TP j.
    """
    from scipy import sparse  # pylint: disable=g-import-not-at-top
    out = []
    for k in range(len(self.category_ids)):
      idx = np.flatnonzero(self.det_category == k)
      idx = idx[np.argsort(-self.det_score[idx], kind="mergesort")]
      img = self.det_image[idx]
      ig = self.det_ignore[:, idx]
      m = self.det_matched[:, idx]
      per_t = []
      for t in range(len(self.iou_thrs)):
        tp_pos = np.flatnonzero(m[t] & ~ig[t])
        fp_pos = np.flatnonzero(~m[t] & ~ig[t])
        seg = np.searchsorted(tp_pos, fp_pos)  # TPs before each FP
        keep = seg < len(tp_pos)  # FPs after the last TP change nothing
        counts = sparse.csr_matrix(
            (np.ones(int(keep.sum())), (seg[keep], img[fp_pos[keep]])),
            shape=(len(tp_pos), self.num_images))
        per_t.append((img[tp_pos], counts))
      out.append(per_t)
    return out

  def ap_batch(self, weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """COCO AP and AP50 of B multisets of the images.

    Args:
      weights: int or float [B, I] (or [I]): how many times each image is
        in each multiset (0 = left out; non-negative whole numbers).

    Returns:
      (ap, ap50): float64 [B] (or scalars for [I] weights) in [0, 1]; NaN
      where no category has a GT box in the multiset (COCO's undefined, -1).
    """
    w = np.asarray(weights, np.float64)
    single = w.ndim == 1
    w = np.atleast_2d(w)
    if w.ndim != 2 or w.shape[1] != self.num_images:
      raise ValueError(f"weights of shape {np.shape(weights)}, records have "
                       f"{self.num_images} images")
    if (w < 0).any():
      raise ValueError("weights must be >= 0")
    # Bound the [B, P] work arrays (~16 MB each) on large evaluations.
    longest = max((len(tp_img) for per_t in self._tp_lists
                   for tp_img, _ in per_t), default=1)
    step = max(1, _WORK_ELEMENTS // max(longest, 1))
    if len(w) > step:
      parts = [self.ap_batch(w[i:i + step]) for i in range(0, len(w), step)]
      return (np.concatenate([a for a, _ in parts]),
              np.concatenate([a for _, a in parts]))
    t50 = np.flatnonzero(np.isclose(self.iou_thrs, 0.5))
    b = len(w)
    sums, sums50, counts = np.zeros(b), np.zeros(b), np.zeros(b)
    for k, per_t in enumerate(self._tp_lists):
      npig = w @ self.num_gt[k].astype(np.float64)  # [B]
      has = npig > 0  # pycocotools skips categories without GT (-1)
      q = np.stack([_sampled_precision(w, tp_img, fp_counts, npig,
                                       self.rec_thrs)
                    for tp_img, fp_counts in per_t], axis=1)  # [B, T, R]
      sums += np.where(has, q.mean(axis=(1, 2)), 0.0)
      sums50 += np.where(has, q[:, t50].mean(axis=(1, 2)) if len(t50) else
                         np.nan, 0.0)
      counts += has
    with np.errstate(invalid="ignore", divide="ignore"):
      ap, ap50 = sums / counts, sums50 / counts
    ap[counts == 0] = np.nan
    ap50[counts == 0] = np.nan
    if single:
      return ap[0], ap50[0]
    return ap, ap50

  def metrics(self, weights: np.ndarray | None = None
              ) -> dict[str, float | None]:
    """{AP, AP50} of one multiset (None = every image once), as
    `evdg.evaluation.coco.coco_metrics` reports them (None where undefined)."""
    w = np.ones(self.num_images) if weights is None else weights
    ap, ap50 = self.ap_batch(w)
    return {"AP": None if np.isnan(ap) else float(ap),
            "AP50": None if np.isnan(ap50) else float(ap50)}

  def subset(self, images: Sequence[int]) -> "MatchRecords":
    """The records of some images (in the given order, no repeats), e.g. to
    compare with pycocotools run on those images."""
    images = np.asarray(images, np.int64)
    if len(np.unique(images)) != len(images):
      raise ValueError("subset() takes distinct images; use ap_batch "
                       "weights for repeats")
    new = np.full(self.num_images, -1)
    new[images] = np.arange(len(images))
    # Detections stay grouped by category, then image (new order), then
    # score: what evaluate() would have stored for these images.
    keep = np.flatnonzero(new[self.det_image] >= 0)
    order = np.lexsort((np.arange(len(keep)), new[self.det_image[keep]],
                        self.det_category[keep]))
    keep = keep[order]
    return MatchRecords(
        iou_thrs=self.iou_thrs, rec_thrs=self.rec_thrs,
        category_ids=self.category_ids,
        sequence_id=self.sequence_id[images],
        frame_index=self.frame_index[images],
        num_gt=self.num_gt[:, images], det_category=self.det_category[keep],
        det_image=new[self.det_image[keep]], det_score=self.det_score[keep],
        det_matched=self.det_matched[:, keep],
        det_ignore=self.det_ignore[:, keep])

  def sequence_weights(self, sequence_ids: Sequence[str],
                       counts: np.ndarray,
                       image_keys: Sequence[str] | None = None
                       ) -> np.ndarray:
    """Image weights [B, I] from per-sequence draw counts.

    Args:
      sequence_ids: str [S] the sequences the counts refer to.
      counts: [B, S] (or [S]) how many times each sequence was drawn.
      image_keys: str [I] the key of each image among `sequence_ids`
        (None = its `sequence_id`; e.g. a scene key shared by the
        configurations).

    Returns:
      float64 [B, I] (or [I]): each image weighted by its sequence's count;
      images of a sequence not in `sequence_ids` get 0.
    """
    counts = np.asarray(counts, np.float64)
    pos = {s: j for j, s in enumerate(sequence_ids)}
    keys = self.sequence_id.tolist() if image_keys is None else image_keys
    if len(keys) != self.num_images:
      raise ValueError(f"{len(keys)} image keys for {self.num_images} "
                       "images")
    col = np.array([pos.get(s, -1) for s in keys], np.int64)
    padded = np.concatenate([counts, np.zeros(counts.shape[:-1] + (1,))],
                            axis=-1)  # column -1 -> 0
    return padded[..., col]


def _sampled_precision(w, tp_img, fp_counts, npig, rec_thrs):
  """accumulate()'s precision at the recall thresholds (one IoU threshold),
  for B multisets.

  Args:
    w: float64 [B, I] image weights.
    tp_img: int64 [P] image of each TP detection, in sorted order.
    fp_counts: scipy CSR [P, I]: FPs of each image between TP j-1 and TP j.
    npig: float64 [B] non-ignored GT boxes of each multiset.
    rec_thrs: float64 [R].

  Returns:
    float64 [B, R]: pycocotools' q (0 past the last reached recall).

  A zero-weight TP repeats the previous cumulative TP count with no more
  precision than the previous point, so it is never the first point to reach
  a recall and never raises the monotone precision: the result equals
  accumulate() over the weighted images alone.
  """
  b, p = len(w), len(tp_img)
  if p == 0:
    return np.zeros((b, len(rec_thrs)))
  # Whole numbers throughout, so exactly pycocotools' cumulative sums.
  tp_sum = np.cumsum(w[:, tp_img], axis=1)  # [B, P]
  fp_sum = np.cumsum(np.asarray((fp_counts @ w.T).T), axis=1)  # [B, P]
  pr = tp_sum / (fp_sum + tp_sum + np.spacing(1))
  env = np.maximum.accumulate(pr[:, ::-1], axis=1)[:, ::-1]
  # rc = tp_sum / npig >= r  <=>  tp_sum >= m_r, with m_r the least whole m
  # with float(m / npig) >= r (division by npig > 0 is monotone under
  # rounding): the first such point is an exact integer searchsorted. The
  # rows become one sorted array through whole-number offsets.
  safe = np.where(npig > 0, npig, 1.0)[:, None]  # [B, 1]
  m = np.ceil(rec_thrs[None] * safe)  # [B, R]
  for _ in range(2):  # undo the product's rounding, either way
    m = np.where((m >= 1) & ((m - 1) / safe >= rec_thrs[None]), m - 1, m)
    m = np.where(m / safe < rec_thrs[None], m + 1, m)
  span = max(float(tp_sum[:, -1].max()), float(m.max())) + 2.0
  offset = span * np.arange(b, dtype=np.float64)[:, None]
  idx = np.searchsorted((tp_sum + offset).ravel(), (m + offset).ravel(),
                        side="left").reshape(b, -1)
  idx -= p * np.arange(b)[:, None]
  q = np.take_along_axis(env, np.minimum(idx, p - 1), axis=1)
  return np.where(idx < p, q, 0.0)


# ---------------------------------------------------------------------------
# Extraction from a COCOeval, and files.


def from_cocoeval(ev, sequence_ids: Sequence[Any] | None = None,
                  frame_indices: Sequence[int] | None = None
                  ) -> MatchRecords:
  """The records of an evaluated pycocotools `COCOeval` (after evaluate()).

  Args:
    ev: a `pycocotools.cocoeval.COCOeval` whose evaluate() has run (bbox,
      useCats, default area ranges and maxDets).
    sequence_ids: per image of `ev.params.imgIds` (sorted image id order),
      its sequence (None = every image its own sequence "0", "1", ...).
    frame_indices: per image, its frame index (None = 0..I-1).

  Returns:
    MatchRecords over ev.params.imgIds (area 'all', maxDets 100).
  """
  p = ev.params
  if not getattr(ev, "evalImgs", None) and p.imgIds:
    raise ValueError("COCOeval.evaluate() has not run (or the engine keeps "
                     "no per-image results, as faster-coco-eval)")
  img_ids, cat_ids = list(p.imgIds), list(p.catIds)
  n_img, n_area = len(img_ids), len(p.areaRng)
  a = list(p.areaRngLbl).index("all")
  max_det = max(p.maxDets)
  num_gt = np.zeros((len(cat_ids), n_img), np.int64)
  cats, imgs, scores, matched, ignored = [], [], [], [], []
  t = len(p.iouThrs)
  for k in range(len(cat_ids)):
    base = k * n_area * n_img + a * n_img
    for i in range(n_img):
      e = ev.evalImgs[base + i]
      if e is None:
        continue
      num_gt[k, i] = int(np.count_nonzero(np.asarray(e["gtIgnore"]) == 0))
      s = np.asarray(e["dtScores"][:max_det], np.float64)
      if not len(s):
        continue
      cats.append(np.full(len(s), k, np.int64))
      imgs.append(np.full(len(s), i, np.int64))
      scores.append(s)
      matched.append(np.asarray(e["dtMatches"])[:, :max_det] != 0)
      ignored.append(np.asarray(e["dtIgnore"])[:, :max_det].astype(bool))
  cat = lambda xs, dt: (np.concatenate(xs) if xs else np.zeros(0, dt))
  seq = (np.arange(n_img).astype(str) if sequence_ids is None else
         np.asarray([str(s) for s in sequence_ids]))
  if len(seq) != n_img:
    raise ValueError(f"{len(seq)} sequence ids for {n_img} images")
  return MatchRecords(
      iou_thrs=np.asarray(p.iouThrs, np.float64),
      rec_thrs=np.asarray(p.recThrs, np.float64),
      category_ids=np.asarray(cat_ids, np.int64), sequence_id=seq,
      frame_index=(np.arange(n_img) if frame_indices is None else
                   np.asarray(frame_indices, np.int64)),
      num_gt=num_gt, det_category=cat(cats, np.int64),
      det_image=cat(imgs, np.int64), det_score=cat(scores, np.float64),
      det_matched=(np.concatenate(matched, 1) if matched else
                   np.zeros((t, 0), bool)),
      det_ignore=(np.concatenate(ignored, 1) if ignored else
                  np.zeros((t, 0), bool)))


def empty(num_classes: int, sequence_ids: Sequence[Any],
          frame_indices: Sequence[int] | None = None) -> MatchRecords:
  """Records of images without any GT box (every AP undefined): what an
  evaluation that had nothing to score leaves."""
  from pycocotools.cocoeval import Params  # pylint: disable=g-import-not-at-top
  p = Params(iouType="bbox")
  n, t = len(sequence_ids), len(p.iouThrs)
  return MatchRecords(
      iou_thrs=np.asarray(p.iouThrs, np.float64),
      rec_thrs=np.asarray(p.recThrs, np.float64),
      category_ids=np.arange(1, num_classes + 1, dtype=np.int64),
      sequence_id=np.asarray([str(s) for s in sequence_ids], dtype=str
                             ).reshape(n),
      frame_index=(np.arange(n) if frame_indices is None else
                   np.asarray(frame_indices, np.int64)),
      num_gt=np.zeros((num_classes, n), np.int64),
      det_category=np.zeros(0, np.int64), det_image=np.zeros(0, np.int64),
      det_score=np.zeros(0), det_matched=np.zeros((t, 0), bool),
      det_ignore=np.zeros((t, 0), bool))


_FIELDS = tuple(f.name for f in dataclasses.fields(MatchRecords))


def save(path, records: MatchRecords) -> pathlib.Path:
  """Writes the records as a compressed .npz (no pickles); returns path."""
  path = pathlib.Path(path)
  path.parent.mkdir(parents=True, exist_ok=True)
  arrays = {f: np.asarray(getattr(records, f)) for f in _FIELDS}
  arrays["sequence_id"] = arrays["sequence_id"].astype(str)
  tmp = path.with_name(path.name + ".tmp.npz")
  np.savez_compressed(tmp, format_version=np.int64(FORMAT_VERSION),
                      **arrays)
  tmp.replace(path)  # a killed writer never leaves a half file behind
  return path


def load(path) -> MatchRecords:
  """Reads records written by `save`."""
  with np.load(pathlib.Path(path), allow_pickle=False) as z:
    version = int(z["format_version"]) if "format_version" in z else -1
    if version != FORMAT_VERSION:
      raise ValueError(f"{path}: match records format {version}, this evdg "
                       f"reads {FORMAT_VERSION}; re-run the evaluation")
    return MatchRecords(**{f: z[f] for f in _FIELDS})
