"""Event-sensor configurations: the parameter space of the study.

A `SensorConfig` fixes everything about the DVS that the paper varies (contrast
thresholds, refractory period, field of view) plus the CARLA attributes that
the simulator needs (log epsilon, optional fixed-pattern threshold noise).

`PAPER_CONFIGS` holds the 14 configurations of the paper's Table 1, keyed
`base`, `e1` ... `e13`. Table 1 prints E_base with a 10 ms refractory period,
identical to E4, while the text (and the different results) say 0.01 ms; evdg
uses 0.01 ms = 10 us for `base`.

Units: thresholds in log-intensity units (natural log), refractory period in
microseconds, field of view in degrees (horizontal).
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from typing import Mapping, Sequence

import ml_collections
import numpy as np

from evdg.core import name_list


@dataclasses.dataclass(frozen=True)
class SensorConfig:
  """One DVS configuration.

  Attributes:
    name: identifier, e.g. "base" or "e7".
    pos_threshold: ON contrast threshold C+ (> 0), log-intensity units.
    neg_threshold: OFF contrast threshold C- (> 0), log-intensity units.
    refractory_us: refractory period T_r (>= 0) in microseconds; an event is
      kept iff the pixel never fired or t - t_last >= T_r.
    fov_deg: horizontal field of view in degrees, 0 < fov < 180 (rectilinear
      pinhole, f = W / (2 tan(fov/2))).
    log_eps: epsilon of L = ln(log_eps + I/255) (> 0), CARLA default 1e-3.
    sigma_pos: std of the fixed-pattern per-pixel ON-threshold noise (>= 0).
    sigma_neg: std of the fixed-pattern per-pixel OFF-threshold noise (>= 0).
    noise_seed: seed of the fixed-pattern threshold noise.
  """

  name: str
  pos_threshold: float
  neg_threshold: float
  refractory_us: float
  fov_deg: float
  log_eps: float = 1e-3
  sigma_pos: float = 0.0
  sigma_neg: float = 0.0
  noise_seed: int = 0

  def __post_init__(self):
    # Any real scalar is accepted, NumPy's included (np.float64 subclasses
    # float, np.float32 does not; both must work), and stored as a Python
    # float so that configs compare, hash and serialise (JSON) the same way
    # whatever type the value came in.
    def check(field, ok, allowed):
      value = getattr(self, field)
      if (isinstance(value, (bool, np.bool_))
          or not isinstance(value, numbers.Real)):
        raise ValueError(
            f"SensorConfig {self.name!r}: {field} must be a number, "
            f"got {value!r}")
      value = float(value)
      if not math.isfinite(value) or not ok(value):
        raise ValueError(
            f"SensorConfig {self.name!r}: {field}={value!r} is invalid; "
            f"allowed range: {allowed}")
      object.__setattr__(self, field, value)  # frozen: the one way in

    if not isinstance(self.name, str) or not self.name:
      raise ValueError(f"SensorConfig name must be a non-empty string, got "
                       f"{self.name!r}")
    check("pos_threshold", lambda v: v > 0, "pos_threshold > 0")
    check("neg_threshold", lambda v: v > 0, "neg_threshold > 0")
    check("refractory_us", lambda v: v >= 0, "refractory_us >= 0")
    check("fov_deg", lambda v: 0 < v < 180, "0 < fov_deg < 180")
    check("log_eps", lambda v: v > 0, "log_eps > 0")
    check("sigma_pos", lambda v: v >= 0, "sigma_pos >= 0")
    check("sigma_neg", lambda v: v >= 0, "sigma_neg >= 0")
    if isinstance(self.noise_seed, (bool, np.bool_)) or not isinstance(
        self.noise_seed, numbers.Integral):
      raise ValueError(f"SensorConfig {self.name!r}: noise_seed must be an "
                       f"int, got {self.noise_seed!r}")
    object.__setattr__(self, "noise_seed", int(self.noise_seed))

  @property
  def refractory_ns(self) -> int:
    """The refractory period in CARLA's unit (`refractory_period_ns`)."""
    return int(round(self.refractory_us * 1000))

  @property
  def has_noise(self) -> bool:
    return self.sigma_pos > 0 or self.sigma_neg > 0

  def focal_px(self, width: int) -> float:
    """Focal length in pixels for an image `width` pixels wide (pinhole)."""
    return width / (2.0 * math.tan(math.radians(self.fov_deg) / 2.0))

  def replace(self, **changes) -> "SensorConfig":
    return dataclasses.replace(self, **changes)

  def to_dict(self) -> dict:
    return dataclasses.asdict(self)

  def to_config_dict(self) -> ml_collections.ConfigDict:
    return ml_collections.ConfigDict(self.to_dict())

  @classmethod
  def from_mapping(cls, m: Mapping) -> "SensorConfig":
    """Builds (and validates) a config from a dict or `ConfigDict`."""
    fields = {f.name for f in dataclasses.fields(cls)}
    unknown = set(m.keys()) - fields
    if unknown:
      raise ValueError(f"unknown SensorConfig fields: {sorted(unknown)}")
    return cls(**{k: m[k] for k in m.keys()})


