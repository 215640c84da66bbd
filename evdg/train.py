"""Joint-distribution training: the jitted step and the loop.

One example's path (docs/architecture.md): padded events [B, L, N] ->
stacked histograms (in jit) -> augmentation (in jit, one transform per
sequence) -> recurrent detector over the L steps with the carried per-row
state -> YOLOX loss (SimOTA) on every labelled step (+ the H2 regulariser
for SSMS) -> gradients -> clip by value -> Adam.

Data. The trainer is handed a dataset (`input_pipeline.Dataset`: its frame
size and a `FrameSource` per split) and knows nothing of where it comes
from; `python -m evdg.main` picks it from `config.data.source`
(`data_pipeline.sources`) and builds it first if needed. Tests train on an
in-memory dataset.

Data parallelism: a 1-D `Mesh` over `jax.devices()`; the batch axis (and
the per-row recurrent state) is sharded, parameters and optimiser state are
replicated; XLA inserts the gradient all-reduce. BatchNorm statistics are
computed over the global batch (SyncBN, as RVT trains with DDP).

The host never waits for a step to finish except when it logs, validates
or saves: the loss of each step is kept on the device and checked for
non-finite values at those points (before anything is written).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import pathlib
import time
from typing import Any, Callable

from absl import logging
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
import tqdm

from evdg import augment as augment_lib
from evdg import boxes as boxes_lib
from evdg import checkpoint as ckpt_lib
from evdg import config_check
from evdg import errors
from evdg import evaluation
from evdg import input_pipeline
from evdg import losses
from evdg import metrics_log
from evdg import model_input
from evdg import optim
from evdg import precision
from evdg import results as results_lib
from evdg import runtime
from evdg import sensors
from evdg import sharding
from evdg import train_state as train_state_lib
from evdg.events import sim_histogram
from evdg.models import h2 as h2_lib


def make_train_step(config, model, tx, schedule, height, width):
  """Builds the pure train step `(state, batch) -> (state, metrics)`."""
  dc, lc = config.data, config.loss
  grids, strides = (jnp.asarray(a) for a in model.anchor_grids(height,
                                                               width))
  aug_random = augment_lib.AugmentConfig.from_dict(
      config.augment.random.to_dict())
  aug_stream = augment_lib.AugmentConfig.from_dict(
      config.augment.stream.to_dict())
  use_h2 = lc.h2_weight > 0 and train_state_lib.uses_s5(config.model)
  # Mixed precision (evdg.precision): float32 masters, the detector run on
  # a copy of the parameters and input in the compute dtype.
  compute = precision.compute_dtype(config.train.get("compute_dtype",
                                                     "float32"))
  decay = train_state_lib.ema_decay(config)

  def step_fn(state: train_state_lib.TrainState, batch):
    seq_len = batch["window_us"].shape[1]
    # The counts stay uint8 through the augmentation (a gather and a mask,
    # exact in any dtype): a quarter of the bytes to move.
    x = model_input.event_histograms(batch, height=height, width=width,
                                     n_bins=dc.n_bins, clip=dc.clip,
                                     binning=dc.binning, dtype=None)
    boxes, box_valid = batch["boxes"], batch["box_valid"]
    if aug_random.enabled:
      # One transform per row, drawn from the row's sequence seed: stream
      # rows keep theirs for the whole sequence (the seed is fixed when the
      # sequence starts), random rows get a fresh one. Stream rows use RVT's
      # stream recipe (zoom-out only), random rows the random-access one.
      def augment_row(seed, is_stream, h, b, v):
        k = jax.random.fold_in(state.rng, seed)
        p_rand = augment_lib.sample_params(k, b, v, height, width, aug_random)
        p_strm = augment_lib.sample_params(k, b, v, height, width, aug_stream)
        params = jax.tree.map(lambda a, c: jnp.where(is_stream, c, a),
                              p_rand, p_strm)
        return augment_lib.apply_params(h, b, v, params,
                                        aug_random.min_box_size)
      x, boxes, box_valid = jax.vmap(augment_row)(
          batch["aug_seed"], batch["stream_row"], x, boxes, box_valid)
    x = jnp.swapaxes(x, 0, 1).astype(compute)  # [L, B, H, W, C]
    reset = model_input.reset_mask(batch["reset"], seq_len)
    # Frames of all L steps and B rows enter the loss: [L*B, M, ...].
    gt = boxes_lib.xywh_to_cxcywh(jnp.swapaxes(boxes, 0, 1)).reshape(
        (-1,) + boxes.shape[2:])
    gt_labels = jnp.swapaxes(batch["labels"], 0, 1).reshape(
        (-1, boxes.shape[2]))
    gt_valid = jnp.swapaxes(box_valid, 0, 1).reshape((-1, boxes.shape[2]))

    def loss_fn(params):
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

    grads, (terms, new_rnn, new_bs) = jax.grad(loss_fn, has_aux=True)(
        state.params)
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
  """The jitted in-step simulation `(sim states, batch) -> (sim states,
  batch with histograms)` for a source of frames (`randomize.in_step`).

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

  def run(states, batch):
    hist, states = sim(states, batch["sim"], batch["reset"])
    batch = {k: v for k, v in batch.items() if k != "sim"}
    batch["histograms"] = hist
    return states, batch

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


