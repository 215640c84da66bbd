"""The detection loss as a function of the sensor setting, and its gradient.

A trained detector is frozen; fixed batches of a split's kept frames (the
sensor-grid gray frames the dataset was simulated from) are simulated into
stacked histograms at a setting (th_p, th_n, T_r) of one FoV, and the
detector's training loss (YOLOX, `evdg.training.losses`) on them is the
objective. Two simulators make the histograms:

  exact    `evdg.events.sim_histogram` (the dataset's own events): the loss
           is piecewise constant in the setting, so its derivative is
           estimated by central finite differences of a step large enough
           to span many crossings;
  relaxed  `evdg.events.relaxed_sim` (soft crossings, soft refractory
           period, or the exact forward with that relaxation's gradient,
           "straight_through"): the loss is differentiable and
           `jax.grad` gives its gradient;
  secant   `evdg.events.secant_sim` (the exact forward, whose gradient is
           the exact histograms' secant in each setting contracted with
           the loss's gradient in the histograms): `jax.grad` again.

Both gradients are per unit of *log* setting (d loss / d log th_p, ...),
so the three components are comparable and a step multiplies a setting.

The batches: each row is one sequence of the split from its first label
window, L windows long, its recurrent state and its simulator starting
fresh at the frame before the first window (`Probe`). Rows are taken in
sequence order, `batch_size` to a batch, so the same flags give the same
batches.
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Any, Callable, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from evdg.core import boxes as boxes_lib
from evdg.core import errors
from evdg.core import sensors
from evdg.data import input_pipeline
from evdg.events import relaxed_sim
from evdg.events import secant_sim
from evdg.events import sim_histogram
from evdg.training import losses

# The settings the differentiable sensor is defined on.
THRESHOLD_RANGE = sensors.TUNABLE_THRESHOLD_RANGE  # log-intensity units
REFRACTORY_RANGE_US = sensors.TUNABLE_REFRACTORY_RANGE_US
PARAMS = sensors.TUNABLE
# The event rate is counted in histograms clipped at the most a uint8
# holds, where the detector's input clips at data.clip: ~every event.
RATE_CLIP = 255
MODES = ("soft", "straight_through", "secant")
# Central differences of the exact loss: +-0.15 in log units (x 0.86 to
# x 1.16 of the setting) spans many pixels' crossings, so the difference
# over a few batches changes smoothly with the setting (docs/
# sensor_search.md, "The gradient check").
FD_STEP = 0.15
# Where a smoothed gradient is averaged (`Probe.smooth_points`), in units
# of the radius: none; a half fraction of the 2^3 design (balanced: the
# linear part of the gradient's change cancels); the full 2^3 design.
SMOOTHING_DESIGNS = {
    1: (),
    4: ((1, 1, 1), (1, -1, -1), (-1, 1, -1), (-1, -1, 1)),
    8: tuple((a, b, c) for a in (1, -1) for b in (1, -1) for c in (1, -1)),
}


def check_setting(sensor: sensors.SensorConfig) -> None:
  """Raises errors.ConfigError naming the value and the range when a
  setting lies outside what the differentiable sensor covers, or has
  threshold noise (not simulated in jit)."""
  lo, hi = THRESHOLD_RANGE
  for key, v in (("th_p", sensor.pos_threshold),
                 ("th_n", sensor.neg_threshold)):
    if not lo <= v <= hi:
      raise errors.ConfigError(
          f"{key}={v:g} is outside the differentiable sensor's range "
          f"[{lo:g}, {hi:g}] (log-intensity units): choose a threshold "
          "inside it")
  lo, hi = REFRACTORY_RANGE_US
  if not lo <= sensor.refractory_us <= hi:
    raise errors.ConfigError(
        f"refractory_us={sensor.refractory_us:g} is outside the "
        f"differentiable sensor's range [{lo:g}, {hi:g}] us: choose a "
        "refractory period inside it")
  if sensor.has_noise:
    raise errors.ConfigError(
        f"setting {sensor.name!r} has threshold noise (sigma_pos="
        f"{sensor.sigma_pos:g}, sigma_neg={sensor.sigma_neg:g}): the "
        "simulation in jit is noise-free; drop sigma_pos / sigma_neg")


def log_vector(sensor: sensors.SensorConfig) -> np.ndarray:
  """float64 [3]: (log th_p, log th_n, log T_r[us]) of a setting."""
  return np.log(np.array([sensor.pos_threshold, sensor.neg_threshold,
                          sensor.refractory_us], np.float64))


def setting_of(log3: Sequence[float], fov: float,
               name: str = "probe") -> sensors.SensorConfig:
  """The `SensorConfig` of a log vector (`log_vector` inverted) at `fov`."""
  th_p, th_n, tr = (float(math.exp(v)) for v in log3)
  return sensors.SensorConfig(name, th_p, th_n, tr, float(fov))


def setting_dict(sensor: sensors.SensorConfig) -> dict[str, float]:
  """{"th_p", "th_n", "refractory_us", "fov"} of a setting."""
  return {"th_p": sensor.pos_threshold, "th_n": sensor.neg_threshold,
          "refractory_us": sensor.refractory_us, "fov": sensor.fov_deg}


def sequence_rows(labels: Mapping[str, Sequence[Mapping]], frames,
                  sensor: sensors.SensorConfig, *, seq_len: int,
                  batch_size: int, batches: int = 0) -> list[list[list[dict]]]:
  """The batches' frame examples: rows of `seq_len` windows from each
  sequence's start, `batch_size` rows to a batch, in sequence order.

  Args:
    labels: {sequence id: per label frame its record} (a
      `ResimulatedDataset.labels` of the split and FoV).
    frames: the split's kept frames (`randomized_source.InStepFrames`):
      `example(rows, sequence, sensor, index)` gives a label frame's
      example with its window's frames.
    sensor: the setting (its FoV picks the frames; its thresholds are
      replaced at every evaluation).
    seq_len: windows per row (L).
    batch_size: rows per batch (B); the last batch is dropped if short.
    batches: keep at most this many batches (0 = all).

  Returns:
    batches[k][b][l]: examples for `input_pipeline.collate`.

  Raises:
    errors.ConfigError: fewer sequences (with L windows) than one batch.
  """
  rows = []
  for sid in sorted(labels):
    recs = labels[sid]
    if len(recs) < seq_len:
      continue
    row = [frames.example(recs, sid, sensor, l) for l in range(seq_len)]
    for ex in row:
      ex["config"] = "probe"
    rows.append(row)
  n = len(rows) // batch_size
  if batches:
    n = min(n, int(batches))
  if n < 1:
    raise errors.ConfigError(
        f"{len(rows)} sequences of at least {seq_len} windows, fewer than "
        f"one batch of {batch_size}: lower --batch_size")
  return [rows[k * batch_size:(k + 1) * batch_size] for k in range(n)]


def collate_batches(grid: Sequence[Sequence[Sequence[dict]]], max_boxes: int
                    ) -> list[dict[str, Any]]:
  """`input_pipeline.collate` of each batch of `sequence_rows`, without the
  rows' own settings (the objective sets them)."""
  out = []
  for rows in grid:
    b = input_pipeline.collate(rows, max_boxes=max_boxes,
                               config_index={"probe": 0})
    sim = b["sim"]
    out.append({"idx": sim["idx"], "val": sim["val"],
                "times": sim["times"], "first": sim["first"],
                "first_time": sim["first_time"], "boxes": b["boxes"],
                "labels": b["labels"], "box_valid": b["box_valid"]})
  return out


