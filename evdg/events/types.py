"""Event record types shared by the simulator, the histograms and the I/O.

At rest, events are a NumPy structured array sorted by time:
  t: int64 microseconds, x/y: uint16 pixel column/row, p: uint8 polarity
  (0 = OFF, 1 = ON).
"""

import numpy as np

EVENT_DTYPE = np.dtype([("t", "<i8"), ("x", "<u2"), ("y", "<u2"),
                        ("p", "u1")])


def empty_events() -> np.ndarray:
  """A zero-length event array of `EVENT_DTYPE`."""
  return np.zeros((0,), EVENT_DTYPE)


def _check_column(name: str, a: np.ndarray, dtype: np.dtype) -> None:
  """Raises unless every value of `a` converts exactly to `dtype`.

  NumPy's assignment casts wrap (x = 70000 -> 4464, x = -1 -> 65535) and
  truncate (t = 1.5 -> 1) silently; an event stored so is a wrong event.
  """
  if a.dtype.kind not in "biuf":
    raise ValueError(f"event column {name} has dtype {a.dtype}, not a number")
  if not a.size or a.dtype.kind == "b":
    return
  info = np.iinfo(dtype)
  if a.dtype.kind == "f":
    bad = ~np.isfinite(a) | (a != np.floor(a))
    if bad.any():
      k = int(np.argmax(bad))
      raise ValueError(f"event column {name} holds the non-integer value "
                       f"{a[k].item()!r} at index {k}")
  lo, hi = a.min(), a.max()
  if lo < info.min or hi > info.max:
    k = int(np.argmax((a < info.min) | (a > info.max)))
    raise ValueError(f"event column {name} holds {a[k].item()!r} at index "
                     f"{k}, outside the {np.dtype(dtype).name} range "
                     f"[{info.min}, {info.max}] of EVENT_DTYPE")


def make_events(t, x, y, p) -> np.ndarray:
  """Packs column arrays (same length N) into `EVENT_DTYPE` [N].

  Columns may be of any integer or bool dtype, or float holding whole
  values. Values that `EVENT_DTYPE` cannot hold (t outside int64, x/y
  outside 0..65535, p outside 0..255) or fractional values are refused
  rather than wrapped or truncated. Polarity is stored as given: readers
  and the histogram check that it is 0 (OFF) or 1 (ON). Does not sort.

  Raises:
    ValueError: columns of different lengths, or values as above.
  """
  t, x, y, p = (np.asarray(a) for a in (t, x, y, p))
  n = t.shape[0] if t.ndim else -1
  if not all(a.shape == (n,) for a in (t, x, y, p)):
    raise ValueError("event columns must be 1-D of equal length, got shapes "
                     f"{[a.shape for a in (t, x, y, p)]}")
  for name, a in (("t", t), ("x", x), ("y", y), ("p", p)):
    _check_column(name, a, EVENT_DTYPE[name])
  ev = np.empty((n,), EVENT_DTYPE)
  ev["t"], ev["x"], ev["y"], ev["p"] = t, x, y, p
  return ev
