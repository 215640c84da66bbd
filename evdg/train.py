"""Joint-distribution training: the train state, the jitted step, the loop.

One example's path (architecture.md): padded events [B, L, N] -> stacked
histograms (in jit) -> augmentation (in jit, one transform per sequence) ->
recurrent detector over the L steps with the carried per-row state -> YOLOX
loss (SimOTA) on every labelled step (+ the H2 regulariser for SSMS) ->
gradients -> clip by value -> Adam.

Data parallelism: a 1-D `Mesh` over `jax.devices()`; the batch axis (and
the per-row recurrent state) is sharded, parameters and optimiser state are
replicated; XLA inserts the gradient all-reduce. BatchNorm statistics are
computed over the global batch (SyncBN, as RVT trains with DDP).
"""

from __future__ import annotations

import functools
import json
import math
import pathlib
import time
from typing import Any, Sequence

from absl import logging
import flax
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
import tqdm

from data_pipeline import generate
from data_pipeline import layout
from data_pipeline import reader
from evdg import augment as augment_lib
from evdg import boxes as boxes_lib
from evdg import checkpoint as ckpt_lib
from evdg import config_check
from evdg import evaluate
from evdg import input_pipeline
from evdg import losses
from evdg import metrics_log
from evdg import model_input
from evdg import optim
from evdg import sensors
from evdg import sharding
from evdg.models import detector
from evdg.models import h2 as h2_lib


@flax.struct.dataclass
class TrainState:
  """Everything a resumed run needs besides the data-sampler position.

  Attributes:
    step: int32 scalar, optimiser steps taken.
    params, batch_stats: Flax variable collections.
    opt_state: optax state.
    rng: PRNG key (raw uint32 [2]) of the run; per-step keys fold in `step`.
    rnn: recurrent state per batch row (stream rows carry it across steps).
  """
  step: jax.Array
  params: Any
  batch_stats: Any
  opt_state: Any
  rng: jax.Array
  rnn: Any


def build_model(model_config: ml_collections.ConfigDict):
  """The recurrent detector of a model config block (see evdg.models)."""
  return detector.from_config(model_config)


def uses_s5(model_config) -> bool:
  return model_config.backbone.temporal == "s5"


def create_train_state(config, model, tx, rng, height, width) -> TrainState:
  """Initialises parameters (one L=1 step), optimiser and row states."""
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
      # Distinct buffers per leaf: the state is donated to the step, and an
      # initial state may share one zeros array between leaves (LSTM h, c).
      rnn=jax.tree.map(lambda a: jnp.array(a, copy=True),
                       model.initial_state(b, height, width)))


def make_train_step(config, model, tx, schedule, height, width):
  """Builds the pure train step `(state, batch) -> (state, metrics)`."""
  dc, lc = config.data, config.loss
  grids, strides = (jnp.asarray(a) for a in model.anchor_grids(height,
                                                               width))
  aug_random = augment_lib.AugmentConfig.from_dict(
      config.augment.random.to_dict())
  aug_stream = augment_lib.AugmentConfig.from_dict(
      config.augment.stream.to_dict())
  use_h2 = lc.h2_weight > 0 and uses_s5(config.model)

  def step_fn(state: TrainState, batch):
    seq_len = batch["window_us"].shape[1]
    x = model_input.event_histograms(batch, height=height, width=width,
                         n_bins=dc.n_bins, clip=dc.clip, binning=dc.binning)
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
    x = jnp.swapaxes(x, 0, 1)  # [L, B, H, W, C]
    reset = model_input.reset_mask(batch["reset"], seq_len)
    # Frames of all L steps and B rows enter the loss: [L*B, M, ...].
    gt = boxes_lib.xywh_to_cxcywh(jnp.swapaxes(boxes, 0, 1)).reshape(
        (-1,) + boxes.shape[2:])
    gt_labels = jnp.swapaxes(batch["labels"], 0, 1).reshape(
        (-1, boxes.shape[2]))
    gt_valid = jnp.swapaxes(box_valid, 0, 1).reshape((-1, boxes.shape[2]))

    def loss_fn(params):
      (out, new_rnn), mutated = model.apply(
          {"params": params, "batch_stats": state.batch_stats}, x, state.rnn,
          reset, train=True, mutable=["batch_stats"])
      raw = out.reshape((-1,) + out.shape[2:])
      terms = losses.yolox_loss(raw, grids, strides, gt, gt_labels, gt_valid)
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
    metrics = {f"train/{k}": v for k, v in terms.items()}
    metrics["train/lr"] = schedule(state.step)
    metrics["train/l2_grads"] = optax.tree.norm(grads)
    metrics["train/l2_params"] = optax.tree.norm(params)
    new_state = state.replace(
        step=state.step + 1, params=params, batch_stats=new_bs,
        opt_state=opt_state,
        # Truncated backprop: the carried state enters the next step as data.
        rnn=jax.lax.stop_gradient(new_rnn))
    return new_state, metrics

  return step_fn


