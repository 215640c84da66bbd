"""Generates the 14-configuration event dataset (resumable, with an ETA).

  python -m data_pipeline.generate --preset=small --configs=all
  python -m data_pipeline.generate --preset=smoke --configs=base,e3 \\
      --data_dir=/tmp/evdg
  python -m data_pipeline.generate --preset=paper --configs=all \\
      --beam_runner=DirectRunner --direct_num_workers=16 \\
      --direct_running_mode=multi_processing

Per sequence (town, route) and per distinct field of view, the world is
rendered ONCE at `render_hz` and the frames feed one streaming DVS simulator
per sensor configuration with that FoV: threshold and refractory changes only
re-run the simulator on the same frames (8 configurations share the 90 deg
render, E10 shares E7's 45 deg). Rendering is chunked by label period, so
memory stays at one label period of frames whatever the sequence length.
Events are cut into windows [t_end - 50 ms, t_end) ending at each 20 Hz label
frame; boxes come from `world.ground_truth` at the label frame, filtered by
`world.filter_boxes`, with the fine class merged by `schema.FINE_TO_MERGED`
into `labels` and kept, unmerged, as `fine_labels`.

Resumability. Work happens in two stages with atomic completion markers:
  1. raw shards, one file per (config, split, sequence) under
     `<data_dir>/evdg_raw/<preset>/<config>/<split>/`, written to a temporary
     name and renamed (`os.replace`) when complete: a file with its final name
     is a finished sequence; stale temporary files are ignored and removed;
  2. once all shards of a configuration exist, TFDS packs them into
     array_record (`data_pipeline/evdg_dataset`); TFDS writes into an
     `.incomplete` directory and renames it when done, so a configuration
     reads as built only when it is whole. The raw shards are then deleted
     (unless --keep_raw).
A killed run, started again with the same arguments, skips finished
configurations and sequences and redoes only the unfinished ones; because
every sequence is generated from its seeds alone, the result equals an
uninterrupted run.

Where stage 1 runs. In this process (`--workers=1`), in a pool of local
processes (`--workers=N`), or as an Apache Beam pipeline (`--beam_runner`:
DirectRunner on this machine, or Dataflow / Flink / Spark on a cluster, the
other command-line options going to Beam as pipeline options). Each work
unit is the same `_do_unit` call wherever it runs, and stage 2 packs in this
process, so every path writes the same records (tests/data_pipeline/
test_generate_beam.py). On a cluster, `--data_dir` must be a filesystem that
the Beam workers and this process share.
"""

from __future__ import annotations

import contextlib
import dataclasses
import glob
import importlib
import json
import os
import shutil
import sys
import time
import zipfile
from typing import Any, Callable, Iterable, Sequence

from absl import flags
import numpy as np

from data_pipeline import layout
from data_pipeline import presets as presets_lib
from data_pipeline import schema
from evdg import cli
from evdg import sensors as sensors_lib
from evdg.events.types import empty_events

# Bump when the world renders differently (textures, shading, traffic): raw
# shards of another world version are rendered again, never reused.
WORLD_VERSION = 4


# ---------------------------------------------------------------------------
# Producing the examples of one sequence for the configurations of one FoV.


def _default_world():
  return importlib.import_module("data_pipeline.world")


def _default_simulator():
  return importlib.import_module("evdg.events.simulator")


def _render_times_us(preset: presets_lib.Preset) -> np.ndarray:
  """Times of all rendered frames: 0, dt, ..., duration (int64 us)."""
  if 1_000_000 % preset.render_hz:
    raise ValueError(f"render_hz={preset.render_hz} must divide 1e6")
  dt = 1_000_000 // preset.render_hz
  n = preset.frames_per_sequence * preset.substeps
  return np.arange(n + 1, dtype=np.int64) * dt


