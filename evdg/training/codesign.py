"""Detector-sensor co-design: the sensor's setting trained with the detector.

A co-design run (`configs/codesign.py`) simulates its training rows inside
the step from the kept frames (`randomize.in_step`), at a setting that is
itself a trained parameter: v = (log th_p, log th_n, log T_r[µs]), held
in the train state (`SensorState`) with its own Adam and learning rate.
Each row is simulated at v plus a small log-normal jitter (the detector
learns the neighbourhood it is moved through, and the rows' gradients
average over it). The sensor's objective is the detector's training loss
plus the event-rate budget,

    loss + rate_weight * max(0, log(events_per_s / max_events_per_s))^2,

the rate counted on the batch's rows (every event: histograms clipped at
255 only). Its gradient in v is the straight-through one of the gradient
check (`evdg.applications.sensor_grad`): the detector trains on the exact
histograms, and after its step the loss's gradient in those histograms is
pulled back through the relaxed simulator (`evdg.events.relaxed_sim`) run
from the same sensor states. The setting starts moving after
`start_fraction` of the steps (the detector learns first) and updates
every `every` steps (the others run no relaxed simulation).

Units: log values of thresholds in log-intensity units and of the
refractory period in µs; rates in events per second of sensor time.
"""

from __future__ import annotations

import math
from typing import Any

import flax
import jax
import jax.numpy as jnp
import numpy as np
import optax

from evdg.data import model_input
from evdg.events import relaxed_sim
from evdg.events import sim_histogram
from evdg.training import codesign_config

# The rate counts every event: histograms clipped only at what uint8 holds.
RATE_CLIP = 255
# Folded into the run's key for the rows' jitter (apart from the
# augmentation's keys, which fold in row seeds).
JITTER_STREAM = 0x5E45


@flax.struct.dataclass
class SensorState:
  """The trained setting and its optimiser (a leaf of the train state).

  Attributes:
    log: float32 [3] v = (log th_p, log th_n, log T_r[µs]).
    opt_state: the sensor optimiser's state (`optimizer`).
  """
  log: jax.Array
  opt_state: Any


def optimizer(cc) -> optax.GradientTransformation:
  """The sensor's own optimiser: Adam at `cc.lr` (log units per step)."""
  return optax.adam(float(cc.lr))


def init_state(cc) -> SensorState:
  """v at `cc.init`, a fresh optimiser."""
  s = codesign_config.init_setting(cc)
  log = jnp.asarray(np.log([s.pos_threshold, s.neg_threshold,
                            s.refractory_us]), jnp.float32)
  return SensorState(log=log, opt_state=optimizer(cc).init(log))


def setting_of(log) -> dict[str, float]:
  """{"th_p", "th_n", "refractory_us"} of v (host values)."""
  v = np.exp(np.asarray(log, np.float64))
  return dict(zip(codesign_config.PARAMS, map(float, v)))


def _bounds():
  th, tr = codesign_config.THRESHOLD_RANGE, codesign_config.REFRACTORY_RANGE_US
  lo = np.log([th[0]] * 2 + [tr[0]])
  hi = np.log([th[1]] * 2 + [tr[1]])
  return jnp.asarray(lo, jnp.float32), jnp.asarray(hi, jnp.float32)


def active(cc, step) -> jax.Array:
  """bool scalar: does state step `step` update the setting (`cc` a
  `resolved` block)."""
  return (step >= int(cc.start_step)) & (step % int(cc.every) == 0)


def _simulation(geometry, data_config):
  """(level table, `simulate_rows` / `relaxed_rows` static arguments at
  the rate's clip, the window in seconds) of a source's geometry."""
  g = geometry
  static = dict(sensor_width=g.sensor_width, window_us=g.window_us,
                scale=g.scale, n_bins=int(data_config.n_bins),
                clip=RATE_CLIP)
  return (jnp.asarray(sim_histogram.log_table(g.log_eps)), static,
          g.window_us * 1e-6)


