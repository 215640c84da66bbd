"""Training over a continuous distribution of sensor settings.

  data = RandomizedDataset(sources.SyntheticDataset("small", data_dir), dist)
  src = data.split("train", ["randomized"])    # an input_pipeline.FrameSource
  src.sequences("randomized")                  # ["t00r02#0", ..., "t00r02#6", ...]
  src.frame("randomized", "t00r02#3", 0)       # a schema example

The mixture name `sensors.RANDOMIZED` ("randomized") stands for "a setting
drawn from `evdg.core.sensor_distribution.SettingDistribution`". Each training
sequence "tTTrRR" appears as `draws_per_sequence` sequences "tTTrRR#k",
each with its own setting (`sensor_distribution.draw`: fixed by the run's
seed, the town, the route and k), whose events are simulated from the
dataset's kept frames (`generate --keep_frames`) by
`resimulated_source.ResimulatedSplit`, once per draw -- all of them when
the training split opens, in `prefetch_workers` processes, or each on
first use -- and kept while the split lives. Boxes, labels and window times are the dataset's for
the draw's FoV, so a stream row streams one draw exactly as the offline
simulator would.

Other names of the mixture (paper configurations) are read from the
dataset as usual, so "randomized" can be mixed with fixed settings. The
validation split has no random draws: val/AP is the mean over
`validate_on` (S_train by default), the configurations the joint run
validates on, so `best` checkpoints are chosen the same way.

Cost (the `small` preset, 2-core CPU, measured): ~0.85 s per (sequence,
draw) to simulate, ~3 MB of events each in memory; 1.6.0's 52 x 7 draws
cost ~5 min of a run (about as much as its 1 500 training steps) and
~1.1 GB; 1.7.0's 108 training scenes about twice that.
"""

from __future__ import annotations

import collections
import json
import os
from typing import Any, Mapping, Sequence, Union

import numpy as np

from data_pipeline import layout
from data_pipeline import presets as presets_lib
from data_pipeline import reader
from data_pipeline import resimulated_source
from data_pipeline import resimulation
from evdg.core import errors
from evdg.core import sensor_distribution as dist_lib
from evdg.core import sensors

RANDOMIZED = sensors.RANDOMIZED

# As `sources.Needs` (this module sits below `sources`, which picks it).
Needs = Union[Sequence[str], Mapping[str, Sequence[str]]]


def reference_configs(fovs: Sequence[float]) -> dict[float, str]:
  """{FoV: the paper configuration whose records give that FoV's boxes and
  whose build stores its frames}: the first of that FoV in Table 1
  (45 -> e7, 90 -> base, 160 -> e9)."""
  out = {}
  for fov in fovs:
    names = [n for n, s in sensors.PAPER_CONFIGS.items()
             if s.fov_deg == float(fov)]
    if not names:
      raise ValueError(f"FoV {float(fov):g} deg is rendered by no paper "
                       "configuration")
    out[float(fov)] = names[0]
  # Table 1's order, as everywhere else the configurations are listed.
  return dict(sorted(out.items(),
                     key=lambda kv: sensors.ALL_CONFIGS.index(kv[1])))


