"""Spatial augmentation of event-histogram sequences inside jit (RVT's recipe).

RVT (`uzh-rpg/RVT: data/utils/augmentor.py`; docs/models.md) draws one
transform per sample and applies it to all L steps: a horizontal flip
(p = 0.5), then with p = 0.8 a zoom, zoom-in : zoom-out = 8 : 2 (so
P(in) = 0.64, P(out) = 0.16, P(none) = 0.2):
  zoom-in   f ~ U[1, 1.5]: a window (floor(H/f), floor(W/f)) placed so that
            it contains one box of the latest labelled frame (when it fits),
            cropped and resized back to (H, W) with nearest-exact sampling;
  zoom-out  f ~ U[1, 1.2]: the frame resized to (floor(H/f), floor(W/f)) and
            pasted on zeros at a uniform top-left corner.
RVT's streaming mode uses p_zoom = 0.5 with zoom-out only: `STREAM_CONFIG`.

Beyond RVT, a sample that draws no zoom may be translated instead (p =
`prob_shift`, off by default): the frame moves by whole pixels (dy, dx),
each uniform in [-round(shift_max * size), round(shift_max * size)], onto
zeros, as a camera aimed slightly elsewhere would see it. Unlike a zoom it
keeps every vehicle's size, speed and events per pixel.

Conventions. Histograms are [L, H, W, C] (NHWC per step), any dtype. Boxes
are float32 (x, y, w, h) in continuous pixel coordinates: pixel (i, j) covers
[j, j + 1) x [i, i + 1), a box covers [x, x + w) x [y, y + h). Every output
pixel samples one input pixel (nearest-exact: source = floor((dst + 0.5) *
in / out), PyTorch's rule), and boxes go through the same map, so a pixel's
centre is inside the transformed box iff its source pixel's centre is inside
the original box. Boxes are then clipped to [0, W] x [0, H]; a box narrower
or lower than `min_box_size` becomes invalid and is zeroed.

Deviations from RVT, all so that boxes follow the pixels exactly: RVT flips
with x <- W - 1 - x - w and clamps boxes to W - 1 (a pixel-index convention),
and scales boxes by f while the image is scaled by W / floor(W / f); here the
flip is x <- W - x - w and boxes are scaled by the image's own factors. The
zoom-in box is drawn uniformly among the valid boxes of the latest labelled
step (RVT's `randint(0, n - 1)` never picks the last one unless n = 1).
RVT drops only zero-area boxes; `min_box_size` defaults to 1 px.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping

import jax
import jax.numpy as jnp

# Modes in the sampled parameters.
NONE, ZOOM_IN, ZOOM_OUT, SHIFT = 0, 1, 2, 3


@dataclasses.dataclass(frozen=True)
class AugmentConfig:
  """Augmentation settings; the defaults are RVT's random-access recipe."""
  enabled: bool = True            # False: the identity (evaluation).
  prob_hflip: float = 0.5
  prob_zoom: float = 0.8          # P(any zoom).
  zoom_in_weight: float = 8.0     # Relative weights of in vs out, given zoom.
  zoom_out_weight: float = 2.0
  zoom_in_min: float = 1.0        # f ~ U[min, max].
  zoom_in_max: float = 1.5
  zoom_out_min: float = 1.0
  zoom_out_max: float = 1.2
  min_box_size: float = 1.0       # px; smaller boxes become invalid.
  prob_shift: float = 0.0         # P(translation | no zoom drawn).
  shift_max: float = 0.0          # Largest shift, fraction of H and of W.

  def __post_init__(self):
    for name in ("prob_hflip", "prob_zoom", "prob_shift"):
      v = getattr(self, name)
      if not 0.0 <= v <= 1.0:
        raise ValueError(f"{name} must be in [0, 1], got {v}")
    if self.zoom_in_weight < 0 or self.zoom_out_weight < 0:
      raise ValueError("zoom weights must be >= 0, got "
                       f"{self.zoom_in_weight}, {self.zoom_out_weight}")
    if self.prob_zoom > 0 and self.zoom_in_weight + self.zoom_out_weight <= 0:
      raise ValueError("prob_zoom > 0 needs a positive zoom weight")
    for kind in ("in", "out"):
      lo = getattr(self, f"zoom_{kind}_min")
      hi = getattr(self, f"zoom_{kind}_max")
      if not 1.0 <= lo <= hi:
        raise ValueError(f"zoom_{kind} factors need 1 <= min <= max, got "
                         f"[{lo}, {hi}]")
    if self.min_box_size < 0:
      raise ValueError(f"min_box_size must be >= 0, got {self.min_box_size}")
    if not 0.0 <= self.shift_max < 1.0:
      raise ValueError(f"shift_max must be in [0, 1), got {self.shift_max}")

  @classmethod
  def from_dict(cls, d: Mapping[str, Any]) -> "AugmentConfig":
    """From a plain or ml_collections dict; unknown keys raise ValueError."""
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(d) - names
    if unknown:
      raise ValueError(f"unknown augmentation keys {sorted(unknown)}; "
                       f"allowed: {sorted(names)}")
    return cls(**dict(d))


