"""Pinhole camera: projection oracles and argument checks."""

import math

import numpy as np
import pytest

from data_pipeline import world
from data_pipeline.world import parts


@pytest.mark.parametrize("fov", [45.0, 65.0, 90.0, 130.0, 160.0])
def test_width_at_depth_spans_f_w_over_z(fov):
  cam = world.Camera(1280, 720, fov)
  f = 1280 / (2 * math.tan(math.radians(fov) / 2))
  assert cam.focal_px == pytest.approx(f, rel=1e-12)
  for z, w, x in ((5.0, 1.8, 0.3), (20.0, 4.5, -2.0), (60.0, 2.5, 7.0)):
    uv = cam.project([[x, 0.5, z], [x + w, 0.5, z]])
    assert uv[1, 0] - uv[0, 0] == pytest.approx(f * w / z, rel=1e-9)
    # Same v for the same height and depth; principal point at W/2, H/2.
    assert uv[0, 1] == pytest.approx(360 + f * 0.5 / z)


def test_160_degrees_is_rectilinear_not_fisheye():
  cam = world.Camera(320, 180, 160.0)
  # A straight 3D line far off-axis stays straight in the image.
  s = np.linspace(0, 1, 7)[:, None]
  p = np.array([-30.0, 1.0, 3.0]) * (1 - s) + np.array([25.0, -2.0, 9.0]) * s
  uv = cam.project(p)
  d = uv - uv[0]
  cross = d[:, 0] * d[-1, 1] - d[:, 1] * d[-1, 0]
  assert np.max(np.abs(cross)) < 1e-6 * np.max(np.abs(d)) ** 2
  # A ray at angle theta lands at f tan(theta) from the centre.
  th = math.radians(70)
  u = cam.project([[math.sin(th), 0.0, math.cos(th)]])[0, 0]
  assert u - 160 == pytest.approx(cam.focal_px * math.tan(th), rel=1e-9)


def test_rays_pass_through_pixel_centres():
  cam = world.Camera(32, 18, 90.0, pitch_deg=5.0)
  dx, dy, dz = cam.rays_rig
  rig = np.stack([dx, dy, dz], -1) * 7.0
  uv = cam.project(cam.rig_to_cam(rig))
  u, v = np.meshgrid(np.arange(32) + 0.5, np.arange(18) + 0.5)
  np.testing.assert_allclose(uv[..., 0], u, atol=1e-4)
  np.testing.assert_allclose(uv[..., 1], v, atol=1e-4)
  # The ray parameter is the planar depth.
  np.testing.assert_allclose(cam.rig_to_cam(rig)[..., 2], 7.0, rtol=1e-5)


def test_behind_camera_projects_to_nan():
  uv = world.Camera(32, 18, 90.0).project([[1.0, 0.0, -2.0], [0, 0, 0.0]])
  assert np.all(np.isnan(uv))


@pytest.mark.parametrize("kwargs", [
    dict(width=320, height=180, fov_deg=0.0),
    dict(width=320, height=180, fov_deg=180.0),
    dict(width=320, height=180, fov_deg=-30.0),
    dict(width=0, height=180, fov_deg=90.0),
    dict(width=320, height=-1, fov_deg=90.0),
    dict(width=320.0, height=180, fov_deg=90.0),
    dict(width=320, height=180, fov_deg=90.0, mount_height_m=0.0),
])
def test_bad_camera_raises(kwargs):
  with pytest.raises(ValueError):
    world.Camera(**kwargs)


def test_near_plane_clipping_oracle():
  cam = world.Camera(320, 180, 90.0)
  f = cam.focal_px
  # A box straddling the camera plane: x in [1, 3], y in [-1, 1], z in
  # [-3, 3]. Its part in front of z_near = 0.1 starts at u = cx + f / 3
  # (nearest edge x = 1 at the far face z = 3) and runs off the right edge.
  c = parts.corners([[2.0, 0.0, 0.0]], [[1.0, 1.0, 3.0]], [0.0])
  boxes, valid = parts.clipped_bbox(c, cam, 0.1)
  assert valid[0]
  np.testing.assert_allclose(boxes[0], [160 + f / 3, 0, 320, 180])
  # Projecting the corners naively flips the ones behind the camera.
  naive = cam.project(c[0])
  assert np.isnan(naive).any()
  # Entirely behind the near plane: invalid.
  c = parts.corners([[0.0, 0.0, -2.0]], [[1.0, 1.0, 1.0]], [0.0])
  assert not parts.clipped_bbox(c, cam, 0.1)[1][0]
