"""Start-up checks of a training config, before anything is written.

`python -m evdg.main` runs them before it creates the workdir:

* `diagnose_argv(argv)`: why the command line's config cannot be loaded,
  as one line: a missing config file, a `get_config` argument it rejects,
  or a `--config.<key>` override naming no field (with the closest field,
  by `difflib`). ml_collections raises a chained traceback or an
  AttributeError for these, from inside flag parsing.
* `validate(config)`: the types and ranges of the data / mixture / train /
  optim / augment / loss / eval fields. `--config.train.steps=-5` used to
  train nothing and then fail at evaluation with "no checkpoints"; now it
  is refused before the first step, with every bad field in one message.
  The data source's own checks (a known preset, a recordings folder) come
  in through `extra` from `data_pipeline.sources.validate`.

Only fields this module knows are checked; fields it does not know (new
ones, the model block, which `evdg.models` validates when it builds) pass.
Both functions raise or return `ConfigError` messages and never import
JAX, so a bad command line fails in a fraction of a second.
"""

from __future__ import annotations

import difflib
import importlib.util
import math
import os
from typing import Any, Callable, Iterable, Sequence

import ml_collections

from evdg.core import errors
from evdg.training import codesign_config

ConfigError = errors.ConfigError

# ---------------------------------------------------------------------------
# Field rules: each returns None when the value is fine, else what it must
# be (completing "<key>=<value> must be ...").

Rule = Callable[[Any], "str | None"]


def _is_int(v) -> bool:
  return isinstance(v, int) and not isinstance(v, bool)


def _is_real(v) -> bool:
  return (isinstance(v, (int, float)) and not isinstance(v, bool)
          and math.isfinite(v))


def integer(lo: int | None = None, hi: int | None = None) -> Rule:
  """An int (not a bool) in [lo, hi]."""
  def rule(v):
    if _is_int(v) and (lo is None or v >= lo) and (hi is None or v <= hi):
      return None
    if lo is not None and hi is not None:
      return f"an int in [{lo}, {hi}]"
    return f"an int >= {lo}" if lo is not None else "an int"
  return rule


def real(lo: float | None = None, hi: float | None = None, *,
         lo_open: bool = False, hi_open: bool = False) -> Rule:
  """A finite number in the interval [lo, hi] (open ends as given)."""
  def rule(v):
    ok = _is_real(v)
    if ok and lo is not None:
      ok = v > lo if lo_open else v >= lo
    if ok and hi is not None:
      ok = v < hi if hi_open else v <= hi
    if ok:
      return None
    left = "(" if lo_open else "["
    right = ")" if hi_open else "]"
    if lo is not None and hi is not None:
      return f"a number in {left}{lo}, {hi}{right}"
    if lo is not None:
      return f"a number {'>' if lo_open else '>='} {lo}"
    return "a finite number"
  return rule


def boolean(v) -> str | None:
  return None if isinstance(v, bool) else "true or false"


def text(v) -> str | None:
  return None if isinstance(v, str) else "a string"


def one_of(*options: str) -> Rule:
  def rule(v):
    return None if v in options else f"one of {', '.join(options)}"
  return rule


def _checkpoint(v) -> str | None:
  if v in ("best", "last", "latest") or _is_int(v) and v >= 0:
    return None
  if isinstance(v, str) and v.isdigit():
    return None
  return "best, last or a step number"


def _positions(v) -> str | None:
  """Sequence positions such as '', '0', '0,3' or '0-2'."""
  if not isinstance(v, str):
    return "a string of sequence positions such as '0', '0,3' or '0-2'"
  from evdg.data import input_pipeline  # pylint: disable=g-import-not-at-top
  try:
    input_pipeline.parse_positions(v)
  except ValueError:
    return "a string of sequence positions such as '0', '0,3' or '0-2'"
  return None


def _band(v) -> str | None:
  try:
    lo, hi = v
  except (TypeError, ValueError):
    return "a pair (lo, hi) of rad/step"
  if _is_real(lo) and _is_real(hi) and 0 <= lo < hi:
    return None
  return "a pair (lo, hi) with 0 <= lo < hi"


_PROB = real(0.0, 1.0)
_AUGMENT = {
    "enabled": boolean, "prob_hflip": _PROB, "prob_zoom": _PROB,
    "zoom_in_weight": real(0.0), "zoom_out_weight": real(0.0),
    "zoom_in_min": real(1.0), "zoom_in_max": real(1.0),
    "zoom_out_min": real(1.0), "zoom_out_max": real(1.0),
    "min_box_size": real(0.0),
}

