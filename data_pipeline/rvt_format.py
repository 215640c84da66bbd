"""RVT's preprocessed layout: precomputed stacked histograms + labels.

Per sequence directory `<split>/<seq>/` (docs/events.md,
`uzh-rpg/RVT: scripts/genx/preprocess_dataset.py`):

  labels_v2/labels.npz            `labels` (structured boxes of all label
                                  frames: t, x, y, w, h, class_id,
                                  class_confidence, track_id) and
                                  `objframe_idx_2_label_idx` (int64 [F], first
                                  row of each label frame)
  labels_v2/timestamps_us.npy     int64 [F] label-frame times
  event_representations_v2/<repr>/
    event_representations.h5      dataset `data` uint8 [N, 20, H, W], blosc
                                  (gen4 at x1/2: event_representations_ds2_
                                  nearest.h5)
    timestamps_us.npy             int64 [N] end time of each representation
    objframe_idx_2_repr_idx.npy   int64 [F] representation ending at each
                                  label frame

`<repr>` is `stacked_histogram_dt=50_nbins=10` for RVT's default. Reading the
blosc-compressed h5 needs `hdf5plugin` (imported here for its side effect of
registering the filter); without it, opening a blosc file raises
`DataFileError` naming the package (h5py's own message is only "can't
read data (required filter 'blosc' is not registered)" at the first read).

A label frame yields a dict: `histogram` uint8 [20, H, W] (channels 0-9 OFF,
10-19 ON, bins oldest -> newest), `boxes` float32 [M, 4] (x, y, w, h px),
`labels` int32 [M], `track_ids` int32 [M], `scores` float32 [M] (the
class_confidence column), `t_us` (label time), `repr_index`, `repr_t_us`,
`frame_index`, `sequence_id`, `height`, `width`. Boxes are returned as stored
(RVT's loader clamps them to the frame; use `clamp_boxes=True`).

A missing, truncated or inconsistent file raises `DataFileError` naming it
and the repair (rerun RVT's preprocessing for that sequence).
"""

from __future__ import annotations

import pathlib
from typing import Any, Optional, Sequence
import zipfile

import h5py
import numpy as np

from evdg.core import errors
from evdg.events import io as evio

try:
  import hdf5plugin  # pylint: disable=g-import-not-at-top  (registers blosc)
except ImportError:  # reported, with the fix, when a blosc file is opened
  hdf5plugin = None

BLOSC_FILTER_ID = 32001  # the HDF5 filter id registered for blosc
DEFAULT_REPR = "stacked_histogram_dt=50_nbins=10"
H5_NAMES = ("event_representations.h5", "event_representations_ds2_nearest.h5")
_FIX = ("regenerate the sequence with RVT's "
        "scripts/genx/preprocess_dataset.py")


def _bad(path, what: str) -> errors.DataFileError:
  return errors.DataFileError(f"{path}: {what}; {_FIX}")


def _load_npy(path: pathlib.Path) -> np.ndarray:
  """np.load of one index array, errors naming the file."""
  try:
    return np.load(path, allow_pickle=False)
  except FileNotFoundError:
    raise _bad(path, "missing") from None
  except (OSError, ValueError, EOFError) as e:
    raise _bad(path, f"unreadable ({errors.brief(e)})") from e


def blosc_available() -> bool:
  """Whether h5py can decode blosc chunks (hdf5plugin, or a plugin on
  HDF5_PLUGIN_PATH, registered the filter)."""
  return bool(h5py.h5z.filter_avail(BLOSC_FILTER_ID))


def _check_filters(h5_path, dataset) -> None:
  """Raises DataFileError naming hdf5plugin when `dataset` is blosc
  compressed and h5py has no blosc filter."""
  plist = dataset.id.get_create_plist()
  used = {plist.get_filter(i)[0] for i in range(plist.get_nfilters())}
  if BLOSC_FILTER_ID in used and not blosc_available():
    raise errors.DataFileError(
        f"{h5_path}: compressed with blosc, which h5py reads only with the "
        "hdf5plugin package registered; install it (pip install hdf5plugin, "
        "pinned in requirements.txt)")


def _repr_dir(seq_dir: pathlib.Path, repr_name: str) -> pathlib.Path:
  return seq_dir / "event_representations_v2" / repr_name


def _find_h5(rdir: pathlib.Path, downsampled: Optional[bool]) -> pathlib.Path:
  names = (H5_NAMES if downsampled is None else
           (H5_NAMES[1],) if downsampled else (H5_NAMES[0],))
  for n in names:
    if (rdir / n).is_file():
      return rdir / n
  raise _bad(rdir, f"none of {list(names)} found")


