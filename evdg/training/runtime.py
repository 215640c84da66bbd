"""What the running process is made of: the memory allocator in use, and
the XLA:CPU options of the training step.

XLA:CPU allocates and frees the training step's large activation buffers
every step. glibc's malloc hands such buffers back to the operating system
each time, so every step pays page faults to get them back; a caching
allocator (tcmalloc, mimalloc) keeps them, which makes a CPU training step
faster and leaves the numbers unchanged (measured: benchmarks/RESULTS.md,
2026-12-16, "Allocator"). `run.sh` preloads one (`EVDG_ALLOCATOR`); this
module tells which one the process actually got, so logs and benchmark
headers can say it.

XLA:CPU (jax 0.10.2) hands matrix products, reductions and convolutions to
YNNPACK, whose convolutions (most of all their weight gradients) are slower
on the 2-core CPU machines than XLA's own (Eigen) ones.
`train_compiler_options` keeps YNNPACK for products and reductions and
leaves convolutions to XLA; the numbers change only by float32 rounding
(measured: benchmarks/RESULTS.md, 2026-12-17, "the default training step").
"""

from __future__ import annotations

import os
import pathlib

# XLA:CPU's default YNNPACK fusion kinds are REDUCE, INDIVIDUAL_DOT and
# INDIVIDUAL_CONVOLUTION; the training step drops the last.
_YNN_FUSION_TYPE = "xla_cpu_experimental_ynn_fusion_type"
CPU_TRAIN_COMPILER_OPTIONS = {
    _YNN_FUSION_TYPE: ("LIBRARY_FUSION_TYPE_REDUCE,"
                       "LIBRARY_FUSION_TYPE_INDIVIDUAL_DOT"),
}


def train_compiler_options(platform: str) -> dict[str, str]:
  """XLA compiler options for the jitted training step on `platform`.

  Args:
    platform: the devices' platform ("cpu", "gpu", "tpu").

  Returns:
    `CPU_TRAIN_COMPILER_OPTIONS` on "cpu", minus any option the user set in
    XLA_FLAGS (theirs wins); {} elsewhere.
  """
  if platform != "cpu":
    return {}
  xla_flags = os.environ.get("XLA_FLAGS", "")
  return {k: v for k, v in CPU_TRAIN_COMPILER_OPTIONS.items()
          if f"--{k}" not in xla_flags}

# Library-name fragments of the allocators run.sh may preload.
_KNOWN = (("libtcmalloc", "tcmalloc"), ("libmimalloc", "mimalloc"),
          ("libjemalloc", "jemalloc"))


def active_allocator(maps_path: str = "/proc/self/maps") -> str:
  """The malloc implementation mapped into this process.

  Args:
    maps_path: the process's memory map (Linux); a parameter for tests.

  Returns:
    "tcmalloc", "mimalloc" or "jemalloc" when one of them is loaded, else
    "glibc" (also where /proc is missing, e.g. macOS: "system").
  """
  path = pathlib.Path(maps_path)
  if not path.exists():
    return "system"
  text = path.read_text()
  for fragment, name in _KNOWN:
    if fragment in text:
      return name
  return "glibc"
