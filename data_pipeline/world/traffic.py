"""Vehicles and their analytic motion: lanes, speeds, lane changes, the ego.

Every vehicle (and the ego) follows a closed-form trajectory, so any time t
renders exactly and nothing is integrated:

  Z(t)   = z0 + direction * speed * t
  X(t)   = x_from + (x_to - x_from) * S((t - t_change) / change_s)
  yaw(t) = atan2(dX/dt, direction * speed)

with S the smoothstep 3u^2 - 2u^3 clamped to [0, 1] (a lane change). Vehicles
in a lane never catch up with the one ahead within the sequence (speeds are
capped front to back), a lane change is only kept if it stays clear of every
other vehicle, and vehicles that would touch the ego's path are removed.
Parked cars (speed 0) line the kerbs of towns with a parking strip.

Kinds (fine class ids): 0 car, 1 bus, 2 truck; each is two cuboids in its own
frame (origin on the ground under the centre of its footprint).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from data_pipeline.world import parts as parts_lib

CAR, BUS, TRUCK = 0, 1, 2
KIND_NAMES = ("car", "bus", "truck")
KIND_PROBS = (0.75, 0.1, 0.15)


@dataclasses.dataclass(frozen=True, eq=False)
class Trajectories:
  """Closed-form trajectories of V vehicles (see the module docstring).

  Attributes (all float64 [V] unless noted):
    direction: +1 along +Z, -1 oncoming.
    z0: Z at t = 0 (metres); speed: m/s (> 0 for moving vehicles, 0 for
      parked ones).
    x_from, x_to: lateral position before / after the lane change (metres).
    t_change: start of the lane change (s); change_s: its duration (s, > 0).
    length, width: footprint, metres (for clearance checks).
  """

  direction: np.ndarray
  z0: np.ndarray
  speed: np.ndarray
  x_from: np.ndarray
  x_to: np.ndarray
  t_change: np.ndarray
  change_s: np.ndarray
  length: np.ndarray
  width: np.ndarray

  def __len__(self) -> int:
    return int(self.z0.shape[0])

  def take(self, idx) -> "Trajectories":
    return Trajectories(*(getattr(self, f.name)[idx]
                          for f in dataclasses.fields(self)))

  def pose(self, t_s) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Poses at times `t_s`.

    Args:
      t_s: float [B] (or scalar) times in seconds.

    Returns:
      (X, Z, yaw), each float64 [B, V]: ground position (metres) and heading
      (radians from +Z towards +X).
    """
    t = np.atleast_1d(np.asarray(t_s, np.float64))[:, None]
    z = self.z0 + self.direction * self.speed * t
    u = np.clip((t - self.t_change) / self.change_s, 0.0, 1.0)
    dx = self.x_to - self.x_from
    x = self.x_from + dx * u * u * (3.0 - 2.0 * u)
    vx = dx * 6.0 * u * (1.0 - u) / self.change_s
    yaw = np.arctan2(vx, self.direction * self.speed)
    return x, z, yaw


def _concat_traj(ts) -> Trajectories:
  return Trajectories(*(np.concatenate([getattr(t, f.name) for t in ts])
                        for f in dataclasses.fields(Trajectories)))


def _clash(a: Trajectories, b: Trajectories, times: np.ndarray,
           margin_z: float = 3.0) -> np.ndarray:
  """bool [len(a), len(b)]: do footprints (plus margins) ever overlap?"""
  xa, za, _ = a.pose(times)
  xb, zb, _ = b.pose(times)
  near_x = (np.abs(xa[:, :, None] - xb[:, None, :])
            < (a.width[:, None] + b.width[None, :]) / 2 + 0.4)
  near_z = (np.abs(za[:, :, None] - zb[:, None, :])
            < (a.length[:, None] + b.length[None, :]) / 2 + margin_z)
  return np.any(near_x & near_z, axis=0)


