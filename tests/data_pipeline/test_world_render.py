"""Renderer: determinism, FoV, motion, weather, argument checks."""

import numpy as np
import pytest

from data_pipeline import world

H, W = 90, 160


@pytest.fixture(scope="module")
def scene():
  return world.Scene.create(town=1, route=0, weather=0, duration_s=8.0)


def test_frame_shapes_and_determinism(scene):
  cam = world.Camera(W, H, 90.0)
  f = world.render(scene, cam, 1.0)
  assert f.gray.shape == (H, W) and f.gray.dtype == np.uint8
  assert f.instance.shape == (H, W) and f.instance.dtype == np.int32
  assert f.depth.shape == (H, W) and f.depth.dtype == np.float32
  assert np.all(f.depth > 0)
  again = world.Scene.create(town=1, route=0, weather=0, duration_s=8.0)
  g = world.render(again, cam, 1.0)
  np.testing.assert_array_equal(f.gray, g.gray)
  np.testing.assert_array_equal(f.instance, g.instance)
  np.testing.assert_array_equal(f.depth, g.depth)
  # A different route is a different sequence.
  other = world.Scene.create(town=1, route=1, weather=0, duration_s=8.0)
  assert np.any(world.render(other, cam, 1.0).gray != f.gray)


def test_render_many_equals_render(scene):
  cam = world.Camera(W, H, 65.0)
  times = [0.5, 0.505, 3.0]
  many = world.render_many(scene, cam, times)
  for t, fm in zip(times, many):
    fs = world.render(scene, cam, t)
    assert fm.t_s == t
    np.testing.assert_array_equal(fm.gray, fs.gray)
    np.testing.assert_array_equal(fm.instance, fs.instance)


@pytest.mark.parametrize("weather", [0, 3, 4, 5])  # clear fog dusk night
def test_standing_camera_reuses_scenery_bit_for_bit(weather):
  # A standing camera draws its scenery once per scene (the static layer)
  # and only the vehicle pixels per frame; the frames must be the full
  # render's, byte for byte (the dataset's checksums rest on it), in every
  # weather: fog (depth), dusk and night (read noise, lamps, headlights).
  from data_pipeline.world import renderer
  s = world.Scene.create(town=3, route=1, weather=weather, duration_s=0.5,
                         ego_speed=(0.0, 0.0), parking=False)
  cam = world.Camera(W, H, 90.0)
  times = [0.0, 0.01, 0.02, 0.25, 0.5]
  full = renderer._render_batch(s, cam, times, reuse_static=False)
  for chunk in (times[:2], times[2:]):  # the second batch reuses the layer
    for f, g in zip(renderer._render_batch(s, cam, chunk),
                    full[times.index(chunk[0]):]):
      np.testing.assert_array_equal(f.gray, g.gray)
      np.testing.assert_array_equal(f.instance, g.instance)
      np.testing.assert_array_equal(f.depth, g.depth)
  assert list(renderer._STATIC_LAYERS[s]) == [(cam, (
      *map(float, (a[0] for a in s.ego_pose([0.0]))),))]
  assert any(np.any(f.instance > 0) for f in full)  # vehicles drawn


def test_moving_camera_has_no_static_layer(scene):
  from data_pipeline.world import renderer
  world.render_many(scene, world.Camera(W, H, 90.0), [1.0, 1.05])
  assert scene not in renderer._STATIC_LAYERS


def test_ground_depth_is_planar_ray_cast(scene):
  cam = world.Camera(W, H, 90.0)
  f = world.render(scene, cam, 2.0)
  # Bottom row, background pixels: the ground at depth h f / (v + .5 - cy).
  v = H - 1
  expect = cam.mount_height_m * cam.focal_px / (v + 0.5 - H / 2)
  row = f.depth[v][f.instance[v] == 0]
  assert row.size > 0
  assert np.any(np.abs(row - expect) < 1e-3 * expect)
  assert np.all(row <= expect * (1 + 1e-5))


