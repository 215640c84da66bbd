"""Size presets of the procedural event dataset.

A preset fixes everything about the dataset except the sensor configuration:
resolution, which towns and routes form each split, how long a sequence is,
and the rates (render, label) and the event window. Every preset keeps the
paper's timing (20 Hz labels, 50 ms windows ending at each label frame) and
splits by town: the paper's 13 towns are split 9/2/2 (towns 0-8 train, 9-10
validation, 11-12 test); smaller presets take a subset of each split's towns,
so train/validation/test towns stay disjoint in every preset.

Presets:
  smoke: seconds, for tests. 90x160, one 0.5 s sequence per split (10 label
    frames each).
  small: the built-in default of the main training job: a standing camera
    watching traffic, 90x160 on a 360x640 sensor, 168 scenes of 0.5 s (108
    for training, 48 for testing); the default run builds what it reads
    in about 10 minutes on 2 CPU cores (see `SMALL_NOTE`).
  small_driving: the default of dataset 1.5.0, a camera driving through
    town at 180x320 (`SMALL_DRIVING_NOTE`); harder, for experiments.
  small_many: small_driving with ~3x the scenes, each 0.5 s
    (`SMALL_MANY_NOTE`).
  paper: the paper's dataset, 720x1280, 13 towns x 12 routes x 500 frames
    (25 s at 20 Hz). Documented; far beyond a CPU budget (~15 h of sensor
    time), not built here.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Sequence

from evdg.core import name_list

# The paper's town split (docs/dataset.md): 13 towns, 70/15/15 % -> 9/2/2.
PAPER_TOWNS: dict[str, tuple[int, ...]] = {
    "train": tuple(range(0, 9)),
    "validation": (9, 10),
    "test": (11, 12),
}
SPLITS: tuple[str, ...] = ("train", "validation", "test")

# The paper's box filter at 720x1280 (side >= 20 px, diagonal >= 60 px) is
# applied by `world.filter_boxes`, scaled by resolution.
PAPER_HEIGHT, PAPER_WIDTH = 720, 1280

SMALL_NOTE = """\
small (dataset 1.8.0) = a standing camera watching traffic, 90x160 stored
grid (the paper's 720x1280 scaled by 1/8; the focal length scales with the
width, so every FoV keeps its geometry) on a 360x640 sensor (sensor_scale =
4: each stored pixel collects the events of 4x4 sensor pixels; the
thresholds, the refractory period and the pinhole FoV act on the sensor's
own pixels, the same sensor array as 1.5.0). The box filter scaled by 1/8
keeps boxes with side >= 2.5 px and diagonal >= 7.5 px (the same vehicles as
the 1/4 filter of 1.5.0: >= 10 x 10 sensor pixels).
Why the ego stands (ego_speed = 0, parking strips empty): events come from
relative motion. With the ego driving at 6-13 m/s (1.5.0, `small_driving`)
the ground and facades stream past the camera faster than vehicles that
drive along with it, so the background fires more than the labelled cars
(a box held only 2.4x its area's share of the events) and the CPU detector
was still a location prior after 400 steps (validation AP ~1 %); at 0-4
m/s it learnt no faster (validation AP 0.7 % at step 100 against 5.0 % with
a standing ego, 2-scene validation). Standing, as at a junction or in a
queue, only the traffic fires: parked cars would not (no relative motion),
so none are parked. Why 1/8 and not 1/4: with the standing ego a static
model learnt at least as fast per step at 90x160 as at 180x320 (validation
AP 3.8 % vs 1.8 % at step 200, same 12 scenes) at about a third of the step
time, so more steps fit the run's budget.
Size (1.8.0): per training town the first 12 route seeds whose weather is
neither fog nor night (SMALL_ROUTES; the paper's 0..11 are not enough: town 1
has 4 such routes among them), per validation town the first <= 6 of 0..11
(small_many's scenes), per test town the first 24 such seeds (1.7.0's 6 of
them and 18 more); each 0.5 s (10 label frames) at 100 Hz rendering: train
108 sequences, validation 12, test 48. The test split grew 4x so that a
study's intervals are not dominated by which 12 test scenes it drew (the
paired scene bootstrap's share of a difference's variance). 1.6.0 trained on
small_many's 52 scenes: its model scored 53 % AP on its own training scenes
(E_base) against 23 % on the test towns, and the 108 scenes lifted
validation AP from 22.6 / 22.1 % (two seeds) to 24.3 % at 3 500 steps
(docs/benchmark.md). The validation scenes are the same as 1.6.0's; no
test scene was looked at when choosing the recipe.
Cost: the training split's 3 FoVs x 54 s and the test split's 6 FoVs x 24 s
at 100 Hz, ~31 000 rendered frames of 360x640, plus the simulator runs of
each configuration (`benchmarks/bench_dataset.py` measures them)."""

SMALL_DRIVING_NOTE = """\
small_driving = the default benchmark of dataset 1.5.0, kept for
experiments on a moving camera: 180x320 (the paper's 720x1280 scaled by
1/4; the focal length scales with the width, so every FoV keeps its
geometry). A car 4.5 m long, 1.8 m wide
at 20 m spans about 0.09*f px wide: at 90 deg f = 160 px -> ~14 px, at 160 deg
f = 28 px -> ~3 px, at 45 deg ~35 px. The box filter scaled by 1/4 keeps boxes
with side >= 5 px and diagonal >= 15 px, so near and mid-range vehicles are
labelled at every FoV and the detector's stride-8/16 feature maps still see
them. The sensor itself is 2x finer (sensor_scale = 2: 360x640 pixels, each
stored pixel collects the events of 2x2 sensor pixels, as RVT bins 1 Mpx
events): a sensor at 180x320 sees a far car drift by ~0.2 px per 50 ms window,
so 60 % of the labelled vehicles fired < 10 events; at 360x640 binned by 2,
18 % do (validation, E_base) while the thresholds, the refractory period and
the FoV act on the sensor's own pixels as the paper's physics has it. Size: train = all 9 training towns x 2 routes, validation = the 2
validation towns x 1 route, test = the 2 test towns x 2 routes, each
sequence 1.5 s (30 label frames) at 100 Hz rendering: 24 sequences x 1.5 s
= 36 s of sensor time per configuration. Many short sequences rather than a
few long ones: at a fixed build cost the detector sees 18 street layouts,
traffic mixes and lightings instead of 8, and the test split has 4 scenes.
The routes are picked so that the training weathers (clear, sunset,
overcast, dusk) cover the test weathers and no sequence is fog-bound (the
world's fog leaves almost no contrast above C = 0.5, i.e. no events) or
night-bound (read noise dominates the events) -- weather as the world
derives it from the seeds. Validation and test towns are never looked at
when choosing the recipe. (Earlier versions: 8 towns x 3 s; before that 4
towns, which over-fitted within 400 steps, and a night-trained / day-tested
split that did not transfer.)
Cost: 6 distinct FoVs x 36 s x 100 Hz = 21 600 rendered frames of 360x640
plus 14 simulator runs over 3 600 frames each (2x the pixel-frames of the
180x320 / 200 Hz version 1.4.0); `benchmarks/bench_dataset.py`
measures it."""

SMALL_MANY_NOTE = """\
small_many = small_driving's resolution, sensor, rates and moving camera
with ~3x the scenes at about the same training sensor time: every town takes
the first (up to) 6 of its 12 routes whose weather is neither fog nor night,
each 0.5 s (10 label frames) instead of 1.5 s (town 1 has only 4 such
routes). Train 52 sequences (26 s; small_driving: 27 s), validation and test
12 each (6 s; small_driving has 2 and 4 scenes). For experiments: more
street layouts, traffic mixes and lightings per training step, and
validation / test AP averaged over 12 scenes instead of 2 or 4. Training on
it did not beat training on small_driving (docs/benchmark.md); `small`
keeps its scenes for validation and test and trains on more."""

SMOKE_NOTE = """\
smoke = 90x160 (1/8 of the paper's resolution), one 0.5 s sequence per split
(10 label frames), rendered at 100 Hz (not 200) to halve the render cost of
the tests. The towns are picked within each split so that the sequences are
not fog-bound (town 2 route 0 is a night scene with lamps: plenty of events at
every threshold), so the premise checks have events and boxes to compare."""

# Ego speeds above this are no town driving (and the traffic model's gaps
# assume the ego does not outrun the lanes).
MAX_EGO_SPEED_MPS = 30.0


def check_ego_speed(ego_speed) -> tuple[float, float]:
  """Validates an ego speed range (lo, hi) in m/s; returns it as floats."""
  try:
    lo, hi = (float(v) for v in ego_speed)
  except (TypeError, ValueError) as e:
    raise ValueError(f"ego_speed must be a pair (lo, hi) of m/s, got "
                     f"{ego_speed!r}") from e
  if not (math.isfinite(lo) and math.isfinite(hi)
          and 0.0 <= lo <= hi <= MAX_EGO_SPEED_MPS):
    raise ValueError(f"ego_speed must satisfy 0 <= lo <= hi <= "
                     f"{MAX_EGO_SPEED_MPS} m/s, got {ego_speed!r}")
  return lo, hi


@dataclasses.dataclass(frozen=True)
class Preset:
  """A dataset size preset.

  Attributes:
    name: preset name ("smoke", "small", "paper").
    height: sensor height in pixels.
    width: sensor width in pixels.
    towns: split name -> town indices of that split (disjoint across splits).
    routes: town -> the route indices used in that town (every town of
      `towns` must appear). A route is a seed >= 0: the paper's towns have
      routes 0..11; `small` draws more for its training towns.
    duration_s: sequence length in seconds (label frames = duration * label).
    render_hz: rendering rate feeding the event simulator (frames per second);
      must be a multiple of label_hz.
    label_hz: label rate (Hz); each label frame ends one event window.
    window_ms: event window length in milliseconds (windows are half-open
      [t_end - window, t_end) and end at each label frame).
    sensor_scale: the DVS pixel array is `sensor_scale` times `height` x
      `width`; the world is rendered and the sensor simulated at that size,
      and each event's (x, y) is then divided by `sensor_scale` (integer
      division), as RVT bins 1 Mpx events by 2. Thresholds and the
      refractory period act on the sensor's own pixels. 1 = no binning.
    ego_speed: (lo, hi) m/s range of the ego's speed per sequence (the
      world's default 6-13 m/s: driving through town).
    parking: whether the towns' parking strips hold parked cars.
    note: why the preset has this size.
  """

  name: str
  height: int
  width: int
  towns: dict
  routes: dict
  duration_s: float
  render_hz: int = 200
  label_hz: int = 20
  window_ms: int = 50
  sensor_scale: int = 1
  ego_speed: tuple = (6.0, 13.0)
  parking: bool = True
  note: str = ""

  def __post_init__(self):
    if self.height <= 0 or self.width <= 0:
      raise ValueError(f"preset {self.name!r}: resolution must be positive, "
                       f"got {self.height}x{self.width}")
    if set(self.towns) != set(SPLITS):
      raise ValueError(f"preset {self.name!r}: towns must name the splits "
                       f"{SPLITS}, got {sorted(self.towns)}")
    seen = set()
    for split in SPLITS:
      towns = set(self.towns[split])
      if not towns:
        raise ValueError(f"preset {self.name!r}: split {split!r} has no town")
      if not towns <= set(PAPER_TOWNS[split]):
        raise ValueError(
            f"preset {self.name!r}: {split} towns {sorted(towns)} must be a "
            f"subset of the paper's {split} towns {PAPER_TOWNS[split]}")
      if towns & seen:
        raise ValueError(f"preset {self.name!r}: towns shared across splits")
      seen |= towns
    if set(self.routes) != seen:
      raise ValueError(f"preset {self.name!r}: routes must name exactly the "
                       f"towns {sorted(seen)}, got {sorted(self.routes)}")
    for town, routes in self.routes.items():
      if (not routes or len(set(routes)) != len(routes)
          or any(r < 0 for r in routes)):
        raise ValueError(f"preset {self.name!r}: routes of town {town} must "
                         f"be distinct seeds >= 0, got {routes}")
    if (isinstance(self.sensor_scale, bool)
        or not isinstance(self.sensor_scale, int) or self.sensor_scale < 1):
      raise ValueError(f"preset {self.name!r}: sensor_scale must be an int "
                       f">= 1, got {self.sensor_scale!r}")
    try:
      check_ego_speed(self.ego_speed)
    except ValueError as e:
      raise ValueError(f"preset {self.name!r}: {e}") from None
    if not isinstance(self.parking, bool):
      raise ValueError(f"preset {self.name!r}: parking must be a bool, got "
                       f"{self.parking!r}")
    if self.label_hz <= 0 or self.render_hz % self.label_hz:
      raise ValueError(
          f"preset {self.name!r}: render_hz={self.render_hz} must be a "
          f"positive multiple of label_hz={self.label_hz}")
    n = self.duration_s * self.label_hz
    if n < 1 or abs(n - round(n)) > 1e-9:
      raise ValueError(f"preset {self.name!r}: duration_s * label_hz must be "
                       f"a positive integer, got {n}")
    if 1_000_000 % self.label_hz:
      raise ValueError(f"preset {self.name!r}: label_hz={self.label_hz} must "
                       "divide 1e6 (a whole number of microseconds)")
    if not 0 < self.window_ms * 1000 <= self.label_period_us:
      raise ValueError(f"preset {self.name!r}: window_ms={self.window_ms} "
                       "must be in (0, label period]")

  @property
  def frames_per_sequence(self) -> int:
    """Label frames per sequence."""
    return int(round(self.duration_s * self.label_hz))

  @property
  def label_period_us(self) -> int:
    """Time between label frames, microseconds (50 000 at 20 Hz)."""
    return 1_000_000 // self.label_hz

  @property
  def window_us(self) -> int:
    """Event window length, microseconds."""
    return int(self.window_ms * 1000)

  @property
  def substeps(self) -> int:
    """Rendered frames per label period (10 at 200 Hz / 20 Hz)."""
    return self.render_hz // self.label_hz

  @property
  def sensor_height(self) -> int:
    """Rows of the simulated pixel array (height * sensor_scale)."""
    return self.height * self.sensor_scale

  @property
  def sensor_width(self) -> int:
    """Columns of the simulated pixel array (width * sensor_scale)."""
    return self.width * self.sensor_scale

  @property
  def scale(self) -> float:
    """Resolution relative to the paper's 720x1280 (by width)."""
    return self.width / PAPER_WIDTH

  def label_times_us(self) -> list[int]:
    """Label-frame times of a sequence, int64 us: (k + 1) * period, k < N.

    The sequence starts at t = 0 (first rendered frame, no events), so the
    first window is [0, 50 ms) when the window equals the label period.
    """
    p = self.label_period_us
    return [(k + 1) * p for k in range(self.frames_per_sequence)]

  def sequences(self, split: str) -> list[tuple[int, int]]:
    """The (town, route) pairs of `split`, in a fixed order."""
    if split not in SPLITS:
      raise ValueError(f"unknown split {split!r}; known: {', '.join(SPLITS)}")
    return [(t, r) for t in self.towns[split] for r in self.routes[t]]

  def num_sequences(self) -> int:
    return sum(len(self.sequences(s)) for s in SPLITS)

  def sensor_seconds(self) -> float:
    """Simulated sensor time per configuration, seconds."""
    return self.num_sequences() * self.duration_s




# small_many's routes: per town the first <= 6 routes (of 0..11) whose
# weather (drawn from the town and route seeds) is neither fog nor night
# (tests/data_pipeline/test_generate.py checks it against the world).
SMALL_MANY_ROUTES = {
    0: (2, 3, 4, 5, 6, 7), 1: (1, 2, 4, 10), 2: (1, 2, 3, 4, 5, 8),
    3: (0, 2, 3, 4, 5, 6), 4: (0, 1, 2, 3, 4, 7), 5: (0, 1, 2, 4, 5, 7),
    6: (0, 1, 2, 3, 7, 8), 7: (0, 1, 3, 5, 6, 7), 8: (0, 1, 2, 4, 5, 7),
    9: (0, 1, 2, 3, 4, 8), 10: (1, 2, 5, 6, 7, 8), 11: (0, 1, 3, 4, 5, 6),
    12: (0, 2, 4, 6, 7, 8)}

# small's routes (1.8.0): per training town (0-8) the first 12 route seeds
# whose weather is neither fog nor night, per test town (11, 12) the first
# 24 such seeds; the validation towns keep small_many's
# (tests/data_pipeline/test_generate.py checks them against the world).
SMALL_TEST_ROUTES_PER_TOWN = 24
SMALL_ROUTES = dict(SMALL_MANY_ROUTES)
SMALL_ROUTES.update({
    0: (2, 3, 4, 5, 6, 7, 9, 10, 11, 12, 13, 14),
    1: (1, 2, 4, 10, 12, 16, 17, 18, 20, 23, 25, 27),
    2: (1, 2, 3, 4, 5, 8, 9, 11, 12, 14, 16, 17),
    3: (0, 2, 3, 4, 5, 6, 7, 9, 10, 12, 13, 15),
    4: (0, 1, 2, 3, 4, 7, 8, 9, 11, 12, 15, 17),
    5: (0, 1, 2, 4, 5, 7, 8, 9, 10, 12, 13, 14),
    6: (0, 1, 2, 3, 7, 8, 10, 11, 12, 14, 16, 18),
    7: (0, 1, 3, 5, 6, 7, 8, 9, 10, 12, 13, 14),
    8: (0, 1, 2, 4, 5, 7, 8, 9, 10, 11, 12, 13),
    11: (0, 1, 3, 4, 5, 6, 7, 8, 9, 10, 13, 15, 17, 19, 20, 23, 24, 28, 29,
         30, 34, 35, 38, 39),
    12: (0, 2, 4, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16, 17, 18, 19, 21, 22,
         24, 25, 26, 28, 31)})

PRESETS: dict[str, Preset] = {
    p.name: p for p in [
        Preset(name="smoke", height=90, width=160,
               towns={"train": (2,), "validation": (9,), "test": (11,)},
               routes={2: (0,), 9: (0,), 11: (0,)}, duration_s=0.5,
               render_hz=100, note=SMOKE_NOTE),
        Preset(name="small", height=90, width=160,
               towns={"train": tuple(range(9)), "validation": (9, 10),
                      "test": (11, 12)},
               routes=SMALL_ROUTES, duration_s=0.5, render_hz=100,
               sensor_scale=4, ego_speed=(0.0, 0.0), parking=False,
               note=SMALL_NOTE),
        Preset(name="small_driving", height=180, width=320,
               towns={"train": tuple(range(9)), "validation": (9, 10),
                      "test": (11, 12)},
               routes={0: (3, 2), 1: (4, 10), 2: (3, 4), 3: (2, 0),
                       4: (3, 8), 5: (0, 10), 6: (2, 1), 7: (8, 0),
                       8: (0, 7), 9: (3,), 10: (2,), 11: (0, 9),
                       12: (9, 2)},
               duration_s=1.5, render_hz=100, sensor_scale=2,
               note=SMALL_DRIVING_NOTE),
        Preset(name="small_many", height=180, width=320,
               towns={"train": tuple(range(9)), "validation": (9, 10),
                      "test": (11, 12)},
               routes=SMALL_MANY_ROUTES, duration_s=0.5, render_hz=100,
               sensor_scale=2, note=SMALL_MANY_NOTE),
        Preset(name="paper", height=PAPER_HEIGHT, width=PAPER_WIDTH,
               towns=dict(PAPER_TOWNS),
               routes={t: tuple(range(12)) for t in range(13)},
               duration_s=25.0,
               note="The paper's dataset: 13 towns x 12 routes x 500 frames "
                    "at 20 Hz, 720x1280 (~65 min per configuration)."),
    ]
}

DEFAULT_PRESET = "small"


def get(name: str | Preset) -> Preset:
  """Resolves a preset name into a `Preset`; raises `ValueError` if unknown."""
  if isinstance(name, Preset):
    return name
  if name not in PRESETS:
    raise ValueError(f"unknown preset {name!r}; known: {', '.join(PRESETS)}")
  return PRESETS[name]



def parse_splits(spec: str | Sequence[str]) -> tuple[str, ...]:
  """A set of splits: "all", "train,test" or a sequence of split names.

  Returns:
    The splits in `SPLITS` order (train, validation, test), each once:
    the order a build stores them in, whatever order they were given in.

  Raises:
    ValueError: an empty list, an empty or unknown name.
  """
  names = name_list.parse_name_list(spec, SPLITS, "split",
                                    f" ({', '.join(SPLITS)})")
  unknown = [n for n in names if n not in SPLITS]
  if unknown:
    raise ValueError(f"unknown split(s) {', '.join(map(repr, unknown))}; "
                     f"known: {', '.join(SPLITS)}")
  return tuple(s for s in SPLITS if s in names)