def make_sim_fn(geometry, data_config, cc):
  """The jitted simulation of a co-design step's rows.

  `(states, sim, reset, log, rng, step) -> (start, states, hist, logs,
  events)`: the rows start as `model_input.start_states` (`start`, kept
  for the sensor's gradient), each is simulated at v + jitter (`log`
  float32 [3]; the jitter drawn from the run's raw key `rng` and the state
  step `step`; `logs` float32 [B, 3]) into uint8 [B, L, 2 n_bins, H, W]
  histograms clipped at `data.clip`; `events` float32 scalar the batch's
  events per second (every event); `states` after the chunk.
  """
  table, static, window_s = _simulation(geometry, data_config)
  clip, jitter = int(data_config.clip), float(cc.jitter)

  def simulate(states, sim, reset, log, rng, step_no):
    start = model_input.start_states(states, sim, reset, geometry=geometry)
    rows = reset.shape[0]
    key = jax.random.fold_in(jax.random.fold_in(rng, JITTER_STREAM),
                             step_no)
    logs = log[None, :] + jitter * jax.random.normal(key, (rows, 3),
                                                     jnp.float32)
    setting = relaxed_sim.exact_setting(
        relaxed_sim.LogSetting(logs[:, 0], logs[:, 1], logs[:, 2]))
    full, states = sim_histogram.simulate_rows(
        start, sim["idx"], sim["val"], sim["times"], setting, table,
        **static)
    events = jnp.sum(full, dtype=jnp.float32) / (rows * full.shape[1]
                                                 * window_s)
    return start, states, jnp.minimum(full, clip), logs, events

  return jax.jit(simulate, donate_argnums=0)


def make_sensor_update(geometry, data_config, cc):
  """The jitted update of the setting after a step, from the loss's
  gradient in the step's input histograms.

  `(sensor, start, sim, logs, events, g_hist, step) -> (sensor, grad,
  terms)`: the objective sum(g_hist * min(h, clip)) + rate_weight *
  max(0, log(rate / R))^2 is differentiated in v through the relaxed
  simulator run from the rows' `start` states at their settings `logs`
  (v + the step's jitter; straight-through: the exact rate `events` with
  the relaxed rate's gradient; `relaxed_sim.relaxed_rows` at
  `temperature` / `refractory_temperature`), then one Adam step
  (`update`). g_hist float32 [B, L, C, H, W] is the detection loss's
  gradient in the histograms the step saw; `terms` {"rate_penalty",
  "events_per_s"}.
  """
  table, static, window_s = _simulation(geometry, data_config)
  clip = int(data_config.clip)
  budget, w = float(cc.max_events_per_s), float(cc.rate_weight)

  def objective(center, start, sim, logs, events, g_hist):
    # The rows' settings move with v; their jitter stays.
    rows = logs.shape[0]
    lg = center[None, :] + jax.lax.stop_gradient(logs - center[None, :])
    hist, _ = relaxed_sim.relaxed_rows(
        relaxed_sim.relaxed_state_from_exact(start), sim["idx"], sim["val"],
        sim["times"], relaxed_sim.LogSetting(lg[:, 0], lg[:, 1], lg[:, 2]),
        table, temperature=float(cc.temperature),
        refractory_temperature=float(cc.refractory_temperature), **static)
    det = jnp.sum(jax.lax.stop_gradient(g_hist) * jnp.minimum(hist, clip))
    rel_rate = jnp.sum(hist) / (rows * hist.shape[1] * window_s)
    rate = events + rel_rate - jax.lax.stop_gradient(rel_rate)
    if budget > 0:
      excess = jnp.maximum(jnp.log(jnp.maximum(rate, 1e-9))
                           - math.log(budget), 0.0)
      penalty = w * excess ** 2
    else:
      penalty = jnp.float32(0.0)
    return det + penalty, penalty

  # Forward mode: three tangents, nothing stored or recomputed for a
  # backward pass (the faster of the two: benchmarks/RESULTS.md).
  grad_fn = jax.jacfwd(objective, has_aux=True)

  def run(sensor, start, sim, logs, events, g_hist, step_no):
    grad, penalty = grad_fn(sensor.log, start, sim, logs, events, g_hist)
    return (update(sensor, grad, cc, step_no), grad,
            {"rate_penalty": penalty, "events_per_s": events})

  return jax.jit(run)


