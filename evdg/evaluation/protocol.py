"""The Prophesee / RVT evaluation protocol, as a reusable option.

Source: RVT `utils/evaluation/prophesee/*` (docs/events.md, "The evaluation
protocol"). Ground truth and detections pass the *same* filter:

  keep  t > skip_us  and  w^2 + h^2 >= min_diag^2  and  w >= min_side
        and  h >= min_side

(RVT's values; the toolbox's own skip/side defaults look swapped and are not
used). Then, for each unique GT timestamp, GT boxes with exactly that t and
detections within +-50 ms (inclusive) form one COCO image; timestamps without
GT are not evaluated. The COCO scoring itself lives elsewhere.

Units: times int64 microseconds, box sizes float pixels of the evaluation
resolution.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from evdg.core import boxes as boxes_lib

TIME_TOL_US = 50_000

# The presets `get_protocol` knows (`eval.protocol`); the `_ds2` ones are
# the Prophesee presets at half resolution, as RVT evaluates 1 Mpx.
HALVED = ("gen1_ds2", "gen4_ds2")
NAMES = ("gen1", "gen4", "paper") + HALVED


@dataclasses.dataclass(frozen=True)
class EvalProtocol:
  """Box filter settings of the evaluation.

  Attributes:
    name: preset name.
    skip_us: boxes with t <= skip_us are dropped (strict `t > skip_us`,
      absolute time within the sequence, us). 0 keeps t > 0 only; use -1 to
      keep everything.
    min_diag: minimum box diagonal in pixels (`w^2 + h^2 >= min_diag^2`).
    min_side: minimum width and height in pixels.
    height, width: evaluation resolution in pixels (COCO image size).
    time_tol_us: detections within +-time_tol_us of a GT time are matched to
      it (inclusive).
  """

  name: str
  skip_us: int
  min_diag: float
  min_side: float
  height: int
  width: int
  time_tol_us: int = TIME_TOL_US

  def __post_init__(self):
    if self.min_diag < 0 or self.min_side < 0:
      raise ValueError(f"EvalProtocol {self.name!r}: negative size limits")
    if self.height <= 0 or self.width <= 0:
      raise ValueError(f"EvalProtocol {self.name!r}: bad resolution "
                       f"{self.height}x{self.width}")
    if self.time_tol_us < 0:
      raise ValueError(f"EvalProtocol {self.name!r}: time_tol_us < 0")

  def replace(self, **changes) -> "EvalProtocol":
    return dataclasses.replace(self, **changes)


def get_protocol(name: str, *, half_resolution: bool = False,
                 height: int | None = None, width: int | None = None,
                 skip_us: int | None = None) -> EvalProtocol:
  """A protocol preset.

  Args:
    name: 'gen1' (240x304, skip 0.5 s, diag 30, side 10), 'gen4' (720x1280,
      skip 0.5 s, 60/20) or 'paper' (Saha et al.: 60/20 defined at 720x1280,
      scaled linearly with the resolution; no skip by default, since the
      paper does not say); 'gen1_ds2' / 'gen4_ds2' name the halved presets
      (the same as `half_resolution=True`), so a config string can select
      them (`eval.protocol=gen4_ds2` for RVT's half-resolution 1 Mpx data).
    half_resolution: evaluate at x1/2 (RVT's 1 Mpx setting): resolution and
      size limits halved.
    height, width: override the resolution ('paper' scales its limits by
      height / 720).
    skip_us: override the skipped initial time (us).

  Returns:
    An `EvalProtocol`.
  """
  if name in HALVED:
    name, half_resolution = name[:-len("_ds2")], True
  if name == "gen1":
    p = EvalProtocol("gen1", 500_000, 30.0, 10.0, 240, 304)
  elif name == "gen4":
    p = EvalProtocol("gen4", 500_000, 60.0, 20.0, 720, 1280)
  elif name == "paper":
    p = EvalProtocol("paper", -1, boxes_lib.PAPER_MIN_DIAG_PX,
                     boxes_lib.PAPER_MIN_SIDE_PX, boxes_lib.PAPER_HEIGHT,
                     1280)
  else:
    raise ValueError(f"unknown evaluation protocol {name!r}; known: "
                     f"{', '.join(NAMES)}")
  if half_resolution:
    p = p.replace(name=p.name + "_ds2", min_diag=p.min_diag / 2,
                  min_side=p.min_side / 2, height=p.height // 2,
                  width=p.width // 2)
  if height is not None or width is not None:
    h = p.height if height is None else int(height)
    w = p.width if width is None else int(width)
    if name == "paper":
      # The paper's limits at h rows (evdg.core.boxes.paper_limits).
      min_side, min_diag = boxes_lib.paper_limits(h)
      p = p.replace(min_diag=min_diag, min_side=min_side)
    p = p.replace(height=h, width=w)
  if skip_us is not None:
    p = p.replace(skip_us=int(skip_us))
  return p


def filter_boxes(boxes_xywh, t_us, cfg: EvalProtocol) -> np.ndarray:
  """The protocol's box filter (same for GT and detections).

  Args:
    boxes_xywh: float [M, 4] boxes (x, y, w, h), pixels, top-left corner.
    t_us: int [M] box times in us, or a scalar (the frame time).
    cfg: the protocol.

  Returns:
    bool [M]: True for boxes kept.
  """
  size_ok = boxes_lib.size_mask(boxes_xywh, cfg.min_side, cfg.min_diag)
  t = np.broadcast_to(np.asarray(t_us, np.int64), size_ok.shape)
  return (t > cfg.skip_us) & size_ok


def match_detections(gt_t, det_t, time_tol_us: int = TIME_TOL_US
                     ) -> list[tuple[int, np.ndarray, np.ndarray]]:
  """Groups GT and detections by unique GT timestamp (RVT's time matching).

  Args:
    gt_t: int [M] GT box times (us), any order.
    det_t: int [D] detection times (us), any order.
    time_tol_us: tolerance; a detection matches ts if
      ts - tol <= t <= ts + tol (inclusive). A detection may match several
      GT timestamps when they are closer than 2 * tol (as in RVT).

  Returns:
    One (ts, gt_idx, det_idx) per unique GT time, ascending in ts; gt_idx and
    det_idx are int64 index arrays into `gt_t` / `det_t` (ascending).
  """
  gt_t = np.asarray(gt_t, np.int64).reshape(-1)
  det_t = np.asarray(det_t, np.int64).reshape(-1)
  if time_tol_us < 0:
    raise ValueError(f"time_tol_us must be >= 0, got {time_tol_us}")
  gt_order = np.argsort(gt_t, kind="stable")
  det_order = np.argsort(det_t, kind="stable")
  gt_sorted, det_sorted = gt_t[gt_order], det_t[det_order]
  uniq, starts = np.unique(gt_sorted, return_index=True)
  ends = np.append(starts[1:], gt_sorted.size)
  lo = np.searchsorted(det_sorted, uniq - time_tol_us, "left")
  hi = np.searchsorted(det_sorted, uniq + time_tol_us, "right")
  out = []
  for ts, s, e, a, b in zip(uniq, starts, ends, lo, hi):
    out.append((int(ts), np.sort(gt_order[s:e]), np.sort(det_order[a:b])))
  return out