RULES: dict[str, Rule] = {
    "name": text,
    "seed": integer(),
    "num_devices": integer(0),
    "progress": boolean,
    "log.tensorboard": boolean,
    # Which sources exist is data_pipeline.sources' business (`extra`).
    "data.source": text,
    "data.npz_dir": text,
    "data.rvt_dir": text,
    "data.rvt_repr": text,
    "data.preset": text,
    "data.data_dir": text,
    "data.build_if_missing": boolean,
    "data.n_bins": integer(1),
    "data.clip": integer(1, 255),
    "data.binning": one_of("window", "rvt"),
    "data.max_boxes": integer(1),
    "data.min_events": integer(1),
    "data.build_workers": integer(1),
    "data.cache_mb": real(0.0),
    "data.train_sequences": _positions,
    "train.batch_size": integer(1),
    "train.seq_len": integer(1),
    "train.sampling": one_of("random", "stream", "mixed"),
    "train.steps": integer(1),
    "train.log_every": integer(1),
    "train.eval_every": integer(0),
    "train.checkpoint_every": integer(1),
    "train.keep_checkpoints": integer(1),
    "train.peer_timeout_s": real(0.0, lo_open=True),
    "train.prefetch": integer(0),
    "train.compute_dtype": one_of("float32", "bfloat16"),
    "optim.lr": real(0.0, lo_open=True),
    "optim.warmup_steps": integer(0),
    "optim.div_factor": real(0.0, lo_open=True),
    "optim.final_div_factor": real(0.0, lo_open=True),
    "optim.clip_value": real(0.0),
    "optim.b1": real(0.0, 1.0, hi_open=True),
    "optim.b2": real(0.0, 1.0, hi_open=True),
    "optim.eps": real(0.0, lo_open=True),
    "optim.ema_decay": real(0.0, 1.0, hi_open=True),
    "optim.weight_decay": real(0.0),
    **{f"augment.{kind}.{k}": r for kind in ("random", "stream")
       for k, r in _AUGMENT.items()},
    "loss.h2_weight": real(0.0),
    "loss.h2_band": _band,
    "loss.l1_weight": real(0.0),
    "eval.at_end": boolean,
    "eval.checkpoint": _checkpoint,
    "eval.configs": text,
    "eval.conf_threshold": real(0.0, 1.0),
    "eval.nms_threshold": real(0.0, 1.0),
    # evdg.models.postprocess.SCORES (a test keeps the two equal).
    "eval.score": one_of("class", "obj_class"),
    "eval.max_detections": integer(1),
    "eval.seq_len": integer(1),
    "eval.batch_size": integer(1),
    # evdg.evaluation.protocol.NAMES, spelled out: validation imports no JAX
    # (a test keeps the two equal).
    "eval.protocol": one_of("gen1", "gen4", "paper", "gen1_ds2", "gen4_ds2"),
    "eval.skip_empty_frames": boolean,
    "eval.engine": one_of("pycocotools", "faster", "fast"),
    "eval.split": one_of("train", "validation", "test"),
}


def _get(config, path: str):
  """config[path] for a dotted path, or a KeyError."""
  node = config
  for part in path.split("."):
    if not hasattr(node, "keys") or part not in node:
      raise KeyError(path)
    node = node[part]
  return node


def _cross_checks(config, sensor_names: bool) -> Iterable[str]:
  """Rules between fields, and names that must resolve."""
  def has(path):
    try:
      _get(config, path)
      return True
    except KeyError:
      return False

  from evdg.core import sensors  # pylint: disable=g-import-not-at-top
  if has("mixture.names"):
    try:
      sensors.parse_mixture(config.mixture, validate_names=sensor_names)
    except (ValueError, TypeError, KeyError) as e:
      yield f"mixture: {e}"
  if sensor_names and has("eval.configs") and isinstance(
      config.eval.configs, str):
    try:
      sensors.parse_names(config.eval.configs)
    except ValueError as e:
      yield f"eval.configs={config.eval.configs!r}: {e}"
  for kind in ("random", "stream"):
    for z in ("in", "out"):
      lo, hi = f"augment.{kind}.zoom_{z}_min", f"augment.{kind}.zoom_{z}_max"
      if has(lo) and has(hi):
        a, b = _get(config, lo), _get(config, hi)
        if _is_real(a) and _is_real(b) and a > b:
          yield f"{lo}={a!r} must be <= {hi}={b!r}"


