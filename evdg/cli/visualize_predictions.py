"""Command line: a video of a trained model's detections.

  python -m evdg.visualize_predictions --workdir=DIR --config=e3 \\
      --split=test --sequence=0 --out=run.mp4
  python -m evdg.visualize_predictions --workdir=DIR --events=FILE \\
      [--bbox=FILE_bbox.npy] [--window_ms=50] [--format=auto] --out=run.gif

Each frame is one window: its events (white = ON, black = OFF, grey =
none, as `data_pipeline.visualize`), the ground-truth boxes (green), the
detections with a score (the run's `eval.score`) >= --score_threshold
(red, with the
score; after the evaluation's confidence threshold and NMS) and the
window's end time (`evdg.applications.video`). The first form streams one
sequence of the run's dataset as the evaluation does
(`evdg.evaluation.streaming`); the second a recording of any format
(--events, or its alias --dat: Prophesee DAT or RAW EVT 2.0 / 3.0, HDF5,
AEDAT4; `evdg.applications.recording`, as `python -m evdg.predict`), with
the boxes of a `*_bbox.npy` as ground truth when given.

--out: `.mp4` needs an `ffmpeg` on PATH; without one (or when it fails)
the video is written as `.gif` beside it and a line says so. `.gif` is
written with Pillow; `.png` writes the single frame --frame (default the
middle one).

This module is wiring only.
"""

from __future__ import annotations

import itertools
import pathlib
import sys
from typing import Sequence

from absl import flags
from absl import logging

from data_pipeline import sources
from evdg.applications import recording
from evdg.applications import video
from evdg.core import command_line as cli
from evdg.core import errors
from evdg.data import input_pipeline
from evdg.evaluation import streaming as evaluation
from evdg.events import io as evio

FLAGS = flags.FlagValues()
cli.define_workdir(FLAGS)
cli.define_checkpoint(FLAGS)
flags.DEFINE_string("config", None, "Sensor configuration (or recording "
                    "source) of the run's dataset.", flag_values=FLAGS)
cli.define_split(FLAGS, "test")
flags.DEFINE_integer("sequence", 0, "Sequence position in the split.",
                     flag_values=FLAGS)
flags.DEFINE_string("events", None, "A recording (DAT, RAW EVT 2.0 / 3.0, "
                    "HDF5, AEDAT4) instead of the dataset.",
                    flag_values=FLAGS)
flags.DEFINE_string("dat", None, "Alias of --events.", flag_values=FLAGS)
flags.DEFINE_enum("format", "auto", list(evio.FORMAT_CHOICES),
                  "With --events: the file's format (auto: from its "
                  "content).", flag_values=FLAGS)
flags.DEFINE_string("bbox", None, "With --events: its *_bbox.npy (ground "
                    "truth).", flag_values=FLAGS)
flags.DEFINE_float("window_ms", 50.0, "With --events: window length in ms.",
                   flag_values=FLAGS)
flags.DEFINE_bool("crop", False, "With --events: drop events outside the "
                  "trained frame.", flag_values=FLAGS)
flags.DEFINE_float("score_threshold", 0.3, "Draw detections with class "
                   "confidence >= this.", flag_values=FLAGS)
flags.DEFINE_integer("scale", 2, "Integer enlargement of the frames.",
                     flag_values=FLAGS)
flags.DEFINE_float("fps", 0.0, "Frames per second (0: real time).",
                   flag_values=FLAGS)
flags.DEFINE_integer("max_frames", 0, "At most this many frames (0: all).",
                     flag_values=FLAGS)
flags.DEFINE_integer("frame", -1, "With a .png --out: the frame to write "
                     "(default the middle one).", flag_values=FLAGS)
flags.DEFINE_string("out", "predictions.mp4", ".mp4, .gif or .png",
                    flag_values=FLAGS)

PROG = "python -m evdg.visualize_predictions"


