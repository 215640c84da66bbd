"""Detection on a recording: its windows streamed through a trained model.

A recording (an event file of any format `evdg.events.io.open_events`
reads: Prophesee DAT or RAW EVT 2.0 / 3.0, HDF5, AEDAT4;
`evdg.events.windows`) is cut into consecutive windows of any length;
the windows go through the detector in chunks of L with the recurrent state carried from chunk to chunk (reset
once, at the start), exactly as the streaming evaluation runs a sequence
(`evdg.evaluation.streaming.run_chunk`, batch of one). Each window yields every
detection that survives the evaluation's confidence threshold and NMS;
`select` then keeps those above a score.

Window length. A model sees its input as steps of the window it was
trained on. An LSTM has no notion of time per step; an S5 layer
discretises with Δ = step_scale · exp(log_step), so a window k times the
trained one is a step k times as long: `step_scale = window / trained
window` (`step_scaled_model`; SSMS's f_train / f_test).

Frame. The model's input size is the trained one (`config.json`). A
recording whose sensor is larger than that is refused, naming both sizes,
unless `crop=True`, which keeps the events inside the trained frame (the
top-left H x W pixels) and drops the rest. A recording whose header does
not declare its size is checked event by event against the trained frame
(an event outside it raises with its byte offset), or with `crop` cropped.

Latency (`Latency`): per chunk of windows, the jitted step alone (blocked
until its outputs are ready: histograms, detector, decoding, NMS) and end
to end (reading the windows' events, the step, the boxes selected), each
divided by the chunk's windows; p50 / p99 over the chunks after the
first, which compiles.

Units: times int64 microseconds (absolute, the recording's clock), boxes
float pixels of the input frame, top-left x, y and size w, h.
"""

from __future__ import annotations

import time
from typing import Callable, Iterable, Iterator, Optional

import jax
import numpy as np

from evdg.core import errors
from evdg.evaluation import streaming as evaluation
from evdg.evaluation import window_length as eval_windows
from evdg.events import event_file as ef
from evdg.events import io as evio
from evdg.events import windows as windows_lib
from evdg.models import detector

# The configuration name the windows of a recording carry in a batch.
RECORDING = "recording"


def step_scaled_model(model_config, scale: float):
  """The detector of `model_config` with its S5 steps scaled by `scale`.

  Args:
    model_config: `config.model` of the trained run.
    scale: window length / trained window length (> 0). Ignored for LSTM
      backbones, which have no step length.

  Returns:
    A detector module taking the trained variables unchanged (step_scale
    is not a parameter).
  """
  if not scale > 0:
    raise ValueError(f"step scale must be > 0, got {scale}")
  # One rule for every re-windowed run (`eval_windows`): step_scale x scale.
  config, _ = eval_windows.scaled_model_config(model_config, scale, 1.0)
  return detector.from_config(config)


def open_recording(path, *, height: int, width: int, crop: bool = False,
                   truncate: bool = False,
                   format: Optional[str] = None) -> ef.EventFile:  # pylint: disable=redefined-builtin
  """Opens a recording of any format for a model trained at height x width.

  Args:
    path: the event file (DAT, RAW EVT 2.0 / 3.0, HDF5, AEDAT4).
    height, width: the trained input size (pixels).
    crop: accept a larger sensor (the events outside are dropped later by
      `crop_events`).
    truncate: drop a trailing partial record / word instead of raising.
    format: an `evio.FORMATS` key, None / "auto": from the content.

  Returns:
    The `EventFile`; its coordinate check is the header's size, or the
    trained frame when the header has none (and `crop` is off).

  Raises:
    DataFileError: a damaged file (see `evio.open_events`), or a sensor
      larger than the trained frame without `crop`.
  """
  f = evio.open_events(path, format=format, truncate=truncate,
                       default_size=(width, height))
  if crop and not f.size_declared and f.self_describing:
    # No declared size: the crop drops what lies outside the frame.
    f.width = f.height = None
  over = ((f.width or 0) > width) or ((f.height or 0) > height)
  if over and not crop:
    f.close()
    raise errors.DataFileError(
        f"{f.path}: a {f.width}x{f.height} recording, but the model "
        f"was trained at {width}x{height} (W x H); pass --crop to keep the "
        "top-left part of the frame, or use a model trained at the "
        "recording's size")
  return f


def crop_events(events: np.ndarray, height: int, width: int) -> np.ndarray:
  """The EVENT_DTYPE events with x < width and y < height (same order)."""
  keep = (events["x"] < width) & (events["y"] < height)
  return events if keep.all() else events[keep]


