"""Surface textures of the cuboids: one atlas of albedo patterns per material.

Every material has a periodic 2-D albedo-multiplier texture over face
coordinates (s along the face, y up from the part's bottom) at TEXEL metres:
window grids on buildings, a window band on buses, a windscreen band on truck
cabs, dark glass on car cabins, a dark sill (wheels, bumper shadow) along the
bottom of car bodies, and value noise (grain, dirt, leaves). The noise is
log-normal, `exp(amp * u)` with u uniform in [-1, 1) (normalised to mean 1):
its amplitude is a log-contrast of radiance. The camera's display gamma
(weather.display) halves log-contrast before the DVS sees it, so the
amplitudes are sized for textured surfaces to still cross the 0.25-1.0
thresholds of the paper's sensors when they move, as real street scenes do;
with +-10 % grain only silhouettes fired, ~0.01 events per pixel per 50 ms
(real driving data: ~0.1-0.5). Facades and foliage stay below the vehicles'
own contrast (body grain, dark glass and sill), so that vehicles stand out
in the events as they do in real driving data instead of drowning in
texture (world 4 halved the facade and foliage grain). Row
TOP_ROW holds the pattern for top faces (noise only, no windows). A second
atlas gives, for window texels, a per-window random value in [0, 1) (lit at
night iff it is below the weather's lit fraction) and 2 elsewhere.

Sampling is one gather per pixel (nearest texel), which is what keeps the
deferred shading cheap; parts differ by a per-part offset along s.
"""

from __future__ import annotations

import functools

import numpy as np

from data_pipeline.world import parts as parts_lib

TEXEL = 0.25      # metres per texel
NY, NS = 128, 256  # rows (32 m of height) x columns (64 m along the face)
TOP_ROW = NY - 1
N_MATERIALS = 11

# Per material: window cell along s / y (m), window fraction along s / y,
# window band [y0, y1] (m above the bottom), albedo factor in windows, noise
# log-amplitude, noise cell (m), emission when lights are on.
_BIG = 1e6
PARAMS = {
    # The sill band: full-width "window" over y in [0, 0.3] m, factor 0.3.
    parts_lib.CAR_BODY: (_BIG, _BIG, 1, 1, 0, 0.3, 0.15, 0.35, 0.5, 0),
    parts_lib.GLASS: (_BIG, _BIG, 1, 1, -1, _BIG, 0.2, 0.6, 0.25, 0),
    parts_lib.BUS_BODY: (1.5, _BIG, 0.85, 1, 1.1, 2.5, 0.2, 0.4, 0.5, 0),
    parts_lib.TRUCK_CAB: (_BIG, _BIG, 1, 1, 1.6, 2.5, 0.2, 0.4, 0.5, 0),
    parts_lib.CARGO: (_BIG, _BIG, 0, 0, 0, 0, 1, 0.9, 1.0, 0),
    parts_lib.BUILDING: (4.0, 3.5, 0.5, 0.5, 3.0, _BIG, 0.2, 0.35, 0.75, 0),
    parts_lib.FOLIAGE: (_BIG, _BIG, 0, 0, 0, 0, 1, 0.9, 0.25, 0),
    parts_lib.TRUNK: (_BIG, _BIG, 0, 0, 0, 0, 1, 0.9, 0.25, 0),
    parts_lib.POLE: (_BIG, _BIG, 0, 0, 0, 0, 1, 0.0, 1.0, 0),
    parts_lib.LAMP: (_BIG, _BIG, 0, 0, 0, 0, 1, 0.0, 1.0, 4.0),
    parts_lib.SHADOW: (_BIG, _BIG, 0, 0, 0, 0, 1, 0.0, 1.0, 0),
}
EMISSION = np.array([PARAMS[m][9] for m in range(N_MATERIALS)], np.float32)


def _cell_hash(a, b, seed: int) -> np.ndarray:
  """Deterministic value in [0, 1) per integer cell (a, b)."""
  u32 = lambda v: (np.asarray(v).astype(np.int64) & 0xFFFFFFFF).astype(
      np.uint32)
  h = (u32(a) * np.uint32(73856093)) ^ (u32(b) * np.uint32(19349663)) ^ (
      u32(seed * 83492791))
  h ^= h >> np.uint32(13)
  h *= np.uint32(1274126177)
  h ^= h >> np.uint32(16)
  return (h & np.uint32(0xFFFF)).astype(np.float64) / 65536.0


@functools.lru_cache(maxsize=1)
def atlas() -> tuple[np.ndarray, np.ndarray]:
  """The albedo-multiplier atlas and the lit-window atlas.

  Returns:
    (albedo, lit), each float32 [N_MATERIALS * NY * NS] (flattened
    [material, row, column]).
  """
  s = (np.arange(NS) + 0.5) * TEXEL
  y = (np.arange(NY) + 0.5) * TEXEL
  ss, yy = np.meshgrid(s, y)
  alb = np.ones((N_MATERIALS, NY, NS))
  lit = np.full((N_MATERIALS, NY, NS), 2.0)
  for m, (cs, cy, fs, fy, y0, y1, win_f, amp, cell, _) in PARAMS.items():
    us, uy = ss / cs, (yy - y0) / cy
    win = ((np.abs(us % 1.0 - 0.5) <= fs / 2)
           & (np.abs(uy % 1.0 - 0.5) <= fy / 2) & (yy >= y0) & (yy <= y1))
    win[TOP_ROW] = False
    noise = _cell_hash(np.floor(ss / cell), np.floor(yy / cell), 11 + m)
    # Divided by the mean of exp(amp * u) (sinh(amp) / amp): the grain
    # changes the contrast, not the material's mean brightness.
    mean = np.sinh(amp) / amp if amp > 0 else 1.0
    alb[m] = np.where(win, win_f, 1.0) * np.exp(amp * (2 * noise - 1)) / mean
    cell_id = _cell_hash(np.floor(us), np.floor(uy), 101 + m)
    lit[m] = np.where(win, cell_id, 2.0)
  return (alb.astype(np.float32).ravel(), lit.astype(np.float32).ravel())
