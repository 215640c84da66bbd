"""Reading the built event dataset: random access and ordered sequences.

  ds = reader.open_split("small", "e3", "train")
  ex = ds[17]                         # one schema example (dict)
  ds.sequence_ids                     # ["evdg-small-e3-t00r00", ...]
  ds.sequence_indices(sid)            # record indices, frame order
  ds.windows(5)                       # [(sid, first record)] of 5-frame runs

  src = reader.FrameSource("small", "train", ["base", "e3"])  # for
  src.frame("e3", sid, 4)             # evdg.input_pipeline's sampler

Records are read through `tfds.data_source`-style array_record random access
(`builder.as_data_source()`); no TensorFlow is imported. The sequence index
(first record and length of each sequence) comes from the dataset metadata
written by the builder, and is checked against the records at open time.
"""

from __future__ import annotations

import os
from typing import Any, Sequence

import numpy as np

from data_pipeline import generate
from data_pipeline import presets as presets_lib
from data_pipeline import schema
from evdg import sensors as sensors_lib


class DatasetNotBuiltError(FileNotFoundError):
  """The requested (preset, config) was never built (or not completely)."""


class EventSplit:
  """One (preset, sensor config, split) of the built dataset.

  Supports `len`, `ds[i]` (a schema example dict), `ds.__getitems__(list)`,
  and ordered access by sequence. Usable as a grain `MapDataset.source`
  (`records` gives the raw TFDS records for that).
  """

  def __init__(self, preset: str, config: str, split: str,
               data_dir: str | None = None):
    """Opens a split.

    Args:
      preset: size preset name ("smoke", "small", "paper").
      config: sensor configuration name ("base", "e1", ... "e13").
      split: "train", "validation" or "test".
      data_dir: dataset root (default `generate.default_data_dir()`).

    Raises:
      ValueError: unknown preset, config or split.
      DatasetNotBuiltError: the configuration was never built; the message
        names the command that builds it.
    """
    p = presets_lib.get(preset)
    name = sensors_lib.get(config).name
    if split not in presets_lib.SPLITS:
      raise ValueError(f"unknown split {split!r}; known: "
                       f"{', '.join(presets_lib.SPLITS)}")
    data_dir = os.path.abspath(data_dir or generate.default_data_dir())
    if not generate.is_built(p.name, name, data_dir):
      raise DatasetNotBuiltError(
          f"dataset preset={p.name!r} config={name!r} is not built under "
          f"{data_dir}; build it with: "
          f"{generate.build_command(p.name, name, data_dir)}")
    from data_pipeline import evdg_dataset  # pylint: disable=g-import-not-at-top
    self._builder = evdg_dataset.EvdgDataset(
        config=evdg_dataset.builder_config_name(p.name, name),
        data_dir=data_dir, file_format="array_record")
    self.records = self._builder.as_data_source(split=split)
    self.preset, self.config, self.split = p.name, name, split
    meta = self._builder.info.metadata
    if meta is None or "sequences" not in meta:
      raise DatasetNotBuiltError(
          f"{self._builder.data_dir} has no sequence index; rebuild with: "
          f"{generate.build_command(p.name, name, data_dir)}")
    self._seqs: dict[str, tuple[int, int]] = {
        sid: (int(start), int(n)) for sid, start, n in meta["sequences"][split]}
    total = sum(n for _, n in self._seqs.values())
    if total != len(self.records):
      raise ValueError(f"{self._builder.data_dir}: the sequence index covers "
                       f"{total} records, the split has {len(self.records)}")
    self._check_order()

  def _check_order(self):
    # Cheap sanity check of the index: first and last frame of each sequence.
    for sid, (start, n) in self._seqs.items():
      for i, fi in ((start, 0), (start + n - 1, n - 1)):
        rec = self.records[i]
        got = (_text(rec["sequence_id"]), int(rec["frame_index"]))
        if got != (sid, fi):
          raise ValueError(f"record {i} of {self.split} is {got}, the index "
                           f"says {(sid, fi)}")

  def __len__(self) -> int:
    return len(self.records)

  def __getitem__(self, i: int) -> dict[str, Any]:
    """The i-th example (schema dict; see data_pipeline/schema.py)."""
    if not -len(self) <= i < len(self):
      raise IndexError(f"index {i} out of range for {len(self)} examples")
    return schema.from_record(self.records[int(i) % len(self)])

  def __getitems__(self, idx: Sequence[int]) -> list[dict[str, Any]]:
    return [schema.from_record(r)
            for r in self.records.__getitems__([int(i) for i in idx])]

  @property
  def sequence_ids(self) -> list[str]:
    """Sequence ids in storage order (town, then route)."""
    return list(self._seqs)

  def num_frames(self, sequence_id: str) -> int:
    return self._span(sequence_id)[1]

  def sequence_indices(self, sequence_id: str) -> np.ndarray:
    """Record indices of a sequence's frames, frame order (int64 [F])."""
    start, n = self._span(sequence_id)
    return np.arange(start, start + n, dtype=np.int64)

  def frame(self, sequence_id: str, index: int) -> dict[str, Any]:
    """Frame `index` (0-based label frame) of a sequence."""
    start, n = self._span(sequence_id)
    if not 0 <= index < n:
      raise IndexError(f"frame {index} out of range: {sequence_id} has {n}")
    return self[start + index]

  def windows(self, length: int, stride: int = 1) -> list[tuple[str, int]]:
    """All runs of `length` consecutive frames: (sequence id, first record).

    Args:
      length: L, frames per run (>= 1).
      stride: step between run starts within a sequence (>= 1).
    """
    if length < 1 or stride < 1:
      raise ValueError(f"length and stride must be >= 1, got {length}, "
                       f"{stride}")
    out = []
    for sid, (start, n) in self._seqs.items():
      out += [(sid, start + k) for k in range(0, n - length + 1, stride)]
    return out

  def _span(self, sequence_id):
    if sequence_id not in self._seqs:
      raise KeyError(f"no sequence {sequence_id!r} in {self.preset}/"
                     f"{self.config}/{self.split}")
    return self._seqs[sequence_id]


def _text(v) -> str:
  return v.decode() if isinstance(v, bytes) else str(v)


def open_split(preset: str, config: str, split: str,
               data_dir: str | None = None) -> EventSplit:
  """Opens one (preset, config, split); see `EventSplit`."""
  return EventSplit(preset, config, split, data_dir)


class FrameSource:
  """One split over several configurations, as `evdg.input_pipeline` wants.

  Implements `configs()`, `sequences(config)`, `num_frames(config, sid)` and
  `frame(config, sid, index)`.
  """

  def __init__(self, preset: str, split: str, configs: Sequence[str],
               data_dir: str | None = None):
    """Args:
      preset: size preset name.
      split: split name.
      configs: sensor configuration names (each must be built).
      data_dir: dataset root.
    """
    self._splits = {}
    for c in configs:
      s = EventSplit(preset, c, split, data_dir)
      self._splits[s.config] = s

  def configs(self) -> list[str]:
    return list(self._splits)

  def split(self, config: str) -> EventSplit:
    if config not in self._splits:
      raise ValueError(f"configuration {config!r} not opened; have "
                       f"{', '.join(self._splits)}")
    return self._splits[config]

  def sequences(self, config: str) -> list[str]:
    return self.split(config).sequence_ids

  def num_frames(self, config: str, sequence_id: str) -> int:
    return self.split(config).num_frames(sequence_id)

  def frame(self, config: str, sequence_id: str, index: int) -> dict:
    return self.split(config).frame(sequence_id, index)
