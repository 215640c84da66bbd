"""The generated dataset with its events simulated again for any setting.

  data = ResimulatedDataset("smoke", data_dir)
  data.check("test", fovs=(90.0, 160.0))       # frames + boxes present?
  src = data.split("test", [setting_name])     # an input_pipeline.FrameSource
  src.frame(setting_name, "t11r00", 3)          # one schema example

A `ResimulatedDataset` is an `input_pipeline.Dataset` whose configuration
names are sensor settings written as `sensors.parse_setting` reads them
("th_p=0.3,th_n=0.3,refractory_us=1000,fov=90", or a paper name): each
frame's events are `resimulation.resimulate_windows` of the kept frames
(`generate --keep_frames`) under that setting, and its boxes, labels and
window times are those the dataset stores for a built paper configuration
of the same FoV (the boxes come from the world at the label frame and do
not depend on the sensor). For a paper configuration the frames equal the
dataset's records field for field, so an evaluation on this source gives
the numbers the evaluation on the dataset gives.

Sequences are named "tTTrRR" (town, route), in the dataset's storage
order. A split object resimulates a sequence once per setting, on first
use, and keeps its windows while it lives (open one split per setting to
hold one setting's events at a time); the boxes of a (split, FoV) are read
once per `ResimulatedDataset`.
"""

from __future__ import annotations

import concurrent.futures
import multiprocessing
import os
from typing import Any, Sequence

from data_pipeline import layout
from data_pipeline import presets as presets_lib
from data_pipeline import reader
from data_pipeline import resimulation
from data_pipeline import schema
from data_pipeline import workers as workers_lib
from evdg.core import errors
from evdg.core import sensors as sensors_lib


def _fovs_text(fovs) -> str:
  return ", ".join(f"{f:g}" for f in fovs) or "none"


def _check_window_ends(rows, windows: resimulation.Windows, preset: str,
                       split: str, sequence_id: str,
                       fovs: Sequence[float], data_dir: str) -> None:
  """Raises `errors.DataFileError` (with the command that renders the
  frames again) when the resimulated windows of a sequence do not end
  where the dataset's records do: frames of another build.

  Args:
    rows: the sequence's dataset records (dicts with "t_end_us"), in
      frame order.
    windows: its resimulated windows.
    preset, split, sequence_id: name the sequence in the message.
    fovs: the FoVs whose frames the windows were simulated from.
    data_dir: the dataset root.
  """
  if [r["t_end_us"] for r in rows] == windows.t_end_us.tolist():
    return
  commands = []
  for f in sorted(set(fovs)):
    try:
      commands.append(layout.frames_command(preset, f, data_dir))
    except ValueError:  # a FoV no build renders: nothing to suggest
      commands.append(f"(FoV {f:g} deg is rendered by no build)")
  commands = "; ".join(commands)
  raise errors.DataFileError(
      f"the kept frames of {preset}/{split}/{sequence_id} end their windows "
      f"at other times than the dataset's records; delete the frames "
      f"file(s) and render them again with: {commands}")