def update(sensor: SensorState, grad, cc, step) -> SensorState:
  """One optimiser step of v on `grad` where `active(cc, step)`, then v
  kept inside the simulator's ranges; unchanged elsewhere."""
  tx = optimizer(cc)
  updates, opt_state = tx.update(grad, sensor.opt_state, sensor.log)
  lo, hi = _bounds()
  moved = SensorState(log=jnp.clip(sensor.log + updates, lo, hi),
                      opt_state=opt_state)
  on = active(cc, step)
  return jax.tree.map(lambda a, b: jnp.where(on, a, b), moved, sensor)


def sensor_metrics(sensor: SensorState, grad, terms
                   ) -> dict[str, jax.Array]:
  """The step's co-design metrics (train/sensor/*): the setting, its
  gradient (zeros on steps that do not update it), the rate."""
  v = jnp.exp(sensor.log)
  out = {f"train/sensor/{k}": v[i] for i, k in enumerate(codesign_config.PARAMS)}
  out.update({f"train/sensor/grad_{k}": grad[i]
              for i, k in enumerate(codesign_config.PARAMS)})
  out["train/sensor/events_per_s"] = terms["events_per_s"]
  out["train/sensor/rate_penalty"] = terms["rate_penalty"]
  return out


# The key under which a co-design step returns the loss's gradient in its
# input histograms (taken out of the metrics before they are logged).
GRAD_KEY = "codesign/g_hist"


class StepHooks:
  """What the loop runs around a co-design step.

  `before(state, batch)`: the rows simulated at the state's setting (the
  batch's `sim` block replaced by `histograms`; what the update needs is
  kept until `after`); `after(state, batch, metrics, step)`: the setting
  updated from the step's gradient (`GRAD_KEY`, removed from the metrics)
  on the steps that move it (`active`, decided on the host: the others
  run no relaxed simulation), the sensor's metrics added.
  """

  def __init__(self, geometry, data_config, cc):
    self.cc = cc
    self._sim = make_sim_fn(geometry, data_config, cc)
    self._update = make_sensor_update(geometry, data_config, cc)
    self._pending = None

  def before(self, state, batch):
    start, states, hist, logs, events = self._sim(
        state.sim, batch["sim"], batch["reset"], state.sensor.log,
        state.rng, state.step)
    out = {k: v for k, v in batch.items() if k != "sim"}
    out["histograms"] = hist
    # Kept for `after`, not handed to the step (whose batch is sharded).
    self._pending = {"start": start, "sim": batch["sim"], "logs": logs,
                     "events": events}
    return state.replace(sim=states), out

  def after(self, state, batch, metrics, step: int):
    """`step`: the state step the update belonged to (before it)."""
    del batch  # what the update needs was kept by `before`
    g_hist = metrics.pop(GRAD_KEY)
    cd, self._pending = self._pending, None
    if bool(active(self.cc, step)):
      sensor, grad, terms = self._update(
          state.sensor, cd["start"], cd["sim"], cd["logs"], cd["events"],
          g_hist, jnp.int32(step))
      state = state.replace(sensor=sensor)
    else:
      grad = jnp.zeros((3,), jnp.float32)
      terms = {"rate_penalty": jnp.float32(0.0),
               "events_per_s": cd["events"]}
    metrics.update(sensor_metrics(state.sensor, grad, terms))
    return state, metrics

