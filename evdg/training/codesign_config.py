"""The `codesign` block of a run config: its fields, defaults and checks.

Apart from `evdg.training.codesign` (the co-design itself) so that a
config is made and checked without importing JAX. Units: thresholds in
log-intensity units, the refractory period in µs, rates in events per
second of sensor time.
"""

from __future__ import annotations

import math

import ml_collections

from evdg.core import errors
from evdg.core import sensors

PARAMS = sensors.TUNABLE
THRESHOLD_RANGE = sensors.TUNABLE_THRESHOLD_RANGE
REFRACTORY_RANGE_US = sensors.TUNABLE_REFRACTORY_RANGE_US


def config_dict(**overrides) -> ml_collections.ConfigDict:
  """The `codesign` block of a run config, with its defaults.

  Fields: enabled; init (a paper configuration or a setting spec, noise
  free: where v starts); fov (degrees, one of S_train's rendered FoVs);
  lr (Adam's, log units per step); max_events_per_s (the budget R, > 0;
  0 = none); rate_weight; temperature and refractory_temperature (the
  relaxation's, `relaxed_sim.relaxed_rows`); start_fraction (v moves from
  this share of train.steps on); every (v moves every this many steps);
  jitter (std of the rows' log-normal spread around v).
  """
  c = ml_collections.ConfigDict(dict(
      enabled=True, init="base", fov=90.0, lr=0.01, max_events_per_s=0.0,
      rate_weight=10.0, temperature=0.2, refractory_temperature=0.1,
      start_fraction=0.2, every=4, jitter=0.1))
  c.update(overrides)
  return c


def enabled(config) -> bool:
  """Whether a run config co-designs its sensor."""
  cc = config.get("codesign")
  return bool(cc is not None and cc.get("enabled", False))


def resolved(config) -> ml_collections.ConfigDict:
  """The run's `codesign` block with `start_step` = start_fraction x
  train.steps (rounded), what the step and the simulation read."""
  cc = ml_collections.ConfigDict(config.codesign.to_dict())
  cc.start_step = int(round(float(cc.start_fraction)
                            * int(config.train.steps)))
  return cc


def init_setting(cc) -> sensors.SensorConfig:
  """The `SensorConfig` v starts at: `cc.init` (a paper configuration or
  th_p=..,th_n=..,refractory_us=.. pairs) at `cc.fov`."""
  spec = str(cc.init).strip()
  if "=" in spec and "fov" not in spec:
    spec += f",fov={float(cc.fov):g}"
  s = sensors.parse_setting(spec, "codesign")
  return sensors.SensorConfig("codesign", s.pos_threshold, s.neg_threshold,
                              s.refractory_us, float(cc.fov))


def problems(config) -> list[str]:
  """One line per invalid `codesign` field of a run config (none when the
  run does not co-design)."""
  if not enabled(config):
    return []
  cc, out = config.codesign, []
  try:
    s = init_setting(cc)
  except (KeyError, ValueError) as e:
    return [f"codesign.init={cc.init!r} is no setting ({errors.brief(e)}): "
            "name a paper configuration or write th_p=..,th_n=..,"
            "refractory_us=.."]
  lo, hi = THRESHOLD_RANGE
  for key, v in (("th_p", s.pos_threshold), ("th_n", s.neg_threshold)):
    if not lo <= v <= hi:
      out.append(f"codesign.init has {key}={v:g}, outside [{lo:g}, {hi:g}]: "
                 "start inside the range")
  lo, hi = REFRACTORY_RANGE_US
  if not lo <= s.refractory_us <= hi:
    out.append(f"codesign.init has refractory_us={s.refractory_us:g}, "
               f"outside [{lo:g}, {hi:g}] us: start inside the range")
  if s.has_noise:
    out.append("codesign.init has threshold noise: the simulation in the "
               "step is noise-free; drop sigma_pos / sigma_neg")
  for key in ("lr", "temperature", "refractory_temperature"):
    if not float(cc[key]) > 0:
      out.append(f"codesign.{key}={cc[key]} must be > 0")
  for key in ("max_events_per_s", "rate_weight", "jitter"):
    if not float(cc[key]) >= 0 or not math.isfinite(float(cc[key])):
      out.append(f"codesign.{key}={cc[key]} must be a number >= 0")
  if int(cc.every) < 1 or not 0 <= float(cc.start_fraction) <= 1:
    out.append(f"codesign.every={cc.every} must be >= 1 and "
               f"codesign.start_fraction={cc.start_fraction} in [0, 1]")
  rz = config.get("randomize")
  if rz is None or not rz.get("in_step", False):
    out.append("codesign needs the simulation in the step: set "
               "randomize.in_step=True (configs/codesign.py does)")
  elif str(rz.fovs).strip() != f"{float(cc.fov):g}":
    out.append(f"codesign.fov={cc.fov:g} must be the one FoV the rows are "
               f"drawn at: set randomize.fovs={float(cc.fov):g} (now "
               f"{rz.fovs!r})")
  return out
