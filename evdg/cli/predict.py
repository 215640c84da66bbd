"""Command line: detect objects in a recording with a trained model.

  python -m evdg.predict --workdir=DIR --events=FILE [--window_ms=50]
      [--out=FILE_pred.npy] [--checkpoint=best] [--conf_threshold=0.001]
      [--score_threshold=0] [--max_detections=100] [--crop] [--truncate]
      [--format=auto] [--seq_len=N]

Restores the run (`data_pipeline.sources.load_for_window`: the input size
from its `config.json`, S5 steps scaled to the window), streams the
recording (--events, or its alias --dat: a Prophesee DAT or RAW EVT 2.0 /
3.0, an HDF5 or an AEDAT4 file, the format chosen by its content,
`evdg.events.io.open_events`) through it window by window with the
recurrent state carried (`evdg.applications.recording`), and writes the
detections in
Prophesee's box layout (`evdg.events.io.BBOX_DTYPE`: t = window end in us, x, y,
w, h in pixels, class_id, class_confidence, track_id 0), readable with
`evdg.events.read_boxes_npy`. Each window keeps the evaluation's detections
(objectness x class confidence >= `config.eval.conf_threshold` or
--conf_threshold, then NMS), then those whose score (the run's `eval.score`:
class confidence, or objectness x class confidence) is >=
--score_threshold, at most --max_detections (the highest).
Prints the throughput (windows/s, events/s, with and without the first,
compiling, chunk), the latency per window (p50 / p99 in ms, the jitted
step alone and end to end: reading, step, box selection; the first,
compiling, chunk left out) and the real-time factor (recording time /
wall time).

A sensor larger than the trained frame is refused unless --crop keeps
the top-left part; a damaged file ends with one line naming it and the
byte offset (or event index).

This module is wiring only; the work is `evdg.applications.recording`.
"""

from __future__ import annotations

import math
import pathlib
import sys
from typing import Sequence

from absl import flags
from absl import logging
import numpy as np

from data_pipeline import prophesee
from data_pipeline import sources
from evdg.applications import recording
from evdg.core import command_line as cli
from evdg.core import errors
from evdg.events import io as evio

FLAGS = flags.FlagValues()
cli.define_workdir(FLAGS)
cli.define_checkpoint(FLAGS)
flags.DEFINE_string("events", None, "The recording: a Prophesee DAT or RAW "
                    "(EVT 2.0 / 3.0), HDF5 or AEDAT4 file.",
                    flag_values=FLAGS)
flags.DEFINE_string("dat", None, "Alias of --events (give one of them).",
                    flag_values=FLAGS)
flags.DEFINE_enum("format", "auto", list(evio.FORMAT_CHOICES),
                  "The file's format; auto: from its content.",
                  flag_values=FLAGS)
flags.DEFINE_integer("seq_len", None, "Windows per jitted call (default: "
                     "config.eval.seq_len; 1 for a live stream's latency).",
                     flag_values=FLAGS)
flags.DEFINE_float("window_ms", 50.0, "Event window length in ms (whole "
                   "microseconds).", flag_values=FLAGS)
flags.DEFINE_string("out", None, "Output .npy (default: FILE_pred.npy "
                    "beside the recording).", flag_values=FLAGS)
flags.DEFINE_float("conf_threshold", None, "Objectness x class confidence "
                   "before NMS (default: config.eval.conf_threshold, "
                   "0.001).", flag_values=FLAGS)
flags.DEFINE_float("score_threshold", 0.0, "Keep detections whose score "
                   "(the run's eval.score) is >= this.", flag_values=FLAGS)
flags.DEFINE_integer("max_detections", None, "At most this many per "
                     "window (default: config.eval.max_detections).",
                     flag_values=FLAGS)
flags.DEFINE_bool("crop", False, "Drop events outside the trained frame "
                  "instead of refusing a larger sensor.", flag_values=FLAGS)
flags.DEFINE_bool("truncate", False, "Drop a trailing partial record.",
                  flag_values=FLAGS)
