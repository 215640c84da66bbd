"""Weather, lighting and the display pipeline (linear radiance -> 8-bit gray).

A weather seed w picks a kind `KINDS[w % len(KINDS)]` and jitters its
parameters with an RNG seeded by w, so `weather=3` is always fog, `weather=5`
always night, and w and w + 6 are two variants of the same kind.

The image is rendered as scalar (gray) linear radiance; `display` maps it as a
camera would before the DVS sees it: exposure -> linear response clipped at
white -> gamma 1/2.2 -> optional read noise -> round to 8 bits. Dark scenes therefore sit on
a few gray levels and produce quantisation events downstream.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

KINDS = ("clear", "sunset", "overcast", "fog", "dusk", "night")


@dataclasses.dataclass(frozen=True)
class Weather:
  """Lighting and atmosphere of one sequence (all radiances linear).

  Attributes:
    seed: the weather seed it was drawn from.
    kind: one of KINDS.
    sun_elev_deg, sun_azim_deg: sun direction (azimuth from +Z towards +X).
    sun: direct sun irradiance (0 = none).
    ambient: sky/ambient irradiance.
    sky_zenith, sky_horizon: sky radiance at the zenith and the horizon.
    fog_beta: fog extinction coefficient in 1/m (distance haze included).
    fog_radiance: radiance the fog tends to with distance.
    street_lamps: peak irradiance of a street lamp's pool of light.
    headlights: ego headlight intensity (irradiance at 1 m on axis).
    lights_on: emission scale of vehicle lamps and lamp heads (0 = off).
    window_lit_prob: fraction of building windows lit.
    exposure: linear exposure multiplier before the camera response.
    read_noise_dn: std of Gaussian read noise in 8-bit levels.
  """

  seed: int
  kind: str
  sun_elev_deg: float
  sun_azim_deg: float
  sun: float
  ambient: float
  sky_zenith: float
  sky_horizon: float
  fog_beta: float
  fog_radiance: float
  street_lamps: float
  headlights: float
  lights_on: float
  window_lit_prob: float
  exposure: float
  read_noise_dn: float

  @property
  def sun_dir(self) -> np.ndarray:
    """Unit vector towards the sun, world frame (X, Y, Z), float64 [3]."""
    el, az = math.radians(self.sun_elev_deg), math.radians(self.sun_azim_deg)
    return np.array([math.cos(el) * math.sin(az), math.sin(el),
                     math.cos(el) * math.cos(az)])


def make_weather(seed: int) -> Weather:
  """Draws the weather of seed `seed` (see the module docstring).

  Args:
    seed: int >= 0.

  Returns:
    A `Weather`.
  """
  if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) \
      or seed < 0:
    raise ValueError(f"weather seed must be an int >= 0, got {seed!r}")
  seed = int(seed)
  kind = KINDS[seed % len(KINDS)]
  r = np.random.default_rng([0x3EA7, seed])
  j = lambda lo, hi: float(r.uniform(lo, hi))
  az = j(-180, 180)
  base = dict(seed=seed, kind=kind, sun_azim_deg=az, fog_beta=j(0.002, 0.004),
              street_lamps=0.0, headlights=0.0, lights_on=0.0,
              window_lit_prob=0.0, read_noise_dn=0.0, exposure=2.0)
  if kind == "clear":
    el = j(35, 70)
    p = dict(sun_elev_deg=el, sun=j(0.9, 1.1), ambient=j(0.3, 0.4),
             sky_zenith=j(0.45, 0.6), sky_horizon=j(0.9, 1.1))
  elif kind == "sunset":
    p = dict(sun_elev_deg=j(4, 12), sun=j(0.6, 0.9), ambient=j(0.2, 0.3),
             sky_zenith=j(0.3, 0.4), sky_horizon=j(0.9, 1.3),
             lights_on=0.3, exposure=2.4)
  elif kind == "overcast":
    p = dict(sun_elev_deg=j(30, 60), sun=0.0, ambient=j(0.55, 0.7),
             sky_zenith=j(0.7, 0.8), sky_horizon=j(0.8, 0.95))
  elif kind == "fog":
    p = dict(sun_elev_deg=j(20, 50), sun=j(0.0, 0.15), ambient=j(0.5, 0.6),
             sky_zenith=0.8, sky_horizon=0.8, fog_beta=j(0.035, 0.05),
             lights_on=0.5)
  elif kind == "dusk":
    p = dict(sun_elev_deg=j(-4, 0), sun=0.0, ambient=j(0.05, 0.08),
             sky_zenith=j(0.04, 0.07), sky_horizon=j(0.12, 0.2),
             street_lamps=j(0.15, 0.25), headlights=j(20, 30), lights_on=1.0,
             window_lit_prob=j(0.2, 0.35), read_noise_dn=0.5)
  else:  # night
    p = dict(sun_elev_deg=j(-40, -15), sun=0.0, ambient=j(0.0015, 0.003),
             sky_zenith=j(0.0005, 0.001), sky_horizon=j(0.002, 0.004),
             street_lamps=j(0.08, 0.15), headlights=j(25, 40), lights_on=1.0,
             window_lit_prob=j(0.3, 0.5), read_noise_dn=0.8)
  if kind != "fog":
    p.setdefault("fog_beta", base["fog_beta"])
  p["fog_radiance"] = p["sky_horizon"]
  base.update(p)
  return Weather(**base)


# Exposed radiance e * L shown as white (8-bit 255): sunlit bright paint
# (albedo 0.8 under sun 1.1 + sky 0.4) at exposure 2 reaches ~0.7 of it.
WHITE = 10.0 / 3.0


def display(radiance: np.ndarray, weather: Weather,
            noise: np.ndarray | None = None) -> np.ndarray:
  """Linear radiance -> 8-bit display gray, as the camera feeds the DVS.

  Args:
    radiance: float32 [...] linear radiance (>= 0).
    weather: gives the exposure.
    noise: optional float32 [...] read noise in 8-bit levels, added after
      the gamma (before rounding).

  Returns:
    uint8 [...] gray = round(255 * min(e * L / WHITE, 1) ** (1 / 2.2) + n):
    a linear response clipped at white, then the 2.2 display gamma.
  """
  # No tone-mapping shoulder: a Reinhard curve x / (1 + x) before the gamma
  # compressed mid-tone log-contrast ~4.4x (slope 0.23 at mid-grey), so a car
  # against the road -- a 2x radiance ratio -- moved the log by ~0.16, below
  # every threshold of the paper; with the gamma alone the slope is 0.45
  # (1 / 2.2) up to white, as a camera image fed to CARLA's DVS.
  x = np.minimum(np.maximum(radiance, 0.0)
                 * np.float32(weather.exposure / WHITE), np.float32(1.0))
  g = np.power(x, np.float32(1.0 / 2.2)) * np.float32(255.0)
  if noise is not None:
    g = g + noise
  return np.clip(np.rint(g), 0, 255).astype(np.uint8)
