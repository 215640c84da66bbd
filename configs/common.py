"""Shared pieces of the experiment configs: the arg parser, model, data,
training and evaluation blocks.

Each experiment file (`joint.py`, `static.py`) has `get_config(arg=None)`
where `arg` is the string after the colon of `--config=configs/joint.py:ARG`,
e.g. `backbone=ssms,smoke`. `parse_arg` turns it into typed choices.
"""

from __future__ import annotations

import math

import ml_collections

from evdg.core import sensors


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


def split_arg(arg: str | None, **own) -> tuple[ml_collections.ConfigDict,
                                               str]:
  """Separates an experiment file's own arguments from the shared ones.

  Args:
    arg: the config argument string.
    **own: the file's own keys with their defaults (typed as `parse_arg`).
  Returns:
    (the own keys parsed, the remaining items as an argument string for
    `base_config`).
  """
  mine, rest = [], []
  for item in (arg or "").split(","):
    if item.strip():
      key = item.partition("=")[0].strip()
      (mine if key in own else rest).append(item)
  return parse_arg(",".join(mine), **own), ",".join(rest)


MIXTURES = {
    # The paper's joint training set and the static baseline.
    "joint": sensors.TRAIN_SET,
    "static": ("base",),
    # Ablations of the mixture.
    "joint_no_fov": tuple(n for n in sensors.TRAIN_SET if n not in ("e7", "e9")),
    "joint_no_threshold": tuple(n for n in sensors.TRAIN_SET
                                if n not in ("e1", "e3")),
    # Continuous randomisation: a setting drawn per training sequence
    # (configs/randomized.py; the `randomize` block says from where).
    "randomized": (sensors.RANDOMIZED,),
}


def mixture(name: str) -> ml_collections.ConfigDict:
  """The named sensor mixture (uniform weights) as a config block."""
  if name not in MIXTURES:
    raise ValueError(f"unknown mixture {name!r}; known: {', '.join(MIXTURES)}")
  return sensors.mixture_config_dict(MIXTURES[name])


# The values that depend on the mode (smoke | cpu | paper), one row each.
# smoke: tiny everything, seconds; cpu: the default run on 2 CPU cores;
# paper: the paper's recipe, for GPUs.
BY_MODE = {
    "smoke": dict(
        preset="smoke", build_workers=1, max_boxes=8, min_events=16384,
        size="tiny", batch_size=2, seq_len=2, steps=3, log_every=1,
        eval_every=3, checkpoint_every=2, lr=1e-3, warmup_steps=1,
        eval_configs="base,e3,e9", eval_seq_len=4, eval_batch_size=2,
        zoom=True, eval_score="obj_class"),
    "cpu": dict(
        # min_events 2^17: `small` 1.7.0's busiest training window fits, so
        # the step never recompiles (the padded events are masked).
        # measured: benchmarks/RESULTS.md, 2026-12-24, "recipe probes".
        preset="small", build_workers=2, max_boxes=16, min_events=131072,
        # L 3 x 7 000: more, cheaper steps score higher on validation and
        # leave the 30 minutes a margin for slow sittings. measured:
        # benchmarks/RESULTS.md, "Measurements behind configuration defaults".
        size="cpu", batch_size=4, seq_len=3, steps=7000, log_every=50,
        eval_every=2000, checkpoint_every=500, lr=2e-3, warmup_steps=100,
        eval_configs="all", eval_seq_len=10, eval_batch_size=4,
        # Flips only: RVT's zooms held the CPU recipe back on validation.
        # measured: benchmarks/RESULTS.md, "The CPU recipe without RVT's zooms".
        zoom=False, eval_score="obj_class"),
    "paper": dict(
        preset="paper", build_workers=2, max_boxes=32, min_events=1 << 20,
        size="b", batch_size=8, seq_len=5, steps=400_000, log_every=100,
        eval_every=10_000, checkpoint_every=5_000, lr=2e-4,
        warmup_steps=1999, eval_configs="all", eval_seq_len=10,
        eval_batch_size=4, zoom=True, eval_score="class"),
}