flags.DEFINE_integer("chunk_events", 1 << 20, "Records per file read.",
                     flag_values=FLAGS)
flags.DEFINE_bool("progress", True, "Show a progress bar.",
                  flag_values=FLAGS)

PROG = "python -m evdg.predict"


def window_us(window_ms: float) -> int:
  """--window_ms as whole microseconds (> 0), or a usage error."""
  if not math.isfinite(window_ms) or window_ms <= 0:
    cli.usage_error(PROG, f"--window_ms={window_ms:g} must be a positive "
                    "number of milliseconds, e.g. --window_ms=50")
  us = round(window_ms * 1000)
  if us <= 0 or abs(us - window_ms * 1000) > 1e-6:
    cli.usage_error(PROG, f"--window_ms={window_ms:g} must be a positive "
                    "whole number of microseconds")
  return int(us)


def check_flags(f) -> None:
  """Refuses, as a usage error naming the flag, values no run can use."""
  for name in ("conf_threshold", "score_threshold"):
    v = getattr(f, name)
    if v is not None and not (math.isfinite(v) and 0.0 <= v <= 1.0):
      cli.usage_error(PROG, f"--{name}={v:g} must be a score in [0, 1]")
  if f.max_detections is not None and f.max_detections < 1:
    cli.usage_error(PROG, f"--max_detections={f.max_detections} must be "
                    ">= 1 (leave it out for the run's eval.max_detections)")
  if f.chunk_events < 1:
    cli.usage_error(PROG, f"--chunk_events={f.chunk_events} must be >= 1 "
                    "(records read from the file at a time)")
  if f.seq_len is not None and f.seq_len < 1:
    cli.usage_error(PROG, f"--seq_len={f.seq_len} must be >= 1 (leave it "
                    "out for the run's eval.seq_len)")
  flag, path = recording_flag(f)
  if pathlib.Path(path).is_dir():
    cli.usage_error(PROG, f"--{flag}={path} is a directory; give one "
                    "recording file (e.g. FILE_td.dat, FILE.raw, FILE.h5, "
                    "FILE.aedat4)")
  if f.out and pathlib.Path(f.out).suffix != ".npy":
    cli.usage_error(PROG, f"--out={f.out} must end in .npy (the boxes are "
                    "written as a NumPy array)")
  if f.out and pathlib.Path(f.out).is_dir():
    cli.usage_error(PROG, f"--out={f.out} is a directory; give a file "
                    "name ending in .npy")


def recording_flag(f) -> tuple[str, str]:
  """(flag name, path) of the recording: --events or its alias --dat,
  exactly one of them (a usage error otherwise)."""
  given = [(n, getattr(f, n)) for n in ("events", "dat") if getattr(f, n)]
  if len(given) != 1:
    cli.usage_error(PROG, "give the recording with exactly one of --events "
                    "or --dat (its alias)")
  return given[0]


def default_out(dat_path) -> pathlib.Path:
  """FILE_td.dat (or .raw, .h5, .aedat4, ...) -> FILE_pred.npy in the same
  folder."""
  p = pathlib.Path(dat_path)
  return p.with_name(prophesee.sequence_name(p) + "_pred.npy")