def jit_train_step(step_fn, mesh, state_sharding):
  """jit with donated state, batch sharded over the mesh."""
  return jax.jit(step_fn, in_shardings=(state_sharding,
                                        sharding.batch_sharded(mesh)),
                 out_shardings=(state_sharding, sharding.replicated(mesh)),
                 donate_argnums=(0,))


def state_shardings(state: TrainState, mesh):
  """Replicated everything, except the per-row recurrent state (batch)."""
  rep, bat = sharding.replicated(mesh), sharding.batch_sharded(mesh)
  s = jax.tree.map(lambda _: rep, state)
  return s.replace(rnn=jax.tree.map(lambda _: bat, state.rnn))


class NonFiniteLossError(RuntimeError):
  """Training produced a non-finite loss; the last good checkpoint stays."""


# ---------------------------------------------------------------------------
# Data.


def is_real_data(config) -> bool:
  return config.data.source == "npz"


def eval_config_names(config) -> list[str]:
  """Configurations evaluated at the end: `eval.configs` ('all' or a list).

  For real data (`data.source='npz'`) these are the recording sources of
  the mixture (e.g. ['gen1']).
  """
  if is_real_data(config):
    return list(mixture_of(config)[0])
  return sensors.parse_names(config.eval.configs)


def open_source(config, split: str, names: Sequence[str], data_dir: str):
  """A FrameSource of one split: the built synthetic dataset, or converted
  real recordings (`data.source='npz'`: `<data.npz_dir>/<split>/*.npz` as
  written by `python -m data_pipeline.prophesee`).

  `data.train_sequences` ('' = all; e.g. '0' or '0-3') restricts the
  training split to those sequence positions (the overfit check trains and
  evaluates on one sequence)."""
  src = _open_source(config, split, names, data_dir)
  positions = input_pipeline.parse_positions(
      config.data.get("train_sequences", ""))
  if split == "train" and positions:
    src = input_pipeline.SubsetSource(src, positions)
  return src


def _open_source(config, split, names, data_dir):
  if not is_real_data(config):
    return reader.FrameSource(config.data.preset, split, names, data_dir)
  from data_pipeline import prophesee  # pylint: disable=g-import-not-at-top
  root = pathlib.Path(config.data.npz_dir)
  sub = {"validation": ("validation", "val")}.get(split, (split,))
  files = sorted(f for s in sub for f in (root / s).glob("*.npz"))
  if not files:
    raise FileNotFoundError(
        f"no converted sequences in {root}/{'|'.join(sub)}/*.npz; convert "
        "recordings with python -m data_pipeline.prophesee --src ... "
        f"--out {root} --dataset gen1|gen4")
  examples = [ex for f in files for ex in prophesee.read_sequence_npz(f)[0]]
  examples = [ex for ex in examples if ex["config"] in names]
  return input_pipeline.InMemorySource(examples)


def ensure_dataset(config, names: Sequence[str], log=print) -> str:
  """Builds the missing (preset, configuration) pairs; returns the data dir.

  The default run trains on the built-in `small` preset and builds it
  first if needed (a killed build resumes where it stopped).
  """
  data_dir = config.data.data_dir or layout.default_data_dir()
  if is_real_data(config):
    return data_dir
  missing = [n for n in dict.fromkeys(names)
             if not layout.is_built(config.data.preset, n, data_dir)]
  if missing:
    if not config.data.build_if_missing:
      raise reader.DatasetNotBuiltError(
          f"dataset {config.data.preset!r} lacks {missing}; build it with "
          f"{layout.build_command(config.data.preset, missing)}")
    log(f"Building dataset {config.data.preset!r} for {missing} in "
        f"{data_dir} ...")
    generate.run(config.data.preset, missing, data_dir,
                 progress=config.progress,
                 workers=int(config.data.get("build_workers", 1)))
  return data_dir


