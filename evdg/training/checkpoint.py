"""Checkpoints with orbax: the train state plus the data-stream position.

Layout: `<workdir>/checkpoints/<step>/{state, meta}` (orbax
`CheckpointManager`, V0 API). `state` holds the train state packed into one
flat array per dtype (`evdg.training.checkpoint_packing`; orbax's cost is per
array, ~6 ms each on a 2-core CPU), `meta` the packing's layout with the rest;
checkpoints of one array per leaf (older runs) still restore. Preservation keeps
the last `keep` checkpoints and the best one by validation AP; `best.json`
beside them names the best step so evaluation can load it without re-ranking.

A resumed run restores the state (params, batch stats, optimiser state, step,
RNG, recurrent stream states) and `meta` (the data sampler's position), so it
continues the same sample stream and ends with the same numbers as an
uninterrupted run.

Damaged checkpoints. A kill during a save, a full disk or a copied-over
workdir can leave the newest step unreadable (a truncated array file, a
missing `manifest.ocdbt`) or, worse, readable with wrong bytes. Every save
therefore stores a CRC-32 of the state's bytes in `meta`, and every restore
checks it. `restore_latest` walks the steps newest first: the first one that
restores and verifies is used, each newer bad one is moved aside to
`<step>.unreadable` (kept for inspection, invisible to orbax) with a
one-line warning, and only when no step is readable does it raise
`CheckpointError`, changing nothing.

Restoring a trained model. `load_trained(workdir, which)` rebuilds the
model and the state's structure from `<workdir>/config.json` (the resolved
config the run wrote, with the input size it trained at as `data.height`
and `data.width`) and restores the chosen step; it needs no dataset.

Several processes (multi-host training). Every process calls `save` and the
restores with the same arguments: orbax writes each array shard once (the
replicated leaves from the primary host, process 0) and coordinates the
commit, so `<workdir>` must be one shared filesystem for all processes.
Files of evdg's own (`best.json`, setting damaged steps aside) are written by
process 0 alone, and the others wait for it at a barrier. The CRC-32 needs
every byte on one host, so a multi-process save stores none and its restore
is unverified (orbax's own checks still apply).
"""

from __future__ import annotations

import copy
import json
import os
import pathlib
import shutil
from typing import Any
import zlib

from absl import logging
import jax
import ml_collections
import numpy as np
import orbax.checkpoint as ocp
from orbax.checkpoint import multihost
from orbax.checkpoint.checkpoint_managers import preservation_policy as pp

from evdg.core import errors
from evdg.core import storage
from evdg.models import detector
from evdg.training import checkpoint_packing as packing
from evdg.training import optim
from evdg.training import state as train_state_lib

CheckpointError = errors.CheckpointError

# The key of `meta` that holds the state's checksum; stripped on restore.
_VERIFY_KEY = "_verify"
# The key of `meta` that holds the packed state's layout (evdg.
# checkpoint_packing); absent in checkpoints of one array per leaf.
_PACKING_KEY = "_packing"
UNREADABLE_SUFFIX = ".unreadable"


def state_checksum(state: Any) -> dict | None:
  """CRC-32 over the dtypes, shapes and bytes of a pytree's leaves.

  Returns:
    {"crc32": int, "leaves": int}, or None when the leaves cannot be read
    on this host (arrays spread over several processes, typed PRNG keys):
    such states are saved without a checksum and restored unverified.
  """
  leaves = jax.tree.leaves(state)
  if not all(getattr(x, "is_fully_addressable", True) for x in leaves):
    return None
  try:
    host = jax.device_get(leaves)  # one transfer for all leaves
    arrays = [np.ascontiguousarray(np.asarray(x)) for x in host]
  except (TypeError, ValueError):
    return None
  crc = 0
  for a in arrays:
    crc = zlib.crc32(f"{a.dtype.str}{a.shape}".encode(), crc)
    crc = zlib.crc32(a.reshape(-1).view(np.uint8).data, crc)
  return {"crc32": int(crc), "leaves": len(arrays)}


def _sync(name: str) -> None:
  """Barrier of all processes (none needed with one)."""
  if jax.process_count() > 1:
    multihost.sync_global_processes(name)


class _Unreadable(Exception):
  """A step that fails to restore or verify; the message is the reason."""


