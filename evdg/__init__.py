"""evdg: sensor generalisation for event-based object detection in JAX/Flax.

Subpackages, bottom up (each imports only from those before it):

  evdg.core          errors, boxes, sensor configurations, flag parsing
  evdg.events        the DVS simulator, stacked histograms, event file I/O
  evdg.models        RVT / SSMS recurrent detectors with a YOLOX head
  evdg.data          the input pipeline, model input in jit, augmentation
  evdg.evaluation    streaming evaluation, COCO, Score_k and the tables
  evdg.training      the training step and loop, checkpoints
  evdg.applications  sensitivity maps, sensor switches, adaptive control,
                     recordings and videos
  evdg.cli           the command lines

`python -m evdg.main` trains; `python -m evdg.<command>` runs the command
`evdg.cli.<command>` (evaluate, predict, visualize_predictions,
sensitivity, switch, adaptive, export, sensor_grad, sensor_search).
"""

import importlib
import importlib.abc
import importlib.util
import sys

__version__ = "0.1.0"

# The commands of evdg.cli that `python -m evdg.<name>` runs.
COMMANDS = ("evaluate", "predict", "visualize_predictions", "sensitivity",
            "switch", "adaptive", "export", "sensor_grad", "sensor_search")


class _CommandAlias(importlib.abc.MetaPathFinder, importlib.abc.Loader):
  """Resolves `evdg.<command>` to `evdg.cli.<command>`: the same module
  object when imported, its code when run with `python -m`."""

  def find_spec(self, fullname, path=None, target=None):
    del path, target
    package, _, name = fullname.partition(".")
    if package != "evdg" or "." in name:
      return None
    if name not in COMMANDS:
      return None
    real = importlib.util.find_spec(f"evdg.cli.{name}")
    return importlib.util.spec_from_loader(fullname, self,
                                           origin=real.origin)

  def create_module(self, spec):
    return importlib.import_module(f"evdg.cli.{spec.name.split('.')[1]}")

  def exec_module(self, module):
    del module  # already executed under its own name

  def get_code(self, fullname):
    """What runpy runs as __main__ for `python -m evdg.<command>`."""
    real = importlib.util.find_spec(f"evdg.cli.{fullname.split('.')[1]}")
    return real.loader.get_code(real.name)


sys.meta_path.append(_CommandAlias())
