"""Prophesee Gen1 / 1 Mpx (`*_td.dat` + `*_bbox.npy`) -> dataset examples.

The event file may be of any format `evdg.events.io.open_events` reads:
`FILE_td.dat`, or the same recording as `FILE_td.raw` (EVT 2.0 / 3.0),
`FILE_td.h5` / `.hdf5` or `FILE_td.aedat4` next to `FILE_bbox.npy`; the
same events give the same examples. DAT files are read as before
(memory-mapped, `repair='clip_time'` available); the others in one
streaming pass over the file, the label windows cut from it in order.

One example per label frame (`data_pipeline/schema.py`): the events of the
50 ms window ending at the label time and the boxes of that time, after RVT's
label filters (docs/events.md, "Real data formats"):

  * class map: Gen1 keeps car (0) and pedestrian (1); 1 Mpx keeps RVT's 3
    classes pedestrian (0), two wheeler (1), car (2) (class_id <= 2); both
    configurable through `DatasetSpec.class_map`.
  * train split only: drop boxes wider than 9/10 of the frame (RVT's
    "faulty huge box" filter), on the raw width.
  * crop every box to the frame, drop zero-size boxes.
  * Gen1: Prophesee filter (w^2 + h^2 >= 30^2, w >= 10, h >= 10);
    1 Mpx: conservative filter (w >= 5, h >= 5).

Window end. The schema's windows are half-open, [t - 50 ms, t), with
`t_end_us` = the label time t. RVT selects `searchsorted(t_ev, t - 50 ms,
'left') : searchsorted(t_ev, t, 'right')`, i.e. [t - 50 ms, t] inclusive:
it additionally contains the events stamped exactly t (one microsecond out of
50 000). `inclusive_end=True` reproduces RVT exactly by using the window
[t - 50 ms, t + 1 us); then `t_end_us` = t + 1 and the label time is
`t_end_us - 1`. The default is the schema's convention.

Label frames. `frames='all'` keeps every unique label time (the dataset's own
label rate: Gen1 1-4 Hz, 1 Mpx 30/60 Hz). `frames='rvt'` approximates RVT's
subsampling: the first label time >= 100 ms, then label times on the base
period grid (Gen1 250 ms; 1 Mpx 3x/6x the median spacing, ~100 ms) within
+-2 ms and more than 98 ms after the previous kept one.

Half resolution (1 Mpx, `downsample=True`). RVT builds full-resolution
histograms and decimates them with nearest-exact interpolation, which keeps
pixel (2i+1, 2j+1) (docs/events.md, "Stacked histograms"). On event
lists:
  * `downsample_mode='decimate'` (default) keeps only events with odd x and
    odd y and maps them to (x // 2, y // 2): the per-pixel counts of RVT's
    decimated histogram exactly. Only the time normalisation of the bins can
    differ, since RVT's t_first/t_last are taken over all events of the
    window and ours over the kept quarter.
  * `downsample_mode='pool'` maps every event to (x // 2, y // 2): 2x2 sum
    pooling, four times the events per pixel (the count cutoff of 10
    saturates sooner); not RVT's representation, but uses all the data.
Boxes are filtered at full resolution, then scaled by 1/2 (as RVT's loader).

On disk (the CLI): one `<sequence>.npz` per sequence with the examples
concatenated (`write_sequence_npz` / `read_sequence_npz`); overlapping windows
(label spacing < 50 ms) store their shared events once per example.

  python -m data_pipeline.prophesee --src DIR --out DIR --dataset gen1|gen4
"""

from __future__ import annotations

import dataclasses
import os
import pathlib
import sys
from typing import Any, Iterable, Mapping, Optional, Sequence
import zipfile

from absl import flags
import numpy as np

from data_pipeline import schema
from evdg.core import command_line as cli
from evdg.core import errors
from evdg.events import io as evio
from evdg.events.types import EVENT_DTYPE