class ResimulatedDataset:
  """The generated dataset of one preset, events resimulated per setting.

  Attributes:
    preset: the `presets.Preset`.
    data_dir: the dataset root (absolute).
    names_are_sensors: False: the names are settings, not paper names.
  """

  names_are_sensors = False

  def __init__(self, preset: str | presets_lib.Preset,
               data_dir: str | None = None, *, simulator=None):
    """Args:
      preset: the preset (name or `Preset`) the frames were built for.
      data_dir: dataset root (default `layout.default_data_dir()`).
      simulator: the simulator module (default `evdg.events.simulator`).
    """
    self.preset = presets_lib.get(preset)
    self.data_dir = os.path.abspath(data_dir or layout.default_data_dir())
    self.simulator = simulator
    self._labels: dict[tuple[str, float], dict[str, list[dict]]] = {}

  @classmethod
  def from_config(cls, config, data_dir: str | None = None
                  ) -> "ResimulatedDataset":
    """The resimulated dataset of a run's `config.data` (at `data_dir`
    instead of the run's data dir when given).

    Raises:
      errors.ConfigError: the run did not train on the generated dataset
        (`data.source` other than synthetic): recordings have no frames.
    """
    if config.data.source != "synthetic":
      raise errors.ConfigError(
          f"data.source={config.data.source!r}: resimulated events need the "
          "generated dataset's kept frames (data.source=synthetic)")
    return cls(config.data.preset,
               data_dir or config.data.get("data_dir", "") or None)

  def frame_size(self) -> tuple[int, int]:
    """(height, width) of the stored grid, pixels."""
    return self.preset.height, self.preset.width

  def window_us(self) -> int:
    """The preset's event window (microseconds)."""
    return self.preset.window_us

  def stored_fovs(self, split: str) -> tuple[float, ...]:
    """The FoVs (degrees, ascending) with frames of at least one sequence
    of `split` (`check` says which sequences lack them)."""
    found = set()
    for town, route in self.preset.sequences(split):
      found.update(resimulation.stored_fovs(self.preset.name, split, town,
                                            route, self.data_dir))
    return tuple(sorted(found))

  def check(self, split: str, fovs: Sequence[float]) -> None:
    """Checks that every sequence of `split` has frames at every FoV of
    `fovs` and that each FoV has a built configuration to take the boxes
    from; reads no frames.

    Raises:
      resimulation.FramesNotStoredError: frames missing; the message names
        the sequence and FoV and the command that stores them (or, when no
        frames are stored at all, the build command with --keep_frames).
      reader.DatasetNotBuiltError: no built paper configuration of that
        FoV; the message has the command that builds one.
    """
    p = self.preset
    if not self.stored_fovs(split):
      raise resimulation.FramesNotStoredError(
          f"no kept frames of {p.name}/{split} under {self.data_dir} "
          f"({layout.frames_dir(self.data_dir)}); resimulated events need "
          "them: store them with "
          f"{layout.build_command(p.name, 'all', self.data_dir, keep_frames=True)}")
    for fov in fovs:
      for town, route in p.sequences(split):
        path = layout.frames_path(layout.frames_dir(self.data_dir), p.name,
                                  fov, split, town, route)
        if not os.path.isfile(path):
          have = resimulation.stored_fovs(p.name, split, town, route,
                                          self.data_dir)
          raise resimulation.FramesNotStoredError(
              f"no frames of {p.name}/{split}/t{town:02d}r{route:02d} at "
              f"FoV {float(fov):g} deg under {self.data_dir}; stored FoVs "
              f"of this sequence: {_fovs_text(have)}; "
              f"{resimulation.store_hint(p, fov, self.data_dir)}")
      self._reference(fov, split)

  def _reference(self, fov: float, split: str) -> str:
    """The first paper configuration of FoV `fov` built with `split` (its
    records give the boxes)."""
    names = [n for n, s in sensors_lib.PAPER_CONFIGS.items()
             if s.fov_deg == float(fov)]
    for n in names:
      if layout.is_built(self.preset.name, n, self.data_dir, (split,)):
        return n
    if not names:
      raise reader.DatasetNotBuiltError(
          f"no paper configuration has FoV {float(fov):g} deg, so no built "
          "configuration holds its boxes")
    cmd = layout.build_command(self.preset.name, names[:1], self.data_dir,
                               splits=[split])
    raise reader.DatasetNotBuiltError(
        f"the boxes of FoV {float(fov):g} deg come from a built "
        f"configuration of that FoV ({', '.join(names)}); none is built "
        f"with the {split} split under {self.data_dir}; build one with: "
        f"{cmd}")

  def closed_loop(self, split: str, initial, next_setting
                  ) -> "ClosedLoopSplit":
    """The frames of `split` with each window's setting chosen by
    `next_setting` from the window before (`ClosedLoopSplit`)."""
    return ClosedLoopSplit(self, split, initial, next_setting)

  def labels(self, split: str, fov: float) -> dict[str, list[dict]]:
    """{sequence "tTTrRR": per label frame the record's fields other than
    the events} of a built configuration of FoV `fov`, storage order; read
    once per (split, FoV)."""
    key = (split, float(fov))
    if key not in self._labels:
      ds = reader.open_split(self.preset.name, self._reference(fov, split),
                             split, self.data_dir)
      out = {}
      for sid in ds.sequence_ids:
        rows = ds.__getitems__(ds.sequence_indices(sid).tolist())
        for r in rows:
          del r["events"]
        out[f"t{rows[0]['town']:02d}r{rows[0]['route']:02d}"] = rows
      self._labels[key] = out
    return self._labels[key]

  def split(self, split: str, names: Sequence[str]) -> "ResimulatedSplit":
    """The frames of `split` under each setting of `names`
    (`sensors.parse_setting` specs).

    Raises:
      ValueError: a name that is not a valid setting.
    """
    return ResimulatedSplit(self, split, names)


