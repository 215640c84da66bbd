"""The ray-casting renderer: ground plane + oriented cuboids, in NumPy.

Per pixel the nearest hit over {ground plane, cuboids} wins (depth buffer);
the sky fills the rest. Costs are kept low on 2 CPU cores by
  * working in the ego "rig" frame, where the camera rays, their inverses,
    the ground hit distance and every ground texture filter footprint are
    per-camera constants (cached; the ego only moves and yaws, so the
    ground hit of a ray never changes, only its world texture coordinates);
  * testing each cuboid only inside its projected bounding box (ROI), with
    the cheaper axis-aligned slab test whenever its yaw relative to the ego
    is a multiple of pi;
  * culling scenery by Z with a binary search (it is sorted along the road);
  * shading deferred to one vectorised pass over the hit pixels;
  * rendering several times at once (`render_many`), which amortises the
    per-cuboid NumPy overhead over the batch;
  * for a standing camera (the `small` preset's), drawing and shading the
    ground, scenery and sky once per scene and camera (`_StaticLayer`):
    each frame then tests only the vehicles and their shadows against that
    layer's depth and shades only the pixels they win, with the same
    elementwise operations, so the frames are the full render's bytes
    (tested; ~5x faster at 360x640 with a handful of vehicles).
The output is gray, instance ids and planar depth; see `Frame`.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Sequence
import weakref

import numpy as np

from data_pipeline.world import camera as camera_lib
from data_pipeline.world import parts as parts_lib
from data_pipeline.world import textures
from data_pipeline.world import town as town_lib
from data_pipeline.world import weather as weather_lib

Z_NEAR = 0.1          # near plane (planar depth), metres
VIEW_DIST = 300.0     # nothing farther than this (planar depth) is drawn
_MAX_BATCH_PX = 1 << 20  # frames per render_many batch: <= 8 and <= this

_IS_VEHICLE = np.isin(np.arange(textures.N_MATERIALS),
                      parts_lib.VEHICLE_BODIES)


@dataclasses.dataclass(frozen=True)
class Frame:
  """One rendered image.

  Attributes:
    t_s: time in seconds.
    gray: uint8 [H, W] display gray (what the DVS sees, before the log).
    instance: int32 [H, W] track id of the vehicle seen in each pixel
      (0 = background: ground, scenery, sky).
    depth: float32 [H, W] planar depth (camera z) in metres; inf for sky.
  """

  t_s: float
  gray: np.ndarray
  instance: np.ndarray
  depth: np.ndarray


@functools.lru_cache(maxsize=8)
def _camera_layer(camera: camera_lib.Camera) -> dict:
  """Per-camera constants: ground hits, texture footprints, sky, headlights."""
  dx, dy, dz = camera.rays_rig
  norm = camera.ray_norm
  h = camera.mount_height_m
  f = camera.focal_px
  gmask = dy < -1e-6
  gi = np.flatnonzero(gmask)
  tg = (h / -dy.ravel()[gi]).astype(np.float64)
  n = norm.ravel()[gi]
  gx = tg * dx.ravel()[gi]
  gz = tg * dz.ravel()[gi]
  fp_lat = tg * n / f
  fp_long = fp_lat * n / np.abs(dy.ravel()[gi])
  lat_k = np.clip(np.ceil(np.log2(np.maximum(fp_lat, 1e-9)
                                  / town_lib.LAT_RES)), 0,
                  town_lib.LAT_LEVELS - 1).astype(np.int64)
  n_lat = int(round(2 * town_lib.LAT_XMAX / town_lib.LAT_RES))
  n_tex_levels = int(math.log2(town_lib.TEX_SIZE)) + 1
  tex_k = np.clip(np.round(np.log2(np.sqrt(fp_lat * fp_long)
                                   / town_lib.TEX_TEXEL)), 0,
                  n_tex_levels - 1).astype(np.int64)
  tex_size = town_lib.TEX_SIZE >> tex_k
  level_off = np.concatenate(
      [[0], np.cumsum((town_lib.TEX_SIZE >> np.arange(n_tex_levels)) ** 2)])
  # Ego headlights: a beam fixed to the camera, falling off as 1/r^2.
  az = np.arctan2(dx, dz)
  el = np.arctan2(dy, np.hypot(dx, dz))
  # Low beam: wide and flat, cut off sharply just above the horizon.
  el_w = np.where(el > -0.04, 0.025, 0.12)
  beam = np.exp(-0.5 * (az / 0.3) ** 2 - 0.5 * ((el + 0.04) / el_w) ** 2)
  r = tg * n
  cos_in = np.abs(dy.ravel()[gi]) / n
  sky_w = np.sqrt(np.clip(el / (np.pi / 2), 0.0, 1.0))
  f32 = lambda a: np.ascontiguousarray(a, np.float32)
  return dict(
      gi=gi, gmask=gmask, tg=f32(tg), gx=f32(gx), gz=f32(gz),
      fp_long=f32(np.maximum(fp_long, 0.01)),
      lat_off=(lat_k * n_lat).astype(np.int32), n_lat=n_lat,
      tex_scale=f32(1.0 / (town_lib.TEX_TEXEL * 2.0 ** tex_k)),
      tex_mask=(tex_size - 1).astype(np.int32),
      tex_shift=np.log2(tex_size).astype(np.int32),
      tex_off=level_off[tex_k].astype(np.int32),
      beam=f32(beam), beam_ground=f32(beam.ravel()[gi] * cos_in
                                      / (r * r + 1.0)),
      sky_w=f32(sky_w), dxf=dx.ravel(), dyf=dy.ravel(), dzf=dz.ravel(),
      normf=norm.ravel())


def to_rig(center, yaw, cam_x, cam_z, psi, cam_h):
  """World cuboid centres / yaws -> the rig frame of each time.

  Args:
    center: float [B, P, 3] world centres (metres).
    yaw: float [B, P] world headings (radians).
    cam_x, cam_z, psi: float [B] camera ground position and ego heading.
    cam_h: camera height (metres).

  Returns:
    (c_rig float64 [B, P, 3], yaw_rig float64 [B, P]).
  """
  c, s = np.cos(psi)[:, None], np.sin(psi)[:, None]
  qx = center[..., 0] - cam_x[:, None]
  qz = center[..., 2] - cam_z[:, None]
  xr = qx * c - qz * s
  zr = qx * s + qz * c
  yr = center[..., 1] - cam_h
  return np.stack([xr, yr, zr], -1), yaw - psi[:, None]


def _rois(camera, c_rig, yaw_rig, half):
  """Integer pixel ROIs [P, 4] (u0, v0, u1, v1), the union over times."""
  b, p = yaw_rig.shape
  cr = parts_lib.corners(c_rig.reshape(-1, 3), np.broadcast_to(
      half, (b, p, 3)).reshape(-1, 3), yaw_rig.reshape(-1))
  boxes, valid = parts_lib.clipped_bbox(camera.rig_to_cam(cr), camera,
                                        Z_NEAR)
  boxes = boxes.reshape(b, p, 4)
  valid = valid.reshape(b, p)
  lo = np.where(valid[..., None], boxes[..., :2], np.inf).min(0)
  hi = np.where(valid[..., None], boxes[..., 2:], -np.inf).max(0)
  ok = valid.any(0)
  lo = np.where(ok[:, None], np.floor(lo), 0).astype(np.int64)
  hi = np.where(ok[:, None], np.ceil(hi), 0).astype(np.int64)
  return np.concatenate([lo, hi], 1), ok


def slab(camera, c_rig, yaw_rig, half, roi) -> np.ndarray:
  """Ray/cuboid entry depth for the pixels of a ROI, for B times.

  Args:
    camera: the `Camera`.
    c_rig: float [B, 3] cuboid centre in the rig frame of each time.
    yaw_rig: float [B] cuboid yaw relative to the ego.
    half: float [3] half extents.
    roi: (u0, v0, u1, v1) ints.

  Returns:
    float32 [B, v1 - v0, u1 - u0] planar depth of the first hit, inf where
    the ray misses or enters closer than Z_NEAR.
  """
  u0, v0, u1, v1 = (int(a) for a in roi)
  sl = (slice(v0, v1), slice(u0, u1))
  o = (-np.asarray(c_rig, np.float64)).astype(np.float32)[:, :, None, None]
  yaw = np.asarray(yaw_rig, np.float64)
  sn = np.sin(yaw)
  hx, hy, hz = (np.float32(v) for v in half)
  if np.all(np.abs(sn) < 1e-7):
    # Yaw 0 or pi: a cuboid is symmetric, so test it unrotated.
    ix, iy, iz = (a[sl] for a in camera.inv_rays_rig)
    ox, oy, oz = o[:, 0], o[:, 1], o[:, 2]
  else:
    dx, dy, dz = (a[sl] for a in camera.rays_rig)
    c = np.cos(yaw).astype(np.float32)[:, None, None]
    s = sn.astype(np.float32)[:, None, None]
    lx = dx * c - dz * s
    lz = dx * s + dz * c
    ox = o[:, 0] * c - o[:, 2] * s
    oz = o[:, 0] * s + o[:, 2] * c
    oy = o[:, 1]
    eps = np.float32(1e-9)
    ix = 1.0 / np.where(np.abs(lx) < eps, eps, lx)
    iy = np.broadcast_to(camera.inv_rays_rig[1][sl], lx.shape)
    iz = 1.0 / np.where(np.abs(lz) < eps, eps, lz)
  t_in = None
  t_out = None
  for inv, org, hh in ((ix, ox, hx), (iy, oy, hy), (iz, oz, hz)):
    a = (-hh - org) * inv
    b = (hh - org) * inv
    lo = np.minimum(a, b)
    hi = np.maximum(a, b, out=a)
    if t_in is None:
      t_in, t_out = lo, hi
    else:
      np.maximum(t_in, lo, out=t_in)
      np.minimum(t_out, hi, out=t_out)
  miss = (t_out < t_in) | (t_in <= Z_NEAR)
  t_in[miss] = np.inf
  return t_in


def _gather_parts(scene, camera, times):
  """Culled cuboids in rig frames and their per-part constants."""
  town = scene.town
  x_e, z_e, psi = scene.ego_pose(times)
  b = len(times)
  st = town.static
  cz = st.center[:, 2]
  reach = town.static_reach
  i0, i1 = np.searchsorted(
      cz, [z_e.min() - 60.0 - reach, z_e.max() + VIEW_DIST + reach])
  stat = st.take(slice(i0, i1))
  v_center, v_yaw, vps = scene.traffic.parts_at(times)
  wx = scene.weather
  s_center, s_yaw, sps = scene.traffic.shadows_at(times, wx.sun_dir, wx.sun,
                                                  wx.ambient)
  center = np.concatenate(
      [np.broadcast_to(stat.center, (b,) + stat.center.shape), v_center,
       s_center], 1)
  yaw = np.concatenate([np.broadcast_to(stat.yaw, (b, len(stat))), v_yaw,
                        s_yaw], 1)
  ps = parts_lib.concat([stat, vps, sps])
  c_rig, yaw_rig = to_rig(center, yaw, x_e, z_e, psi, camera.mount_height_m)
  # Frustum / distance cull with a bounding sphere (conservative).
  rad = np.linalg.norm(ps.half, axis=1)
  tan_h = math.tan(math.radians(camera.fov_deg) / 2)
  zr, xr = c_rig[..., 2], c_rig[..., 0]
  vis = ((zr + rad > Z_NEAR) & (zr - rad < VIEW_DIST)
         & (np.abs(xr) - rad < (zr + rad) * tan_h * 1.01 + rad)).any(0)
  idx = np.flatnonzero(vis)
  # Scenery comes first in `ps`, so the visible scenery is idx[:n_static].
  n_static = int(np.searchsorted(idx, len(stat)))
  return (c_rig[:, idx], yaw_rig[:, idx], ps.take(idx), n_static,
          (x_e, z_e, psi))


def _shade_ground(town, wx, lay, x_e, z_e, cps, sps):
  """Radiance float32 [B, G] of the ground pixels lay["gi"] at B times."""
  # World ground coordinates in float32: 2.6 km at float32 is ~0.2 mm.
  c32 = cps.astype(np.float32)[:, None]
  s32 = sps.astype(np.float32)[:, None]
  gxw = x_e.astype(np.float32)[:, None] + lay["gx"] * c32 + lay["gz"] * s32
  gzw = z_e.astype(np.float32)[:, None] - lay["gx"] * s32 + lay["gz"] * c32
  li = np.clip(((gxw + town_lib.LAT_XMAX) * (1 / town_lib.LAT_RES))
               .astype(np.int32), 0, lay["n_lat"] - 1) + lay["lat_off"]
  base = town.lat_base[li]
  marks = town.lat_solid[li]
  # Dashes: box-filtered square wave along Z (exact coverage of the pixel
  # footprint), so distant dashes fade instead of flickering.
  per, on = town.dash_period, town.dash_on
  w = lay["fp_long"]
  def cum(z):
    k = np.floor(z * (1 / per))
    return k * on + np.minimum(z - k * per, on)
  cov = (cum(gzw + w / 2) - cum(gzw - w / 2)) / w
  marks = marks + town.lat_dash[li] * cov
  ix = np.floor(gxw * lay["tex_scale"]).astype(np.int32) & lay["tex_mask"]
  iz = np.floor(gzw * lay["tex_scale"]).astype(np.int32) & lay["tex_mask"]
  tex = town.tex[lay["tex_off"] + (iz << lay["tex_shift"]) + ix]
  # Log-normal grain (tex has unit std): a log-contrast amplitude, as the
  # object textures (textures.py). Asphalt and verges still fire at the
  # paper's thresholds through the display gamma when they move, but less
  # than vehicles do: at 0.9 / 1.2 (world 3) the ground made as many events
  # per pixel as the vehicles, so boxes held no more events than their
  # surroundings (ratio 0.95); at 0.4 / 0.6 a box holds ~2x its share.
  amp = np.where(np.abs(gxw) < town.road_half, np.float32(0.4),
                 np.float32(0.6))
  # exp(-amp^2 / 2): the log-normal's mean is 1 (unit-std tex), so the grain
  # leaves the mean albedo unchanged.
  alb = base * np.exp(amp * tex - 0.5 * amp * amp) + marks
  irr = np.float32(wx.ambient + wx.sun * max(0.0, wx.sun_dir[1])) + (
      np.float32(wx.headlights) * lay["beam_ground"])
  if wx.street_lamps > 0:
    irr = irr + np.float32(wx.street_lamps) * _lamp_pools(
        town, gxw, np.float32(0.0), gzw)
  return alb * irr


def _raster(camera, c_rig, yaw_rig, half, parts, zbuf, pid) -> None:
  """Depth-tests the cuboids `parts` into zbuf / pid, in place, in order.

  Args:
    camera: the `Camera`.
    c_rig, yaw_rig: float [B, P, 3] / [B, P] the cuboids in rig frames.
    half: float [P, 3] half extents.
    parts: int [K] the cuboids to draw (indices into P), ascending.
    zbuf: float32 [B, H, W] planar depth so far.
    pid: int32 [B, H, W] index of the part seen so far (-1: ground / sky).
  """
  if not len(parts):
    return
  rois, ok = _rois(camera, c_rig[:, parts], yaw_rig[:, parts], half[parts])
  keep = ok & (rois[:, 2] > rois[:, 0]) & (rois[:, 3] > rois[:, 1])
  for j in np.flatnonzero(keep):
    k = parts[j]
    u0, v0, u1, v1 = rois[j]
    t_in = slab(camera, c_rig[:, k], yaw_rig[:, k], half[k],
                (u0, v0, u1, v1))
    zs = zbuf[:, v0:v1, u0:u1]
    # Strict: on a tie the part drawn first keeps the pixel.
    hit = t_in < zs
    np.copyto(zs, t_in, where=hit)
    np.copyto(pid[:, v0:v1, u0:u1], np.int32(k), where=hit)


def _background(scene, lay, x_e, z_e, cps, sps, hw) -> np.ndarray:
  """Sky and ground radiance float32 [B, H*W], before any cuboid."""
  wx = scene.weather
  sky = (wx.sky_horizon + (wx.sky_zenith - wx.sky_horizon) * lay["sky_w"])
  fog_mix = min(1.0, wx.fog_beta / 0.03)
  sky = (sky * (1 - fog_mix) + wx.fog_radiance * fog_mix).astype(np.float32)
  rad = np.empty((x_e.shape[0], hw), np.float32)
  rad[:] = sky.ravel()
  # Every ground pixel; cuboids overwrite theirs.
  rad[:, lay["gi"]] = _shade_ground(scene.town, wx, lay, x_e, z_e, cps, sps)
  return rad


def _shade_hits(rad, hits, pidf, zflat, hw, scene, lay, c_rig, yaw_rig, ps,
                x_e, z_e, cps, sps, camera) -> None:
  """Shades the cuboid pixels `hits` of the [B, H*W] radiance, in place.

  Args:
    rad: float32 [B, H*W] sky / ground radiance (modified at `hits`).
    hits: int [N] flat indices into [B, H*W] whose nearest hit is a cuboid.
    pidf, zflat: int32 / float32 [B*H*W] part index and depth per pixel.
    (the rest): as `_shade_objects`.
  """
  flat = rad.reshape(-1)
  # Shadow cuboids only darken the ground radiance already in place.
  is_shadow = ps.material[pidf[hits]] == parts_lib.SHADOW
  if is_shadow.any():
    sh = hits[is_shadow]
    flat[sh] *= ps.albedo[pidf[sh]]
    hits = hits[~is_shadow]
  if hits.size:
    flat[hits] = _shade_objects(
        scene, lay, hits, pidf[hits], zflat[hits], hw, c_rig, yaw_rig, ps,
        x_e, z_e, cps, sps, camera)


def _fog(rad, depth, normf, weather):
  """Fog / haze along the ray: radiance [...] at planar depth [...] (inf =
  sky, left as is); normf = ray length per unit depth. Elementwise."""
  dist = depth * normf
  fin = np.isfinite(dist)
  att = np.exp(np.float32(-weather.fog_beta)
               * np.where(fin, dist, np.float32(0)))
  fog = np.float32(weather.fog_radiance)
  return np.where(fin, (rad - fog) * att + fog, rad)


@dataclasses.dataclass(frozen=True)
class _StaticLayer:
  """What a standing camera sees of the scenery: the same at every time.

  Attributes:
    n_static: visible scenery cuboids (the first part indices of a batch).
    zbuf, pid: float32 / int32 [H*W] depth and part index of ground,
      scenery and sky.
    background: float32 [H*W] sky / ground radiance (shadows darken it).
    radiance: [H*W] the final radiance (after the fog).
    gray: uint8 [H*W] its display gray, None when the weather adds read
      noise (drawn per frame).
  """

  n_static: int
  zbuf: np.ndarray
  pid: np.ndarray
  background: np.ndarray
  radiance: np.ndarray
  gray: np.ndarray | None


# Standing cameras: scene -> {(camera, ego pose): _StaticLayer}. Weak keys,
# so a layer lives as long as its scene (~8 MB at 360x640).
_STATIC_LAYERS = weakref.WeakKeyDictionary()


def _static_layer(scene, camera, lay, pose, c_rig, yaw_rig, ps, n_static,
                  x_e, z_e, cps, sps) -> _StaticLayer:
  """The scenery layer of a standing camera, rendered once per pose.

  It is rendered exactly as `_render_batch` renders a frame without
  vehicles (the same elementwise operations, scenery drawn first in the
  same order), so a frame composed on it equals the full render bit for
  bit (tests/data_pipeline/test_world_render.py).
  """
  per_scene = _STATIC_LAYERS.setdefault(scene, {})
  key = (camera, pose)
  if key in per_scene:
    layer = per_scene[key]
    if layer.n_static != n_static:  # the cull is pose-only; never expected
      raise AssertionError("static layer out of date")
    return layer
  wx = scene.weather
  hgt, wid = camera.height, camera.width
  hw = hgt * wid
  zbuf = np.full((1, hgt, wid), np.inf, np.float32)
  zbuf.reshape(1, hw)[:, lay["gi"]] = lay["tg"]
  pid = np.full((1, hgt, wid), -1, np.int32)
  _raster(camera, c_rig[:1], yaw_rig[:1], ps.half, np.arange(n_static),
          zbuf, pid)
  one = (x_e[:1], z_e[:1], cps[:1], sps[:1])
  background = _background(scene, lay, *one, hw)
  rad = background.copy()
  pidf, zflat = pid.reshape(-1), zbuf.reshape(-1)
  _shade_hits(rad, np.flatnonzero(pidf >= 0), pidf, zflat, hw, scene, lay,
              c_rig[:1], yaw_rig[:1], ps, *one, camera)
  radiance = _fog(rad, zbuf.reshape(1, hw), lay["normf"], wx)[0]
  gray = None if wx.read_noise_dn > 0 else weather_lib.display(radiance, wx)
  layer = _StaticLayer(n_static=n_static, zbuf=zflat, pid=pidf,
                       background=background[0], radiance=radiance,
                       gray=gray)
  per_scene[key] = layer
  return layer


def _standing_pose(scene, x_e, z_e, psi):
  """(x, z, psi) as floats if the ego stands for the whole sequence (speed
  0, no lane change) and so has one pose at every time, else None."""
  ego = scene.ego
  if not (np.all(ego.speed == 0) and np.all(ego.x_from == ego.x_to)):
    return None
  if (np.all(x_e == x_e[0]) and np.all(z_e == z_e[0])
      and np.all(psi == psi[0])):
    return float(x_e[0]), float(z_e[0]), float(psi[0])
  return None


def _render_batch(scene, camera, times, reuse_static=True) -> list[Frame]:
  """Renders B times; `reuse_static`: a standing camera's scenery is drawn
  once per scene and only the vehicle pixels per frame (same bytes)."""
  times = np.asarray(times, np.float64)
  b = times.shape[0]
  hgt, wid = camera.height, camera.width
  hw = hgt * wid
  lay = _camera_layer(camera)
  wx = scene.weather
  c_rig, yaw_rig, ps, n_static, (x_e, z_e, psi) = _gather_parts(
      scene, camera, times)
  cps, sps = np.cos(psi), np.sin(psi)
  pose = _standing_pose(scene, x_e, z_e, psi) if reuse_static else None
  n_parts = ps.half.shape[0]
  if pose is not None:
    layer = _static_layer(scene, camera, lay, pose, c_rig, yaw_rig, ps,
                          n_static, x_e, z_e, cps, sps)
    zbuf = np.tile(layer.zbuf, (b, 1)).reshape(b, hgt, wid)
    pid = np.tile(layer.pid, (b, 1)).reshape(b, hgt, wid)
    first = n_static
  else:
    zbuf = np.full((b, hgt, wid), np.inf, np.float32)
    zbuf.reshape(b, hw)[:, lay["gi"]] = lay["tg"]
    pid = np.full((b, hgt, wid), -1, np.int32)
    first = 0
  _raster(camera, c_rig, yaw_rig, ps.half, np.arange(first, n_parts), zbuf,
          pid)
  pidf, zflat = pid.reshape(-1), zbuf.reshape(-1)
  shade_args = (scene, lay, c_rig, yaw_rig, ps, x_e, z_e, cps, sps, camera)
  gray = None
  if pose is None:
    rad = _background(scene, lay, x_e, z_e, cps, sps, hw)
    _shade_hits(rad, np.flatnonzero(pidf >= 0), pidf, zflat, hw,
                *shade_args)
    rad = _fog(rad, zbuf.reshape(b, hw), lay["normf"], wx)
  else:
    # Only the pixels a vehicle (or its shadow) won differ from the layer.
    new = np.flatnonzero(pidf >= first)
    pix = new % hw
    pre = np.tile(layer.background, (b, 1))
    _shade_hits(pre, new, pidf, zflat, hw, *shade_args)
    rad = np.tile(layer.radiance, (b, 1))
    rad.reshape(-1)[new] = _fog(pre.reshape(-1)[new], zflat[new],
                                lay["normf"][pix], wx)
    if layer.gray is not None:
      gray = np.tile(layer.gray, (b, 1))
      gray.reshape(-1)[new] = weather_lib.display(rad.reshape(-1)[new], wx)
  track = np.concatenate([[0], ps.track]).astype(np.int32)
  frames = []
  for i in range(b):
    if gray is not None:
      g = gray[i]
    else:
      noise = None
      if wx.read_noise_dn > 0:
        rng = np.random.default_rng([0x9015E, scene.town_id, scene.route_id,
                                     scene.weather_id,
                                     int(round(times[i] * 1e6)), wid, hgt])
        noise = (rng.standard_normal(hw, np.float32)
                 * np.float32(wx.read_noise_dn))
      g = weather_lib.display(rad[i], wx, noise)
    frames.append(Frame(t_s=float(times[i]), gray=g.reshape(hgt, wid),
                        instance=track[pid[i] + 1],
                        depth=zbuf[i]))
  return frames


def _lamp_pools(town, xw, yw, zw):
  """Irradiance shape (peak 1) of the nearest street lamp on each side."""
  f32 = np.float32
  sp = f32(town.lamp_spacing)
  dz = zw - f32(town.lamp_z0)
  dz = dz - sp * np.round(dz * (1 / sp))
  # A pool of light around the foot of each lamp (horizontal distance); the
  # light reaches up to the lamp head and fades above it.
  inv_s2 = f32(-1 / (2 * 4.5 ** 2))
  out = f32(0.0)
  for lx in town.lamp_x:
    out = out + np.exp(((xw - f32(lx)) ** 2 + dz * dz) * inv_s2)
  if np.ndim(yw):
    # Street lamps shine down: vertical surfaces get a fraction only.
    out = out * np.clip(f32(0.4) - f32(0.4 / town.lamp_y) * yw, f32(0),
                        f32(1))
  return out


def _shade_objects(scene, lay, obj, k, t, hw, c_rig, yaw_rig, ps, x_e, z_e,
                   cps, sps, camera):
  """Radiance of the object pixels (flat indices `obj` into [B, H, W])."""
  wx = scene.weather
  f32 = np.float32
  n_parts = ps.half.shape[0]
  bi = obj // hw
  pix = obj % hw
  bk = bi * n_parts + k
  # Per-(time, part) and per-part constants, gathered once per pixel.
  cr = c_rig.reshape(-1, 3).astype(np.float32)
  yr = yaw_rig.reshape(-1)
  cy_t, sy_t = np.cos(yr).astype(f32)[bk], np.sin(yr).astype(f32)[bk]
  dx, dy, dz = lay["dxf"][pix], lay["dyf"][pix], lay["dzf"][pix]
  rx = t * dx - cr[bk, 0]
  ry = t * dy - cr[bk, 1]
  rz = t * dz - cr[bk, 2]
  lx = rx * cy_t - rz * sy_t
  lz = rx * sy_t + rz * cy_t
  half = ps.half.astype(f32)
  hx, hy, hz = half[k, 0], half[k, 1], half[k, 2]
  qx, qy, qz = np.abs(lx) / hx, np.abs(ry) / hy, np.abs(lz) / hz
  fx = (qx >= qy) & (qx >= qz)
  fz = ~fx & (qz >= qy)
  fy = ~fx & ~fz
  side = ~fy
  # Face id 0..5 = -x, +x, -y, +y, -z, +z; irradiance per (time, part,
  # face) from a small table (ambient sky view + Lambertian sun).
  face = np.where(fx, (lx > 0).astype(np.int8),
                  np.where(fy, 2 + (ry > 0), 4 + (lz > 0))).astype(np.int64)
  sw = wx.sun_dir
  ls_x = sw[0] * cps - sw[2] * sps                      # sun in rig, [B]
  ls_z = sw[0] * sps + sw[2] * cps
  cyp, syp = np.cos(yaw_rig), np.sin(yaw_rig)           # [B, P]
  # Rig normals of the 6 faces of every part: [B, P, 6, 3].
  nl = np.array([[-1, 0, 0], [1, 0, 0], [0, -1, 0], [0, 1, 0], [0, 0, -1],
                 [0, 0, 1]], np.float64)
  nx = nl[:, 0] * cyp[..., None] + nl[:, 2] * syp[..., None]
  nz = -nl[:, 0] * syp[..., None] + nl[:, 2] * cyp[..., None]
  ny = np.broadcast_to(nl[:, 1], nx.shape)
  ndl = np.maximum(nx * ls_x[:, None, None] + ny * sw[1]
                   + nz * ls_z[:, None, None], 0.0)
  irr_tab = (wx.ambient * (0.75 + 0.25 * ny) + wx.sun * ndl).astype(f32)
  fidx = bk * 6 + face
  irr = irr_tab.reshape(-1)[fidx]
  # Texture coordinates on the face: s along it, y above the part bottom;
  # one gather from the material atlas (top faces use its top row).
  s_c = np.where(fx, lz + hz, lx + hx)
  y_c = np.where(fy, lz + hz, ry + hy)
  mat_p = ps.material
  inv_t = f32(1.0 / textures.TEXEL)
  row = np.minimum((y_c * inv_t).astype(np.int32), textures.TOP_ROW - 1)
  np.maximum(row, 0, out=row)
  row[fy] = textures.TOP_ROW
  s_off = (ps.seed & (textures.NS - 1)).astype(np.int32)
  col = ((s_c * inv_t).astype(np.int32) + s_off[k]) & (textures.NS - 1)
  tex_i = ((mat_p[k] * textures.NY + row) << 8) + col
  atlas_alb, atlas_lit = textures.atlas()
  alb = ps.albedo[k] * atlas_alb[tex_i]
  emit = (textures.EMISSION * f32(wx.lights_on))[mat_p][k]
  if wx.window_lit_prob > 0:
    lit = atlas_lit[tex_i] < f32(wx.window_lit_prob)
    emit = emit + np.where(lit, f32(0.25), f32(0.0))
  veh = np.flatnonzero(_IS_VEHICLE[mat_p][k])
  if veh.size:
    emit = np.broadcast_to(emit, alb.shape).copy()
    _vehicle_details(veh, mat_p[k[veh]], lx[veh], lz[veh], y_c[veh], hx[veh],
                     hz[veh], fx[veh], fz[veh], f32(wx.lights_on), alb, emit)
  if wx.headlights > 0 or wx.street_lamps > 0:
    normals = tuple(a.reshape(-1)[fidx].astype(f32) for a in (nx, ny, nz))
    irr = _artificial_light(irr, scene, lay, pix, bi, t, (dx, dy, dz),
                            normals, x_e, z_e, cps, sps, camera)
  return (np.maximum(alb, 0.0) * irr + emit).astype(np.float32)


def _vehicle_details(veh, mv, lxv, lzv, yv, hxv, hzv, fxv, fzv, lights_on,
                     alb, emit):
  """Wheels on the sides, head- and tail-lights front and back, in place.

  Args:
    veh: int [V'] positions of the vehicle pixels within the object pixels.
    mv: int32 [V'] their part's material.
    lxv, lzv, yv: float32 [V'] hit point in the part frame (right, forward)
      and height above the part's bottom, metres.
    hxv, hzv: float32 [V'] the part's half width / half length, metres.
    fxv, fzv: bool [V'] hit on a side (x) / front-back (z) face.
    lights_on: float32 scalar, the weather's lamp switch.
    alb, emit: float32 [P] albedo and emission of all object pixels, updated
      at `veh`.
  """
  f32 = np.float32
  r = np.where(mv == parts_lib.CAR_BODY, f32(0.33), f32(0.5))
  inset = np.select([mv == parts_lib.CAR_BODY, mv == parts_lib.BUS_BODY,
                     mv == parts_lib.CARGO], [0.8, 2.2, 1.3], 0.0)
  zc = np.where(mv == parts_lib.TRUCK_CAB, 0.0,
                np.where(mv == parts_lib.CARGO, -1.0, np.sign(lzv))
                * (hzv - inset))
  wheel = fxv & (((lzv - zc) ** 2 + (yv - r) ** 2) < r * r)
  lamp = (fzv & (np.abs(lxv) > hxv - 0.5) & (np.abs(lxv) < hxv - 0.1)
          & (yv > 0.5) & (yv < 0.8))
  head = lamp & (lzv > 0) & (mv != parts_lib.CARGO)
  tail = lamp & (lzv < 0) & (mv != parts_lib.TRUCK_CAB)
  av = np.where(wheel, f32(0.04), alb[veh])
  alb[veh] = np.where(head, f32(0.8), np.where(tail, f32(0.3), av))
  emit[veh] += lights_on * (3.0 * head + 1.0 * tail)


def _artificial_light(irr, scene, lay, pix, bi, t, rays, normals, x_e, z_e,
                      cps, sps, camera):
  """`irr` plus the ego's headlights, then plus the street lamps.

  Args:
    irr: float32 [P] irradiance of the object pixels from sun and sky.
    scene, lay, camera: the scene, camera layer and camera.
    pix, bi: int [P] pixel index within the frame and frame index of each
      object pixel.
    t: float32 [P] ray parameter of the hit (distance / ray norm).
    rays: (dx, dy, dz) float32 [P] rig-frame ray directions.
    normals: (nx, ny, nz) float32 [P] rig-frame face normals.
    x_e, z_e, cps, sps: [B] ego position and cos / sin of its heading.

  Returns:
    float32 [P] the irradiance with both added (in that order).
  """
  wx = scene.weather
  f32 = np.float32
  dx, dy, dz = rays
  nxp, nyp, nzp = normals
  norm = lay["normf"][pix]
  dist = t * norm
  facing = np.maximum(-(nxp * dx + nyp * dy + nzp * dz) / norm, 0.0)
  irr = irr + f32(wx.headlights) * lay["beam"].ravel()[pix] * facing / (
      dist * dist + 1.0)
  if wx.street_lamps > 0:
    cp, sp = cps[bi].astype(f32), sps[bi].astype(f32)
    xw = x_e[bi].astype(f32) + (t * dx) * cp + (t * dz) * sp
    zw = z_e[bi].astype(f32) - (t * dx) * sp + (t * dz) * cp
    yw = t * dy + f32(camera.mount_height_m)
    irr = irr + f32(wx.street_lamps) * _lamp_pools(scene.town, xw, yw, zw)
  return irr


def _check_times(scene, times):
  t = np.asarray(times, np.float64).reshape(-1)
  if not np.all(np.isfinite(t)) or np.any(t < 0) or np.any(
      t > scene.duration_s + 1e-9):
    raise ValueError(
        f"render times must lie in [0, {scene.duration_s}] s, got {times!r}")
  return t


def render(scene, camera: camera_lib.Camera, t_s: float) -> Frame:
  """Renders the scene at time t_s through `camera`.

  Args:
    scene: a `Scene`.
    camera: a `Camera` (any resolution and FoV).
    t_s: time in seconds, in [0, scene.duration_s].

  Returns:
    A `Frame` (gray uint8 [H, W], instance int32 [H, W], depth float32
    [H, W] metres).
  """
  t = _check_times(scene, [t_s])
  return _render_batch(scene, camera, t)[0]


def render_many(scene, camera: camera_lib.Camera,
                times_s: Sequence[float], *,
                reuse_static: bool = True) -> list[Frame]:
  """Renders several times; identical to `render` per time, but faster.

  Times are processed in batches (the per-cuboid work is shared), so this
  is the call to use for the high-rate frames that feed the DVS simulator.

  Args:
    scene: a `Scene`.
    camera: a `Camera`.
    times_s: float [T] seconds, each in [0, scene.duration_s].
    reuse_static: when the ego stands, draw the scenery once per scene and
      camera and only the vehicles per frame (the same bytes; False renders
      every frame in full, for benchmarks and tests).

  Returns:
    A list of T `Frame`s in the order of `times_s`.
  """
  t = _check_times(scene, times_s)
  per = max(1, min(8, _MAX_BATCH_PX // (camera.width * camera.height)))
  # Even batches (10 frames -> 5 + 5, not 8 + 2).
  n_batches = -(-t.shape[0] // per)
  per = max(1, -(-t.shape[0] // max(n_batches, 1)))
  out = []
  for i in range(0, t.shape[0], per):
    out.extend(_render_batch(scene, camera, t[i:i + per], reuse_static))
  return out
