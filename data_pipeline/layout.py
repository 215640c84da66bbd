"""The built dataset on disk: where everything lives and the raw shard files.

One module owns the layout, so that generation (`generate`), packing (the
TFDS builder in `evdg_dataset/`) and reading (`reader`) agree on it without
importing one another:

  <data_dir>/                                  $EVDG_DATA_DIR or <repo>/data
    evdg_raw/<preset>/<config>/<split>/tRRrSS.npz   raw shards (stage 1)
    evdg_dataset/<preset>_<config>/<version>/       packed TFDS (stage 2)
        evdg_dataset-<split>.array_record-0000X-of-0000N
        dataset_info.json, features.json, ...
    evdg_frames/<preset>/fov<deg>/<split>/tRRrSS.npz  rendered frames
                                                    (opt-in: --keep_frames)

A raw shard holds one sequence of one configuration (every label frame's
events and boxes, concatenated, with offsets), written to a temporary name
and renamed when complete, so a file with its final name is always whole.
A configuration is built exactly when TFDS has written its
`dataset_info.json` (TFDS builds into an `incomplete.*` folder and renames
it at the end). It may hold a subset of the splits (`generate --splits`);
`dataset_info.json` lists them (`built_splits`), and it counts as built
only for those (`is_built(..., splits)`).

A frames file holds what the DVS simulators of one (sequence, rendered FoV)
consumed: the display gray frames (uint8, before the sensor's log) and their
times, one zip member per label period so that it is written and read
chunk by chunk (`FramesWriter`, `FramesReader`); `data_pipeline.resimulation`
runs any sensor of that FoV on it. It too is written to a temporary name
and renamed when complete.
"""

from __future__ import annotations

import io
import json
import os
import shlex
import zipfile
from typing import Any, Mapping, Sequence

import numpy as np

from data_pipeline import presets as presets_lib
from data_pipeline import schema
from evdg.core import errors
from evdg.core import sensors as sensors_lib
from evdg.events.types import EVENT_DTYPE, empty_events

RAW_DIRNAME = "evdg_raw"
FRAMES_DIRNAME = "evdg_frames"
FRAMES_FORMAT = 1  # bump when the frames file layout changes
BUILDER_NAME = "evdg_dataset"
# The packed dataset's version (the TFDS builder's VERSION; its release
# notes say what each version changed).
DATASET_VERSION = "1.8.0"
SHARD_FORMAT = 2  # bump when the raw shard layout changes
# Formats `read_shard` still reads: 1 lacks `fine_labels` (read back as -1),
# so a build resumed across the change keeps its finished sequences.
READABLE_SHARD_FORMATS = (1, 2)


def default_data_dir() -> str:
  """`$EVDG_DATA_DIR`, else `<repo>/data` (git-ignored)."""
  env = os.environ.get("EVDG_DATA_DIR")
  if env:
    return env
  return os.path.join(os.path.dirname(os.path.dirname(
      os.path.abspath(__file__))), "data")


def raw_dir(data_dir: str) -> str:
  """The root of the raw shards under a data dir."""
  return os.path.join(data_dir, RAW_DIRNAME)


def frames_dir(data_dir: str) -> str:
  """The root of the kept frames under a data dir."""
  return os.path.join(data_dir, FRAMES_DIRNAME)


def fov_dirname(fov_deg: float) -> str:
  """The folder name of a field of view: 90.0 -> "fov90", 22.5 -> "fov22.5"."""
  return f"fov{float(fov_deg):g}"


def frames_path(frames_root: str, preset: str, fov_deg: float, split: str,
                town: int, route: int) -> str:
  """Final path of the frames file of one (split, sequence) at one FoV."""
  return os.path.join(frames_root, preset, fov_dirname(fov_deg), split,
                      f"t{town:02d}r{route:02d}.npz")


def builder_config_name(preset: str, sensor: str) -> str:
  """The TFDS config name of (preset, sensor), e.g. "small_e3"."""
  presets_lib.get(preset)
  return f"{preset}_{sensors_lib.get(sensor).name}"


def sequence_id(preset: str, config: str, town: int, route: int) -> str:
  """Unique id of a sequence: e.g. "evdg-small-e3-t00r01"."""
  return f"evdg-{preset}-{config}-t{town:02d}r{route:02d}"


def shard_path(raw_root: str, preset: str, config: str, split: str,
               town: int, route: int) -> str:
  """Final path of the raw shard of one (config, split, sequence)."""
  return os.path.join(raw_root, preset, config, split,
                      f"t{town:02d}r{route:02d}.npz")