def recording_windows(events_file: ef.EventFile, window_us: int, *,
                      height: int, width: int, crop: bool = False,
                      chunk_events: int = windows_lib.DEFAULT_CHUNK_EVENTS
                      ) -> Iterator[tuple[int, int, np.ndarray]]:
  """`windows.event_windows` of a recording, cropped to the trained frame
  with `crop` (otherwise `open_recording` has checked the size)."""
  for t0, t1, ev in windows_lib.event_windows(events_file, window_us,
                                              chunk_events=chunk_events):
    yield t0, t1, crop_events(ev, height, width) if crop else ev


def predict_windows(model, variables,
                    windows: Iterable[tuple[int, int, np.ndarray]], *,
                    height: int, width: int, data_cfg, eval_cfg,
                    seq_len: Optional[int] = None,
                    eval_step=None,
                    latency: Optional["Latency"] = None) -> Iterator[dict]:
  """Streams windows through the detector with the state carried.

  Args:
    model, variables: the trained detector (see `step_scaled_model`).
    windows: (t_start_us, t_end_us, events) in time order, consecutive.
    height, width: the input size.
    data_cfg, eval_cfg: `config.data` (histograms, `min_events`) and
      `config.eval` (thresholds, `seq_len`).
    seq_len: windows per jitted call (default `eval_cfg.seq_len`); the
      last chunk is padded by repeating its last window, whose outputs
      are dropped.
    eval_step: a compiled step to reuse (`evaluation.make_eval_step`).
    latency: a `Latency` that gets each chunk's times (model only and end
      to end; the latter includes the caller's work on the yielded
      windows, done before it asks for the next one).

  Yields:
    One dict per window, in order: `t_start_us`, `t_end_us`, `events`
    (the window's events as given), `det_boxes` float32 [K, 4] xywh,
    `det_scores` float32 [K] (the `eval.score`), `det_labels` int32 [K]:
    every NMS survivor, as `evaluation.predict_split` reports them.
  """
  if eval_step is None:
    eval_step = evaluation.eval_step_from_config(
        model, eval_cfg=eval_cfg, data_cfg=data_cfg, height=height,
        width=width)
  seq_len = int(seq_len or eval_cfg.seq_len)
  rnn = evaluation.initial_state(model, variables, 1, height, width)
  first, chunk = True, []
  no_boxes = np.zeros((0, 4), np.float32)
  clock = latency.clock if latency is not None else time.perf_counter
  step_s = []

  def timed_step(*args):
    t = clock()
    out = eval_step(*args)
    jax.block_until_ready(out)  # the step alone, not the host's copies
    step_s.append(clock() - t)
    return out

  def flush():
    nonlocal rnn, first
    grid = [chunk + [chunk[-1]] * (seq_len - len(chunk))]
    dets, rnn = evaluation.run_chunk(
        timed_step if latency is not None else eval_step, variables, rnn,
        grid, reset=first, min_events=data_cfg.min_events)
    first = False
    for f, (boxes, scores, labels) in zip(chunk, dets[0]):
      yield {"t_start_us": f["t_start_us"], "t_end_us": f["t_end_us"],
             "events": f["events"], "det_boxes": boxes,
             "det_scores": scores, "det_labels": labels}

  def flush_timed(t_chunk):
    step_s.clear()
    yield from flush()
    # The caller has handled every window of the chunk by now.
    if latency is not None:
      latency.add_chunk(len(chunk), sum(step_s), clock() - t_chunk)

  t_chunk = clock()
  for k, (t0, t1, ev) in enumerate(windows):
    chunk.append({"events": ev, "t_start_us": int(t0), "t_end_us": int(t1),
                  "config": RECORDING, "frame_index": k, "boxes": no_boxes,
                  "labels": np.zeros((0,), np.int32)})
    if len(chunk) == seq_len:
      yield from flush_timed(t_chunk)
      chunk = []
      t_chunk = clock()
  if chunk:
    yield from flush_timed(t_chunk)