class RVTSequence:
  """Reader of one preprocessed RVT sequence directory.

  Opens the h5 file lazily per access (no handle is kept between calls), so
  the object is cheap and picklable for data loaders.

  Args:
    seq_dir: the sequence folder (`<split>/<seq>`).
    repr_name: representation folder name.
    downsampled: pick the ds2 h5 (True), the full one (False) or whichever
      exists, full first (None).
    clamp_boxes: clamp boxes to the frame as RVT's loader does.

  Raises:
    DataFileError: missing, unreadable or inconsistent files (a
      ValueError), named in the message.
  """

  def __init__(self, seq_dir, repr_name: str = DEFAULT_REPR,
               downsampled: Optional[bool] = None, clamp_boxes: bool = False):
    self.seq_dir = pathlib.Path(seq_dir)
    self.sequence_id = self.seq_dir.name
    self.clamp_boxes = clamp_boxes
    rdir = _repr_dir(self.seq_dir, repr_name)
    self.h5_path = _find_h5(rdir, downsampled)
    lab_dir = self.seq_dir / "labels_v2"
    labels_path = lab_dir / "labels.npz"
    try:
      with np.load(labels_path, allow_pickle=False) as z:
        for k in ("labels", "objframe_idx_2_label_idx"):
          if k not in z.files:
            raise _bad(labels_path, f"missing {k!r}")
        raw_labels = z["labels"]
        self.frame_start = np.asarray(z["objframe_idx_2_label_idx"],
                                      np.int64)
    except errors.EvdgError:
      raise
    except FileNotFoundError:
      raise _bad(labels_path, "missing") from None
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:
      raise _bad(labels_path, f"unreadable ({errors.brief(e)})") from e
    self.labels = evio.normalize_boxes(raw_labels, source=str(labels_path))
    self.frame_t_us = _load_npy(lab_dir / "timestamps_us.npy").astype(
        np.int64)
    self.repr_t_us = _load_npy(rdir / "timestamps_us.npy").astype(np.int64)
    self.frame_repr = _load_npy(rdir / "objframe_idx_2_repr_idx.npy").astype(
        np.int64)
    try:
      with h5py.File(self.h5_path, "r") as f:
        if "data" not in f:
          raise _bad(self.h5_path, "no dataset 'data'")
        shape, dtype = f["data"].shape, f["data"].dtype
        _check_filters(self.h5_path, f["data"])
    except errors.EvdgError:
      raise
    except (OSError, KeyError, RuntimeError) as e:
      raise _bad(self.h5_path, f"unreadable HDF5 file "
                 f"({errors.brief(e)})") from e
    if len(shape) != 4 or dtype != np.uint8:
      raise _bad(self.h5_path, f"data must be uint8 [N, C, H, W], got "
                 f"{dtype} {shape}")
    self.num_repr, self.channels, self.height, self.width = shape
    self._check()

  def _check(self):
    f = len(self.frame_t_us)
    src = str(self.seq_dir)
    if len(self.frame_start) != f or len(self.frame_repr) != f:
      raise _bad(src, f"{f} label timestamps but {len(self.frame_start)} "
                 f"label offsets and {len(self.frame_repr)} representation "
                 "indices")
    if len(self.repr_t_us) != self.num_repr:
      raise _bad(src, f"{self.num_repr} representations but "
                 f"{len(self.repr_t_us)} representation timestamps")
    ends = np.append(self.frame_start[1:], len(self.labels))
    if f and (self.frame_start[0] != 0 or np.any(ends < self.frame_start)):
      raise _bad(src, "objframe_idx_2_label_idx must start at 0 and be "
                 "non-decreasing")
    if np.any((self.frame_repr < 0) | (self.frame_repr >= self.num_repr)):
      raise _bad(src, "objframe_idx_2_repr_idx out of range "
                 f"[0, {self.num_repr})")
    self.frame_end = ends
    for i in range(f):
      t = self.labels["t"][self.frame_start[i]:ends[i]]
      if t.size and np.any(t != self.frame_t_us[i]):
        raise _bad(src, f"label frame {i} holds boxes with t != "
                   f"timestamps_us[{i}] = {self.frame_t_us[i]}")

  def __len__(self) -> int:
    return len(self.frame_t_us)

  def histograms(self, repr_indices: Sequence[int]) -> np.ndarray:
    """uint8 [K, C, H, W] representations by index (one h5 open)."""
    idx = np.asarray(repr_indices, np.int64)
    if not idx.size:
      return np.zeros((0, self.channels, self.height, self.width), np.uint8)
    i = -1
    try:
      with h5py.File(self.h5_path, "r") as f:
        out = []
        for i in idx.tolist():
          out.append(f["data"][i])
        return np.stack(out)
    except (OSError, KeyError, RuntimeError) as e:
      # h5py reports a damaged chunk ("filter returned failure") without
      # the file's name.
      raise _bad(self.h5_path, f"representation {i} is unreadable "
                 f"({errors.brief(e)})") from e

  def frame(self, i: int) -> dict[str, Any]:
    """Label frame i: histogram, boxes and metadata (module docstring)."""
    if not 0 <= i < len(self):
      raise IndexError(f"label frame {i} out of range [0, {len(self)})")
    b = self.labels[self.frame_start[i]:self.frame_end[i]]
    xywh = np.stack([b[c] for c in "xywh"], -1).astype(np.float32)
    if self.clamp_boxes:
      x1 = np.clip(xywh[:, 0], 0, self.width)
      y1 = np.clip(xywh[:, 1], 0, self.height)
      x2 = np.clip(xywh[:, 0] + xywh[:, 2], 0, self.width)
      y2 = np.clip(xywh[:, 1] + xywh[:, 3], 0, self.height)
      xywh = np.stack([x1, y1, x2 - x1, y2 - y1], -1)
    r = int(self.frame_repr[i])
    return {
        "histogram": self.histograms([r])[0],
        "boxes": xywh.reshape(-1, 4),
        "labels": b["class_id"].astype(np.int32),
        "track_ids": b["track_id"].astype(np.int32),
        "scores": b["class_confidence"].astype(np.float32),
        "t_us": int(self.frame_t_us[i]),
        "repr_index": r,
        "repr_t_us": int(self.repr_t_us[r]),
        "frame_index": int(i),
        "sequence_id": self.sequence_id,
        "height": int(self.height),
        "width": int(self.width),
    }

  def __iter__(self):
    for i in range(len(self)):
      yield self.frame(i)