def test_fov_changes_frame_and_object_scale(scene):
  t = 2.0
  narrow, wide = world.Camera(W, H, 45.0), world.Camera(W, H, 130.0)
  fn, fw = world.render(scene, narrow, t), world.render(scene, wide, t)
  assert np.mean(fn.gray != fw.gray) > 0.3
  gn = world.ground_truth(scene, narrow, t, fn.instance)
  gw = world.ground_truth(scene, wide, t, fw.instance)
  common = np.intersect1d(gn["track_ids"], gw["track_ids"])
  assert common.size > 0
  ratio = narrow.focal_px / wide.focal_px
  n_inside = 0
  for tid in common:
    bn = gn["boxes"][gn["track_ids"] == tid][0]
    bw = gw["boxes"][gw["track_ids"] == tid][0]
    if bn[0] > 0 and bn[1] > 0 and bn[0] + bn[2] < W and bn[1] + bn[3] < H:
      # Same 3D box, not cut by the image: sizes scale exactly with f.
      np.testing.assert_allclose(bn[2:] / bw[2:], ratio, rtol=1e-3)
      n_inside += 1
  assert n_inside > 0
  # The same vehicles look smaller through the wide FoV. (Over all labelled
  # vehicles this need not hold: the wide view also takes in the parked
  # cars right beside the camera, which the narrow one does not see.)
  def area(g):
    keep = np.isin(g["track_ids"], common)
    return np.median(g["boxes"][keep, 2] * g["boxes"][keep, 3])
  assert area(gw) < area(gn)


def test_vehicles_and_ego_move(scene):
  cam = world.Camera(W, H, 90.0)
  f0, f1 = world.render_many(scene, cam, [2.0, 2.05])
  assert np.any(f0.gray != f1.gray)
  x0, z0, _ = scene.ego_pose([2.0])
  x1, z1, _ = scene.ego_pose([2.05])
  assert z1[0] > z0[0]
  # Other vehicles move in the world on their own; parked ones stand.
  tr = scene.traffic.traj
  _, za, _ = tr.pose([2.0])
  _, zb, _ = tr.pose([2.05])
  moving = tr.speed > 0
  assert moving.any()
  assert np.all(np.abs(zb - za)[:, moving] > 0)
  np.testing.assert_array_equal(zb[:, ~moving], za[:, ~moving])
  # Their pixels change between the frames.
  veh = (f0.instance > 0) | (f1.instance > 0)
  assert veh.any() and np.any(f0.gray[veh] != f1.gray[veh])


def test_night_is_dark_and_fog_lowers_contrast():
  cam = world.Camera(W, H, 90.0)
  frames = {}
  for w in (0, 3, 5):  # clear, fog, night (world.WEATHER_KINDS)
    s = world.Scene.create(town=2, route=0, weather=w, duration_s=4.0)
    assert s.weather.kind == world.WEATHER_KINDS[w]
    frames[s.weather.kind] = world.render(s, cam, 1.0)
  clear, fog, night = (frames[k].gray.astype(float)
                       for k in ("clear", "fog", "night"))
  assert night.mean() < 0.4 * clear.mean()
  # Dark scenes live on a few low gray levels (quantisation events
  # downstream).
  assert np.median(night) < 40 and np.mean(night < 64) > 0.8
  # Fog lowers contrast overall, and far away most of all.
  assert fog.std() < 0.85 * clear.std()
  far = frames["clear"].depth > 40
  assert far.mean() > 0.1
  assert fog[far].std() < 0.5 * clear[far].std()


@pytest.mark.parametrize("t", [-0.1, 100.0, float("nan")])
def test_bad_time_raises(scene, t):
  with pytest.raises(ValueError):
    world.render(scene, world.Camera(W, H, 90.0), t)


@pytest.mark.parametrize("kwargs", [
    dict(town=-1, route=0), dict(town=0, route=-2), dict(town=0.5, route=0),
    dict(town=0, route=0, weather=-1), dict(town=0, route=0, duration_s=0.0),
    dict(town=0, route=0, duration_s=1e4),
])
def test_bad_scene_raises(kwargs):
  with pytest.raises(ValueError):
    world.Scene.create(**kwargs)