def produce_group(preset: presets_lib.Preset, town: int, route: int,
                  sensors: Sequence[sensors_lib.SensorConfig], *,
                  world=None, simulator=None,
                  on_frame: Callable[[], None] | None = None,
                  timings: dict[str, float] | None = None
                  ) -> dict[str, list[dict[str, Any]]]:
  """Renders one sequence at one FoV and simulates each sensor on it.

  Args:
    preset: the size preset (resolution, duration, rates, window).
    town: town index (seed of layout, textures and traffic).
    route: route index within the town.
    sensors: sensor configurations, all with the same `fov_deg`.
    world: the world module (default `data_pipeline.world`): `Scene`,
      `Camera`, `render` (and `render_many` if it has one), `ground_truth`,
      `filter_boxes`.
    simulator: the simulator module (default `evdg.events.simulator`):
      `DVSSimulator`, `log_intensity`.
    on_frame: called after each label frame (progress).
    timings: if given, wall seconds are added under "render",
      "ground_truth" and "simulate/<config>" (benchmarks).

  Returns:
    config name -> the sequence's schema examples, in frame order.
  """
  if not sensors:
    raise ValueError("produce_group needs at least one sensor")
  fovs = {s.fov_deg for s in sensors}
  if len(fovs) != 1:
    raise ValueError(f"sensors of one group must share the FoV, got {fovs}")
  run = _GroupRun(preset, town, route, sensors, fovs.pop(),
                  world or _default_world(),
                  simulator or _default_simulator(),
                  {} if timings is None else timings)
  run.start()
  out = {s.name: [] for s in sensors}
  for k in range(preset.frames_per_sequence):
    for name, example in run.label_frame(k).items():
      out[name].append(example)
    if on_frame is not None:
      on_frame()
  return out


class _GroupRun:
  """The state of `produce_group`: one scene and camera, one simulator and
  one buffer of not yet windowed events per sensor, the wall-time tally."""

  def __init__(self, preset, town, route, sensors, fov_deg, world, simulator,
               timings):
    self.preset, self.town, self.route = preset, town, route
    self.sensors, self.world, self.simulator = sensors, world, simulator
    self.timings = timings
    # The world and the DVS run on the sensor's own pixel array
    # (`preset.sensor_scale` times the stored grid); events and boxes are
    # then expressed on the stored grid (`bin_events`, boxes / scale).
    h, w = preset.sensor_height, preset.sensor_width
    self.scene = world.Scene.create(town, route, duration_s=preset.duration_s,
                                    ego_speed=preset.ego_speed,
                                    parking=preset.parking)
    self.camera = world.Camera(w, h, fov_deg)
    self.times = _render_times_us(preset)
    self.sims = {s.name: simulator.DVSSimulator(s, h, w) for s in sensors}
    self.eps = {s.name: s.log_eps for s in sensors}
    self.pending = {s.name: empty_events() for s in sensors}

  def _tick(self, key, t0):
    self.timings[key] = self.timings.get(key, 0.0) + time.perf_counter() - t0

  def _logs_of(self, gray):
    """Log intensity per sensor, computed once per distinct eps (all 1e-3
    in the paper)."""
    cache = {}
    return {n: cache.setdefault(e, self.simulator.log_intensity(gray, e))
            for n, e in self.eps.items()}

  def _render_many(self, t_s):
    if hasattr(self.world, "render_many"):  # batched: same frames, faster
      return self.world.render_many(self.scene, self.camera, t_s.tolist())
    return [self.world.render(self.scene, self.camera, float(t))
            for t in t_s]

  def start(self):
    """Renders frame 0 and sets every simulator's reference from it."""
    t0 = time.perf_counter()
    frame0 = self.world.render(self.scene, self.camera, 0.0)
    self._tick("render", t0)
    t0 = time.perf_counter()
    for n, lg in self._logs_of(frame0.gray).items():
      self.sims[n].reset(lg, int(self.times[0]))
    self._tick("simulate", t0)

  def label_frame(self, k: int) -> dict[str, dict[str, Any]]:
    """Renders and simulates up to label frame k; its example per sensor."""
    preset, k_sub = self.preset, self.preset.substeps
    ts = self.times[k * k_sub + 1:(k + 1) * k_sub + 1]
    t0 = time.perf_counter()
    frames = self._render_many(ts / 1e6)
    gray = np.stack([f.gray for f in frames])
    self._tick("render", t0)
    t0 = time.perf_counter()
    logs = self._logs_of(gray)
    self._tick("simulate", t0)
    for n, lg in logs.items():
      t0 = time.perf_counter()
      ev = bin_events(self.sims[n].step(lg, ts), preset.sensor_scale)
      self.pending[n] = (np.concatenate([self.pending[n], ev])
                         if self.pending[n].size else ev)
      self._tick(f"simulate/{n}", t0)
    t_end = int(ts[-1])
    t_start = t_end - preset.window_us
    t0 = time.perf_counter()
    gt = self.world.ground_truth(self.scene, self.camera, float(t_end) / 1e6,
                                 instance=frames[-1].instance)
    if preset.sensor_scale > 1:
      gt = dict(gt, boxes=np.asarray(gt["boxes"], np.float32)
                / np.float32(preset.sensor_scale))
    boxes, labels, tids, fine = _filter_gt(self.world, gt, preset.height,
                                           preset.width)
    self._tick("ground_truth", t0)
    out = {}
    for s in self.sensors:
      ev = self.pending[s.name]
      i0, i1 = np.searchsorted(ev["t"], [t_start, t_end], side="left")
      window, self.pending[s.name] = ev[i0:i1], ev[i1:]
      out[s.name] = schema.make_example(
          events=np.ascontiguousarray(window), boxes=boxes, labels=labels,
          track_ids=tids, fine_labels=fine, config=s.name,
          town=int(self.town), route=int(self.route),
          sequence_id=layout.sequence_id(preset.name, s.name, self.town,
                                         self.route),
          frame_index=k, t_start_us=t_start, t_end_us=t_end,
          height=preset.height, width=preset.width)
    return out


