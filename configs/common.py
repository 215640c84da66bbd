"""Shared pieces of the experiment configs: the arg parser, model, data,
training and evaluation blocks.

Each experiment file (`joint.py`, `static.py`) has `get_config(arg=None)`
where `arg` is the string after the colon of `--config=configs/joint.py:ARG`,
e.g. `backbone=ssms,smoke`. `parse_arg` turns it into typed choices.
"""

from __future__ import annotations

import ml_collections

from evdg import sensors


def parse_arg(arg: str | None, **defaults) -> ml_collections.ConfigDict:
  """Parses `"k1=v1,flag,k2=v2"` into a ConfigDict typed by `defaults`.

  A bare name sets a bool default to True. Values are converted with the type
  of their default (bool accepts true/false/1/0). Unknown keys raise, so a
  typo never silently falls back to a default.

  Args:
    arg: the config argument string, or None / "" for all defaults.
    **defaults: every accepted key with its default value.
  Returns:
    A locked-free ConfigDict of the resolved values.
  """
  out = dict(defaults)
  for item in (arg or "").split(","):
    item = item.strip()
    if not item:
      continue
    key, sep, value = item.partition("=")
    key = key.strip()
    if key not in defaults:
      raise ValueError(f"unknown config argument {key!r}; known: "
                       f"{', '.join(sorted(defaults))}")
    default = defaults[key]
    if not sep:
      if not isinstance(default, bool):
        raise ValueError(f"config argument {key!r} needs a value ({key}=...)")
      out[key] = True
    elif isinstance(default, bool):
      v = value.strip().lower()
      if v not in ("true", "false", "1", "0", "yes", "no"):
        raise ValueError(f"config argument {key}={value!r} is not a bool")
      out[key] = v in ("true", "1", "yes")
    elif default is None:
      out[key] = value
    else:
      try:
        out[key] = type(default)(value)
      except ValueError as e:
        raise ValueError(f"config argument {key}={value!r}: expected "
                         f"{type(default).__name__}") from e
  return ml_collections.ConfigDict(out)


MIXTURES = {
    # The paper's joint training set and the static baseline.
    "joint": sensors.TRAIN_SET,
    "static": ("base",),
    # Ablations of the mixture.
    "joint_no_fov": tuple(n for n in sensors.TRAIN_SET if n not in ("e7", "e9")),
    "joint_no_threshold": tuple(n for n in sensors.TRAIN_SET
                                if n not in ("e1", "e3")),
}


def mixture(name: str) -> ml_collections.ConfigDict:
  """The named sensor mixture (uniform weights) as a config block."""
  if name not in MIXTURES:
    raise ValueError(f"unknown mixture {name!r}; known: {', '.join(MIXTURES)}")
  return sensors.mixture_config_dict(MIXTURES[name])