def write_rvt_sequence(seq_dir, histograms: np.ndarray,
                       repr_t_us: np.ndarray, frame_repr_idx: np.ndarray,
                       frame_boxes: Sequence[np.ndarray],
                       repr_name: str = DEFAULT_REPR,
                       downsampled: bool = False) -> pathlib.Path:
  """Writes an RVT-layout sequence directory (for tests and conversions).

  Args:
    seq_dir: output folder, created.
    histograms: uint8 [N, C, H, W] representations.
    repr_t_us: int64 [N] end time of each representation (us).
    frame_repr_idx: int64 [F] representation index of each label frame.
    frame_boxes: F structured box arrays (either spelling); all boxes of a
      frame share its time t, which becomes `timestamps_us[i]`; a frame
      without boxes takes the time `repr_t_us[frame_repr_idx[i]]`.
    repr_name: representation folder name.
    downsampled: write the ds2 h5 name.

  Returns:
    The sequence folder.

  Raises:
    ValueError: inconsistent shapes or a frame with mixed box times.
  """
  if hdf5plugin is None:
    raise ImportError("writing RVT's blosc-compressed h5 needs the "
                      "hdf5plugin package (pip install hdf5plugin)")
  seq_dir = pathlib.Path(seq_dir)
  hist = np.asarray(histograms)
  if hist.ndim != 4 or hist.dtype != np.uint8:
    raise ValueError(f"histograms must be uint8 [N, C, H, W], got "
                     f"{hist.dtype} {hist.shape}")
  repr_t_us = np.asarray(repr_t_us, np.int64)
  frame_repr_idx = np.asarray(frame_repr_idx, np.int64)
  if repr_t_us.shape != (hist.shape[0],):
    raise ValueError("repr_t_us must have one time per histogram")
  if frame_repr_idx.shape != (len(frame_boxes),):
    raise ValueError("frame_repr_idx must have one index per label frame")
  boxes = [evio.normalize_boxes(b) for b in frame_boxes]
  times = []
  for i, b in enumerate(boxes):
    if b.size and np.any(b["t"] != b["t"][0]):
      raise ValueError(f"label frame {i} mixes box times")
    times.append(int(b["t"][0]) if b.size
                 else int(repr_t_us[frame_repr_idx[i]]))
  lab_dir = seq_dir / "labels_v2"
  rdir = _repr_dir(seq_dir, repr_name)
  lab_dir.mkdir(parents=True, exist_ok=True)
  rdir.mkdir(parents=True, exist_ok=True)
  starts = np.cumsum([0] + [len(b) for b in boxes[:-1]]).astype(np.int64)
  all_boxes = (np.concatenate(boxes) if boxes
               else np.zeros((0,), evio.BBOX_DTYPE))
  np.savez(lab_dir / "labels.npz", labels=all_boxes,
           objframe_idx_2_label_idx=starts[:len(boxes)])
  np.save(lab_dir / "timestamps_us.npy", np.asarray(times, np.int64))
  np.save(rdir / "timestamps_us.npy", repr_t_us)
  np.save(rdir / "objframe_idx_2_repr_idx.npy", frame_repr_idx)
  h5_name = H5_NAMES[1] if downsampled else H5_NAMES[0]
  with h5py.File(rdir / h5_name, "w") as f:
    f.create_dataset(
        "data", data=hist, chunks=(1,) + hist.shape[1:],
        **hdf5plugin.Blosc(cname="lz4", clevel=1,
                           shuffle=hdf5plugin.Blosc.SHUFFLE))
  return seq_dir


def list_sequences(split_dir) -> list[pathlib.Path]:
  """Sequence folders (those with `labels_v2/`) directly under `split_dir`."""
  split_dir = pathlib.Path(split_dir)
  return sorted(p for p in split_dir.iterdir()
                if (p / "labels_v2").is_dir()) if split_dir.is_dir() else []
