"""evdg: sensor generalisation for event-based object detection in JAX/Flax.

Subpackages:
  evdg.sensors   sensor configurations (the paper's 14) and their validation.
  evdg.events    the DVS simulator, stacked histograms, event file I/O.
  evdg.models    RVT / SSMS recurrent detectors with a YOLOX head.
"""

__version__ = "0.1.0"
