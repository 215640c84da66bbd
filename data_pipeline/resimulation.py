"""Events of any sensor setting, simulated again on the kept frames.

A build with `--keep_frames` (`data_pipeline.generate`) stores, per
(sequence, rendered FoV), the display gray frames that its DVS simulators
consumed and their times (`layout.FramesWriter`). Running one
`generate.EventStream` over them -- the first frame sets the reference, one
`step` per label period, the events binned by the preset's `sensor_scale`,
each window `[t_end - window, t_end)` cut at the label frame's time -- is
exactly what the build did for each of its configurations, so

  resimulate("smoke", "train", 0, "base", data_dir)

equals, bit for bit, the `base` events the dataset stores for that
sequence (its windows concatenated), and any other setting of a stored FoV
(thresholds, refractory period, log epsilon, threshold noise) gives the
events a build with that sensor would have stored
(tests/data_pipeline/test_resimulate.py).

Sequences are named as the dataset names them: the index within the split
(storage order, `reader.EventSplit.sequence_ids`), `tTTrRR`, or a sequence
id `evdg-<preset>-<config>-tTTrRR` of any configuration (the frames do not
depend on the sensor).
"""

from __future__ import annotations

import dataclasses
import importlib
import json
import os
import re
import shlex
import zipfile
import zlib
from typing import Any, Callable, NamedTuple

import numpy as np

from data_pipeline import generate
from data_pipeline import layout
from data_pipeline import presets as presets_lib
from evdg.core import errors
from evdg.core import sensors as sensors_lib
from evdg.events.types import EVENT_DTYPE, empty_events

_TOWN_ROUTE = re.compile(r"t(\d+)r(\d+)")
_SEQUENCE_ID = re.compile(r"evdg-(.+)-([^-]+)-t(\d+)r(\d+)")
# What a damaged or foreign frames file raises while it is read.
DAMAGE_ERRORS = (OSError, ValueError, KeyError, IndexError, EOFError,
                 zipfile.BadZipFile, zlib.error)


class FramesNotStoredError(errors.EvdgError, FileNotFoundError):
  """No frames are stored for the asked (sequence, FoV); the message lists
  the stored FoVs and the command that stores the missing ones."""


class Windows(NamedTuple):
  """A sequence's events, window by window (one window per label frame).

  Attributes:
    events: F arrays of EVENT_DTYPE [N_k], the events of
      [t_start_us[k], t_end_us[k]) on the stored grid, sorted by t.
    t_start_us: int64 [F] window starts (inclusive), microseconds.
    t_end_us: int64 [F] window ends (exclusive) = the label frames' times.
  """
  events: list[np.ndarray]
  t_start_us: np.ndarray
  t_end_us: np.ndarray


def sensor_setting(sensor: Any) -> sensors_lib.SensorConfig:
  """A `SensorConfig`, a paper name, a mapping of its fields, or a
  command-line setting ("th_p=0.4,th_n=0.7,refractory_us=3000,fov=90",
  `sensors.parse_setting`) -> a validated `SensorConfig`.

  Raises:
    ValueError: an unknown name or an invalid setting.
  """
  if isinstance(sensor, str):
    return sensors_lib.parse_setting(sensor)
  return sensors_lib.get(sensor)


def parse_sequence(preset: str | presets_lib.Preset, split: str,
                   sequence: int | str) -> tuple[int, int]:
  """Resolves a sequence of a split into its (town, route).

  Args:
    preset: the preset (name or `Preset`).
    split: "train", "validation" or "test".
    sequence: the 0-based index within the split (an int or a string of
      digits; the split's storage order), "tTTrRR", or a sequence id
      "evdg-<preset>-<config>-tTTrRR" (any configuration).

  Returns:
    (town, route).

  Raises:
    ValueError: an unknown split, an index out of range, a sequence not in
      the split, or an id of another preset; the message lists the split's
      sequences.
  """
  p = presets_lib.get(preset)
  seqs = p.sequences(split)  # raises on an unknown split
  listed = ", ".join(f"{i}: t{t:02d}r{r:02d}" for i, (t, r) in
                     enumerate(seqs))
  where = f"preset {p.name} split {split} has {len(seqs)} sequence(s) "
  text = str(sequence).strip()
  if isinstance(sequence, (int, np.integer)) or text.isdigit():
    i = int(text)
    if not 0 <= i < len(seqs):
      raise ValueError(f"sequence index {i} out of range: {where}({listed})")
    return seqs[i]
  m = _SEQUENCE_ID.fullmatch(text)
  if m:
    if m.group(1) != p.name:
      raise ValueError(f"sequence id {text!r} is of preset {m.group(1)!r}, "
                       f"not {p.name!r}")
    sensors_lib.get(m.group(2))  # a configuration the dataset knows
    town_route = (int(m.group(3)), int(m.group(4)))
  else:
    m = _TOWN_ROUTE.fullmatch(text)
    if not m:
      raise ValueError(f"sequence {text!r} is neither an index, tTTrRR nor "
                       f"a sequence id evdg-{p.name}-<config>-tTTrRR; "
                       f"{where}({listed})")
    town_route = (int(m.group(1)), int(m.group(2)))
  if town_route not in seqs:
    raise ValueError(f"sequence {text!r} is not in the split: {where}"
                     f"({listed})")
  return town_route


