"""Ground-truth 2D boxes, visibility from the instance buffer, box filter.

Boxes: the union of a vehicle's two cuboids, every cuboid edge clipped at the
near plane z = Z_NEAR before projection, min/max over the projected points,
clipped to the image [0, W] x [0, H] (continuous pixels; see `camera`).
Because the corners of all parts are used, the box is the tight box of the
vehicle's full (unoccluded) silhouette.

Visibility: `visible_fraction` = (pixels of the instance buffer that show the
vehicle) / (pixels the vehicle would cover with nothing in front of it,
inside the image). Occlusion rule: a vehicle is labelled iff its visible
fraction is >= MIN_VISIBLE_FRACTION and at least MIN_VISIBLE_PX of its pixels
are visible; vehicles farther than the render distance are not drawn and so
never labelled.
"""

from __future__ import annotations

import math

import numpy as np

from data_pipeline.world import parts as parts_lib
from data_pipeline.world import renderer as render_lib
from evdg.core import boxes as boxes_lib

MIN_VISIBLE_FRACTION = 0.1
MIN_VISIBLE_PX = 4


def vehicle_boxes(scene, camera, t_s: float):
  """Projected boxes of all vehicles at t_s (no visibility test).

  Args:
    scene: the `Scene`; camera: the `Camera`; t_s: seconds.

  Returns:
    (boxes float64 [V, 4] (x0, y0, x1, y1), valid bool [V], c_rig float64
    [V, 2, 3], yaw_rig float64 [V, 2]) for all V vehicles of the scene.
  """
  times = np.array([float(t_s)])
  center, yaw, ps = scene.traffic.parts_at(times)
  x_e, z_e, psi = scene.ego_pose(times)
  c_rig, yaw_rig = render_lib.to_rig(center, yaw, x_e, z_e, psi,
                                     camera.mount_height_m)
  v = len(scene.traffic)
  cr = parts_lib.corners(c_rig[0], ps.half, yaw_rig[0]).reshape(v, 16, 3)
  cam = camera.rig_to_cam(cr)
  # Clip each cuboid separately, then take the union of a vehicle's two.
  b, ok = parts_lib.clipped_bbox(cam.reshape(2 * v, 8, 3), camera,
                                 render_lib.Z_NEAR)
  b, ok = b.reshape(v, 2, 4), ok.reshape(v, 2)
  lo = np.where(ok[..., None], b[..., :2], np.inf).min(1)
  hi = np.where(ok[..., None], b[..., 2:], -np.inf).max(1)
  valid = ok.any(1)
  # Not drawn beyond the render distance, so not labelled either.
  valid &= (c_rig[0, :, 2] - np.linalg.norm(ps.half, axis=1)
            ).reshape(v, 2).min(1) < render_lib.VIEW_DIST
  boxes = np.where(valid[:, None], np.concatenate([lo, hi], 1), 0.0)
  return boxes, valid, c_rig[0].reshape(v, 2, 3), yaw_rig[0].reshape(v, 2)


def unoccluded_pixels(camera, boxes, valid, c_rig, yaw_rig,
                      half) -> np.ndarray:
  """Pixels each vehicle would cover with nothing in front (inside the image).

  Args:
    camera: the `Camera`.
    boxes, valid, c_rig, yaw_rig: the outputs of `vehicle_boxes`.
    half: float [V, 2, 3] half extents of the vehicles' parts.

  Returns:
    int64 [V] pixel counts (0 for invalid vehicles).
  """
  out = np.zeros(len(valid), np.int64)
  for i in np.flatnonzero(valid):
    x0, y0, x1, y1 = boxes[i]
    roi = (int(math.floor(x0)), int(math.floor(y0)), int(math.ceil(x1)),
           int(math.ceil(y1)))
    hit = None
    for j in range(2):
      t = render_lib.slab(camera, c_rig[i, j][None], yaw_rig[i, j][None],
                          half[i, j], roi)[0]
      hit = np.isfinite(t) if hit is None else hit | np.isfinite(t)
    out[i] = int(hit.sum())
  return out


