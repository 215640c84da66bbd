"""A small random dataset held in memory, for training tests.

Schema examples (`data_pipeline.schema`) at the smoke preset's size, one
sequence per (split, configuration): events scattered over the frame and
denser inside one or two moving boxes. Nothing is generated on disk, so a
test of the trainer needs neither the world nor the simulator.
"""

import numpy as np

from data_pipeline import schema
from evdg.data import input_pipeline
from evdg.events.types import make_events

HEIGHT, WIDTH = 90, 160
WINDOW_US = 50_000
SPLITS = ("train", "validation", "test")


def sequence(config: str, split: str, frames: int = 10,
             seed: int = 0) -> list[dict]:
  """One sequence of `frames` label frames (20 Hz, 50 ms windows)."""
  rng = np.random.default_rng([seed, SPLITS.index(split),
                               sum(map(ord, config))])
  sid = f"mem-{config}-{split}"
  n_boxes = 1 + int(rng.integers(2))
  xy = rng.uniform([5, 5], [100, 50], (n_boxes, 2))
  wh = rng.uniform([14, 10], [40, 30], (n_boxes, 2))
  v = rng.uniform(-2, 2, (n_boxes, 2))
  out = []
  for k in range(frames):
    t_end = (k + 1) * WINDOW_US
    boxes = np.concatenate([np.clip(xy + k * v, 0, [WIDTH, HEIGHT] - wh),
                            wh], 1).astype(np.float32)
    n_bg, n_obj = 300, 400
    x = [rng.integers(0, WIDTH, n_bg)]
    y = [rng.integers(0, HEIGHT, n_bg)]
    for bx, by, bw, bh in boxes:
      x.append(rng.integers(int(bx), int(bx + bw), n_obj))
      y.append(rng.integers(int(by), int(by + bh), n_obj))
    x, y = np.concatenate(x), np.concatenate(y)
    t = np.sort(rng.integers(t_end - WINDOW_US, t_end, x.size))
    events = make_events(t, x, y, rng.integers(0, 2, x.size))
    out.append(schema.make_example(
        events=events, boxes=boxes, labels=np.zeros(n_boxes, np.int32),
        config=config, town=0, route=0, sequence_id=sid, frame_index=k,
        t_start_us=t_end - WINDOW_US, t_end_us=t_end, height=HEIGHT,
        width=WIDTH))
  return out


def dataset(configs, frames: int = 10,
            seed: int = 0) -> input_pipeline.InMemoryDataset:
  """An `InMemoryDataset` with one sequence per split and configuration."""
  return input_pipeline.InMemoryDataset(
      {split: [ex for c in configs for ex in sequence(c, split, frames,
                                                      seed)]
       for split in SPLITS})