def stored_fovs(preset: str, split: str, town: int, route: int,
                data_dir: str | None = None) -> tuple[float, ...]:
  """The FoVs (degrees, ascending) whose frames file of (split, town,
  route) exists under data_dir (complete files only: temporary files of an
  unfinished build do not count)."""
  p = presets_lib.get(preset)
  frames_root = layout.frames_dir(_data_dir(data_dir))
  root = os.path.join(frames_root, p.name)
  if not os.path.isdir(root):
    return ()
  out = []
  for d in os.listdir(root):
    if not d.startswith("fov"):
      continue
    try:
      fov = float(d[3:])
    except ValueError:
      continue
    if os.path.isfile(layout.frames_path(frames_root, p.name, fov, split,
                                         town, route)):
      out.append(fov)
  return tuple(sorted(out))


def _data_dir(data_dir: str | None) -> str:
  return os.path.abspath(data_dir or layout.default_data_dir())


def _fovs_text(fovs) -> str:
  return ", ".join(f"{f:g}" for f in fovs) or "none"


def store_hint(p: presets_lib.Preset, fov: float, data_dir: str) -> str:
  """How to store the frames of `fov`, or why the build cannot."""
  try:
    return f"store them with: {layout.frames_command(p.name, fov, data_dir)}"
  except ValueError as e:
    return f"the build cannot store them: {e}"


def _label_windows(p, times, off, num_chunks, prepare
                   ) -> tuple[Windows, list[Any]]:
  """Simulates a sequence's label windows from its kept frames.

  Chunk c >= 1 of the frames is label period c - 1, fed in one `step` as
  the build did; its last frame is the label frame that ends the window
  [t_end - window, t_end). Before each chunk, `prepare(c, windows so far)`
  returns (the event stream to feed, the chunk's log intensities, a tag
  for the window: the setting or schedule entry in use).

  Returns:
    (Windows, the tag of each window).
  """
  out, starts, ends, tags = [], [], [], []
  for c in range(1, num_chunks):
    stream, frames, tag = prepare(c, out)
    ts = times[off[c]:off[c + 1]]
    stream.step(frames, ts)
    t_end = int(ts[-1])
    t_start = t_end - p.window_us
    out.append(stream.window(t_start, t_end))
    starts.append(t_start)
    ends.append(t_end)
    tags.append(tag)
  return (Windows(out, np.asarray(starts, np.int64),
                  np.asarray(ends, np.int64)), tags)