def _write_atomic(path: pathlib.Path, text: str) -> None:
  """Writes `text` to `path` through a temporary file and a rename, so a
  failed write leaves the old file whole."""
  tmp = path.with_name(path.name + ".tmp")
  try:
    tmp.write_text(text)
    os.replace(tmp, path)
  finally:
    tmp.unlink(missing_ok=True)


class Checkpointer:
  """Thin wrapper over `ocp.CheckpointManager` for evdg's two items."""

  def __init__(self, workdir, keep: int = 2, best_metric: str = "val/AP",
               async_save: bool = False):
    self.directory = pathlib.Path(workdir).resolve() / "checkpoints"
    self.best_metric = best_metric
    policy = pp.AnyPreservationPolicy([
        pp.LatestN(n=keep),
        pp.BestN(get_metric_fn=lambda m: m[best_metric], reverse=False, n=1,
                 keep_checkpoints_without_metrics=False),
    ])
    self.manager = ocp.CheckpointManager(
        self.directory,
        options=ocp.CheckpointManagerOptions(
            create=True, preservation_policy=policy,
            enable_async_checkpointing=async_save))

  @property
  def best_path(self) -> pathlib.Path:
    return self.directory / "best.json"

  def latest_step(self) -> int | None:
    return self.manager.latest_step()

  def all_steps(self) -> list[int]:
    return list(self.manager.all_steps())

  def best_step(self) -> int | None:
    if not self.best_path.exists():
      return None
    step = json.loads(self.best_path.read_text())["step"]
    return step if step in self.all_steps() else None

  def save(self, step: int, state: Any, meta: dict,
           metrics: dict | None = None) -> None:
    """Saves `state` (a pytree) and `meta` (JSON) at `step`.

    `metrics`, when given, must hold `best_metric`; it ranks checkpoints and
    updates best.json when it beats the previous best.
    """
    kwargs = {}
    if metrics is not None:
      kwargs["metrics"] = {k: float(v) for k, v in metrics.items()}
    check = state_checksum(state)
    if check is not None:
      meta = dict(meta, **{_VERIFY_KEY: check})
    # A few large arrays, not one per leaf: orbax's cost is per array.
    packed, layout = packing.pack(state)
    meta = dict(meta, **{_PACKING_KEY: layout})
    previous = self.latest_step()
    try:
      self.manager.save(
          step, args=ocp.args.Composite(state=ocp.args.StandardSave(packed),
                                        meta=ocp.args.JsonSave(meta)),
          force=True, **kwargs)
      self.manager.wait_until_finished()
      if metrics is not None and jax.process_index() == 0:
        value = float(metrics[self.best_metric])
        best = (json.loads(self.best_path.read_text())
                if self.best_path.exists() else None)
        if best is None or value > best["value"] or best["step"] not in (
            self.all_steps()):
          _write_atomic(self.best_path, json.dumps(
              {"step": int(step), "metric": self.best_metric,
               "value": value}))
    except Exception as e:  # pylint: disable=broad-except
      reason = storage.disk_fault(e)
      if reason is None:
        raise
      self._drop_partial(step)
      raise storage.storage_error(
          f"saving checkpoint step {step}", self.directory, reason,
          f"step {previous} stays restorable. Free space (or train in a "
          "--workdir on another disk) and rerun the same command to resume "
          f"from step {previous}" if previous is not None else
          "no checkpoint was kept yet. Free space (or train in a --workdir "
          "on another disk) and rerun the same command") from None
    if metrics is not None:
      # Nobody resolves `best` before process 0 has written it.
      _sync(f"evdg_best_json_{step}")

  def _drop_partial(self, step: int) -> None:
    """Removes what a failed save of `step` left (orbax's temporary folder,
    a step folder without its commit marker), freeing the disk it holds."""
    if jax.process_index() != 0:
      return
    for p in self.directory.glob(f"{step}.orbax-checkpoint-tmp*"):
      shutil.rmtree(p, ignore_errors=True)
    if step not in self.all_steps():
      shutil.rmtree(self.directory / str(step), ignore_errors=True)

  def _read(self, step: int, abstract_state: Any,
            leading: bool = False) -> tuple[Any, dict]:
    """(state, meta) at `step`, verified; raises `_Unreadable(reason)`.
    `leading`: `abstract_state` may be a leading part of the saved state
    (`restore`)."""
    abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, abstract_state)
    try:
      meta = self.manager.restore(step, args=ocp.args.Composite(
          meta=ocp.args.JsonRestore())).meta
      meta = dict(meta or {})
      layout = meta.pop(_PACKING_KEY, None)
      treedef, n_leaves = None, 0
      # Checkpoints saved before the layout listed its leaves are read
      # with the whole template.
      if leading and layout is not None and "leaves" in layout:
        leaves, treedef = jax.tree.flatten(abstract)
        n_leaves = len(leaves)
        abstract = packing.saved_leaves(leaves, layout)
      template = (abstract if layout is None else
                  packing.abstract(abstract, layout))
      state = self.manager.restore(step, args=ocp.args.Composite(
          state=ocp.args.StandardRestore(template))).state
      if layout is not None:
        state = packing.unpack(state, abstract, layout)
    except Exception as e:  # pylint: disable=broad-except
      # orbax, tensorstore and json raise a dozen types for damaged files;
      # whichever it is, this step cannot be used. orbax appends a repr of
      # the whole TensorStore spec to its read errors: not for a one-liner.
      reason = errors.brief(e, 400).split(" See full TensorStore")[0]
      if len(reason) > 160:
        reason = reason[:157].rstrip() + "..."
      raise _Unreadable(reason) from e
    expected = meta.pop(_VERIFY_KEY, None)
    if expected is not None:
      got = state_checksum(state)
      if got is not None and got != expected:
        raise _Unreadable("its state does not match the checksum saved "
                          "with it")
    if treedef is not None:
      state = jax.tree.unflatten(treedef, state[:n_leaves])
    return state, meta

  def restore(self, step: int, abstract_state: Any,
              leading: bool = False) -> tuple[Any, dict]:
    """Restores (state, meta) at `step`, verified against its checksum.

    Args:
      step: a step from `all_steps()`.
      abstract_state: a pytree of `jax.ShapeDtypeStruct` (or arrays) with
        the structure of the saved state; keeps optax containers intact.
      leading: `abstract_state` may be the saved state's leading leaves
        only (a model restored without its run's simulator or sensor
        state, which come last in a `TrainState`); the rest is read,
        verified with the whole and dropped.

    Raises:
      CheckpointError: the step is damaged (one line naming it and the
        other steps).
    """
    try:
      return self._read(step, abstract_state, leading)
    except _Unreadable as e:
      others = [s for s in self.all_steps() if s != step]
      raise CheckpointError(
          f"checkpoint step {step} in {self.directory} is unreadable "
          f"({e}); use another step ({others or 'none left'}) or train "
          "again") from e.__cause__

  def restore_latest(self, abstract_state: Any
                     ) -> tuple[int, Any, dict] | None:
    """The newest readable checkpoint, for resuming a run.

    Tries the steps newest first. Newer steps that fail to restore or to
    verify are renamed to `<step>.unreadable` (nothing is deleted) with a
    warning each, so that the run continues from the step found and saves
    over neither. Logs "resuming from step N of DIR" at WARNING, which the
    default verbosity shows.

    Args:
      abstract_state: as in `restore`.

    Returns:
      (step, state, meta), or None when there are no checkpoints.

    Raises:
      CheckpointError: checkpoints exist but none is readable; nothing is
        moved then.
    """
    steps = sorted(self.all_steps(), reverse=True)
    if not steps:
      return None
    bad = []
    for step in steps:
      try:
        state, meta = self._read(step, abstract_state)
      except _Unreadable as e:
        bad.append((step, str(e)))
        continue
      for b, why in bad:
        if jax.process_index() != 0:
          continue  # one process moves the folder on the shared filesystem
        moved = self._set_aside(b)
        logging.warning(
            "checkpoint step %d in %s is unreadable (%s); moved it to %s "
            "and falling back to step %d", b, self.directory, why,
            moved.name, step)
      if bad:
        _sync(f"evdg_set_aside_{step}")
        self.manager.reload()  # forget the steps moved away
      logging.warning("resuming from step %d of %s", step, self.directory)
      return step, state, meta
    detail = "; ".join(f"step {s}: {why}" for s, why in bad)
    raise CheckpointError(
        f"no readable checkpoint in {self.directory} ({detail}; a model "
        "config other than the run's also fails so); nothing was changed: "
        f"to train from scratch, move it away (mv "
        f"{self.directory} {self.directory}.old) or use another --workdir")

  def _set_aside(self, step: int) -> pathlib.Path:
    """Renames step's folder to `<step>.unreadable[.k]`; returns the path."""
    src = self.directory / str(step)
    dst = src.with_name(f"{step}{UNREADABLE_SUFFIX}")
    k = 1
    while dst.exists():
      dst = src.with_name(f"{step}{UNREADABLE_SUFFIX}.{k}")
      k += 1
    os.replace(src, dst)
    return dst

  def resolve(self, which: str | int) -> int:
    """Maps 'best' | 'last' | a step number to an existing step.

    Raises:
      CheckpointError: no checkpoints at all, or none at that step.
    """
    steps = self.all_steps()
    if not steps:
      raise CheckpointError(f"no checkpoints in {self.directory}: train "
                            "first (python -m evdg.main) or check --workdir")
    if which in ("last", "latest"):
      return max(steps)
    if which == "best":
      best = self.best_step()
      return best if best is not None else max(steps)
    try:
      step = int(which)
    except ValueError:
      raise CheckpointError(f"checkpoint {which!r} is neither best, last nor "
                            f"a step number; have {steps}") from None
    if step not in steps:
      raise CheckpointError(f"no checkpoint at step {step} in "
                            f"{self.directory}; have {steps}")
    return step

  def close(self) -> None:
    self.manager.close()


