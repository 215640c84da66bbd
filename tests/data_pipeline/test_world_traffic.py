"""Traffic and routes: kinds, oncoming traffic, lane changes, no collisions."""

import dataclasses

import numpy as np
import pytest

from data_pipeline import world
from data_pipeline.world import traffic


def _footprints_overlap(traj_a, traj_b, times):
  xa, za, _ = traj_a.pose(times)
  xb, zb, _ = traj_b.pose(times)
  near_x = (np.abs(xa[:, :, None] - xb[:, None, :])
            < (traj_a.width[:, None] + traj_b.width[None, :]) / 2)
  near_z = (np.abs(za[:, :, None] - zb[:, None, :])
            < (traj_a.length[:, None] + traj_b.length[None, :]) / 2)
  return (near_x & near_z).any(0)


def test_traffic_is_varied_and_never_collides():
  kinds, oncoming, changes, ego_changes = set(), 0, 0, 0
  for town in range(6):
    s = world.Scene.create(town=town, route=0, duration_s=20.0)
    tr = s.traffic
    assert len(tr) > 0
    np.testing.assert_array_equal(tr.track, np.arange(1, len(tr) + 1))
    kinds |= set(tr.kind.tolist())
    oncoming += int(np.sum(tr.traj.direction < 0))
    changes += int(np.sum(tr.traj.x_to != tr.traj.x_from))
    ego_changes += int(s.ego.x_to[0] != s.ego.x_from[0])
    times = np.linspace(0, s.duration_s, 101)
    clash = _footprints_overlap(tr.traj, tr.traj, times)
    np.fill_diagonal(clash, False)
    assert not clash.any()
    assert not _footprints_overlap(tr.traj, s.ego, times).any()
    # Vehicles drive at their own speeds along their lanes.
    assert np.unique(np.round(tr.traj.speed, 3)).size > 1
  assert kinds == {traffic.CAR, traffic.BUS, traffic.TRUCK}
  assert oncoming > 0 and changes > 0 and ego_changes > 0


def test_kinds_have_different_sizes():
  s = world.Scene.create(town=3, route=2, duration_s=20.0)
  length = s.traffic.traj.length
  k = s.traffic.kind
  for big in (traffic.BUS, traffic.TRUCK):
    if np.any(k == big) and np.any(k == traffic.CAR):
      assert length[k == big].min() > length[k == traffic.CAR].max()


def test_poses_are_analytic_and_smooth():
  s = world.Scene.create(town=1, route=3, duration_s=10.0)
  tr = s.traffic.traj
  t = np.array([2.0, 2.0 + 1e-4])
  x, z, yaw = tr.pose(t)
  # Z advances at the vehicle's own speed in its direction.
  np.testing.assert_allclose((z[1] - z[0]) / 1e-4, tr.direction * tr.speed,
                             rtol=1e-6)
  # The heading follows the velocity (lane changes yaw the vehicle).
  vx = (x[1] - x[0]) / 1e-4
  np.testing.assert_allclose(np.tan(yaw[0]) * tr.direction * tr.speed, vx,
                             atol=1e-3)


def test_weather_drawn_from_seeds_is_deterministic():
  a = world.Scene.create(town=4, route=1, duration_s=3.0)
  b = world.Scene.create(town=4, route=1, duration_s=3.0)
  assert a.weather == b.weather and a.weather_id == b.weather_id
  kinds = {world.Scene.create(town=4, route=r, duration_s=3.0).weather.kind
           for r in range(12)}
  assert len(kinds) >= 3


