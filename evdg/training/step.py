"""The jitted training step: one optimiser update on a batch of sequences.

One example's path (docs/architecture.md): padded events [B, L, N] ->
stacked histograms (in jit) -> augmentation (in jit, one transform per
sequence) -> recurrent detector over the L steps with the carried per-row
state -> YOLOX loss (SimOTA) on every labelled step (+ the H2 regulariser
for SSMS) -> gradients -> clip by value -> Adam.

Data parallelism: a 1-D `Mesh` over `jax.devices()`; the batch axis (and
the per-row recurrent state) is sharded, parameters and optimiser state are
replicated; XLA inserts the gradient all-reduce. BatchNorm statistics are
computed over the global batch (SyncBN, as RVT trains with DDP).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import optax

from evdg.core import boxes as boxes_lib
from evdg.core import errors
from evdg.data import augment as augment_lib
from evdg.data import model_input
from evdg.models import detector
from evdg.models import h2 as h2_lib
from evdg.training import codesign as codesign_lib
from evdg.training import codesign_config
from evdg.training import losses
from evdg.training import precision
from evdg.training import runtime
from evdg.training import sharding
from evdg.training import state as train_state_lib


def make_train_step(config, model, tx, schedule, height, width):
  """Builds the pure train step `(state, batch) -> (state, metrics)`."""
  dc, lc = config.data, config.loss
  grids, strides = (jnp.asarray(a) for a in model.anchor_grids(height,
                                                               width))
  aug_random = augment_lib.AugmentConfig.from_dict(
      config.augment.random.to_dict())
  aug_stream = augment_lib.AugmentConfig.from_dict(
      config.augment.stream.to_dict())
  use_h2 = lc.h2_weight > 0 and detector.uses_s5(config.model)
  # Mixed precision (evdg.training.precision): float32 masters, the detector run
  # on a copy of the parameters and input in the compute dtype.
  compute = precision.compute_dtype(config.train.get("compute_dtype",
                                                     "float32"))
  decay = train_state_lib.ema_decay(config)

  codesigned = codesign_config.enabled(config)

  def step_fn(state: train_state_lib.TrainState, batch):
    seq_len = batch["window_us"].shape[1]

    def model_input_of(hist_batch):
      # The counts stay uint8 through the augmentation (a gather and a
      # mask, exact in any dtype): a quarter of the bytes to move.
      x = model_input.event_histograms(hist_batch, height=height,
                                       width=width, n_bins=dc.n_bins,
                                       clip=dc.clip, binning=dc.binning,
                                       dtype=None)
      boxes, box_valid = batch["boxes"], batch["box_valid"]
      if aug_random.enabled:
        # One transform per row, drawn from the row's sequence seed: stream
        # rows keep theirs for the whole sequence (the seed is fixed when
        # the sequence starts), random rows get a fresh one. Stream rows
        # use RVT's stream recipe (zoom-out only), random rows the
        # random-access one.
        def augment_row(seed, is_stream, h, b, v):
          k = jax.random.fold_in(state.rng, seed)
          p_rand = augment_lib.sample_params(k, b, v, height, width,
                                             aug_random)
          p_strm = augment_lib.sample_params(k, b, v, height, width,
                                             aug_stream)
          params = jax.tree.map(lambda a, c: jnp.where(is_stream, c, a),
                                p_rand, p_strm)
          return augment_lib.apply_params(h, b, v, params,
                                          aug_random.min_box_size)
        x, boxes, box_valid = jax.vmap(augment_row)(
            batch["aug_seed"], batch["stream_row"], x, boxes, box_valid)
      return jnp.swapaxes(x, 0, 1).astype(compute), (boxes, box_valid)

    if codesigned:
      # The input is differentiated too: the loss's gradient in the
      # histograms is what the sensor's update pulls back through the
      # relaxed simulator.
      hist_f32 = batch["histograms"].astype(jnp.float32)
      x, input_vjp, (boxes, box_valid) = jax.vjp(
          lambda h: model_input_of(dict(batch, histograms=h)), hist_f32,
          has_aux=True)
    else:
      x, (boxes, box_valid) = model_input_of(batch)  # [L, B, H, W, C]
    reset = model_input.reset_mask(batch["reset"], seq_len)
    # Frames of all L steps and B rows enter the loss: [L*B, M, ...].
    gt = boxes_lib.xywh_to_cxcywh(jnp.swapaxes(boxes, 0, 1)).reshape(
        (-1,) + boxes.shape[2:])
    gt_labels = jnp.swapaxes(batch["labels"], 0, 1).reshape(
        (-1, boxes.shape[2]))
    gt_valid = jnp.swapaxes(box_valid, 0, 1).reshape((-1, boxes.shape[2]))

    def loss_fn(params, x):
      (out, new_rnn), mutated = model.apply(
          {"params": precision.cast_params(params, compute),
           "batch_stats": state.batch_stats}, x, state.rnn,
          reset, train=True, mutable=["batch_stats"])
      raw = out.reshape((-1,) + out.shape[2:]).astype(jnp.float32)
      terms = losses.yolox_loss(raw, grids, strides, gt, gt_labels, gt_valid,
                                l1_weight=lc.get("l1_weight", 0.0))
      total = terms["loss"]
      if use_h2:
        s5c = config.model.backbone.s5
        terms["h2"] = h2_lib.h2_regularizer(
            params, band=tuple(lc.h2_band), step_scale=s5c.step_scale,
            discretization=s5c.discretization)
        total = total + lc.h2_weight * terms["h2"]
      terms["total_loss"] = total
      return total, (terms, new_rnn, mutated.get("batch_stats", {}))

    g_hist = None
    if codesigned:
      (grads, g_x), (terms, new_rnn, new_bs) = jax.grad(
          loss_fn, argnums=(0, 1), has_aux=True)(state.params, x)
      (g_hist,) = input_vjp(g_x.astype(x.dtype))
    else:
      grads, (terms, new_rnn, new_bs) = jax.grad(loss_fn, has_aux=True)(
          state.params, x)
    updates, opt_state = tx.update(grads, state.opt_state, state.params)
    params = jax.tree.map(lambda p, u: p + u, state.params, updates)
    ema = state.ema
    if ema is not None:
      # Warm-up as TF's ExponentialMovingAverage(num_updates): the early
      # steps weigh the new parameters more, so the average does not stay
      # near the initial ones for the first 1 / (1 - decay) steps.
      t = state.step.astype(jnp.float32)
      d = jnp.minimum(decay, (1.0 + t) / (10.0 + t))
      ema = jax.tree.map(lambda e, p: d * e + (1.0 - d) * p, ema, params)
    metrics = {f"train/{k}": v for k, v in terms.items()}
    metrics["train/lr"] = schedule(state.step)
    metrics["train/l2_grads"] = optax.tree.norm(grads)
    metrics["train/l2_params"] = optax.tree.norm(params)
    if g_hist is not None:
      # For the sensor's update after the step (`codesign.StepHooks`).
      metrics[codesign_lib.GRAD_KEY] = g_hist
    new_state = state.replace(
        step=state.step + 1, params=params, batch_stats=new_bs,
        opt_state=opt_state, ema=ema,
        # Truncated backprop: the carried state enters the next step as data
        # (in the dtype it is kept in, whatever the compute dtype).
        rnn=jax.tree.map(lambda n, o: jax.lax.stop_gradient(n).astype(o.dtype),
                         new_rnn, state.rnn))
    return new_state, metrics

  return step_fn


def jit_train_step(step_fn, mesh, state_sharding):
  """jit with donated state, batch sharded over the mesh, compiled with
  the platform's `runtime.train_compiler_options`."""
  platform = mesh.devices.flat[0].platform
  return jax.jit(step_fn, in_shardings=(state_sharding,
                                        sharding.batch_sharded(mesh)),
                 out_shardings=(state_sharding, sharding.replicated(mesh)),
                 donate_argnums=(0,),
                 compiler_options=runtime.train_compiler_options(platform)
                 or None)


