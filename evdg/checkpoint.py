"""Checkpoints with orbax: the train state plus the data-stream position.

Layout: `<workdir>/checkpoints/<step>/{state, meta}` (orbax
`CheckpointManager`, V0 API). Preservation keeps the last `keep` checkpoints
and the best one by validation AP; `best.json` beside them names the best
step so evaluation can load it without re-ranking.

A resumed run restores the state (params, batch stats, optimiser state, step,
RNG, recurrent stream states) and `meta` (the data sampler's position), so it
continues the same sample stream and ends with the same numbers as an
uninterrupted run.
"""

from __future__ import annotations

import json
import pathlib
from typing import Any

import jax
import orbax.checkpoint as ocp
from orbax.checkpoint.checkpoint_managers import preservation_policy as pp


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
    self.manager.save(
        step, args=ocp.args.Composite(state=ocp.args.StandardSave(state),
                                      meta=ocp.args.JsonSave(meta)),
        force=True, **kwargs)
    self.manager.wait_until_finished()
    if metrics is not None and jax.process_index() == 0:
      value = float(metrics[self.best_metric])
      best = (json.loads(self.best_path.read_text())
              if self.best_path.exists() else None)
      if best is None or value > best["value"] or best["step"] not in (
          self.all_steps()):
        self.best_path.write_text(json.dumps(
            {"step": int(step), "metric": self.best_metric, "value": value}))

  def restore(self, step: int, abstract_state: Any) -> tuple[Any, dict]:
    """Restores (state, meta) at `step`.

    Args:
      step: a step from `all_steps()`.
      abstract_state: a pytree of `jax.ShapeDtypeStruct` (or arrays) with
        the structure of the saved state; keeps optax containers intact.
    """
    abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, abstract_state)
    out = self.manager.restore(
        step, args=ocp.args.Composite(
            state=ocp.args.StandardRestore(abstract),
            meta=ocp.args.JsonRestore()))
    return out.state, out.meta

  def resolve(self, which: str | int) -> int:
    """Maps 'best' | 'last' | a step number to an existing step."""
    steps = self.all_steps()
    if not steps:
      raise FileNotFoundError(f"no checkpoints in {self.directory}")
    if which in ("last", "latest"):
      return max(steps)
    if which == "best":
      best = self.best_step()
      return best if best is not None else max(steps)
    step = int(which)
    if step not in steps:
      raise ValueError(f"no checkpoint at step {step}; have {steps}")
    return step

  def close(self) -> None:
    self.manager.close()