@dataclasses.dataclass(frozen=True, eq=False)
class Traffic:
  """The vehicles of a scene (V of them) and their cuboid parts.

  Attributes:
    traj: their `Trajectories`.
    kind: int32 [V] fine class id (0 car, 1 bus, 2 truck).
    track: int32 [V] track ids 1..V (stable over the sequence).
    local_center: float64 [V, 2, 3] part centres in the vehicle frame.
    half: float64 [V, 2, 3] part half extents.
    material: int32 [V, 2]; albedo: float32 [V, 2]; seed: int32 [V, 2].
  """

  traj: Trajectories
  kind: np.ndarray
  track: np.ndarray
  local_center: np.ndarray
  half: np.ndarray
  material: np.ndarray
  albedo: np.ndarray
  seed: np.ndarray

  def __len__(self) -> int:
    return int(self.kind.shape[0])

  def parts_at(self, t_s, idx=None):
    """World-frame cuboids of the vehicles at times `t_s`.

    Args:
      t_s: float [B] times in seconds.
      idx: optional int [V'] subset of vehicles.

    Returns:
      (center float64 [B, 2V', 3], yaw float64 [B, 2V'], a PartSet whose
      center / yaw are those at the first time; its other fields are the
      per-part constants).
    """
    sel = slice(None) if idx is None else idx
    traj = self.traj if idx is None else self.traj.take(idx)
    x, z, yaw = traj.pose(t_s)                         # [B, V']
    lc = self.local_center[sel]                        # [V', 2, 3]
    c, s = np.cos(yaw)[..., None], np.sin(yaw)[..., None]
    cx = x[..., None] + c * lc[None, ..., 0] + s * lc[None, ..., 2]
    cz = z[..., None] - s * lc[None, ..., 0] + c * lc[None, ..., 2]
    cy = np.broadcast_to(lc[None, ..., 1], cx.shape)
    b = cx.shape[0]
    center = np.stack([cx, cy, cz], -1).reshape(b, -1, 3)
    yaw2 = np.repeat(yaw, 2, axis=1)
    n = center.shape[1]
    ps = parts_lib.PartSet(
        center=center[0], half=self.half[sel].reshape(n, 3), yaw=yaw2[0],
        material=self.material[sel].reshape(n),
        albedo=self.albedo[sel].reshape(n),
        track=np.repeat(self.track[sel], 2), seed=self.seed[sel].reshape(n))
    return center, yaw2, ps


  def shadows_at(self, t_s, sun_dir, sun: float, ambient: float):
    """Flat cuboids on the ground that darken it under / beside vehicles.

    With sun, the box covers the footprint and its shadow cast along the
    sun direction (a box approximation of the swept footprint, the sun
    elevation clamped at ~15 degrees so shadows stay short); without sun,
    a soft contact shadow slightly larger than the footprint.

    Args:
      t_s: float [B] seconds.
      sun_dir: float [3] unit vector towards the sun (world).
      sun, ambient: the weather's sun and ambient irradiance.

    Returns:
      (center float64 [B, V, 3], yaw float64 [B, V], PartSet of V SHADOW
      cuboids whose albedo is the factor applied to the ground radiance).
    """
    x, z, yaw = self.traj.pose(t_s)
    v = len(self)
    height = (self.local_center[..., 1] + self.half[..., 1]).max(1)
    ly = max(float(sun_dir[1]), 0.26)
    if sun > 0 and sun_dir[1] > 0:
      off_x = -0.8 * height * sun_dir[0] / ly                # [V], world
      off_z = -0.8 * height * sun_dir[2] / ly
      factor = ambient / (ambient + sun * float(sun_dir[1]))
      margin = 0.1
    else:
      off_x = off_z = np.zeros(v)
      factor, margin = 0.6, 0.3
    c, s = np.cos(yaw), np.sin(yaw)                          # [B, V]
    # Offset in the vehicle frame (right, forward).
    o_r = off_x * c - off_z * s
    o_f = off_x * s + off_z * c
    hx = self.traj.width / 2 + margin + np.abs(o_r) / 2
    hz = self.traj.length / 2 + margin + np.abs(o_f) / 2
    cx = x + off_x / 2
    cz = z + off_z / 2
    center = np.stack([cx, np.full_like(cx, 0.01), cz], -1)
    half = np.stack([hx[0], np.full(v, 0.01), hz[0]], -1)
    ps = parts_lib.PartSet(
        center=center[0], half=half, yaw=yaw[0],
        material=np.full(v, parts_lib.SHADOW, np.int32),
        albedo=np.full(v, factor, np.float32), track=np.zeros(v, np.int32),
        seed=np.zeros(v, np.int32))
    return center, yaw, ps


