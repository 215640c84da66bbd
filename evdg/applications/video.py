"""Prediction videos: event frames with ground-truth and predicted boxes.

One picture per window: the window's events as the paper's Figure 2 shows
them (`event_frame`: white = last event ON, black = OFF, grey = none),
enlarged by an integer `scale`, with the ground-truth boxes in green, the
predicted boxes in red with their score, and the window's end time. The
command line is `python -m evdg.visualize_predictions`; the frames come
from `render_frames`, the files from `write_video` (MP4 through an
`ffmpeg` on PATH, else an animated GIF through Pillow) or `write_still`.

Pixel (i, j) of the input covers [j, j + 1) x [i, i + 1); a box x, y, w, h
(input pixels) covers the scaled pixels floor(x s) .. ceil((x + w) s) - 1
(`box_pixels`), its outline drawn one pixel wide on them.
"""

from __future__ import annotations

import math
import pathlib
import shutil
import subprocess
from typing import Callable, Iterable, Mapping, Optional, Sequence

import numpy as np

GT_RGB = (0, 230, 0)
PRED_RGB = (255, 40, 40)
TEXT_RGB = (255, 255, 0)
_TEXT_BG = (0, 0, 0)


def event_frame(events: np.ndarray, height: int, width: int) -> np.ndarray:
  """Renders events as the paper's Figure 2 does.

  Args:
    events: EVENT_DTYPE [N], sorted by t; coordinates inside the image.
    height, width: image size in pixels.

  Returns:
    uint8 [H, W]: 128 where no event, 255 where the last event was ON, 0
    where it was OFF.
  """
  img = np.full((height, width), 128, np.uint8)
  # Fancy assignment keeps the last write per pixel: the latest event wins.
  img[events["y"].astype(np.intp), events["x"].astype(np.intp)] = np.where(
      events["p"] > 0, 255, 0).astype(np.uint8)
  return img


def box_pixels(box: Sequence[float], scale: int, height: int,
               width: int) -> Optional[tuple[int, int, int, int]]:
  """The scaled pixel rectangle (x1, y1, x2, y2), inclusive, of an xywh
  box, clipped to a scaled height x width image; None if outside it."""
  x, y, w, h = (float(v) for v in box)
  x1, y1 = math.floor(x * scale), math.floor(y * scale)
  x2, y2 = math.ceil((x + w) * scale) - 1, math.ceil((y + h) * scale) - 1
  x1, y1 = max(x1, 0), max(y1, 0)
  x2, y2 = min(x2, width * scale - 1), min(y2, height * scale - 1)
  if x2 < x1 or y2 < y1:
    return None
  return x1, y1, x2, y2


def draw_frame(window: Mapping, height: int, width: int, *, scale: int = 2,
               class_names: Optional[Sequence[str]] = None) -> np.ndarray:
  """One video frame of a window.

  Args:
    window: `events` (EVENT_DTYPE, inside height x width), `t_end_us`
      (int us), optional `gt_boxes` [M, 4] xywh, and optional
      `det_boxes` [K, 4] xywh with `det_scores` [K] and `det_labels` [K]
      (the detections to draw, already selected).
    height, width: the input frame (pixels).
    scale: integer enlargement (nearest neighbour).
    class_names: label names to print with the scores (when more than
      one class).

  Returns:
    uint8 [height * scale, width * scale, 3] RGB.
  """
  from PIL import Image, ImageDraw  # pylint: disable=g-import-not-at-top
  gray = event_frame(window["events"], height, width)
  gray = np.repeat(np.repeat(gray, scale, 0), scale, 1)
  img = Image.fromarray(np.stack([gray] * 3, -1))
  draw = ImageDraw.Draw(img)
  # Text without anti-aliasing: exact colours, and a small GIF palette.
  draw.fontmode = "1"
  for box in np.asarray(window.get("gt_boxes", np.zeros((0, 4)))):
    r = box_pixels(box, scale, height, width)
    if r is not None:
      draw.rectangle(r, outline=GT_RGB)
  dets = np.asarray(window.get("det_boxes", np.zeros((0, 4))))
  scores = np.asarray(window.get("det_scores", np.zeros(len(dets))))
  labels = np.asarray(window.get("det_labels", np.zeros(len(dets), int)))
  for box, s, c in zip(dets, scores, labels):
    r = box_pixels(box, scale, height, width)
    if r is None:
      continue
    draw.rectangle(r, outline=PRED_RGB)
    text = f"{s:.2f}"
    if class_names is not None and len(class_names) > 1:
      text = f"{class_names[int(c)]} {text}"
    # Above the box when there is room, else inside its top edge.
    ty = r[1] - 11 if r[1] >= 11 else r[1] + 1
    draw.text((r[0] + 1, ty), text, fill=PRED_RGB)
  label = f"t = {window['t_end_us'] / 1e6:.3f} s"
  x1, y1, x2, y2 = draw.textbbox((2, 1), label)
  draw.rectangle((0, 0, x2 + 2, y2 + 1), fill=_TEXT_BG)
  draw.text((2, 1), label, fill=TEXT_RGB)
  return np.asarray(img)