def bin_events(events: np.ndarray, k: int) -> np.ndarray:
  """Sensor-pixel events -> events on the k-times coarser stored grid.

  Args:
    events: `EVENT_DTYPE` [N] with (x, y) on the sensor's pixel array.
    k: the preset's `sensor_scale` (>= 1).

  Returns:
    The same events (same order, times and polarities) with x // k, y // k:
    a stored pixel collects the events of its k x k sensor pixels, as RVT
    bins 1 Mpx events by 2.
  """
  if k == 1:
    return events
  out = events.copy()
  out["x"] //= k
  out["y"] //= k
  return out


def _filter_gt(world, gt: dict, height: int, width: int):
  """World ground truth -> (boxes, merged labels, track ids, fine labels).

  Returns float32 [M, 4] boxes and int32 [M] merged labels, track ids and
  fine labels (index into `schema.FINE_CLASSES`), for the kept boxes only.

  Keeps boxes that pass the paper's size filter and are at least partly
  visible in the instance buffer (a fully occluded vehicle leaves no events).
  """
  boxes = np.asarray(gt["boxes"], np.float32).reshape(-1, 4)
  fine = np.asarray(gt["labels"], np.int32).reshape(-1)
  tids = np.asarray(gt["track_ids"], np.int32).reshape(-1)
  keep = np.asarray(world.filter_boxes(boxes, height, width), bool)
  if "visible_fraction" in gt:
    keep &= np.asarray(gt["visible_fraction"]).reshape(-1) > 0
  fine = fine[keep]
  unknown = sorted({int(c) for c in fine} - set(schema.FINE_TO_MERGED))
  if unknown:
    raise ValueError(f"world ground truth has fine classes {unknown}; "
                     f"known: {dict(enumerate(schema.FINE_CLASSES))}")
  merged = np.array([schema.FINE_TO_MERGED[int(c)] for c in fine], np.int32)
  return boxes[keep], merged, tids[keep], fine


# ---------------------------------------------------------------------------
# The resumable driver.


@dataclasses.dataclass(frozen=True)
class WorkUnit:
  """One rendering pass: a sequence at one FoV, for the listed configs."""
  split: str
  town: int
  route: int
  fov_deg: float
  configs: tuple[str, ...]


