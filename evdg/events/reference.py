"""A slow, scalar port of CARLA's DVS loop: the oracle for the fast simulator.

Follows `ADVSCamera::Simulation` (`carla-simulator/carla:
Unreal/CarlaUE4/Plugins/Carla/Source/Carla/Sensor/DVSCamera.cpp`;
docs/events.md, "The CARLA DVS model") pixel by pixel, crossing by crossing,
in Python floats (float64). Used only by tests; never import it from library
code. Differences from CARLA, shared with `evdg.events.simulator`:
  - times are integer microseconds (CARLA: nanoseconds); the refractory test
    compares those;
  - "never fired" is last = -inf instead of CARLA's `last == 0`;
  - the timestamp is `t0 + trunc((c - L0) * (dt / (L1 - L0)))`, CARLA's
    `(c - L0) * dt / (L1 - L0)` with the division done once per pixel and
    frame pair (equal up to float64 rounding);
  - threshold noise is a fixed per-pixel pattern (`threshold_maps`), not a
    per-frame redraw.
"""

from __future__ import annotations

import numpy as np

from evdg.core import sensors
from evdg.events import simulator
from evdg.events.types import make_events


def simulate_reference(log_frames, times_us, sensor) -> np.ndarray:
  """Events of a frame sequence, one pixel and one crossing at a time.

  Args:
    log_frames: float [T, H, W] log intensity.
    times_us: int [T] frame times in µs, strictly increasing.
    sensor: a `SensorConfig` (or a paper configuration name).

  Returns:
    EVENT_DTYPE [N] sorted by t (stable: ties in frame, pixel and crossing
    order).
  """
  sensor = sensors.get(sensor)
  frames = np.asarray(log_frames, dtype=np.float64)
  times = [int(v) for v in np.asarray(times_us)]
  n_frames, height, width = frames.shape
  cp, cn = simulator.threshold_maps(sensor, height, width)
  cp = np.broadcast_to(np.asarray(cp, np.float64), (height, width))
  cn = np.broadcast_to(np.asarray(cn, np.float64), (height, width))
  refractory = float(sensor.refractory_us)

  # Step 0, first frame: reference = previous = L; nobody has fired.
  ref = frames[0].copy()
  last = np.full((height, width), -np.inf)
  events = []  # (t, x, y, p)
  for i in range(1, n_frames):
    t0 = times[i - 1]
    dt = float(times[i] - t0)
    for y in range(height):
      for x in range(width):
        it = float(frames[i - 1, y, x])
        itdt = float(frames[i, y, x])
        if abs(itdt - it) <= simulator.CARLA_TOLERANCE:
          continue  # reference unchanged
        pol = 1 if itdt >= it else -1  # from the frame pair, not from ref
        c_thr = float(cp[y, x]) if pol > 0 else float(cn[y, x])
        rate = dt / (itdt - it)
        curr = float(ref[y, x])
        while True:
          curr = curr + pol * c_thr
          if not ((pol > 0 and it < curr <= itdt) or
                  (pol < 0 and itdt <= curr < it)):
            break
          t = t0 + int((curr - it) * rate)  # int() truncates toward zero
          # CARLA only acts when t >= last; timestamps are monotone per
          # pixel, so this always holds.
          assert t >= last[y, x]
          if t - last[y, x] >= refractory:  # -inf: never fired, always kept
            events.append((t, x, y, 1 if pol > 0 else 0))
            last[y, x] = t
          # Kept or dropped, the change is consumed.
          ref[y, x] = curr
  if not events:
    return make_events(np.zeros(0, np.int64), np.zeros(0, np.uint16),
                       np.zeros(0, np.uint16), np.zeros(0, np.uint8))
  t, x, y, p = (np.asarray(col) for col in zip(*events))
  ev = make_events(t, x, y, p)
  return ev[np.argsort(ev["t"], kind="stable")]