def problems(config: ml_collections.ConfigDict, *,
             sensor_names: bool = True,
             extra: Iterable[str] = ()) -> list[str]:
  """Every rule the config breaks, one short sentence each.

  Args:
    config: a training config.
    sensor_names: whether the mixture and `eval.configs` name sensor
      configurations of `evdg.core.sensors` (False for recordings).
    extra: further problems to report with these (the data source's).
  """
  out = []
  for path, rule in RULES.items():
    try:
      value = _get(config, path)
    except KeyError:
      continue  # a config without the field: not this module's business
    need = rule(value)
    if need is not None:
      out.append(f"{path}={value!r} must be {need}")
  out.extend(_cross_checks(config, sensor_names))
  out.extend(codesign_config.problems(config))
  out.extend(extra)
  return out


def validate(config: ml_collections.ConfigDict, *,
             sensor_names: bool = True, extra: Iterable[str] = ()) -> None:
  """Raises ConfigError (one line, every problem) unless the config is fine.

  Args:
    config: a training config (configs/joint.py, configs/static.py, with
      any overrides applied).
    sensor_names, extra: as in `problems`.
  """
  bad = problems(config, sensor_names=sensor_names, extra=extra)
  if bad:
    raise ConfigError(f"invalid config: {'; '.join(bad)} (fix the "
                      "--config.* overrides or the config file)")


# ---------------------------------------------------------------------------
# The command line.


def flat_keys(config, prefix: str = "") -> list[str]:
  """Every field of a (nested) ConfigDict as a dotted path."""
  out = []
  for k in config.keys():
    path = f"{prefix}{k}"
    out.append(path)
    v = config[k]
    if isinstance(v, ml_collections.ConfigDict):
      out.extend(flat_keys(v, path + "."))
  return out


def closest_key(key: str, known: Sequence[str]) -> str | None:
  """The known dotted key most like `key`, if any is close (difflib)."""
  # Compare against keys at the same depth first: 'train.stepz' should find
  # 'train.steps', not a longer path that happens to share letters.
  depth = key.count(".")
  same = [k for k in known if k.count(".") == depth]
  for pool in (same, known):
    hit = difflib.get_close_matches(key, pool, n=1, cutoff=0.6)
    if hit:
      return hit[0]
  return None


def unknown_override(config, keys: Iterable[str]) -> str | None:
  """A one-line message for the first override key that names no field."""
  known = flat_keys(config)
  for key in keys:
    try:
      _get(config, key)
    except KeyError:
      near = closest_key(key, known)
      hint = (f"; did you mean --config.{near}?" if near else
              "; see the config file for the fields")
      return f"unknown config key --config.{key}{hint}"
  return None


def config_spec(argv: Sequence[str]) -> str | None:
  """The value of --config (`path[:arg]`) in argv, if given."""
  for i, a in enumerate(argv):
    if a.startswith("--config="):
      return a[len("--config="):]
    if a == "--config" and i + 1 < len(argv):
      return argv[i + 1]
  return None


def override_keys(argv: Sequence[str]) -> list[str]:
  """The dotted keys of --config.<key>[=v] / --noconfig.<key> in argv."""
  out = []
  for a in argv:
    if a == "--":
      break
    for prefix in ("--config.", "--noconfig."):
      if a.startswith(prefix):
        out.append(a[len(prefix):].split("=", 1)[0])
  return out


def load_config(spec: str) -> ml_collections.ConfigDict:
  """Loads `path[:arg]` as config_flags does (`get_config(arg)`).

  Raises:
    ConfigError: the file is missing, or it cannot be loaded / rejects the
      argument (one line).
  """
  path, sep, arg = spec.partition(":")
  if not os.path.isfile(path):
    where = os.path.abspath(path)
    raise ConfigError(f"config file {path} not found ({where}); the configs "
                      "are configs/joint.py and configs/static.py, e.g. "
                      "--config=configs/joint.py:smoke")
  try:
    module_spec = importlib.util.spec_from_file_location(
        "evdg_checked_config", path)
    module = importlib.util.module_from_spec(module_spec)
    module_spec.loader.exec_module(module)
    return module.get_config(arg) if sep else module.get_config()
  except Exception as e:  # pylint: disable=broad-except
    # Whatever the file raises (a bad `:arg`, a syntax error), the user
    # needs its message, not the loader's traceback.
    raise ConfigError(f"--config={spec}: {errors.brief(e, 300)}") from e


def diagnose_argv(argv: Sequence[str]) -> str | None:
  """Why the command line's config does not load, as one line (or None).

  Checks, in order: the config file exists and loads with its argument,
  and every --config.<key> override names a field.
  """
  spec = config_spec(argv)
  if spec is None:
    return None
  try:
    config = load_config(spec)
  except ConfigError as e:
    return str(e)
  return unknown_override(config, override_keys(argv))
