"""The recurrent detector: backbone -> YOLOX PAFPN -> YOLOX head, over chunks.

`RecurrentDetector` runs a chunk of L time steps [L, B, H, W, 2 * n_bins]
with a carried recurrent state and a per-sequence reset mask and returns the
raw head outputs of every step plus the new state, so a stream can be cut
into chunks anywhere (running L = 10 at once equals two chunks of 5 with the
state carried). The neck and head run on the flattened L*B frames.

BatchNorm (neck and head) keeps running statistics in the `batch_stats`
collection:
  train:  out, upd = model.apply({'params': p, 'batch_stats': bs}, x, state,
                                 reset, train=True, mutable=['batch_stats'])
  eval:   out = model.apply({'params': p, 'batch_stats': bs}, x, state,
                            reset, train=False)
In training the batch statistics are over all L*B frames of the chunk.
"""

from typing import Any, Optional, Sequence, Tuple

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
from flax import linen as nn

from evdg.models import attention as attention_lib
from evdg.models import backbone as backbone_lib
from evdg.models import pafpn
from evdg.models import yolox_head

FPN_STAGES = (2, 3, 4)  # strides 8, 16, 32 (RVT, SSMS)


def check_fpn_stages(stages: Sequence[int]) -> Tuple[int, int, int]:
  """Validates the backbone stages fed to the neck and head.

  Args:
    stages: three increasing consecutive stage numbers in 1..4, e.g.
      (2, 3, 4) (strides 8 / 16 / 32, the paper's) or (1, 2, 3) (strides
      4 / 8 / 16, for inputs whose objects are mostly under ~12 pixels).
  Returns:
    The stages as a tuple of ints.
  Raises:
    ValueError: for anything else (the PAFPN fuses exactly three levels,
      each twice the stride of the one before).
  """
  try:
    st = tuple(int(s) for s in stages)
  except (TypeError, ValueError):
    raise ValueError(f"fpn.stages must be 3 stage numbers, got {stages!r}")
  if (len(st) != 3 or any(isinstance(s, bool) for s in stages)
      or st[0] not in (1, 2) or st != (st[0], st[0] + 1, st[0] + 2)):
    raise ValueError("fpn.stages must be (1, 2, 3) or (2, 3, 4): three "
                     f"consecutive backbone stages, got {stages!r}")
  return st


