"""The dataset schema: one example = one label frame of one sequence under one
sensor configuration.

Every source of data (the procedural world, CARLA recordings, Prophesee
Gen1/1Mpx conversions) produces examples of this form, so training,
evaluation and visualisation read them all the same way.

In memory an example is a plain dict:

  events        EVENT_DTYPE [N]   events of the window [t_start_us, t_end_us),
                                  sorted by t (int64 us, absolute within the
                                  sequence), x/y uint16, p uint8 (0 OFF, 1 ON).
  boxes         float32 [M, 4]    ground-truth boxes (x, y, w, h) in pixels,
                                  top-left corner, already filtered.
  labels        int32 [M]         class index into `class_names`.
  track_ids     int32 [M]         object identity (stable over the sequence),
                                  -1 where unknown.
  fine_labels   int32 [M]         fine class index into `FINE_CLASSES` (car,
                                  bus, truck) before the merge, -1 where
                                  unknown (real data, records older than the
                                  field). The procedural world stores both:
                                  labels = FINE_TO_MERGED[fine_labels].
  config        str               sensor configuration name ("base", "e3", ...
                                  or a real-data source such as "gen1").
  town          int               town index (-1 for real data).
  route         int               route index within the town (-1 if n/a).
  sequence_id   str               unique per (source, town, route, config).
  frame_index   int               label-frame index within the sequence.
  t_start_us    int64             window start (inclusive).
  t_end_us      int64             window end (exclusive) = the label time.
  height, width int               sensor resolution in pixels.

On disk (TFDS array_record) the event columns are stored as four 1-D tensors
`events_t`, `events_x`, `events_y`, `events_p`; `to_record` / `from_record`
convert between the two forms. Records written before `fine_labels` existed
are read with `fine_labels` all -1.
"""

from __future__ import annotations

from typing import Any, Mapping

import numpy as np

from evdg.events.types import EVENT_DTYPE

# The paper merges car, bus and truck into one class; the fine classes are
# kept in `FINE_CLASSES` so multi-class training stays possible.
CLASS_NAMES: tuple[str, ...] = ("vehicle",)
FINE_CLASSES: tuple[str, ...] = ("car", "bus", "truck")
FINE_TO_MERGED: dict[int, int] = {0: 0, 1: 0, 2: 0}

SCALAR_FIELDS: dict[str, type] = {
    "config": str, "town": int, "route": int, "sequence_id": str,
    "frame_index": int, "t_start_us": int, "t_end_us": int,
    "height": int, "width": int,
}


def make_example(*, events: np.ndarray, boxes, labels, track_ids=None,
                 fine_labels=None, **meta) -> dict[str, Any]:
  """Builds and validates an example dict (see the module docstring).

  Args:
    events: EVENT_DTYPE [N], sorted by t, inside [t_start_us, t_end_us).
    boxes: float [M, 4] (x, y, w, h) pixels (anything reshapable to it).
    labels: int [M] class index into `class_names`.
    track_ids: int [M] object identity; None -> all -1 (unknown).
    fine_labels: int [M] index into `FINE_CLASSES`; None -> all -1 (unknown,
      e.g. real data whose classes are not car/bus/truck).
    **meta: the scalar fields of `SCALAR_FIELDS`.

  Returns:
    The example dict, arrays converted to their schema dtypes.

  Raises:
    ValueError: on a missing field, a wrong shape or dtype, events outside the
      window or the image, unsorted events, or boxes of the wrong shape.
  """
  boxes = np.asarray(boxes, np.float32).reshape(-1, 4)
  labels = np.asarray(labels, np.int32).reshape(-1)
  if track_ids is None:
    track_ids = np.full(labels.shape, -1, np.int32)
  if fine_labels is None:
    fine_labels = np.full(labels.shape, -1, np.int32)
  ex = {"events": events, "boxes": boxes, "labels": labels,
        "track_ids": np.asarray(track_ids, np.int32).reshape(-1),
        "fine_labels": np.asarray(fine_labels, np.int32).reshape(-1), **meta}
  validate_example(ex)
  return ex