def shard_is_current(path: str, preset: presets_lib.Preset) -> bool:
  """Whether the raw shard at `path` exists and is this world's and preset's.

  A shard left by an older world (WORLD_VERSION) or an older definition of
  the preset (another duration), or a damaged file, counts as missing, so it
  is rendered again rather than packed.
  """
  if not os.path.exists(path):
    return False
  try:
    meta, frames = layout.shard_meta(path)
  except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile):
    return False
  return (meta.get("world_version") == WORLD_VERSION
          and frames == preset.frames_per_sequence)


def plan(preset: presets_lib.Preset, configs: Sequence[str],
         raw_dir: str, built: Iterable[str] = ()) -> list[WorkUnit]:
  """The rendering passes still needed: (sequence, FoV) -> missing configs.

  Ordered FoV group by group (largest group first), so whole configurations
  finish, and can be packed, as early as possible.
  """
  built = set(built)
  groups: dict[float, list[str]] = {}
  for c in configs:
    if c not in built:
      groups.setdefault(sensors_lib.get(c).fov_deg, []).append(c)
  units = []
  for fov, names in sorted(groups.items(), key=lambda kv: (-len(kv[1]),
                                                            kv[0])):
    for split in presets_lib.SPLITS:
      for town, route in preset.sequences(split):
        missing = tuple(n for n in names if not shard_is_current(
            layout.shard_path(raw_dir, preset.name, n, split, town, route),
            preset))
        if missing:
          units.append(WorkUnit(split, town, route, fov, missing))
  return units


def _clean_stale(raw_dir: str, preset: str, data_dir: str) -> None:
  """Removes temporary files a killed run left behind (never complete)."""
  for p in glob.glob(os.path.join(raw_dir, preset, "*", "*", "*.tmp-*")):
    with contextlib.suppress(FileNotFoundError):
      os.remove(p)
  for p in glob.glob(os.path.join(data_dir, layout.BUILDER_NAME,
                                  f"{preset}_*", "incomplete.*")):
    shutil.rmtree(p, ignore_errors=True)


def pack(preset: str, config: str, data_dir: str, raw_dir: str) -> None:
  """Packs the finished raw shards of (preset, config) into TFDS."""
  from data_pipeline import evdg_dataset  # pylint: disable=g-import-not-at-top
  builder = evdg_dataset.EvdgDataset(
      config=evdg_dataset.builder_config_name(preset, config),
      data_dir=data_dir, file_format="array_record", raw_dir=raw_dir)
  import tensorflow_datasets as tfds  # pylint: disable=g-import-not-at-top
  tfds.disable_progress_bar()  # our own bar shows the progress
  # Statistics would need TensorFlow; skipping them also saves a pass.
  builder.download_and_prepare(download_config=tfds.download.DownloadConfig(
      compute_stats=tfds.download.ComputeStatsMode.SKIP))
  with contextlib.suppress(OSError):  # TFDS leaves an empty downloads/ tree
    os.removedirs(os.path.join(data_dir, "downloads", "extracted"))


def _do_unit(preset: str, u: WorkUnit, raw_dir: str, world=None,
             simulator=None, on_frame=None) -> tuple[WorkUnit, float, dict]:
  """Renders + simulates one work unit and writes its shards atomically.

  Returns:
    (unit, wall seconds, timings). A top-level function so that worker
    processes can run it.
  """
  p = presets_lib.get(preset)
  tu = time.perf_counter()
  timings: dict[str, float] = {}
  sens = [sensors_lib.get(n) for n in u.configs]
  examples = produce_group(p, u.town, u.route, sens, world=world,
                           simulator=simulator, on_frame=on_frame,
                           timings=timings)
  for n in u.configs:
    layout.write_shard(
        layout.shard_path(raw_dir, p.name, n, u.split, u.town, u.route),
        examples[n], {"preset": p.name, "split": u.split,
                      "sensor": sensors_lib.get(n).to_dict(),
                      "world_version": WORLD_VERSION})
  return u, time.perf_counter() - tu, timings


def _units_in_process(p, units, raw_dir, world, simulator, bar):
  for u in units:
    step = 1 + len(u.configs)
    yield _do_unit(p.name, u, raw_dir, world, simulator,
                   on_frame=lambda s=step: bar.update(s))


