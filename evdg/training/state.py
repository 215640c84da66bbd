"""The training state: what a checkpoint holds, and how a fresh one starts.

Training (`evdg.training.loop`) steps it; `evdg.training.checkpoint` saves it
and restores a trained model from it. Both build it through
`create_train_state`, so a restore knows the exact tree structure to read into.
"""

from __future__ import annotations

import functools
from typing import Any

import flax
import jax
import jax.numpy as jnp



@flax.struct.dataclass
class TrainState:
  """Everything a resumed run needs besides the data-sampler position.

  Attributes:
    step: int32 scalar, optimiser steps taken.
    params, batch_stats: Flax variable collections.
    opt_state: optax state.
    rng: PRNG key (raw uint32 [2]) of the run; per-step keys fold in `step`.
    rnn: recurrent state per batch row (stream rows carry it across steps).
    ema: the exponential moving average of `params` (`optim.ema_decay` >
      0), which validation, the final evaluation and restored models use;
      None when off.
    sim: the DVS simulator's state per batch row when the step simulates
      its input (`randomize.in_step`; `sim_histogram.SimState` with a
      leading [B] axis), carried along a stream as `rnn` is; None
      otherwise.
    sensor: the co-designed sensor setting and its optimiser
      (`evdg.training.codesign.SensorState`); None unless the run trains
      its sensor (`codesign.enabled`).
  """
  step: jax.Array
  params: Any
  batch_stats: Any
  opt_state: Any
  rng: jax.Array
  rnn: Any
  ema: Any = None
  sim: Any = None
  sensor: Any = None


def eval_params(state: TrainState):
  """The parameters to evaluate: the moving average when kept, else the
  trained ones."""
  return state.params if state.ema is None else state.ema


def ema_decay(config) -> float:
  """`optim.ema_decay` of a run config (0 = no average; older configs
  have no such field)."""
  return float(config.optim.get("ema_decay", 0.0))


def create_train_state(config, model, tx, rng, height, width) -> TrainState:
  """Initialises parameters (one L=1 step), optimiser and row states.

  Args:
    config: the run config (`train.batch_size`, `data.n_bins`).
    model: the detector (`detector.from_config(config.model)`).
    tx: the optax optimiser.
    rng: raw PRNG key data (uint32 [2]).
    height, width: the input size in pixels.
  """
  b = config.train.batch_size
  c = 2 * config.data.n_bins
  init_rng, run_rng = jax.random.split(rng)
  x = jnp.zeros((1, 1, height, width, c), jnp.float32)
  # Jitted: one compiled init instead of op-by-op dispatch (~2x faster to
  # start a run; the parameters are the same).
  variables = jax.jit(functools.partial(model.init, train=False))(
      init_rng, x, model.initial_state(1, height, width),
      jnp.ones((1, 1), bool))
  params = variables["params"]
  return TrainState(
      step=jnp.int32(0), params=params,
      batch_stats=variables.get("batch_stats", {}),
      opt_state=tx.init(params), rng=run_rng,
      ema=(jax.tree.map(lambda a: jnp.array(a, copy=True), params)
           if ema_decay(config) > 0 else None),
      # Distinct buffers per leaf: the state is donated to the step, and an
      # initial state may share one zeros array between leaves (LSTM h, c).
      rnn=jax.tree.map(lambda a: jnp.array(a, copy=True),
                       model.initial_state(b, height, width)))
