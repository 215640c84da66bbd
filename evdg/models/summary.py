r"""Per-module parameter table of a model preset.

  python -m evdg.models.summary --model=rvt_b [--height=256 --width=320 \
      --num_classes=2 --depth=3]

Prints one row per module path (down to --depth levels) with its parameter
count, then, as the last line, one JSON object
`{"model": NAME, "params": N, ...}`. Shapes come from jax.eval_shape, so
nothing is initialised or compiled (a few seconds even for RVT-B).
"""

import collections
import json
from typing import Any, Dict

from absl import flags
import jax
import numpy as np

from evdg.core import command_line as cli
from evdg.models import detector as det
from evdg.models import presets

PROG = "python -m evdg.models.summary"
FLAGS = flags.FlagValues()
_MODEL = flags.DEFINE_enum("model", "rvt_b", presets.PRESETS, "Model preset.",
                           flag_values=FLAGS)
_HEIGHT = flags.DEFINE_integer("height", 256, "Input height in pixels.",
                               flag_values=FLAGS)
_WIDTH = flags.DEFINE_integer("width", 320, "Input width in pixels.",
                              flag_values=FLAGS)
_NUM_CLASSES = flags.DEFINE_integer("num_classes", 2, "Object classes.",
                                    flag_values=FLAGS)
_SPLIT = flags.DEFINE_integer("partition_split", 1,
                              "Stage-4 partitions per axis.",
                              flag_values=FLAGS)
_DEPTH = flags.DEFINE_integer("depth", 3, "Module-path depth of the table.",
                              flag_values=FLAGS)


def module_table(params: Any, depth: int) -> Dict[str, int]:
  """Parameter counts per module path, truncated to `depth` levels.

  Args:
    params: the `params` collection (arrays or ShapeDtypeStructs).
    depth: number of path components to keep (>= 1).
  Returns:
    Ordered dict {"backbone/stage1/...": count}, in tree order.
  """
  if depth < 1:
    raise ValueError(f"depth must be >= 1, got {depth}")
  table = collections.OrderedDict()
  for path, leaf in jax.tree_util.tree_leaves_with_path(params):
    keys = [str(getattr(k, "key", k)) for k in path]
    name = "/".join(keys[:min(depth, len(keys) - 1) or 1])
    table[name] = table.get(name, 0) + int(np.prod(leaf.shape))
  return table


def summarise(name: str, height: int, width: int, num_classes: int,
              partition_split: int = 1, depth: int = 3) -> Dict[str, Any]:
  """Builds a preset abstractly and counts its parameters.

  Args:
    name: preset name (presets.PRESETS).
    height, width: input size in pixels.
    num_classes: object classes.
    partition_split: stage-4 partitions per axis.
    depth: table depth.
  Returns:
    {"model", "params", "height", "width", "num_classes", "anchors",
     "table": {path: count}}.
  """
  model = presets.build(name, num_classes=num_classes,
                        partition_split=partition_split)
  variables = det.abstract_variables(model, height, width)
  grids, _ = model.anchor_grids(height, width)
  return {
      "model": name, "params": det.param_count(variables),
      "height": height, "width": width, "num_classes": num_classes,
      "anchors": int(grids.shape[0]),
      "table": module_table(variables["params"], depth),
  }


def main(argv=None) -> None:
  """The command: `argv` without the program name (None: sys.argv[1:])."""
  cli.parse_flags_only(FLAGS, argv, prog=PROG, doc=__doc__)
  s = summarise(_MODEL.value, _HEIGHT.value, _WIDTH.value,
                _NUM_CLASSES.value, _SPLIT.value, _DEPTH.value)
  total = s["params"]
  width = max(len(k) for k in s["table"]) + 2
  print(f"{'module':<{width}}{'params':>12}{'share':>9}")
  for k, v in s["table"].items():
    print(f"{k:<{width}}{v:>12,}{100 * v / total:>8.2f}%")
  print(f"{'total':<{width}}{total:>12,}")
  print(json.dumps({k: s[k] for k in ("model", "params", "height", "width",
                                      "num_classes", "anchors")}))


if __name__ == "__main__":
  main()