def open_frames(p, split, town, route, sensor, data_dir):
  """The `FramesReader` of the sequence at the sensor's FoV, checked
  against the preset; errors name the file and the fix."""
  fov = sensor.fov_deg
  path = layout.frames_path(layout.frames_dir(data_dir), p.name, fov, split,
                            town, route)
  rebuild = (f"rm {shlex.quote(path)} && "
             f"{layout.frames_command(p.name, fov, data_dir)}"
             if fov in sensors_lib.distinct_fovs() else None)
  if not os.path.exists(path):
    stored = stored_fovs(p.name, split, town, route, data_dir)
    raise FramesNotStoredError(
        f"no frames of {p.name}/{split}/t{town:02d}r{route:02d} at FoV "
        f"{fov:g} deg under {data_dir} ({path} does not exist); stored "
        f"FoVs of this sequence: {_fovs_text(stored)}; "
        f"{store_hint(p, fov, data_dir)}")

  def damaged(why: str) -> errors.DataFileError:
    fix = (f"rebuild it with: {rebuild}" if rebuild else
           "delete it; the build cannot store this FoV again")
    return errors.DataFileError(f"{path}: {why}; {fix}")

  try:
    reader = layout.FramesReader(path)
  except DAMAGE_ERRORS as e:
    raise damaged(f"damaged or truncated frames file "
                  f"({errors.brief(e)})") from e
  want = generate.frames_meta(p, split, town, route, fov)
  got = {k: reader.meta.get(k) for k in want}
  if got != want:
    reader.close()
    diff = ", ".join(f"{k}={got[k]!r} (now {want[k]!r})" for k in want
                     if got[k] != want[k])
    raise damaged(f"frames of another rendering: {diff}")
  shape = [p.sensor_height, p.sensor_width]
  n = p.frames_per_sequence * p.substeps + 1
  if (reader.meta["frame_shape"] != shape or reader.num_chunks !=
      p.frames_per_sequence + 1 or reader.times_us.shape[0] != n):
    reader.close()
    raise damaged(f"{reader.num_chunks} chunks of {reader.meta['frame_shape']}"
                  f" frames, expected {p.frames_per_sequence + 1} chunks of "
                  f"{shape}")
  return reader, damaged


def resimulate_windows(preset: str | presets_lib.Preset, split: str,
                       sequence: int | str, sensor: Any,
                       data_dir: str | None = None, *,
                       simulator=None) -> Windows:
  """A sequence's events under any sensor setting, window by window.

  Args:
    preset: the preset (name or `Preset`) the frames were built for.
    split: "train", "validation" or "test".
    sequence: index within the split, "tTTrRR" or a sequence id
      (`parse_sequence`).
    sensor: the sensor setting (`sensor_setting`: a `SensorConfig`, a paper
      name, a mapping or "th_p=..,th_n=..,refractory_us=..,fov=.."); its
      FoV must be one whose frames are stored.
    data_dir: dataset root (default `layout.default_data_dir()`).
    simulator: the simulator module (default `evdg.events.simulator`;
      tests pass a fake).

  Returns:
    `Windows`: per label frame k the events of [t_end_k - window, t_end_k)
    (EVENT_DTYPE, t int64 us, x, y on the stored grid, p 0 = OFF, 1 = ON),
    exactly as a build with this sensor would store them.

  Raises:
    ValueError: an invalid sensor setting, preset, split or sequence.
    FramesNotStoredError: no frames of that sequence at the sensor's FoV;
      the message lists the stored FoVs and the command that stores them.
    errors.DataFileError: a damaged, truncated or stale frames file; the
      message names it and the command that rebuilds it.
  """
  return resimulate_closed_loop(preset, split, sequence, sensor, None,
                                data_dir, simulator=simulator)[0]


