"""RVT's preprocessed Gen1 / 1 Mpx data as a data source (`data.source=rvt`).

  <data.rvt_dir>/train|val|test/<sequence>/   (layout: data_pipeline.rvt_format)

RVT's released preprocessed data holds, per sequence, the stacked
histograms it computed (uint8 [N, 2 n_bins, H, W], one per `dt` ms) and
the label frames with the histogram ending at each. `RVTSplit` serves them
as a `FrameSource` of schema-like examples, one per label frame (as the
converted Prophesee recordings, `data_pipeline.prophesee`), carrying the
`histogram` [2 n_bins, H, W] as stored in place of `events`: the input
pipeline stacks it unchanged (`evdg.data.input_pipeline.collate`,
`evdg.data.model_input`), so `data.clip` and `data.binning` do not apply.

Example fields: `histogram`, `boxes` float32 [M, 4] (x, y, w, h px, clamped
to the frame as RVT's loader does; boxes left with no area are dropped),
`labels` int32 [M], `track_ids` int32 [M], `config` (the dataset name,
`gen1` or `1mpx`), `sequence_id` (the sequence folder's name),
`frame_index`, `t_end_us` = the label time, `t_start_us` = t_end_us - dt,
`repr_t_us` (the stored histogram's own end time), `height`, `width`.

The split folders are RVT's names: `val` serves the `validation` split
(a folder named `validation` is accepted too).

Checked when a split is opened, each as one-line error: the channels of
every h5 are 2 x `data.n_bins` (ConfigError), all sequences share one
H x W, which equals the trained input size when the config records one
(`data.height`, `data.width`: evaluating a workdir), and the class ids are
below `model.num_classes`. Missing or damaged files raise DataFileError
naming the file (`rvt_format`).
"""

from __future__ import annotations

import pathlib
import re
from typing import Any, Optional, Sequence

from data_pipeline import rvt_format
from evdg.core import errors

DATASETS = ("gen1", "1mpx")
SPLIT_DIRS = {"train": ("train",), "validation": ("val", "validation"),
              "test": ("test",)}
_REPR = re.compile(r"^stacked_histogram_dt=(\d+)_nbins=(\d+)$")


def parse_repr(name: str) -> tuple[int, int]:
  """RVT's representation folder name -> (dt in ms, n_bins).

  Raises:
    ValueError: a name that is not `stacked_histogram_dt=<ms>_nbins=<n>`.
  """
  m = _REPR.match(name)
  if not m:
    raise ValueError(f"{name!r} is not an RVT stacked-histogram folder "
                     "name such as stacked_histogram_dt=50_nbins=10")
  return int(m.group(1)), int(m.group(2))


def sequence_dirs(root, split: str) -> list[pathlib.Path]:
  """The sequence folders of `split` under `root` (RVT's folder names).

  Raises:
    DataFileError: no sequence folder (one with labels_v2/) in any of the
      split's folders.
  """
  root = pathlib.Path(root)
  names = SPLIT_DIRS.get(split, (split,))
  dirs = [d for n in names for d in rvt_format.list_sequences(root / n)]
  if not dirs:
    raise errors.DataFileError(
        f"no RVT sequences (folders with labels_v2/) in "
        f"{root}/{'|'.join(names)}; point data.rvt_dir at the folder that "
        "holds RVT's preprocessed train/ val/ test/")
  return dirs