def ground_truth(scene, camera, t_s: float, instance=None) -> dict:
  """Labels of the vehicles seen at time t_s.

  Args:
    scene: the `Scene`.
    camera: the `Camera`.
    t_s: label time in seconds.
    instance: optional int32 [H, W] instance buffer of the frame at t_s
      (from `render`); rendered here when None.

  Returns:
    dict with, for the M vehicles that pass the occlusion rule (module
    docstring), ordered by track id:
      boxes float32 [M, 4] (x, y, w, h), top-left, pixels, projected 3D box;
      labels int32 [M] fine class (0 car, 1 bus, 2 truck);
      track_ids int32 [M];
      visible_fraction float32 [M] in (0, 1];
      visible_boxes float32 [M, 4] (x, y, w, h) tight box of visible pixels.
  """
  h, w = camera.height, camera.width
  if instance is None:
    instance = render_lib.render(scene, camera, t_s).instance
  instance = np.asarray(instance)
  if instance.shape != (h, w):
    raise ValueError(
        f"instance has shape {instance.shape}, camera is {(h, w)}")
  v = len(scene.traffic)
  if instance.size and (instance.min() < 0 or instance.max() > v):
    raise ValueError(
        f"instance ids must lie in [0, {v}] (this scene's track ids), got "
        f"[{instance.min()}, {instance.max()}]")
  boxes, valid, c_rig, yaw_rig = vehicle_boxes(scene, camera, t_s)
  own = unoccluded_pixels(camera, boxes, valid, c_rig, yaw_rig,
                          scene.traffic.half)
  vis = np.bincount(instance.ravel(), minlength=v + 1)[1:v + 1]
  frac = np.where(own > 0, vis / np.maximum(own, 1), 0.0)
  keep = (valid & (own > 0) & (vis >= MIN_VISIBLE_PX)
          & (frac >= MIN_VISIBLE_FRACTION))
  idx = np.flatnonzero(keep)
  # Tight boxes of the visible pixels, per track.
  ys, xs = np.nonzero(instance > 0)
  ids = instance[ys, xs] - 1
  x0 = np.full(v, np.inf)
  y0 = np.full(v, np.inf)
  x1 = np.full(v, -np.inf)
  y1 = np.full(v, -np.inf)
  if ids.size:
    # Per-track min / max by segments of the pixels sorted by track (exact
    # integers; ~10x faster than np.minimum.at).
    order = np.argsort(ids, kind="stable")
    sid = ids[order]
    starts = np.flatnonzero(np.concatenate([[True], sid[1:] != sid[:-1]]))
    tracks = sid[starts]
    xs_s, ys_s = xs[order], ys[order]
    x0[tracks] = np.minimum.reduceat(xs_s, starts)
    y0[tracks] = np.minimum.reduceat(ys_s, starts)
    x1[tracks] = np.maximum.reduceat(xs_s, starts) + 1
    y1[tracks] = np.maximum.reduceat(ys_s, starts) + 1
  b = boxes[idx]
  xywh = np.stack([b[:, 0], b[:, 1], b[:, 2] - b[:, 0], b[:, 3] - b[:, 1]], 1)
  vb = np.stack([x0[idx], y0[idx], x1[idx] - x0[idx], y1[idx] - y0[idx]], 1)
  return dict(boxes=xywh.astype(np.float32).reshape(-1, 4),
              labels=scene.traffic.kind[idx].astype(np.int32),
              track_ids=scene.traffic.track[idx].astype(np.int32),
              visible_fraction=frac[idx].astype(np.float32),
              visible_boxes=vb.astype(np.float32).reshape(-1, 4))


def filter_boxes(boxes, height: int, width: int) -> np.ndarray:
  """The paper's box filter at the image resolution (`evdg.core.boxes`).

  Keeps a box iff both sides are >= 20 s px and the diagonal is >= 60 s px,
  with s = H / 720 (for the presets' 16:9 images, the same as
  sqrt(H W / (720 * 1280))).

  Args:
    boxes: float [M, 4] (x, y, w, h) pixels.
    height, width: image size in pixels (> 0).

  Returns:
    bool [M] mask of the boxes to keep.
  """
  for name, v in (("height", height), ("width", width)):
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v <= 0:
      raise ValueError(f"filter_boxes {name} must be a positive int, got {v!r}")
  b = np.asarray(boxes, np.float64)
  if b.ndim != 2 or b.shape[1] != 4:
    if b.size == 0:
      return np.zeros((0,), bool)
    raise ValueError(f"boxes must have shape [M, 4], got {b.shape}")
  return boxes_lib.paper_mask(b, height)