def mixture_of(config) -> tuple[tuple[str, ...], tuple[float, ...]]:
  return sensors.parse_mixture(config.mixture,
                               validate_names=not is_real_data(config))


# ---------------------------------------------------------------------------
# The loop.


def _meta(sampler, config_names):
  return {"sampler": sampler.state(), "mixture": list(config_names)}


def restore_or_init(config, model, tx, height, width, ckpt, sampler,
                    mesh=None):
  """A fresh state, or the latest checkpoint's (state, sampler) if any.

  With `mesh`, the state is placed on it first (`state_shardings`), so a
  checkpoint is restored straight into those shardings, each process
  reading the shards its devices hold.
  """
  state = create_train_state(config, model, tx,
                             jax.random.key_data(jax.random.key(config.seed)),
                             height, width)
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


def train_and_evaluate(config: ml_collections.ConfigDict,
                       workdir: str) -> dict[str, Any]:
  """Trains on the configured sensor mixture, then evaluates.

  Returns:
    {"final_step": int, "train": last logged metrics, "results": the
    evaluation results dict (see evdg.evaluate.write_results)}.
  """
  # The CLI validates too; callers from Python get the same one-line error
  # before anything is written.
  config_check.validate(config)
  workdir = pathlib.Path(workdir)
  workdir.mkdir(parents=True, exist_ok=True)
  log = logging.info if not config.progress else print
  metrics_log.write_config(workdir, config)
  names, weights = mixture_of(config)
  eval_names = eval_config_names(config)
  data_dir = ensure_dataset(config, list(names) + eval_names, log)
  train_src = open_source(config, "train", names, data_dir)
  first = train_src.frame(names[0], train_src.sequences(names[0])[0], 0)
  height, width = first["height"], first["width"]

  mesh = sharding.make_mesh(config.num_devices or None)
  sharding.check_batch_divisible(config.train.batch_size, mesh)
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

  model = build_model(config.model)
  tx, schedule = optim.make_optimizer(config.optim, tc.steps)
  ckpt = ckpt_lib.Checkpointer(workdir, keep=tc.keep_checkpoints)
  state, start = restore_or_init(config, model, tx, height, width, ckpt,
                                 sampler, mesh)
  writer = metrics_log.MetricsWriter(workdir)
  writer.truncate_after(start)
  shardings = state_shardings(state, mesh)
  step_fn = jit_train_step(
      make_train_step(config, model, tx, schedule, height, width), mesh,
      shardings)
  val_src = None

  def validate(st):
    nonlocal val_src
    if val_src is None:
      val_src = open_source(config, "validation", names, data_dir)
    # Process p validates configurations p, p + P, ... on its own copy of
    # the (replicated) variables; the APs are then gathered, so every
    # process gets the same val/AP as one process would.
    n_proc, me = jax.process_count(), jax.process_index()
    res = evaluate.evaluate_configs(
        model, sharding.host_local({"params": st.params,
                                    "batch_stats": st.batch_stats}),
        val_src, names[me::n_proc], eval_cfg=config.eval,
        data_cfg=config.data, height=height, width=width,
        num_classes=config.model.num_classes, log=lambda *_: 0)
    ap = [res[n]["AP"] if n in res else None for n in names]
    if n_proc > 1:
      mine = np.asarray([np.nan if a is None else a for a in ap])
      got = sharding.process_allgather_f64(mine)
      ap = [got[i % n_proc, i] for i in range(len(names))]
      ap = [None if np.isnan(a) else float(a) for a in ap]
    aps = [a for a in ap if a is not None]
    return {"val/AP": float(np.mean(aps)) if aps else 0.0}

  t_data = t_step = 0.0
  last = {}
  bar = tqdm.tqdm(total=tc.steps, initial=start, disable=not config.progress,
                  desc="train", dynamic_ncols=True)
  for step in range(start, tc.steps):
    t0 = time.perf_counter()
    _, host_batch = next(batches)
    batch = sharding.shard_batch(host_batch, mesh, tc.batch_size)
    t1 = time.perf_counter()
    state, metrics = step_fn(state, batch)
    loss = float(metrics["train/total_loss"])  # syncs: the step's real time
    t2 = time.perf_counter()
    if step > start:  # the first step includes compilation
      t_data += t1 - t0
      t_step += t2 - t1
    if not math.isfinite(loss):
      bar.close()
      raise NonFiniteLossError(
          f"non-finite loss {loss} at step {step}; stopping. The last good "
          f"checkpoint is step {ckpt.latest_step()} in {ckpt.directory}.")
    done = step + 1
    if done % tc.log_every == 0 or done == tc.steps:
      last = {k: float(v) for k, v in jax.device_get(metrics).items()}
      if t_step > 0:
        last["perf/data_fraction"] = t_data / (t_data + t_step)
        last["perf/frames_per_s"] = (
            (done - start - 1) * tc.batch_size * tc.seq_len / (t_data + t_step))
      writer.write(done, last)
      bar.set_postfix(loss=f"{last['train/loss']:.3f}",
                      lr=f"{last['train/lr']:.2e}")
    bar.update(1)
    val = None
    if tc.eval_every and (done % tc.eval_every == 0 or done == tc.steps):
      val = validate(state)
      writer.write(done, val)
    if val is not None or done % tc.checkpoint_every == 0 or (
        done == tc.steps):
      ckpt.save(done, state, _meta(sampler, names), metrics=val)
  bar.close()
  if not config.eval.at_end:
    ckpt.close()
    return {"final_step": tc.steps, "train": last, "results": None}

  # Every process evaluates on its own copy of the variables (the restore
  # of a `best` step needs them all); process 0 writes the results.
  variables = sharding.host_local(_eval_variables(config, ckpt, state))
  split = config.eval.get("split", "test")
  test_src = open_source(config, split, eval_names, data_dir)
  log(f"Evaluating ({config.eval.checkpoint} checkpoint) on the {split} "
      f"split of {len(eval_names)} configurations:")
  per_config = evaluate.evaluate_configs(
      model, variables, test_src, eval_names, eval_cfg=config.eval,
      data_cfg=config.data, height=height, width=width,
      num_classes=config.model.num_classes, log=log)
  if jax.process_index() != 0:
    ckpt.close()
    return {"final_step": tc.steps, "train": last, "results": None}
  results = evaluate.write_results(workdir, per_config, {
      "name": config.name, "checkpoint": config.eval.checkpoint,
      "preset": config.data.preset, "height": height, "width": width,
      "train_mixture": list(names), "steps": tc.steps, "split": split},
      matches=per_config.matches)  # the study's bootstrap reads these
  log(evaluate.results_markdown({config.name: results}, config.name))
  ckpt.close()
  return {"final_step": tc.steps, "train": last, "results": results}


