"""Shared pieces of the experiment configs: the arg parser, model, data,
training and evaluation blocks.

Each experiment file (`joint.py`, `static.py`) has `get_config(arg=None)`
where `arg` is the string after the colon of `--config=configs/joint.py:ARG`,
e.g. `backbone=ssms,smoke`. `parse_arg` turns it into typed choices.
"""

from __future__ import annotations

import math

import ml_collections

from evdg import sensors


def parse_arg(arg: str | None, **defaults) -> ml_collections.ConfigDict:
  """Parses `"k1=v1,flag,k2=v2"` into a ConfigDict typed by `defaults`.

  A bare name sets a bool default to True. Values are converted with the type
  of their default (bool accepts true/false/1/0). Unknown keys raise, so a
  typo never silently falls back to a default.

  Args:
    arg: the config argument string, or None / "" for all defaults.
    **defaults: every accepted key with its default value.
  Returns:
    A locked-free ConfigDict of the resolved values.
  """
  out = dict(defaults)
  for item in (arg or "").split(","):
    item = item.strip()
    if not item:
      continue
    key, sep, value = item.partition("=")
    key = key.strip()
    if key not in defaults:
      raise ValueError(f"unknown config argument {key!r}; known: "
                       f"{', '.join(sorted(defaults))}")
    default = defaults[key]
    if not sep:
      if not isinstance(default, bool):
        raise ValueError(f"config argument {key!r} needs a value ({key}=...)")
      out[key] = True
    elif isinstance(default, bool):
      v = value.strip().lower()
      if v not in ("true", "false", "1", "0", "yes", "no"):
        raise ValueError(f"config argument {key}={value!r} is not a bool")
      out[key] = v in ("true", "1", "yes")
    elif default is None:
      out[key] = value
    else:
      try:
        out[key] = type(default)(value)
      except ValueError as e:
        raise ValueError(f"config argument {key}={value!r}: expected "
                         f"{type(default).__name__}") from e
  return ml_collections.ConfigDict(out)


MIXTURES = {
    # The paper's joint training set and the static baseline.
    "joint": sensors.TRAIN_SET,
    "static": ("base",),
    # Ablations of the mixture.
    "joint_no_fov": tuple(n for n in sensors.TRAIN_SET if n not in ("e7", "e9")),
    "joint_no_threshold": tuple(n for n in sensors.TRAIN_SET
                                if n not in ("e1", "e3")),
}


def mixture(name: str) -> ml_collections.ConfigDict:
  """The named sensor mixture (uniform weights) as a config block."""
  if name not in MIXTURES:
    raise ValueError(f"unknown mixture {name!r}; known: {', '.join(MIXTURES)}")
  return sensors.mixture_config_dict(MIXTURES[name])