def _paper(name, th_p, th_n, t_r_ms, fov):
  return SensorConfig(name=name, pos_threshold=th_p, neg_threshold=th_n,
                      refractory_us=t_r_ms * 1000.0, fov_deg=fov)


# Table 1 of the paper (refractory in ms, converted to us).
PAPER_CONFIGS: dict[str, SensorConfig] = {
    c.name: c for c in [
        _paper("base", 0.5, 0.5, 0.01, 90.0),
        _paper("e1", 0.25, 0.25, 0.01, 90.0),
        _paper("e2", 0.75, 0.75, 0.01, 90.0),
        _paper("e3", 1.0, 1.0, 0.01, 90.0),
        _paper("e4", 0.5, 0.5, 10.0, 90.0),
        _paper("e5", 0.5, 0.5, 25.0, 90.0),
        _paper("e6", 0.5, 0.5, 50.0, 90.0),
        _paper("e7", 0.5, 0.5, 0.01, 45.0),
        _paper("e8", 0.5, 0.5, 0.01, 135.0),
        _paper("e9", 0.5, 0.5, 0.01, 160.0),
        _paper("e10", 0.25, 0.25, 50.0, 45.0),
        _paper("e11", 1.0, 0.5, 25.0, 90.0),
        _paper("e12", 0.7, 0.7, 20.0, 65.0),
        _paper("e13", 0.3, 0.9, 15.0, 130.0),
    ]
}

# S_train: the base plus both ends of each parameter's range.
TRAIN_SET: tuple[str, ...] = ("base", "e1", "e3", "e4", "e6", "e7", "e9")

# The four test sets of the paper (Fig. 3): 1 = intra-distribution,
# 2 = single-parameter interpolation, 3 = seen values in new combinations,
# 4 = unseen values everywhere.
TEST_SETS: dict[int, tuple[str, ...]] = {
    1: TRAIN_SET,
    2: ("e2", "e5", "e8"),
    3: ("e10", "e11"),
    4: ("e12", "e13"),
}

ALL_CONFIGS: tuple[str, ...] = tuple(PAPER_CONFIGS)

# The mixture name of continuous randomisation: a training sequence under a
# setting drawn from a distribution (`evdg.core.sensor_distribution`,
# configs/randomized.py), not one of the paper's configurations. A mixture
# may name it beside paper configurations; evaluations never do.
RANDOMIZED = "randomized"

# Display names as the paper prints them.
DISPLAY_NAMES: dict[str, str] = {
    n: ("E_base" if n == "base" else "E" + n[1:]) for n in PAPER_CONFIGS}


def get(name_or_config: str | SensorConfig | Mapping) -> SensorConfig:
  """Resolves a paper config name ("base", "e3", "E3", "E_base"), a mapping or
  a `SensorConfig` into a validated `SensorConfig`."""
  if isinstance(name_or_config, SensorConfig):
    return name_or_config
  if isinstance(name_or_config, str):
    key = name_or_config.lower().replace("e_base", "base")
    if key not in PAPER_CONFIGS:
      raise ValueError(f"unknown sensor configuration {name_or_config!r}; "
                       f"known: {', '.join(PAPER_CONFIGS)}")
    return PAPER_CONFIGS[key]
  return SensorConfig.from_mapping(name_or_config)


def parse_names(spec: str | Sequence[str]) -> list[str]:
  """A list of configurations: "all", "base,e3,..." or a sequence of names.

  Names resolve as `get` does (case-insensitive, "E_base" for "base") and
  come back canonical, in the order given.

  Raises:
    ValueError: an empty list or name, an unknown name, or a name given
      twice.
  """
  names = name_list.parse_name_list(spec, ALL_CONFIGS, "configuration")
  out = [get(n).name for n in names]  # raises on unknown names
  dup = sorted({n for n in out if out.count(n) > 1})
  if dup:
    raise ValueError(f"the configuration list names {dup} more than once")
  return out


# What a sensor setting's search and co-design move (short keys, below),
# and where: the exact simulator takes any threshold > 0; its relaxation
# (`evdg.events.relaxed_sim`) counts at most a few crossings a frame pair
# one by one, and the log of a zero refractory period is -inf.
TUNABLE = ("th_p", "th_n", "refractory_us")
TUNABLE_THRESHOLD_RANGE = (0.05, 4.0)  # log-intensity units
TUNABLE_REFRACTORY_RANGE_US = (1.0, 200_000.0)

