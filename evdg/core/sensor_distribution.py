"""A distribution over sensor settings: continuous randomisation of the DVS.

  dist = SettingDistribution.from_config(config.randomize)
  sensor = dist.sample(np.random.default_rng(0))   # a SensorConfig
  spec = setting_spec(sensor)                       # "th_p=0.3127,..."

The paper trains on seven fixed settings (S_train). A `SettingDistribution`
draws a setting instead: the ON and OFF contrast thresholds independently
and log-uniform in their ranges (so asymmetric pairs such as E11's 1.0 / 0.5
are drawn as often as symmetric ones), the refractory period log-uniform in
its range (rounded to whole microseconds), and the field of view from a
list of rendered FoVs with weights (by default S_train's FoVs with
S_train's shares). With `settings` given, it draws one of
those settings instead (the discrete mixture, e.g. S_train, as a special
case of the same machinery).

A drawn setting is written as a `sensors.parse_setting` spec (`setting_spec`)
whose values are rounded first, so the spec is the setting exactly: the
same spec on the command line of `python -m data_pipeline.resimulate`
gives the events a training run saw.

Units: thresholds in log-intensity units, refractory period in
microseconds, field of view in degrees (as `evdg.core.sensors`).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Mapping, Sequence

import ml_collections
import numpy as np

from evdg.core import sensors

# The FoVs the default randomisation may draw: those of S_train. The test
# sets' unseen FoVs (65, 130 deg; 135 deg of E8 lies between seen ones) stay
# out, so FoV generalisation is still measured.
TRAIN_FOVS: tuple[float, ...] = sensors.distinct_fovs(sensors.TRAIN_SET)
UNSEEN_FOVS: tuple[float, ...] = tuple(
    f for f in sensors.distinct_fovs() if f not in TRAIN_FOVS)
# The default FoV weights: S_train's own shares of its FoVs (45 : 90 : 160
# deg = 1 : 5 : 1), so a randomized run differs from the joint one in its
# thresholds and refractory periods only. Uniform FoVs (1 : 1 : 1) train
# the 90 deg settings on a third of the draws and did worse on validation
# (benchmarks/RESULTS.md, 2026-12-22).
TRAIN_FOV_SHARES: dict[float, float] = {
    f: float(sum(sensors.get(n).fov_deg == f for n in sensors.TRAIN_SET))
    for f in TRAIN_FOVS}

# Significant digits of the drawn thresholds in a spec: enough to spread
# the draws (1e-4 relative), few enough to read.
_DIGITS = 4


def _floats(text: str, what: str) -> tuple[float, ...]:
  """"45,90,160" -> (45.0, 90.0, 160.0); "" -> ()."""
  text = str(text).strip()
  if not text:
    return ()
  try:
    return tuple(float(s) for s in text.split(","))
  except ValueError:
    raise ValueError(f"{what}={text!r} must be comma-separated numbers") \
        from None


@dataclasses.dataclass(frozen=True)
class SettingDistribution:
  """Where the settings of a randomised run are drawn from.

  Attributes:
    th_p: (low, high) of the ON threshold, log-uniform, 0 < low <= high.
    th_n: (low, high) of the OFF threshold, log-uniform, drawn
      independently of th_p.
    refractory_us: (low, high) of the refractory period in us, log-uniform
      (0 < low <= high), rounded to a whole microsecond.
    fovs: the FoVs (degrees) to draw from; each must be rendered by the
      dataset (a paper configuration's FoV).
    fov_weights: their sampling weights (need not be normalised); () =
      S_train's shares of those FoVs (1 : 5 : 1 for 45, 90, 160 deg).
    settings: instead of the ranges, draw one of these paper configuration
      names (uniform); () = the ranges.
  """

  th_p: tuple[float, float] = (0.25, 1.0)
  th_n: tuple[float, float] = (0.25, 1.0)
  refractory_us: tuple[float, float] = (10.0, 50_000.0)
  fovs: tuple[float, ...] = TRAIN_FOVS
  fov_weights: tuple[float, ...] = ()
  settings: tuple[str, ...] = ()

  def __post_init__(self):
    bad = self.problems()
    if bad:
      raise ValueError("invalid setting distribution: " + "; ".join(bad))

  def problems(self) -> list[str]:
    """Every rule the distribution breaks, one short sentence each."""
    out = []
    for field in ("th_p", "th_n", "refractory_us"):
      r = getattr(self, field)
      if (len(r) != 2 or not all(math.isfinite(v) for v in r)
          or not 0 < r[0] <= r[1]):
        out.append(f"{field} range {r} must be (low, high) with "
                   "0 < low <= high")
    for n in self.settings:
      try:
        sensors.get(n)
      except ValueError as e:
        out.append(str(e))
    if self.settings:
      return out
    if not self.fovs:
      out.append("fovs must name at least one field of view")
    rendered = sensors.distinct_fovs()
    for f in self.fovs:
      if f not in rendered:
        out.append(f"FoV {f:g} deg is rendered by no paper configuration "
                   f"(rendered: {', '.join(f'{r:g}' for r in rendered)})")
      elif f in UNSEEN_FOVS:
        out.append(f"FoV {f:g} deg is a test set's unseen FoV: training on "
                   "it would stop measuring FoV generalisation (training "
                   f"FoVs: {', '.join(f'{r:g}' for r in TRAIN_FOVS)})")
    if self.fov_weights and (
        len(self.fov_weights) != len(self.fovs)
        or any(w < 0 for w in self.fov_weights)
        or sum(self.fov_weights) <= 0):
      out.append(f"fov_weights {self.fov_weights} must be one weight >= 0 "
                 f"per FoV ({len(self.fovs)}) with a positive sum")
    return out

  @classmethod
  def from_config(cls, cd: ml_collections.ConfigDict | Mapping | None
                  ) -> "SettingDistribution":
    """The distribution of a config's `randomize` block (None or a
    missing field = `config_dict`'s default).

    Raises:
      ValueError: a malformed or out-of-range field (every problem).
    """
    r = complete_block(cd)
    return cls(
        th_p=(float(r["th_p_min"]), float(r["th_p_max"])),
        th_n=(float(r["th_n_min"]), float(r["th_n_max"])),
        refractory_us=(float(r["refractory_us_min"]),
                       float(r["refractory_us_max"])),
        fovs=_floats(r["fovs"], "randomize.fovs"),
        fov_weights=_floats(r["fov_weights"], "randomize.fov_weights"),
        settings=(tuple(sensors.parse_names(r["settings"]))
                  if str(r["settings"]).strip() else ()))

  def sample(self, rng: np.random.Generator) -> sensors.SensorConfig:
    """One setting (a `SensorConfig` named by its spec, values rounded as
    the spec writes them), drawn with `rng`."""
    if self.settings:
      return sensors.get(self.settings[int(rng.integers(len(self.settings)))])

    def log_uniform(lo, hi):
      return float(math.exp(rng.uniform(math.log(lo), math.log(hi))))

    th_p = float(f"{log_uniform(*self.th_p):.{_DIGITS}g}")
    th_n = float(f"{log_uniform(*self.th_n):.{_DIGITS}g}")
    lo, hi = self.refractory_us
    t_r = log_uniform(lo, hi)
    if math.ceil(lo) <= math.floor(hi):  # whole us, kept inside the range
      t_r = float(min(max(round(t_r), math.ceil(lo)), math.floor(hi)))
    w = np.asarray(self.fov_weights or [TRAIN_FOV_SHARES[f]
                                        for f in self.fovs], np.float64)
    fov = float(self.fovs[int(rng.choice(len(self.fovs), p=w / w.sum()))])
    sensor = sensors.SensorConfig(name="drawn", pos_threshold=th_p,
                                  neg_threshold=th_n, refractory_us=t_r,
                                  fov_deg=fov)
    return sensor.replace(name=setting_spec(sensor))

  def fovs_drawn(self) -> tuple[float, ...]:
    """The FoVs a draw can have (frames and boxes are needed for each)."""
    if self.settings:
      return sensors.distinct_fovs(self.settings)
    return tuple(sorted(set(self.fovs)))


def setting_spec(sensor: sensors.SensorConfig) -> str:
  """The `sensors.parse_setting` spec of a setting: a paper name for a
  paper configuration, else "th_p=..,th_n=..,refractory_us=..,fov=..".

  `parse_setting(setting_spec(s))` has the values of `s` (exactly, for a
  setting of `SettingDistribution.sample`, whose values are rounded to
  what the spec writes; `repr` precision otherwise).
  """
  for name, paper in sensors.PAPER_CONFIGS.items():
    if paper.replace(name=sensor.name) == sensor:
      return name
  extra = []
  for field, default in (("log_eps", 1e-3), ("sigma_pos", 0.0),
                         ("sigma_neg", 0.0)):
    if getattr(sensor, field) != default:
      extra.append(f",{field}={getattr(sensor, field)!r}")
  if sensor.noise_seed:
    extra.append(f",noise_seed={sensor.noise_seed}")
  return (f"th_p={_num(sensor.pos_threshold)},"
          f"th_n={_num(sensor.neg_threshold)},"
          f"refractory_us={_num(sensor.refractory_us)},"
          f"fov={_num(sensor.fov_deg)}" + "".join(extra))


def _num(v: float) -> str:
  """A float as the shortest text that reads back as it: "50000", "0.3127"."""
  return str(int(v)) if float(v).is_integer() else repr(float(v))


def draw(dist: SettingDistribution, seed: int, town: int, route: int,
         k: int) -> sensors.SensorConfig:
  """Draw `k` of sequence (town, route): a setting that depends on these
  and `seed` only (not on the order sequences are visited in)."""
  return dist.sample(np.random.default_rng((seed, town, route, k, 0x5E75)))


def config_dict(settings: Sequence[str] = (), **overrides
                ) -> ml_collections.ConfigDict:
  """The `randomize` config block: the default ranges, `settings` for the
  discrete special case, and any field overridden."""
  cd = ml_collections.ConfigDict(dict(
      th_p_min=0.25, th_p_max=1.0, th_n_min=0.25, th_n_max=1.0,
      refractory_us_min=10.0, refractory_us_max=50_000.0,
      fovs=",".join(f"{f:g}" for f in TRAIN_FOVS),
      # "" = S_train's shares of the FoVs (1,5,1); "1,1,1" = uniform.
      fov_weights="",
      settings=",".join(settings),
      # Settings drawn per training sequence: 7 = as many distinct
      # (sequence, setting) pairs as the 7-configuration joint mixture.
      draws_per_sequence=7,
      # The configurations validated on (val/AP, the `best` checkpoint):
      # S_train's validation scenes, as the joint run.
      validate_on=",".join(sensors.TRAIN_SET),
      # Processes that simulate every draw when training starts (2 = the
      # CPU machine's cores; 1 = each draw on first use, in the trainer).
      prefetch_workers=2,
      # True: nothing is simulated ahead; the training step simulates each
      # row's histograms from the kept frames with the row's setting
      # (evdg.events.sim_histogram), carrying the sensor's state along a
      # stream. The mixture must then be "randomized" alone.
      in_step=False,
      # Memory (MiB) for what the in-step training has decoded: the kept
      # frames and their changed pixels, least recently used out (a floor
      # of 48 entries is always kept). All of `small`'s training split at
      # its 3 FoVs takes ~8.3 GB (frames 3.6, changes 4.7: at dusk and
      # night read noise changes half the pixels, 5 bytes each); with 8192
      # every chunk is decoded and listed once per run.
      frames_cache_mb=2048.0))
  for k, v in overrides.items():
    if k not in cd:
      raise KeyError(f"unknown randomize field {k!r}; known: "
                     f"{', '.join(cd.keys())}")
    cd[k] = v
  return cd


def complete_block(cd: ml_collections.ConfigDict | Mapping | None) -> dict:
  """A `randomize` block with every field `config_dict` has: its own
  values over the defaults (None = all defaults)."""
  out = config_dict().to_dict()
  out.update(dict(cd.items()) if cd is not None else {})
  return out
