"""Towns: a seed fixes the road layout, the scenery and its textures.

A town is one long straight street along +Z (Z in [Z_MIN, Z_MAX] metres):
`n_lanes` lanes per direction (right-hand traffic: the ego direction +Z uses
X > 0, oncoming traffic X < 0), painted lane lines (solid centre and edge
lines, dashed lane dividers), in most towns a parking strip outside each edge
line where cars stand at the kerb (`traffic` fills it), kerbs, sidewalks with street lamps and trees,
and blocks of buildings of varying length, height, depth and set-back with
gaps (side streets) between them; the sky beyond. Textures are defined in
world metres so that they move with the scene (events come from motion, not
from swimming textures) and are pre-filtered at several resolutions so that
distant ground does not alias into flicker.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from data_pipeline.world import parts as parts_lib

Z_MIN, Z_MAX = -400.0, 2600.0   # extent of the street, metres
LAT_RES = 0.02                  # lateral profile resolution, metres
LAT_XMAX = 80.0                 # lateral profile covers [-LAT_XMAX, LAT_XMAX]
LAT_LEVELS = 9                  # box-filter widths LAT_RES * 2**k
TEX_SIZE = 256                  # ground noise texture, texels (level 0)
TEX_TEXEL = 0.04                # metres per level-0 texel


@dataclasses.dataclass(frozen=True, eq=False)
class Town:
  """Layout, scenery and textures of one town (see the module docstring).

  Attributes:
    seed: the town seed.
    n_lanes: lanes per direction (1-3).
    lane_w: lane width, metres.
    road_half: half width of the carriageway (lane area + parking strip or
      shoulder), metres.
    park_w: width of the parking strip outside each edge line (0: none).
    park_occupancy: probability that a parking place holds a car, [0, 1].
    kerb_w, sidewalk_w: kerb and sidewalk widths, metres.
    dash_period, dash_on: lane-divider dash period and painted length, m.
    lat_base, lat_solid, lat_dash: float32 [LAT_LEVELS * n] pre-filtered
      lateral profiles (ground albedo, solid paint, dashed paint) over
      X = -LAT_XMAX + LAT_RES * i, level k at offset k * n.
    tex: float32 flat mip pyramid of the ground noise texture (zero mean),
      level k of size (TEX_SIZE >> k)^2 at offset tex_offsets[k].
    tex_offsets: int64 [levels].
    static: PartSet of the scenery, sorted by centre Z.
    static_reach: largest half extent along Z of a static part, metres.
    lamp_x: float64 [2] lamp-head X on either side; lamp_z0, lamp_spacing:
      lamp-head Z = lamp_z0 + k * lamp_spacing; lamp_y: lamp-head height.
    mean_gap_m: mean gap between vehicles in a lane (traffic density).
  """

  seed: int
  n_lanes: int
  lane_w: float
  road_half: float
  park_w: float
  park_occupancy: float
  kerb_w: float
  sidewalk_w: float
  dash_period: float
  dash_on: float
  lat_base: np.ndarray
  lat_solid: np.ndarray
  lat_dash: np.ndarray
  tex: np.ndarray
  tex_offsets: np.ndarray
  static: parts_lib.PartSet
  static_reach: float
  lamp_x: np.ndarray
  lamp_z0: float
  lamp_spacing: float
  lamp_y: float
  mean_gap_m: float

  def park_x(self, direction: int) -> float:
    """Centre X of the parking strip beside the lanes of a direction.

    Args:
      direction: +1 (the ego's side, X > 0) or -1 (the oncoming side).
    """
    if direction not in (1, -1) or self.park_w <= 0:
      raise ValueError(f"town {self.seed} has no parking strip on side "
                       f"{direction}")
    return direction * (self.n_lanes * self.lane_w + self.park_w / 2)

  def lane_x(self, direction: int, lane: int) -> float:
    """Centre X of lane `lane` (0 = next to the centre line) of a direction.

    Args:
      direction: +1 (along +Z, X > 0) or -1 (oncoming, X < 0).
      lane: 0 <= lane < n_lanes.
    """
    if direction not in (1, -1) or not 0 <= lane < self.n_lanes:
      raise ValueError(f"no lane {lane} in direction {direction} "
                       f"(town has {self.n_lanes} lanes per direction)")
    return direction * (lane + 0.5) * self.lane_w


def _prefilter(profile: np.ndarray) -> np.ndarray:
  """Box-filters a 1-D profile at widths 2**k samples, k < LAT_LEVELS."""
  n = profile.shape[0]
  c = np.concatenate([[0.0], np.cumsum(profile, dtype=np.float64)])
  out = []
  i = np.arange(n)
  for k in range(LAT_LEVELS):
    r = 2 ** k / 2.0
    lo = np.clip(np.floor(i - r + 0.5).astype(int), 0, n)
    hi = np.clip(np.floor(i + r + 0.5).astype(int), 0, n)
    hi = np.maximum(hi, lo + 1)
    hi = np.minimum(hi, n)
    lo = np.minimum(lo, hi - 1)
    out.append((c[hi] - c[lo]) / (hi - lo))
  return np.concatenate(out).astype(np.float32)


def _noise_pyramid(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
  """Periodic multi-octave noise texture (zero mean, unit std) and its mips."""
  n = TEX_SIZE
  k = np.fft.fftfreq(n)
  k2 = k[:, None] ** 2 + k[None, :] ** 2
  img = np.zeros((n, n))
  for sigma, amp in ((0.7, 0.6), (3.0, 0.35), (20.0, 0.5)):
    white = np.fft.fft2(rng.standard_normal((n, n)))
    g = np.real(np.fft.ifft2(white * np.exp(-2 * (np.pi * sigma) ** 2 * k2)))
    img += amp * g / (g.std() + 1e-12)
  img = (img - img.mean()) / img.std()
  levels, offsets, off = [], [], 0
  while True:
    levels.append(img.astype(np.float32).ravel())
    offsets.append(off)
    off += img.size
    if img.shape[0] == 1:
      break
    img = 0.25 * (img[0::2, 0::2] + img[1::2, 0::2] + img[0::2, 1::2]
                  + img[1::2, 1::2])
  return np.concatenate(levels), np.array(offsets, np.int64)


def _lateral(n_lanes, lane_w, road_half, kerb_w, sidewalk_w, rng):
  """Lateral ground profiles (albedo, solid paint, dashed paint) over X."""
  x = -LAT_XMAX + LAT_RES * np.arange(int(round(2 * LAT_XMAX / LAT_RES)))
  ax = np.abs(x)
  asphalt = rng.uniform(0.10, 0.17)
  kerb = rng.uniform(0.40, 0.55)
  walk = rng.uniform(0.24, 0.36)
  verge = rng.uniform(0.14, 0.24)
  base = np.full_like(x, verge)
  base[ax < road_half + kerb_w + sidewalk_w] = walk
  base[ax < road_half + kerb_w] = kerb
  base[ax < road_half] = asphalt
  line_w, paint = 0.15, rng.uniform(0.45, 0.6)
  solid = np.zeros_like(x)
  # Double solid centre line and solid edge lines.
  solid[np.abs(ax - 0.12) < line_w / 2] = paint
  solid[np.abs(ax - (n_lanes * lane_w - 0.1)) < line_w / 2] = paint
  dash = np.zeros_like(x)
  for j in range(1, n_lanes):
    dash[np.abs(ax - j * lane_w) < line_w / 2] = paint
  return _prefilter(base), _prefilter(solid), _prefilter(dash)


def _box(center, half, material, albedo, seed, yaw=0.0):
  return (tuple(center), tuple(half), yaw, material, albedo, seed)


def _scenery(rng, road_half, kerb_w, sidewalk_w, lamp_spacing, lamp_z0):
  """Buildings, trees and street lamps on both sides of the street."""
  boxes = []
  walk_out = road_half + kerb_w + sidewalk_w
  h_lo, h_hi = sorted(rng.uniform(5, 30, 2))
  h_hi = max(h_hi, h_lo + 4)
  tree_p = rng.uniform(0.2, 0.9)
  seeds = lambda: int(rng.integers(0, 2 ** 31 - 1))
  for side in (-1.0, 1.0):
    z = Z_MIN + rng.uniform(0, 20)
    while z < Z_MAX:
      if rng.random() < 0.12:            # side street / empty lot
        z += rng.uniform(10, 25)
        continue
      length = rng.uniform(8, 40)
      depth = rng.uniform(8, 20)
      height = rng.uniform(h_lo, h_hi)
      x_front = walk_out + (rng.uniform(0.3, 1.5) if rng.random() < 0.6
                            else rng.uniform(2, 8))
      boxes.append(_box((side * (x_front + depth / 2), height / 2,
                         z + length / 2), (depth / 2, height / 2, length / 2),
                        parts_lib.BUILDING, rng.uniform(0.25, 0.6), seeds()))
      z += length + (rng.uniform(0.0, 1.5) if rng.random() < 0.7
                     else rng.uniform(3, 8))
    if sidewalk_w >= 2.5:
      z = Z_MIN + rng.uniform(0, 10)
      x_tree = walk_out - 1.0
      while z < Z_MAX:
        if rng.random() < tree_p:
          r = rng.uniform(1.0, 1.8)
          trunk_h = rng.uniform(2.0, 3.5)
          boxes.append(_box((side * x_tree, trunk_h / 2, z),
                            (0.15, trunk_h / 2, 0.15), parts_lib.TRUNK,
                            rng.uniform(0.12, 0.2), seeds()))
          boxes.append(_box((side * x_tree, trunk_h + r * 0.9, z),
                            (r, r * 0.9, r), parts_lib.FOLIAGE,
                            rng.uniform(0.1, 0.2), seeds()))
        z += rng.uniform(8, 16)
    for k in range(int((Z_MAX - Z_MIN) / lamp_spacing) + 1):
      zl = lamp_z0 + k * lamp_spacing
      if zl > Z_MAX:
        break
      x_pole = road_half + kerb_w + 0.4
      boxes.append(_box((side * x_pole, 3.5, zl), (0.1, 3.5, 0.1),
                        parts_lib.POLE, 0.35, seeds()))
      boxes.append(_box((side * (x_pole - 0.8), 7.0, zl), (0.7, 0.1, 0.25),
                        parts_lib.LAMP, 0.6, seeds()))
  c, h, y, m, a, s = (np.array(v) for v in zip(*boxes))
  order = np.argsort(c[:, 2], kind="stable")
  ps = parts_lib.PartSet(
      center=c.astype(np.float64), half=h.astype(np.float64),
      yaw=y.astype(np.float64), material=m.astype(np.int32),
      albedo=a.astype(np.float32), track=np.zeros(len(m), np.int32),
      seed=s.astype(np.int32))
  return ps.take(order)


def make_town(seed: int) -> Town:
  """Builds town `seed` deterministically.

  Args:
    seed: int >= 0.

  Returns:
    A `Town`.
  """
  if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) \
      or seed < 0:
    raise ValueError(f"town seed must be an int >= 0, got {seed!r}")
  rng = np.random.default_rng([0x70E7, int(seed)])
  n_lanes = int(rng.choice([1, 2, 3], p=[0.3, 0.45, 0.25]))
  lane_w = float(rng.uniform(3.2, 3.7))
  # Parking strips come from a stream of their own, so adding them left the
  # rest of each town's draws (layout, scenery, textures) as they were.
  prng = np.random.default_rng([0x9A4C, int(seed)])
  has_parking = bool(prng.random() < 0.8)
  park_w = float(prng.uniform(2.1, 2.5)) if has_parking else 0.0
  park_occupancy = float(prng.uniform(0.35, 0.85)) if has_parking else 0.0
  road_half = n_lanes * lane_w + (park_w if has_parking else 0.4)
  kerb_w = 0.3
  sidewalk_w = float(rng.uniform(2.0, 5.0))
  lamp_spacing = float(rng.uniform(25, 40))
  lamp_z0 = Z_MIN + float(rng.uniform(0, lamp_spacing))
  base, solid, dash = _lateral(n_lanes, lane_w, road_half, kerb_w,
                               sidewalk_w, rng)
  tex, offsets = _noise_pyramid(rng)
  static = _scenery(rng, road_half, kerb_w, sidewalk_w, lamp_spacing,
                    lamp_z0)
  x_head = road_half + kerb_w + 0.4 - 0.8
  return Town(
      seed=int(seed), n_lanes=n_lanes, lane_w=lane_w, road_half=road_half,
      park_w=park_w, park_occupancy=park_occupancy,
      kerb_w=kerb_w, sidewalk_w=sidewalk_w,
      dash_period=float(rng.choice([6.0, 9.0, 12.0])), dash_on=3.0,
      lat_base=base, lat_solid=solid, lat_dash=dash, tex=tex,
      tex_offsets=offsets, static=static,
      static_reach=float(static.half[:, 2].max()),
      lamp_x=np.array([-x_head, x_head]), lamp_z0=lamp_z0,
      lamp_spacing=lamp_spacing, lamp_y=7.0,
      mean_gap_m=float(rng.uniform(10, 35)))