def built_dir(preset: str, config: str, data_dir: str) -> str:
  """The folder TFDS builds (preset, config) into (the version folder)."""
  return os.path.join(os.path.abspath(data_dir), BUILDER_NAME,
                      builder_config_name(preset, config), DATASET_VERSION)


def built_splits(preset: str, config: str, data_dir: str) -> tuple[str, ...]:
  """The splits a finalised (preset, config) holds, in `SPLITS` order.

  Read from the `splits` list of TFDS's `dataset_info.json`, which TFDS
  writes last. Returns () when the configuration is not built. A file that
  cannot be parsed reads as all three splits: the configuration then looks
  built, as any damaged one does, and the reader's error names the damage
  and the rebuild command.
  """
  path = os.path.join(built_dir(preset, config, data_dir), "dataset_info.json")
  if not os.path.isfile(path):
    return ()
  try:
    with open(path) as f:
      names = {s["name"] for s in json.load(f)["splits"]}
  except (OSError, ValueError, KeyError, TypeError):
    return presets_lib.SPLITS
  return tuple(s for s in presets_lib.SPLITS if s in names)


def is_built(preset: str, config: str, data_dir: str,
             splits: Sequence[str] = presets_lib.SPLITS) -> bool:
  """Whether TFDS has finalised (preset, config) under data_dir with every
  split of `splits` (default all three; () = with any splits).

  A configuration built with fewer splits (`generate --splits`) is not
  built for a split it lacks; building that split rebuilds it.
  """
  have = built_splits(preset, config, data_dir)
  return bool(have) and set(splits) <= set(have)


def split_needs(configs: str | Sequence[str] | Mapping[str, Any],
                splits: str | Sequence[str] | None = None
                ) -> dict[str, tuple[str, ...]]:
  """Which splits each configuration needs, canonical.

  Args:
    configs: "all", comma-separated names, a sequence of names, or a
      mapping name -> splits ("all", "test", ["train", "validation"]).
    splits: with names, the splits every one of them needs (None = all
      three); must be None with a mapping.

  Returns:
    {canonical config name: splits in `SPLITS` order}, in the order given.

  Raises:
    ValueError: an unknown or repeated name or split, an empty list.
  """
  if isinstance(configs, Mapping):
    if splits is not None:
      raise ValueError("give the splits either per configuration (a "
                       "mapping) or for all, not both")
    names = sensors_lib.parse_names(list(configs))
    return {n: presets_lib.parse_splits(configs[k])
            for n, k in zip(names, configs)}
  wanted = presets_lib.parse_splits("all" if splits is None else splits)
  return {n: wanted for n in sensors_lib.parse_names(configs)}


def merge_needs(*needs: Mapping[str, Sequence[str]]
                ) -> dict[str, tuple[str, ...]]:
  """The union of split needs {config: splits}: every configuration of any
  of them, with every split any of them asks for (`SPLITS` order)."""
  out: dict[str, set[str]] = {}
  for need in needs:
    for name, splits in need.items():
      out.setdefault(name, set()).update(splits)
  return {n: tuple(s for s in presets_lib.SPLITS if s in v)
          for n, v in out.items()}


def build_command(preset: str, configs: Sequence[str] | str = "all",
                  data_dir: str | None = None, *,
                  keep_frames: bool = False,
                  splits: Sequence[str] | str | None = None) -> str:
  """The shell command that builds (preset, configs) into data_dir (and
  keeps their frames, with keep_frames), with only `splits` (None or all
  three: the default, every split; `--splits` otherwise)."""
  cfg = configs if isinstance(configs, str) else ",".join(configs)
  cmd = f"python -m data_pipeline.generate --preset={preset} --configs={cfg}"
  if splits is not None:
    wanted = presets_lib.parse_splits(splits)
    if wanted != presets_lib.SPLITS:
      cmd += f" --splits={','.join(wanted)}"
  if keep_frames:
    cmd += " --keep_frames"
  if data_dir is not None and os.path.abspath(data_dir) != os.path.abspath(
      default_data_dir()):
    cmd += f" --data_dir={data_dir}"
  return cmd


def build_commands(preset: str, needs: Mapping[str, Sequence[str]],
                   data_dir: str | None = None, *,
                   keep_frames: bool = False) -> str:
  """The shell command(s) that build `needs` ({config: splits}): one
  `build_command` per distinct set of splits, joined with `&&`."""
  by_splits: dict[tuple[str, ...], list[str]] = {}
  for name, splits in needs.items():
    by_splits.setdefault(presets_lib.parse_splits(splits), []).append(name)
  return " && ".join(build_command(preset, names, data_dir, splits=splits,
                                   keep_frames=keep_frames)
                     for splits, names in by_splits.items())


