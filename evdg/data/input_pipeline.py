"""[B, L] sequence batches over a mixture of sensor configurations.

The sampler decides, for every step and batch row ("slot"), which sensor
configuration, sequence and frames the row gets; the collate step loads those
frames and pads them to fixed shapes, so the jitted train step compiles once
per event-count bucket.

Sampling modes (RVT's; docs/models.md, "Training"):
  random  each row draws a configuration from the mixture, a sequence of that
          configuration's split and L consecutive frames; state reset.
  stream  each row walks through whole sequences in consecutive L-chunks with
          the recurrent state carried; a new sequence (configuration drawn
          from the mixture) resets the state.
  mixed   the first `B - round(B/2)` rows stream, the rest are random (RVT
          puts stream rows first).

Determinism and resumption: every random draw comes from
`np.random.default_rng((seed, step, row, purpose))`, so the stream is a pure
function of the seed, the step and the stream slots' positions. `state()`
returns those positions as JSON; `restore()` puts them back.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Protocol, Sequence

import numpy as np

from evdg.events import padding


class FrameSource(Protocol):
  """What the sampler needs from a dataset (one split, several configs)."""

  def sequences(self, config: str) -> Sequence[str]:
    """Sequence ids of `config`, in a fixed order."""

  def num_frames(self, config: str, sequence_id: str) -> int:
    """Number of label frames of a sequence."""

  def frame(self, config: str, sequence_id: str, index: int) -> dict:
    """One schema example (see data_pipeline/schema.py), or one with a
    ready `histogram` uint8 [2 n_bins, H, W] in place of `events` (see
    `collate`)."""


class Dataset(Protocol):
  """What training and evaluation need from a dataset: its frame size and
  a `FrameSource` per split (`data_pipeline.sources` has the built-in
  ones, `InMemoryDataset` is the smallest).

  Attributes:
    names_are_sensors: True when the configuration names are the sensor
      configurations of `evdg.core.sensors` (the generated dataset); False for
      recordings, whose "configuration" is their source (e.g. "gen1").
  """

  names_are_sensors: bool

  def frame_size(self) -> tuple[int, int]:
    """(height, width) of every frame, in pixels."""

  def split(self, split: str, names: Sequence[str]) -> FrameSource:
    """The frames of `split` ("train", "validation", "test") of the
    configurations `names`."""


@dataclasses.dataclass(frozen=True)
class Slot:
  """Where one batch row is: configuration, sequence, first frame of the
  chunk, whether the recurrent state must be reset at the chunk start,
  whether the row streams, and the seed of its augmentation (constant over
  a streamed sequence, so all its chunks get the same transform)."""
  config: str
  sequence_id: str
  start: int
  reset: bool
  stream: bool = False
  aug_seed: int = 0


class MixtureSampler:
  """Chooses the (configuration, sequence, frames) of every batch row."""

  def __init__(self, source: FrameSource, names: Sequence[str],
               weights: Sequence[float], batch_size: int, seq_len: int,
               mode: str = "mixed", seed: int = 0):
    if mode not in ("random", "stream", "mixed"):
      raise ValueError(f"unknown sampling mode {mode!r}")
    if batch_size < 1 or seq_len < 1:
      raise ValueError("batch_size and seq_len must be >= 1")
    self.source = source
    self.names = tuple(names)
    w = np.asarray(weights, np.float64)
    self.weights = w / w.sum()
    self.batch_size, self.seq_len, self.seed = batch_size, seq_len, seed
    # Per configuration: the sequences long enough for one chunk.
    self.seqs = {}
    for n in self.names:
      ok = [s for s in source.sequences(n)
            if source.num_frames(n, s) >= seq_len]
      if not ok:
        raise ValueError(
            f"configuration {n!r} has no sequence with >= {seq_len} frames")
      self.seqs[n] = ok
    if mode == "random":
      n_stream = 0
    elif mode == "stream":
      n_stream = batch_size
    else:
      n_stream = batch_size - min(round(batch_size / 2), batch_size - 1)
    self.n_stream = n_stream
    self.step = 0
    self.streams: list[dict | None] = [None] * n_stream

  def _rng(self, step, row, purpose):
    return np.random.default_rng((self.seed, step, row, purpose))

  def _draw_sequence(self, rng):
    name = self.names[rng.choice(len(self.names), p=self.weights)]
    seq = self.seqs[name][rng.integers(len(self.seqs[name]))]
    return name, seq

  def next_slots(self) -> list[Slot]:
    """The slots of the next batch (advances the sampler)."""
    step, L = self.step, self.seq_len
    slots = []
    for b in range(self.batch_size):
      if b < self.n_stream:
        s = self.streams[b]
        if s is None or s["pos"] + L > self.source.num_frames(
            s["config"], s["seq"]):
          rng = self._rng(step, b, 1)
          name, seq = self._draw_sequence(rng)
          s = {"config": name, "seq": seq, "pos": 0,
               "aug_seed": int(rng.integers(2**31 - 1))}
          reset = True
        else:
          reset = False
        slots.append(Slot(s["config"], s["seq"], s["pos"], reset, True,
                          s["aug_seed"]))
        self.streams[b] = dict(s, pos=s["pos"] + L)
      else:
        rng = self._rng(step, b, 0)
        name, seq = self._draw_sequence(rng)
        n = self.source.num_frames(name, seq)
        start = int(rng.integers(n - L + 1))
        slots.append(Slot(name, seq, start, True, False,
                          int(rng.integers(2**31 - 1))))
    self.step += 1
    return slots

  def state(self) -> dict:
    return {"step": self.step, "streams": list(self.streams)}

  def restore(self, state: dict) -> None:
    self.step = int(state["step"])
    self.streams = [None if s is None else dict(s) for s in state["streams"]]
    if len(self.streams) != self.n_stream:
      raise ValueError("sampler state does not match the batch layout")


def input_kind(frames: Sequence[Sequence[dict]]) -> str:
  """What the [B][L] examples carry: "events", ready "histogram"s, or the
  "frames" of their window (the step simulates them); a mix is refused
  (one batch, one input)."""
  kinds = {"histogram" if "histogram" in f else
           "frames" if "frames" in f else "events"
           for row in frames for f in row}
  if len(kinds) > 1:
    raise ValueError(f"a batch mixes examples with {' and '.join(sorted(kinds))}")
  return kinds.pop()


# The smallest padded change count of an in-step batch (all rows' changed
# pixels per frame; powers of two above it, each compiling the in-step
# simulation once, `evdg.training.step.make_sim_fn`).
MIN_CHANGES = 1 << 16


def _consecutive(row: Sequence[dict]) -> bool:
  """Whether each window of a row starts where the one before it ended."""
  return all(int(b["prior_time_us"]) == int(a["frame_times_us"][-1])
             for a, b in zip(row, row[1:]))


def _sim_block(frames: Sequence[Sequence[dict]],
               min_changes: int = MIN_CHANGES) -> dict[str, np.ndarray]:
  """The `sim` block of a batch of frame examples (`model_input.
  simulated_histograms` reads it): every row's frames from the one before
  its chunk to its last window's label frame, as one list of changes per
  frame (`sim_histogram.batch_deltas`)."""
  from evdg.events import sim_histogram  # pylint: disable=g-import-not-at-top
  bucket = lambda most: sim_histogram.change_bucket(most, min_changes)
  if all(_consecutive(row) and all("frame_changes" in f for f in row)
         for row in frames):
    # The loader's kept changes: each window's are against the frame
    # before it, which in a row of consecutive windows is the previous
    # window's last frame, so they are `batch_deltas` of the joined frames.
    idx, val, _ = sim_histogram.assemble_deltas(
        [[d for f in row for d in f["frame_changes"]] for row in frames],
        frames[0][0]["prior_frame"].size, bucket)
  else:
    grays = [np.concatenate([row[0]["prior_frame"][None]]
                            + [f["frames"] for f in row]) for row in frames]
    idx, val, _ = sim_histogram.batch_deltas(grays, bucket)
  L, P = len(frames[0]), frames[0][0]["frames"].shape[0]
  size = idx.shape[1]
  setting = lambda field: np.stack([np.asarray(
      getattr(row[0]["sim_setting"], field), np.uint32) for row in frames])
  return {
      "idx": idx.reshape(L, P, size), "val": val.reshape(L, P, size),
      "times": np.stack([np.stack([f["frame_times_us"] for f in row])
                         for row in frames]).astype(np.int32),
      "first": np.stack([row[0]["prior_frame"] for row in frames]),
      "first_time": np.asarray([row[0]["prior_time_us"] for row in frames],
                               np.int32),
      "pos_threshold": setting("pos_threshold"),
      "neg_threshold": setting("neg_threshold"),
      "refractory_us": setting("refractory_us"),
  }


def collate(frames: Sequence[Sequence[dict]], max_boxes: int,
            config_index: dict[str, int], min_events: int = 4096,
            max_events: int | None = None) -> dict[str, Any]:
  """Pads a [B][L] grid of schema examples into fixed-shape arrays.

  A source whose examples carry a ready `histogram` (uint8 [2 n_bins, H,
  W], e.g. RVT's preprocessed data, `data_pipeline.rvt_source`) instead of
  `events` gets `histograms` in the batch and no `events`: the histograms
  are stacked as stored, nothing is recomputed or clipped. A source whose
  examples carry their window's `frames` (in-step simulation,
  `randomized_source.InStepFrames`) gets a `sim` block instead
  (`_sim_block`: the rows' frame changes, times, first frames and sensor
  settings), which the training step simulates.

  Args:
    frames: frames[b][l] = schema example (all of one resolution, all with
      `events`, all with `histogram` or all with `frames`).
    max_boxes: M, boxes per frame are padded (or, if more, the largest kept).
    config_index: configuration name -> integer id (for per-config logging).
    min_events: the smallest event bucket (`padding.bucket_size`).
    max_events: if set, a hard cap on the bucket; a window with more events
      raises (nothing is ever dropped silently).
  Returns:
    dict with
      events    {t int32 us since the window start, x, y uint16, p uint8,
                 valid bool}, each [B, L, N] (`padding.pad_events` rows),
                 or, for given histograms,
      histograms uint8 [B, L, 2 n_bins, H, W], or, for frames,
      sim       {idx int32 / val uint8 [L, P, M] the changes of all rows,
                 times int32 [B, L, P], first uint8 [B, Hs, Ws],
                 first_time int32 [B], pos_threshold / neg_threshold /
                 refractory_us uint32 [B, 2]},
      window_us int32 [B, L] window lengths in microseconds,
      boxes     float32 [B, L, M, 4] (x, y, w, h) top-left pixels,
      labels    int32 [B, L, M], box_valid bool [B, L, M],
      config_id int32 [B], frame_index int32 [B, L].
  """
  B, L = len(frames), len(frames[0])
  kind = input_kind(frames)
  given = kind != "events"
  out = {
      "window_us": np.zeros((B, L), np.int32),
      "boxes": np.zeros((B, L, max_boxes, 4), np.float32),
      "labels": np.zeros((B, L, max_boxes), np.int32),
      "box_valid": np.zeros((B, L, max_boxes), bool),
      "config_id": np.zeros((B,), np.int32),
      "frame_index": np.zeros((B, L), np.int32),
  }
  if kind == "histogram":
    out["histograms"] = np.stack([np.stack([f["histogram"] for f in row])
                                  for row in frames])
  elif kind == "frames":
    out["sim"] = _sim_block(frames)
  else:
    most = max(f["events"].shape[0] for row in frames for f in row)
    n = padding.bucket_size(most, min_events)
    if max_events is not None and n > max_events:
      raise ValueError(f"a window holds {most} events, more than "
                       f"max_events={max_events}")
    out["events"] = events = {
        "t": np.zeros((B, L, n), np.int32),
        "x": np.zeros((B, L, n), np.uint16),
        "y": np.zeros((B, L, n), np.uint16),
        "p": np.zeros((B, L, n), np.uint8),
        "valid": np.zeros((B, L, n), bool),
    }
  for b, row in enumerate(frames):
    out["config_id"][b] = config_index[row[0]["config"]]
    for l, f in enumerate(row):
      if not given:
        padding.pad_events(f["events"], n, f["t_start_us"],
                           out={k: v[b, l] for k, v in events.items()})
      out["window_us"][b, l] = f["t_end_us"] - f["t_start_us"]
      out["frame_index"][b, l] = f["frame_index"]
      m = f["boxes"].shape[0]
      boxes, labels = f["boxes"], f["labels"]
      if m > max_boxes:
        # Keep the largest boxes; the rest cannot be represented.
        keep = np.argsort(-(boxes[:, 2] * boxes[:, 3]), kind="stable")
        keep = np.sort(keep[:max_boxes])
        boxes, labels, m = boxes[keep], labels[keep], max_boxes
      out["boxes"][b, l, :m] = boxes
      out["labels"][b, l, :m] = labels
      out["box_valid"][b, l, :m] = True
  return out


class BatchIterator:
  """Sampler + collate: yields (slots, batch) for training.

  Under multi-process training every process runs the same sampler (it is a
  pure function of the seed) but loads only its own rows `rows = (lo, hi)`
  of each global batch; `agree` then makes the padded event count the same
  on every process (the shapes of the global batch must match).
  """

  def __init__(self, source: FrameSource, sampler: MixtureSampler,
               max_boxes: int, min_events: int = 4096,
               max_events: int | None = None,
               rows: tuple[int, int] | None = None,
               agree: Callable[[int], int] | None = None):
    """Args:
      source, sampler: where the frames come from and which ones.
      max_boxes, min_events, max_events: as in `collate`.
      rows: the rows [lo, hi) of the batch to load (default all).
      agree: maps this process's needed bucket to the one used everywhere
        (e.g. the maximum over processes; a collective, called once per
        batch). Default: the local bucket.
    """
    self.source, self.sampler = source, sampler
    self.max_boxes, self.min_events = max_boxes, min_events
    self.max_events = max_events
    self.rows = rows or (0, sampler.batch_size)
    self.agree = agree
    self.config_index = {n: i for i, n in enumerate(sampler.names)}
    # High-water mark of the event bucket: it only grows, so the jitted
    # step recompiles at most a few times early in a run, never back and
    # forth between bucket sizes.
    self.bucket = min_events

  def __iter__(self):
    return self

  def __next__(self) -> tuple[list[Slot], dict[str, Any]]:
    """The next batch's slots (all rows) and its arrays (rows `rows`)."""
    all_slots = self.sampler.next_slots()
    slots = all_slots[self.rows[0]:self.rows[1]]
    L = self.sampler.seq_len
    frames = [[self.source.frame(s.config, s.sequence_id, s.start + l)
               for l in range(L)] for s in slots]
    bucket = self.bucket
    given = input_kind(frames) != "events"
    if self.agree is not None and not given:
      most = max(f["events"].shape[0] for row in frames for f in row)
      bucket = self.agree(padding.bucket_size(most, bucket))
    batch = collate(frames, self.max_boxes, self.config_index,
                    bucket, self.max_events)
    if not given:
      self.bucket = batch["events"]["t"].shape[-1]
    batch["reset"] = np.asarray([s.reset for s in slots], bool)
    batch["stream_row"] = np.asarray([s.stream for s in slots], bool)
    batch["aug_seed"] = np.asarray([s.aug_seed for s in slots], np.int32)
    return all_slots, batch


