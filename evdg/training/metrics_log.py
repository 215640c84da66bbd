"""Metrics as JSON lines in the workdir, plus the resolved config dump.

One JSON object per logged step is appended to `workdir/metrics.jsonl`, e.g.
`{"step": 100, "train/loss": 3.2, "train/lr": 1e-4}`, and, with
`tensorboard`, the same scalars to `workdir/tensorboard/`
(`evdg.training.tensorboard`). Plotting scripts and tests read them back
with `read_metrics` and `tensorboard.read_scalars`.
"""

from __future__ import annotations

import json
import math
import os
import pathlib
from typing import Any, Mapping

import jax
import numpy as np

from evdg.core import storage
from evdg.training import tensorboard as tb_lib


def _plain(v):
  if isinstance(v, (jax.Array, np.ndarray, np.generic)):
    v = np.asarray(v).item() if np.ndim(v) == 0 else np.asarray(v).tolist()
  if isinstance(v, float) and not math.isfinite(v):
    return str(v)  # JSON has no NaN/inf; keep them visible as strings.
  return v


class MetricsWriter:
  """Appends one JSON object per call to `<workdir>/metrics.jsonl`.

  Only process 0 writes under multi-host training.
  """

  def __init__(self, workdir: str | os.PathLike, filename="metrics.jsonl",
               tensorboard: bool = False):
    self.path = pathlib.Path(workdir) / filename
    self.enabled = jax.process_index() == 0
    self.tensorboard = None
    if self.enabled:
      self.path.parent.mkdir(parents=True, exist_ok=True)
      if tensorboard:
        self.tensorboard = tb_lib.ScalarWriter(workdir)

  def write(self, step: int, metrics: Mapping[str, Any]) -> None:
    """Appends `{"step": step, **metrics}` (and the scalars to TensorBoard
    when on)."""
    if not self.enabled:
      return
    row = {"step": int(step), **{k: _plain(v) for k, v in metrics.items()}}
    if self.tensorboard is not None:
      self.tensorboard.write(step, {k: v for k, v in row.items()
                                    if k != "step"})
    line = (json.dumps(row) + "\n").encode()
    size = self.path.stat().st_size if self.path.exists() else 0
    try:
      with self.path.open("ab") as f:
        f.write(line)
        f.flush()
    except OSError as e:
      reason = storage.disk_fault(e)
      if reason is None:
        raise
      self._cut_to(size)
      raise storage.storage_error(
          f"writing step {step}'s metrics to {self.path.name}",
          self.path.parent, reason,
          f"{self.path.name} keeps its rows up to the step before. Free "
          "space and rerun the same command to resume from the last "
          "checkpoint") from None

  def close(self) -> None:
    """Flushes and closes the TensorBoard file (the JSON lines are written
    whole at each call)."""
    if self.tensorboard is not None:
      self.tensorboard.close()
      self.tensorboard = None

  def _cut_to(self, size: int) -> None:
    """Truncates the file back to `size` bytes (drops a partial row)."""
    try:
      with self.path.open("r+b") as f:
        f.truncate(size)
    except OSError:
      pass  # read_metrics skips a partial trailing line anyway

  def truncate_after(self, step: int) -> None:
    """Drops rows with a step > `step` (after resuming from a checkpoint the
    steps past it are re-run, so their old rows would be duplicates)."""
    if not self.enabled or not self.path.exists():
      return
    rows = read_metrics(self.path)
    keep = "".join(json.dumps(r) + "\n" for r in rows if r["step"] <= step)
    # Through a temporary file: a failed write leaves the old rows whole.
    tmp = self.path.with_name(self.path.name + ".tmp")
    try:
      tmp.write_text(keep)
      os.replace(tmp, self.path)
    except OSError as e:
      reason = storage.disk_fault(e)
      if reason is None:
        raise
      raise storage.storage_error(
          f"rewriting {self.path.name}", self.path.parent, reason,
          "the file is unchanged. Free space and rerun the same "
          "command") from None
    finally:
      tmp.unlink(missing_ok=True)


def read_metrics(path: str | os.PathLike) -> list[dict]:
  """Reads a metrics.jsonl file back (a partial trailing line is ignored)."""
  rows = []
  path = pathlib.Path(path)
  if not path.exists():
    return rows
  for line in path.read_text().splitlines():
    try:
      rows.append(json.loads(line))
    except json.JSONDecodeError:
      continue  # a line cut by a killed process
  return rows


def write_config(workdir: str | os.PathLike, config) -> pathlib.Path:
  """Writes the resolved config as `<workdir>/config.json`."""
  path = pathlib.Path(workdir) / "config.json"
  if jax.process_index() == 0:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(config.to_json_best_effort(indent=2, sort_keys=True))
  return path
