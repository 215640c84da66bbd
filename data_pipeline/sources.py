"""Where the frames come from: the data sources, keyed by `config.data.source`.

  data = sources.from_config(config)       # an input_pipeline.Dataset
  sources.ensure(data, config, needs)      # build what is missing
  train.train_and_evaluate(config, workdir, data)

The entry points (`evdg.main`, `python -m evdg.evaluate`) pick the source
here and hand it to the trainer or the evaluation, which only see the
`input_pipeline.Dataset` protocol. A new source is a class here and an
entry in `SOURCES`; nothing in `evdg` changes.

  synthetic  the procedural dataset of `data.preset` under `data.data_dir`
             ($EVDG_DATA_DIR or <repo>/data), built by
             `data_pipeline.generate` (the entry points build a missing
             configuration, or the missing splits of one, first when
             `data.build_if_missing`: a training run only the splits it
             reads, `run_needs`).
  npz        converted recordings, `<data.npz_dir>/<split>/*.npz` as written
             by `python -m data_pipeline.prophesee`; their configuration
             names are the recording sources of the mixture (e.g. gen1).
  rvt        RVT's preprocessed Gen1 / 1 Mpx data under `data.rvt_dir`
             (train/ val/ test/ of sequence folders): ready stacked
             histograms of `data.rvt_repr`, not events
             (`data_pipeline.rvt_source`); the mixture names the dataset,
             gen1 or 1mpx.
"""

from __future__ import annotations

import pathlib
from typing import Callable, Mapping, Sequence, Union

import numpy as np

from data_pipeline import layout
from data_pipeline import presets as presets_lib
from evdg.core import errors
from evdg.training import config_check

# JAX-side modules (evdg.data.input_pipeline, evdg.training.checkpoint) are
# imported where they are used: validating a command line stays a fraction of a
# second.

# What a caller needs built: configuration names (every split) or
# {name: the splits it needs}.
Needs = Union[Sequence[str], Mapping[str, Sequence[str]]]


class SyntheticDataset:
  """The generated dataset of one size preset (`data.source='synthetic'`)."""

  names_are_sensors = True

  def __init__(self, preset: str, data_dir: str | None = None,
               cache_mb: float = 0.0):
    """Args:
      preset: size preset name.
      data_dir: dataset root (default `layout.default_data_dir()`).
      cache_mb: per opened split, the memory budget for decoded frames
        (MiB; `reader.FrameSource`).
    """
    self.preset = presets_lib.get(preset)
    self.data_dir = data_dir or layout.default_data_dir()
    self.cache_mb = cache_mb

  @classmethod
  def from_config(cls, config) -> "SyntheticDataset":
    """The dataset of `config.data`; a `randomized_source.RandomizedDataset`
    when the mixture names "randomized" (configs/randomized.py)."""
    if _randomized(config):
      from data_pipeline import randomized_source  # pylint: disable=g-import-not-at-top
      return randomized_source.RandomizedDataset.from_config(
          config, cls(config.data.preset, config.data.data_dir or None))
    return cls(config.data.preset, config.data.data_dir or None,
               cache_mb=config.data.get("cache_mb", 0.0))

  @staticmethod
  def problems(config) -> list[str]:
    out = []
    if config.data.preset not in presets_lib.PRESETS:
      out.append(f"data.preset={config.data.preset!r} must be one of "
                 f"{', '.join(presets_lib.PRESETS)}")
    if _randomized(config):
      from data_pipeline import randomized_source  # pylint: disable=g-import-not-at-top
      out.extend(randomized_source.RandomizedDataset.problems(config))
    return out

  def frame_size(self) -> tuple[int, int]:
    return self.preset.height, self.preset.width

  def window_us(self) -> int:
    """The preset's event window (microseconds)."""
    return self.preset.window_us

  def split(self, split: str, names: Sequence[str]):
    from data_pipeline import reader  # pylint: disable=g-import-not-at-top
    return reader.FrameSource(self.preset.name, split, names, self.data_dir,
                              cache_mb=self.cache_mb)

  def missing(self, names: Needs) -> dict[str, tuple[str, ...]]:
    """What of `names` is not built yet.

    Args:
      names: configuration names (each needs every split) or {name: the
        splits it needs} (`layout.split_needs`, `merge_needs`).

    Returns:
      {name: its needed splits} for each configuration that lacks one of
      them (built without it by `generate --splits`, or not built at all).
    """
    needs = _needs(names)
    return {n: want for n, want in needs.items()
            if not layout.is_built(self.preset.name, n, self.data_dir, want)}

  def build(self, names: Needs, *, progress: bool = True,
            workers: int = 1) -> None:
    """Builds `names` (as in `missing`); a configuration built with fewer
    splits is rebuilt with the union (`generate.run`)."""
    from data_pipeline import generate  # pylint: disable=g-import-not-at-top
    generate.run(self.preset.name, _needs(names), self.data_dir,
                 progress=progress, workers=workers)

  def build_command(self, names: Needs) -> str:
    """The shell command(s) that build `names` (as in `missing`)."""
    return layout.build_commands(self.preset.name, _needs(names))