@dataclasses.dataclass
class Probe:
  """A frozen detector and fixed batches: the loss at any setting.

  Attributes:
    model, variables: the detector (`streaming`'s inputs).
    batches: `collate_batches` output.
    geometry: `sim_histogram.SimGeometry` of the kept frames.
    n_bins, clip: the histogram (`config.data`).
    height, width: the detector's input (stored grid), pixels.
    temperature, refractory_temperature: the relaxation's
      (`relaxed_sim.relaxed_rows`).
    mode: "soft" (relaxed forward), "straight_through" (exact forward,
      relaxed gradient) or "secant" (exact forward, the exact histograms'
      secant as gradient).
    secant_step: the secant's half-width in log units (mode "secant").
    smooth_points: gradients averaged per evaluation: 1 (the setting's
      own), 4 or 8 (a two-level design of half-width `smooth_radius`
      around it, log units: the gradient of the loss smoothed over the
      box a finite difference of step 2 x smooth_radius spans).
  """
  model: Any
  variables: Any
  batches: list[dict[str, Any]]
  geometry: sim_histogram.SimGeometry
  n_bins: int
  clip: int
  height: int
  width: int
  temperature: float = 0.1
  refractory_temperature: float = 0.1
  mode: str = "soft"
  secant_step: float = secant_sim.STEP
  smooth_points: int = 1
  smooth_radius: float = 0.075

  def __post_init__(self):
    if self.mode not in MODES:
      raise ValueError(f"mode must be one of {', '.join(MODES)}, got "
                       f"{self.mode!r}")
    if self.smooth_points not in SMOOTHING_DESIGNS:
      raise ValueError(f"smooth_points must be one of "
                       f"{sorted(SMOOTHING_DESIGNS)}, got "
                       f"{self.smooth_points!r}")
    if not self.smooth_radius > 0:
      raise ValueError(f"smooth_radius={self.smooth_radius} must be > 0")
    self._fns = _loss_functions(self)

  @property
  def frames(self) -> int:
    """Label windows per evaluation of the objective (all batches)."""
    return sum(int(np.prod(b["times"].shape[:2])) for b in self.batches)

  def exact(self, log3) -> tuple[float, float]:
    """(loss, events per second in the detector's clipped histograms)
    under the exact simulator at the float64 setting exp(log3), mean over
    the batches (`exact_rate` counts every event)."""
    setting = self._exact_setting(log3)
    out = [self._fns["exact"](self.variables, b,
                              setting) for b in self.batches]
    return _means(out)

  def exact_rate(self, log3) -> float:
    """Events per second of sensor time under the exact simulator at
    exp(log3), mean over the batches (counts clipped only at 255 per
    cell and bin, so ~every event counts; no detector run)."""
    setting = self._exact_setting(log3)
    return float(np.mean([float(self._fns["rate"](b,
                                                  setting))
                          for b in self.batches]))

  def _exact_setting(self, log3) -> sim_histogram.Setting:
    return sim_histogram.Setting(*(
        np.tile(sim_histogram.f64_bits(math.exp(v))[None], (self._rows, 1))
        for v in np.asarray(log3, np.float64)))

  def relaxed(self, log3) -> tuple[float, np.ndarray, float]:
    """(loss, d loss / d log setting float64 [3], events per second in
    the clipped histograms) of the relaxed sensor at exp(log3), mean over
    the batches; with `smooth_points` > 1 the gradient is the mean of the
    gradients at exp(log3 + smooth_radius * u) over the design's points
    u (`SMOOTHING_DESIGNS`), the loss and rate still log3's."""
    center = np.asarray(log3, np.float64)
    offsets = [np.zeros(3)] + [float(self.smooth_radius) * np.asarray(u)
                               for u in SMOOTHING_DESIGNS[
                                   self.smooth_points]]
    out = []
    for off in offsets:
      v = jnp.asarray((center + off).astype(np.float32))
      losses_, grads, rates = [], [], []
      for b in self.batches:
        (loss, rate), g = self._fns["relaxed"](v, self.variables, b)
        losses_.append(float(loss))
        grads.append(np.asarray(g, np.float64))
        rates.append(float(rate))
      out.append((float(np.mean(losses_)), np.mean(grads, axis=0),
                  float(np.mean(rates))))
    loss, grad, rate = out[0]
    if len(out) > 1:
      grad = np.mean([g for _, g, _ in out[1:]], axis=0)
    return loss, grad, rate

  @property
  def _rows(self) -> int:
    return int(self.batches[0]["times"].shape[0])