class Prefetcher:
  """Prepares the next batches in a background thread while the device
  trains on the current one.

  A bounded queue of `depth` batches sits between the producer (the
  `BatchIterator`: sampling, reading, collating) and the training loop.
  The sampler runs ahead of training by up to `depth + 1` batches, so what
  a checkpoint must save is `consumed_state()`: the sampler's state right
  after the last batch the loop took, which resumes exactly where training
  stopped (the producer's own position is further on). The batches, and so
  every number of a run, are those of the iterator alone.

  Args:
    batches: a `BatchIterator` (or any iterator of (slots, batch) whose
      `sampler.state()` is the position after the batch just made).
    depth: batches kept ready (>= 1).
  """

  def __init__(self, batches: BatchIterator, depth: int = 2):
    import queue  # pylint: disable=g-import-not-at-top
    import threading  # pylint: disable=g-import-not-at-top
    if depth < 1:
      raise ValueError(f"depth must be >= 1, got {depth}")
    self.batches = batches
    self._queue = queue.Queue(maxsize=depth)
    self._stop = threading.Event()
    self._consumed = _copy_state(batches.sampler.state())
    self._thread = threading.Thread(target=self._produce, daemon=True,
                                    name="evdg-prefetch")
    self._thread.start()

  def _produce(self) -> None:
    import queue  # pylint: disable=g-import-not-at-top
    while not self._stop.is_set():
      try:
        slots, batch = next(self.batches)
        item = (slots, batch, _copy_state(self.batches.sampler.state()))
      except BaseException as e:  # pylint: disable=broad-except
        item = e  # raised in the consumer, at the batch it belongs to
      while not self._stop.is_set():
        try:
          self._queue.put(item, timeout=0.1)
          break
        except queue.Full:
          continue
      if isinstance(item, BaseException):
        return

  def __iter__(self):
    return self

  def __next__(self) -> tuple[list[Slot], dict[str, Any]]:
    item = self._queue.get()
    if isinstance(item, BaseException):
      raise item
    slots, batch, self._consumed = item
    return slots, batch

  def consumed_state(self) -> dict:
    """The sampler state after the last batch `__next__` returned."""
    return _copy_state(self._consumed)

  def close(self) -> None:
    """Stops the producer (a batch it is making is finished, then
    dropped)."""
    self._stop.set()
    self._thread.join()


