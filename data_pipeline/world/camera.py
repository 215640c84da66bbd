"""A rectilinear pinhole camera mounted on the ego vehicle.

Frames used throughout `data_pipeline.world`:

  world   X right of the road direction, Y up, Z along the road (metres);
          the ground is the plane Y = 0.
  rig     origin at the camera centre, x right, y up, z forward along the ego
          heading (horizontal); the world rotated by the ego yaw.
  camera  OpenCV convention: x right, y down, z along the optical axis. It
          differs from the rig by the (fixed) pitch of the mount.

Image coordinates are continuous pixels: pixel (u, v) covers [u, u + 1) x
[v, v + 1) and its ray passes through its centre (u + 0.5, v + 0.5). The
principal point is (W/2, H/2) and the focal length f = W / (2 tan(FoV/2)) for
the horizontal FoV, as CARLA: a 160 degree camera is still rectilinear, it just
stretches the borders.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import numpy as np


@dataclasses.dataclass(frozen=True)
class Camera:
  """Pinhole camera geometry.

  Attributes:
    width: image width W in pixels (> 0).
    height: image height H in pixels (> 0).
    fov_deg: horizontal field of view in degrees, 0 < fov < 180.
    mount_height_m: camera height above the ground in metres (> 0).
    pitch_deg: downward pitch of the optical axis in degrees, |pitch| < 45.
  """

  width: int
  height: int
  fov_deg: float
  mount_height_m: float = 1.6
  pitch_deg: float = 0.0

  def __post_init__(self):
    for name in ("width", "height"):
      v = getattr(self, name)
      if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v <= 0:
        raise ValueError(f"Camera {name} must be a positive int, got {v!r}")
    fov = self.fov_deg
    if (isinstance(fov, bool) or not isinstance(fov, (int, float, np.number))
        or not 0.0 < float(fov) < 180.0):
      raise ValueError(
          f"Camera fov_deg must be a number in (0, 180), got {fov!r}")
    if not (math.isfinite(self.mount_height_m) and self.mount_height_m > 0):
      raise ValueError(
          f"Camera mount_height_m must be > 0, got {self.mount_height_m!r}")
    if not (math.isfinite(self.pitch_deg) and abs(self.pitch_deg) < 45):
      raise ValueError(
          f"Camera pitch_deg must be in (-45, 45), got {self.pitch_deg!r}")

  @property
  def focal_px(self) -> float:
    """Focal length f = W / (2 tan(FoV/2)) in pixels (square pixels)."""
    return self.width / (2.0 * math.tan(math.radians(self.fov_deg) / 2.0))

  @property
  def principal_point(self) -> tuple[float, float]:
    """(cx, cy) = (W/2, H/2) in continuous pixel coordinates."""
    return self.width / 2.0, self.height / 2.0

  def project(self, points_cam) -> np.ndarray:
    """Projects camera-frame points to continuous pixel coordinates.

    Args:
      points_cam: float [..., 3] points (x right, y down, z forward), metres.

    Returns:
      float64 [..., 2] (u, v) = (cx + f x / z, cy + f y / z); NaN where
      z <= 0 (behind the camera; clip such geometry at a near plane first).
    """
    p = np.asarray(points_cam, np.float64)
    if p.shape[-1:] != (3,):
      raise ValueError(f"points_cam must have shape [..., 3], got {p.shape}")
    f = self.focal_px
    cx, cy = self.principal_point
    z = p[..., 2]
    ok = z > 0
    zs = np.where(ok, z, 1.0)
    uv = np.stack([cx + f * p[..., 0] / zs, cy + f * p[..., 1] / zs], -1)
    return np.where(ok[..., None], uv, np.nan)

  def rig_to_cam(self, points_rig) -> np.ndarray:
    """Rig frame (x right, y up, z forward) -> camera frame (y down, pitched).

    Args:
      points_rig: float [..., 3] metres.

    Returns:
      float64 [..., 3] camera-frame points.
    """
    p = np.asarray(points_rig, np.float64)
    sp, cp = self._pitch_sc
    # Camera axes in rig coordinates: right (1,0,0), down (0,-cp,-sp),
    # forward (0,-sp,cp) for a downward pitch.
    x = p[..., 0]
    y = -cp * p[..., 1] - sp * p[..., 2]
    z = -sp * p[..., 1] + cp * p[..., 2]
    return np.stack([x, y, z], -1)

  @property
  def _pitch_sc(self) -> tuple[float, float]:
    a = math.radians(self.pitch_deg)
    return math.sin(a), math.cos(a)

  @functools.cached_property
  def rays_rig(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-pixel ray directions in the rig frame, scaled to camera z = 1.

    A point at ray parameter t is at camera depth z = t, so the ray-cast
    parameter is directly the planar depth. Cached: computed once per camera.

    Returns:
      (dx, dy, dz), each float32 [H, W].
    """
    f = self.focal_px
    cx, cy = self.principal_point
    u = (np.arange(self.width) + 0.5 - cx) / f
    v = (np.arange(self.height) + 0.5 - cy) / f
    xc, yc = np.meshgrid(u, v)
    sp, cp = self._pitch_sc
    dx = xc
    dy = -cp * yc - sp
    dz = -sp * yc + cp
    return tuple(np.ascontiguousarray(a, np.float32) for a in (dx, dy, dz))

  @functools.cached_property
  def inv_rays_rig(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """1 / rays_rig components (float32 [H, W]), finite for the slab test."""
    out = []
    for d in self.rays_rig:
      safe = np.where(np.abs(d) < 1e-9, np.float32(1e-9), d)
      out.append((1.0 / safe).astype(np.float32))
    return tuple(out)

  @functools.cached_property
  def ray_norm(self) -> np.ndarray:
    """|d| per pixel (float32 [H, W]): Euclidean distance = depth * |d|."""
    dx, dy, dz = self.rays_rig
    return np.sqrt(dx * dx + dy * dy + dz * dz).astype(np.float32)
