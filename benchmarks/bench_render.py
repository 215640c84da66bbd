"""Renderer throughput: frames/s and simulated seconds per wall second.

For each resolution (180x320, 360x640, 720x1280) renders consecutive frames
at a 200 Hz render rate with `render_many` (the batched path the dataset
uses) and with per-frame `render`, and reports medians over repeats, plus
"simulated seconds per wall-clock second" = (frames/s) / 200 and the cost of
one label-frame `ground_truth`. Scene: town 0, route 0, clear weather,
FoV 90 degrees (and 160 degrees, where near objects cover more pixels).

  ./run.sh bench render            # full
  ./run.sh bench render --quick    # a few frames, to check it runs
"""

from __future__ import annotations

import time

from absl import flags
import numpy as np

from benchmarks import timing
from data_pipeline import world
from evdg.core import command_line as cli

RESOLUTIONS = ((180, 320), (360, 640), (720, 1280))
RENDER_HZ = 200.0



FLAGS = flags.FlagValues()
flags.DEFINE_bool("quick", False, "few frames only", flag_values=FLAGS)
flags.DEFINE_integer("town", 0, "town index", flag_values=FLAGS)
flags.DEFINE_integer("weather", 0, "weather index", flag_values=FLAGS)


def main(argv=None):
  cli.parse(FLAGS, argv, prog="benchmarks/bench_render.py", doc=__doc__)
  args = FLAGS
  n_frames = 8 if args.quick else 40
  repeats = 1 if args.quick else 3
  resolutions = RESOLUTIONS[:2] if args.quick else RESOLUTIONS
  # Machine calibration: the cost of one float32 multiply per element on a
  # frame-sized array, so figures from different (or loaded) machines can be
  # compared; the renderer costs roughly a few dozen such operations per
  # pixel.
  a = np.random.default_rng(0).random(320 * 180, np.float32)
  b = a.copy()
  calib = timing.median_seconds(
      lambda: [np.multiply(a, b, out=b) for _ in range(200)],
      repeats) / (200 * a.size)
  print(f"calibration: {1e9 * calib:.2f} ns per float32 multiply "
        f"(well under 1 ns on an idle x86 core)")
  t0 = time.perf_counter()
  scene = world.Scene.create(args.town, 0, weather=args.weather)
  print(f"scene create: {1e3 * (time.perf_counter() - t0):.1f} ms "
        f"({len(scene.traffic)} vehicles, {len(scene.town.static)} scenery "
        f"cuboids, weather {scene.weather.kind})")
  print(f"{'HxW':>10} {'fov':>5} {'many ms/f':>10} {'single ms/f':>12} "
        f"{'frames/s':>9} {'sim s/wall s @200Hz':>20} {'gt ms':>7}")
  for h, w in resolutions:
    for fov in (90.0, 160.0):
      cam = world.Camera(w, h, fov)
      times = 5.0 + np.arange(n_frames) / RENDER_HZ
      world.render(scene, cam, 5.0)  # build the per-camera caches
      many = timing.median_seconds(
          lambda: world.render_many(scene, cam, times), repeats)
      single = timing.median_seconds(lambda: [world.render(scene, cam, t)
                              for t in times[: max(2, n_frames // 4)]],
                     repeats) / max(2, n_frames // 4)
      fr = world.render(scene, cam, 5.0)
      gt = timing.median_seconds(
          lambda: world.ground_truth(scene, cam, 5.0, fr.instance), repeats)
      ms = 1e3 * many / n_frames
      fps = n_frames / many
      print(f"{h:>4}x{w:<5} {fov:>5.0f} {ms:>10.2f} {1e3 * single:>12.2f} "
            f"{fps:>9.1f} {fps / RENDER_HZ:>20.3f} {1e3 * gt:>7.2f}")
  _standing(n_frames, repeats)


def _standing(n_frames: int, repeats: int) -> None:
  """The `small` preset's standing camera (360x640 sensor): render_many with
  the scenery drawn once per scene against every frame in full."""
  from data_pipeline import presets  # pylint: disable=g-import-not-at-top
  p = presets.get("small")
  scene = world.Scene.create(0, 3, duration_s=p.duration_s,
                             ego_speed=p.ego_speed, parking=p.parking)
  print(f"standing camera (small preset, town 0 route 3, "
        f"{len(scene.traffic)} vehicles, weather {scene.weather.kind}), "
        f"{p.sensor_height}x{p.sensor_width}, {p.render_hz} Hz:")
  print(f"{'fov':>5} {'full ms/f':>10} {'reuse ms/f':>11} {'ratio':>6}")
  times = np.arange(1, n_frames + 1) / p.render_hz
  times = times[times <= p.duration_s]
  for fov in (90.0, 160.0):
    cam = world.Camera(p.sensor_width, p.sensor_height, fov)
    world.render(scene, cam, 0.0)  # the camera caches and the static layer
    full, reuse = (timing.median_seconds(
        lambda r=r: world.render_many(scene, cam, times, reuse_static=r),
        repeats) * 1e3 / len(times) for r in (False, True))
    print(f"{fov:>5.0f} {full:>10.2f} {reuse:>11.2f} {full / reuse:>6.2f}")


if __name__ == "__main__":
  main()