class ResimulatedSplit:
  """One split under some sensor settings (an `input_pipeline.FrameSource`);
  resimulated windows are kept per (setting, sequence) while it lives."""

  def __init__(self, data: ResimulatedDataset, split: str,
               names: Sequence[str]):
    """Args:
      data: the dataset.
      split: "train", "validation" or "test".
      names: settings (`sensors.parse_setting` specs), used as the
        configuration names.
    """
    self._data, self._split = data, split
    self._sensors = {n: sensors_lib.parse_setting(n) for n in names}
    self._windows: dict[tuple[str, str], resimulation.Windows] = {}

  def _sensor(self, config: str) -> sensors_lib.SensorConfig:
    if config not in self._sensors:
      raise ValueError(f"setting {config!r} not opened; have "
                       f"{', '.join(self._sensors)}")
    return self._sensors[config]

  def _labels(self, config: str) -> dict[str, list[dict]]:
    return self._data.labels(self._split, self._sensor(config).fov_deg)

  def sequences(self, config: str) -> list[str]:
    """Sequence names "tTTrRR", the dataset's storage order."""
    return list(self._labels(config))

  def num_frames(self, config: str, sequence_id: str) -> int:
    """Label frames of a sequence."""
    return len(self._labels(config)[sequence_id])

  def windows(self, config: str, sequence_id: str) -> resimulation.Windows:
    """The sequence's resimulated windows under `config` (simulated on
    first use), checked against the dataset's window times.

    Raises:
      errors.DataFileError: frames whose windows are not the dataset's
        (frames of another build).
    """
    key = (config, sequence_id)
    if key not in self._windows:
      d = self._data
      self._keep(config, sequence_id, resimulation.resimulate_windows(
          d.preset, self._split, sequence_id, self._sensor(config),
          d.data_dir, simulator=d.simulator))
    return self._windows[key]

  def _keep(self, config: str, sequence_id: str,
            w: resimulation.Windows) -> None:
    """Keeps simulated windows after checking them against the dataset's
    window times (`_check_window_ends`)."""
    d = self._data
    _check_window_ends(self._labels(config)[sequence_id], w, d.preset.name,
                       self._split, sequence_id,
                       [self._sensor(config).fov_deg], d.data_dir)
    self._windows[(config, sequence_id)] = w

  def prefetch(self, pairs: Sequence[tuple[str, str]], workers: int) -> None:
    """Simulates the (setting, sequence) pairs not kept yet, in `workers`
    spawned processes, and keeps them as `windows` would (checked against
    the dataset's window times). The events are the same as `windows`
    makes in this process (tested); with workers <= 1 or a custom
    simulator it simulates them here, one after the other.

    Args:
      pairs: (setting name opened in this split, sequence "tTTrRR").
      workers: processes (2 on a 2-core machine: the simulator is one
        core's work, and two processes simulate ~1.8x as fast as one).
    """
    todo = [p for p in dict.fromkeys(pairs) if p not in self._windows]
    if workers <= 1 or len(todo) < 2 or self._data.simulator is not None:
      for config, sid in todo:
        self.windows(config, sid)
      return
    d = self._data
    # spawn, not fork: the parent may hold JAX's threads.
    with concurrent.futures.ProcessPoolExecutor(
        min(workers, len(todo)),
        mp_context=multiprocessing.get_context("spawn"),
        # A killed parent takes its workers with it (data_pipeline.workers).
        initializer=workers_lib.exit_with_parent,
        initargs=(os.getpid(),)) as pool:
      futures = [pool.submit(resimulation.resimulate_windows, d.preset.name,
                             self._split, sid, self._sensor(config),
                             d.data_dir) for config, sid in todo]
      for (config, sid), f in zip(todo, futures):
        self._keep(config, sid, f.result())

  def frame(self, config: str, sequence_id: str, index: int) -> dict[str, Any]:
    """Label frame `index` of a sequence: a schema example (the dataset's
    record of that frame with the resimulated events, `config` = the
    setting, `sequence_id` = "tTTrRR")."""
    rows = self._labels(config)[sequence_id]
    if not 0 <= index < len(rows):
      raise IndexError(f"frame {index} out of range: {sequence_id} has "
                       f"{len(rows)}")
    r = rows[index]
    fields = {k: v for k, v in r.items()
              if k in schema.SCALAR_FIELDS}
    fields.update(config=config, sequence_id=sequence_id)
    return schema.make_example(
        events=self.windows(config, sequence_id).events[index],
        boxes=r["boxes"], labels=r["labels"], track_ids=r["track_ids"],
        fine_labels=r["fine_labels"], **fields)