# The short keys of a sensor setting on a command line (`parse_setting`),
# beside the field names themselves.
SETTING_KEYS: dict[str, str] = {
    "th_p": "pos_threshold", "th_n": "neg_threshold",
    "refractory_us": "refractory_us", "fov": "fov_deg",
    "log_eps": "log_eps", "sigma_pos": "sigma_pos", "sigma_neg": "sigma_neg",
    "noise_seed": "noise_seed"}
_REQUIRED_SETTING = ("pos_threshold", "neg_threshold", "refractory_us",
                     "fov_deg")


def parse_setting(spec: str, name: str = "custom") -> SensorConfig:
  """A sensor setting written on a command line -> a validated config.

  Args:
    spec: a paper configuration name ("base", "e3", "E_base") or
      comma-separated `key=value` pairs, e.g.
      "th_p=0.4,th_n=0.7,refractory_us=3000,fov=90": th_p / th_n the ON /
      OFF contrast thresholds (log-intensity units), refractory_us the
      refractory period (us), fov the horizontal field of view (degrees),
      all four required; optional log_eps, sigma_pos, sigma_neg, noise_seed.
      The `SensorConfig` field names (pos_threshold, ...) work as keys too.
    name: the config's name when `spec` is key=value pairs.

  Returns:
    The `SensorConfig` (validated by its constructor).

  Raises:
    ValueError: an unknown, repeated or missing key, a value that is not a
      number, or a value out of range (the constructor's message).
  """
  spec = spec.strip()
  if "=" not in spec:
    return get(spec)
  fields = {f.name for f in dataclasses.fields(SensorConfig)} - {"name"}
  values: dict = {}
  for item in spec.split(","):
    key, sep, raw = item.partition("=")
    key = key.strip()
    field = SETTING_KEYS.get(key, key if key in fields else None)
    if not sep or field is None:
      raise ValueError(
          f"sensor setting {spec!r}: {item.strip()!r} is not key=value with "
          f"a key of {', '.join(SETTING_KEYS)}")
    if field in values:
      raise ValueError(f"sensor setting {spec!r}: {key} given twice")
    try:
      values[field] = (int(raw) if field == "noise_seed" else float(raw))
    except ValueError:
      raise ValueError(f"sensor setting {spec!r}: {key}={raw.strip()!r} is "
                       "not a number") from None
  missing = [k for k, f in SETTING_KEYS.items()
             if f in _REQUIRED_SETTING and f not in values]
  if missing:
    raise ValueError(f"sensor setting {spec!r} lacks {', '.join(missing)} "
                     "(th_p, th_n, refractory_us and fov are required)")
  return SensorConfig(name=name, **values)


def distinct_fovs(names: Sequence[str] = ALL_CONFIGS) -> tuple[float, ...]:
  """The distinct fields of view among `names`: only these need rendering."""
  return tuple(sorted({get(n).fov_deg for n in names}))


# ---------------------------------------------------------------------------
# ml_collections pieces for configs/.


def sensor_config_dict(name: str) -> ml_collections.ConfigDict:
  """One paper configuration as a `ConfigDict` (override-able per field)."""
  return get(name).to_config_dict()


def mixture_config_dict(
    names: Sequence[str] = TRAIN_SET,
    weights: Sequence[float] | None = None,
    validate_names: bool = True) -> ml_collections.ConfigDict:
  """A sensor mixture: configuration names and their sampling weights.

  Uniform weights by default. The weights need not be normalised. Names
  are paper configurations or `RANDOMIZED`; with `validate_names=False`
  any non-empty names are accepted (real datasets, whose "configuration"
  is the recording source, e.g. "gen1").
  """
  names = tuple(names)
  if not names or not all(names):
    raise ValueError(f"a mixture needs non-empty names, got {names}")
  for n in names:
    if validate_names and n != RANDOMIZED:
      get(n)
  if weights is None:
    weights = [1.0] * len(names)
  weights = tuple(float(w) for w in weights)
  if len(weights) != len(names):
    raise ValueError(f"mixture has {len(names)} names but {len(weights)} "
                     "weights")
  if any(w < 0 for w in weights) or sum(weights) <= 0:
    raise ValueError(f"mixture weights must be >= 0 with a positive sum, got "
                     f"{weights}")
  cd = ml_collections.ConfigDict()
  cd.names = ",".join(names)
  cd.weights = ",".join(repr(w) for w in weights)
  return cd


def parse_mixture(cd: ml_collections.ConfigDict | Mapping,
                  validate_names: bool = True
                  ) -> tuple[tuple[str, ...], tuple[float, ...]]:
  """Inverse of `mixture_config_dict`: (names, normalised weights)."""
  names = tuple(s.strip() for s in str(cd["names"]).split(",") if s.strip())
  raw = str(cd["weights"]).strip()
  weights = (tuple(float(s) for s in raw.split(",")) if raw
             else (1.0,) * len(names))
  mixture_config_dict(names, weights, validate_names)  # validates
  total = sum(weights)
  return names, tuple(w / total for w in weights)