def _means(out) -> tuple[float, float]:
  return (float(np.mean([float(o[0]) for o in out])),
          float(np.mean([float(o[1]) for o in out])))


_FUNCTIONS: dict[tuple, dict[str, Callable]] = {}


def _loss_functions(p: Probe) -> dict[str, Callable]:
  """The jitted exact and relaxed objectives of one batch, shared by every
  probe of the same detector architecture and simulation (the variables
  and batches are arguments, so a second probe compiles nothing new)."""
  key = (repr(p.model), p.geometry, p.n_bins, p.clip, p.height, p.width,
         float(p.temperature), float(p.refractory_temperature), p.mode,
         float(p.secant_step))
  if key not in _FUNCTIONS:
    _FUNCTIONS[key] = _make_loss_functions(p)
  return _FUNCTIONS[key]


def _make_loss_functions(p: Probe) -> dict[str, Callable]:
  g = p.geometry
  h, w = g.sensor_height // g.scale, g.sensor_width // g.scale
  table = jnp.asarray(sim_histogram.log_table(g.log_eps))
  grids, strides = (jnp.asarray(a) for a in p.model.anchor_grids(
      p.height, p.width))
  static = dict(sensor_width=g.sensor_width, window_us=g.window_us,
                scale=g.scale, n_bins=p.n_bins, clip=p.clip)
  window_s = g.window_us * 1e-6

  def detection_loss(variables, hist, b):
    # hist float32 [B, L, 2 n_bins, H, W] -> the model's [L, B, H, W, C].
    x = jnp.swapaxes(jnp.moveaxis(hist, 2, -1), 0, 1)
    seq_len, rows = x.shape[:2]
    rnn = p.model.initial_state(rows, p.height, p.width)
    reset = jnp.zeros((seq_len, rows), bool).at[0].set(True)
    out, _ = p.model.apply(variables, x, rnn, reset, train=False)
    raw = out.reshape((-1,) + out.shape[2:]).astype(jnp.float32)
    gt = boxes_lib.xywh_to_cxcywh(jnp.swapaxes(b["boxes"], 0, 1)).reshape(
        (-1,) + b["boxes"].shape[2:])
    labels = jnp.swapaxes(b["labels"], 0, 1).reshape((-1,) + b["labels"]
                                                      .shape[2:])
    valid = jnp.swapaxes(b["box_valid"], 0, 1).reshape((-1,) + b[
        "box_valid"].shape[2:])
    return losses.yolox_loss(raw, grids, strides, gt, labels, valid)["loss"]

  def fresh_exact(b):
    s = jax.vmap(lambda f: sim_histogram.init_state(
        f, table, height=h, width=w))(b["first"])
    return s._replace(time=b["first_time"])

  def exact(variables, b, setting):
    hist, _ = sim_histogram.simulate_rows(
        fresh_exact(b), b["idx"], b["val"], b["times"], setting, table,
        **static)
    hist = hist.astype(jnp.float32)
    rate = _rate(hist, window_s)
    return detection_loss(variables, hist, b), rate

  def rate(b, setting):
    hist, _ = sim_histogram.simulate_rows(
        fresh_exact(b), b["idx"], b["val"], b["times"], setting, table,
        **dict(static, clip=RATE_CLIP))
    return _rate(hist, window_s)

  def relaxed(v, variables, b):
    rows = b["times"].shape[0]
    log = relaxed_sim.LogSetting(*(jnp.broadcast_to(v[i], (rows,))
                                   for i in range(3)))
    opts = dict(temperature=p.temperature,
                refractory_temperature=p.refractory_temperature)
    if p.mode == "soft":
      s = jax.vmap(lambda f: relaxed_sim.init_relaxed_state(
          f, table, height=h, width=w))(b["first"])
      s = s._replace(time=b["first_time"])
      hist, _ = relaxed_sim.relaxed_rows(s, b["idx"], b["val"], b["times"],
                                         log, table, **opts, **static)
    elif p.mode == "secant":
      hist, _ = secant_sim.secant_rows(
          fresh_exact(b), b["idx"], b["val"], b["times"], log, table,
          step=p.secant_step, **static)
    else:
      hist, _ = relaxed_sim.straight_through_rows(
          fresh_exact(b), b["idx"], b["val"], b["times"], log, table,
          **opts, **static)
    return detection_loss(variables, hist, b), _rate(hist, window_s)

  return {"exact": jax.jit(exact), "rate": jax.jit(rate),
          "relaxed": jax.jit(jax.value_and_grad(relaxed, has_aux=True))}


