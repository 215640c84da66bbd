"""Reading the built event dataset: random access and ordered sequences.

  ds = reader.open_split("small", "e3", "train")
  ex = ds[17]                         # one schema example (dict)
  ds.sequence_ids                     # ["evdg-small-e3-t00r00", ...]
  ds.sequence_indices(sid)            # record indices, frame order
  ds.windows(5)                       # [(sid, first record)] of 5-frame runs

  src = reader.FrameSource("small", "train", ["base", "e3"])  # for
  src.frame("e3", sid, 4)             # evdg.data.input_pipeline's sampler

Records are read through `tfds.data_source`-style array_record random access
(`builder.as_data_source()`); no TensorFlow is imported. The sequence index
(first record and length of each sequence) comes from the dataset metadata
written by the builder, and is checked against the records at open time.

A configuration built without the split asked for (`generate --splits`)
raises `DatasetNotBuiltError` naming the command that adds it.

A damaged configuration (a truncated or overwritten array_record shard,
unreadable metadata) raises `DatasetCorruptError` at open or at the read
that meets it, naming the shard and the command that rebuilds the
configuration, instead of riegeli's "chunk header hash mismatch" without a
file name.
"""

from __future__ import annotations

import os
from typing import Any, Sequence

import numpy as np

from data_pipeline import layout
from data_pipeline import presets as presets_lib
from data_pipeline import schema
from evdg.core import errors
from evdg.core import sensors as sensors_lib


class DatasetNotBuiltError(errors.EvdgError, FileNotFoundError):
  """The requested (preset, config) was never built (or not completely)."""


class DatasetCorruptError(errors.DataFileError):
  """A built (preset, config) whose files cannot be read; the message names
  the file and the rebuild command."""


class EventSplit:
  """One (preset, sensor config, split) of the built dataset.

  Supports `len`, `ds[i]` (a schema example dict), `ds.__getitems__(list)`,
  and ordered access by sequence (`records` gives the raw TFDS records).
  """

  def __init__(self, preset: str, config: str, split: str,
               data_dir: str | None = None):
    """Opens a split.

    Args:
      preset: size preset name ("smoke", "small", "paper").
      config: sensor configuration name ("base", "e1", ... "e13").
      split: "train", "validation" or "test".
      data_dir: dataset root (default `layout.default_data_dir()`).

    Raises:
      ValueError: unknown preset, config or split.
      DatasetNotBuiltError: the configuration was never built, or was built
        without this split (`generate --splits`); the message names the
        command that builds it.
      DatasetCorruptError: it was built but its files are damaged; the
        message names the file and the command that rebuilds it.
    """
    p = presets_lib.get(preset)
    name = sensors_lib.get(config).name
    if split not in presets_lib.SPLITS:
      raise ValueError(f"unknown split {split!r}; known: "
                       f"{', '.join(presets_lib.SPLITS)}")
    data_dir = os.path.abspath(data_dir or layout.default_data_dir())
    _check_built(p.name, name, split, data_dir)
    from data_pipeline import evdg_dataset  # pylint: disable=g-import-not-at-top
    self.preset, self.config, self.split = p.name, name, split
    self.directory = layout.built_dir(p.name, name, data_dir)
    self._rebuild = layout.rebuild_command(p.name, name, data_dir)
    self._shards: list[str] = []
    self._shard_ends = np.zeros(0, np.int64)
    try:
      self._builder = evdg_dataset.EvdgDataset(
          config=evdg_dataset.builder_config_name(p.name, name),
          data_dir=data_dir, file_format="array_record")
      info = self._builder.info
      meta = info.metadata
      if split in info.splits:
        self._shards = [os.fspath(f) for f in info.splits[split].filepaths]
        self._shard_ends = np.cumsum(info.splits[split].shard_lengths)
    except errors.EvdgError:
      raise
    except Exception as e:  # pylint: disable=broad-except
      # TFDS raises JSON, protobuf and OS errors for damaged metadata.
      raise DatasetCorruptError(
          f"{self.directory}: the dataset metadata is unreadable "
          f"({errors.brief(e)}); rebuild it with: {self._rebuild}") from e
    try:
      self.records = self._builder.as_data_source(split=split)
    except Exception as e:  # pylint: disable=broad-except
      raise self._corrupt(None, e) from e
    if meta is None or "sequences" not in meta:
      raise DatasetCorruptError(
          f"{self.directory} has no sequence index; rebuild it with: "
          f"{self._rebuild}")
    self._seqs: dict[str, tuple[int, int]] = {
        sid: (int(start), int(n)) for sid, start, n in meta["sequences"][split]}
    total = sum(n for _, n in self._seqs.values())
    if total != len(self.records):
      raise DatasetCorruptError(
          f"{self.directory}: the sequence index covers {total} records, the "
          f"{split} split has {len(self.records)}; rebuild it with: "
          f"{self._rebuild}")
    self._check_order()

  def _check_order(self):
    # Cheap sanity check of the index: first and last frame of each sequence.
    for sid, (start, n) in self._seqs.items():
      for i, fi in ((start, 0), (start + n - 1, n - 1)):
        rec = self._read([i])[0]
        got = (_text(rec["sequence_id"]), int(rec["frame_index"]))
        if got != (sid, fi):
          raise DatasetCorruptError(
              f"{self._shard_of(i)}: record {i} of {self.split} is {got}, "
              f"the index says {(sid, fi)}; rebuild it with: "
              f"{self._rebuild}")

  def _shard_of(self, index: int | None) -> str:
    """The shard file holding record `index` (or the split's, if unknown)."""
    if index is not None and len(self._shards) == len(self._shard_ends) > 0:
      k = int(np.searchsorted(self._shard_ends, index, side="right"))
      return self._shards[min(k, len(self._shards) - 1)]
    if len(self._shards) == 1:
      return self._shards[0]
    return os.path.join(self.directory, f"{layout.BUILDER_NAME}-"
                        f"{self.split}.array_record-*")

  def _corrupt(self, index: int | None, e: Exception) -> DatasetCorruptError:
    return DatasetCorruptError(
        f"{self._shard_of(index)}: damaged dataset shard "
        f"({errors.brief(e)}); rebuild it with: {self._rebuild}")

  def _read(self, idx: list[int]) -> list[Any]:
    """Raw TFDS records at `idx`; a damaged shard raises DatasetCorruptError
    naming the shard of the first record that fails."""
    try:
      if len(idx) == 1:
        return [self.records[idx[0]]]
      return list(self.records.__getitems__(idx))
    except (IndexError, KeyError):
      raise
    except Exception as e:  # pylint: disable=broad-except
      # riegeli (RuntimeError: hash mismatch), TFDS decoding of a
      # truncated record (ValueError), OS errors: all mean a bad shard.
      bad = idx[0]
      for i in idx if len(idx) > 1 else ():
        try:
          self.records[i]
        except Exception:  # pylint: disable=broad-except
          bad = i
          break
      raise self._corrupt(bad, e) from e

  def __len__(self) -> int:
    return len(self.records)

  def __getitem__(self, i: int) -> dict[str, Any]:
    """The i-th example (schema dict; see data_pipeline/schema.py)."""
    if not -len(self) <= i < len(self):
      raise IndexError(f"index {i} out of range for {len(self)} examples")
    return schema.from_record(self._read([int(i) % len(self)])[0])

  def __getitems__(self, idx: Sequence[int]) -> list[dict[str, Any]]:
    return [schema.from_record(r) for r in self._read([int(i) for i in idx])]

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