def rebuild_command(preset: str, config: str,
                    data_dir: str | None = None) -> str:
  """The shell command that deletes a built (preset, config) and builds it
  again: a damaged configuration still reads as built, so `build_command`
  alone would skip it."""
  root = built_dir(preset, config, data_dir or default_data_dir())
  # The same splits again (all three when the metadata is unreadable).
  splits = built_splits(preset, config, data_dir or default_data_dir())
  build = build_command(preset, config, data_dir, splits=splits or None)
  return f"rm -r {shlex.quote(root)} && {build}"


def frames_command(preset: str, fov_deg: float,
                   data_dir: str | None = None) -> str:
  """The shell command that stores the frames of every sequence of `preset`
  at `fov_deg`: a build, with --keep_frames, of the paper configurations of
  that FoV (already built ones only render the missing frames).

  Raises:
    ValueError: no paper configuration has that FoV (the build renders only
      the FoVs of its configurations).
  """
  names = [n for n, s in sensors_lib.PAPER_CONFIGS.items()
           if s.fov_deg == float(fov_deg)]
  if not names:
    raise ValueError(
        f"no configuration renders FoV {float(fov_deg):g} deg; the build "
        f"renders {', '.join(f'{f:g}' for f in sensors_lib.distinct_fovs())}")
  return build_command(preset, names, data_dir, keep_frames=True)


# ---------------------------------------------------------------------------
# Raw shards: one sequence of one configuration, written atomically.


def write_shard(path: str, examples: Sequence[dict[str, Any]],
                meta: dict[str, Any]) -> None:
  """Writes one sequence's examples to `path` atomically (temp + rename).

  Args:
    path: final `.npz` path; exists only once the write is complete.
    examples: schema examples of one sequence, frame order.
    meta: JSON-able metadata stored alongside (preset, split, sensor, the
      world version, ...); the shard format and the sequence's identity
      (config, town, route, sequence id, size) are added.
  """
  ev = [e["events"] for e in examples]
  ev_off = np.cumsum([0] + [len(e) for e in ev]).astype(np.int64)
  nb = [len(e["labels"]) for e in examples]
  box_off = np.cumsum([0] + nb).astype(np.int64)
  cat = np.concatenate(ev) if ev else empty_events()
  first = examples[0]
  meta = dict(meta, shard_format=SHARD_FORMAT,
              **{k: first[k] for k in ("config", "town", "route",
                                       "sequence_id", "height", "width")})
  arrays = dict(
      events_t=cat["t"], events_x=cat["x"], events_y=cat["y"],
      events_p=cat["p"], event_offsets=ev_off,
      boxes=np.concatenate([e["boxes"] for e in examples]).reshape(-1, 4),
      labels=np.concatenate([e["labels"] for e in examples]),
      track_ids=np.concatenate([e["track_ids"] for e in examples]),
      fine_labels=np.concatenate([e["fine_labels"] for e in examples]),
      box_offsets=box_off,
      frame_index=np.array([e["frame_index"] for e in examples], np.int64),
      t_start_us=np.array([e["t_start_us"] for e in examples], np.int64),
      t_end_us=np.array([e["t_end_us"] for e in examples], np.int64),
      meta=np.array(json.dumps(meta, sort_keys=True)))
  os.makedirs(os.path.dirname(path), exist_ok=True)
  tmp = f"{path}.tmp-{os.getpid()}.npz"
  with open(tmp, "wb") as f:
    np.savez(f, **arrays)
    f.flush()
    os.fsync(f.fileno())
  os.replace(tmp, path)


def shard_meta(path: str) -> tuple[dict[str, Any], int]:
  """(metadata, number of frames) of a raw shard, without its events.

  Raises:
    OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile: a missing
      or damaged file.
  """
  with np.load(path, allow_pickle=False) as z:
    return json.loads(str(z["meta"])), len(z["frame_index"])


