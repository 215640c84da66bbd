"""Tiny real-data layouts and configs for tests: an RVT-preprocessed Gen1
dataset written to disk, and the smoke config on a Gen1-like source."""

import numpy as np

from configs import joint
from data_pipeline import rvt_format
from evdg.events import io as evio

HEIGHT, WIDTH = 64, 96
FRAMES = 6  # label frames per sequence
SPLIT_DIRS = ("train", "val", "test")


def _frame_boxes(rng, t_us):
  """1-2 Gen1-sized boxes (>= 10 px sides, diagonal >= 30 px) at t_us."""
  n = 1 + int(rng.integers(2))
  b = np.zeros(n, evio.BBOX_DTYPE)
  for i in range(n):
    w, h = rng.uniform(24, 40), rng.uniform(20, 30)
    b[i] = (t_us, rng.uniform(0, WIDTH - w), rng.uniform(0, HEIGHT - h), w,
            h, int(rng.integers(2)), i, 1.0)
  return b


def write_dataset(root, sequences_per_split: int = 2) -> dict:
  """A tiny RVT-layout Gen1 dataset under root/{train,val,test}/.

  Each sequence has 2 FRAMES histograms of 50 ms from t = 1 s (past Gen1's
  0.5 s evaluation skip) and a label frame at every second one.

  Returns:
    {sequence id: (histograms uint8 [N, 20, H, W], frame_repr int64 [F])}.
  """
  stored = {}
  for s, split in enumerate(SPLIT_DIRS):
    for q in range(sequences_per_split):
      rng = np.random.default_rng([s, q])
      n = 2 * FRAMES
      hist = rng.integers(0, 11, (n, 20, HEIGHT, WIDTH)).astype(np.uint8)
      repr_t = 1_000_000 + 50_000 * np.arange(1, n + 1, dtype=np.int64)
      frame_repr = np.arange(1, n, 2, dtype=np.int64)
      sid = f"{split}_seq{q}"
      rvt_format.write_rvt_sequence(
          root / split / sid, hist, repr_t, frame_repr,
          [_frame_boxes(rng, repr_t[r]) for r in frame_repr])
      stored[sid] = (hist, frame_repr)
  return stored


def gen1_config(source: str, **data):
  """The smoke config on a Gen1-like source (`data.source=source`, the
  `data` fields given): mixture gen1, 2 classes, Gen1's protocol (skip
  0.5 s, min diagonal 30, min side 10)."""
  c = joint.get_config("smoke")
  c.progress = False
  c.data.source = source
  for k, v in data.items():
    c.data[k] = v
  c.mixture.names, c.mixture.weights = "gen1", "1.0"
  c.model.num_classes = 2  # Gen1: car, pedestrian
  c.eval.protocol = "gen1"
  return c


def rvt_config(root, **data):
  """The smoke config on the tiny RVT dataset at `root`."""
  return gen1_config("rvt", **{"rvt_dir": str(root), **data})