def dataset_windows(workdir, checkpoint, config_name, split, position):
  """(frames, (height, width), window_us) of one sequence of the run's
  dataset; frames are `evaluation.predict_sequence`'s."""
  config, model, variables, _, (h, w) = sources.load_trained(workdir,
                                                             checkpoint)
  data = sources.from_config(config)
  sources.ensure(data, config, {config_name: (split,)})
  source = input_pipeline.open_split(data, split, [config_name])
  frames = evaluation.predict_sequence(
      model, variables, source, config_name, position, eval_cfg=config.eval,
      data_cfg=config.data, height=h, width=w)
  window = frames[0]["t_end_us"] - frames[0]["t_start_us"] if frames else 1
  return frames, (h, w), int(window)


def recording_frames(workdir, checkpoint, path, bbox_path, window_us, crop,
                     max_frames, format=None):  # pylint: disable=redefined-builtin
  """The same for a recording of any format: predicted windows with the
  `--bbox` ground truth (`recording.boxes_at`)."""
  h, w = sources.trained_input_size(workdir)
  # The recording first: a damaged file fails before the restore.
  rec = recording.open_recording(path, height=h, width=w, crop=crop,
                                 format=format)
  config, model, variables, _, (h, w), _ = sources.load_for_window(
      workdir, checkpoint, window_us)
  gt = evio.read_boxes_npy(bbox_path) if bbox_path else None
  windows = recording.recording_windows(rec, window_us, height=h, width=w,
                                        crop=crop)
  if max_frames:
    windows = itertools.islice(windows, max_frames)
  frames = []
  for p in recording.predict_windows(model, variables, windows, height=h,
                                     width=w, data_cfg=config.data,
                                     eval_cfg=config.eval):
    if gt is not None:
      p["gt_boxes"], p["gt_labels"] = recording.boxes_at(
          gt, p["t_start_us"], p["t_end_us"])
    frames.append(p)
  rec.close()
  return frames, (h, w), window_us



def main(argv: Sequence[str] | None = None) -> int:
  """CLI entry point; `argv` without the program name."""
  cli.parse_flags_only(FLAGS, argv, prog=PROG, doc=__doc__)
  logging.set_verbosity(logging.WARNING)  # orbax logs each file at INFO
  f = FLAGS
  path = f.events or f.dat
  if f.events and f.dat:
    cli.usage_error(PROG, "give the recording with one of --events or --dat "
                    "(its alias), not both")
  if not f.workdir or bool(path) == bool(f.config):
    cli.usage_error(PROG, "--workdir and one of --config (the dataset) or "
                    "--events (a recording) are required")
  if f.scale < 1:
    cli.usage_error(PROG, f"--scale={f.scale} must be >= 1")
  out = pathlib.Path(f.out)
  if out.suffix.lower() not in (".mp4", ".gif", ".png"):
    cli.usage_error(PROG, f"--out={out} must end in .mp4, .gif or .png")
  try:
    if path:
      window_us = round(f.window_ms * 1000)
      frames, (h, w), window_us = recording_frames(
          f.workdir, f.checkpoint, path, f.bbox, window_us, f.crop,
          f.max_frames, format=f.format)
    else:
      frames, (h, w), window_us = dataset_windows(
          f.workdir, f.checkpoint, f.config.lower(), f.split, f.sequence)
  except (errors.EvdgError, FileNotFoundError, ValueError) as e:
    print(f"error: {e}", file=sys.stderr)
    return 1
  if f.max_frames:
    frames = frames[:f.max_frames]
  if not frames:
    print("error: no windows to show", file=sys.stderr)
    return 1
  shown = (recording.select(p, f.score_threshold) for p in frames)
  images = video.render_frames(shown, h, w, scale=f.scale)
  if out.suffix.lower() == ".png":
    k = f.frame if f.frame >= 0 else len(images) // 2
    path = video.write_still(images[min(k, len(images) - 1)], out)
  else:
    path = video.write_video(images, out, f.fps or 1e6 / window_us)
  print(f"{len(images)} frames -> {path}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