class ScheduledDataset:
  """The resimulated dataset under sensor schedules (an
  `input_pipeline.Dataset` whose configuration names are schedules).

  A name is a schedule written as `parse_schedule` reads it ("base@0;e3@0.25":
  entries `SETTING@SECONDS` separated by ";"); each window's events are
  `resimulation.resimulate_schedule` of the kept frames, its boxes those of
  the FoV active in that window (`ResimulatedDataset.labels`). Frames carry
  `schedule_entry`, the index of the entry they were simulated with.
  """

  names_are_sensors = False

  def __init__(self, data: ResimulatedDataset, parse_schedule):
    """Args:
      data: the resimulated dataset (frames, boxes, simulator).
      parse_schedule: text -> [(t_us, SensorConfig)] (validated against
        the preset; `evdg.applications.switch.parse_schedule` bound to it).
    """
    self.data, self.preset = data, data.preset
    self.data_dir = data.data_dir
    self._parse = parse_schedule

  def frame_size(self) -> tuple[int, int]:
    """(height, width) of the stored grid, pixels."""
    return self.data.frame_size()

  def window_us(self) -> int:
    """The preset's event window (microseconds)."""
    return self.data.window_us()

  def split(self, split: str, names: Sequence[str]) -> "ScheduledSplit":
    """The frames of `split` under each schedule of `names`."""
    return ScheduledSplit(self, split, names)


class ScheduledSplit:
  """One split under some schedules (an `input_pipeline.FrameSource`);
  each (schedule, sequence) is simulated once, on first use."""

  def __init__(self, data: ScheduledDataset, split: str,
               names: Sequence[str]):
    self._data, self._split = data, split
    self._schedules = {n: data._parse(n) for n in names}  # pylint: disable=protected-access
    self._windows: dict[tuple[str, str], tuple] = {}

  def _schedule(self, config: str):
    if config not in self._schedules:
      raise ValueError(f"schedule {config!r} not opened; have "
                       f"{', '.join(self._schedules)}")
    return self._schedules[config]

  def _labels(self, config: str, entry: int = 0) -> dict[str, list[dict]]:
    fov = self._schedule(config)[entry][1].fov_deg
    return self._data.data.labels(self._split, fov)

  def sequences(self, config: str) -> list[str]:
    """Sequence names "tTTrRR", the dataset's storage order."""
    return list(self._labels(config))

  def num_frames(self, config: str, sequence_id: str) -> int:
    """Label frames of a sequence."""
    return len(self._labels(config)[sequence_id])

  def windows(self, config: str, sequence_id: str):
    """(`resimulation.Windows`, int32 [F] active entry) of a sequence."""
    key = (config, sequence_id)
    if key not in self._windows:
      d = self._data.data
      w, active = resimulation.resimulate_schedule(
          d.preset, self._split, sequence_id, self._schedule(config),
          d.data_dir, simulator=d.simulator)
      _check_window_ends(self._labels(config)[sequence_id], w,
                         d.preset.name, self._split, sequence_id,
                         [s.fov_deg for _, s in self._schedule(config)],
                         d.data_dir)
      self._windows[key] = (w, active)
    return self._windows[key]

  def frame(self, config: str, sequence_id: str, index: int) -> dict[str, Any]:
    """Label frame `index`: a schema example with the scheduled events,
    the boxes of the active entry's FoV, `config` = the schedule,
    `sequence_id` = "tTTrRR", plus `schedule_entry` (int)."""
    w, active = self.windows(config, sequence_id)
    if not 0 <= index < len(w.events):
      raise IndexError(f"frame {index} out of range: {sequence_id} has "
                       f"{len(w.events)}")
    j = int(active[index])
    r = self._labels(config, j)[sequence_id][index]
    fields = {k: v for k, v in r.items() if k in schema.SCALAR_FIELDS}
    fields.update(config=config, sequence_id=sequence_id)
    ex = schema.make_example(
        events=w.events[index], boxes=r["boxes"], labels=r["labels"],
        track_ids=r["track_ids"], fine_labels=r["fine_labels"], **fields)
    ex["schedule_entry"] = j
    return ex