def _randomized(config) -> bool:
  """Whether the run's mixture names `sensors.RANDOMIZED`."""
  from evdg.core import sensors  # pylint: disable=g-import-not-at-top
  names = str(config.get("mixture", {}).get("names", ""))
  return sensors.RANDOMIZED in (n.strip() for n in names.split(","))


def _needs(names: Needs) -> dict[str, tuple[str, ...]]:
  """`layout.split_needs` of names (a repeated name counts once) or of a
  {name: splits} mapping."""
  if isinstance(names, Mapping):
    return layout.split_needs(names)
  return layout.split_needs(list(dict.fromkeys(names)))


class NpzDataset:
  """Converted recordings (`data.source='npz'`), loaded whole into memory."""

  names_are_sensors = False

  def __init__(self, npz_dir: str):
    self.root = pathlib.Path(npz_dir)

  @classmethod
  def from_config(cls, config) -> "NpzDataset":
    return cls(config.data.npz_dir)

  @staticmethod
  def problems(config) -> list[str]:
    if not config.data.get("npz_dir", ""):
      return ["data.npz_dir must name the converted recordings when "
              "data.source=npz"]
    return []

  def _files(self, split: str) -> list[pathlib.Path]:
    sub = {"validation": ("validation", "val")}.get(split, (split,))
    files = sorted(f for s in sub for f in (self.root / s).glob("*.npz"))
    if not files:
      raise FileNotFoundError(
          f"no converted sequences in {self.root}/{'|'.join(sub)}/*.npz; "
          "convert recordings with python -m data_pipeline.prophesee "
          f"--src ... --out {self.root} --dataset gen1|gen4")
    return files

  def _first(self, keys: Sequence[str]) -> list[np.ndarray]:
    """Arrays `keys` of the first converted sequence."""
    files = [f for s in ("train", "validation", "test")
             for f in sorted((self.root / s).glob("*.npz"))]
    path = files[0] if files else self._files("train")[0]
    try:
      with np.load(path, allow_pickle=False) as z:
        return [z[k] for k in keys]
    except (OSError, ValueError, KeyError) as e:
      raise errors.DataFileError(
          f"{path}: not a readable converted sequence ({errors.brief(e)}); "
          "convert the recording again with python -m "
          "data_pipeline.prophesee") from e

  def frame_size(self) -> tuple[int, int]:
    h, w = self._first(("height", "width"))
    return int(h), int(w)

  def window_us(self) -> int:
    """The event window of the converted examples (their first one)."""
    t0, t1 = self._first(("t_start_us", "t_end_us"))
    return int(t1[0] - t0[0])

  def split(self, split: str, names: Sequence[str]):
    from data_pipeline import prophesee  # pylint: disable=g-import-not-at-top
    from evdg.data import input_pipeline  # pylint: disable=g-import-not-at-top
    examples = [ex for f in self._files(split)
                for ex in prophesee.read_sequence_npz(f)[0]]
    return input_pipeline.InMemorySource(
        [ex for ex in examples if ex["config"] in names])

  def missing(self, names: Needs) -> dict[str, tuple[str, ...]]:
    del names  # recordings are converted, not built
    return {}


