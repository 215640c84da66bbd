"""The built dataset on disk: where everything lives and the raw shard files.

One module owns the layout, so that generation (`generate`), packing (the
TFDS builder in `evdg_dataset/`) and reading (`reader`) agree on it without
importing one another:

  <data_dir>/                                  $EVDG_DATA_DIR or <repo>/data
    evdg_raw/<preset>/<config>/<split>/tRRrSS.npz   raw shards (stage 1)
    evdg_dataset/<preset>_<config>/<version>/       packed TFDS (stage 2)
        evdg_dataset-<split>.array_record-0000X-of-0000N
        dataset_info.json, features.json, ...

A raw shard holds one sequence of one configuration (every label frame's
events and boxes, concatenated, with offsets), written to a temporary name
and renamed when complete, so a file with its final name is always whole.
A configuration is built exactly when TFDS has written its
`dataset_info.json` (TFDS builds into an `incomplete.*` folder and renames
it at the end).
"""

from __future__ import annotations

import json
import os
import shlex
import zipfile
from typing import Any, Sequence

import numpy as np

from data_pipeline import presets as presets_lib
from data_pipeline import schema
from evdg import errors
from evdg import sensors as sensors_lib
from evdg.events.types import EVENT_DTYPE, empty_events

RAW_DIRNAME = "evdg_raw"
BUILDER_NAME = "evdg_dataset"
# The packed dataset's version (the TFDS builder's VERSION; its release
# notes say what each version changed).
DATASET_VERSION = "1.5.0"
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


def is_built(preset: str, config: str, data_dir: str) -> bool:
  """Whether TFDS has finalised (preset, config) under data_dir."""
  return os.path.isfile(os.path.join(built_dir(preset, config, data_dir),
                                     "dataset_info.json"))


def build_command(preset: str, configs: Sequence[str] | str = "all",
                  data_dir: str | None = None) -> str:
  """The shell command that builds (preset, configs) into data_dir."""
  cfg = configs if isinstance(configs, str) else ",".join(configs)
  cmd = f"python -m data_pipeline.generate --preset={preset} --configs={cfg}"
  if data_dir is not None and os.path.abspath(data_dir) != os.path.abspath(
      default_data_dir()):
    cmd += f" --data_dir={data_dir}"
  return cmd


def rebuild_command(preset: str, config: str,
                    data_dir: str | None = None) -> str:
  """The shell command that deletes a built (preset, config) and builds it
  again: a damaged configuration still reads as built, so `build_command`
  alone would skip it."""
  root = built_dir(preset, config, data_dir or default_data_dir())
  build = build_command(preset, config, data_dir)
  return f"rm -r {shlex.quote(root)} && {build}"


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
