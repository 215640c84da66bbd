"""Dataset build time: the `small` preset for all 14 configurations.

  ./run.sh bench dataset            # small preset, all configs (<= 10 min)
  ./run.sh bench dataset --quick    # smoke preset (seconds), checks it works

Prints the wall time of the whole build, its split into rendering (once per
distinct FoV), ground truth, simulation per configuration and TFDS packing,
and each configuration's attributed cost (its simulation + packing + its
share of its FoV group's rendering). Also prints the renderer's frames/s and
the simulator's simulated seconds per wall-clock second at 180x320, 360x640
and 720x1280 (`--rates`, a few frames each).
"""

from __future__ import annotations

import os
import statistics
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(
    __file__))))

from absl import flags
import numpy as np  # pylint: disable=g-import-not-at-top

from data_pipeline import generate  # pylint: disable=g-import-not-at-top
from data_pipeline import presets  # pylint: disable=g-import-not-at-top
from evdg.core import command_line as cli
from evdg.core import sensors  # pylint: disable=g-import-not-at-top


def build(preset: str, configs: str, progress: bool, workers: int) -> dict:
  """Builds into a fresh temporary directory; returns run()'s summary."""
  with tempfile.TemporaryDirectory(prefix="evdg_bench_") as d:
    c0 = time.process_time()
    s = generate.run(preset, configs, d, progress=progress, workers=workers)
    s["main_cpu_seconds"] = time.process_time() - c0
    return s


def report_build(preset: str, s: dict) -> None:
  t = s["timings"]
  p = presets.get(preset)
  names = s["built"]
  print(f"\n== build: preset {preset} ({p.height}x{p.width}, "
        f"{p.num_sequences()} sequences x {p.duration_s:g} s, render "
        f"{p.render_hz} Hz), {len(names)} configurations ==")
  print(f"total wall time        {s['seconds']:8.1f} s "
        f"(main-process CPU {s['main_cpu_seconds']:.1f} s)")
  sim_total = sum(v for k, v in t.items() if k.startswith("simulate"))
  pack_total = sum(s["pack_seconds"].values())
  print(f"  rendering            {t.get('render', 0):8.1f} s "
        f"({len(sensors.distinct_fovs(names))} distinct FoVs)")
  print(f"  ground truth         {t.get('ground_truth', 0):8.1f} s")
  print(f"  simulation           {sim_total:8.1f} s")
  print(f"  TFDS packing         {pack_total:8.1f} s")
  # Attribute the rendering of each FoV group evenly to its members.
  render_by_fov: dict[float, float] = {}
  for unit, sec in s["unit_seconds"]:
    # A unit's seconds include its simulations; subtracted below.
    render_by_fov[unit.fov_deg] = render_by_fov.get(unit.fov_deg, 0) + sec
  members = {}
  for n in names:
    members.setdefault(sensors.get(n).fov_deg, []).append(n)
  print(f"{'config':>7} {'FoV':>5} {'simulate s':>11} {'pack s':>7} "
        f"{'attributed s':>13}")
  for n in names:
    fov = sensors.get(n).fov_deg
    sim = t.get(f"simulate/{n}", 0.0)
    group_sims = sum(t.get(f"simulate/{m}", 0.0) for m in members[fov])
    shared = (render_by_fov[fov] - group_sims) / len(members[fov])
    pk = s["pack_seconds"][n]
    print(f"{n:>7} {fov:5.0f} {sim:11.2f} {pk:7.2f} {sim + pk + shared:13.2f}")
  sensor_s = p.sensor_seconds() * len(names)
  print(f"simulated sensor time {sensor_s:.0f} s over all configurations -> "
        f"{sensor_s / s['seconds']:.2f} simulated s per wall s")


def rates(resolutions, n_frames: int, repeats: int) -> None:
  """Renderer frames/s and simulator throughput at the given resolutions."""
  world = generate.default_world()
  sim_mod = generate.default_simulator()
  sc = sensors.get("base")
  print(f"\n== renderer / simulator rates (FoV 90, {n_frames} frames at "
        "200 Hz, median of repeats) ==")
  print(f"{'resolution':>11} {'render fps':>11} {'sim s/wall s':>13} "
        f"{'render+sim s/wall s':>20}")
  for h, w in resolutions:
    scene = world.Scene.create(0, 0, duration_s=n_frames / 200 + 1)
    cam = world.Camera(w, h, sc.fov_deg)
    times = np.arange(n_frames + 1, dtype=np.int64) * 5000
    tr, ts = [], []
    for _ in range(repeats):
      t0 = time.perf_counter()
      gray = np.stack([world.render(scene, cam, t / 1e6).gray for t in times])
      tr.append(time.perf_counter() - t0)
      logs = sim_mod.log_intensity(gray, sc.log_eps)
      t0 = time.perf_counter()
      sim = sim_mod.DVSSimulator(sc, h, w)
      sim.reset(logs[0], 0)
      for i in range(1, n_frames + 1, 10):
        sim.step(logs[i:i + 10], times[i:i + 10])
      ts.append(time.perf_counter() - t0)
    r, s = statistics.median(tr), statistics.median(ts)
    simulated = n_frames / 200
    print(f"{h:>5}x{w:<5} {(n_frames + 1) / r:11.1f} {simulated / s:13.2f} "
          f"{simulated / (r + s):20.2f}")


FLAGS = flags.FlagValues()
flags.DEFINE_bool("quick", False, "smoke preset and short rate runs (seconds)",
                  flag_values=FLAGS)
flags.DEFINE_string("preset", None, "size preset (default small; smoke with "
                    "--quick)", flag_values=FLAGS)
flags.DEFINE_string("configs", "all", "configurations to build",
                    flag_values=FLAGS)
flags.DEFINE_bool("no_build", False, "skip the build", flag_values=FLAGS)
flags.DEFINE_bool("no_rates", False, "skip the per-stage rates",
                  flag_values=FLAGS)
flags.DEFINE_bool("progress", False, "show the build's progress bar",
                  flag_values=FLAGS)
flags.DEFINE_integer("workers", 1, "generate.run workers (2 = both cores)",
                     flag_values=FLAGS)


def main(argv=None) -> int:
  cli.parse(FLAGS, argv, prog="benchmarks/bench_dataset.py", doc=__doc__)
  args = FLAGS
  preset = args.preset or ("smoke" if args.quick else "small")
  if not args.no_build:
    report_build(preset, build(preset, args.configs, args.progress,
                               args.workers))
  if not args.no_rates:
    if args.quick:
      rates([(180, 320)], n_frames=10, repeats=1)
    else:
      rates([(180, 320), (360, 640), (720, 1280)], n_frames=40, repeats=3)
  return 0


if __name__ == "__main__":
  sys.exit(main())
