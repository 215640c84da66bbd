"""A closed-loop adaptive sensor: thresholds that track an event-rate budget.

Event cameras ship with an event-rate controller (Prophesee's "ERC" drops
events above a budget; bias tuning does it at the source): when a scene
gets busy, the contrast thresholds go up, when it gets quiet they come
down. `RateController` is such a loop at the source. After each window it
reads the window's event rate r and scales both thresholds by

    (r / target) ** gain      (clipped to [th_min, th_max])

so their ratio (an asymmetric pair stays asymmetric) and the refractory
period are kept; an empty window counts as r = target / 4 (thresholds go
down). The next window is simulated with the new setting, the DVS state
carried (`data_pipeline.resimulation.resimulate_closed_loop` through
`ResimulatedDataset.closed_loop`), as a real
sensor's biases are reprogrammed between two readouts.

`run_adaptive` streams every sequence of a split through a detector with
the controller in the loop, and as baselines under fixed symmetric
thresholds; it reports the AP and the mean event rate of each, and the AP
of the fixed settings interpolated at the adaptive run's mean rate (linear
in log rate between the two fixed settings that bracket it): does the
detector gain from adapting, at the same event budget? The command line is
`python -m evdg.adaptive` (docs/sensitivity.md).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import pathlib
import time
from typing import Any, Callable, Sequence

import numpy as np

from evdg.applications import plotting
from evdg.applications import sensitivity as maps_lib
from evdg.core import sensors
from evdg.data import input_pipeline
from evdg.evaluation import streaming as evaluation

# What an empty window counts as, relative to the target rate: the
# thresholds come down by (1/4) ** gain.
EMPTY_RATIO = 0.25


@dataclasses.dataclass(frozen=True)
class RateController:
  """Per-window threshold control towards an event-rate budget.

  Attributes:
    target_rate: the budget, events per second (> 0), counted on the
      stored grid as the dataset stores them.
    gain: exponent of the rate ratio per window, in (0, 2]; 1 jumps to the
      threshold that would have hit the budget if the rate scaled as
      1 / threshold, 0.5 moves half-way in log units (damped).
    th_min, th_max: the thresholds' range (log-intensity units), 0 < min <
      max.
  """

  target_rate: float
  gain: float = 0.5
  th_min: float = 0.1
  th_max: float = 2.0

  def __post_init__(self):
    for name in ("target_rate", "gain", "th_min", "th_max"):
      v = getattr(self, name)
      if isinstance(v, bool) or not isinstance(v, (int, float)) or not (
          math.isfinite(v)):
        raise ValueError(f"{name} must be a finite number, got {v!r}")
    if self.target_rate <= 0:
      raise ValueError(f"target_rate must be > 0 events/s, got "
                       f"{self.target_rate}")
    if not 0 < self.gain <= 2:
      raise ValueError(f"gain must be in (0, 2], got {self.gain}")
    if not 0 < self.th_min < self.th_max:
      raise ValueError(f"need 0 < th_min < th_max, got {self.th_min}, "
                       f"{self.th_max}")

  def next_setting(self, sensor: sensors.SensorConfig, n_events: int,
                   window_s: float) -> sensors.SensorConfig:
    """The setting of the next window.

    Args:
      sensor: the setting of the window just read.
      n_events: its number of events.
      window_s: its length in seconds (> 0).

    Returns:
      `sensor` with both thresholds scaled by (rate / target) ** gain
      (their ratio kept, each clipped to [th_min, th_max]; when a clip
      bites, the factor is reduced so the ratio still holds), named by
      `sensitivity_maps.setting_name`.
    """
    rate = n_events / window_s
    ratio = rate / self.target_rate if rate > 0 else EMPTY_RATIO
    f = ratio ** self.gain
    lo, hi = sorted((sensor.pos_threshold, sensor.neg_threshold))
    # One factor for both, so the pair keeps its ratio inside the range.
    f = min(max(f, self.th_min / lo), self.th_max / hi)
    new = dataclasses.replace(sensor, pos_threshold=sensor.pos_threshold * f,
                              neg_threshold=sensor.neg_threshold * f)
    return dataclasses.replace(new, name=maps_lib.setting_name(new))


def at_rate(points: Sequence[tuple[float, float | None]],
            rate: float) -> float | None:
  """AP of fixed settings at an event rate: linear in log rate between the
  two points (rate, AP) that bracket `rate`; None outside their range or
  when a bracketing AP is None."""
  pts = sorted((r, a) for r, a in points if r > 0)
  for (r0, a0), (r1, a1) in zip(pts, pts[1:]):
    if r0 <= rate <= r1:
      if a0 is None or a1 is None:
        return None
      if r1 == r0:
        return a0
      u = (math.log(rate) - math.log(r0)) / (math.log(r1) - math.log(r0))
      return a0 + u * (a1 - a0)
  return None


def _rate(frames) -> float:
  rates = [len(f["events"]) * 1e6 / (f["t_end_us"] - f["t_start_us"])
           for f in frames]
  return float(np.mean(rates)) if rates else 0.0


def run_adaptive(data, split: str, controller: RateController,
                 initial: sensors.SensorConfig,
                 fixed_thresholds: Sequence[float], *, model, variables,
                 eval_cfg, data_cfg, height: int, width: int,
                 num_classes: int, train_sequences: str = "",
                 log: Callable[..., object] = print) -> dict[str, Any]:
  """Evaluates a detector with the controller in the loop and under fixed
  settings.

  Args:
    data: a `data_pipeline.resimulated_source.ResimulatedDataset` (its
      `closed_loop` split runs the controller; its settings splits give
      the fixed baselines).
    split: the split streamed.
    controller: the rate controller.
    initial: the first window's setting (its FoV, refractory period and
      log_eps are kept throughout).
    fixed_thresholds: symmetric thresholds of the baselines (each with the
      initial setting's refractory period and FoV).
    model, variables, eval_cfg, data_cfg, height, width, num_classes,
      train_sequences, log: as `sensitivity_maps.run_grid`.

  Returns:
    {"adaptive": {AP, AP50, events_per_s, th_mean, th_min, th_max,
    windows}, "fixed": [{th, AP, AP50, events_per_s, windows}],
    "fixed_at_rate": {AP, AP50} interpolated at the adaptive mean rate (None
    outside the fixed settings' rates), "trace": per sequence the
    per-window th_p and events/s, "seconds"}.
  """
  t0 = time.perf_counter()
  kw = dict(eval_cfg=eval_cfg, data_cfg=data_cfg, height=height,
            width=width)
  mkw = dict(eval_cfg=eval_cfg, height=height, width=width,
             num_classes=num_classes)
  src = data.closed_loop(split, initial, controller.next_setting)
  frames, step = evaluation.predict_split(model, variables, src, src.NAME,
                                          with_events=True, **kw)
  m = evaluation.config_metrics(frames, **mkw)
  trace: dict[str, dict[str, list[float]]] = {}
  for sid in src.sequences(src.NAME):
    w, used = src.run(sid)
    trace[sid] = {"th_p": [float(s.pos_threshold) for s in used],
                  "th_n": [float(s.neg_threshold) for s in used],
                  "events_per_s": [len(e) * 1e6 / data.window_us()
                                   for e in w.events]}
  ths = [t for tr in trace.values() for t in tr["th_p"]]
  adaptive = {"AP": m["AP"], "AP50": m["AP50"], "events_per_s": _rate(frames),
              "th_mean": float(np.mean(ths)) if ths else None,
              "th_min": float(min(ths)) if ths else None,
              "th_max": float(max(ths)) if ths else None,
              "windows": len(frames)}
  log(f"  adaptive: AP {adaptive['AP']}, {adaptive['events_per_s']:.0f} "
      "events/s")
  fixed = []
  for th in fixed_thresholds:
    s = dataclasses.replace(initial, pos_threshold=float(th),
                            neg_threshold=float(th))
    s = dataclasses.replace(s, name=maps_lib.setting_name(s))
    fsrc = input_pipeline.open_split(data, split, [s.name], train_sequences)
    ff, step = evaluation.predict_split(model, variables, fsrc, s.name,
                                        eval_step=step, with_events=True, **kw)
    fm = evaluation.config_metrics(ff, **mkw)
    fixed.append({"th": float(th), "AP": fm["AP"], "AP50": fm["AP50"],
                  "events_per_s": _rate(ff), "windows": len(ff)})
    log(f"  fixed th {th:g}: AP {fm['AP']}, {fixed[-1]['events_per_s']:.0f} "
        "events/s")
  rate = adaptive["events_per_s"]
  return {
      "adaptive": adaptive, "fixed": fixed,
      "fixed_at_rate": {k: at_rate([(f["events_per_s"], f[k]) for f in fixed],
                                   rate) for k in ("AP", "AP50")},
      "trace": trace, "seconds": time.perf_counter() - t0}


def write_adaptive(workdir, name: str, result: dict[str, Any]) -> str:
  """Writes `workdir/adaptive_<name>.json`; returns its path."""
  path = os.path.join(workdir, f"adaptive_{name}.json")
  pathlib.Path(path).write_text(json.dumps(result, indent=1))
  return path


def plot_adaptive(result: dict[str, Any], path) -> str:
  """Left: AP against the mean event rate, the fixed thresholds as a line
  and the adaptive run as a star; right: the threshold each window was
  simulated with, one line per sequence."""
  plt = plotting.pyplot()
  fig, (a, b) = plt.subplots(1, 2, figsize=(9, 3.4))
  pct = lambda v: float("nan") if v is None else 100 * v
  fx = sorted(result["fixed"], key=lambda f: f["events_per_s"])
  a.plot([f["events_per_s"] for f in fx], [pct(f["AP"]) for f in fx], "o-",
         label="fixed thresholds")
  for f in fx:
    a.annotate(f"{f['th']:g}", (f["events_per_s"], pct(f["AP"])),
               fontsize=7, xytext=(3, 3), textcoords="offset points")
  ad = result["adaptive"]
  a.plot([ad["events_per_s"]], [pct(ad["AP"])], "*", ms=13,
         label="adaptive")
  a.set_xscale("log")
  a.set_xlabel("mean events per second")
  a.set_ylabel("AP (%)")
  a.grid(alpha=0.3)
  a.legend(fontsize=7)
  for sid, tr in result["trace"].items():
    b.plot(np.arange(len(tr["th_p"])), tr["th_p"], lw=1, label=sid)
  b.set_xlabel("window")
  b.set_ylabel("threshold (log units)")
  b.grid(alpha=0.3)
  if len(result["trace"]) <= 8:
    b.legend(fontsize=6)
  meta = result.get("meta", {})
  fig.suptitle(f"Adaptive thresholds, budget {meta.get('target_rate', 0):g} "
               "events/s", fontsize=9)
  fig.tight_layout()
  fig.savefig(str(path), dpi=110)
  plt.close(fig)
  return str(path)