def validate_example(ex: Mapping[str, Any]) -> None:
  """Checks an example dict against the schema; raises `ValueError`."""
  for k, typ in SCALAR_FIELDS.items():
    if k not in ex:
      raise ValueError(f"example is missing field {k!r}")
    if not isinstance(ex[k], (typ, np.integer) if typ is int else typ):
      raise ValueError(f"example field {k!r} must be {typ.__name__}, got "
                       f"{type(ex[k]).__name__}")
  ev = ex["events"]
  if not isinstance(ev, np.ndarray) or ev.dtype != EVENT_DTYPE or ev.ndim != 1:
    raise ValueError("example events must be a 1-D EVENT_DTYPE array")
  if ex["t_end_us"] <= ex["t_start_us"]:
    raise ValueError(f"empty window [{ex['t_start_us']}, {ex['t_end_us']})")
  if ev.size:
    t = ev["t"]
    if np.any(np.diff(t) < 0):
      raise ValueError("example events are not sorted by time")
    if t[0] < ex["t_start_us"] or t[-1] >= ex["t_end_us"]:
      raise ValueError(
          f"events [{t[0]}, {t[-1]}] outside the window "
          f"[{ex['t_start_us']}, {ex['t_end_us']})")
    if ev["x"].max() >= ex["width"] or ev["y"].max() >= ex["height"]:
      raise ValueError("event coordinates outside the image")
    if ev["p"].max() > 1:
      raise ValueError("event polarity must be 0 (OFF) or 1 (ON)")
  if "fine_labels" not in ex:
    raise ValueError("example is missing field 'fine_labels'")
  m = ex["labels"].shape[0]
  if (ex["boxes"].shape != (m, 4) or ex["track_ids"].shape != (m,)
      or ex["fine_labels"].shape != (m,)):
    raise ValueError(
        f"boxes {ex['boxes'].shape}, labels {ex['labels'].shape}, "
        f"track_ids {ex['track_ids'].shape} and fine_labels "
        f"{ex['fine_labels'].shape} disagree")
  fine = ex["fine_labels"]
  if m and (fine.min() < -1 or fine.max() >= len(FINE_CLASSES)):
    raise ValueError(
        f"fine_labels must be -1 (unknown) or in [0, {len(FINE_CLASSES)}) "
        f"({', '.join(FINE_CLASSES)}), got {sorted(set(fine.tolist()))}")
  if m and not np.all(np.isfinite(ex["boxes"])):
    raise ValueError("non-finite box coordinates")


def to_record(ex: Mapping[str, Any]) -> dict[str, Any]:
  """Example dict -> flat record of plain arrays/scalars (for TFDS)."""
  rec = {k: ex[k] for k in SCALAR_FIELDS}
  ev = ex["events"]
  rec.update(events_t=np.ascontiguousarray(ev["t"]),
             events_x=np.ascontiguousarray(ev["x"]),
             events_y=np.ascontiguousarray(ev["y"]),
             events_p=np.ascontiguousarray(ev["p"]),
             boxes=ex["boxes"], labels=ex["labels"],
             track_ids=ex["track_ids"], fine_labels=ex["fine_labels"])
  return rec


def from_record(rec: Mapping[str, Any]) -> dict[str, Any]:
  """Flat record (as decoded by TFDS) -> example dict.

  A record without `fine_labels` (written before the field existed) gets
  `fine_labels` all -1 (unknown).
  """
  n = len(rec["events_t"])
  ev = np.empty((n,), EVENT_DTYPE)
  for c in "txyp":
    ev[c] = rec[f"events_{c}"]
  ex = {k: rec[k] for k in SCALAR_FIELDS}
  for k in ("config", "sequence_id"):
    if isinstance(ex[k], bytes):
      ex[k] = ex[k].decode()
  for k in SCALAR_FIELDS:
    if SCALAR_FIELDS[k] is int:
      ex[k] = int(ex[k])
  labels = np.asarray(rec["labels"], np.int32).reshape(-1)
  fine = rec.get("fine_labels")  # TFDS may decode a missing key as None
  if fine is None:
    fine = np.full(labels.shape, -1, np.int32)
  else:
    fine = np.asarray(fine, np.int32).reshape(-1)
  ex.update(events=ev,
            boxes=np.asarray(rec["boxes"], np.float32).reshape(-1, 4),
            labels=labels,
            track_ids=np.asarray(rec["track_ids"], np.int32).reshape(-1),
            fine_labels=fine)
  return ex
