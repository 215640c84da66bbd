"""Padding event windows to fixed lengths, on the host (NumPy only).

Inside jit every window of a batch has the same number of event slots, a
power of two (`bucket_size`), with a validity mask; `pad_events` fills one
window's slots with int32 microseconds from the window start, so no event
time passes through floats. The training and evaluation batches
(`evdg.data.input_pipeline.collate`) and the host histogram
(`evdg.events.histogram.stacked_histogram`) both pad this way. No JAX here:
data loaders and config checks import it cheaply.
"""

from __future__ import annotations

import numpy as np

from evdg.events.types import EVENT_DTYPE

# Relative times (us) must stay below this: int32 products `dt * n_bins` do
# not overflow and the float32 estimate of a bin stays within one of the
# exact quotient (4.19 s, far beyond a detector window).
MAX_ABS_REL_US = 1 << 22
# The smallest padded length.
MIN_BUCKET = 1024


def bucket_size(n: int, minimum: int = MIN_BUCKET) -> int:
  """The padded length for `n` events: the next power of two, >= minimum.

  The one rule for padded event counts (the host histogram and the
  training / evaluation batches, whose `minimum` is `data.min_events`).
  """
  return max(int(minimum), 1 << max(int(n) - 1, 0).bit_length())


def check_events(events: np.ndarray) -> None:
  """Raises ValueError unless `events` is a 1-D `EVENT_DTYPE` array."""
  if not isinstance(events, np.ndarray) or events.dtype != EVENT_DTYPE:
    got = getattr(events, "dtype", type(events))
    raise ValueError(f"events must be a NumPy array of EVENT_DTYPE "
                     f"{EVENT_DTYPE}, got {got}")
  if events.ndim != 1:
    raise ValueError(f"events must be 1-D, got shape {events.shape}")


def pad_events(events: np.ndarray, n: int, t_start_us: int,
               out: dict[str, np.ndarray] | None = None
               ) -> dict[str, np.ndarray]:
  """Pads an event array to a fixed length with a validity mask.

  Args:
    events: `EVENT_DTYPE` [K], K <= n; times int64 us, within +-2^22 us
      (4.19 s) of `t_start_us`.
    n: padded length.
    t_start_us: int, the origin of the relative times (the window start).
    out: optional arrays to fill instead of new ones (e.g. rows of a
      batch): 't', 'x', 'y', 'p', 'valid', each of length n and zero.

  Returns:
    A dict of NumPy arrays of length n (`out` when given): 't' int32
    microseconds relative to `t_start_us`, 'x', 'y' uint16, 'p' uint8,
    'valid' bool (True for the first K entries). Padded entries are zero.

  Raises:
    ValueError: on a wrong dtype, K > n, or times too far from the origin
      (see MAX_ABS_REL_US).
  """
  check_events(events)
  k = events.shape[0]
  if k > n:
    raise ValueError(f"{k} events do not fit in a padded length of {n}")
  rel = events["t"] - np.int64(t_start_us)
  if k and np.abs(rel).max() >= MAX_ABS_REL_US:
    raise ValueError(
        f"event times must lie within {MAX_ABS_REL_US} us of t_start_us "
        f"(int32 binning is exact only there), got offsets in "
        f"[{rel.min()}, {rel.max()}] us")
  if out is None:
    out = {
        "t": np.zeros((n,), np.int32),
        "x": np.zeros((n,), np.uint16),
        "y": np.zeros((n,), np.uint16),
        "p": np.zeros((n,), np.uint8),
        "valid": np.zeros((n,), bool),
    }
  out["t"][:k] = rel
  out["x"][:k] = events["x"]
  out["y"][:k] = events["y"]
  out["p"][:k] = events["p"]
  out["valid"][:k] = True
  return out