class RecurrentDetector(nn.Module):
  """RVT (temporal='lstm') or SSMS (temporal='s5') with a YOLOX head.

  Attributes:
    num_classes: object classes C.
    embed_dim: backbone E (stage dims E * (1, 2, 4, 8)).
    dim_head: attention channels per head.
    fpn_depth: PAFPN depth multiplier (0.33 for T/S, 0.67 for B).
    partition_split: stage-4 partitions per axis.
    in_channels: input channels (2 * n_bins).
    temporal: "lstm" or "s5".
    lstm_scan: LSTM time loop as lax.scan instead of a Python loop.
    s5_kwargs: keyword arguments of S5Block (scan, carry_bug, bandlimit,
      discretization, step_scale); None for its defaults.
    layer_scale_init: initial LayerScale gamma of the backbone's attention
      blocks (RVT and SSMS: 1e-5).
    fpn_stages: the backbone stages the neck fuses, see check_fpn_stages
      ((2, 3, 4) = strides 8 / 16 / 32, RVT and SSMS).
    head_hidden: hidden channels of the YOLOX head; 0 = RVT's rule,
      256 * C_last / 1024 (64 for RVT-T, 32 for the E = 16 CPU model).
  """
  num_classes: int
  embed_dim: int
  dim_head: int
  fpn_depth: float
  partition_split: int = 1
  in_channels: int = 20
  temporal: str = "lstm"
  lstm_scan: bool = False
  s5_kwargs: Any = None
  layer_scale_init: float = attention_lib.LAYER_SCALE_INIT
  fpn_stages: Tuple[int, ...] = FPN_STAGES
  head_hidden: int = 0

  @property
  def head_strides(self) -> Tuple[int, ...]:
    """The head levels' strides in input pixels, e.g. (8, 16, 32)."""
    return tuple(backbone_lib.STRIDES[s - 1]
                 for s in check_fpn_stages(self.fpn_stages))

  def _backbone(self, name: Optional[str] = None):
    return backbone_lib.RecurrentBackbone(
        embed_dim=self.embed_dim, dim_head=self.dim_head,
        partition_split=self.partition_split, in_channels=self.in_channels,
        temporal=self.temporal, lstm_scan=self.lstm_scan,
        s5_kwargs=self.s5_kwargs, layer_scale_init=self.layer_scale_init,
        name=name)

  @property
  def stage_dims(self) -> Tuple[int, ...]:
    return tuple(self.embed_dim * m for m in (1, 2, 4, 8))

  def initial_state(self, batch: int, height: int,
                    width: int) -> Tuple[Any, ...]:
    """Zero recurrent state; a pure function of the config (no params).

    Args:
      batch: B.
      height, width: input size in pixels (before padding).
    Returns:
      4-tuple of stage states (LSTM: (h, c) float32 [B, h_s, w_s, C_s];
      S5: complex64 [B, h_s, w_s, P_s]).
    """
    return backbone_lib.initial_state(self.temporal, self.stage_dims, batch,
                                      height, width, self.partition_split)

  def anchor_grids(self, height: int,
                   width: int) -> Tuple[np.ndarray, np.ndarray]:
    """Anchor cells and strides of the head for an input size.

    Args:
      height, width: input size in pixels (before padding).
    Returns:
      (grids float32 [A, 2] = cell (column, row), strides float32 [A]), in
      the head's anchor order; see yolox_head.make_grids.
    """
    hp, wp = backbone_lib.padded_hw(height, width, self.partition_split)
    return yolox_head.make_grids(
        yolox_head.feature_hw_for_input(hp, wp, self.head_strides),
        self.head_strides)

  @nn.compact
  def __call__(self, x: jax.Array, state: Any, reset: jax.Array,
               train: bool = False,
               head_steps: Optional[Sequence[int]] = None
               ) -> Tuple[jax.Array, Any]:
    """Runs a chunk.

    Args:
      x: float32 [L, B, H, W, in_channels] stacked histograms (counts as
        floats; any H, W, zero-padded bottom/right inside).
      state: from `initial_state` or the previous chunk.
      reset: bool [L, B]; True at (t, b) zeroes sequence b's state before
        step t (first chunk of a new sequence: reset[0] = True).
      train: BatchNorm uses batch statistics (pass
        mutable=['batch_stats'] to apply) when True.
      head_steps: static step indices at which to run neck and head (RVT
        runs them only on labelled frames); None = all L steps.
    Returns:
      (raw, new_state): raw float32 [L', B, A, 5 + num_classes] undecoded
      head outputs per step ([t_x, t_y, t_w, t_h, obj, cls...]), L' = L or
      len(head_steps); A = anchors of the padded input.
    """
    if x.ndim != 5:
      raise ValueError(f"detector input must be [L, B, H, W, C], got "
                       f"{x.shape}")
    l, b = x.shape[:2]
    if head_steps is not None:
      steps = [int(t) for t in head_steps]
      if not steps or any(t < 0 or t >= l for t in steps):
        raise ValueError(f"head_steps {head_steps} must be non-empty "
                         f"indices into L = {l}")
    feats, new_state = self._backbone(name="backbone")(x, state, reset)
    stages = check_fpn_stages(self.fpn_stages)
    feats = [feats[s - 1] for s in stages]
    if head_steps is not None:
      feats = [f[np.asarray(steps)] for f in feats]
      l = len(steps)
    chans = tuple(self.stage_dims[s - 1] for s in stages)
    flat = [f.reshape((l * b,) + f.shape[2:]) for f in feats]
    p = pafpn.YOLOPAFPN(in_channels=chans, depth=self.fpn_depth,
                        name="fpn")(flat, train)
    raw = yolox_head.YOLOXHead(
        num_classes=self.num_classes,
        width=(self.head_hidden / 256 if self.head_hidden
               else chans[-1] / 1024),
        in_channels=chans, strides=self.head_strides, name="head")(p, train)
    return raw.reshape((l, b) + raw.shape[1:]), new_state