def state_shardings(state: train_state_lib.TrainState, mesh):
  """Replicated everything, except the per-row recurrent state (batch)."""
  rep, bat = sharding.replicated(mesh), sharding.batch_sharded(mesh)
  s = jax.tree.map(lambda _: rep, state)
  return s.replace(rnn=jax.tree.map(lambda _: bat, state.rnn))


def make_sim_fn(sim_geometry, data_config):
  """The in-step simulation `(state, batch) -> (state, batch with
  histograms)` for a source of frames (`randomize.in_step`), the train
  state's `sim` advanced.

  It runs on the device before each training step: the `sim` block of a
  batch (the rows' frame changes, times and settings) becomes its
  `histograms` (uint8 [B, L, 2 n_bins, H, W]), as if the source had given
  them, and the rows' simulator states advance. A function of its own
  rather than a part of the training step: each padded change count
  (powers of two) then compiles this small computation (seconds), not
  the whole step (a minute on 2 cores), and the histograms never leave
  the device.
  """
  sim = jax.jit(functools.partial(
      model_input.simulated_histograms, geometry=sim_geometry,
      n_bins=data_config.n_bins, clip=data_config.clip), donate_argnums=0)

  def run(state, batch):
    hist, states = sim(state.sim, batch["sim"], batch["reset"])
    batch = {k: v for k, v in batch.items() if k != "sim"}
    batch["histograms"] = hist
    return state.replace(sim=states), batch

  return run


def check_in_step_devices(sim_geometry, devices: int, processes: int):
  """Raises `errors.ConfigError` when a source of frames (in-step
  simulation; `sim_geometry` not None) would train on several devices or
  processes: a batch is simulated as one list of changes for all its rows
  (`sim_histogram.batch_deltas`), which has no batch axis to shard."""
  if sim_geometry is not None and (devices > 1 or processes > 1):
    raise errors.ConfigError(
        f"randomize.in_step simulates a batch as one flat sensor and runs "
        f"on one device; this run has {devices} devices in {processes} "
        "processes: set num_devices=1 (or train with in_step=False)")