def _vehicle_body(kind: int, rng: np.random.Generator):
  """Two cuboids (local centre, half extents, material, albedo) of a kind."""
  if kind == CAR:
    length, width = rng.uniform(3.9, 4.9), rng.uniform(1.7, 1.9)
    hb, hc = rng.uniform(0.8, 1.0), rng.uniform(0.45, 0.6)
    lc = length * rng.uniform(0.5, 0.6)
    paint = rng.uniform(0.06, 0.8)
    parts = [((0, hb / 2, 0), (width / 2, hb / 2, length / 2),
              parts_lib.CAR_BODY, paint),
             ((0, hb + hc / 2, -0.08 * length),
              (width / 2 - 0.1, hc / 2, lc / 2), parts_lib.GLASS, paint)]
  elif kind == BUS:
    length, width, h = rng.uniform(10, 12.5), 2.5, rng.uniform(2.9, 3.2)
    parts = [((0, h / 2, 0), (width / 2, h / 2, length / 2),
              parts_lib.BUS_BODY, rng.uniform(0.3, 0.75)),
             ((0, h + 0.15, -0.1 * length), (0.8, 0.15, 1.5),
              parts_lib.CARGO, rng.uniform(0.3, 0.6))]
  else:
    cab, cargo = 2.2, rng.uniform(5.5, 8.0)
    length, width = cab + 0.2 + cargo, 2.5
    hcab, hcargo = rng.uniform(2.7, 3.0), rng.uniform(3.3, 3.8)
    parts = [((0, hcab / 2, length / 2 - cab / 2), (1.2, hcab / 2, cab / 2),
              parts_lib.TRUCK_CAB, rng.uniform(0.2, 0.7)),
             ((0, hcargo / 2, -length / 2 + cargo / 2),
              (width / 2, hcargo / 2, cargo / 2), parts_lib.CARGO,
              rng.uniform(0.45, 0.85))]
  return length, width, parts


def _lane_speeds(rng, n_lanes):
  """Mean speed per forward/oncoming lane; outer (right) lanes are slower."""
  return [rng.uniform(9, 14) - 1.5 * j for j in range(n_lanes)]