class RVTDataset:
  """RVT's preprocessed data (`data.source='rvt'`): histograms given, one
  example per label frame, h5 files read per frame."""

  names_are_sensors = False

  def __init__(self, rvt_dir: str, repr_name: str, n_bins: int,
               size: tuple[int, int] | None = None,
               num_classes: int | None = None):
    """Args:
      rvt_dir: the folder holding train/ val/ test/.
      repr_name: the representation folder (`data.rvt_repr`).
      n_bins: `data.n_bins`, checked against the files.
      size: the trained input size, when evaluating a workdir.
      num_classes: `model.num_classes`, checked against the labels.
    """
    self.root = pathlib.Path(rvt_dir)
    self.repr_name, self.n_bins = repr_name, n_bins
    self.size, self.num_classes = size, num_classes

  @classmethod
  def from_config(cls, config) -> "RVTDataset":
    d = config.data
    # A workdir's config.json records the trained input size.
    size = (d.height, d.width) if "height" in d and "width" in d else None
    return cls(d.rvt_dir, d.rvt_repr, d.n_bins, size,
               config.model.get("num_classes"))

  @staticmethod
  def problems(config) -> list[str]:
    from data_pipeline import rvt_source  # pylint: disable=g-import-not-at-top
    return rvt_source.problems(config)

  def frame_size(self) -> tuple[int, int]:
    from data_pipeline import rvt_source  # pylint: disable=g-import-not-at-top
    return rvt_source.frame_size(self.root, self.repr_name)

  def window_us(self) -> int:
    """The representation's window, its `dt` (microseconds)."""
    from data_pipeline import rvt_source  # pylint: disable=g-import-not-at-top
    return rvt_source.parse_repr(self.repr_name)[0] * 1000

  def split(self, split: str, names: Sequence[str]):
    from data_pipeline import rvt_source  # pylint: disable=g-import-not-at-top
    if len(names) != 1:
      raise ValueError(f"an RVT dataset has one name, got {list(names)}")
    return rvt_source.RVTSplit(
        rvt_source.sequence_dirs(self.root, split), names[0],
        repr_name=self.repr_name, n_bins=self.n_bins, size=self.size,
        num_classes=self.num_classes)

  def missing(self, names: Needs) -> dict[str, tuple[str, ...]]:
    del names  # preprocessed by RVT's scripts, not built here
    return {}


SOURCES = {"synthetic": SyntheticDataset, "npz": NpzDataset,
           "rvt": RVTDataset}


def _kind(config):
  source = config.data.source
  if source not in SOURCES:
    raise errors.ConfigError(
        f"invalid config: data.source={source!r} must be one of "
        f"{', '.join(SOURCES)} (fix the --config.* overrides or the config "
        "file)")
  return SOURCES[source]


def validate(config) -> None:
  """`config_check.validate` plus the data source's own checks, as one
  ConfigError listing every problem."""
  kind = _kind(config)
  config_check.validate(config, sensor_names=kind.names_are_sensors,
                        extra=kind.problems(config))


def from_config(config):
  """The dataset `config.data` names (an `input_pipeline.Dataset`)."""
  return _kind(config).from_config(config)


