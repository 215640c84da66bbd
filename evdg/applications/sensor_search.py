"""Choosing a sensor setting for detection under an event-rate budget.

A real event camera's bandwidth is limited (Prophesee's event-rate
controller exists for it), so the question is: at most R events per
second, which (th_p, th_n, T_r) at a given FoV lets a trained detector
see best? `search` answers it by gradient steps on the detection loss of
a frozen detector (`sensor_grad.Probe`, straight-through: the exact
simulator's loss, the relaxed sensor's gradient) with the budget as a
projection:

  v <- project(v - lr_t g / |g|),   lr_t = lr / sqrt(t + 1),

v = (log th_p, log th_n, log T_r), g the gradient per unit of log
setting. A normalised step moves the setting by the same factor whatever
the loss's scale (the relaxed gradient's magnitude is far from the exact
loss's slope; its direction is what the gradient check measures).
`project` keeps the setting in the differentiable sensor's range and, if
the exact event rate on the probe's batches exceeds the budget, raises
both thresholds by one common factor (bisection in log units) until it
does not: the rate falls monotonically as the thresholds rise. The
batches are each sequence's first windows, whose rate differs from the
whole split's: given the split's rate (`split_rate`), the batches' one
is scaled by their ratio at the start, and the result is projected with
the split's rate itself. The point of the trajectory with the lowest
exact loss is the result; the caller measures its AP and event rate on
the whole split with the exact simulator (`sensitivity.evaluate_setting`).
"""

from __future__ import annotations

import math
import time
from typing import Any, Callable

import numpy as np

from evdg.applications import sensor_grad
from evdg.core import errors
from evdg.core import sensors

BISECTIONS = 14  # the projection's factor to 2^-14 of the range's span


def _clip(v: np.ndarray) -> np.ndarray:
  lo_t, hi_t = np.log(sensor_grad.THRESHOLD_RANGE)
  lo_r, hi_r = np.log(sensor_grad.REFRACTORY_RANGE_US)
  return np.array([np.clip(v[0], lo_t, hi_t), np.clip(v[1], lo_t, hi_t),
                   np.clip(v[2], lo_r, hi_r)])


def project(rate_fn: Callable[[np.ndarray], float], v, budget: float,
            where: str = "on these batches"
            ) -> tuple[np.ndarray, float, int]:
  """The setting in range with the exact rate at most `budget`: v itself
  if it is, else its thresholds raised by the smallest common factor
  that makes it (bisection).

  Args:
    rate_fn: events per second at a log setting (float64 [3]; e.g.
      `Probe.exact_rate`), falling as the thresholds rise.
    v: the log setting.
    budget: events per second.
    where: what `rate_fn` counts over, for the error message.

  Returns:
    (v, its events per second, rate evaluations spent).

  Raises:
    errors.ConfigError: even the range's highest thresholds (and longest
      refractory period) exceed the budget.
  """
  v = _clip(np.asarray(v, np.float64))
  rate, n = rate_fn(v), 1
  if rate <= budget:
    return v, rate, n
  top = float(np.log(sensor_grad.THRESHOLD_RANGE[1]))
  hi = top - min(v[0], v[1])
  up = _clip(v + np.array([hi, hi, 0.0]))
  high_rate = rate_fn(up)
  n += 1
  if high_rate > budget:
    floor = _clip(np.array([top, top, np.log(
        sensor_grad.REFRACTORY_RANGE_US[1])]))
    least = rate_fn(floor)
    n += 1
    if least > budget:
      raise errors.ConfigError(
          f"max_events_per_s={budget:g} is below what any setting reaches "
          f"{where}: the least, th_p = th_n = "
          f"{sensor_grad.THRESHOLD_RANGE[1]:g} with refractory_us="
          f"{sensor_grad.REFRACTORY_RANGE_US[1]:g}, makes {least:.4g} "
          "events/s; raise --max_events_per_s")
    return floor, least, n
  lo = 0.0
  for _ in range(BISECTIONS):
    mid = 0.5 * (lo + hi)
    r = rate_fn(_clip(v + np.array([mid, mid, 0.0])))
    n += 1
    if r <= budget:
      hi, high_rate = mid, r
    else:
      lo = mid
  return _clip(v + np.array([hi, hi, 0.0])), high_rate, n


