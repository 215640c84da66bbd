"""Metrics as JSON lines in the workdir, plus the resolved config dump.

One JSON object per logged step is appended to `workdir/metrics.jsonl`, e.g.
`{"step": 100, "train/loss": 3.2, "train/lr": 1e-4}`. Plotting scripts and
tests read it back with `read_metrics`.
"""

from __future__ import annotations

import json
import math
import os
import pathlib
from typing import Any, Mapping

import jax
import numpy as np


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

  def __init__(self, workdir: str | os.PathLike, filename="metrics.jsonl"):
    self.path = pathlib.Path(workdir) / filename
    self.enabled = jax.process_index() == 0
    if self.enabled:
      self.path.parent.mkdir(parents=True, exist_ok=True)

  def write(self, step: int, metrics: Mapping[str, Any]) -> None:
    if not self.enabled:
      return
    row = {"step": int(step), **{k: _plain(v) for k, v in metrics.items()}}
    with self.path.open("a") as f:
      f.write(json.dumps(row) + "\n")

  def truncate_after(self, step: int) -> None:
    """Drops rows with a step > `step` (after resuming from a checkpoint the
    steps past it are re-run, so their old rows would be duplicates)."""
    if not self.enabled or not self.path.exists():
      return
    rows = read_metrics(self.path)
    with self.path.open("w") as f:
      for r in rows:
        if r["step"] <= step:
          f.write(json.dumps(r) + "\n")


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
