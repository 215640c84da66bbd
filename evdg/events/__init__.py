"""Events: the DVS simulator, stacked histograms and event file I/O.

Public names are imported lazily so that `import evdg.events` stays cheap and
each submodule loads only when used.
"""

import importlib

from evdg.events.types import EVENT_DTYPE, empty_events, make_events

_LAZY = {
    # simulator.py: CARLA-semantics DVS simulation (JAX core + host API).
    "simulate": "simulator",
    "log_intensity": "simulator",
    "rgb_to_gray": "simulator",
    "DVSSimulator": "simulator",
    # histogram.py: stacked histograms inside jit.
    "stacked_histogram": "histogram",
    "stacked_histogram_jax": "histogram",
    # io.py: real-data formats (any event file: read_events / open_events).
    "read_events": "io",
    "open_events": "io",
    "detect_format": "io",
    "write_events": "io",
    "read_dat": "io",
    "write_dat": "io",
    "dat_header": "io",
    "DatFile": "io",
    "BBOX_DTYPE": "io",
    "normalize_boxes": "io",
    "read_boxes_npy": "io",
    "CARLA_DVS_DTYPE": "io",
    "decode_carla_dvs": "io",
    "encode_carla_dvs": "io",
    # windows.py: a recording streamed as consecutive windows.
    "event_windows": "windows",
    "dat_windows": "windows",
    "window_span": "windows",
    # event_file.py: the interface every format implements.
    "EventFile": "event_file",
    "pad_events": "padding",
    "bucket_size": "padding",
    "stacked_histogram_batch": "histogram",
}

__all__ = ["EVENT_DTYPE", "empty_events", "make_events", *_LAZY]


def __getattr__(name):
  if name in _LAZY:
    module = importlib.import_module(f"evdg.events.{_LAZY[name]}")
    return getattr(module, name)
  raise AttributeError(f"module 'evdg.events' has no attribute {name!r}")
