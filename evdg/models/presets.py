"""Model presets: RVT-T/S/B, SSMS (S5-ViT) S/B and tiny CPU variants.

Each preset is an ml_collections.ConfigDict, built imperatively; pass it to
`evdg.models.detector.from_config`. Sizes as RVT and SSMS release them
(docs/models.md):

  preset   E   dim_head  heads/stage  FPN depth  temporal  params (2 cls)
  rvt_t    32  32        1/2/4/8      0.33       lstm      4.41 M
  rvt_s    48  24        2/4/8/16     0.33       lstm      9.87 M
  rvt_b    64  32        2/4/8/16     0.67       lstm      18.54 M
  ssms_s   48  24        2/4/8/16     0.33       s5        9.68 M
  ssms_b   64  32        2/4/8/16     0.67       s5        18.19 M

`rvt_tiny` / `ssms_tiny` (E = 8) exist for CPU tests and smoke runs.
"""

import ml_collections

_SIZES = {
    # name: (embed_dim, dim_head, fpn_depth)
    "t": (32, 32, 0.33),
    "s": (48, 24, 0.33),
    "b": (64, 32, 0.67),
    "tiny": (8, 8, 0.33),
}
_TEMPORAL = {"rvt": "lstm", "ssms": "s5"}
PRESETS = ("rvt_t", "rvt_s", "rvt_b", "ssms_s", "ssms_b", "rvt_tiny",
           "ssms_tiny")


def s5_config() -> ml_collections.ConfigDict:
  """S5Block options (evdg.models.s5) used when backbone.temporal == 's5'."""
  c = ml_collections.ConfigDict()
  # "unrolled" (Python loop over L): fastest in CPU training steps;
  # "sequential" (lax.scan) for long CPU streams; "associative" on GPU/TPU.
  c.scan = "unrolled"
  c.carry_bug = False  # True reproduces SSMS's dropped state across chunks.
  c.bandlimit = 0.5  # frequency-selective C mask at init (SSMS default).
  c.discretization = "bilinear"  # or "zoh".
  c.step_scale = 1.0  # timestep factor, f_train / f_test.
  return c


def get(name: str, num_classes: int = 2,
        partition_split: int = 1,
        in_channels: int = 20) -> ml_collections.ConfigDict:
  """Returns a model preset.

  Args:
    name: one of PRESETS.
    num_classes: object classes (Gen1 2, Saha et al. 1).
    partition_split: stage-4 partitions per axis (1 for Gen1-sized inputs,
      2 for RVT's 1 Mpx setting).
    in_channels: input channels (2 * n_bins).
  Returns:
    ConfigDict with name, num_classes, backbone{embed_dim, dim_head,
    partition_split, in_channels, temporal, lstm_scan, s5{...}} and
    fpn{depth}.
  """
  if name not in PRESETS:
    raise ValueError(f"unknown model preset {name!r}; choose from {PRESETS}")
  if num_classes < 1:
    raise ValueError(f"num_classes must be >= 1, got {num_classes}")
  family, size = name.split("_", 1)
  if family == "ssms" and size == "t":
    raise ValueError("no ssms_t preset (SSMS releases S and B only)")
  embed_dim, dim_head, depth = _SIZES[size]

  c = ml_collections.ConfigDict()
  c.name = name
  c.num_classes = num_classes

  c.backbone = ml_collections.ConfigDict()
  c.backbone.embed_dim = embed_dim
  c.backbone.dim_head = dim_head
  c.backbone.partition_split = partition_split
  c.backbone.in_channels = in_channels
  c.backbone.temporal = _TEMPORAL[family]
  # Python-unrolled time loop: 3-6x faster than lax.scan in a CPU training
  # step; set True for long inference streams.
  c.backbone.lstm_scan = False
  c.backbone.s5 = s5_config()
  # Initial LayerScale gamma of the attention blocks (RVT / SSMS: 1e-5).
  c.backbone.layer_scale_init = 1e-5

  c.fpn = ml_collections.ConfigDict()
  c.fpn.depth = depth
  # Backbone stages the neck fuses: (2, 3, 4) = strides 8 / 16 / 32 (RVT,
  # SSMS); (1, 2, 3) = strides 4 / 8 / 16 for very small objects.
  c.fpn.stages = (2, 3, 4)

  c.head = ml_collections.ConfigDict()
  # Hidden channels of the YOLOX head; 0 = RVT's rule, 256 * C4 / 1024.
  c.head.hidden = 0
  return c


def build(name: str, num_classes: int = 2, **kwargs):
  """Shortcut: `detector.from_config(get(name, num_classes, **kwargs))`."""
  from evdg.models import detector  # pylint: disable=g-import-not-at-top
  return detector.from_config(get(name, num_classes, **kwargs))