class ClosedLoopSplit:
  """One split of the resimulated dataset with a controller choosing each
  window's setting from the events of the window before (an
  `input_pipeline.FrameSource` with one configuration name, `NAME`); each
  sequence is simulated once, on first use
  (`resimulation.resimulate_closed_loop`)."""

  NAME = "adaptive"

  def __init__(self, data: ResimulatedDataset, split: str, initial,
               next_setting):
    """Args:
      data: the resimulated dataset (frames, boxes, simulator).
      split: the split.
      initial: the setting of every sequence's first window (a
        `SensorConfig`; its FoV's frames and boxes are used throughout).
      next_setting: (SensorConfig, number of events, window seconds) ->
        the next window's SensorConfig (same FoV and log_eps), e.g.
        `evdg.applications.adaptive.RateController.next_setting`.
    """
    self._data, self._split = data, split
    self.initial, self._next = initial, next_setting
    self._runs: dict[str, tuple] = {}

  def _labels(self) -> dict[str, list[dict]]:
    return self._data.labels(self._split, self.initial.fov_deg)

  def sequences(self, config: str) -> list[str]:
    """Sequence names "tTTrRR", the dataset's storage order."""
    del config
    return list(self._labels())

  def num_frames(self, config: str, sequence_id: str) -> int:
    """Label frames of a sequence."""
    del config
    return len(self._labels()[sequence_id])

  def run(self, sequence_id: str):
    """(`resimulation.Windows`, [SensorConfig] per window) of a sequence
    under the controller."""
    if sequence_id not in self._runs:
      d = self._data
      window_s = d.window_us() / 1e6

      def choose(k, sensor, events):
        del k
        return self._next(sensor, len(events), window_s)

      w, used = resimulation.resimulate_closed_loop(
          d.preset, self._split, sequence_id, self.initial, choose,
          d.data_dir, simulator=d.simulator)
      _check_window_ends(self._labels()[sequence_id], w, d.preset.name,
                         self._split, sequence_id, [self.initial.fov_deg],
                         d.data_dir)
      self._runs[sequence_id] = (w, used)
    return self._runs[sequence_id]

  def frame(self, config: str, sequence_id: str, index: int) -> dict[str, Any]:
    """Label frame `index`: a schema example with the closed-loop events
    and the dataset's boxes, plus the window's `th_p` and `th_n`."""
    del config
    w, used = self.run(sequence_id)
    if not 0 <= index < len(w.events):
      raise IndexError(f"frame {index} out of range: {sequence_id} has "
                       f"{len(w.events)}")
    r = self._labels()[sequence_id][index]
    fields = {k: v for k, v in r.items() if k in schema.SCALAR_FIELDS}
    fields.update(config=self.NAME, sequence_id=sequence_id)
    ex = schema.make_example(
        events=w.events[index], boxes=r["boxes"], labels=r["labels"],
        track_ids=r["track_ids"], fine_labels=r["fine_labels"], **fields)
    ex["th_p"] = float(used[index].pos_threshold)
    ex["th_n"] = float(used[index].neg_threshold)
    return ex
