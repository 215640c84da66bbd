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


def make_events(t, x, y, p) -> np.ndarray:
  """Packs column arrays (any integer dtype, same length N) into `EVENT_DTYPE`
  [N]. Does not sort."""
  t, x, y, p = (np.asarray(a) for a in (t, x, y, p))
  n = t.shape[0]
  if not all(a.shape == (n,) for a in (x, y, p)):
    raise ValueError("event columns must be 1-D of equal length, got shapes "
                     f"{[a.shape for a in (t, x, y, p)]}")
  ev = np.empty((n,), EVENT_DTYPE)
  ev["t"], ev["x"], ev["y"], ev["p"] = t, x, y, p
  return ev