def _check_built(preset: str, config: str, split: str,
                 data_dir: str) -> None:
  """Raises `DatasetNotBuiltError`, with the build command, unless
  (preset, config) is built with `split`."""
  have = layout.built_splits(preset, config, data_dir)
  if split in have:
    return
  cmd = layout.build_command(preset, config, data_dir,
                             splits=None if not have else [split])
  if not have:
    raise DatasetNotBuiltError(
        f"dataset preset={preset!r} config={config!r} is not built under "
        f"{data_dir}; build it with: {cmd}")
  union = [s for s in presets_lib.SPLITS if s in have or s == split]
  raise DatasetNotBuiltError(
      f"dataset preset={preset!r} config={config!r} under {data_dir} is "
      f"built with the {', '.join(have)} split(s) only, not {split}; build "
      f"it with: {cmd} (which rebuilds {config} with {', '.join(union)})")


def _text(v) -> str:
  return v.decode() if isinstance(v, bytes) else str(v)


def open_split(preset: str, config: str, split: str,
               data_dir: str | None = None) -> EventSplit:
  """Opens one (preset, config, split); see `EventSplit`."""
  return EventSplit(preset, config, split, data_dir)


class FrameSource:
  """One split over several configurations, as `evdg.data.input_pipeline` wants.

  Implements `configs()`, `sequences(config)`, `num_frames(config, sid)` and
  `frame(config, sid, index)`.

  With `cache_mb > 0` decoded frames are kept in memory until that budget is
  spent (first come, first kept; later frames are read through). Training
  reads each frame of the `small` preset ~20 times, and decoding a record
  (~0.9 ms) was most of the host's share of a step. Cached arrays are made
  read-only, so a consumer that writes into a frame fails loudly instead of
  corrupting later reads.
  """

  def __init__(self, preset: str, split: str, configs: Sequence[str],
               data_dir: str | None = None, cache_mb: float = 0.0):
    """Args:
      preset: size preset name.
      split: split name.
      configs: sensor configuration names (each must be built with
        `split`).
      data_dir: dataset root.
      cache_mb: memory budget for decoded frames, MiB (0 = no cache).
    """
    if cache_mb < 0:
      raise ValueError(f"cache_mb must be >= 0, got {cache_mb}")
    self._splits = {}
    for c in configs:
      s = EventSplit(preset, c, split, data_dir)
      self._splits[s.config] = s
    self._cache: dict[tuple[str, str, int], dict] = {}
    self._cache_left = int(cache_mb * (1 << 20))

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
    """Frame `index` of a sequence (a schema example; do not modify it)."""
    key = (config, sequence_id, int(index))
    hit = self._cache.get(key)
    if hit is not None:
      return hit
    ex = self.split(config).frame(sequence_id, index)
    size = sum(v.nbytes for v in ex.values() if isinstance(v, np.ndarray))
    if 0 < self._cache_left and size <= self._cache_left:
      for v in ex.values():
        if isinstance(v, np.ndarray):
          v.flags.writeable = False
      self._cache[key] = ex
      self._cache_left -= size
    return ex

  @property
  def cached_frames(self) -> int:
    """How many decoded frames the cache holds."""
    return len(self._cache)