def base_config(arg: str | None, mixture_name: str,
                name: str) -> ml_collections.ConfigDict:
  """The full training/evaluation config shared by joint.py and static.py.

  Args (in `arg`, comma-separated): backbone=rvt|ssms, size=cpu|t|s|b
  (default cpu), smoke (tiny everything, seconds), paper (the paper's
  recipe, for GPUs), steps=N, preset=NAME (dataset preset).
  """
  # Imported here: configs stay importable without loading the models.
  from evdg.models import presets as model_presets  # pylint: disable=g-import-not-at-top

  a = parse_arg(arg, backbone="rvt", size="", smoke=False, paper=False,
                steps=0, preset="")
  if a.backbone not in ("rvt", "ssms"):
    raise ValueError(f"backbone must be rvt or ssms, got {a.backbone!r}")
  if a.smoke and a.paper:
    raise ValueError("choose at most one of smoke / paper")
  mode = "smoke" if a.smoke else "paper" if a.paper else "cpu"

  c = ml_collections.ConfigDict()
  c.name = f"{a.backbone}_{mixture_name}" + ("" if mode == "cpu" else
                                             f"_{mode}")
  c.seed = 0
  c.num_devices = 0  # 0 = all of jax.devices()
  c.progress = True

  c.data = ml_collections.ConfigDict()
  # "synthetic": the procedural dataset of `preset`; "npz": converted real
  # recordings in npz_dir/<split>/*.npz (data_pipeline.prophesee), with the
  # mixture naming the sources (e.g. mixture.names=gen1).
  c.data.source = "synthetic"
  c.data.npz_dir = ""
  c.data.preset = a.preset or {"smoke": "smoke", "cpu": "small",
                               "paper": "paper"}[mode]
  c.data.data_dir = ""  # "" = $EVDG_DATA_DIR or <repo>/data
  c.data.build_if_missing = True
  # Processes that build a missing dataset (the renderer is NumPy, one core
  # each; the records do not depend on it). 2 = the CPU machine's cores.
  c.data.build_workers = 1 if mode == "smoke" else 2
  # Training-split sequence positions to use ('' = all, '0', '0-3'): the
  # overfit check (experiments/overfit.py) trains on one.
  c.data.train_sequences = ""
  c.data.n_bins = 10
  c.data.clip = 10
  c.data.binning = "window"  # or "rvt" (first/last event normalisation)
  c.data.max_boxes = 32 if mode != "smoke" else 8
  # Smallest padded event count per window; the bucket grows (powers of
  # two) when a window holds more, each growth costs one recompile.
  c.data.min_events = {"smoke": 16384, "cpu": 65536, "paper": 1 << 20}[mode]

  c.mixture = mixture(mixture_name)

  size = a.size or {"smoke": "tiny", "cpu": "cpu", "paper": "b"}[mode]
  preset_size = "tiny" if size == "cpu" else size
  if a.backbone == "ssms" and preset_size == "t":
    raise ValueError("SSMS has no T size; use size=s or b")
  c.model = model_presets.get(f"{a.backbone}_{preset_size}", num_classes=1)
  if size == "cpu":
    # Between the tiny test model (E = 8) and RVT-T (E = 32): what 2 CPU
    # cores train in the default run's time budget.
    c.model.backbone.embed_dim = 16
    c.model.backbone.dim_head = 16
  c.model.name = f"{a.backbone}_{size}"
  if mode == "paper":
    # 768x1280 padded input: partition split 2 as RVT's 1 Mpx setting.
    c.model.backbone.partition_split = 2
    # Long streams on accelerators: the parallel scan.
    c.model.backbone.s5.scan = "associative"

  c.train = ml_collections.ConfigDict()
  # The CPU run: 2.3 s per step of B 4 x L 5 at 180x320 on 2 cores (E = 16),
  # so 400 steps fit the default run's 30-minute budget with the dataset
  # build and the evaluation.
  c.train.batch_size = {"smoke": 2, "cpu": 4, "paper": 8}[mode]
  c.train.seq_len = {"smoke": 2, "cpu": 5, "paper": 5}[mode]
  c.train.sampling = "mixed"
  c.train.steps = a.steps or {"smoke": 3, "cpu": 400, "paper": 400_000}[mode]
  c.train.log_every = {"smoke": 1, "cpu": 10, "paper": 100}[mode]
  c.train.eval_every = {"smoke": 3, "cpu": 200, "paper": 10_000}[mode]
  c.train.checkpoint_every = {"smoke": 2, "cpu": 100, "paper": 5_000}[mode]
  c.train.keep_checkpoints = 2

  c.optim = ml_collections.ConfigDict()
  c.optim.lr = {"smoke": 1e-3, "cpu": 2e-3, "paper": 2e-4}[mode]
  c.optim.warmup_steps = {"smoke": 1, "cpu": 40, "paper": 1999}[mode]
  c.optim.div_factor = 20.0
  c.optim.final_div_factor = 1e4
  c.optim.clip_value = 1.0
  c.optim.b1 = 0.9
  c.optim.b2 = 0.999
  c.optim.eps = 1e-8

  c.augment = ml_collections.ConfigDict()
  c.augment.random = ml_collections.ConfigDict(dict(
      enabled=True, prob_hflip=0.5, prob_zoom=0.8, zoom_in_weight=8.0,
      zoom_out_weight=2.0, zoom_in_min=1.0, zoom_in_max=1.5,
      zoom_out_min=1.0, zoom_out_max=1.2, min_box_size=1.0))
  c.augment.stream = ml_collections.ConfigDict(dict(
      enabled=True, prob_hflip=0.5, prob_zoom=0.5, zoom_in_weight=0.0,
      zoom_out_weight=2.0, zoom_in_min=1.0, zoom_in_max=1.5,
      zoom_out_min=1.0, zoom_out_max=1.2, min_box_size=1.0))

  c.loss = ml_collections.ConfigDict()
  # The H2 regulariser of the S5 layers (used when the backbone is SSMS):
  # weight lambda_H2 and the penalised band [lo, hi] in rad/step.
  c.loss.h2_weight = 1e-3 if a.backbone == "ssms" else 0.0
  c.loss.h2_band = (math.pi / 2, math.pi)

  c.eval = ml_collections.ConfigDict()
  c.eval.at_end = True  # evaluate on `eval.split` after training
  # The split of the final evaluation: test (results.json); the overfit
  # check evaluates on the train split it fitted (results_train.json).
  c.eval.split = "test"
  c.eval.checkpoint = "best"  # best (validation AP) | last | a step
  c.eval.configs = "all" if mode != "smoke" else "base,e3,e9"
  c.eval.conf_threshold = 0.001  # the papers' evaluation setting
  c.eval.nms_threshold = 0.45
  # Every detection that survives NMS goes to COCO, which scores the
  # max_detections (its maxDets) with the highest class confidence per image.
  c.eval.max_detections = 100
  c.eval.seq_len = 10 if mode != "smoke" else 4
  c.eval.batch_size = 4 if mode != "smoke" else 2
  c.eval.protocol = "paper"  # box filter 60/20 px at 720x1280, scaled
  c.eval.skip_empty_frames = True
  c.eval.engine = "pycocotools"  # or "faster" (identical numbers)
  return c