def read_shard(path: str) -> list[dict[str, Any]]:
  """Reads a raw shard back into validated schema examples (frame order).

  Shards of format 1 (before `fine_labels`) read with `fine_labels` -1.

  Raises:
    DataFileError: a damaged or foreign shard; the message names it and
      says to delete it and build again (which renders it anew).
  """
  try:
    return _read_shard(path)
  except errors.EvdgError:
    raise
  except (OSError, ValueError, KeyError, IndexError, EOFError,
          zipfile.BadZipFile) as e:
    raise errors.DataFileError(
        f"{path}: damaged raw shard ({errors.brief(e)}); delete it and run "
        "the build again (python -m data_pipeline.generate with the same "
        "--preset and --configs), which renders it anew") from e


def _read_shard(path: str) -> list[dict[str, Any]]:
  with np.load(path, allow_pickle=False) as z:
    meta = json.loads(str(z["meta"]))
    if meta.get("shard_format") not in READABLE_SHARD_FORMATS:
      raise errors.DataFileError(
          f"{path}: shard format {meta.get('shard_format')} is not one of "
          f"{READABLE_SHARD_FORMATS}; delete it and regenerate")
    cols = {c: z[f"events_{c}"] for c in "txyp"}
    eo, bo = z["event_offsets"], z["box_offsets"]
    boxes, labels, tids = z["boxes"], z["labels"], z["track_ids"]
    fine = (z["fine_labels"] if "fine_labels" in z.files
            else np.full(labels.shape, -1, np.int32))
    fi, ts, te = z["frame_index"], z["t_start_us"], z["t_end_us"]
  out = []
  for i in range(len(fi)):
    ev = np.empty((eo[i + 1] - eo[i],), EVENT_DTYPE)
    for c in "txyp":
      ev[c] = cols[c][eo[i]:eo[i + 1]]
    sl = slice(bo[i], bo[i + 1])
    out.append(schema.make_example(
        events=ev, boxes=boxes[sl], labels=labels[sl], track_ids=tids[sl],
        fine_labels=fine[sl], config=meta["config"], town=int(meta["town"]),
        route=int(meta["route"]), sequence_id=meta["sequence_id"],
        frame_index=int(fi[i]), t_start_us=int(ts[i]), t_end_us=int(te[i]),
        height=int(meta["height"]), width=int(meta["width"])))
  return out


# ---------------------------------------------------------------------------
# Frames files: what the simulators of one (sequence, FoV) consumed.
#
# A zip (readable by `np.load`) of `.npy` members, deflate-compressed:
#   frames_00000 .. frames_<C-1>   [n_c, H, W] frames of chunk c, in order
#   times_us                       int64 [sum n_c] frame times, microseconds
#   chunk_offsets                  int64 [C + 1] first frame of each chunk
#   meta                           JSON string: FRAMES_FORMAT, the frames'
#                                  shape and dtype, and the writer's fields
# The members are written one by one as the frames are rendered, so the
# writer holds one chunk in memory whatever the sequence length.


def _frames_member(i: int) -> str:
  return f"frames_{i:05d}.npy"


