"""Joint-distribution training: the loop around the step.

Data. The trainer is handed a dataset (`input_pipeline.Dataset`: its frame
size and a `FrameSource` per split) and knows nothing of where it comes
from; `python -m evdg.main` picks it from `config.data.source`
(`data_pipeline.sources`) and builds it first if needed. Tests train on an
in-memory dataset.

The host never waits for a step to finish except when it logs, validates
or saves: the loss of each step is kept on the device and checked for
non-finite values at those points (before anything is written). The step
itself is `evdg.training.step`.
"""

from __future__ import annotations

import dataclasses
import math
import pathlib
import time
from typing import Any, Callable

from absl import logging
import jax
import ml_collections
import numpy as np
import tqdm

from evdg.core import errors
from evdg.core import sensors
from evdg.core import workdir_lock
from evdg.data import input_pipeline
from evdg.evaluation import results as results_lib
from evdg.evaluation import streaming as evaluation
from evdg.events import sim_histogram
from evdg.models import detector
from evdg.training import checkpoint as ckpt_lib
from evdg.training import codesign
from evdg.training import codesign_config
from evdg.training import config_check
from evdg.training import metrics_log
from evdg.training import optim
from evdg.training import peers
from evdg.training import sharding
from evdg.training import state as train_state_lib
from evdg.training import step as step_lib


class NonFiniteLossError(errors.EvdgError, RuntimeError):
  """Training produced a non-finite loss or gradient; the last good
  checkpoint stays."""


def mixture_of(config, sensor_names: bool = True
               ) -> tuple[tuple[str, ...], tuple[float, ...]]:
  """(names, normalised weights) of the training mixture; with
  `sensor_names=False` (recordings) the names are not sensor
  configurations and are not checked against `evdg.core.sensors`."""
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
  if codesign_config.enabled(config):
    state = state.replace(sensor=codesign.init_state(config.codesign))
  if mesh is not None:
    state = sharding.put_global(state, step_lib.state_shardings(state, mesh))
  # The newest readable step; damaged newer ones are set aside with a
  # warning (evdg.training.checkpoint), none readable raises CheckpointError.
  found = ckpt.restore_latest(state)
  if found is None:
    return state, 0
  step, state, meta = found
  sampler.restore(meta["sampler"])
  return state, int(step)