def predict_file(workdir, dat_path, *, window_us: int, checkpoint="best",
                 conf_threshold=None, score_threshold=0.0,
                 max_detections=None, crop=False,
                 truncate=False, chunk_events=1 << 20, progress=True,
                 format=None, seq_len=None, loaded=None, eval_step=None):  # pylint: disable=redefined-builtin
  """Restores `workdir` and predicts a recording.

  `loaded` (`sources.load_for_window`'s tuple) and `eval_step` (a
  compiled step for its config) skip the restore and the compile, for
  many recordings in one process.

  Returns:
    (boxes BBOX_DTYPE [M], stats): see `recording.predict_recording`
    (throughput, `latency`, `realtime_factor`); stats also has `step`,
    `window_us`, `trained_window_us`, `height`, `width`, `format`.
  """
  # The recording first: a damaged file fails before the restore.
  h, w = sources.trained_input_size(workdir)
  rec = recording.open_recording(dat_path, height=h, width=w, crop=crop,
                                 truncate=truncate, format=format)
  if loaded is None:
    loaded = sources.load_for_window(workdir, checkpoint, window_us)
  config, model, variables, step, _, trained_us = loaded
  if conf_threshold is not None:
    config.eval.conf_threshold = float(conf_threshold)
  if max_detections is None:
    max_detections = int(config.eval.max_detections)
  try:
    boxes, stats = recording.predict_recording(
        model, variables, rec, window_us, height=h, width=w,
        data_cfg=config.data, eval_cfg=config.eval, crop=crop,
        score_threshold=score_threshold, max_detections=max_detections,
        chunk_events=chunk_events, progress=progress, seq_len=seq_len,
        eval_step=eval_step)
  finally:
    rec.close()
  stats.update(step=int(step), window_us=window_us,
               trained_window_us=trained_us, height=h, width=w,
               format=rec.format)
  return boxes, stats


def throughput_line(stats: dict) -> str:
  """One line of the run's counts and rates."""
  line = (f"{stats['windows']} windows of {stats['window_us'] / 1e3:g} ms, "
          f"{stats['events']} events in {stats['seconds']:.2f} s: "
          f"{stats['windows_per_s']:.1f} windows/s, "
          f"{stats['events_per_s']:.0f} events/s")
  if stats["steady_windows_per_s"] is not None:
    line += (f" ({stats['steady_windows_per_s']:.1f} windows/s, "
             f"{stats['steady_events_per_s']:.0f} events/s after the "
             "first, compiling, chunk)")
  return line


def latency_line(stats: dict) -> str:
  """One line of the per-window latency and the real-time factor."""
  lat = stats["latency"]
  rtf = f"real-time factor {stats['realtime_factor']:.1f}x"
  if stats.get("steady_realtime_factor") is not None:
    rtf += f" ({stats['steady_realtime_factor']:.1f}x after the first chunk)"
  if lat["model_ms_p50"] is None:
    return (f"latency: one chunk only, which compiles "
            f"({lat['first_chunk_ms']:.1f} ms per window); {rtf}")
  return (f"latency per window (chunks of {stats['seq_len']}, the first, "
          f"compiling, one left out): model p50 {lat['model_ms_p50']:.2f} / "
          f"p99 {lat['model_ms_p99']:.2f} ms, end to end p50 "
          f"{lat['e2e_ms_p50']:.2f} / p99 {lat['e2e_ms_p99']:.2f} ms; {rtf}")


def main(argv: Sequence[str] | None = None) -> int:
  """CLI entry point; `argv` without the program name."""
  cli.parse_flags_only(FLAGS, argv, prog=PROG, doc=__doc__)
  logging.set_verbosity(logging.WARNING)  # orbax logs each file at INFO
  f = FLAGS
  if not f.workdir or not (f.events or f.dat):
    cli.usage_error(PROG, "--workdir and --events (or its alias --dat) are "
                    "required")
  check_flags(f)
  _, path = recording_flag(f)
  us = window_us(f.window_ms)
  out = pathlib.Path(f.out) if f.out else default_out(path)
  try:
    boxes, stats = predict_file(
        f.workdir, path, window_us=us, checkpoint=f.checkpoint,
        conf_threshold=f.conf_threshold, score_threshold=f.score_threshold,
        max_detections=f.max_detections,
        crop=f.crop, truncate=f.truncate, chunk_events=f.chunk_events,
        progress=f.progress, format=f.format, seq_len=f.seq_len)
  except (errors.EvdgError, FileNotFoundError) as e:
    # A damaged recording or checkpoint: the message names it.
    print(f"error: {e}", file=sys.stderr)
    return 1
  out.parent.mkdir(parents=True, exist_ok=True)
  np.save(out, boxes)
  print(f"{len(boxes)} boxes -> {out}")
  print(throughput_line(stats))
  print(latency_line(stats))
  return 0


if __name__ == "__main__":
  sys.exit(main())