class RandomizedDataset:
  """The generated dataset with the mixture name "randomized" drawing a
  sensor setting per (training sequence, draw) (an `input_pipeline.Dataset`).

  Attributes:
    preset: the `presets.Preset`.
    data_dir: the dataset root (absolute).
    dist: the `SettingDistribution` drawn from.
    draws_per_sequence: settings drawn per training sequence.
    seed: the seed of the draws (the run's `config.seed`).
    validate_on: the configurations "randomized" is validated on.
  """

  names_are_sensors = True

  def __init__(self, synthetic,
               dist: dist_lib.SettingDistribution | None = None, *,
               draws_per_sequence: int = 7, seed: int = 0,
               validate_on: Sequence[str] = sensors.TRAIN_SET,
               prefetch_workers: int = 1, in_step: bool = False,
               frames_cache_mb: float = 0.0, simulator=None):
    """Args:
      synthetic: the generated dataset (`sources.SyntheticDataset`) whose
        paper configurations are read as stored.
      dist: the distribution (default `SettingDistribution()`).
      draws_per_sequence: >= 1 settings per training sequence.
      seed: seed of the draws.
      validate_on: paper configuration names for val/AP.
      prefetch_workers: > 1: a training split simulates all its draws
        when it opens, in this many processes (`ResimulatedSplit.prefetch`);
        1: each draw on first use.
      in_step: the training split simulates nothing: its frames carry the
        kept frames of their window instead of events, and the training
        step simulates them (`InStepFrames`).
      frames_cache_mb: with in_step, memory for decoded kept frames (MiB).
      simulator: the simulator module (default `evdg.events.simulator`).
    """
    if (isinstance(draws_per_sequence, bool)
        or not isinstance(draws_per_sequence, int) or draws_per_sequence < 1):
      raise ValueError(f"draws_per_sequence must be an int >= 1, got "
                       f"{draws_per_sequence!r}")
    self.synthetic = synthetic
    self.preset = synthetic.preset
    self.data_dir = os.path.abspath(synthetic.data_dir)
    self.dist = dist or dist_lib.SettingDistribution()
    self.draws_per_sequence, self.seed = draws_per_sequence, int(seed)
    self.validate_on = tuple(sensors.parse_names(list(validate_on)))
    self.prefetch_workers = int(prefetch_workers)
    self.in_step = bool(in_step)
    self.frames_cache_mb = float(frames_cache_mb)
    self.resimulated = resimulated_source.ResimulatedDataset(
        self.preset, self.data_dir, simulator=simulator)

  @classmethod
  def from_config(cls, config, synthetic) -> "RandomizedDataset":
    """The dataset of a run whose mixture names "randomized": over
    `synthetic` (its preset and data_dir), with the run's `randomize`
    block (defaults when absent) and seed."""
    r = dist_lib.complete_block(config.get("randomize"))
    return cls(synthetic, dist_lib.SettingDistribution.from_config(r),
               draws_per_sequence=int(r["draws_per_sequence"]),
               seed=int(config.seed),
               validate_on=sensors.parse_names(r["validate_on"]),
               prefetch_workers=int(r["prefetch_workers"]),
               in_step=bool(r["in_step"]),
               frames_cache_mb=float(r["frames_cache_mb"]))

  @staticmethod
  def problems(config) -> list[str]:
    """What is wrong with a run's `randomize` block, one sentence each."""
    r = dist_lib.complete_block(config.get("randomize"))
    out = []
    try:
      dist_lib.SettingDistribution.from_config(r)
    except (ValueError, TypeError) as e:
      out.append(f"randomize: {e}")
    for field in ("draws_per_sequence", "prefetch_workers"):
      v = r[field]
      if isinstance(v, bool) or not isinstance(v, int) or v < 1:
        out.append(f"randomize.{field}={v!r} must be an int >= 1")
    try:
      sensors.parse_names(r["validate_on"])
    except ValueError as e:
      out.append(f"randomize.validate_on: {e}")
    mb = r["frames_cache_mb"]
    if (isinstance(mb, bool) or not isinstance(mb, (int, float))
        or not mb >= 0):
      out.append(f"randomize.frames_cache_mb={mb!r} must be a number >= 0")
    if not isinstance(r["in_step"], bool):
      out.append(f"randomize.in_step={r['in_step']!r} must be a bool")
    elif r["in_step"]:
      names = [n.strip() for n in str(config.mixture.names).split(",")
               if n.strip()]
      if names != [RANDOMIZED]:
        out.append(f"randomize.in_step simulates the {RANDOMIZED!r} draws "
                   f"in the step; the mixture must be {RANDOMIZED!r} alone, "
                   f"got {','.join(names)} (paper configurations come as "
                   "events: train them without in_step)")
      if config.data.get("source", "synthetic") != "synthetic":
        out.append("randomize.in_step needs the generated dataset's kept "
                   "frames (data.source=synthetic)")
    return out

  def frame_size(self) -> tuple[int, int]:
    """(height, width) of the stored grid, pixels."""
    return self.preset.height, self.preset.width

  def window_us(self) -> int:
    """The preset's event window (microseconds)."""
    return self.preset.window_us

  def validation_names(self, names: Sequence[str]) -> list[str]:
    """`names` with "randomized" replaced by `validate_on` (each name once,
    in order): what val/AP averages over."""
    out: list[str] = []
    for n in names:
      for m in (self.validate_on if n == RANDOMIZED else (n,)):
        if m not in out:
          out.append(m)
    return out

  def draws(self, split: str = "train"
            ) -> list[tuple[str, str, sensors.SensorConfig]]:
    """Every draw of `split`: (sequence "tTTrRR#k", its dataset sequence
    "tTTrRR", the setting), in storage order then k."""
    out = []
    for town, route in self.preset.sequences(split):
      sid = f"t{town:02d}r{route:02d}"
      for k in range(self.draws_per_sequence):
        out.append((f"{sid}#{k}", sid, dist_lib.draw(
            self.dist, self.seed, town, route, k)))
    return out

  def write_draws(self, path, split: str = "train") -> None:
    """Writes the draws of `split` as JSON: a list of {sequence
    ("tTTrRR#k"), setting (its spec), th_p, th_n, refractory_us, fov_deg},
    so a run's workdir says what it trained on."""
    rows = [{"sequence": sid, "setting": s.name, "th_p": s.pos_threshold,
             "th_n": s.neg_threshold, "refractory_us": s.refractory_us,
             "fov_deg": s.fov_deg} for sid, _, s in self.draws(split)]
    with open(path, "w") as f:
      json.dump({"seed": self.seed, "draws_per_sequence":
                 self.draws_per_sequence, "draws": rows}, f, indent=1)

  def split(self, split: str, names: Sequence[str]):
    """The frames of `split` of `names` (paper names and/or "randomized";
    a `RandomizedSplit` when "randomized" is among them, the dataset's
    reader otherwise)."""
    if RANDOMIZED not in names:
      return self.synthetic.split(split, names)
    return RandomizedSplit(self, split, names)

  # What has to be built, in the terms of `sources.ensure`.

  def _expand(self, names: Needs
              ) -> tuple[dict[str, tuple[str, ...]], tuple[str, ...]]:
    """(plain {paper config: splits}, splits whose frames are needed) of a
    needs mapping that may name "randomized"."""
    if not isinstance(names, Mapping):
      names = {n: presets_lib.SPLITS for n in names}
    plain, frames = {}, set()
    for name, splits in names.items():
      splits = presets_lib.parse_splits(splits)
      if name != RANDOMIZED:
        plain = layout.merge_needs(plain, {name: splits})
        continue
      for s in splits:
        if s == "validation":
          plain = layout.merge_needs(
              plain, {n: ("validation",) for n in self.validate_on})
        elif s == "train":
          frames.add(s)
          plain = layout.merge_needs(plain, {
              n: (s,) for n in reference_configs(self.dist.fovs_drawn())
              .values()})
        else:
          raise ValueError(
              f"the {RANDOMIZED!r} mixture draws settings for training only; "
              f"its {s} split is not defined (evaluate on paper "
              "configurations, or on a setting with evdg.sensitivity)")
    return plain, tuple(s for s in presets_lib.SPLITS if s in frames)

  def _frames_missing(self, splits: Sequence[str]) -> bool:
    for s in splits:
      try:
        self.resimulated.check(s, self.dist.fovs_drawn())
      except (resimulation.FramesNotStoredError, reader.DatasetNotBuiltError):
        return True
    return False

  def missing(self, names: Needs) -> dict[str, tuple[str, ...]]:
    """As `SyntheticDataset.missing`; "randomized" is missing (with the
    splits asked for) while the frames of a FoV it draws are not kept."""
    plain, frames = self._expand(names)
    out = self.synthetic.missing(plain)
    if frames and self._frames_missing(frames):
      out[RANDOMIZED] = frames
    return out

  def build(self, names: Needs, *, progress: bool = True,
            workers: int = 1) -> None:
    """Builds what `missing` returned: one build that also keeps the
    frames when "randomized" is among them (each sequence and FoV is
    rendered once)."""
    from data_pipeline import generate  # pylint: disable=g-import-not-at-top
    plain, frames = self._expand(names)
    generate.run(self.preset.name, plain, self.data_dir, progress=progress,
                 workers=workers, keep_frames=bool(frames))

  def build_command(self, names: Needs) -> str:
    """The shell command(s) that build `names` (as in `missing`), with
    --keep_frames when "randomized" is among them (as `build`)."""
    plain, frames = self._expand(names)
    return layout.build_commands(self.preset.name, plain, self.data_dir,
                                 keep_frames=bool(frames))


