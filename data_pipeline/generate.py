"""Generates the 14-configuration event dataset (resumable, with an ETA).

  python -m data_pipeline.generate --preset=small --configs=all
  python -m data_pipeline.generate --preset=smoke --configs=base,e3 \\
      --data_dir=/tmp/evdg
  python -m data_pipeline.generate --preset=small --configs=all --keep_frames
  python -m data_pipeline.generate --preset=small --configs=e12 --splits=test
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

Keeping the frames (`--keep_frames`, opt-in). The rendered gray frames of
each (sequence, FoV) and their times are also stored, compressed, under
`<data_dir>/evdg_frames/<preset>/fov<deg>/<split>/` (`layout.FramesWriter`):
exactly what the simulators consumed, so `python -m data_pipeline.resimulate`
can run any sensor setting of a stored FoV on them and get the events this
build would have stored for it. The dataset's bytes do not depend on the
flag. With it, a (sequence, FoV) whose frames file is missing is rendered
(only rendered, when its configurations are already built).

Splits (`--splits`, default all). A configuration can be built with a
subset of train / validation / test (`run` also takes a per-configuration
mapping): its TFDS dataset then holds only those splits, each the same
records as in a full build, and a (split, FoV) that no configuration needs
is neither rendered nor simulated. The default training run builds train,
validation and test of its mixture and only test of the configurations it
only evaluates (`data_pipeline.sources.ensure`), 42 % less work on
`small`. A configuration built without a split that is asked for later is
rebuilt with the union of its splits and the new ones: a prepared TFDS
dataset cannot gain a split, so the new build is packed beside the old one
and replaces it when complete (its raw shards are rendered again, unless
--keep_raw kept them).

Resumability. Work happens in two stages with atomic completion markers
(frames files, when kept, are written like the raw shards):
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
import zlib
from typing import Any, Callable, Iterable, Mapping, Sequence

from absl import flags
import numpy as np

from data_pipeline import layout
from data_pipeline import presets as presets_lib
from data_pipeline import schema
from data_pipeline import workers as workers_lib
from evdg.core import command_line as cli
from evdg.core import errors
from evdg.core import sensors as sensors_lib
from evdg.core import workdir_lock
from evdg.events.types import empty_events

# Bump when the world renders differently (textures, shading, traffic): raw
# shards of another world version are rendered again, never reused.
WORLD_VERSION = 4


# ---------------------------------------------------------------------------
# Producing the examples of one sequence for the configurations of one FoV.


def default_world():
  """The procedural world module (imported on first use; tests pass a
  small fake instead)."""
  return importlib.import_module("data_pipeline.world")


def default_simulator():
  """The DVS simulator module (imported on first use; tests pass a fake)."""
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
                  timings: dict[str, float] | None = None,
                  frames: layout.FramesWriter | None = None,
                  fov_deg: float | None = None
                  ) -> dict[str, list[dict[str, Any]]]:
  """Renders one sequence at one FoV and simulates each sensor on it.

  Args:
    preset: the size preset (resolution, duration, rates, window).
    town: town index (seed of layout, textures and traffic).
    route: route index within the town.
    sensors: sensor configurations, all with the same `fov_deg` (may be
      empty when `frames` is given: only render).
    world: the world module (default `data_pipeline.world`): `Scene`,
      `Camera`, `render` (and `render_many` if it has one), `ground_truth`,
      `filter_boxes`.
    simulator: the simulator module (default `evdg.events.simulator`):
      `DVSSimulator`, `log_intensity`.
    on_frame: called after each label frame (progress).
    timings: if given, wall seconds are added under "render",
      "ground_truth" and "simulate/<config>" (benchmarks).
    frames: if given, receives every frame the simulators consume, as
      `frames.add(gray [n, H_s, W_s], times int64 [n] us)` chunks: frame 0,
      then one chunk per label period (H_s x W_s = the sensor's pixel
      array, `preset.sensor_height` x `preset.sensor_width`).
    fov_deg: the FoV to render; needed only when `sensors` is empty.

  Returns:
    config name -> the sequence's schema examples, in frame order.
  """
  if not sensors and frames is None:
    raise ValueError("produce_group needs at least one sensor (or frames to "
                     "keep)")
  fovs = {s.fov_deg for s in sensors} | (
      set() if fov_deg is None else {float(fov_deg)})
  if len(fovs) != 1:
    raise ValueError(f"sensors of one group must share the FoV, got {fovs}"
                     if fovs else "produce_group without sensors needs "
                     "fov_deg")
  run = _GroupRun(preset, town, route, sensors, fovs.pop(),
                  world or default_world(),
                  simulator or default_simulator(),
                  {} if timings is None else timings, frames)
  run.start()
  out = {s.name: [] for s in sensors}
  for k in range(preset.frames_per_sequence):
    for name, example in run.label_frame(k).items():
      out[name].append(example)
    if on_frame is not None:
      on_frame()
  return out


class EventStream:
  """One sensor's streaming simulator and its events not yet windowed.

  The generator runs one per configuration of a rendered FoV and
  `data_pipeline.resimulation` one on the kept frames: the same simulator
  calls on the same frames and the same window cut, hence the same events.
  """

  def __init__(self, simulator, sensor: sensors_lib.SensorConfig,
               preset: presets_lib.Preset):
    """Args:
      simulator: the simulator module (`DVSSimulator`).
      sensor: the sensor configuration.
      preset: gives the sensor's pixel array and `sensor_scale`.
    """
    # The DVS runs on the sensor's own pixel array (`preset.sensor_scale`
    # times the stored grid); its events are binned to the stored grid.
    self.sim = simulator.DVSSimulator(sensor, preset.sensor_height,
                                      preset.sensor_width)
    self.scale = preset.sensor_scale
    self.pending = empty_events()

  def reset(self, log_frame: np.ndarray, t_us: int) -> None:
    """Sets the reference from the first frame (float [H_s, W_s] log
    intensity at t_us); no events."""
    self.sim.reset(log_frame, t_us)

  def step(self, log_frames: np.ndarray, times_us: np.ndarray) -> None:
    """Simulates float [n, H_s, W_s] log frames at int64 [n] us times and
    buffers their events, binned to the stored grid."""
    ev = bin_events(self.sim.step(log_frames, times_us), self.scale)
    self.pending = (np.concatenate([self.pending, ev]) if self.pending.size
                    else ev)

  def window(self, t_start: int, t_end: int) -> np.ndarray:
    """EVENT_DTYPE [N], the buffered events in [t_start, t_end) (us).

    Earlier events are dropped (windows shorter than the label period leave
    gaps); later ones stay buffered for the next window.
    """
    ev = self.pending
    i0, i1 = np.searchsorted(ev["t"], [t_start, t_end], side="left")
    window, self.pending = ev[i0:i1], ev[i1:]
    return np.ascontiguousarray(window)


class _GroupRun:
  """The state of `produce_group`: one scene and camera, one `EventStream`
  per sensor, the frames sink, the wall-time tally."""

  def __init__(self, preset, town, route, sensors, fov_deg, world, simulator,
               timings, frames=None):
    self.preset, self.town, self.route = preset, town, route
    self.sensors, self.world, self.simulator = sensors, world, simulator
    self.timings, self.frames = timings, frames
    # The world and the DVS run on the sensor's own pixel array
    # (`preset.sensor_scale` times the stored grid); events and boxes are
    # then expressed on the stored grid (`bin_events`, boxes / scale).
    h, w = preset.sensor_height, preset.sensor_width
    self.scene = world.Scene.create(town, route, duration_s=preset.duration_s,
                                    ego_speed=preset.ego_speed,
                                    parking=preset.parking)
    self.camera = world.Camera(w, h, fov_deg)
    self.times = _render_times_us(preset)
    self.streams = {s.name: EventStream(simulator, s, preset)
                    for s in sensors}
    self.eps = {s.name: s.log_eps for s in sensors}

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
    if self.frames is not None:
      t0 = time.perf_counter()
      self.frames.add(frame0.gray[None], self.times[:1])
      self._tick("keep_frames", t0)
    t0 = time.perf_counter()
    for n, lg in self._logs_of(frame0.gray).items():
      self.streams[n].reset(lg, int(self.times[0]))
    self._tick("simulate", t0)

  def label_frame(self, k: int) -> dict[str, dict[str, Any]]:
    """Renders and simulates up to label frame k; its example per sensor."""
    preset, k_sub = self.preset, self.preset.substeps
    ts = self.times[k * k_sub + 1:(k + 1) * k_sub + 1]
    t0 = time.perf_counter()
    frames = self._render_many(ts / 1e6)
    gray = np.stack([f.gray for f in frames])
    self._tick("render", t0)
    if self.frames is not None:
      t0 = time.perf_counter()
      self.frames.add(gray, ts)
      self._tick("keep_frames", t0)
    if not self.sensors:  # only keeping the frames: no events, no boxes
      return {}
    t0 = time.perf_counter()
    logs = self._logs_of(gray)
    self._tick("simulate", t0)
    for n, lg in logs.items():
      t0 = time.perf_counter()
      self.streams[n].step(lg, ts)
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
      out[s.name] = schema.make_example(
          events=self.streams[s.name].window(t_start, t_end), boxes=boxes,
          labels=labels,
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
  """One rendering pass: a sequence at one FoV, for the listed configs
  (possibly none), keeping its frames if `frames`."""
  split: str
  town: int
  route: int
  fov_deg: float
  configs: tuple[str, ...]
  frames: bool = False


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


def frames_meta(preset: presets_lib.Preset, split: str, town: int,
                route: int, fov_deg: float) -> dict[str, Any]:
  """What a frames file records about its rendering (`layout.FramesWriter`'s
  meta): the sequence, the FoV, the world version and the preset fields
  that the frames or their resimulation depend on."""
  p = preset
  return {"preset": p.name, "split": split, "town": int(town),
          "route": int(route), "fov_deg": float(fov_deg),
          "world_version": WORLD_VERSION, "duration_s": float(p.duration_s),
          "render_hz": p.render_hz, "label_hz": p.label_hz,
          "window_us": p.window_us, "height": p.height, "width": p.width,
          "sensor_scale": p.sensor_scale}


def frames_are_current(path: str, preset: presets_lib.Preset, split: str,
                       town: int, route: int, fov_deg: float) -> bool:
  """Whether the frames file at `path` exists and is this world's and
  preset's rendering of (split, town, route, fov_deg).

  A file of another world version or preset definition, or whose index
  cannot be read (a truncated file), counts as missing and is rendered
  again; damage inside a chunk is found when the chunk is read
  (`data_pipeline.resimulation`).
  """
  if not os.path.exists(path):
    return False
  try:
    with layout.FramesReader(path) as r:
      meta = r.meta
  except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile,
          zlib.error):
    return False
  want = frames_meta(preset, split, town, route, fov_deg)
  return {k: meta.get(k) for k in want} == want


def plan(preset: presets_lib.Preset, configs: Sequence[str],
         raw_dir: str, built: Iterable[str] = (),
         frames_dir: str | None = None,
         splits: Mapping[str, Sequence[str]] | None = None
         ) -> list[WorkUnit]:
  """The rendering passes still needed: (sequence, FoV) -> missing configs.

  Ordered FoV group by group (largest group first), so whole configurations
  finish, and can be packed, as early as possible. A (split, FoV) that no
  configuration of that FoV needs is neither rendered nor simulated.

  Args:
    preset: the preset.
    configs: the configurations asked for.
    raw_dir: the raw shards' root.
    built: the configurations already packed (nothing to simulate).
    frames_dir: the frames root when keeping frames: a (sequence, FoV) of
      `configs` whose frames file is not current is a unit too (with
      `frames` set, and no configs if they are all done), for the splits
      that some configuration of that FoV needs.
    splits: config -> the splits it needs (`layout.split_needs`); a
      configuration it does not name (or splits=None) needs all three.

  Returns:
    The work units, each a (split, sequence, FoV) with the configurations
    still to simulate on it.
  """
  built = set(built)
  splits = splits or {}
  needs = {n: tuple(splits.get(n, presets_lib.SPLITS)) for n in configs}
  groups: dict[float, list[str]] = {}
  for c in configs:
    groups.setdefault(sensors_lib.get(c).fov_deg, []).append(c)
  todo = lambda group: [c for c in group if c not in built]
  units = []
  for fov, group in sorted(groups.items(), key=lambda kv: (-len(todo(kv[1])),
                                                           kv[0])):
    if not todo(group) and frames_dir is None:
      continue
    for split in presets_lib.SPLITS:
      names = [c for c in todo(group) if split in needs[c]]
      keep = frames_dir is not None and any(split in needs[c] for c in group)
      if names or keep:
        units += _split_units(preset, split, fov, names, raw_dir,
                              frames_dir if keep else None)
  return units


def _split_units(preset, split, fov, names, raw_dir, frames_dir):
  """The units of one (split, FoV): per sequence, the configurations of
  `names` whose shard is not current, and whether its frames (when
  `frames_dir` is given) must be rendered."""
  units = []
  for town, route in preset.sequences(split):
    missing = tuple(n for n in names if not shard_is_current(
        layout.shard_path(raw_dir, preset.name, n, split, town, route),
        preset))
    frames = frames_dir is not None and not frames_are_current(
        layout.frames_path(frames_dir, preset.name, fov, split, town,
                           route), preset, split, town, route, fov)
    if missing or frames:
      units.append(WorkUnit(split, town, route, fov, missing, frames))
  return units


def _clean_stale(raw_dir: str, preset: str, data_dir: str) -> None:
  """Removes temporary files a killed run left behind (never complete)."""
  frames_root = layout.frames_dir(data_dir)
  for p in (glob.glob(os.path.join(raw_dir, preset, "*", "*", "*.tmp-*"))
            + glob.glob(os.path.join(frames_root, preset, "*", "*",
                                     "*.tmp-*"))):
    with contextlib.suppress(FileNotFoundError):
      os.remove(p)
  for p in glob.glob(os.path.join(data_dir, layout.BUILDER_NAME,
                                  f"{preset}_*", "incomplete.*")):
    shutil.rmtree(p, ignore_errors=True)
  # A rebuild killed between its two renames (`pack`): the old build is
  # put back if nothing replaced it, else dropped.
  for p in glob.glob(os.path.join(data_dir, layout.BUILDER_NAME,
                                  f"{preset}_*", "*.replaced-*")):
    final = p[:p.rindex(".replaced-")]
    if os.path.exists(final):
      shutil.rmtree(p, ignore_errors=True)
    else:
      os.replace(p, final)


def pack(preset: str, config: str, data_dir: str, raw_dir: str,
         splits: Sequence[str] = presets_lib.SPLITS) -> None:
  """Packs the finished raw shards of (preset, config) into TFDS.

  Args:
    preset, config: what to pack.
    data_dir: the dataset root.
    raw_dir: the raw shards' root; every shard of `splits` must exist.
    splits: the splits to pack (the prepared dataset holds only these).

  A TFDS prepared dataset cannot gain splits, so an existing build of the
  configuration (with other splits) is replaced: the new one is packed
  beside it and swapped in once complete, so a kill while packing leaves
  the old build readable.
  """
  final = layout.built_dir(preset, config, data_dir)
  if not os.path.isdir(final):
    _prepare(preset, config, data_dir, raw_dir, splits)
    return
  # <config>/incomplete.*: what `_clean_stale` removes after a kill.
  root = os.path.join(os.path.dirname(final), f"incomplete.rebuild-"
                      f"{os.getpid()}")
  shutil.rmtree(root, ignore_errors=True)
  try:
    _prepare(preset, config, root, raw_dir, splits)
    old = f"{final}.replaced-{os.getpid()}"
    os.replace(final, old)
    os.replace(layout.built_dir(preset, config, root), final)
    shutil.rmtree(old)
  finally:
    shutil.rmtree(root, ignore_errors=True)


def _prepare(preset, config, data_dir, raw_dir, splits) -> None:
  """TFDS `download_and_prepare` of (preset, config, splits) under
  data_dir."""
  from data_pipeline import evdg_dataset  # pylint: disable=g-import-not-at-top
  builder = evdg_dataset.EvdgDataset(
      config=evdg_dataset.builder_config_name(preset, config),
      data_dir=data_dir, file_format="array_record", raw_dir=raw_dir,
      build_splits=tuple(splits))
  import tensorflow_datasets as tfds  # pylint: disable=g-import-not-at-top
  tfds.disable_progress_bar()  # our own bar shows the progress
  # Statistics would need TensorFlow; skipping them also saves a pass.
  builder.download_and_prepare(download_config=tfds.download.DownloadConfig(
      compute_stats=tfds.download.ComputeStatsMode.SKIP))
  with contextlib.suppress(OSError):  # TFDS leaves an empty downloads/ tree
    os.removedirs(os.path.join(data_dir, "downloads", "extracted"))


def _do_unit(preset: str, u: WorkUnit, raw_dir: str, world=None,
             simulator=None, on_frame=None, frames_dir: str | None = None
             ) -> tuple[WorkUnit, float, dict]:
  """Renders + simulates one work unit and writes its shards atomically
  (and its frames file under `frames_dir`, if `u.frames`).

  Returns:
    (unit, wall seconds, timings). A top-level function so that worker
    processes can run it.
  """
  p = presets_lib.get(preset)
  tu = time.perf_counter()
  timings: dict[str, float] = {}
  sens = [sensors_lib.get(n) for n in u.configs]
  keep = contextlib.nullcontext()
  if u.frames:
    if frames_dir is None:
      raise ValueError(f"{u} keeps frames but no frames_dir was given")
    keep = layout.FramesWriter(
        layout.frames_path(frames_dir, p.name, u.fov_deg, u.split, u.town,
                           u.route),
        frames_meta(p, u.split, u.town, u.route, u.fov_deg))
  # The frames file is renamed into place when the pass is complete (before
  # the shards): a killed pass leaves only temporary files.
  with keep as frames:
    examples = produce_group(p, u.town, u.route, sens, world=world,
                             simulator=simulator, on_frame=on_frame,
                             timings=timings, frames=frames,
                             fov_deg=u.fov_deg)
  for n in u.configs:
    layout.write_shard(
        layout.shard_path(raw_dir, p.name, n, u.split, u.town, u.route),
        examples[n], {"preset": p.name, "split": u.split,
                      "sensor": sensors_lib.get(n).to_dict(),
                      "world_version": WORLD_VERSION})
  return u, time.perf_counter() - tu, timings


def _units_in_process(p, units, raw_dir, world, simulator, bar,
                      frames_dir):
  for u in units:
    step = 1 + len(u.configs)
    yield _do_unit(p.name, u, raw_dir, world, simulator,
                   on_frame=lambda s=step: bar.update(s),
                   frames_dir=frames_dir)


def _beam_unit(unit: dict[str, Any], preset: str, raw_dir: str,
               frames_dir: str | None = None) -> str:
  """One work unit inside a Beam worker; its report as a JSON line."""
  u = WorkUnit(**dict(unit, configs=tuple(unit["configs"])))
  _, sec, tim = _do_unit(preset, u, raw_dir, frames_dir=frames_dir)
  return json.dumps({"unit": dataclasses.asdict(u), "seconds": sec,
                     "timings": tim}, sort_keys=True)


def _units_in_beam(p, units, raw_dir, runner, options, bar, frames_dir):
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
         | "render_and_simulate" >> beam.Map(_beam_unit, p.name, raw_dir,
                                             frames_dir)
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


def _units_in_workers(p, units, raw_dir, workers, bar, frames_dir):
  import concurrent.futures as cf  # pylint: disable=g-import-not-at-top
  import multiprocessing  # pylint: disable=g-import-not-at-top
  import queue as queue_lib  # pylint: disable=g-import-not-at-top
  # spawn: JAX must not be forked; each worker imports and compiles once.
  ctx = multiprocessing.get_context("spawn")
  with ctx.Manager() as manager, cf.ProcessPoolExecutor(
      workers, mp_context=ctx, initializer=workers_lib.exit_with_parent,
      initargs=(os.getpid(),)) as ex:
    ticks = manager.Queue()  # per-label-frame progress from the workers
    futures = {ex.submit(_do_unit, p.name, u, raw_dir, None, None,
                         _Tick(ticks, 1 + len(u.configs)), frames_dir): u
               for u in units}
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


def run(preset: str | presets_lib.Preset,
        configs: str | Sequence[str] | Mapping[str, Any] = "all",
        data_dir: str | None = None, *,
        splits: str | Sequence[str] | None = None, keep_raw: bool = False,
        keep_frames: bool = False,
        progress: bool = True, workers: int = 1, world=None, simulator=None,
        after_unit: Callable[[WorkUnit], None] | None = None,
        beam_runner: str | None = None, beam_options: Sequence[str] = (),
        log: Callable[[str], object] = print
        ) -> dict[str, Any]:
  """Builds (preset, configs) into data_dir; resumes an interrupted build.

  Args:
    preset: preset name or `Preset`.
    configs: "all", a comma-separated string or a list of config names, or
      a mapping config name -> the splits it needs ("all", "test",
      ["train", "validation"]; `layout.split_needs`).
    data_dir: dataset root (default `layout.default_data_dir()`).
    splits: with config names, the splits to build for each ("all", "test",
      ["train", "validation"], ...; None = all three). A configuration
      holds only the splits it is built with; a split is the same bytes as
      in a full build. A configuration already built without a split that
      is asked for is rebuilt with the union of its splits and the asked
      ones (a prepared TFDS dataset cannot gain splits; `log` says so).
    keep_raw: keep the raw shards after packing.
    keep_frames: also store each (sequence, FoV)'s rendered frames under
      `layout.frames_dir(data_dir)` for `data_pipeline.resimulation`;
      frames files that are missing are rendered even for configurations
      that are already built. The dataset's bytes do not depend on it.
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
    log: where the rebuild notices go (one line per configuration).

  Returns:
    A summary: {"built": [...], "skipped": [...], "rebuilt": [configs that
    were built with fewer splits and are built again], "splits": {config:
    the splits it holds now, for the built and skipped ones}, "seconds":
    float, "pack_seconds": {config: s}, "unit_seconds": [(unit, s), ...],
    "timings": {"render" | "ground_truth" | "simulate/<config>" |
    "keep_frames": s}}.
  """
  p = presets_lib.get(preset)
  needs = layout.split_needs(configs, splits)
  names = list(needs)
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
  frames_dir = layout.frames_dir(data_dir) if keep_frames else None
  t0 = time.perf_counter()
  os.makedirs(data_dir, exist_ok=True)
  # One build per data dir: two would delete each other's partial files.
  workdir_lock.acquire(data_dir, f"building the {p.name} dataset")
  try:
    _clean_stale(raw_dir, p.name, data_dir)
    targets, rebuilt = build_targets(p.name, needs, data_dir, log)
    built = [n for n in names if n not in targets]
    units = plan(p, names, raw_dir, built, frames_dir,
                 splits={**needs, **targets})
    todo = list(targets)
    remaining = {n: sum(n in u.configs for u in units) for n in todo}
    # Progress in cost units: a label frame costs one render + one simulation
    # per configuration sharing it.
    total = sum(p.frames_per_sequence * (1 + len(u.configs)) for u in units)
    summary = {"built": [], "skipped": built, "rebuilt": rebuilt,
               "splits": {n: layout.built_splits(p.name, n, data_dir)
                          for n in built},
               "pack_seconds": {}, "unit_seconds": [], "timings": {}}

    def finish(n):
      summary["pack_seconds"][n] = _pack_and_clean(p, n, data_dir, raw_dir,
                                                   keep_raw, targets[n])
      summary["built"].append(n)
      summary["splits"][n] = targets[n]

    bar = _progress_bar(total, progress, f"{p.name} x {len(todo)} configs")
    try:
      for n in todo:  # configurations whose shards all exist already
        if remaining[n] == 0:
          finish(n)
      if beam_runner:
        done = _units_in_beam(p, units, raw_dir, beam_runner, beam_options,
                              bar, frames_dir)
      elif workers == 1:
        done = _units_in_process(p, units, raw_dir, world, simulator, bar,
                                 frames_dir)
      else:
        done = _units_in_workers(p, units, raw_dir, workers, bar, frames_dir)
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
            finish(n)
    finally:
      bar.close()
    summary["seconds"] = time.perf_counter() - t0
    return summary
  finally:
    workdir_lock.release(data_dir)


def build_targets(preset: str, needs: Mapping[str, Sequence[str]],
                  data_dir: str, log: Callable[[str], object] = print
                  ) -> tuple[dict[str, tuple[str, ...]], list[str]]:
  """What a build must (re)pack: the configurations lacking a needed split.

  Args:
    preset: the preset name.
    needs: config -> the splits asked for (`layout.split_needs`).
    data_dir: the dataset root.
    log: gets one line per configuration that is built with fewer splits
      and must be rebuilt.

  Returns:
    ({config: the splits to pack it with, `SPLITS` order}, [the configs
    among them that are built already, with other splits]). A built
    configuration keeps its splits: it is packed with their union with the
    asked ones, since a prepared TFDS dataset cannot gain a split.
  """
  targets, rebuilt = {}, []
  for name, want in needs.items():
    have = layout.built_splits(preset, name, data_dir)
    if set(want) <= set(have):
      continue
    targets[name] = tuple(s for s in presets_lib.SPLITS
                          if s in want or s in have)
    if have:
      rebuilt.append(name)
      log(f"{preset}/{name} is built with {', '.join(have)} only and "
          f"{', '.join(s for s in want if s not in have)} is asked for: "
          f"rebuilding it with {', '.join(targets[name])} (a TFDS dataset "
          "cannot gain splits; the old build stays until the new one is "
          "packed)")
  return targets, rebuilt


def _pack_and_clean(p, name, data_dir, raw_dir, keep_raw, splits) -> float:
  t = time.perf_counter()
  pack(p.name, name, data_dir, raw_dir, splits)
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
flags.DEFINE_string("splits", "all",
                    "'all' or a comma-separated subset of train,validation,"
                    "test: each configuration is built with these splits "
                    "only (the same bytes as in a full build); a "
                    "configuration built without one of them is rebuilt "
                    "with the union of its splits and these",
                    flag_values=FLAGS)
cli.define_data_dir(FLAGS)
flags.DEFINE_bool("keep_raw", False,
                  "keep the raw per-sequence shards after packing",
                  flag_values=FLAGS)
flags.DEFINE_bool("keep_frames", False,
                  "also store the rendered frames of every (sequence, FoV) "
                  "under <data_dir>/evdg_frames, for python -m "
                  "data_pipeline.resimulate (any sensor setting of a stored "
                  "FoV); the dataset is the same with or without it",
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
    presets_lib.parse_splits(f.splits)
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
  try:
    s = gen.run(f.preset, f.configs, f.data_dir, splits=f.splits,
                keep_raw=f.keep_raw, keep_frames=f.keep_frames,
                progress=not f.no_progress, workers=f.workers,
                beam_runner=f.beam_runner, beam_options=beam_options)
  except errors.EvdgError as e:  # a busy data dir, a full disk: one line
    print(f"error: {e}", file=sys.stderr)
    return 1
  print(f"built {len(s['built'])} configuration(s) "
        f"{_with_splits(s['built'], s['splits']) or '-'}; already built: "
        f"{_with_splits(s['skipped'], s['splits']) or '-'}; "
        f"{s['seconds']:.1f} s; data_dir="
        f"{os.path.abspath(f.data_dir or layout.default_data_dir())}")
  return 0


def _with_splits(names: Sequence[str], splits: Mapping[str, Sequence[str]]
                 ) -> str:
  """"base,e3" for configurations with all splits, "e12(test)" for one
  with fewer."""
  return ",".join(
      n if tuple(splits[n]) == presets_lib.SPLITS
      else f"{n}({'+'.join(splits[n])})" for n in names)


if __name__ == "__main__":
  sys.exit(main())
