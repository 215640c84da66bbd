"""Figure-2-style pictures of the dataset: instance map + 50 ms event frames.

  python -m data_pipeline.visualize --preset=small --configs=base,e9 \\
      --split=test --sequence=0 --frame=40 --out=/tmp/fig2.png

For one label frame of one sequence, each row shows a sensor configuration:
the instance map of the world rendered with that configuration's FoV (left)
and the configuration's events of the 50 ms window ending at the frame
(right; black = OFF, white = ON, grey = no event), boxes drawn on both.
Events come from the built dataset; the instance map is re-rendered from the
(deterministic) world, as the dataset does not store it.
"""

from __future__ import annotations

import importlib
import os
import sys
from typing import Any, Sequence

from absl import flags
import numpy as np

from data_pipeline import presets as presets_lib
from data_pipeline import reader as reader_lib
from evdg.applications import plotting
from evdg.applications import video
from evdg.core import command_line as cli
from evdg.core import sensors as sensors_lib


# The event rendering is the library's (the prediction videos use it too).
event_frame = video.event_frame


def instance_rgb(instance: np.ndarray) -> np.ndarray:
  """int32 [H, W] instance ids (0 = background) -> uint8 [H, W, 3] colours."""
  ids = instance.astype(np.uint32)
  # A fixed hash per id: distinct, stable colours without a palette table.
  h = (ids * np.uint32(2654435761)) >> np.uint32(8)
  rgb = np.stack([(h >> s) & 255 for s in (0, 8, 16)], -1).astype(np.uint8)
  rgb = (64 + rgb // 4 * 3).astype(np.uint8)
  rgb[ids == 0] = (20, 20, 30)
  return rgb


def render_instance(preset: presets_lib.Preset, example: dict[str, Any],
                    fov_deg: float, world=None) -> np.ndarray:
  """The instance map at an example's label time, at the given FoV."""
  world = world or importlib.import_module("data_pipeline.world")
  scene = world.Scene.create(example["town"], example["route"],
                             duration_s=preset.duration_s,
                             ego_speed=preset.ego_speed,
                             parking=preset.parking)
  cam = world.Camera(example["width"], example["height"], fov_deg)
  return world.render(scene, cam, example["t_end_us"] / 1e6).instance


def figure(rows: Sequence[tuple[str, np.ndarray, dict[str, Any]]],
           out_path: str, title: str = "") -> str:
  """Writes a PNG with one row per (label, instance map, example).

  Args:
    rows: (row label, instance int32 [H, W], schema example) triples.
    out_path: PNG path.
    title: figure title.

  Returns:
    out_path.
  """
  plt = plotting.pyplot()
  from matplotlib import patches  # pylint: disable=g-import-not-at-top
  h, w = rows[0][2]["height"], rows[0][2]["width"]
  fig, axes = plt.subplots(len(rows), 2, squeeze=False,
                           figsize=(2 * 4.0, len(rows) * 4.0 * h / w + 0.6))
  for r, (label, inst, ex) in enumerate(rows):
    panels = [(instance_rgb(inst), "instance map"),
              (event_frame(ex["events"], ex["height"], ex["width"]),
               f"events, {len(ex['events'])} in 50 ms")]
    for c, (img, what) in enumerate(panels):
      ax = axes[r, c]
      ax.imshow(img, cmap="gray", vmin=0, vmax=255, interpolation="nearest")
      for x, y, bw, bh in ex["boxes"]:
        ax.add_patch(patches.Rectangle((x - 0.5, y - 0.5), bw, bh, fill=False,
                                       lw=1.0, ec="lime" if c else "red"))
      ax.set_title(f"{label}: {what}", fontsize=8)
      ax.set_xticks([])
      ax.set_yticks([])
  if title:
    fig.suptitle(title, fontsize=9)
  fig.tight_layout()
  os.makedirs(os.path.dirname(os.path.abspath(out_path)), exist_ok=True)
  fig.savefig(out_path, dpi=120)
  plt.close(fig)
  return out_path


def visualize(preset: str, configs: Sequence[str] | str, split: str,
              sequence: int, frame: int, out_path: str,
              data_dir: str | None = None, world=None) -> str:
  """Writes the Figure-2 PNG of (preset, configs, split, sequence, frame).

  Args:
    preset: size preset name.
    configs: sensor configuration names or a comma list (one row each;
      the paper shows 2).
    split: split name.
    sequence: position of the sequence within the split (0-based).
    frame: label-frame index within the sequence.
    out_path: PNG path.
    data_dir: dataset root.

  Returns:
    out_path.
  """
  p = presets_lib.get(preset)
  names = sensors_lib.parse_names(configs)
  rows = []
  for name in names:
    ds = reader_lib.open_split(p.name, name, split, data_dir)
    sids = ds.sequence_ids
    if not 0 <= sequence < len(sids):
      raise ValueError(f"--sequence={sequence} out of range: {split} has "
                       f"{len(sids)} sequence(s)")
    n = ds.num_frames(sids[sequence])
    if not 0 <= frame < n:
      raise ValueError(f"--frame={frame} out of range: sequences have {n} "
                       "frames")
    ex = ds.frame(sids[sequence], frame)
    fov = sensors_lib.get(name).fov_deg
    rows.append((f"{sensors_lib.DISPLAY_NAMES[name]} (FoV {fov:g})",
                 render_instance(p, ex, fov, world), ex))
  ex = rows[0][2]
  title = (f"{p.name} {split}: town {ex['town']} route {ex['route']}, frame "
           f"{frame}, window [{ex['t_start_us'] / 1e3:g}, "
           f"{ex['t_end_us'] / 1e3:g}) ms")
  return figure(rows, out_path, title)


FLAGS = flags.FlagValues()
flags.DEFINE_string("preset", "small", "size preset", flag_values=FLAGS)
flags.DEFINE_string("configs", "base,e9",
                    "comma-separated configurations, one row each",
                    flag_values=FLAGS)
cli.define_split(FLAGS, "test")
flags.DEFINE_integer("sequence", 0, "sequence position in the split",
                     flag_values=FLAGS)
flags.DEFINE_integer("frame", -1, "label frame (default: the middle one)",
                     flag_values=FLAGS)
flags.DEFINE_string("out", "fig2.png", "output PNG", flag_values=FLAGS)
cli.define_data_dir(FLAGS)


def main(argv: Sequence[str] | None = None) -> int:
  """CLI entry point; `argv` without the program name."""
  prog = "python -m data_pipeline.visualize"
  rest = cli.parse(FLAGS, argv, prog=prog, doc=__doc__)
  if rest:
    cli.usage_error(prog, f"unexpected arguments: {rest}")
  f = FLAGS
  try:
    frame = f.frame
    if frame < 0:
      frame = presets_lib.get(f.preset).frames_per_sequence // 2
    path = visualize(f.preset, f.configs, f.split, f.sequence, frame, f.out,
                     f.data_dir)
  except (ValueError, reader_lib.DatasetNotBuiltError) as e:
    cli.usage_error(prog, str(e))
  print(path)
  return 0


if __name__ == "__main__":
  sys.exit(main())