def search(probe: sensor_grad.Probe, init: sensors.SensorConfig,
           budget: float, *, steps: int = 10, lr: float = 0.3,
           log=print, split_rate: Callable[[np.ndarray], float] | None = None
           ) -> dict[str, Any]:
  """Projected, normalised gradient steps from `init` under `budget`.

  Args:
    probe: the frozen detector and batches (mode "straight_through" makes
      the loss the exact simulator's).
    init: the starting setting (its FoV is the search's).
    budget: events per second of sensor time, > 0.
    steps: gradient steps.
    lr: the first step's length in log units (x e^lr on a setting).
    log: progress lines.
    split_rate: events per second over the whole split at a log setting
      (simulation only), the rate the budget is meant for. The batches'
      rate then stands for it scaled by their ratio at `init`, and the
      result is projected once more with it, so that the setting keeps
      the budget over the split. None: the batches' rate is the rate.

  Returns:
    {"setting" (the trajectory's lowest exact loss, projected), "loss",
    "events_per_s_batches", "trajectory": [{"setting", "loss",
    "events_per_s"}] (rates as the budget counts them), "rate_scale"
    (split / batches at init, 1 without `split_rate`),
    "loss_evaluations", "rate_evaluations", "split_rate_evaluations",
    "seconds"}.
  """
  if not budget > 0 or not math.isfinite(budget):
    raise errors.ConfigError(f"max_events_per_s={budget!r} must be a "
                             "positive number of events per second")
  sensor_grad.check_setting(init)
  t0 = time.perf_counter()
  v0 = sensor_grad.log_vector(init)
  scale, n_split = 1.0, 0
  if split_rate is not None:
    # The batches are each sequence's first windows; the split's rate at
    # the same setting differs from theirs by a factor measured here.
    scale = split_rate(v0) / max(probe.exact_rate(v0), 1e-9)
    n_split = 1
  rate_fn = lambda x: scale * probe.exact_rate(x)
  v, rate, n_rate = project(rate_fn, v0, budget)
  traj, n_loss = [], 0
  for t in range(steps + 1):
    loss, g, _ = probe.relaxed(v)
    n_loss += 1
    traj.append({"setting": sensor_grad.setting_dict(
        sensor_grad.setting_of(v, init.fov_deg)), "loss": loss,
        "events_per_s": rate, "log_setting": [float(x) for x in v]})
    log(f"  step {t}: th_p {math.exp(v[0]):.3f} th_n {math.exp(v[1]):.3f} "
        f"T_r {math.exp(v[2]):.0f} us: loss {loss:.4f}, {rate:.4g} "
        "events/s")
    if t == steps:
      break
    norm = float(np.linalg.norm(g))
    if norm == 0 or not math.isfinite(norm):
      break
    v, rate, k = project(rate_fn, v - lr / math.sqrt(t + 1) * g / norm,
                         budget)
    n_rate += k
  best = min(traj, key=lambda r: r["loss"])
  setting = best["setting"]
  if split_rate is not None:
    vb, _, k = project(split_rate, np.asarray(best["log_setting"]), budget,
                       "over the split")
    n_split += k
    setting = sensor_grad.setting_dict(sensor_grad.setting_of(
        vb, init.fov_deg))
  return {"setting": setting, "loss": best["loss"],
          "events_per_s_batches": best["events_per_s"],
          "trajectory": [{k: r[k] for k in ("setting", "loss",
                                            "events_per_s")}
                         for r in traj],
          "budget": budget, "init": sensor_grad.setting_dict(init),
          "steps": steps, "lr": lr, "loss_evaluations": n_loss,
          "rate_evaluations": n_rate, "split_rate_evaluations": n_split,
          "rate_scale": scale, "frames_per_loss": probe.frames,
          "seconds": round(time.perf_counter() - t0, 2)}


def best_sensor(result: dict[str, Any]) -> sensors.SensorConfig:
  """The `SensorConfig` of a search result's setting."""
  s = result["setting"]
  return sensors.SensorConfig("searched", s["th_p"], s["th_n"],
                              s["refractory_us"], s["fov"])