def test_parked_cars_stand_in_the_parking_strip():
  from data_pipeline.world import scene as scene_lib
  from data_pipeline.world import town as town_lib
  with_parking = next(t for t in range(13)
                      if town_lib.make_town(t).park_w > 0)
  without = next(t for t in range(13) if town_lib.make_town(t).park_w == 0)
  s = scene_lib.Scene.create(with_parking, 0, duration_s=2.0)
  tr, town = s.traffic.traj, s.town
  parked = tr.speed == 0
  assert parked.sum() > 5
  x, z, yaw = tr.pose([0.0, 1.5])
  np.testing.assert_array_equal(z[0, parked], z[1, parked])
  # At the kerb, facing the side's traffic; a car fits the strip, a van
  # wider than it sticks out towards the lane by < 0.3 m.
  ax, w = np.abs(x[0, parked]), tr.width[parked]
  assert np.all(ax + w / 2 <= town.road_half + 1e-9)
  inner = ax - w / 2 - town.n_lanes * town.lane_w
  assert np.all(inner[w <= town.park_w] >= -1e-9)
  assert np.all(inner >= -0.3)
  # ... and no moving vehicle (nor the ego) ever touches a parked one.
  times = np.arange(0.0, 2.0, 0.05)
  assert not _footprints_overlap(tr.take(np.flatnonzero(parked)),
                                 tr.take(np.flatnonzero(~parked)),
                                 times).any()
  assert not _footprints_overlap(tr.take(np.flatnonzero(parked)), s.ego,
                                 times).any()
  np.testing.assert_allclose(np.cos(yaw[0, parked]),
                             np.sign(x[0, parked]), atol=1e-12)
  # Parked cars never overlap each other along their side of the street.
  for side in (1, -1):
    sel = parked & (np.sign(tr.x_from) == side)
    zs = np.sort(tr.z0[sel])
    lengths = tr.length[sel][np.argsort(tr.z0[sel])]
    assert np.all(np.diff(zs) >= (lengths[1:] + lengths[:-1]) / 2)
  assert not np.any(
      scene_lib.Scene.create(without, 0, duration_s=2.0).traffic.traj.speed
      == 0)


def test_ego_speed_range_and_parking_switch():
  from data_pipeline.world import scene as scene_lib
  from data_pipeline.world import town as town_lib
  town = next(t for t in range(13) if town_lib.make_town(t).park_w > 0)
  default = scene_lib.Scene.create(town, 1, duration_s=1.5)
  explicit = scene_lib.Scene.create(town, 1, duration_s=1.5,
                                    ego_speed=(6.0, 13.0), parking=True)
  # The default range is the world's: the same scene, draw for draw.
  for f in ("z0", "speed", "x_from"):
    np.testing.assert_array_equal(getattr(default.ego, f),
                                  getattr(explicit.ego, f))
  np.testing.assert_array_equal(default.traffic.traj.z0,
                                explicit.traffic.traj.z0)
  assert 6.0 <= default.ego.speed[0] <= 13.0
  still = scene_lib.Scene.create(town, 1, duration_s=1.5, ego_speed=(0, 0))
  assert still.ego.speed[0] == 0.0
  # Same town, weather, lane and start; the ego does not move.
  assert still.weather == default.weather
  assert still.ego.z0[0] == default.ego.z0[0]
  assert still.ego.x_from[0] == default.ego.x_from[0]
  _, z, _ = still.ego_pose(np.array([0.0, 1.5]))
  assert z[0] == z[1]
  slow = scene_lib.Scene.create(town, 1, duration_s=1.5, ego_speed=(1, 4))
  assert 1.0 <= slow.ego.speed[0] <= 4.0
  # Without parking: the same moving traffic, no parked car.
  empty = scene_lib.Scene.create(town, 1, duration_s=1.5, parking=False)
  moving = default.traffic.traj.speed > 0
  assert (~moving).sum() > 0 and np.all(empty.traffic.traj.speed > 0)
  np.testing.assert_array_equal(empty.traffic.traj.z0,
                                default.traffic.traj.z0[moving])
  for bad in [(-1, 2), (5, 4), (0, 31), (0, float("nan")), (3,), "fast"]:
    with pytest.raises(ValueError, match="ego_speed"):
      scene_lib.Scene.create(town, 1, duration_s=1.5, ego_speed=bad)


def test_preset_checks_ego_speed_and_parking():
  from data_pipeline import presets
  small = presets.get("small")
  with pytest.raises(ValueError, match="ego_speed"):
    dataclasses.replace(small, ego_speed=(4.0, 2.0))
  with pytest.raises(ValueError, match="parking"):
    dataclasses.replace(small, parking="no")
