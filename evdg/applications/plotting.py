"""Figures without a display: matplotlib on its Agg backend, and saving.

Every command that draws (sensitivity maps, switches, the adaptive
controller, the dataset viewer, the study's figures) takes pyplot from here,
so the backend is chosen once and before pyplot is first imported.
"""

from __future__ import annotations

import os


def pyplot():
  """matplotlib.pyplot on the Agg backend (imported on first use: drawing
  is optional and matplotlib takes ~0.5 s to import)."""
  import matplotlib  # pylint: disable=g-import-not-at-top
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt  # pylint: disable=g-import-not-at-top
  return plt


def save(fig, out_path, dpi: int = 120) -> str:
  """Writes `fig` to `out_path` (PNG; parent folders made), closes it and
  returns the path as a string."""
  out_path = str(out_path)
  os.makedirs(os.path.dirname(os.path.abspath(out_path)), exist_ok=True)
  fig.savefig(out_path, dpi=dpi)
  pyplot().close(fig)
  return out_path