RANDOM_CONFIG = AugmentConfig()
STREAM_CONFIG = AugmentConfig(prob_zoom=0.5, zoom_in_weight=0.0)
EVAL_CONFIG = AugmentConfig(enabled=False)


def _latest_labelled_box(key, boxes, valid):
  """A uniform valid box of the last step that has one; (box [4], found)."""
  has_any = jnp.any(valid, axis=1)                              # [L]
  steps = jnp.arange(valid.shape[0])
  last = jnp.max(jnp.where(has_any, steps, -1))
  found = last >= 0
  row = jnp.maximum(last, 0)
  logits = jnp.where(valid[row], 0.0, -jnp.inf)
  logits = jnp.where(found, logits, 0.0)  # avoid an all -inf categorical
  idx = jax.random.categorical(key, logits)
  return boxes[row, idx], found


def _window_start(u, lo_box, size_box, win, frame):
  """RVT's top-left sampling along one axis (so the window holds the box)."""
  span = jnp.maximum(win, size_box)
  lo = jnp.maximum(lo_box + size_box - span, 0.0)
  hi = jnp.maximum(jnp.minimum(lo_box + span, frame) - win, lo)
  start = jnp.floor(lo + (hi - lo) * u).astype(jnp.int32)
  return jnp.clip(start, 0, frame - win.astype(jnp.int32))


def sample_params(key: jax.Array, boxes: jax.Array, valid: jax.Array,
                  height: int, width: int,
                  config: AugmentConfig = RANDOM_CONFIG) -> dict:
  """Draws one sequence's transform.

  Args:
    key: a jax PRNG key.
    boxes: float32 [L, M, 4] (x, y, w, h), for the zoom-in window.
    valid: bool [L, M].
    height, width: frame size H, W (static).
    config: the probabilities and ranges.

  Returns:
    dict of scalars: 'flip' bool; 'mode' int32 (NONE, ZOOM_IN, ZOOM_OUT,
    SHIFT); 'win_h', 'win_w' int32 window size (H, W when no zoom); 'y0',
    'x0' int32 window top-left (the crop for zoom-in, the paste for
    zoom-out, the signed shift for SHIFT).
  """
  boxes, valid = jnp.asarray(boxes, jnp.float32), jnp.asarray(valid, bool)
  k = jax.random.split(key, 8)
  flip = jax.random.uniform(k[0]) < config.prob_hflip
  do_zoom = jax.random.uniform(k[1]) < config.prob_zoom
  total = config.zoom_in_weight + config.zoom_out_weight
  p_in = config.zoom_in_weight / total if total > 0 else 0.0
  is_in = jax.random.uniform(k[2]) < p_in
  box, found = _latest_labelled_box(k[3], boxes, valid)
  # RVT skips the zoom-in when no step has a box.
  mode = jnp.where(do_zoom, jnp.where(is_in, jnp.where(found, ZOOM_IN, NONE),
                                      ZOOM_OUT), NONE).astype(jnp.int32)
  lo = jnp.where(mode == ZOOM_IN, config.zoom_in_min, config.zoom_out_min)
  hi = jnp.where(mode == ZOOM_IN, config.zoom_in_max, config.zoom_out_max)
  f = jnp.where(mode == NONE, 1.0, lo + (hi - lo) * jax.random.uniform(k[4]))
  win_h = jnp.clip(jnp.floor(height / f), 1, height)
  win_w = jnp.clip(jnp.floor(width / f), 1, width)
  uy, ux = jax.random.uniform(k[5]), jax.random.uniform(k[6])
  # Boxes are placed on the flipped frame (RVT flips first).
  bx = jnp.where(flip, width - box[0] - box[2], box[0])
  in_y0 = _window_start(uy, box[1], box[3], win_h, height)
  in_x0 = _window_start(ux, bx, box[2], win_w, width)
  out_y0 = jnp.floor(uy * (height - win_h + 1)).astype(jnp.int32)
  out_x0 = jnp.floor(ux * (width - win_w + 1)).astype(jnp.int32)
  out_y0 = jnp.minimum(out_y0, height - win_h.astype(jnp.int32))
  out_x0 = jnp.minimum(out_x0, width - win_w.astype(jnp.int32))
  y0 = jnp.where(mode == ZOOM_IN, in_y0, jnp.where(mode == ZOOM_OUT, out_y0, 0))
  x0 = jnp.where(mode == ZOOM_IN, in_x0, jnp.where(mode == ZOOM_OUT, out_x0, 0))
  if config.prob_shift > 0 and config.shift_max > 0:
    # Its own key (k[7]), so the other draws stay those of RVT's recipe.
    ks = jax.random.split(k[7], 3)
    do_shift = (mode == NONE) & (jax.random.uniform(ks[0]) < config.prob_shift)
    def offset(key, size):
      most = round(config.shift_max * size)
      return jax.random.randint(key, (), -most, most + 1, jnp.int32)
    mode = jnp.where(do_shift, SHIFT, mode).astype(jnp.int32)
    y0 = jnp.where(do_shift, offset(ks[1], height), y0)
    x0 = jnp.where(do_shift, offset(ks[2], width), x0)
  return {"flip": flip, "mode": mode, "win_h": win_h.astype(jnp.int32),
          "win_w": win_w.astype(jnp.int32), "y0": y0.astype(jnp.int32),
          "x0": x0.astype(jnp.int32)}