# ---------------------------------------------------------------------------
# Trained models.


def with_input_size(config: ml_collections.ConfigDict, height: int,
                    width: int) -> ml_collections.ConfigDict:
  """A copy of `config` that records the input size (`data.height`,
  `data.width`), as a run saves it to config.json."""
  out = copy.deepcopy(config)
  with out.unlocked():
    out.data.height = int(height)
    out.data.width = int(width)
  return out


def input_size(config) -> tuple[int, int] | None:
  """(height, width) recorded in a saved config, or None (a run from before
  the size was saved)."""
  data = config.get("data", {})
  if "height" in data and "width" in data:
    return int(data["height"]), int(data["width"])
  return None


def load_config(workdir) -> ml_collections.ConfigDict:
  """The resolved config a run wrote to `<workdir>/config.json`."""
  path = pathlib.Path(workdir) / "config.json"
  if not path.exists():
    raise FileNotFoundError(f"{path} not found: is {workdir} a training "
                            "workdir of python -m evdg.main?")
  return ml_collections.ConfigDict(json.loads(path.read_text()))


def load_trained(workdir, which: str | int = "best",
                 frame_size: tuple[int, int] | None = None):
  """Restores a trained model for evaluation.

  Args:
    workdir: a training workdir.
    which: "best" (validation AP), "last" or a step number.
    frame_size: (height, width) for a workdir whose config.json does not
      record the input size (runs from before it was saved); ignored
      otherwise.

  Returns:
    (config, model, variables, step, (height, width)).

  Raises:
    CheckpointError: no such step, or it is unreadable.
    ValueError: the input size is neither saved nor given.
  """
  config = load_config(workdir)
  size = input_size(config) or frame_size
  if size is None:
    raise ValueError(f"{workdir}/config.json does not record the input size "
                     "(data.height, data.width); pass frame_size")
  height, width = (int(v) for v in size)
  model = detector.from_config(config.model)
  tx, _ = optim.make_optimizer(config.optim, config.train.steps)
  ckpt = Checkpointer(workdir, keep=config.train.keep_checkpoints)
  try:
    step = ckpt.resolve(which)
    abstract = jax.eval_shape(lambda: train_state_lib.create_train_state(
        config, model, tx, jax.random.key_data(jax.random.key(0)), height,
        width))
    # An in-step or co-design run's state also holds its simulator's and
    # sensor's (last in the tree): not needed to run the model.
    state, _ = ckpt.restore(step, abstract, leading=True)
  finally:
    ckpt.close()
  return (config, model, {"params": train_state_lib.eval_params(state),
                          "batch_stats": state.batch_stats}, step,
          (height, width))