class RVTSplit:
  """A `FrameSource` over the sequences of one split (module docstring)."""

  def __init__(self, seq_dirs: Sequence[pathlib.Path], name: str, *,
               repr_name: str = rvt_format.DEFAULT_REPR, n_bins: int = 10,
               size: Optional[tuple[int, int]] = None,
               num_classes: Optional[int] = None):
    """Args:
      seq_dirs: the split's sequence folders.
      name: the dataset name the examples carry as `config`.
      repr_name: the representation folder; its `dt` is the window length.
      n_bins: `data.n_bins`; the h5 must hold 2 n_bins channels.
      size: (height, width) every sequence must have, if known.
      num_classes: `model.num_classes`, if the class ids are to be checked.

    Raises:
      ConfigError: channels, size or class ids disagree with the config.
      DataFileError: a missing or damaged file, or sequences of different
        sizes.
    """
    self.name = name
    self.window_us = parse_repr(repr_name)[0] * 1000
    self._seqs = {}
    for d in seq_dirs:
      seq = rvt_format.RVTSequence(d, repr_name, clamp_boxes=True)
      if seq.channels != 2 * n_bins:
        raise errors.ConfigError(
            f"{seq.h5_path} holds {seq.channels} channels per histogram, "
            f"data.n_bins={n_bins} needs {2 * n_bins}; set "
            f"--config.data.n_bins={seq.channels // 2}")
      hw = (seq.height, seq.width)
      if size is None:
        size = hw
      elif hw != tuple(size):
        raise errors.DataFileError(
            f"{seq.h5_path}: histograms of {hw[0]}x{hw[1]} px where the "
            f"run uses {size[0]}x{size[1]}; every sequence of an RVT "
            "dataset (and the trained model) must have one size")
      top = int(seq.labels["class_id"].max()) if len(seq.labels) else -1
      if num_classes is not None and top >= num_classes:
        raise errors.ConfigError(
            f"{d}/labels_v2/labels.npz has class id {top} but "
            f"model.num_classes={num_classes}; set --config.model."
            f"num_classes={top + 1} (gen1: 2, 1mpx: 3)")
      self._seqs[seq.sequence_id] = seq

  def sequences(self, config: str) -> list[str]:
    if config != self.name:
      raise ValueError(f"this RVT dataset is {self.name!r}, not {config!r}")
    return list(self._seqs)

  def num_frames(self, config: str, sequence_id: str) -> int:
    del config
    return len(self._seqs[sequence_id])

  def frame(self, config: str, sequence_id: str, index: int) -> dict[str, Any]:
    """Label frame `index` of a sequence as an example (module docstring)."""
    f = self._seqs[sequence_id].frame(index)
    keep = (f["boxes"][:, 2] > 0) & (f["boxes"][:, 3] > 0)
    return {
        "histogram": f["histogram"], "boxes": f["boxes"][keep],
        "labels": f["labels"][keep], "track_ids": f["track_ids"][keep],
        "config": config, "town": -1, "route": -1,
        "sequence_id": sequence_id, "frame_index": int(index),
        "t_start_us": f["t_us"] - self.window_us, "t_end_us": f["t_us"],
        "repr_t_us": f["repr_t_us"], "height": f["height"],
        "width": f["width"]}


def frame_size(root, repr_name: str = rvt_format.DEFAULT_REPR
               ) -> tuple[int, int]:
  """(height, width) of the first sequence found (train, val, test)."""
  for split in SPLIT_DIRS:
    try:
      first = sequence_dirs(root, split)[0]
    except errors.DataFileError:
      continue
    seq = rvt_format.RVTSequence(first, repr_name)
    return int(seq.height), int(seq.width)
  sequence_dirs(root, "train")  # raises, naming the folders looked at
  raise AssertionError("unreachable")


def problems(config) -> list[str]:
  """What `data.source=rvt` needs of the config (no file is opened)."""
  from evdg.core import sensors  # pylint: disable=g-import-not-at-top
  out = []
  d = config.data
  if not d.get("rvt_dir", ""):
    out.append("data.rvt_dir must name the folder of RVT's preprocessed "
               "train/ val/ test/ when data.source=rvt")
  try:
    _, n_bins = parse_repr(d.get("rvt_repr", rvt_format.DEFAULT_REPR))
    if n_bins != d.n_bins:
      out.append(f"data.n_bins={d.n_bins} but data.rvt_repr="
                 f"{d.rvt_repr!r} holds {n_bins} bins")
  except ValueError as e:
    out.append(f"data.rvt_repr: {e}")
  try:
    names = sensors.parse_mixture(config.mixture, validate_names=False)[0]
  except (ValueError, TypeError, KeyError):
    return out  # reported by config_check
  if len(names) != 1 or names[0] not in DATASETS:
    out.append(f"mixture.names={','.join(names)!r} must be one dataset "
               f"name, {' or '.join(DATASETS)}, when data.source=rvt (it "
               "names the results)")
  return out