class FramesWriter:
  """Writes one sequence's frames to `path` chunk by chunk, atomically.

  The file is built under a temporary name and renamed (`os.replace`) by
  `close`, so a file with its final name is always complete; `abort` (or
  leaving the `with` block by an exception) removes the temporary file.

    with FramesWriter(path, {"preset": "smoke", ...}) as w:
      w.add(gray0[None], times[:1])       # chunk 0
      w.add(gray_k, times_k)              # chunk k: [n, H, W], int64 [n]
  """

  def __init__(self, path: str, meta: dict[str, Any]):
    """Args:
      path: final `.npz` path.
      meta: JSON-able fields stored in the file's `meta` (the generator
        stores what identifies the sequence and the rendering).
    """
    self.path, self.meta = path, dict(meta)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    self._tmp = f"{path}.tmp-{os.getpid()}.npz"
    self._file = open(self._tmp, "wb")
    self._zip = zipfile.ZipFile(self._file, "w", zipfile.ZIP_DEFLATED,
                                allowZip64=True)
    self._times: list[np.ndarray] = []
    self._offsets = [0]
    self._like: tuple[tuple[int, ...], np.dtype] | None = None

  def _member(self, name: str, array: np.ndarray) -> None:
    # What np.savez_compressed does per array, one member at a time.
    with self._zip.open(name, "w", force_zip64=True) as f:
      # (np.ascontiguousarray would turn the 0-d meta string into [1].)
      np.lib.format.write_array(f, np.asarray(array), allow_pickle=False)

  def add(self, frames, times_us) -> None:
    """Appends one chunk.

    Args:
      frames: [n, H, W] frames (n >= 1), any numeric dtype (stored as is,
        losslessly; the world's display gray is uint8), the same shape and
        dtype for every chunk.
      times_us: int [n] their times in microseconds.
    """
    frames = np.asarray(frames)
    times = np.asarray(times_us).astype(np.int64).reshape(-1)
    if frames.ndim != 3 or frames.shape[0] < 1 or times.shape != (
        frames.shape[0],):
      raise ValueError(f"a chunk must be [n, H, W] frames with n times, got "
                       f"frames {frames.shape} and times {times.shape}")
    like = (frames.shape[1:], frames.dtype)
    if self._like is not None and like != self._like:
      raise ValueError(f"chunk of {like} after chunks of {self._like}")
    self._like = like
    self._member(_frames_member(len(self._offsets) - 1), frames)
    self._times.append(times)
    self._offsets.append(self._offsets[-1] + frames.shape[0])

  def close(self) -> None:
    """Writes the index and renames the file to its final name."""
    if self._like is None:
      raise ValueError(f"{self.path}: no frames were added")
    shape, dtype = self._like
    meta = dict(self.meta, frames_format=FRAMES_FORMAT,
                frame_shape=list(shape), frame_dtype=dtype.str)
    self._member("times_us.npy", np.concatenate(self._times))
    self._member("chunk_offsets.npy", np.asarray(self._offsets, np.int64))
    self._member("meta.npy", np.array(json.dumps(meta, sort_keys=True)))
    self._zip.close()
    self._file.flush()
    os.fsync(self._file.fileno())
    self._file.close()
    os.replace(self._tmp, self.path)

  def abort(self) -> None:
    """Drops the unfinished file."""
    try:
      self._zip.close()
      self._file.close()
    finally:
      if os.path.exists(self._tmp):
        os.remove(self._tmp)

  def __enter__(self) -> "FramesWriter":
    return self

  def __exit__(self, exc_type, exc, tb) -> None:
    if exc_type is None:
      self.close()
    else:
      self.abort()


class FramesReader:
  """Reads a frames file written by `FramesWriter`, chunk by chunk.

  Attributes:
    path: the file.
    meta: dict, the stored metadata (`frames_format`, `frame_shape`,
      `frame_dtype` and the writer's fields).
    times_us: int64 [T] all frame times, microseconds.
    chunk_offsets: int64 [C + 1], chunk c is frames [off[c], off[c + 1]).

  Every member is read whole, so its CRC-32 is checked: a damaged file
  raises (zipfile.BadZipFile, zlib.error, ValueError, ...) rather than
  yielding wrong frames. Callers turn these into a message with the fix.
  """

  def __init__(self, path: str):
    self.path = path
    self._zip = zipfile.ZipFile(path)
    try:
      self.meta = json.loads(str(self._read("meta.npy")))
      if self.meta.get("frames_format") != FRAMES_FORMAT:
        raise ValueError(f"frames format {self.meta.get('frames_format')}, "
                         f"expected {FRAMES_FORMAT}")
      self.times_us = self._read("times_us.npy")
      self.chunk_offsets = self._read("chunk_offsets.npy")
      off = self.chunk_offsets
      if (self.times_us.dtype != np.int64 or off.ndim != 1 or off.size < 2
          or off[0] != 0 or np.any(np.diff(off) < 1)
          or off[-1] != self.times_us.shape[0]):
        raise ValueError("inconsistent times_us / chunk_offsets")
    except BaseException:
      self._zip.close()
      raise

  def _read(self, name: str) -> np.ndarray:
    # ZipFile.read checks the member's CRC-32.
    data = self._zip.read(name)
    return np.lib.format.read_array(io.BytesIO(data), allow_pickle=False)

  @property
  def num_chunks(self) -> int:
    """C, the number of chunks (the generator: 1 + label frames)."""
    return self.chunk_offsets.shape[0] - 1

  def chunk(self, c: int) -> np.ndarray:
    """Frames of chunk c: [n_c, H, W] of the stored dtype."""
    a = self._read(_frames_member(c))
    want = (int(self.chunk_offsets[c + 1] - self.chunk_offsets[c]),
            *self.meta["frame_shape"])
    if a.shape != want or a.dtype.str != self.meta["frame_dtype"]:
      raise ValueError(f"chunk {c} is {a.shape} {a.dtype.str}, the index "
                       f"says {want} {self.meta['frame_dtype']}")
    return a

  def close(self) -> None:
    """Closes the file."""
    self._zip.close()

  def __enter__(self) -> "FramesReader":
    return self

  def __exit__(self, *exc) -> None:
    self.close()