def make_traffic(town, ego: Trajectories, duration_s: float,
                 rng: np.random.Generator, parking: bool = True) -> Traffic:
  """Populates a town's lanes around an ego trajectory.

  Args:
    town: the `Town`.
    ego: the ego's `Trajectories` (length 1).
    duration_s: sequence length in seconds.
    rng: the route's generator (so traffic differs per route).
    parking: fill the town's parking strips (if it has any) with parked
      cars; False leaves them empty (the moving traffic is the same).

  Returns:
    A `Traffic` with track ids 1..V.
  """
  d = float(duration_s)
  v_ego = float(ego.speed[0])
  z_e0 = float(ego.z0[0])
  trajs, kinds, bodies = [], [], []
  for direction in (1, -1):
    speeds = _lane_speeds(rng, town.n_lanes)
    if direction == 1:
      lo, hi = z_e0 - 150.0, z_e0 + v_ego * d + 300.0
    else:
      lo, hi = z_e0 - 60.0, z_e0 + (v_ego + 16.0) * d + 300.0
    for lane in range(town.n_lanes):
      x_lane = town.lane_x(direction, lane)
      # Progress coordinate q = direction * Z; place leaders first.
      q_front = max(direction * lo, direction * hi)
      q_back = min(direction * lo, direction * hi)
      q = q_front - rng.uniform(0, town.mean_gap_m)
      prev = None  # (rear q, speed) of the vehicle ahead
      while q > q_back:
        kind = int(rng.choice(3, p=KIND_PROBS))
        length, width, body = _vehicle_body(kind, rng)
        v = speeds[lane] * rng.uniform(0.8, 1.2)
        if prev is not None:
          slack = prev[0] - (q + length / 2) - 4.0
          v = min(v, prev[1] + max(slack, 0.0) / d)
        trajs.append(Trajectories(
            direction=np.array([direction], float),
            z0=np.array([direction * q]), speed=np.array([v]),
            x_from=np.array([x_lane]), x_to=np.array([x_lane]),
            t_change=np.array([0.0]), change_s=np.array([1.0]),
            length=np.array([length]), width=np.array([width])))
        kinds.append(kind)
        bodies.append(body)
        prev = (q - length / 2, v)
        q -= length + 4.0 + 2.0 + rng.exponential(town.mean_gap_m)
  traj = _concat_traj(trajs)
  times = np.arange(0.0, d + 1e-9, 0.1)
  # Lane changes, kept only when clear of everybody (ego included).
  if town.n_lanes > 1:
    lane_of = np.rint(np.abs(traj.x_from) / town.lane_w - 0.5).astype(int)
    for i in rng.permutation(len(traj)):
      if rng.random() > 0.25:
        continue
      lane = lane_of[i]
      opts = [l for l in (lane - 1, lane + 1) if 0 <= l < town.n_lanes]
      target = opts[int(rng.integers(len(opts)))]
      t_c = rng.uniform(0.5, max(d - 3.0, 0.6))
      change = rng.uniform(2.5, 4.5)
      new_x_to = traj.x_to.copy()
      new_t = traj.t_change.copy()
      new_c = traj.change_s.copy()
      new_x_to[i] = town.lane_x(int(traj.direction[i]), target)
      new_t[i], new_c[i] = t_c, change
      cand = dataclasses.replace(traj, x_to=new_x_to, t_change=new_t,
                                 change_s=new_c)
      others = np.arange(len(traj)) != i
      hit = _clash(cand.take([i]), cand.take(others), times)[0].any()
      hit |= _clash(cand.take([i]), ego, times)[0].any()
      if not hit:
        traj = cand
  keep = ~_clash(traj, ego, times)[:, 0]
  idx = np.nonzero(keep)[0]
  traj = traj.take(idx)
  v = len(idx)
  lc = np.array([[p[0] for p in bodies[i]] for i in idx],
                float).reshape(v, 2, 3)
  half = np.array([[p[1] for p in bodies[i]] for i in idx],
                  float).reshape(v, 2, 3)
  mat = np.array([[p[2] for p in bodies[i]] for i in idx],
                 np.int32).reshape(v, 2)
  alb = np.array([[p[3] for p in bodies[i]] for i in idx],
                 np.float32).reshape(v, 2)
  kind = np.array([kinds[i] for i in idx], np.int32).reshape(v)
  seed = rng.integers(0, 2 ** 31 - 1, (v, 2)).astype(np.int32)
  # Parked cars are drawn last, so the moving traffic of a route is the
  # same with or without them.
  parked = _parked(town, ego, d, rng) if parking else None
  if parked is not None:
    p_traj, p_kind, p_lc, p_half, p_mat, p_alb, p_seed = parked
    traj = _concat_traj([traj, p_traj])
    kind = np.concatenate([kind, p_kind])
    lc, half = np.concatenate([lc, p_lc]), np.concatenate([half, p_half])
    mat, alb = np.concatenate([mat, p_mat]), np.concatenate([alb, p_alb])
    seed = np.concatenate([seed, p_seed])
  n = len(kind)
  return Traffic(
      traj=traj, kind=kind, track=np.arange(1, n + 1, dtype=np.int32),
      local_center=lc, half=half, material=mat, albedo=alb, seed=seed)


PARKED_KIND_PROBS = (0.9, 0.0, 0.1)  # cars, and some vans/trucks