def base_config(arg: str | None, mixture_name: str,
                name: str) -> ml_collections.ConfigDict:
  """The full training/evaluation config shared by joint.py and static.py.

  Args (in `arg`, comma-separated): backbone=rvt|ssms, size=cpu|t|s|b
  (default cpu), smoke (tiny everything, seconds), paper (the paper's
  recipe, for GPUs), steps=N, preset=NAME (dataset preset).
  """
  a = parse_arg(arg, backbone="rvt", size="", smoke=False, paper=False,
                steps=0, preset="")
  if a.backbone not in ("rvt", "ssms"):
    raise ValueError(f"backbone must be rvt or ssms, got {a.backbone!r}")
  if a.smoke and a.paper:
    raise ValueError("choose at most one of smoke / paper")
  mode = "smoke" if a.smoke else "paper" if a.paper else "cpu"
  m = BY_MODE[mode]

  c = ml_collections.ConfigDict()
  c.name = f"{a.backbone}_{name}" + ("" if mode == "cpu" else f"_{mode}")
  c.seed = 0
  c.num_devices = 0  # 0 = all of jax.devices()
  c.progress = True
  # Scalars to <workdir>/tensorboard/ beside metrics.jsonl.
  c.log = ml_collections.ConfigDict({"tensorboard": True})
  c.data = _data(m, a.preset)
  c.mixture = mixture(mixture_name)
  c.model = _model(a.backbone, a.size or m["size"], mode)
  c.train = _train(m, a.steps)
  c.optim = _optim(m)
  c.augment = _augment(m["zoom"])
  c.loss = ml_collections.ConfigDict()
  # The H2 regulariser of the S5 layers (used when the backbone is SSMS):
  # weight lambda_H2 and the penalised band [lo, hi] in rad/step. The
  # weight is the sweep's (configs/joint.py h2_*) best mean validation AP
  # over 10-100 Hz evaluation rates; at 100 the trained band energy is
  # ~3e4x lower than without the term (docs/models.md).
  c.loss.h2_weight = 100.0 if a.backbone == "ssms" else 0.0
  c.loss.h2_band = (math.pi / 2, math.pi)
  # YOLOX's L1 term on the raw box outputs (0 = off, as RVT trains).
  c.loss.l1_weight = 0.0
  c.eval = _eval(m)
  return c


def _data(m: dict, preset: str) -> ml_collections.ConfigDict:
  d = ml_collections.ConfigDict()
  # "synthetic": the procedural dataset of `preset`; "npz": converted real
  # recordings in npz_dir/<split>/*.npz (data_pipeline.prophesee), with the
  # mixture naming the sources (e.g. mixture.names=gen1).
  d.source = "synthetic"
  d.npz_dir = ""
  # "rvt": RVT's preprocessed Gen1 / 1 Mpx data, rvt_dir/<split>/<sequence>
  # with the histograms of rvt_repr (data_pipeline.rvt_source); the mixture
  # names the dataset (mixture.names=gen1 or 1mpx).
  d.rvt_dir = ""
  d.rvt_repr = "stacked_histogram_dt=50_nbins=10"
  d.preset = preset or m["preset"]
  d.data_dir = ""  # "" = $EVDG_DATA_DIR or <repo>/data
  d.build_if_missing = True
  # Processes that build a missing dataset (the renderer is NumPy, one core
  # each; the records do not depend on it). 2 = the CPU machine's cores.
  d.build_workers = m["build_workers"]
  # Training-split sequence positions to use ('' = all, '0', '0-3'): the
  # overfit check (experiments/overfit.py) trains on one.
  d.train_sequences = ""
  d.n_bins = 10
  d.clip = 10
  d.binning = "window"  # or "rvt" (first/last event normalisation)
  d.max_boxes = m["max_boxes"]
  # Smallest padded event count per window; the bucket grows (powers of
  # two) when a window holds more, each growth costs one recompile.
  d.min_events = m["min_events"]
  # Memory for decoded frames per opened split (MiB; 0 = off). Off by
  # default: the host already prepares the next batch while the step runs,
  # so only slow disks gain. measured: benchmarks/RESULTS.md, 2026-12-24,
  # "dataset 1.7.0" (Frame cache).
  d.cache_mb = 0.0
  return d


def _model(backbone: str, size: str, mode: str) -> ml_collections.ConfigDict:
  # Imported here: configs stay importable without loading the models.
  from evdg.models import presets as model_presets  # pylint: disable=g-import-not-at-top
  preset_size = "tiny" if size == "cpu" else size
  if backbone == "ssms" and preset_size == "t":
    raise ValueError("SSMS has no T size; use size=s or b")
  model = model_presets.get(f"{backbone}_{preset_size}", num_classes=1)
  if size == "cpu":
    # Between the tiny test model (E = 8) and RVT-T (E = 32): what 2 CPU
    # cores train in the default run's time budget.
    model.backbone.embed_dim = 16
    model.backbone.dim_head = 16
    # RVT starts every attention branch at LayerScale 1e-5, tuned for 400k
    # steps: after the CPU run's 300-400 steps the gammas are still ~0.01, so
    # the attention blocks barely take part. At 0.1 they do from the start;
    # picked on validation (docs/benchmark.md, "Recipe experiments").
    model.backbone.layer_scale_init = 0.1
  model.name = f"{backbone}_{size}"
  if mode == "paper":
    # 768x1280 padded input: partition split 2 as RVT's 1 Mpx setting.
    model.backbone.partition_split = 2
    # Long streams on accelerators: the parallel scan.
    model.backbone.s5.scan = "associative"
  return model


