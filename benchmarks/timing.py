"""Timing helper shared by the benchmark scripts."""

import statistics
import time
from typing import Callable


def median_seconds(fn: Callable[[], object], repeats: int) -> float:
  """Median wall time of `repeats` calls of `fn()` in seconds (call `fn`
  once before to exclude compilation; `fn` must block until done)."""
  times = []
  for _ in range(repeats):
    t0 = time.perf_counter()
    fn()
    times.append(time.perf_counter() - t0)
  return statistics.median(times)


def median_ms(fn: Callable[[], object], repeats: int) -> float:
  """Median wall time of `repeats` calls of `fn()` in milliseconds, each
  waited for with `jax.block_until_ready` (call `fn` once before)."""
  import jax  # pylint: disable=g-import-not-at-top
  return 1e3 * median_seconds(lambda: jax.block_until_ready(fn()), repeats)