def _parked(town, ego: Trajectories, duration_s: float,
            rng: np.random.Generator):
  """Vehicles standing in the town's parking strips along the ego's route.

  Parking places are 5.5-7 m slots on both sides from just behind the ego's
  start to well past where it ends (the camera sees ~150 m ahead); each is
  taken with the town's occupancy. A parked car is a vehicle with speed 0
  facing its side's driving direction, set slightly off the slot centre.
  Relative to the moving camera they pass at the ego's speed, which is why
  kerbside cars are among the most visible objects of real driving
  recordings.

  Returns:
    None when the town has no parking strip, else (Trajectories, kind int32
    [P], local_center [P, 2, 3], half [P, 2, 3], material int32 [P, 2],
    albedo float32 [P, 2], seed int32 [P, 2]).
  """
  if town.park_w <= 0:
    return None
  z_e0, v_ego = float(ego.z0[0]), float(ego.speed[0])
  lo, hi = z_e0 - 30.0, z_e0 + v_ego * duration_s + 160.0
  trajs, kinds, bodies = [], [], []
  for direction in (1, -1):
    x_slot = town.park_x(direction)
    z = lo + rng.uniform(0.0, 6.0)
    while z < hi:
      slot = rng.uniform(5.5, 7.0)
      if rng.random() < town.park_occupancy:
        kind = int(rng.choice(3, p=PARKED_KIND_PROBS))
        length, width, body = _vehicle_body(kind, rng)
        slot = max(slot, length + 0.8)
        zc = z + slot / 2 + rng.uniform(-0.3, 0.3)
        # The kerb-side edge of a wide vehicle stays inside the strip.
        xc = x_slot + direction * min(rng.uniform(-0.15, 0.15),
                                      (town.park_w - width) / 2)
        a = lambda val: np.array([float(val)])
        trajs.append(Trajectories(
            direction=a(direction), z0=a(zc), speed=a(0.0), x_from=a(xc),
            x_to=a(xc), t_change=a(0.0), change_s=a(1.0), length=a(length),
            width=a(width)))
        kinds.append(kind)
        bodies.append(body)
      z += slot
  if not trajs:
    return None
  p = len(trajs)
  return (_concat_traj(trajs), np.array(kinds, np.int32),
          np.array([[b[0] for b in body] for body in bodies],
                   float).reshape(p, 2, 3),
          np.array([[b[1] for b in body] for body in bodies],
                   float).reshape(p, 2, 3),
          np.array([[b[2] for b in body] for body in bodies],
                   np.int32).reshape(p, 2),
          np.array([[b[3] for b in body] for body in bodies],
                   np.float32).reshape(p, 2),
          rng.integers(0, 2 ** 31 - 1, (p, 2)).astype(np.int32))


EGO_SPEED_MPS = (6.0, 13.0)  # the world's default ego speed range, m/s


def make_ego(town, duration_s: float, rng: np.random.Generator,
             speed_range: tuple[float, float] = EGO_SPEED_MPS
             ) -> Trajectories:
  """The ego's route: a lane, a start, a speed and maybe a lane change.

  Args:
    town: the `Town`.
    duration_s: sequence length in seconds.
    rng: the route's generator.
    speed_range: (lo, hi) m/s; the speed is uniform in it (lo == hi: that
      speed; 0: the ego stands, e.g. waiting at a junction). One draw either
      way, so the rest of the route does not depend on the range.

  Returns:
    `Trajectories` of length 1 (direction +1).
  """
  lane = int(rng.integers(town.n_lanes))
  x0 = town.lane_x(1, lane)
  x1, t_c, change = x0, 0.0, 1.0
  if town.n_lanes > 1 and rng.random() < 0.6 and duration_s > 6:
    opts = [l for l in (lane - 1, lane + 1) if 0 <= l < town.n_lanes]
    x1 = town.lane_x(1, opts[int(rng.integers(len(opts)))])
    t_c = rng.uniform(1.0, duration_s - 5.0)
    change = rng.uniform(3.0, 5.0)
  a = lambda v: np.array([float(v)])
  z0 = rng.uniform(0, 150)
  speed = rng.uniform(*speed_range)
  if speed < 1.0:
    # A (nearly) standing car does not change lanes.
    x1, t_c, change = x0, 0.0, 1.0
  return Trajectories(direction=a(1), z0=a(z0), speed=a(speed), x_from=a(x0),
                      x_to=a(x1), t_change=a(t_c), change_s=a(change),
                      length=a(4.6), width=a(1.9))