WINDOW_US = 50_000
SPLITS = ("train", "val", "test")


@dataclasses.dataclass(frozen=True)
class DatasetSpec:
  """A Prophesee dataset's geometry, classes and RVT label filters.

  Attributes:
    name: 'gen1' or 'gen4' (used as the examples' `config`).
    height, width: sensor resolution in pixels.
    class_names: names of the output classes.
    class_map: source class_id -> output label; other classes are dropped.
    psee_filter: (min_diag, min_side) of the Prophesee filter, or None.
    min_side_conservative: RVT's conservative min side, or None.
    base_period_us: RVT's base label period (None: from the median spacing).
  """

  name: str
  height: int
  width: int
  class_names: tuple[str, ...]
  class_map: Mapping[int, int]
  psee_filter: Optional[tuple[float, float]]
  min_side_conservative: Optional[float]
  base_period_us: Optional[int]

  def __post_init__(self):
    n = len(self.class_names)
    if any(not 0 <= v < n for v in self.class_map.values()):
      raise ValueError(f"DatasetSpec {self.name!r}: class_map values must be "
                       f"in [0, {n})")

  def replace(self, **changes) -> "DatasetSpec":
    return dataclasses.replace(self, **changes)


GEN1 = DatasetSpec("gen1", 240, 304, ("car", "pedestrian"), {0: 0, 1: 1},
                   psee_filter=(30.0, 10.0), min_side_conservative=None,
                   base_period_us=250_000)
GEN4 = DatasetSpec("gen4", 720, 1280, ("pedestrian", "two_wheeler", "car"),
                   {0: 0, 1: 1, 2: 2}, psee_filter=None,
                   min_side_conservative=5.0, base_period_us=None)
DATASETS = {"gen1": GEN1, "gen4": GEN4}


def get_spec(name: str) -> DatasetSpec:
  """'gen1' | 'gen4' ('1mpx' is an alias of 'gen4') -> `DatasetSpec`."""
  key = {"1mpx": "gen4"}.get(name.lower(), name.lower())
  if key not in DATASETS:
    raise ValueError(f"unknown Prophesee dataset {name!r}; known: gen1, gen4")
  return DATASETS[key]


# ---------------------------------------------------------------------------
# Labels.