def _eval_variables(config, ckpt, state):
  """Variables of the checkpoint chosen by `eval.checkpoint`."""
  which = config.eval.checkpoint
  if which in ("last", "latest"):
    chosen = state
  else:
    chosen, _ = ckpt.restore(ckpt.resolve(which), state)
  return {"params": chosen.params, "batch_stats": chosen.batch_stats}


def load_config(workdir) -> ml_collections.ConfigDict:
  """The resolved config a run wrote to `<workdir>/config.json`."""
  path = pathlib.Path(workdir) / "config.json"
  if not path.exists():
    raise FileNotFoundError(f"{path} not found: is {workdir} a training "
                            "workdir of python -m evdg.main?")
  return ml_collections.ConfigDict(json.loads(path.read_text()))


def load_trained(workdir, which: str = "best"):
  """Restores a trained model for evaluation.

  Args:
    workdir: a training workdir.
    which: "best" (validation AP), "last" or a step number.
  Returns:
    (config, model, variables, step, (height, width)).
  """
  config = load_config(workdir)
  names, _ = mixture_of(config)
  data_dir = config.data.data_dir or layout.default_data_dir()
  src = open_source(config, "train", names[:1], data_dir)
  f = src.frame(names[0], src.sequences(names[0])[0], 0)
  height, width = f["height"], f["width"]
  model = build_model(config.model)
  tx, _ = optim.make_optimizer(config.optim, config.train.steps)
  ckpt = ckpt_lib.Checkpointer(workdir, keep=config.train.keep_checkpoints)
  step = ckpt.resolve(which)
  abstract = jax.eval_shape(lambda: create_train_state(
      config, model, tx, jax.random.key_data(jax.random.key(0)), height,
      width))
  state, _ = ckpt.restore(step, abstract)
  ckpt.close()
  return (config, model, {"params": state.params,
                          "batch_stats": state.batch_stats}, step,
          (height, width))