class NonFiniteLossError(RuntimeError):
  """Training produced a non-finite loss; the last good checkpoint stays."""


def mixture_of(config, sensor_names: bool = True
               ) -> tuple[tuple[str, ...], tuple[float, ...]]:
  """(names, normalised weights) of the training mixture; with
  `sensor_names=False` (recordings) the names are not sensor
  configurations and are not checked against `evdg.sensors`."""
  return sensors.parse_mixture(config.mixture, validate_names=sensor_names)


def restore_or_init(config, model, tx, height, width, ckpt, sampler,
                    mesh=None, sim_geometry=None):
  """A fresh state, or the latest checkpoint's (state, sampler) if any.

  With `mesh`, the state is placed on it first (`state_shardings`), so a
  checkpoint is restored straight into those shardings, each process
  reading the shards its devices hold. With `sim_geometry` the state
  holds the rows' simulator states (`state.sim`, blank until a row's
  first sequence starts).
  """
  state = train_state_lib.create_train_state(
      config, model, tx, jax.random.key_data(jax.random.key(config.seed)),
      height, width)
  if sim_geometry is not None:
    g = sim_geometry
    state = state.replace(sim=sim_histogram.blank_states(
        config.train.batch_size, sensor_height=g.sensor_height,
        sensor_width=g.sensor_width, scale=g.scale))
  if mesh is not None:
    state = sharding.put_global(state, state_shardings(state, mesh))
  # The newest readable step; damaged newer ones are set aside with a
  # warning (evdg.checkpoint), none readable raises CheckpointError.
  found = ckpt.restore_latest(state)
  if found is None:
    return state, 0
  step, state, meta = found
  sampler.restore(meta["sampler"])
  return state, int(step)


class _LossCheck:
  """The losses of the steps since the last check, still on the device.

  Reading a loss back waits for its step; collecting them and reading them
  all at a log or save point lets the host prepare the next batches while
  the device computes.
  """

  def __init__(self):
    self.pending: list[tuple[int, jax.Array]] = []

  def add(self, step: int, loss: jax.Array) -> None:
    self.pending.append((step, loss))

  def check(self, ckpt: ckpt_lib.Checkpointer) -> None:
    """Raises NonFiniteLossError for the first non-finite pending loss."""
    values = jax.device_get([loss for _, loss in self.pending])
    for (step, _), v in zip(self.pending, values):
      if not math.isfinite(float(v)):
        raise NonFiniteLossError(
            f"non-finite loss {float(v)} at step {step}; stopping. The last "
            f"good checkpoint is step {ckpt.latest_step()} in "
            f"{ckpt.directory}.")
    self.pending = []