def _rate(hist, window_s: float):
  """Events per second of sensor time in the (clipped) histograms: their
  sum over a row's windows, per row and window, over the window length."""
  rows, windows = hist.shape[:2]
  return jnp.sum(hist) / (rows * windows * window_s)


def finite_differences(probe: Probe, log3, step: float = FD_STEP
                       ) -> np.ndarray:
  """float64 [3]: central differences (L(v + s e_i) - L(v - s e_i)) / 2 s of
  the exact loss, per unit of log setting."""
  v = np.asarray(log3, np.float64)
  out = np.zeros(3)
  for i in range(3):
    e = np.zeros(3)
    e[i] = step
    out[i] = (probe.exact(v + e)[0] - probe.exact(v - e)[0]) / (2 * step)
  return out


def gradient_check(probe: Probe, sensor: sensors.SensorConfig,
                   fd_step: float = FD_STEP) -> dict[str, Any]:
  """The relaxed gradient and the exact finite differences at a setting.

  Returns:
    {"loss": the relaxed objective, "exact_loss", "grad": {th_p, th_n,
    refractory_us}, "fd": {...} (both per unit of log setting), "fd_step",
    "cosine", "signs_agree" (of the three components, `signs_agree`),
    "events_per_s" (`Probe.exact_rate`)
    (exact), "setting", "frames", "seconds"}.
  """
  check_setting(sensor)
  v = log_vector(sensor)
  t0 = time.perf_counter()
  loss, grad, _ = probe.relaxed(v)
  exact_loss, _ = probe.exact(v)
  rate = probe.exact_rate(v)
  fd = finite_differences(probe, v, fd_step)
  return {
      "loss": loss, "exact_loss": exact_loss,
      "grad": dict(zip(PARAMS, map(float, grad))),
      "fd": dict(zip(PARAMS, map(float, fd))),
      "fd_step": fd_step, "cosine": cosine(grad, fd),
      "signs_agree": signs_agree(grad, fd),
      "events_per_s": rate, "setting": setting_dict(sensor),
      "mode": probe.mode, "temperature": probe.temperature,
      "smooth_points": probe.smooth_points,
      "smooth_radius": probe.smooth_radius,
      "refractory_temperature": probe.refractory_temperature,
      "frames": probe.frames, "batches": len(probe.batches),
      "seconds": round(time.perf_counter() - t0, 2)}


# A component below this share of its vector's norm counts as zero when
# signs are compared (a refractory period far below the events' spacing
# moves the loss by nothing, and both estimates are then ~0).
ZERO_SHARE = 0.01


def signs_agree(a, b) -> int:
  """How many components of two 3-vectors have the same sign, a component
  below `ZERO_SHARE` of its vector's norm counting as 0."""
  def signs(v):
    v = np.asarray(v, np.float64)
    tol = ZERO_SHARE * np.linalg.norm(v)
    return np.where(np.abs(v) <= tol, 0, np.sign(v))
  return int(np.sum(signs(a) == signs(b)))


def cosine(a, b) -> float | None:
  """The cosine of two vectors (None when either is zero)."""
  a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
  na, nb = np.linalg.norm(a), np.linalg.norm(b)
  return None if na == 0 or nb == 0 else float(a @ b / (na * nb))