def _beam_unit(unit: dict[str, Any], preset: str, raw_dir: str) -> str:
  """One work unit inside a Beam worker; its report as a JSON line."""
  u = WorkUnit(**dict(unit, configs=tuple(unit["configs"])))
  _, sec, tim = _do_unit(preset, u, raw_dir)
  return json.dumps({"unit": dataclasses.asdict(u), "seconds": sec,
                     "timings": tim}, sort_keys=True)


def _units_in_beam(p, units, raw_dir, runner, options, bar):
  """Runs the work units as an Apache Beam pipeline, then reports them.

  The pipeline is Create(units) -> Reshuffle (so that the runner spreads the
  units over its workers instead of keeping one bundle) -> render + simulate
  + write shards -> the per-unit reports as JSON lines beside the shards,
  read back here once the pipeline has finished.
  """
  try:
    import apache_beam as beam  # pylint: disable=g-import-not-at-top
    from apache_beam.options import pipeline_options  # pylint: disable=g-import-not-at-top
  except ImportError as e:
    raise RuntimeError("--beam_runner needs apache-beam (pip install -r "
                       "requirements.txt)") from e
  if not units:
    return
  report_dir = os.path.join(raw_dir, p.name, f"beam-{os.getpid()}")
  shutil.rmtree(report_dir, ignore_errors=True)
  options = list(options)
  if not any(o.startswith("--default_sdk_harness_log_level") for o in options):
    # Beam's workers log every bundle at INFO; the progress is ours.
    options.append("--default_sdk_harness_log_level=WARNING")
  opts = pipeline_options.PipelineOptions(options, runner=runner)
  with beam.Pipeline(options=opts) as pipeline:
    _ = (pipeline
         | "units" >> beam.Create([dataclasses.asdict(u) for u in units])
         | "spread" >> beam.Reshuffle()
         | "render_and_simulate" >> beam.Map(_beam_unit, p.name, raw_dir)
         | "reports" >> beam.io.WriteToText(
             os.path.join(report_dir, "units"), file_name_suffix=".jsonl"))
  reports = []
  for path in sorted(glob.glob(os.path.join(report_dir, "units*.jsonl"))):
    with open(path) as f:
      reports += [json.loads(line) for line in f if line.strip()]
  shutil.rmtree(report_dir, ignore_errors=True)
  # Report in plan order, so that configurations are packed in that order.
  order = {u: i for i, u in enumerate(units)}
  done = sorted(((WorkUnit(**dict(r["unit"], configs=tuple(
      r["unit"]["configs"]))), r["seconds"], r["timings"]) for r in reports),
                key=lambda x: order[x[0]])
  if [u for u, _, _ in done] != list(units):
    raise RuntimeError(f"the Beam pipeline reported {len(done)} of "
                       f"{len(units)} work units")
  for u, sec, tim in done:
    bar.update(p.frames_per_sequence * (1 + len(u.configs)))
    yield u, sec, tim


def _units_in_workers(p, units, raw_dir, workers, bar):
  import concurrent.futures as cf  # pylint: disable=g-import-not-at-top
  import multiprocessing  # pylint: disable=g-import-not-at-top
  import queue as queue_lib  # pylint: disable=g-import-not-at-top
  # spawn: JAX must not be forked; each worker imports and compiles once.
  ctx = multiprocessing.get_context("spawn")
  with ctx.Manager() as manager, cf.ProcessPoolExecutor(
      workers, mp_context=ctx) as ex:
    ticks = manager.Queue()  # per-label-frame progress from the workers
    futures = {ex.submit(_do_unit, p.name, u, raw_dir, None, None,
                         _Tick(ticks, 1 + len(u.configs))): u for u in units}
    pending = set(futures)
    try:
      while pending:
        done, pending = cf.wait(pending, timeout=0.5,
                                return_when=cf.FIRST_COMPLETED)
        with contextlib.suppress(queue_lib.Empty):
          while True:
            bar.update(ticks.get_nowait())
        for fut in done:
          yield fut.result()
    finally:
      for fut in futures:
        fut.cancel()