def from_config(config: ml_collections.ConfigDict) -> RecurrentDetector:
  """Builds the detector from a model config (see evdg.models.presets).

  Args:
    config: ConfigDict with `num_classes`, `backbone` (embed_dim, dim_head,
      partition_split, in_channels, temporal, lstm_scan, s5) and `fpn`
      (depth; stages, default (2, 3, 4)); optional `head.hidden` (0 =
      RVT's width rule).
  Returns:
    An unbound RecurrentDetector.
  """
  bb = config.backbone
  if bb.temporal not in backbone_lib.TEMPORAL_KINDS:
    raise ValueError(f"backbone.temporal must be one of "
                     f"{backbone_lib.TEMPORAL_KINDS}, got {bb.temporal!r}")
  ls_init = bb.get("layer_scale_init", attention_lib.LAYER_SCALE_INIT)
  if (isinstance(ls_init, bool) or not isinstance(ls_init, (int, float))
      or not np.isfinite(ls_init) or ls_init < 0):
    raise ValueError("backbone.layer_scale_init must be a finite number >= "
                     f"0, got {ls_init!r}")
  head = config.get("head", None)
  hidden = 0 if head is None else head.get("hidden", 0)
  if isinstance(hidden, bool) or not isinstance(hidden, int) or hidden < 0:
    raise ValueError(f"head.hidden must be an int >= 0 (0 = RVT's width "
                     f"rule), got {hidden!r}")
  s5_kwargs = None
  if bb.temporal == "s5":
    s5_kwargs = dict(bb.s5.to_dict())
  return RecurrentDetector(
      num_classes=int(config.num_classes), embed_dim=int(bb.embed_dim),
      dim_head=int(bb.dim_head), fpn_depth=float(config.fpn.depth),
      partition_split=int(bb.partition_split),
      in_channels=int(bb.in_channels), temporal=bb.temporal,
      lstm_scan=bool(bb.lstm_scan), s5_kwargs=s5_kwargs,
      layer_scale_init=float(ls_init),
      fpn_stages=check_fpn_stages(config.fpn.get("stages", FPN_STAGES)),
      head_hidden=hidden)


def param_count(variables: Any) -> int:
  """Number of trainable parameters (the `params` collection only)."""
  return int(sum(np.prod(a.shape) for a in
                 jax.tree.leaves(variables["params"])))


def abstract_variables(model: RecurrentDetector, height: int, width: int,
                       batch: int = 1, steps: int = 1) -> Any:
  """Variable shapes via jax.eval_shape (no real initialisation).

  Args:
    model: the detector.
    height, width: input size in pixels.
    batch, steps: B and L of the dummy chunk.
  Returns:
    A pytree of jax.ShapeDtypeStruct with `params` and `batch_stats`.
  """
  x = jax.ShapeDtypeStruct((steps, batch, height, width, model.in_channels),
                           jnp.float32)
  reset = jax.ShapeDtypeStruct((steps, batch), jnp.bool_)
  state = jax.eval_shape(lambda: model.initial_state(batch, height, width))
  return jax.eval_shape(
      lambda k, x, s, r: model.init(k, x, s, r, train=False),
      jax.random.key(0), x, state, reset)


def uses_s5(config: ml_collections.ConfigDict) -> bool:
  """Whether a model config's backbone recurs through S5 layers (SSMS),
  which the H2 regulariser and the window-length step scale apply to."""
  return config.backbone.temporal == "s5"