def _copy_state(state: dict) -> dict:
  """A sampler state that later sampling cannot change."""
  import copy  # pylint: disable=g-import-not-at-top
  return copy.deepcopy(state)


class InMemorySource:
  """A `FrameSource` over a list of schema examples held in memory.

  Frames are grouped by (config, sequence_id) and ordered by frame_index;
  the indices of a sequence must be consecutive (0..n-1 after sorting).
  """

  def __init__(self, examples):
    self._frames: dict[tuple[str, str], list[dict]] = {}
    for ex in examples:
      self._frames.setdefault((ex["config"], ex["sequence_id"]), []).append(ex)
    for key, fs in self._frames.items():
      fs.sort(key=lambda f: f["frame_index"])
      idx = [f["frame_index"] for f in fs]
      if idx != list(range(idx[0], idx[0] + len(idx))):
        raise ValueError(f"sequence {key} has missing or repeated frames")

  def configs(self) -> list[str]:
    return sorted({c for c, _ in self._frames})

  def sequences(self, config):
    seqs = sorted(s for c, s in self._frames if c == config)
    if not seqs:
      raise ValueError(f"no sequences for configuration {config!r}")
    return seqs

  def num_frames(self, config, sequence_id):
    return len(self._frames[(config, sequence_id)])

  def frame(self, config, sequence_id, index):
    return self._frames[(config, sequence_id)][index]