class _Tick:
  """Picklable progress callback: puts `step` on a manager queue."""

  def __init__(self, q, step):
    self.q, self.step = q, step

  def __call__(self):
    self.q.put(self.step)


def run(preset: str | presets_lib.Preset, configs: str | Sequence[str] = "all",
        data_dir: str | None = None, *, keep_raw: bool = False,
        progress: bool = True, workers: int = 1, world=None, simulator=None,
        after_unit: Callable[[WorkUnit], None] | None = None,
        beam_runner: str | None = None, beam_options: Sequence[str] = ()
        ) -> dict[str, Any]:
  """Builds (preset, configs) into data_dir; resumes an interrupted build.

  Args:
    preset: preset name or `Preset`.
    configs: "all", a comma-separated string or a list of config names.
    data_dir: dataset root (default `layout.default_data_dir()`).
    keep_raw: keep the raw shards after packing.
    progress: show a tqdm progress bar with an ETA (stderr).
    workers: processes rendering/simulating work units in parallel (1 = in
      this process, progress per label frame; > 1 = spawned workers,
      progress per unit). Results do not depend on it.
    world, simulator: modules to use instead of the real ones (tests; only
      with workers=1).
    after_unit: called after each finished work unit (tests use it to
      simulate a kill).
    beam_runner: run the work units as an Apache Beam pipeline on this
      runner ("DirectRunner", "DataflowRunner", "FlinkRunner", ...) instead
      of here or in `workers` processes. Results do not depend on it.
    beam_options: Beam pipeline options, e.g. ["--direct_num_workers=2",
      "--direct_running_mode=multi_processing"].

  Returns:
    A summary: {"built": [...], "skipped": [...], "seconds": float,
    "pack_seconds": {config: s}, "unit_seconds": [(unit, s), ...],
    "timings": {"render" | "ground_truth" | "simulate/<config>": s}}.
  """
  p = presets_lib.get(preset)
  names = sensors_lib.parse_names(configs)
  if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
    raise ValueError(f"workers must be an int >= 1, got {workers!r}")
  if (workers > 1 or beam_runner) and (world is not None
                                       or simulator is not None):
    raise ValueError("custom world/simulator modules need workers=1 and no "
                     "beam_runner")
  if beam_options and not beam_runner:
    raise ValueError(f"Beam pipeline options {list(beam_options)} need "
                     "beam_runner")
  data_dir = os.path.abspath(data_dir or layout.default_data_dir())
  raw_dir = layout.raw_dir(data_dir)
  t0 = time.perf_counter()
  os.makedirs(data_dir, exist_ok=True)
  _clean_stale(raw_dir, p.name, data_dir)
  built = [n for n in names if layout.is_built(p.name, n, data_dir)]
  units = plan(p, names, raw_dir, built)
  todo = [n for n in names if n not in built]
  remaining = {n: sum(n in u.configs for u in units) for n in todo}
  # Progress in cost units: a label frame costs one render + one simulation
  # per configuration sharing it.
  total = sum(p.frames_per_sequence * (1 + len(u.configs)) for u in units)
  summary = {"built": [], "skipped": built, "pack_seconds": {},
             "unit_seconds": [], "timings": {}}
  bar = _progress_bar(total, progress, f"{p.name} x {len(todo)} configs")
  try:
    for n in todo:  # configurations whose shards all exist already
      if remaining[n] == 0:
        summary["pack_seconds"][n] = _pack_and_clean(p, n, data_dir, raw_dir,
                                                     keep_raw)
        summary["built"].append(n)
    if beam_runner:
      done = _units_in_beam(p, units, raw_dir, beam_runner, beam_options,
                            bar)
    elif workers == 1:
      done = _units_in_process(p, units, raw_dir, world, simulator, bar)
    else:
      done = _units_in_workers(p, units, raw_dir, workers, bar)
    for u, sec, tim in done:
      summary["unit_seconds"].append((u, sec))
      for k, v in tim.items():
        summary["timings"][k] = summary["timings"].get(k, 0.0) + v
      if after_unit is not None:
        after_unit(u)
      for n in u.configs:
        remaining[n] -= 1
        if remaining[n] == 0:
          bar.set_postfix_str(f"packing {n}")
          summary["pack_seconds"][n] = _pack_and_clean(
              p, n, data_dir, raw_dir, keep_raw)
          summary["built"].append(n)
  finally:
    bar.close()
  summary["seconds"] = time.perf_counter() - t0
  return summary