@dataclasses.dataclass
class _Run:
  """One training run's pieces, set up by `train_and_evaluate`."""
  config: ml_collections.ConfigDict
  workdir: pathlib.Path
  data: input_pipeline.Dataset
  names: tuple[str, ...]
  height: int
  width: int
  mesh: Any
  model: Any
  ckpt: ckpt_lib.Checkpointer
  sampler: input_pipeline.MixtureSampler
  batches: input_pipeline.BatchIterator
  writer: metrics_log.MetricsWriter
  log: Callable[..., Any]
  # The in-step simulation (`make_sim_fn`) for a source of frames.
  sim_fn: Callable[..., Any] | None = None
  _val_src: Any = None

  def meta(self) -> dict:
    """What a checkpoint stores beside the state."""
    return {"sampler": self.sampler.state(), "mixture": list(self.names)}

  def loop(self, state, start: int, step_fn) -> tuple[Any, dict]:
    """Steps `start`..`train.steps`; logs, validates and saves on the way.

    Returns:
      (final state, the last logged metrics).
    """
    tc = self.config.train
    losses_seen = _LossCheck()
    t_data, t_mark, last = 0.0, None, {}
    bar = tqdm.tqdm(total=tc.steps, initial=start,
                    disable=not self.config.progress, desc="train",
                    dynamic_ncols=True)
    try:
      for step in range(start, tc.steps):
        t0 = time.perf_counter()
        _, host_batch = next(self.batches)
        batch = sharding.shard_batch(host_batch, self.mesh, tc.batch_size)
        if t_mark is not None:  # the first step includes compilation
          t_data += time.perf_counter() - t0
        if "sim" in batch:
          sim, batch = self.sim_fn(state.sim, batch)
          state = state.replace(sim=sim)
        state, metrics = step_fn(state, batch)
        losses_seen.add(step, metrics["train/total_loss"])
        if t_mark is None:
          # Wait for the first step once: timing starts after the compile.
          jax.block_until_ready(metrics["train/total_loss"])
          t_mark = time.perf_counter()
        done = step + 1
        log_now = done % tc.log_every == 0 or done == tc.steps
        val_now = bool(tc.eval_every) and (done % tc.eval_every == 0
                                           or done == tc.steps)
        save_now = (val_now or done % tc.checkpoint_every == 0
                    or done == tc.steps)
        if log_now or save_now:
          losses_seen.check(self.ckpt)  # nothing non-finite is written
        if log_now:
          last = {k: float(v) for k, v in jax.device_get(metrics).items()}
          wall = time.perf_counter() - t_mark
          if done - start > 1 and wall > 0:
            last["perf/data_fraction"] = t_data / wall
            last["perf/frames_per_s"] = (
                (done - start - 1) * tc.batch_size * tc.seq_len / wall)
          self.writer.write(done, last)
          bar.set_postfix(loss=f"{last['train/loss']:.3f}",
                          lr=f"{last['train/lr']:.2e}")
        bar.update(1)
        val = None
        if val_now:
          val = self.validate(state)
          self.writer.write(done, val)
        if save_now:
          self.ckpt.save(done, state, self.meta(), metrics=val)
    finally:
      bar.close()
    return state, last

  def validate(self, state) -> dict[str, float]:
    """val/AP: the mean AP over the mixture's configurations (validation)."""
    # A dataset may validate a mixture name on others ("randomized" draws
    # have no validation split: it is validated on S_train).
    names = tuple(getattr(self.data, "validation_names",
                          lambda n: n)(self.names))
    if self._val_src is None:
      self._val_src = self.data.split("validation", names)
    # Process p validates configurations p, p + P, ... on its own copy of
    # the (replicated) variables; the APs are then gathered, so every
    # process gets the same val/AP as one process would.
    n_proc, me = jax.process_count(), jax.process_index()
    c = self.config
    res = evaluation.evaluate_configs(
        self.model, sharding.host_local({
            "params": train_state_lib.eval_params(state),
            "batch_stats": state.batch_stats}),
        self._val_src, names[me::n_proc], eval_cfg=c.eval,
        data_cfg=c.data, height=self.height, width=self.width,
        num_classes=c.model.num_classes, log=lambda *_: 0)
    ap = [res[n]["AP"] if n in res else None for n in names]
    if n_proc > 1:
      mine = np.asarray([np.nan if a is None else a for a in ap])
      got = sharding.process_allgather_f64(mine)
      ap = [got[i % n_proc, i] for i in range(len(names))]
      ap = [None if np.isnan(a) else float(a) for a in ap]
    aps = [a for a in ap if a is not None]
    return {"val/AP": float(np.mean(aps)) if aps else 0.0}

  def evaluate_at_end(self, state) -> dict | None:
    """The final evaluation on `eval.split` of the evaluated configurations;
    writes the results (process 0) and returns them (None elsewhere)."""
    c = self.config
    # Every process evaluates on its own copy of the variables (the restore
    # of a `best` step needs them all); process 0 writes the results.
    variables = sharding.host_local(self._eval_variables(state))
    split = c.eval.get("split", "test")
    names = evaluation.config_names(c, self.data.names_are_sensors)
    source = input_pipeline.open_split(self.data, split, names,
                                       c.data.get("train_sequences", ""))
    self.log(f"Evaluating ({c.eval.checkpoint} checkpoint) on the {split} "
             f"split of {len(names)} configurations:")
    per_config = evaluation.evaluate_configs(
        self.model, variables, source, names, eval_cfg=c.eval,
        data_cfg=c.data, height=self.height, width=self.width,
        num_classes=c.model.num_classes, log=self.log)
    if jax.process_index() != 0:
      return None
    res = results_lib.write_results(self.workdir, per_config, {
        "name": c.name, "checkpoint": c.eval.checkpoint,
        # The step evaluated: what later evaluations (evdg.evaluate,
        # experiments.frequency) compare to reuse or extend this file.
        "step": int(self.eval_step),
        "preset": c.data.preset, "height": self.height, "width": self.width,
        "train_mixture": list(self.names), "steps": c.train.steps,
        "split": split, "score": evaluation.score_of(c.eval)},
        matches=per_config.matches)  # the study's bootstrap reads these
    self.log(results_lib.results_markdown({c.name: res}, c.name))
    return res

  def _eval_variables(self, state):
    """Variables of the checkpoint chosen by `eval.checkpoint`; records its
    step in `self.eval_step`."""
    which = self.config.eval.checkpoint
    if which in ("last", "latest"):
      chosen = state
      self.eval_step = int(state.step)
    else:
      self.eval_step = self.ckpt.resolve(which)
      chosen, _ = self.ckpt.restore(self.eval_step, state)
    return {"params": train_state_lib.eval_params(chosen),
            "batch_stats": chosen.batch_stats}