class _LossCheck:
  """The losses and gradient norms of the steps since the last check, still
  on the device, with the sequences each step trained on.

  Reading a loss back waits for its step; collecting them and reading them
  all at a log or save point lets the host prepare the next batches while
  the device computes.
  """

  def __init__(self, optim_config):
    self.optim = optim_config
    self.pending: list[tuple[int, Any, list[str]]] = []

  def add(self, step: int, metrics: dict, sequences: list[str]) -> None:
    """Step `step` (1-based: the update that made state step `step`)
    trained on `sequences` and gave `metrics`."""
    self.pending.append((step, (metrics["train/total_loss"],
                                metrics.get("train/l2_grads")), sequences))

  def check(self, ckpt: ckpt_lib.Checkpointer) -> None:
    """Raises NonFiniteLossError for the first step whose loss or gradient
    is not finite."""
    values = jax.device_get([v for _, v, _ in self.pending])
    for (step, _, seqs), (loss, grads) in zip(self.pending, values):
      bad = [f"{name} {float(v)}" for name, v in (("loss", loss),
                                                   ("gradient norm", grads))
             if v is not None and not math.isfinite(float(v))]
      if bad:
        last = ckpt.latest_step()
        lr = float(self.optim.lr)
        clip = self.optim.get("clip_value", 0.0)
        shown = ", ".join(seqs[:8]) + (", ..." if len(seqs) > 8 else "")
        kept = (f"the last checkpoint, step {last} in {ckpt.directory}, is "
                "from before it and stays" if last is not None else
                "no checkpoint was saved yet")
        raise NonFiniteLossError(
            f"non-finite {' and '.join(bad)} at training step {step} "
            f"(batch: {shown}); stopping before anything of it is "
            f"written: {kept}. Lower the learning rate (optim.lr={lr:g}, "
            f"e.g. --config.optim.lr={lr / 10:g}) or the gradient clip "
            f"(optim.clip_value={clip:g}) and rerun to resume")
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
  watch: peers.PeerWatch
  # The in-step simulation (`step.make_sim_fn`, `codesign.StepHooks`) for
  # a source of frames, and what runs after a step (the co-designed
  # sensor's update).
  sim_fn: Callable[..., Any] | None = None
  after_step: Callable[..., Any] | None = None
  _val_src: Any = None

  def meta(self) -> dict:
    """What a checkpoint stores beside the state: the sampler's position
    after the batches trained on (a prefetcher's producer is further on)."""
    sampler = (self.batches.consumed_state()
               if isinstance(self.batches, input_pipeline.Prefetcher)
               else self.sampler.state())
    return {"sampler": sampler, "mixture": list(self.names)}

  def loop(self, state, start: int, step_fn) -> tuple[Any, dict]:
    """Steps `start`..`train.steps`; logs, validates and saves on the way.

    Returns:
      (final state, the last logged metrics).
    """
    tc = self.config.train
    losses_seen = _LossCheck(self.config.optim)
    t_data, t_mark, last = 0.0, None, {}
    bar = tqdm.tqdm(total=tc.steps, initial=start,
                    disable=not self.config.progress, desc="train",
                    dynamic_ncols=True)
    try:
      for step in range(start, tc.steps):
        t0 = time.perf_counter()
        slots, host_batch = next(self.batches)
        batch = sharding.shard_batch(host_batch, self.mesh, tc.batch_size)
        if t_mark is not None:  # the first step includes compilation
          t_data += time.perf_counter() - t0
        if "sim" in batch:
          state, batch = self.sim_fn(state, batch)
        state, metrics = step_fn(state, batch)
        if self.after_step is not None:
          state, metrics = self.after_step(state, batch, metrics, step)
        losses_seen.add(step + 1, metrics,
                        [f"{s.config}/{s.sequence_id}@{s.start}"
                         for s in slots])
        if t_mark is None:
          # Wait for the first step once: timing starts after the compile.
          jax.block_until_ready(metrics["train/total_loss"])
          t_mark = time.perf_counter()
        done = step + 1
        self.watch.note_step(done)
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
    """val/AP: the mean AP over the mixture's configurations (validation),
    and val/AP/<name> per configuration when there are several."""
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
    per_config = {f"val/AP/{n}": a for n, a in zip(names, ap)
                  if a is not None and len(names) > 1}
    return {"val/AP": float(np.mean(aps)) if aps else 0.0, **per_config}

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
        "split": split, "score": evaluation.score_of(c.eval),
        "eval_frames": per_config.frames,
        "eval_seconds": {"predict": round(per_config.predict_s, 3),
                         "score": round(per_config.score_s, 3)}},
        matches=per_config.matches)  # the study's bootstrap reads these
    self.log(f"Evaluated {per_config.frames} frames in "
             f"{per_config.predict_s + per_config.score_s:.1f} s "
             f"({per_config.frames_per_s:.0f} frames/s; model "
             f"{per_config.predict_s:.1f} s, COCO {per_config.score_s:.1f} s)")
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
    evaluation results dict (see evdg.evaluation.results.write_results)}.
  """
  # The CLI validates too; callers from Python get the same one-line error
  # before anything is written.
  config_check.validate(config, sensor_names=data.names_are_sensors)
  workdir = pathlib.Path(workdir)
  workdir.mkdir(parents=True, exist_ok=True)
  # One writer per workdir; a multi-process job's processes share it, and
  # process 0 holds it for them.
  owner = jax.process_index() == 0
  if owner:
    workdir_lock.acquire(workdir, "training")
  watch = peers.PeerWatch(
      workdir / "checkpoints",
      timeout_s=config.train.get("peer_timeout_s", peers.TIMEOUT_S)).start()
  try:
    res = _train_and_evaluate(config, workdir, data, watch)
  except BaseException as e:
    # A collective that failed because a peer died raises here first: the
    # watch then names that peer (and ends the process) instead.
    watch.await_verdict()
    watch.finish(error=e)
    raise
  finally:
    if owner:
      workdir_lock.release(workdir)
  watch.finish()
  return res


def _step_hooks(config, sim_geometry):
  """(the simulation before each step for a source of frames, what runs
  after it): the rows' own settings and nothing; the co-designed setting
  and its update; (None, None) for sources of events."""
  if sim_geometry is None:
    return None, None
  if codesign_config.enabled(config):
    hooks = codesign.StepHooks(sim_geometry, config.data,
                               codesign_config.resolved(config))
    return hooks.before, hooks.after
  return step_lib.make_sim_fn(sim_geometry, config.data), None


def _train_and_evaluate(config, workdir: pathlib.Path, data,
                        watch: peers.PeerWatch):
  """`train_and_evaluate` once the config is checked and the workdir is
  this process's."""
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
  step_lib.check_in_step_devices(sim_geometry, mesh.size, jax.process_count())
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
  model = detector.from_config(config.model)
  tx, schedule = optim.make_optimizer(config.optim, tc.steps)
  ckpt = ckpt_lib.Checkpointer(workdir, keep=tc.keep_checkpoints)
  run = _Run(config=config, workdir=workdir, data=data, names=names,
             watch=watch,
             height=height, width=width, mesh=mesh, model=model, ckpt=ckpt,
             sampler=sampler, batches=batches,
             writer=metrics_log.MetricsWriter(
                 workdir, tensorboard=config.get("log", {}).get(
                     "tensorboard", False)),
             log=logging.info if not config.progress else print,
             **dict(zip(("sim_fn", "after_step"),
                        _step_hooks(config, sim_geometry))))
  try:
    state, start = restore_or_init(config, model, tx, height, width, ckpt,
                                   sampler, mesh, sim_geometry)
    run.writer.truncate_after(start)
    depth = int(tc.get("prefetch", 0))
    if depth and jax.process_count() == 1:
      # Batches are made in a thread while the device trains. Multi-process
      # runs make them in step: `agree` is a collective of its own.
      run.batches = input_pipeline.Prefetcher(batches, depth)
    step_fn = step_lib.jit_train_step(
        step_lib.make_train_step(config, model, tx, schedule, height, width), mesh,
        step_lib.state_shardings(state, mesh))
    state, last = run.loop(state, start, step_fn)
    res = run.evaluate_at_end(state) if config.eval.at_end else None
  finally:
    if isinstance(run.batches, input_pipeline.Prefetcher):
      run.batches.close()
    ckpt.close()
    run.writer.close()
  return {"final_step": tc.steps, "train": last, "results": res}