def select(pred: dict, score_threshold: float = 0.0,
           max_detections: Optional[int] = None) -> dict:
  """The detections of one window with a score (`det_scores`, the run's
  `eval.score`) >= the threshold, the `max_detections` highest by it
  (COCO's maxDets rule) when given.

  Returns a copy of `pred` with `det_boxes`, `det_scores`, `det_labels`
  filtered (the order by decreasing score when capped).
  """
  scores = pred["det_scores"]
  keep = np.flatnonzero(scores >= score_threshold)
  if max_detections is not None and max_detections < 1:
    raise ValueError(f"max_detections must be >= 1, got {max_detections}")
  if max_detections is not None and keep.size > max_detections:
    keep = keep[np.argsort(-scores[keep], kind="stable")[:max_detections]]
  return dict(pred, **{k: pred[k][keep] for k in ("det_boxes", "det_scores",
                                                   "det_labels")})


def to_bbox_array(preds: Iterable[dict]) -> np.ndarray:
  """Detections per window -> Prophesee's box layout, `io.BBOX_DTYPE` [M].

  Each box gets t = its window's end (us; the label time of a window
  [t - w, t)), x, y, w, h in pixels, class_id, class_confidence = the
  detection score (the run's `eval.score`) and track_id 0 (no tracking).
  """
  rows = []
  for p in preds:
    b = np.zeros(len(p["det_scores"]), evio.BBOX_DTYPE)
    b["t"] = p["t_end_us"]
    for i, k in enumerate("xywh"):
      b[k] = p["det_boxes"][:, i]
    b["class_id"] = p["det_labels"]
    b["class_confidence"] = p["det_scores"]
    rows.append(b)
  return np.concatenate(rows) if rows else np.zeros(0, evio.BBOX_DTYPE)


def boxes_at(gt: np.ndarray, t_start_us: int, t_end_us: int
             ) -> tuple[np.ndarray, np.ndarray]:
  """The ground truth a window [t_start_us, t_end_us) shows.

  Args:
    gt: `BBOX_DTYPE` [M] (`io.read_boxes_npy`), any order.
    t_start_us, t_end_us: the window.

  Returns:
    (boxes float32 [K, 4] xywh, labels int32 [K]) of the latest label time
    t with t_start_us < t <= t_end_us (a label at t describes the events
    up to t, as the schema's windows end at their label time); empty when
    no label time falls there.
  """
  ts = gt["t"]
  inside = (ts > t_start_us) & (ts <= t_end_us)
  if not inside.any():
    return np.zeros((0, 4), np.float32), np.zeros((0,), np.int32)
  rows = gt[inside & (ts == ts[inside].max())]
  boxes = np.stack([rows[k] for k in "xywh"], -1).astype(np.float32)
  return boxes, rows["class_id"].astype(np.int32)


class Throughput:
  """Counts windows and events over wall time, compilation apart.

  The first jitted call compiles (seconds on a CPU): `warm()` marks the
  end of the first chunk, and `summary` reports the rates with and
  without it.
  """

  def __init__(self, clock: Callable[[], float] = time.perf_counter):
    self._clock = clock
    self._t0 = clock()
    self.windows = self.events = 0
    self._warm: Optional[tuple[float, int, int]] = None

  def add(self, n_events: int) -> None:
    """Counts one predicted window of `n_events` events."""
    self.windows += 1
    self.events += int(n_events)

  def warm(self) -> None:
    """Marks the end of the first (compiling) chunk."""
    self._warm = (self._clock(), self.windows, self.events)

  def summary(self) -> dict:
    """{windows, events, seconds, windows_per_s, events_per_s} over the
    whole run, and `steady_windows_per_s`, `steady_events_per_s` after
    `warm()` (None when nothing followed it)."""
    now = self._clock()
    wall = max(now - self._t0, 1e-9)
    out = {"windows": self.windows, "events": self.events, "seconds": wall,
           "windows_per_s": self.windows / wall,
           "events_per_s": self.events / wall,
           "steady_windows_per_s": None, "steady_events_per_s": None}
    if self._warm is not None and self.windows > self._warm[1]:
      t, w, e = self._warm
      dt = max(now - t, 1e-9)
      out["steady_windows_per_s"] = (self.windows - w) / dt
      out["steady_events_per_s"] = (self.events - e) / dt
    return out