def train_and_evaluate(config: ml_collections.ConfigDict, workdir: str,
                       data: input_pipeline.Dataset) -> dict[str, Any]:
  """Trains on the configured sensor mixture, then evaluates.

  Args:
    config: a training config (configs/*.py).
    workdir: where config.json, metrics.jsonl, checkpoints/ and the results
      go; a workdir with checkpoints is resumed.
    data: the dataset to train and evaluate on, every configuration of the
      mixture and of the evaluation present (`data_pipeline.sources` for
      the built-in sources, `input_pipeline.InMemoryDataset` in tests).

  Returns:
    {"final_step": int, "train": last logged metrics, "results": the
    evaluation results dict (see evdg.results.write_results)}.
  """
  # The CLI validates too; callers from Python get the same one-line error
  # before anything is written.
  config_check.validate(config, sensor_names=data.names_are_sensors)
  workdir = pathlib.Path(workdir)
  workdir.mkdir(parents=True, exist_ok=True)
  names, weights = mixture_of(config, data.names_are_sensors)
  height, width = data.frame_size()
  # The input size is saved with the config: a restore needs no dataset.
  metrics_log.write_config(workdir,
                           ckpt_lib.with_input_size(config, height, width))
  train_src = input_pipeline.open_split(data, "train", names,
                                        config.data.get("train_sequences",
                                                        ""))
  mesh = sharding.make_mesh(config.num_devices or None)
  sharding.check_batch_divisible(config.train.batch_size, mesh)
  # A source of frames (in-step simulation) says what its sensor is.
  sim_geometry = getattr(train_src, "sim_geometry", None)
  check_in_step_devices(sim_geometry, mesh.size, jax.process_count())
  tc = config.train
  sampler = input_pipeline.MixtureSampler(
      train_src, names, weights, tc.batch_size, tc.seq_len, tc.sampling,
      seed=config.seed)
  # Every process draws the whole batch's slots, loads only its own rows,
  # and agrees with the others on the padded event count.
  batches = input_pipeline.BatchIterator(
      train_src, sampler, config.data.max_boxes, config.data.min_events,
      rows=sharding.process_rows(tc.batch_size, mesh),
      agree=sharding.process_max if jax.process_count() > 1 else None)
  model = train_state_lib.build_model(config.model)
  tx, schedule = optim.make_optimizer(config.optim, tc.steps)
  ckpt = ckpt_lib.Checkpointer(workdir, keep=tc.keep_checkpoints)
  run = _Run(config=config, workdir=workdir, data=data, names=names,
             height=height, width=width, mesh=mesh, model=model, ckpt=ckpt,
             sampler=sampler, batches=batches,
             writer=metrics_log.MetricsWriter(workdir),
             log=logging.info if not config.progress else print,
             sim_fn=(make_sim_fn(sim_geometry, config.data)
                     if sim_geometry is not None else None))
  try:
    state, start = restore_or_init(config, model, tx, height, width, ckpt,
                                   sampler, mesh, sim_geometry)
    run.writer.truncate_after(start)
    step_fn = jit_train_step(
        make_train_step(config, model, tx, schedule, height, width), mesh,
        state_shardings(state, mesh))
    state, last = run.loop(state, start, step_fn)
    res = run.evaluate_at_end(state) if config.eval.at_end else None
  finally:
    ckpt.close()
  return {"final_step": tc.steps, "train": last, "results": res}