def _pack_and_clean(p, name, data_dir, raw_dir, keep_raw) -> float:
  t = time.perf_counter()
  pack(p.name, name, data_dir, raw_dir)
  if not keep_raw:
    shutil.rmtree(os.path.join(raw_dir, p.name, name), ignore_errors=True)
  return time.perf_counter() - t


def _progress_bar(total, enabled, desc):
  from tqdm import tqdm  # pylint: disable=g-import-not-at-top
  return tqdm(total=total, disable=not enabled, desc=desc, unit="cost",
              file=sys.stderr, smoothing=0.1, dynamic_ncols=True)


FLAGS = flags.FlagValues()
flags.DEFINE_string("preset", presets_lib.DEFAULT_PRESET,
                    f"size preset: {', '.join(presets_lib.PRESETS)}",
                    flag_values=FLAGS)
flags.DEFINE_string("configs", "all",
                    "'all' or a comma-separated list, e.g. base,e3,e7",
                    flag_values=FLAGS)
flags.DEFINE_string("data_dir", None,
                    "dataset root (default $EVDG_DATA_DIR or <repo>/data)",
                    flag_values=FLAGS)
flags.DEFINE_bool("keep_raw", False,
                  "keep the raw per-sequence shards after packing",
                  flag_values=FLAGS)
flags.DEFINE_bool("no_progress", False, "no progress bar", flag_values=FLAGS)
flags.DEFINE_integer("workers", 1,
                     "parallel worker processes (2 uses both cores of a "
                     "2-core machine; results are identical)",
                     flag_values=FLAGS)
flags.DEFINE_string("beam_runner", None,
                    "render and simulate as an Apache Beam pipeline on this "
                    "runner (DirectRunner, DataflowRunner, FlinkRunner, "
                    "SparkRunner; results are identical); flags this "
                    "command does not know go to Beam, e.g. "
                    "--direct_num_workers=4 "
                    "--direct_running_mode=multi_processing",
                    flag_values=FLAGS)


def main(argv: Sequence[str] | None = None) -> int:
  """CLI entry point; `argv` without the program name. Returns the exit
  status (usage errors exit with 2)."""
  prog = "python -m data_pipeline.generate"
  # What absl does not know goes to Beam as pipeline options.
  beam_options = cli.parse(FLAGS, argv, prog=prog, doc=__doc__,
                           known_only=True)
  f = FLAGS
  try:
    presets_lib.get(f.preset)
    sensors_lib.parse_names(f.configs)
    if f.workers < 1:
      raise ValueError(f"--workers must be >= 1, got {f.workers}")
    if beam_options and not f.beam_runner:
      raise ValueError(f"unrecognized arguments: {' '.join(beam_options)} "
                       "(pipeline options need --beam_runner)")
    if f.beam_runner and f.workers != 1:
      raise ValueError("--workers is for the local pool; with --beam_runner "
                       "the runner's own options set the parallelism")
  except ValueError as e:
    cli.usage_error(prog, str(e))
  # The importable module's `run`: under `python -m` this file is __main__,
  # whose functions Beam workers cannot look up by name when unpickling.
  gen = importlib.import_module("data_pipeline.generate")
  s = gen.run(f.preset, f.configs, f.data_dir, keep_raw=f.keep_raw,
              progress=not f.no_progress, workers=f.workers,
              beam_runner=f.beam_runner, beam_options=beam_options)
  print(f"built {len(s['built'])} configuration(s) "
        f"{','.join(s['built']) or '-'}; already built: "
        f"{','.join(s['skipped']) or '-'}; {s['seconds']:.1f} s; data_dir="
        f"{os.path.abspath(f.data_dir or layout.default_data_dir())}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