class RandomizedSplit:
  """One split of a `RandomizedDataset` (an `input_pipeline.FrameSource`):
  "randomized" draws resimulated, paper names read from the dataset."""

  def __init__(self, data: RandomizedDataset, split: str,
               names: Sequence[str]):
    if split != "train":
      raise ValueError(
          f"the {RANDOMIZED!r} mixture draws settings for training only; "
          f"it has no {split} split (validation uses "
          f"{', '.join(data.validate_on)})")
    others = [n for n in names if n != RANDOMIZED]
    self._plain = data.synthetic.split(split, others) if others else None
    self._draws = {sid: (base, sensor)
                   for sid, base, sensor in data.draws(split)}
    specs = list(dict.fromkeys(s.name for _, s in self._draws.values()))
    self._resim = data.resimulated.split(split, specs)
    self._frames = None
    if data.in_step:
      self._frames = InStepFrames(data.preset, split, data.data_dir,
                                  cache_mb=data.frames_cache_mb)
      self.sim_geometry = self._frames.geometry(
          [s for _, s in self._draws.values()])
    elif data.prefetch_workers > 1:
      self._resim.prefetch([(s.name, base) for base, s
                            in self._draws.values()], data.prefetch_workers)

  def setting(self, sequence_id: str) -> sensors.SensorConfig:
    """The drawn setting of "tTTrRR#k"."""
    if sequence_id not in self._draws:
      raise KeyError(f"no draw {sequence_id!r}; draws are named "
                     "tTTrRR#k")
    return self._draws[sequence_id][1]

  def sequences(self, config: str) -> list[str]:
    """Sequence names: "tTTrRR#k" of "randomized", "tTTrRR" otherwise."""
    if config == RANDOMIZED:
      return list(self._draws)
    return list(self._plain.sequences(config))

  def num_frames(self, config: str, sequence_id: str) -> int:
    """Label frames of a sequence."""
    if config == RANDOMIZED:
      base, sensor = self._draws[sequence_id]
      return self._resim.num_frames(sensor.name, base)
    return self._plain.num_frames(config, sequence_id)

  def frame(self, config: str, sequence_id: str, index: int) -> dict[str, Any]:
    """Label frame `index`: a schema example; for a draw its events are
    the resimulated ones, `config` = "randomized", `sequence_id` =
    "tTTrRR#k", plus `setting` (the draw's `parse_setting` spec)."""
    if config != RANDOMIZED:
      return self._plain.frame(config, sequence_id, index)
    base, sensor = self._draws[sequence_id]
    if self._frames is not None:
      ex = self._frames.example(
          self._resim._labels(sensor.name)[base], base, sensor, index)  # pylint: disable=protected-access
    else:
      ex = self._resim.frame(sensor.name, base, index)
    ex.update(config=RANDOMIZED, sequence_id=sequence_id, setting=sensor.name)
    return ex