def _axis_map(mode, start, win, size):
  """Per output index along one axis: (source index, inside, scale, offset).

  A continuous coordinate u maps to u * scale + offset (the same map as the
  pixels, so boxes follow them).
  """
  dst = jnp.arange(size, dtype=jnp.float32) + 0.5
  win_f = win.astype(jnp.float32)
  start_f = start.astype(jnp.float32)
  # Zoom-in: output samples the window, src = start + floor(dst * win/size).
  src_in = start + jnp.minimum(jnp.floor(dst * win_f / size).astype(jnp.int32),
                               win - 1)
  # Zoom-out: output [start, start + win) samples the frame.
  rel = dst - start_f
  src_out = jnp.minimum(jnp.floor(rel * size / win_f).astype(jnp.int32),
                        size - 1)
  inside_out = (rel >= 0) & (rel < win_f)
  ident = jnp.arange(size, dtype=jnp.int32)
  # Shift: output i samples i - start (start signed), zeros outside.
  src_shift = ident - start
  inside_shift = (src_shift >= 0) & (src_shift < size)
  src = jnp.where(mode == ZOOM_IN, src_in,
                  jnp.where(mode == ZOOM_OUT, src_out,
                            jnp.where(mode == SHIFT, src_shift, ident)))
  inside = jnp.where(mode == ZOOM_OUT, inside_out,
                     jnp.where(mode == SHIFT, inside_shift, True))
  scale = jnp.where(mode == ZOOM_IN, size / win_f,
                    jnp.where(mode == ZOOM_OUT, win_f / size, 1.0))
  offset = jnp.where(mode == ZOOM_IN, -start_f * size / win_f,
                     jnp.where((mode == ZOOM_OUT) | (mode == SHIFT), start_f,
                               0.0))
  return jnp.clip(src, 0, size - 1), inside, scale, offset


def apply_params(hist: jax.Array, boxes: jax.Array, valid: jax.Array,
                 params: Mapping[str, jax.Array],
                 min_box_size: float = 1.0):
  """Applies one sampled transform to every step of a sequence.

  Args:
    hist: [L, H, W, C] histograms (any dtype).
    boxes: float32 [L, M, 4] (x, y, w, h), continuous pixel coordinates.
    valid: bool [L, M].
    params: from `sample_params`.
    min_box_size: boxes with w or h below this (px) after clipping become
      invalid.

  Returns:
    (hist [L, H, W, C] same dtype, boxes float32 [L, M, 4] (zero where
    invalid), valid bool [L, M]).
  """
  _, height, width, _ = hist.shape
  mode, flip = params["mode"], params["flip"]
  src_y, in_y, sy, oy = _axis_map(mode, params["y0"], params["win_h"], height)
  src_x, in_x, sx, ox = _axis_map(mode, params["x0"], params["win_w"], width)
  # The flip comes first: output -> zoom map -> flipped frame -> original.
  src_x = jnp.where(flip, width - 1 - src_x, src_x)
  out = jnp.take(jnp.take(hist, src_y, axis=1), src_x, axis=2)
  inside = (in_y[:, None] & in_x[None, :])[None, :, :, None]
  out = jnp.where(inside, out, jnp.zeros((), hist.dtype))

  x, y, w, h = (boxes[..., i] for i in range(4))
  x = jnp.where(flip, width - x - w, x)
  x0 = jnp.clip(x * sx + ox, 0.0, width)
  x1 = jnp.clip((x + w) * sx + ox, 0.0, width)
  y0 = jnp.clip(y * sy + oy, 0.0, height)
  y1 = jnp.clip((y + h) * sy + oy, 0.0, height)
  new = jnp.stack([x0, y0, x1 - x0, y1 - y0], axis=-1)
  keep = (valid & (new[..., 2] >= min_box_size) & (new[..., 3] >= min_box_size)
          & (new[..., 2] > 0) & (new[..., 3] > 0))
  new = jnp.where(keep[..., None], new, 0.0).astype(jnp.float32)
  return out, new, keep


def augment_sequence(key: jax.Array, hist: jax.Array, boxes: jax.Array,
                     valid: jax.Array, config: AugmentConfig = RANDOM_CONFIG):
  """Draws one transform and applies it to all L steps; jittable.

  Args:
    key: a jax PRNG key (one per sequence).
    hist: [L, H, W, C] histograms (uint8 or float).
    boxes: float32 [L, M, 4] (x, y, w, h), top-left, continuous pixels.
    valid: bool [L, M].
    config: static settings; `enabled=False` returns the inputs unchanged.

  Returns:
    (hist, boxes, valid) with the same shapes and dtypes.
  """
  if not config.enabled:
    return hist, boxes, valid
  _, height, width, _ = hist.shape
  params = sample_params(key, boxes, valid, height, width, config)
  return apply_params(hist, boxes, valid, params, config.min_box_size)