def ensure(data, config, names: Needs,
           log: Callable[..., object] = print) -> None:
  """Builds what `names` needs that is missing (`data.build_if_missing`,
  with `data.build_workers` processes) or, when building is off, raises
  `reader.DatasetNotBuiltError` with the command that builds it.

  Args:
    data: the data source (`from_config`).
    config: the run's config (`data.build_if_missing`, `progress`).
    names: configuration names, each needing every split, or {name: the
      splits it needs} (`run_needs` for a training run; an evaluation asks
      for its one split). A configuration built without a needed split is
      rebuilt with the union of its splits and the needed ones.
    log: progress lines.

  A killed build resumes where it stopped.
  """
  missing = data.missing(names)
  if not missing:
    return
  what = _needs_text(missing)
  if not config.data.build_if_missing:
    from data_pipeline import reader  # pylint: disable=g-import-not-at-top
    raise reader.DatasetNotBuiltError(
        f"dataset {config.data.preset!r} lacks {what}; build it with "
        f"{data.build_command(missing)}")
  log(f"Building dataset {config.data.preset!r} for {what} in "
      f"{data.data_dir} ...")
  data.build(missing, progress=config.progress,
             workers=int(config.data.get("build_workers", 1)))


def _needs_text(needs: Mapping[str, Sequence[str]]) -> str:
  """"base, e1 (all splits); e2 (test)": configurations grouped by the
  splits they need."""
  groups: dict[tuple[str, ...], list[str]] = {}
  for name, splits in needs.items():
    groups.setdefault(tuple(splits), []).append(name)
  return "; ".join(
      f"{', '.join(names)} "
      f"({'all splits' if s == presets_lib.SPLITS else ', '.join(s)})"
      for s, names in groups.items())


# The splits a training run reads: the mixture trains on train and is
# validated (val/AP, the `best` checkpoint) on validation.
TRAIN_SPLITS: tuple[str, ...] = ("train", "validation")


def run_needs(config, mixture: Sequence[str],
              evaluated: Sequence[str]) -> dict[str, tuple[str, ...]]:
  """The splits a training run (`evdg.main`) needs of each configuration.

  Args:
    config: the run's config (`eval.split`, default test).
    mixture: the configurations it trains on.
    evaluated: the configurations its final evaluation covers
      (`evaluation.config_names`).

  Returns:
    {name: splits}: train and validation of the mixture, `eval.split` of
    the evaluated configurations (the union for one in both; nothing for
    them when `eval.at_end` is off: the run never reads that split). On
    `small`, the default run's 7 evaluation-only configurations then need
    no train and validation scenes: 42 % less to render and simulate.
  """
  split = config.eval.get("split", "test")
  evaluated = evaluated if config.eval.get("at_end", True) else ()
  return layout.merge_needs({n: TRAIN_SPLITS for n in mixture},
                            {n: (split,) for n in evaluated})


def trained_input_size(workdir) -> tuple[int, int]:
  """(height, width) a run trained at: its `config.json`'s, or for runs
  that did not save it their data source's. Reads no checkpoint."""
  from evdg.training import checkpoint as ckpt_lib  # pylint: disable=g-import-not-at-top
  config = ckpt_lib.load_config(workdir)
  size = ckpt_lib.input_size(config)
  return tuple(size) if size is not None else from_config(config).frame_size()


def load_trained(workdir, which: str | int = "best"):
  """`checkpoint.load_trained`, with the input size of runs that did not
  save it taken from their data source. Returns the same tuple."""
  from evdg.training import checkpoint as ckpt_lib  # pylint: disable=g-import-not-at-top
  return ckpt_lib.load_trained(workdir, which,
                               frame_size=trained_input_size(workdir))


def load_for_window(workdir, which: str | int, window_us: int):
  """`load_trained`, the detector rebuilt for event windows of `window_us`.

  The trained window is the run's data source's (`window_us()`: the
  preset's, or the converted recordings'); an S5 backbone gets
  `step_scale` x window_us / trained window (`evdg.applications.recording`), an
  LSTM one is unchanged.

  Returns:
    (config, model, variables, step, (height, width), trained_window_us).
  """
  from evdg.applications import recording  # pylint: disable=g-import-not-at-top
  config, _, variables, step, size = load_trained(workdir, which)
  trained_us = int(from_config(config).window_us())
  model = recording.step_scaled_model(config.model,
                                      int(window_us) / trained_us)
  return config, model, variables, step, size, trained_us
