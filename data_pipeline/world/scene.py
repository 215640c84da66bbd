"""A scene: one sequence of the world, fixed by (town, route, weather) seeds."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from data_pipeline import presets as presets_lib
from data_pipeline.world import town as town_lib
from data_pipeline.world import traffic as traffic_lib
from data_pipeline.world import weather as weather_lib

MAX_DURATION_S = 120.0


def _check_seed(name, v):
  if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0:
    raise ValueError(f"{name} must be an int >= 0, got {v!r}")
  return int(v)


@dataclasses.dataclass(frozen=True, eq=False)
class Scene:
  """Everything needed to render any time t in [0, duration_s].

  Attributes:
    town_id, route_id, weather_id: the seeds.
    town: the `Town` (layout, scenery, textures).
    ego: the ego's `Trajectories` (length 1); the camera rides on it.
    traffic: the other vehicles (`Traffic`).
    weather: the `Weather`.
    duration_s: sequence length in seconds.
  """

  town_id: int
  route_id: int
  weather_id: int
  town: town_lib.Town
  ego: traffic_lib.Trajectories
  traffic: traffic_lib.Traffic
  weather: weather_lib.Weather
  duration_s: float

  @classmethod
  def create(cls, town: int, route: int, weather: int | None = None,
             duration_s: float = 25.0,
             ego_speed: tuple[float, float] = traffic_lib.EGO_SPEED_MPS,
             parking: bool = True) -> "Scene":
    """Builds a scene deterministically from its seeds.

    Args:
      town: town seed (>= 0): layout, textures, traffic density.
      route: route seed (>= 0): the ego's lane, start, speed and lane change,
        and the traffic drawn around it.
      weather: weather seed (>= 0; kind = weather_lib.KINDS[w % 6]) or None
        to draw it from (town, route).
      duration_s: sequence length in seconds, in (0, 120].
      ego_speed: (lo, hi) range of the ego's speed in m/s, 0 <= lo <= hi
        <= presets.MAX_EGO_SPEED_MPS (lo = hi = 0: the ego stands). The
        town, the weather and the ego's lane and start do not depend on it
        (the traffic does: it is placed around the ego's path).
      parking: fill the parking strips with parked cars.

    Returns:
      A `Scene`.
    """
    town = _check_seed("town", town)
    route = _check_seed("route", route)
    if (isinstance(duration_s, bool)
        or not isinstance(duration_s, (int, float, np.number))
        or not math.isfinite(duration_s)
        or not 0 < duration_s <= MAX_DURATION_S):
      raise ValueError(
          f"duration_s must be in (0, {MAX_DURATION_S}], got {duration_s!r}")
    ego_speed = presets_lib.check_ego_speed(ego_speed)
    rng = np.random.default_rng([0x5CE4, town, route])
    if weather is None:
      weather = int(rng.integers(0, 2 ** 31 - 1))
    weather = _check_seed("weather", weather)
    t = town_lib.make_town(town)
    ego = traffic_lib.make_ego(t, float(duration_s), rng, ego_speed)
    traffic = traffic_lib.make_traffic(t, ego, float(duration_s), rng,
                                       parking=bool(parking))
    return cls(town_id=town, route_id=route, weather_id=weather, town=t,
               ego=ego, traffic=traffic,
               weather=weather_lib.make_weather(weather),
               duration_s=float(duration_s))

  def ego_pose(self, t_s) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ego (camera) ground position and heading at times t_s.

    Args:
      t_s: float [B] seconds.

    Returns:
      (X, Z, yaw), each float64 [B].
    """
    x, z, yaw = self.ego.pose(t_s)
    return x[:, 0], z[:, 0], yaw[:, 0]