def render_frames(windows: Iterable[Mapping], height: int, width: int, *,
                  scale: int = 2,
                  class_names: Optional[Sequence[str]] = None) -> np.ndarray:
  """`draw_frame` of every window: uint8 [T, H * scale, W * scale, 3]."""
  frames = [draw_frame(w, height, width, scale=scale,
                       class_names=class_names) for w in windows]
  if not frames:
    return np.zeros((0, height * scale, width * scale, 3), np.uint8)
  return np.stack(frames)


def _write_gif(frames: np.ndarray, path: pathlib.Path, fps: float) -> None:
  from PIL import Image  # pylint: disable=g-import-not-at-top
  images = [Image.fromarray(f) for f in frames]
  # GIF delays are whole centiseconds: 20 fps (50 ms windows) is exact.
  images[0].save(path, save_all=True, append_images=images[1:],
                 duration=max(10, round(1000 / fps)), loop=0)


def _write_mp4(frames: np.ndarray, path: pathlib.Path, fps: float,
               ffmpeg: str) -> Optional[str]:
  """Pipes raw RGB frames to ffmpeg (H.264); returns its error or None."""
  _, h, w, _ = frames.shape
  cmd = [ffmpeg, "-y", "-loglevel", "error", "-f", "rawvideo",
         "-pix_fmt", "rgb24", "-s", f"{w}x{h}", "-r", f"{fps:g}", "-i", "-",
         # yuv420p (what players expect) needs even sides.
         "-vf", "pad=ceil(iw/2)*2:ceil(ih/2)*2", "-pix_fmt", "yuv420p",
         "-vcodec", "libx264", str(path)]
  try:
    p = subprocess.run(cmd, input=np.ascontiguousarray(frames).tobytes(),
                       capture_output=True, check=False)
  except OSError as e:
    return str(e)
  if p.returncode != 0 or not path.exists():
    return (p.stderr.decode(errors="replace").strip().splitlines()
            or [f"exit status {p.returncode}"])[-1]
  return None


def write_video(frames: np.ndarray, path, fps: float = 20.0,
                log: Callable[[str], object] = print) -> pathlib.Path:
  """Writes frames as a video; returns the file actually written.

  Args:
    frames: uint8 [T, H, W, 3], T >= 1.
    path: `.gif` (Pillow) or `.mp4` (an `ffmpeg` executable on PATH with
      libx264). When an MP4 cannot be written — no ffmpeg, or it fails —
      the GIF is written next to it (same name, `.gif`) and `log` says so.
    fps: frames per second (real time: 1000 / window in ms).
    log: where the fallback is reported.

  Returns:
    The path of the written file.
  """
  frames = np.asarray(frames)
  if frames.ndim != 4 or frames.shape[-1] != 3 or not len(frames):
    raise ValueError(f"frames must be uint8 [T >= 1, H, W, 3], got "
                     f"{frames.dtype} {frames.shape}")
  if not fps > 0:
    raise ValueError(f"fps must be > 0, got {fps}")
  path = pathlib.Path(path)
  path.parent.mkdir(parents=True, exist_ok=True)
  suffix = path.suffix.lower()
  if suffix not in (".gif", ".mp4"):
    raise ValueError(f"{path}: the video must be .gif or .mp4")
  if suffix == ".mp4":
    ffmpeg = shutil.which("ffmpeg")
    why = ("no mp4 encoder: ffmpeg is not on PATH" if ffmpeg is None
           else _write_mp4(frames, path, fps, ffmpeg))
    if why is None:
      return path
    path = path.with_suffix(".gif")
    log(f"{why}; writing an animated GIF instead: {path}")
  _write_gif(frames, path, fps)
  return path


def write_still(frame: np.ndarray, path) -> pathlib.Path:
  """Writes one uint8 [H, W, 3] frame as a PNG; returns the path."""
  from PIL import Image  # pylint: disable=g-import-not-at-top
  path = pathlib.Path(path)
  path.parent.mkdir(parents=True, exist_ok=True)
  Image.fromarray(np.asarray(frame)).save(path, optimize=True)
  return path