class InMemoryDataset:
  """A `Dataset` over schema examples held in memory, per split."""

  def __init__(self, splits: dict[str, Sequence[dict]],
               names_are_sensors: bool = True):
    """Args:
      splits: {split: schema examples} (any order; see `InMemorySource`).
      names_are_sensors: as the `Dataset` attribute.
    """
    if not any(splits.values()):
      raise ValueError("InMemoryDataset needs at least one example")
    self._splits = {k: list(v) for k, v in splits.items()}
    self.names_are_sensors = names_are_sensors

  def frame_size(self) -> tuple[int, int]:
    first = next(ex for v in self._splits.values() for ex in v)
    return int(first["height"]), int(first["width"])

  def split(self, split: str, names: Sequence[str]) -> InMemorySource:
    examples = [ex for ex in self._splits.get(split, ())
                if ex["config"] in set(names)]
    if not examples:
      raise ValueError(f"no {split} examples of {list(names)}")
    return InMemorySource(examples)


def open_split(data: Dataset, split: str, names: Sequence[str],
               train_sequences: str = "") -> FrameSource:
  """`data.split(split, names)`, restricted on the training split to the
  sequence positions of `train_sequences` (`config.data.train_sequences`:
  '' = all, '0', '0,3', '0-2'; the overfit check trains and evaluates on
  one sequence)."""
  src = data.split(split, names)
  positions = parse_positions(train_sequences)
  if split == "train" and positions:
    src = SubsetSource(src, positions)
  return src