def rvt_label_filter(boxes: np.ndarray, spec: DatasetSpec,
                     split: str = "test") -> np.ndarray:
  """RVT's label filters (`apply_filters`) on BBOX_DTYPE boxes.

  Args:
    boxes: BBOX_DTYPE [M] at full resolution (pixels).
    spec: the dataset.
    split: 'train' enables the huge-box filter (w > 9/10 of the width).

  Returns:
    BBOX_DTYPE [M'] kept boxes, cropped to the frame, class_id remapped by
    `spec.class_map`, in input order.
  """
  if split not in SPLITS:
    raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
  b = np.asarray(boxes, evio.BBOX_DTYPE).copy()
  src = list(spec.class_map)
  b = b[np.isin(b["class_id"], np.asarray(src, np.int64))]
  lut = np.zeros(max(src) + 1, np.uint32)
  lut[src] = [spec.class_map[c] for c in src]
  b["class_id"] = lut[b["class_id"]]
  if split == "train":
    b = b[b["w"] <= (9 * spec.width) // 10]
  x1 = np.clip(b["x"], 0, spec.width)
  y1 = np.clip(b["y"], 0, spec.height)
  x2 = np.clip(b["x"] + b["w"], 0, spec.width)
  y2 = np.clip(b["y"] + b["h"], 0, spec.height)
  b["x"], b["y"], b["w"], b["h"] = x1, y1, x2 - x1, y2 - y1
  keep = (b["w"] > 0) & (b["h"] > 0)
  if spec.psee_filter is not None:
    d, s = spec.psee_filter
    keep &= ((b["w"] ** 2 + b["h"] ** 2 >= d * d) & (b["w"] >= s)
             & (b["h"] >= s))
  if spec.min_side_conservative is not None:
    s = spec.min_side_conservative
    keep &= (b["w"] >= s) & (b["h"] >= s)
  return b[keep]


def rvt_label_times(unique_t_us: np.ndarray, spec: DatasetSpec,
                    tol_us: int = 2_000, min_gap_us: int = 98_000,
                    first_min_us: int = 100_000) -> np.ndarray:
  """Approximation of RVT's label-frame subsampling (see module docstring).

  Args:
    unique_t_us: int64 [F] sorted unique label times (us).
    spec: the dataset (its base period; None: 3x the median spacing at
      30 Hz, 6x at 60 Hz).
    tol_us: tolerance around the base-period grid.
    min_gap_us: minimum spacing between kept times.
    first_min_us: the first kept time is the first one >= this.

  Returns:
    int64 [F'] kept label times, ascending.
  """
  t = np.asarray(unique_t_us, np.int64)
  t = t[t >= first_min_us]
  if t.size == 0:
    return t
  base = spec.base_period_us
  if base is None:
    if t.size < 2:
      return t
    med = float(np.median(np.diff(t)))
    hz = int(np.rint(1e6 / med))
    factor = {30: 3, 60: 6}.get(hz)
    if factor is None:
      raise ValueError(f"label rate {hz} Hz is neither 30 nor 60 Hz; cannot "
                       "derive RVT's base period")
    base = int(round(factor * med))
  kept = [int(t[0])]
  for ti in t[1:]:
    r = (int(ti) - kept[0]) % base
    if min(r, base - r) <= tol_us and int(ti) - kept[-1] > min_gap_us:
      kept.append(int(ti))
  return np.asarray(kept, np.int64)


# ---------------------------------------------------------------------------
# Events.


def downsample_events(ev: np.ndarray, mode: str = "decimate") -> np.ndarray:
  """Halves event coordinates (see the module docstring for the modes).

  Args:
    ev: EVENT_DTYPE [N].
    mode: 'decimate' (keep odd x and odd y, RVT's nearest-exact pixels) or
      'pool' (keep all, 2x2 pooling).

  Returns:
    EVENT_DTYPE [N'] with x //= 2, y //= 2.
  """
  if mode == "decimate":
    ev = ev[(ev["x"] & 1).astype(bool) & (ev["y"] & 1).astype(bool)]
  elif mode != "pool":
    raise ValueError(f"downsample_mode must be 'decimate' or 'pool', got "
                     f"{mode!r}")
  out = ev.copy()
  out["x"] //= 2
  out["y"] //= 2
  return out


# Event file suffixes of a recording (`<name>_td<suffix>`).
EVENT_SUFFIXES = (".dat", ".raw", ".h5", ".hdf5", ".aedat4")


def sequence_name(dat_path: os.PathLike | str) -> str:
  """`.../<name>_td.dat` (or `.raw`, `.h5`, `.hdf5`, `.aedat4`) ->
  `<name>`."""
  stem = pathlib.Path(dat_path).name
  for ext in EVENT_SUFFIXES:
    for suffix in ("_td" + ext, ext):
      if stem.endswith(suffix):
        return stem[: -len(suffix)]
  return stem


def _label_windows(events_file, t0s: np.ndarray, t1s: np.ndarray):
  """The events of windows [t0s[k], t1s[k]) (both non-decreasing) from one
  front-to-back pass over an `EventFile`; yields EVENT_DTYPE per window."""
  blocks = events_file.chunks()
  buf = np.zeros(0, EVENT_DTYPE)
  done = False
  for t0, t1 in zip(t0s, t1s):
    buf = buf[int(np.searchsorted(buf["t"], t0, "left")):]
    while not done and (not buf.size or buf["t"][-1] < t1):
      nxt = next(blocks, None)
      if nxt is None:
        done = True
      else:
        nxt = nxt[int(np.searchsorted(nxt["t"], t0, "left")):]
        buf = np.concatenate([buf, nxt]) if buf.size else nxt
    yield buf[:int(np.searchsorted(buf["t"], t1, "left"))].copy()


def convert_sequence(dat_path, bbox_path, spec: DatasetSpec | str, *,
                     split: str = "test", window_us: int = WINDOW_US,
                     frames: str = "all", downsample: bool = False,
                     downsample_mode: str = "decimate",
                     inclusive_end: bool = False,
                     repair: Optional[str] = None,
                     sequence_id: Optional[str] = None
                     ) -> list[dict[str, Any]]:
  """Converts one (`*_td.dat`, `*_bbox.npy`) pair into schema examples.

  Args:
    dat_path: the event file: DAT, or any format `evio.open_events` reads.
    bbox_path: the box file (either field spelling).
    spec: a `DatasetSpec` or 'gen1' / 'gen4'.
    split: 'train' | 'val' | 'test' (train enables the huge-box filter).
    window_us: window length (us).
    frames: 'all' label times or RVT's subsampling 'rvt'.
    downsample: halve the resolution (1 Mpx as RVT trains it).
    downsample_mode: 'decimate' | 'pool' (module docstring).
    inclusive_end: RVT's inclusive window end (module docstring).
    repair: passed to `read_dat` ('clip_time' = RVT's running max; DAT
      files only).
    sequence_id: default: `<dataset>/<name>`.

  Returns:
    A list of example dicts, one per label frame, in time order. Frames
    whose boxes are all filtered out are kept (with zero boxes), as RVT
    keeps them (they carry events for recurrent models); the evaluation
    ignores them.

  Raises:
    ValueError: bad files (see `read_dat`, `read_boxes_npy`) or options.
  """
  spec = get_spec(spec) if isinstance(spec, str) else spec
  if frames not in ("all", "rvt"):
    raise ValueError(f"frames must be 'all' or 'rvt', got {frames!r}")
  if window_us <= 0:
    raise ValueError(f"window_us must be > 0, got {window_us}")
  boxes = evio.read_boxes_npy(bbox_path)
  order = np.argsort(boxes["t"], kind="stable")
  boxes = boxes[order]
  label_t = np.unique(boxes["t"])
  if frames == "rvt":
    label_t = rvt_label_times(label_t, spec)
  if repair not in (None, "clip_time"):
    raise ValueError(f"repair must be None or 'clip_time', got {repair!r}")
  if evio.detect_format(dat_path) != "dat":
    if repair is not None:
      raise ValueError(f"{dat_path}: repair='clip_time' is for DAT files; "
                       "other formats are read strictly")
    with evio.open_events(dat_path, width=spec.width,
                          height=spec.height) as f:
      return _examples(f, dat_path, boxes, label_t, spec, split=split,
                       window_us=window_us, downsample=downsample,
                       downsample_mode=downsample_mode,
                       inclusive_end=inclusive_end, sequence_id=sequence_id)
  dat = evio.DatFile(dat_path, width=spec.width, height=spec.height)
  if repair == "clip_time":
    t_all = np.maximum.accumulate(dat.times())
  seq_id, (h, w), filtered, f_lo, f_hi = _labels(
      dat_path, boxes, label_t, spec, split, downsample, sequence_id)
  examples = []
  for k, t in enumerate(label_t):
    t = int(t)
    t0, t1 = t - window_us, t + 1 if inclusive_end else t
    if repair == "clip_time":
      i0, i1 = np.searchsorted(t_all, [t0, t1], "left")
      ev = dat.decode(int(i0), int(i1), t=t_all[i0:i1])
    else:
      i0, i1 = dat.search(t0), dat.search(t1)
      ev = dat.decode(i0, i1)
      if 0 < i1 < dat.num_events:
        dat.check_times(dat.times(i1 - 1, i1 + 1), i1 - 1)
    examples.append(_example(ev, filtered[f_lo[k]:f_hi[k]], spec, seq_id,
                             k, t0, t1, (h, w), downsample, downsample_mode))
  return examples


def _labels(path, boxes, label_t, spec: DatasetSpec, split, downsample,
            sequence_id):
  """What every label window of a recording shares: (sequence id, stored
  (height, width), the boxes RVT's filter keeps, and each label time's
  [lo, hi) range of them)."""
  seq_id = sequence_id or f"{spec.name}/{sequence_name(path)}"
  h, w = spec.height, spec.width
  if downsample:
    h, w = h // 2, w // 2
  filtered = rvt_label_filter(boxes, spec, split)
  f_lo = np.searchsorted(filtered["t"], label_t, "left")
  f_hi = np.searchsorted(filtered["t"], label_t, "right")
  return seq_id, (h, w), filtered, f_lo, f_hi


def _example(ev, fb, spec: DatasetSpec, seq_id: str, k: int, t0: int,
             t1: int, hw: tuple[int, int], downsample: bool,
             downsample_mode: str) -> dict[str, Any]:
  """One label window as a schema example: its events `ev`, its filtered
  boxes `fb` (BBOX_DTYPE), both halved with `downsample`."""
  xywh = np.stack([fb[c] for c in "xywh"], -1).astype(np.float32)
  if downsample:
    ev = downsample_events(ev, downsample_mode)
    xywh = xywh * np.float32(0.5)
  return schema.make_example(
      events=ev, boxes=xywh, labels=fb["class_id"].astype(np.int32),
      track_ids=fb["track_id"].astype(np.int32), config=spec.name,
      town=-1, route=-1, sequence_id=seq_id, frame_index=k,
      t_start_us=int(t0), t_end_us=int(t1), height=hw[0], width=hw[1])


def _examples(events_file, path, boxes, label_t, spec: DatasetSpec, *,
              split, window_us, downsample, downsample_mode, inclusive_end,
              sequence_id) -> list[dict[str, Any]]:
  """`convert_sequence`'s examples from an `EventFile` of any format (its
  label windows cut in one pass, `_label_windows`)."""
  seq_id, (h, w), filtered, f_lo, f_hi = _labels(
      path, boxes, label_t, spec, split, downsample, sequence_id)
  t0s = label_t.astype(np.int64) - window_us
  t1s = label_t.astype(np.int64) + (1 if inclusive_end else 0)
  examples = []
  for k, ev in enumerate(_label_windows(events_file, t0s, t1s)):
    examples.append(_example(ev, filtered[f_lo[k]:f_hi[k]], spec, seq_id,
                             k, t0s[k], t1s[k], (h, w), downsample,
                             downsample_mode))
  return examples


# ---------------------------------------------------------------------------
# Storage: one .npz per sequence.

_PER_FRAME = ("frame_index", "t_start_us", "t_end_us")
_SEQ_SCALARS = ("config", "town", "route", "sequence_id", "height", "width")


def write_sequence_npz(path, examples: Sequence[Mapping[str, Any]],
                       class_names: Sequence[str]) -> None:
  """Writes the examples of one sequence to a single `.npz`.

  Layout: `events` (EVENT_DTYPE, all windows concatenated) with
  `event_offsets` int64 [F + 1]; `boxes` float32 [B, 4], `labels`,
  `track_ids` int32 [B] with `box_offsets` [F + 1]; per frame int64
  `frame_index`, `t_start_us`, `t_end_us`; scalars `config`, `town`,
  `route`, `sequence_id`, `height`, `width`; `class_names` [C] str.

  Raises:
    ValueError: no examples, or examples of different sequences.
  """
  if not examples:
    raise ValueError("write_sequence_npz needs at least one example")
  for k in _SEQ_SCALARS:
    if len({ex[k] for ex in examples}) != 1:
      raise ValueError(f"examples disagree on {k!r}: one file holds one "
                       "sequence")
  for ex in examples:
    schema.validate_example(ex)
  def offsets(key):
    return np.cumsum([0] + [len(ex[key]) for ex in examples]).astype(np.int64)
  arrays = dict(
      events=np.concatenate([ex["events"] for ex in examples]),
      event_offsets=offsets("events"),
      boxes=np.concatenate([ex["boxes"] for ex in examples]).reshape(-1, 4),
      labels=np.concatenate([ex["labels"] for ex in examples]),
      track_ids=np.concatenate([ex["track_ids"] for ex in examples]),
      box_offsets=offsets("labels"),
      class_names=np.asarray(list(class_names), dtype=str))
  for k in _PER_FRAME:
    arrays[k] = np.asarray([ex[k] for ex in examples], np.int64)
  for k in _SEQ_SCALARS:
    arrays[k] = np.asarray(examples[0][k])
  np.savez(path, **arrays)


def read_sequence_npz(path) -> tuple[list[dict[str, Any]], tuple[str, ...]]:
  """Inverse of `write_sequence_npz`.

  Returns:
    (examples, class_names): validated example dicts in file order.

  Raises:
    DataFileError: a damaged or foreign file; the message names it and
      says to convert the recording again.
  """
  try:
    return _read_sequence_npz(path)
  except (errors.EvdgError, FileNotFoundError):
    raise
  except (OSError, ValueError, KeyError, IndexError, TypeError, EOFError,
          zipfile.BadZipFile) as e:
    raise errors.DataFileError(
        f"{path}: not a readable converted sequence ({errors.brief(e)}); "
        "convert the recording again with python -m data_pipeline.prophesee "
        "--src ... --out ... --dataset gen1|gen4") from e


def _read_sequence_npz(path):
  with np.load(path, allow_pickle=False) as z:
    d = {k: z[k] for k in z.files}
  ev, eo, bo = d["events"], d["event_offsets"], d["box_offsets"]
  if ev.dtype != EVENT_DTYPE:
    raise ValueError(f"events have dtype {ev.dtype}, not {EVENT_DTYPE}")
  meta = {k: (str(d[k]) if d[k].dtype.kind == "U" else int(d[k]))
          for k in _SEQ_SCALARS}
  out = []
  for i in range(len(d["frame_index"])):
    out.append(schema.make_example(
        events=ev[eo[i]:eo[i + 1]], boxes=d["boxes"][bo[i]:bo[i + 1]],
        labels=d["labels"][bo[i]:bo[i + 1]],
        track_ids=d["track_ids"][bo[i]:bo[i + 1]],
        **{k: int(d[k][i]) for k in _PER_FRAME}, **meta))
  return out, tuple(str(c) for c in d["class_names"])


# ---------------------------------------------------------------------------
# Directory conversion and CLI.


def find_pairs(src) -> list[tuple[pathlib.Path, pathlib.Path]]:
  """All (`*_td.dat`, `*_bbox.npy`) pairs under `src`, sorted by path; the
  event file may also be `*_td.raw`, `.h5`, `.hdf5` or `.aedat4`.

  Raises:
    ValueError: no event files, an event file without its box file, or
      one recording in two event files.
  """
  src = pathlib.Path(src)
  dats = sorted(p for ext in EVENT_SUFFIXES for p in src.rglob(f"*_td{ext}"))
  if not dats:
    raise ValueError(f"no event files (*_td.dat, *_td.raw, *_td.h5, "
                     f"*_td.hdf5, *_td.aedat4) under {src}")
  by_name = {}
  for d in dats:
    key = d.with_name(sequence_name(d))
    if key in by_name:
      raise ValueError(f"one recording in two event files: {by_name[key]} "
                       f"and {d}; keep one")
    by_name[key] = d
  pairs, missing = [], []
  for d in dats:
    b = d.with_name(sequence_name(d) + "_bbox.npy")
    (pairs.append((d, b)) if b.is_file() else missing.append(str(b)))
  if missing:
    raise ValueError(f"box files missing for {len(missing)} DAT files, e.g. "
                     f"{missing[0]}")
  return pairs


def infer_split(path: pathlib.Path, default: str = "test") -> str:
  """The split named by the nearest parent folder train/val/test."""
  for part in reversed(path.parent.parts):
    if part in SPLITS:
      return part
  return default


def convert_directory(src, out, dataset: str, *, split: str = "auto",
                      **kwargs) -> list[pathlib.Path]:
  """Converts every pair under `src` to `out/<split>/<name>.npz`.

  Args:
    src: input folder (searched recursively).
    out: output folder.
    dataset: 'gen1' | 'gen4'.
    split: 'auto' (from the parent folder name, default 'test') or a split.
    **kwargs: passed to `convert_sequence`.

  Returns:
    The written files.
  """
  spec = get_spec(dataset)
  out = pathlib.Path(out)
  written = []
  for dat, bbox in find_pairs(src):
    sp = infer_split(dat) if split == "auto" else split
    examples = convert_sequence(dat, bbox, spec, split=sp, **kwargs)
    if not examples:
      continue
    dst = out / sp / (sequence_name(dat) + ".npz")
    dst.parent.mkdir(parents=True, exist_ok=True)
    write_sequence_npz(dst, examples, spec.class_names)
    written.append(dst)
  return written


FLAGS = flags.FlagValues()
flags.DEFINE_string("src", None, "folder of *_td.dat (or .raw, .h5, "
                    ".aedat4) + *_bbox.npy pairs",
                    flag_values=FLAGS)
flags.DEFINE_string("out", None, "output folder (<out>/<split>/*.npz)",
                    flag_values=FLAGS)
flags.DEFINE_enum("dataset", None, ["gen1", "gen4"], "which recordings",
                  flag_values=FLAGS)
flags.DEFINE_enum("split", "auto", ["auto", *SPLITS],
                  "split of every file, or from its folder name",
                  flag_values=FLAGS)
flags.DEFINE_enum("frames", "all", ["all", "rvt"],
                  "label frames: every box time, or RVT's selection",
                  flag_values=FLAGS)
flags.DEFINE_integer("window-us", WINDOW_US, "event window before a label",
                     flag_values=FLAGS)
flags.DEFINE_bool("downsample", False,
                  "halve the resolution (1 Mpx, as RVT)", flag_values=FLAGS)
flags.DEFINE_enum("downsample-mode", "decimate", ["decimate", "pool"],
                  "how events are halved", flag_values=FLAGS)
flags.DEFINE_bool("inclusive-end", False,
                  "RVT's inclusive window end [t-50ms, t]", flag_values=FLAGS)
flags.DEFINE_enum("repair", None, ["clip_time"],
                  "repair decreasing timestamps (RVT's running max)",
                  flag_values=FLAGS)
flags.mark_flags_as_required(["src", "out", "dataset"], flag_values=FLAGS)


def main(argv: Optional[Iterable[str]] = None) -> int:
  """CLI entry point (see the module docstring); `argv` without the program
  name."""
  prog = "python -m data_pipeline.prophesee"
  rest = cli.parse(FLAGS, argv, prog=prog,
                   doc="Convert Prophesee Gen1/1Mpx (DAT + bbox npy) to evdg "
                   "examples, one .npz per sequence.")
  if rest:
    cli.usage_error(prog, f"unexpected arguments: {rest}")
  f = FLAGS
  files = convert_directory(
      f.src, f.out, f.dataset, split=f.split, frames=f.frames,
      window_us=f["window-us"].value, downsample=f.downsample,
      downsample_mode=f["downsample-mode"].value,
      inclusive_end=f["inclusive-end"].value, repair=f.repair)
  print(f"wrote {len(files)} sequence files to {f.out}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
