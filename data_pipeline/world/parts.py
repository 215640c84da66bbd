"""Oriented cuboids: the one primitive every object of the world is built of.

A `PartSet` holds N cuboids as arrays. Each cuboid has a centre, half extents
(along its own right / up / forward axes) and a yaw (heading, radians, from
+Z towards +X, rotation about the vertical axis), a material, an albedo, the
track id of the vehicle it belongs to (0 = static scenery) and a texture seed.
Vehicles are unions of exactly two cuboids (body + cabin, cab + cargo box,
bus body + roof unit), so vehicle parts reshape to [V, 2].

This module also holds the projection of cuboids to 2D boxes with near-plane
clipping, shared by the renderer (for regions of interest) and the ground
truth (for labels).
"""

from __future__ import annotations

import dataclasses

import numpy as np

# Materials (indices into the tables below and in `render`).
CAR_BODY, GLASS, BUS_BODY, TRUCK_CAB, CARGO, BUILDING, FOLIAGE, TRUNK, POLE, \
    LAMP, SHADOW = range(11)
VEHICLE_BODIES = (CAR_BODY, BUS_BODY, TRUCK_CAB, CARGO)

# The 8 corners of the unit cube [-1, 1]^3 and its 12 edges.
UNIT_CORNERS = np.array(
    [[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], np.float64)
CUBE_EDGES = np.array(
    [(a, b) for a in range(8) for b in range(a + 1, 8)
     if np.sum(UNIT_CORNERS[a] != UNIT_CORNERS[b]) == 1], np.int64)


@dataclasses.dataclass(frozen=True)
class PartSet:
  """N cuboids (see the module docstring).

  Attributes:
    center: float64 [N, 3] world centre (X, Y, Z), metres.
    half: float64 [N, 3] half extents (right, up, forward), metres.
    yaw: float64 [N] heading, radians.
    material: int32 [N] material index.
    albedo: float32 [N] base albedo in (0, 1).
    track: int32 [N] track id of the owning vehicle, 0 for scenery.
    seed: int32 [N] texture seed.
  """

  center: np.ndarray
  half: np.ndarray
  yaw: np.ndarray
  material: np.ndarray
  albedo: np.ndarray
  track: np.ndarray
  seed: np.ndarray

  def __len__(self) -> int:
    return int(self.yaw.shape[-1])

  def take(self, idx) -> "PartSet":
    """The parts at integer (or boolean) index `idx` along the part axis."""
    return PartSet(*(getattr(self, f.name)[idx]
                     for f in dataclasses.fields(self)))


def concat(sets) -> PartSet:
  """Concatenates PartSets along the part axis."""
  return PartSet(*(np.concatenate([getattr(s, f.name) for s in sets])
                   for f in dataclasses.fields(PartSet)))


def corners(center, half, yaw) -> np.ndarray:
  """Corners of oriented cuboids.

  Args:
    center: float [..., 3] centres.
    half: float [..., 3] half extents (right, up, forward).
    yaw: float [...] headings (radians) in the same frame as `center`.

  Returns:
    float64 [..., 8, 3] corners (ordered as UNIT_CORNERS).
  """
  center = np.asarray(center, np.float64)
  half = np.asarray(half, np.float64)
  yaw = np.asarray(yaw, np.float64)
  local = UNIT_CORNERS * half[..., None, :]
  c, s = np.cos(yaw)[..., None], np.sin(yaw)[..., None]
  # Local right (1,0,0) -> (c, 0, -s); local forward (0,0,1) -> (s, 0, c).
  x = center[..., None, 0] + c * local[..., 0] + s * local[..., 2]
  z = center[..., None, 2] - s * local[..., 0] + c * local[..., 2]
  y = center[..., None, 1] + local[..., 1]
  return np.stack([x, y, z], -1)


def clipped_bbox(corners_cam, camera, z_near: float = 0.1):
  """Image box of cuboids from their corners, clipped at a near plane.

  Each cuboid's 12 edges are clipped to z >= z_near before projecting (so
  geometry behind the camera never flips sign), then min/max (u, v) is taken
  and clipped to the image [0, W] x [0, H] (continuous pixel coordinates).

  Args:
    corners_cam: float [N, 8, 3] camera-frame corners (x right, y down,
      z forward).
    camera: the `Camera`.
    z_near: near-plane depth in metres (> 0).

  Returns:
    (boxes, valid): float64 [N, 4] (x0, y0, x1, y1) and bool [N], False where
    the cuboid lies entirely behind the near plane or outside the image
    (then the box is zeros).
  """
  p = np.asarray(corners_cam, np.float64)
  a = p[:, CUBE_EDGES[:, 0]]
  b = p[:, CUBE_EDGES[:, 1]]                       # [N, 12, 3]
  za, zb = a[..., 2], b[..., 2]
  # Edge points at z = z_near where an edge crosses the plane.
  denom = np.where(za == zb, 1.0, zb - za)
  s = np.clip((z_near - za) / denom, 0.0, 1.0)[..., None]
  cross = a + s * (b - a)
  crosses = (za - z_near) * (zb - z_near) < 0
  pts = np.concatenate([p, cross], 1)              # [N, 20, 3]
  ok = np.concatenate([p[..., 2] >= z_near, crosses], 1)
  f = camera.focal_px
  cx, cy = camera.principal_point
  zs = np.where(ok, np.maximum(pts[..., 2], z_near), 1.0)
  u = cx + f * pts[..., 0] / zs
  v = cy + f * pts[..., 1] / zs
  big = np.inf
  x0 = np.where(ok, u, big).min(1)
  x1 = np.where(ok, u, -big).max(1)
  y0 = np.where(ok, v, big).min(1)
  y1 = np.where(ok, v, -big).max(1)
  any_ok = ok.any(1)
  w, h = camera.width, camera.height
  x0c, x1c = np.clip(x0, 0, w), np.clip(x1, 0, w)
  y0c, y1c = np.clip(y0, 0, h), np.clip(y1, 0, h)
  valid = any_ok & (x1c > x0c) & (y1c > y0c)
  boxes = np.where(valid[:, None], np.stack([x0c, y0c, x1c, y1c], 1), 0.0)
  return boxes, valid
