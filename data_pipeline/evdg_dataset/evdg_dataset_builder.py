"""The TFDS builder: one builder config per (size preset, sensor config).

Layout decision: a builder config is named `<preset>_<sensor>` (e.g.
`small_e3`, 4 presets x 14 sensors = 56 configs), each with the splits
`train`, `validation` and `test`, or the subset it was built with
(`build_splits`: `generate --splits`; its dataset_info lists them). Reading
one configuration's split therefore opens exactly one array_record file; building one configuration never touches
another's files, so `generate --configs=e3` can add a configuration to a preset
later, and a configuration is complete exactly when TFDS has finalised its
directory (TFDS writes into an `.incomplete` directory and renames it).

The builder does no rendering itself: `data_pipeline.generate` renders and
simulates each sequence into per-sequence raw shards (resumable, atomic), then
calls `download_and_prepare` here, which packs the finished shards of one
configuration into array_record, in sequence order (shuffling disabled).
The record index of each sequence (first record, length) is stored in the
dataset metadata, so readers get ordered access without scanning.

On disk: `<data_dir>/evdg_dataset/<preset>_<sensor>/<version>/
evdg_dataset-<split>.array_record-0000X-of-0000N` (`data_pipeline.layout`
owns the paths, the names and the raw shard format).

Versioning. `fine_labels` (the unmerged car/bus/truck class) was added to the
features without a version bump: it is purely additive, and a bump would make
every dataset built before it read as unbuilt (and be regenerated). A
configuration built before the field keeps its own `features.json` without
it; the builder then decodes with that older feature set, and
`schema.from_record` fills `fine_labels` with -1 (unknown). New builds always
store it.
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib

import numpy as np
import tensorflow_datasets as tfds

from data_pipeline import layout
from data_pipeline import presets as presets_lib
from data_pipeline import schema
from evdg.core import errors
from evdg.core import sensors as sensors_lib

BUILDER_NAME = layout.BUILDER_NAME
builder_config_name = layout.builder_config_name


@dataclasses.dataclass(kw_only=True)
class EvdgConfig(tfds.core.BuilderConfig):
  """A builder config: a size preset and one sensor configuration."""
  preset: str = "small"
  sensor: str = "base"


def _all_configs() -> list[EvdgConfig]:
  out = []
  for p in presets_lib.PRESETS.values():
    for s in sensors_lib.ALL_CONFIGS:
      sc = sensors_lib.get(s)
      out.append(EvdgConfig(
          name=builder_config_name(p.name, s), preset=p.name, sensor=s,
          description=(
              f"preset {p.name} ({p.height}x{p.width}, "
              f"{p.num_sequences()} sequences x {p.duration_s} s), sensor "
              f"{s}: C+={sc.pos_threshold} C-={sc.neg_threshold} "
              f"T_r={sc.refractory_us} us FoV={sc.fov_deg} deg")))
  return out


def features(fine_labels: bool = True) -> tfds.features.FeaturesDict:
  """The on-disk features: `schema.to_record`'s flat record.

  Event columns are raw little-endian bytes (`Encoding.BYTES`): decoding is a
  `np.frombuffer`, where a protobuf int list would be parsed value by value.

  Args:
    fine_labels: include the int32 [M] `fine_labels` feature (False only to
      read configurations built before it existed).
  """
  enc = tfds.features.Encoding.BYTES
  t = tfds.features.Tensor
  s = tfds.features.Scalar
  spec = {
      "events_t": t(shape=(None,), dtype=np.int64, encoding=enc),
      "events_x": t(shape=(None,), dtype=np.uint16, encoding=enc),
      "events_y": t(shape=(None,), dtype=np.uint16, encoding=enc),
      "events_p": t(shape=(None,), dtype=np.uint8, encoding=enc),
      "boxes": t(shape=(None, 4), dtype=np.float32),
      "labels": t(shape=(None,), dtype=np.int32),
      "track_ids": t(shape=(None,), dtype=np.int32),
      "config": tfds.features.Text(),
      "town": s(dtype=np.int32),
      "route": s(dtype=np.int32),
      "sequence_id": tfds.features.Text(),
      "frame_index": s(dtype=np.int32),
      "t_start_us": s(dtype=np.int64),
      "t_end_us": s(dtype=np.int64),
      "height": s(dtype=np.int32),
      "width": s(dtype=np.int32),
  }
  if fine_labels:
    spec["fine_labels"] = t(shape=(None,), dtype=np.int32)
  return tfds.features.FeaturesDict(spec)


def _stored_feature_names(version_dir, fix: str = "") -> set[str] | None:
  """Top-level feature names of a built configuration, None if not built.

  Raises:
    DataFileError: features.json is damaged; the message names it and
      appends `fix` (the rebuild command).
  """
  path = os.path.join(os.fspath(version_dir), "features.json")
  if not os.path.isfile(path):
    return None
  try:
    with open(path) as f:
      cfg = json.load(f)
    return set(cfg["featuresDict"]["features"])
  except (OSError, ValueError, KeyError, TypeError) as e:
    raise errors.DataFileError(
        f"{path}: unreadable feature spec ({errors.brief(e)}); rebuild the "
        f"configuration{': ' + fix if fix else ''}") from e


class EvdgDataset(tfds.core.GeneratorBasedBuilder):
  """Procedural driving sequences seen by 14 DVS configurations."""

  VERSION = tfds.core.Version(layout.DATASET_VERSION)
  RELEASE_NOTES = {
      "1.0.0": "Procedural world, CARLA-semantics DVS.",
      "1.1.0": "small preset: 4 training towns whose weathers cover the "
               "test weathers, 2 test towns, 3 s sequences.",
      "1.2.0": "Log-normal surface grain and darker windows/sills: event "
               "densities of real driving data (~0.1 events per pixel per "
               "50 ms at E_base instead of ~0.01).",
      "1.3.0": "small preset: 8 training towns (from 4).",
      "1.4.0": "Parked cars along the kerbs of most towns; small preset: "
               "all 9 training towns x 2 routes, 2 validation towns, 2 test "
               "towns x 2 routes, 1.5 s sequences.",
      "1.5.0": "Vehicles visible and salient in the events (world 4): the "
               "small preset simulates a 2x finer sensor (360x640) and bins "
               "its events by 2, renders at 100 Hz, the camera response "
               "has no tone-mapping shoulder, and ground, facade and "
               "foliage grain are weaker than the vehicles' contrast.",
      "1.6.0": "A standing camera watching traffic: the small preset's ego "
               "stands and no cars are parked, 90x160 on a 360x640 sensor "
               "(events binned by 4), 76 scenes of 0.5 s (52 / 12 / 12); "
               "the 1.5.0 preset is kept as small_driving.",
      "1.7.0": "small preset: 108 training scenes (the first 12 clear "
               "route seeds of each training town, from 52); validation "
               "and test scenes unchanged.",
      "1.8.0": "small preset: 48 test scenes (the first 24 clear route "
               "seeds of each test town, from 12, which they include); "
               "training and validation scenes unchanged.",
  }
  BUILDER_CONFIGS = _all_configs()
  DEFAULT_CONFIG_NAME = builder_config_name(presets_lib.DEFAULT_PRESET,
                                            "base")

  def __init__(self, *, raw_dir: str | os.PathLike | None = None,
               build_splits: tuple[str, ...] = presets_lib.SPLITS,
               **kwargs):
    """Args:
      raw_dir: root of the raw per-sequence shards written by
        `data_pipeline.generate` (needed to build, not to read).
      build_splits: the splits to pack when building (default all three);
        each is packed exactly as in a full build. Ignored when reading.
      **kwargs: `tfds.core.GeneratorBasedBuilder` arguments (`config`,
        `data_dir`, `file_format`, ...).
    """
    self._raw_dir = raw_dir
    self._build_splits = presets_lib.parse_splits(build_splits)
    super().__init__(**kwargs)

  def _info(self) -> tfds.core.DatasetInfo:
    # Decode a configuration built before `fine_labels` with the features it
    # was built with, rather than rely on how TFDS decodes a missing key
    # (today: None).
    cfg = self.builder_config
    # data_dir is <root>/evdg_dataset/<preset>_<sensor>/<version>.
    root = pathlib.Path(os.fspath(self.data_dir)).parents[2]
    stored = _stored_feature_names(self.data_dir, layout.rebuild_command(
        cfg.preset, cfg.sensor, str(root)))
    return self.dataset_info_from_configs(
        features=features(fine_labels=stored is None
                          or "fine_labels" in stored),
        disable_shuffling=True,  # keep sequences contiguous and in order
        metadata=tfds.core.MetadataDict(),
        homepage="https://github.com/evdg",
    )

  def _split_generators(self, dl_manager):
    del dl_manager  # nothing to download: the raw shards are local
    if self._raw_dir is None:
      raise ValueError("EvdgDataset needs raw_dir to build; build with "
                       "`python -m data_pipeline.generate`")
    preset = presets_lib.get(self.builder_config.preset)
    sensor = self.builder_config.sensor
    shards, index = {}, {}
    # A split's records and index depend on that split's shards alone, so
    # a subset packs each split as a full build does.
    for split in self._build_splits:
      paths = []
      start = 0
      index[split] = []
      for town, route in preset.sequences(split):
        path = layout.shard_path(self._raw_dir, preset.name, sensor, split,
                                 town, route)
        if not os.path.exists(path):
          cmd = layout.build_command(preset.name, sensor,
                                     splits=self._build_splits)
          raise FileNotFoundError(
              f"raw shard {path} is missing: run `{cmd}` first")
        paths.append(path)
        n = preset.frames_per_sequence
        index[split].append(
            [layout.sequence_id(preset.name, sensor, town, route), start,
             n])
        start += n
      shards[split] = paths
    # Saved to metadata.json with the dataset info once the build succeeds.
    self.info.metadata["sequences"] = index
    self.info.metadata["preset"] = preset.name
    self.info.metadata["sensor"] = sensors_lib.get(sensor).to_dict()
    return {split: self._generate_examples(paths)
            for split, paths in shards.items()}

  def _generate_examples(self, paths):
    for si, path in enumerate(paths):
      for ex in layout.read_shard(path):
        # Zero-padded keys sort in generation order (shuffling is disabled).
        yield f"{si:06d}_{ex['frame_index']:06d}", schema.to_record(ex)