def resimulate_closed_loop(preset: str | presets_lib.Preset, split: str,
                           sequence: int | str, sensor: Any,
                           choose: Callable[[int, sensors_lib.SensorConfig,
                                             np.ndarray], Any] | None,
                           data_dir: str | None = None, *, simulator=None
                           ) -> tuple[Windows, list[sensors_lib.SensorConfig]]:
  """A sequence's events with the setting chosen window by window from the
  events seen so far: a sensor whose biases a controller reprograms.

  Window 0 is simulated with `sensor`; after window k, `choose(k, the
  setting of window k, its events)` gives the setting of window k + 1,
  which takes over before that window's frames are fed, the simulator's
  state (reference levels, last-event times, previous frame) carried, as
  `resimulate_schedule` switches at a window boundary. With `choose` None
  (or returning the same setting) this is `resimulate_windows`, event for
  event; replaying the chosen settings as a schedule gives the same events
  (tested).

  Args:
    preset, split, sequence, sensor, data_dir, simulator: as
      `resimulate_windows` (`sensor` the setting of window 0).
    choose: (k, SensorConfig, EVENT_DTYPE [N] events of window k) -> the
      next window's setting (as `sensor_setting` reads it); it may change
      the thresholds, their noise and the refractory period, not the FoV
      or log_eps (other frames, another sensor).

  Returns:
    (windows, settings): `Windows` as `resimulate_windows` gives them, and
    the `SensorConfig` each window was simulated with.

  Raises:
    ValueError: as `resimulate_windows`, or a chosen setting of another
      FoV or log_eps.
    FramesNotStoredError, errors.DataFileError: as `resimulate_windows`.
  """
  p = presets_lib.get(preset)
  s = sensor_setting(sensor)
  town, route = parse_sequence(p, split, sequence)
  data_dir = _data_dir(data_dir)
  # Imported on use, as the generator does: JAX loads only to simulate.
  sim_mod = simulator or importlib.import_module("evdg.events.simulator")
  reader, damaged = open_frames(p, split, town, route, s, data_dir)

  def chunk(c):
    try:
      return reader.chunk(c)
    except DAMAGE_ERRORS as e:
      raise damaged(f"damaged chunk {c} ({errors.brief(e)})") from e

  with reader:
    times, off = reader.times_us, reader.chunk_offsets
    stream = generate.EventStream(sim_mod, s, p)
    stream.reset(sim_mod.log_intensity(chunk(0)[0], s.log_eps),
                 int(times[0]))

    def prepare(c, out):
      nonlocal s
      if c > 1 and choose is not None:
        nxt = sensor_setting(choose(c - 2, s, out[-1]))
        if (nxt.fov_deg, nxt.log_eps) != (s.fov_deg, s.log_eps):
          raise ValueError(
              f"a closed-loop setting keeps the FoV and log_eps of the "
              f"frames ({s.fov_deg:g} deg, {s.log_eps:g}); got "
              f"{nxt.fov_deg:g} deg, {nxt.log_eps:g}")
        if dataclasses.replace(nxt, name=s.name) != s:  # names aside
          stream.sim.switch_sensor(nxt)
        s = nxt
      return stream, sim_mod.log_intensity(chunk(c), s.log_eps), s

    return _label_windows(p, times, off, reader.num_chunks, prepare)


def resimulate(preset: str | presets_lib.Preset, split: str,
               sequence: int | str, sensor: Any,
               data_dir: str | None = None, *, simulator=None) -> np.ndarray:
  """A sequence's events under any sensor setting, over its label windows.

  Same arguments and errors as `resimulate_windows`.

  Returns:
    EVENT_DTYPE [N] sorted by t: the events of every label window
    `[t_end - window, t_end)`, concatenated (with the paper's 50 ms windows
    at 20 Hz they tile [0, T) of the sequence; with shorter windows the
    gaps between them are left out, as in the dataset).
  """
  w = resimulate_windows(preset, split, sequence, sensor, data_dir,
                         simulator=simulator)
  return np.concatenate(w.events) if w.events else empty_events()


def write_events(path: str, windows: Windows, meta: dict[str, Any]) -> None:
  """Writes resimulated events to an `.npz` atomically (temp + rename).

  Args:
    path: the output file (written exactly there; no suffix is added).
    windows: `resimulate_windows`' result.
    meta: JSON-able description (preset, split, sequence, sensor).

  The file holds `t` int64, `x`, `y` uint16, `p` uint8 [N] (EVENT_DTYPE's
  fields, in order; p 0 = OFF, 1 = ON), `window_offsets` int64 [F + 1]
  (window k is events [off[k], off[k + 1])), `t_start_us`, `t_end_us`
  int64 [F] and `meta` (a JSON string).
  """
  ev = (np.concatenate(windows.events) if windows.events
        else empty_events())
  off = np.cumsum([0] + [len(e) for e in windows.events]).astype(np.int64)
  arrays = {c: np.ascontiguousarray(ev[c]) for c in EVENT_DTYPE.names}
  arrays.update(window_offsets=off, t_start_us=windows.t_start_us,
                t_end_us=windows.t_end_us,
                meta=np.array(json.dumps(meta, sort_keys=True)))
  folder = os.path.dirname(os.path.abspath(path))
  os.makedirs(folder, exist_ok=True)
  tmp = os.path.join(folder, f".{os.path.basename(path)}.tmp-{os.getpid()}")
  try:
    with open(tmp, "wb") as f:
      np.savez_compressed(f, **arrays)
    os.replace(tmp, path)
  finally:
    if os.path.exists(tmp):
      os.remove(tmp)


