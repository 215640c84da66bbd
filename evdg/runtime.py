"""What the running process is made of: the memory allocator in use.

XLA:CPU allocates and frees the training step's large activation buffers
every step. glibc's malloc hands such buffers back to the operating system
each time, so every step pays ~10^6 page faults to get them back; a caching
allocator (tcmalloc, mimalloc) keeps them, which makes a CPU training step
~1.5x faster and leaves the numbers unchanged. `run.sh` preloads one
(`EVDG_ALLOCATOR`); this module tells which one the process actually got,
so logs and benchmark headers can say it.
"""

from __future__ import annotations

import pathlib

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