def _nbytes(value) -> int:
  """Bytes of an array or of (nested tuples of) arrays."""
  if isinstance(value, tuple):
    return sum(_nbytes(v) for v in value)
  return int(value.nbytes)


class InStepFrames:
  """The kept frames of a split, window by window, for a training step
  that simulates its own events (`randomize.in_step`).

  An example of label frame k carries, instead of events, `frames` (uint8
  [P, Hs, Ws] the frames of its window, the label frame last),
  `frame_changes` (their `sim_histogram.frame_changes` against the frame
  before each),
  `frame_times_us` (int64 [P], µs from the sequence's first frame),
  `prior_frame` / `prior_time_us` (the frame before the window and its
  time: where a row that starts at k begins its sensor) and `sim_setting`
  (`sim_histogram.Setting` of the draw); the boxes and window times are
  the dataset's. Open readers and decoded chunks are kept in LRU caches:
  a stream row reads chunk k + 1 right after chunk k, the prior frame of
  window k is the last frame of chunk k, and with `cache_mb` large enough
  for the split (~8.3 GB for `small`'s training frames and their changes)
  every chunk is inflated and listed once per run, not at every visit
  (zlib inflation of ~30 chunks and listing their changes were most of a
  batch's host time).
  """

  READERS = 64  # open frames files (3 FoVs x 108 training scenes in small)
  # Cache entries kept whatever cache_mb: a chunk's frames (~1.2 MB in
  # small) or its changes; a batch of 4 rows x 3 windows reads ~28.
  MIN_CHUNKS = 48

  def __init__(self, preset, split: str, data_dir: str,
               cache_mb: float = 0.0):
    self.preset, self.split, self.data_dir = preset, split, data_dir
    self._readers: "collections.OrderedDict" = collections.OrderedDict()
    self._chunks: "collections.OrderedDict" = collections.OrderedDict()
    self._budget = int(max(float(cache_mb), 0.0) * 2**20)
    self._bytes = 0

  def geometry(self, settings):
    """The `sim_histogram.SimGeometry` of the preset.

    Raises:
      ValueError: settings of another log_eps than the first's, or with
        threshold noise (not simulated in the step).
    """
    from evdg.events import sim_histogram  # pylint: disable=g-import-not-at-top
    eps = {s.log_eps for s in settings}
    if len(eps) > 1:
      raise ValueError(f"in-step simulation needs one log_eps for all "
                       f"draws, got {sorted(eps)}")
    noisy = [s.name for s in settings if s.has_noise]
    if noisy:
      raise ValueError(f"in-step simulation takes noise-free settings; "
                       f"{noisy[0]!r} has threshold noise")
    p = self.preset
    return sim_histogram.SimGeometry(p.sensor_height, p.sensor_width,
                                     p.sensor_scale, p.window_us,
                                     float(eps.pop()) if eps else 1e-3)

  def _reader(self, base: str, sensor):
    key = (base, sensor.fov_deg)
    if key in self._readers:
      self._readers.move_to_end(key)
      return self._readers[key]
    town, route = resimulation.parse_sequence(self.preset, self.split, base)
    got = resimulation.open_frames(self.preset, self.split, town, route,
                                    sensor, self.data_dir)
    self._readers[key] = got
    if len(self._readers) > self.READERS:
      _, (old, _) = self._readers.popitem(last=False)
      old.close()
    return got

  def _chunk(self, base: str, sensor, c: int) -> np.ndarray:
    key = (base, sensor.fov_deg, c)
    if key in self._chunks:
      self._chunks.move_to_end(key)
      return self._chunks[key]
    reader, damaged = self._reader(base, sensor)
    try:
      a = reader.chunk(c)
    except resimulation.DAMAGE_ERRORS as e:
      raise damaged(f"damaged chunk {c} ({errors.brief(e)})") from e
    self._keep(key, a)
    return a

  def _changes(self, base: str, sensor, c: int):
    """Chunk c's frames as `sim_histogram.frame_changes` against their
    predecessors (the first against chunk c - 1's last frame): what the
    step's simulation reads, kept so that no batch lists them again."""
    from evdg.events import sim_histogram  # pylint: disable=g-import-not-at-top
    key = ("changes", base, sensor.fov_deg, c)
    if key in self._chunks:
      self._chunks.move_to_end(key)
      return self._chunks[key]
    frames = self._chunk(base, sensor, c)
    prior = self._chunk(base, sensor, c - 1)[-1]
    got = tuple(sim_histogram.frame_changes(
        np.concatenate([prior[None], frames])))
    self._keep(key, got)
    return got

  def _keep(self, key, value) -> None:
    self._chunks[key] = value
    self._bytes += _nbytes(value)
    while (len(self._chunks) > self.MIN_CHUNKS
           and self._bytes > self._budget):
      self._bytes -= _nbytes(self._chunks.popitem(last=False)[1])

  @property
  def cached_bytes(self) -> int:
    """Bytes of decoded chunks held now."""
    return self._bytes

  def example(self, rows, base: str, sensor, index: int) -> dict[str, Any]:
    """Label frame `index` of sequence `base` under `sensor` (the schema
    fields of its record, the window's frames in place of events)."""
    from evdg.events import sim_histogram  # pylint: disable=g-import-not-at-top
    if not 0 <= index < len(rows):
      raise IndexError(f"frame {index} out of range: {base} has "
                       f"{len(rows)}")
    r = rows[index]
    reader, _ = self._reader(base, sensor)
    off, times = reader.chunk_offsets, reader.times_us
    window = self._chunk(base, sensor, index + 1)
    t = times[off[index + 1]:off[index + 2]]
    if int(t[-1]) != int(r["t_end_us"]):
      raise errors.DataFileError(
          f"the kept frames of {self.preset.name}/{self.split}/{base} end "
          f"window {index} at {int(t[-1])} us, the dataset's record at "
          f"{int(r['t_end_us'])} us: frames of another build; delete them "
          "and render them again with: "
          f"{layout.frames_command(self.preset.name, sensor.fov_deg, self.data_dir)}")
    prior = self._chunk(base, sensor, index)[-1]
    out = {k: v for k, v in r.items() if k != "events"}
    out.update(frames=window,
               frame_changes=self._changes(base, sensor, index + 1),
               frame_times_us=t - times[0],
               prior_frame=prior,
               prior_time_us=int(times[off[index + 1] - 1] - times[0]),
               sim_setting=sim_histogram.row_setting(sensor))
    return out
