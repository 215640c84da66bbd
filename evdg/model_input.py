"""What the detector sees, made inside jit from a collated batch.

Training and evaluation share these two steps:

* `event_histograms`: the padded events of every (row, step) of a batch
  (`input_pipeline.collate`: int32 microseconds from each window's start)
  -> stacked histograms, float32 [B, L, H, W, 2 * n_bins] (NHWC per step);
  a batch from a source that supplies its histograms ready made (RVT's
  preprocessed data) has `histograms` uint8 [B, L, 2 n_bins, H, W]
  instead, which are only transposed and cast;
* `reset_mask`: which rows start a new sequence -> the per-step reset flags
  the recurrent detector takes.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from evdg.events import histogram


def event_histograms(batch, *, height: int, width: int, n_bins: int,
                     clip: int, binning: str,
                     dtype: jnp.dtype | None = jnp.float32) -> jax.Array:
  """Padded events [B, L, N] -> model input [B, L, H, W, 2*n_bins].

  Args:
    batch: a collated batch with `events` ({t, x, y, p, valid}, each
      [B, L, N]) and `window_us` (int32 [B, L] window lengths), or with
      given `histograms` (uint8 [B, L, 2 n_bins, H, W], used as stored:
      `clip` and `binning` were the preprocessing's business).
    height, width: the input size in pixels.
    n_bins, clip, binning: the histogram settings (`config.data`).
    dtype: of the result, float32 (what the detector takes), or None for
      the counts as made (uint8; given histograms keep their dtype): the
      training step augments those, a quarter of the bytes, and casts
      after.

  Raises:
    ValueError: given histograms whose shape is not [.., 2 n_bins, height,
      width] (at trace time; the data source checks this first, with the
      file's name).
  """
  if "histograms" in batch:
    given = batch["histograms"]
    want = (2 * n_bins, height, width)
    if tuple(given.shape[2:]) != want:
      raise ValueError(f"given histograms are [C, H, W] = "
                       f"{tuple(given.shape[2:])}, the model expects "
                       f"{want} (data.n_bins={n_bins})")
    return jnp.moveaxis(given, 2, -1).astype(dtype or given.dtype)
  hist = histogram.stacked_histogram_batch(
      batch["events"], batch["window_us"], height=height, width=width,
      n_bins=n_bins, clip=clip, binning=binning, channels_last=True)
  return hist if dtype is None else hist.astype(dtype)


def reset_mask(reset_rows: jax.Array, seq_len: int) -> jax.Array:
  """bool [B] 'reset before the chunk' -> bool [L, B] (True only at l=0)."""
  first = jnp.arange(seq_len)[:, None] == 0
  return first & reset_rows[None, :]