def resimulate_schedule(preset: str | presets_lib.Preset, split: str,
                        sequence: int | str, schedule,
                        data_dir: str | None = None, *,
                        simulator=None) -> tuple[Windows, np.ndarray]:
  """A sequence's events with the sensor switched at window boundaries.

  The schedule's first entry is the sensor from the sequence start; at each
  later entry's time the sensor changes before the next window's frames
  are fed:

    * same FoV and log_eps (thresholds, their noise, refractory period):
      the running simulator keeps its state (`DVSSimulator.switch_sensor`:
      per-pixel reference levels and last-event times, the previous frame),
      as a real sensor keeps them when its biases are reprogrammed; events
      the old setting made at exactly the switch time stay in the next
      window;
    * another FoV (or log_eps): other frames (the kept frames of that FoV),
      so a fresh simulator starts at the switch, its reference set by that
      FoV's frame at the switch time (no events in its first instant); the
      old stream's not yet windowed events are dropped.

  Args:
    preset, split, sequence, data_dir, simulator: as `resimulate_windows`.
    schedule: [(t_us, sensor)] sorted by time, the first at 0; each t_us a
      label time of the preset (a multiple of `preset.label_period_us`)
      before the sequence end; sensors as `sensor_setting` reads them.

  Returns:
    (windows, active): `Windows` as `resimulate_windows` gives them, and
    int32 [F] the schedule entry each window was simulated with.

  Raises:
    ValueError: a schedule not as above, or bad preset, split, sequence or
      sensor.
    FramesNotStoredError, errors.DataFileError: as `resimulate_windows`.
  """
  p = presets_lib.get(preset)
  entries = [(int(t), sensor_setting(s)) for t, s in schedule]
  period, n_win = p.label_period_us, p.frames_per_sequence
  times_ok = [t for t, _ in entries]
  if not entries or times_ok[0] != 0:
    raise ValueError("a schedule starts with an entry at time 0")
  if any(b <= a for a, b in zip(times_ok, times_ok[1:])):
    raise ValueError(f"schedule times must increase strictly: {times_ok} us")
  for t in times_ok:
    if t % period or not 0 <= t < n_win * period:
      raise ValueError(f"switch time {t} us is not a window boundary "
                       f"(multiple of {period} us) inside [0, "
                       f"{n_win * period}) us")
  town, route = parse_sequence(p, split, sequence)
  data_dir = _data_dir(data_dir)
  sim_mod = simulator or importlib.import_module("evdg.events.simulator")
  readers: dict[float, tuple] = {}
  # Switch before feeding chunk c = t / period + 1 (window c - 1).
  at_chunk = {t // period + 1: j for j, (t, _) in enumerate(entries)}
  try:
    for _, s in entries:
      if s.fov_deg not in readers:
        readers[s.fov_deg] = open_frames(p, split, town, route, s, data_dir)

    def chunk(fov, c):
      reader, damaged = readers[fov]
      try:
        return reader.chunk(c)
      except DAMAGE_ERRORS as e:
        raise damaged(f"damaged chunk {c} ({errors.brief(e)})") from e

    ref_times = None
    for reader, _ in readers.values():
      if ref_times is None:
        ref_times = reader.times_us
      elif not np.array_equal(ref_times, reader.times_us):
        raise errors.DataFileError(
            f"the kept frames of {p.name}/{split}/t{town:02d}r{route:02d} "
            "have other frame times at different FoVs; rebuild them")
    first_reader = next(iter(readers.values()))[0]
    times, off = first_reader.times_us, first_reader.chunk_offsets
    stream, cur, j = None, None, -1

    def prepare(c, out):
      del out
      nonlocal stream, cur, j
      if c in at_chunk:
        j = at_chunk[c]
        s = entries[j][1]
        if stream is None or (s.fov_deg, s.log_eps) != (cur.fov_deg,
                                                         cur.log_eps):
          stream = generate.EventStream(sim_mod, s, p)
          # The frame at the switch time: chunk c - 1's last (the first
          # frame for c = 1).
          stream.reset(sim_mod.log_intensity(chunk(s.fov_deg, c - 1)[-1],
                                             s.log_eps),
                       int(times[off[c] - 1]))
        else:
          stream.sim.switch_sensor(s)
        cur = s
      return (stream,
              sim_mod.log_intensity(chunk(cur.fov_deg, c), cur.log_eps), j)

    windows, active = _label_windows(p, times, off, first_reader.num_chunks,
                                     prepare)
  finally:
    for reader, _ in readers.values():
      reader.close()
  return windows, np.asarray(active, np.int32)