class Latency:
  """Per-window latency of a prediction pass, chunk by chunk.

  Each chunk of L windows adds its model-only time (the jitted step,
  blocked until ready) and its end-to-end time (reading the windows'
  events, the step, the selection of the boxes), each divided by L. The
  first chunk compiles the step and is left out of the percentiles.
  With L > 1 a window's boxes come out with its chunk's, so in a live
  stream a window also waits for the L - 1 windows after it; L = 1
  (`--seq_len=1`) measures a live stream's latency.
  """

  def __init__(self, clock: Callable[[], float] = time.perf_counter):
    self.clock = clock
    self._rows: list[tuple[int, float, float]] = []

  def add_chunk(self, n_windows: int, model_s: float, e2e_s: float) -> None:
    """Records one chunk of `n_windows` windows (times in seconds)."""
    self._rows.append((int(n_windows), float(model_s), float(e2e_s)))

  def summary(self) -> dict:
    """{model_ms_p50, model_ms_p99, e2e_ms_p50, e2e_ms_p99} per window
    over the chunks after the first (None when there is none),
    `first_chunk_ms` (the compiling one, per window), `chunks`,
    `timed_windows`."""
    out = {"chunks": len(self._rows), "timed_windows": 0,
           "first_chunk_ms": None}
    for k in ("model_ms_p50", "model_ms_p99", "e2e_ms_p50", "e2e_ms_p99"):
      out[k] = None
    if self._rows:
      n, _, e2e = self._rows[0]
      out["first_chunk_ms"] = 1e3 * e2e / max(n, 1)
    rows = self._rows[1:]
    if rows:
      n = np.asarray([r[0] for r in rows])
      # One sample per window: a chunk's per-window time, L times.
      for name, col in (("model", 1), ("e2e", 2)):
        per = np.repeat([1e3 * r[col] / max(r[0], 1) for r in rows], n)
        out[f"{name}_ms_p50"] = float(np.percentile(per, 50))
        out[f"{name}_ms_p99"] = float(np.percentile(per, 99))
      out["timed_windows"] = int(n.sum())
    return out


def predict_recording(model, variables, events_file: ef.EventFile,
                      window_us: int,
                      *, height: int, width: int, data_cfg, eval_cfg,
                      crop: bool = False, score_threshold: float = 0.0,
                      max_detections: Optional[int] = None,
                      chunk_events: int = windows_lib.DEFAULT_CHUNK_EVENTS,
                      progress: bool = True,
                      eval_step=None,
                      seq_len: Optional[int] = None
                      ) -> tuple[np.ndarray, dict]:
  """Predicts boxes over a whole recording, window by window.

  Args:
    model, variables: the trained detector (`step_scaled_model` for the
      window length).
    events_file: `open_recording`'s file.
    window_us: window length, microseconds.
    height, width, data_cfg, eval_cfg: as `predict_windows`.
    crop: drop the events outside the trained frame.
    score_threshold, max_detections: `select`.
    chunk_events: records per file read.
    progress: a tqdm bar over the windows (stderr).
    eval_step: a compiled step to reuse (`predict_windows`).
    seq_len: windows per jitted call (default `eval_cfg.seq_len`).

  Returns:
    (boxes, stats): `BBOX_DTYPE` [M] (`to_bbox_array`) and
    `Throughput.summary()` with `latency` (`Latency.summary()`, ms per
    window), `seq_len`, `recording_s` (the windows' span, s),
    `realtime_factor` (recording_s / wall time) and
    `steady_realtime_factor` (the same after the first chunk; None
    without one).
  """
  import tqdm  # pylint: disable=g-import-not-at-top
  # From here on the wall clock runs (a RAW file's time range is a pass).
  meter, latency, boxes = Throughput(), Latency(), []
  _, n = windows_lib.window_span(events_file, window_us)
  windows = recording_windows(events_file, window_us, height=height,
                              width=width, crop=crop,
                              chunk_events=chunk_events)
  seq_len = int(seq_len or eval_cfg.seq_len)
  with tqdm.tqdm(total=n, disable=not progress, unit="win",
                 desc="windows") as bar:
    for k, p in enumerate(predict_windows(
        model, variables, windows, height=height, width=width,
        data_cfg=data_cfg, eval_cfg=eval_cfg, seq_len=seq_len,
        eval_step=eval_step, latency=latency)):
      meter.add(len(p["events"]))
      if k == seq_len - 1:
        meter.warm()
      # Only the boxes are kept: memory grows with detections, not events.
      boxes.append(to_bbox_array([select(p, score_threshold,
                                         max_detections)]))
      bar.update(1)
  out = np.concatenate(boxes) if boxes else to_bbox_array([])
  stats = meter.summary()
  stats["latency"] = latency.summary()
  stats["seq_len"] = seq_len
  stats["recording_s"] = stats["windows"] * int(window_us) / 1e6
  stats["realtime_factor"] = stats["recording_s"] / stats["seconds"]
  steady = stats["steady_windows_per_s"]
  stats["steady_realtime_factor"] = (
      None if steady is None else steady * int(window_us) / 1e6)
  return out, stats