def _train(m: dict, steps: int) -> ml_collections.ConfigDict:
  t = ml_collections.ConfigDict()
  # The CPU run is optimisation-bound: as many cheap steps as fit the 30
  # minutes beside the environment, the build and the evaluation. measured:
  # benchmarks/RESULTS.md, "Measurements behind configuration defaults".
  # max_boxes 16: `small` 1.7.0 holds at most 13 boxes in a training frame.
  t.batch_size = m["batch_size"]
  t.seq_len = m["seq_len"]
  t.sampling = "mixed"
  t.steps = steps or m["steps"]
  t.log_every = m["log_every"]
  t.eval_every = m["eval_every"]
  t.checkpoint_every = m["checkpoint_every"]
  t.keep_checkpoints = 2
  # A multi-process run: a process whose peer is silent this long (seconds)
  # stops with a line naming it (evdg.training.peers).
  t.peer_timeout_s = 30.0
  # Batches made ahead in a thread while the device trains (0: in step).
  # Off here: on 2 cores the thread's gain on a light loader is inside the
  # noise (benchmarks/RESULTS.md, 2026-12-25); in-step runs turn it on.
  t.prefetch = 0
  # "bfloat16": mixed precision for accelerators (float32 parameters,
  # optimizer and recurrent state; the detector computes in bfloat16; see
  # evdg/training/precision.py). Emulated, so slower, on CPUs.
  t.compute_dtype = "float32"
  return t


def _optim(m: dict) -> ml_collections.ConfigDict:
  o = ml_collections.ConfigDict()
  o.lr = m["lr"]
  o.warmup_steps = m["warmup_steps"]
  o.div_factor = 20.0
  o.final_div_factor = 1e4
  o.clip_value = 1.0
  o.b1 = 0.9
  o.b2 = 0.999
  o.eps = 1e-8
  # Decoupled weight decay on the kernels (AdamW; 0 = Adam, as RVT).
  o.weight_decay = 0.0
  # Exponential moving average of the parameters (0 = off): validation,
  # the final evaluation and restored models then use the average.
  o.ema_decay = 0.0
  return o


def _augment(zoom: bool = True) -> ml_collections.ConfigDict:
  """RVT's two recipes: random-access rows and stream rows (zoom-out only).

  Args:
    zoom: False sets both zoom probabilities to 0 (horizontal flips only).
  """
  g = ml_collections.ConfigDict()
  g.random = ml_collections.ConfigDict(dict(
      enabled=True, prob_hflip=0.5, prob_zoom=0.8, zoom_in_weight=8.0,
      zoom_out_weight=2.0, zoom_in_min=1.0, zoom_in_max=1.5,
      zoom_out_min=1.0, zoom_out_max=1.2, min_box_size=1.0,
      prob_shift=0.0, shift_max=0.0))
  g.stream = ml_collections.ConfigDict(dict(
      enabled=True, prob_hflip=0.5, prob_zoom=0.5, zoom_in_weight=0.0,
      zoom_out_weight=2.0, zoom_in_min=1.0, zoom_in_max=1.5,
      zoom_out_min=1.0, zoom_out_max=1.2, min_box_size=1.0,
      prob_shift=0.0, shift_max=0.0))
  if not zoom:
    g.random.prob_zoom = g.stream.prob_zoom = 0.0
  return g


def _eval(m: dict) -> ml_collections.ConfigDict:
  e = ml_collections.ConfigDict()
  e.at_end = True  # evaluate on `eval.split` after training
  # The split of the final evaluation: test (results.json); the overfit
  # check evaluates on the train split it fitted (results_train.json).
  e.split = "test"
  e.checkpoint = "best"  # best (validation AP) | last | a step
  e.configs = m["eval_configs"]
  e.conf_threshold = 0.001  # the papers' evaluation setting
  e.nms_threshold = 0.45
  # The score COCO ranks detections by: "class" (RVT's class confidence,
  # what the papers report) or "obj_class" (YOLOX's objectness x class
  # confidence). The CPU recipe ranks as YOLOX: on validation the default
  # run's model scores 32.3 % AP / 60.9 % AP50 with it against 29.2 /
  # 52.8 % as RVT ranks (docs/benchmark.md); `:paper` keeps RVT's.
  e.score = m["eval_score"]
  # Every detection that survives NMS goes to COCO, which scores the
  # max_detections (its maxDets) with the highest class confidence per image.
  e.max_detections = 100
  e.seq_len = m["eval_seq_len"]
  e.batch_size = m["eval_batch_size"]
  e.protocol = "paper"  # box filter 60/20 px at 720x1280, scaled
  e.skip_empty_frames = True
  # fast: faster-coco-eval's numbers with evdg's own match records, the
  # same records and numbers (to 1e-12) as "pycocotools" (the reference)
  # at about a fifth of its time; "faster" keeps no match records.
  e.engine = "fast"
  return e