class SubsetSource:
  """A `FrameSource` restricted to some sequences of another one.

  Used by the overfit check (train and evaluate on one sequence) and by
  experiments that vary the amount of training data. Sequences are picked
  by their position in `source.sequences(config)`, so the same positions
  select the same places in every configuration.
  """

  def __init__(self, source: FrameSource, positions: Sequence[int]):
    """Args:
      source: the full FrameSource.
      positions: indices into each configuration's sequence list (>= 0).
    """
    if not positions:
      raise ValueError("SubsetSource needs at least one sequence position")
    if any(p < 0 for p in positions):
      raise ValueError(f"sequence positions must be >= 0, got {positions}")
    self._source = source
    self._positions = tuple(dict.fromkeys(int(p) for p in positions))

  def sequences(self, config):
    seqs = list(self._source.sequences(config))
    bad = [p for p in self._positions if p >= len(seqs)]
    if bad:
      raise ValueError(f"configuration {config!r} has {len(seqs)} sequences;"
                       f" positions {bad} do not exist")
    return [seqs[p] for p in self._positions]

  def num_frames(self, config, sequence_id):
    return self._source.num_frames(config, sequence_id)

  def frame(self, config, sequence_id, index):
    return self._source.frame(config, sequence_id, index)


def parse_positions(spec: str) -> list[int]:
  """'' -> [] (all sequences); '0,3' -> [0, 3]; '0-2' -> [0, 1, 2]."""
  out = []
  for item in (spec or "").split(","):
    item = item.strip()
    if not item:
      continue
    lo, sep, hi = item.partition("-")
    try:
      a = int(lo)
      b = int(hi) if sep else a
    except ValueError as e:
      raise ValueError(f"sequence positions {spec!r}: expected integers or "
                       "ranges like 0,3 or 0-2") from e
    if b < a:
      raise ValueError(f"sequence positions {spec!r}: empty range {item!r}")
    out.extend(range(a, b + 1))
  return out
