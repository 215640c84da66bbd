"""Sensor switches mid-stream: schedules, binned COCO after each switch.

A schedule is `;`-separated entries `SETTING@SECONDS` ("base@0;e3@0.25",
"base@0;th_p=0.3,th_n=0.3,refractory_us=1000,fov=90@0.25"): SETTING a
paper configuration name or a `sensors.parse_setting` setting (its commas
stay inside the entry), SECONDS the time from the sequence start at which
it takes over. The first entry is at 0; times increase strictly, lie inside
the sequence and fall on window boundaries (multiples of the label period;
the time is rounded to the microsecond, never to a boundary).

`run_switch` streams every sequence of a split through the detector under
the schedule (the recurrent state carried across the switch; the events
from `data_pipeline.resimulation.resimulate_schedule` through an
`input_pipeline.Dataset` whose names are schedules) and, as baselines,
under each setting held constant from the sequence start; for each switch
it scores, pooled over sequences, the windows between the neighbouring
switches in bins of time since the switch with the evaluation's COCO
protocol (`evaluation.config_metrics`). The command line is
`python -m evdg.switch` (docs/sensitivity.md).
"""

from __future__ import annotations

import json
import math
import os
import pathlib
import re
import time
from typing import Any, Callable, NamedTuple, Sequence

import numpy as np

from evdg.applications import plotting
from evdg.applications import sensitivity as maps_lib
from evdg.core import sensors
from evdg.data import input_pipeline
from evdg.evaluation import streaming as evaluation


class Entry(NamedTuple):
  """One schedule entry.

  Attributes:
    t_us: when it takes over, microseconds from the sequence start.
    sensor: the `SensorConfig`.
    label: its name in texts: the paper name or `setting_name`.
  """
  t_us: int
  sensor: sensors.SensorConfig
  label: str


def _label(sensor: sensors.SensorConfig) -> str:
  return maps_lib.paper_config(sensor) or maps_lib.setting_name(sensor)


def parse_schedule(text: str, *, period_us: int | None = None,
                   duration_us: int | None = None) -> tuple[Entry, ...]:
  """Reads a schedule ("base@0;e3@0.25", module docstring).

  Args:
    text: the schedule.
    period_us: the label period (us); switch times must be multiples.
    duration_us: the sequence length (us); switch times must be below it.

  Returns:
    The entries, sorted (as given).

  Raises:
    ValueError: an empty schedule or entry, an entry without `@SECONDS`, a
      time that is not a number, an unknown configuration or bad setting,
      a first entry not at 0, times not strictly increasing, a time
      outside the sequence or off a window boundary.
  """
  items = [t.strip() for t in str(text).split(";")]
  if not any(items):
    raise ValueError("empty schedule: give entries SETTING@SECONDS "
                     "separated by ';', e.g. base@0;e3@0.25")
  out = []
  for item in items:
    setting, at, when = item.rpartition("@")
    if not item or not at or not setting.strip():
      raise ValueError(f"schedule entry {item!r} is not SETTING@SECONDS "
                       "(entries are separated by ';', e.g. base@0;e3@0.25)")
    try:
      t_s = float(when)
    except ValueError:
      raise ValueError(f"schedule entry {item!r}: time {when.strip()!r} is "
                       "not a number of seconds") from None
    if not math.isfinite(t_s):
      raise ValueError(f"schedule entry {item!r}: time must be finite")
    try:
      s = sensors.parse_setting(setting.strip())
    except ValueError as e:
      raise ValueError(f"schedule entry {item!r}: {e}") from None
    s = s.replace(name=_label(s))
    out.append(Entry(int(round(t_s * 1e6)), s, s.name))
  if out[0].t_us != 0:
    raise ValueError(f"the first schedule entry must be at 0 s (the sensor "
                     f"from the sequence start), got {out[0].t_us / 1e6:g} s")
  times = [e.t_us for e in out]
  if any(b <= a for a, b in zip(times, times[1:])):
    raise ValueError(f"schedule times must increase strictly, got "
                     f"{', '.join(f'{t / 1e6:g}' for t in times)} s")
  for e in out[1:]:
    if duration_us is not None and not e.t_us < duration_us:
      raise ValueError(f"switch at {e.t_us / 1e6:g} s is outside the "
                       f"sequence: sequences last {duration_us / 1e6:g} s")
    if period_us and e.t_us % period_us:
      lo = e.t_us // period_us * period_us
      raise ValueError(
          f"switch at {e.t_us / 1e6:g} s is not on a window boundary: "
          f"windows end every {period_us / 1e3:g} ms (nearest "
          f"{lo / 1e6:g} s or {(lo + period_us) / 1e6:g} s)")
  return tuple(out)


def schedule_text(schedule: Sequence[Entry]) -> str:
  """The canonical text of a schedule (reads back as the same)."""
  return ";".join(f"{e.label}@{e.t_us / 1e6:g}" for e in schedule)


def schedule_name(schedule: Sequence[Entry]) -> str:
  """A file-name-safe name: "base@0;e3@0.25" -> "base_0s-e3_0.25s"."""
  parts = []
  for e in schedule:
    label = e.label if e.label in sensors.PAPER_CONFIGS else re.sub(
        r"[^0-9A-Za-z.]+", "", e.label.replace("refractory_us", "tr")
        .replace(",", "_")).replace("th_", "th")
    parts.append(f"{label}_{e.t_us / 1e6:g}s")
  return re.sub(r"[^0-9A-Za-z._-]", "", "-".join(parts))


def constant(sensor: sensors.SensorConfig) -> tuple[Entry, ...]:
  """The schedule that holds `sensor` from the sequence start."""
  return (Entry(0, sensor, sensor.name),)


def bins_of(frames: list[dict], *, t_switch_us: int, lo_us: int, hi_us: int,
            bin_us: int, eval_cfg, height: int, width: int,
            num_classes: int) -> list[dict]:
  """COCO and event rate per time bin since a switch, pooled over sequences.

  Args:
    frames: `evaluation.predict_split(..., with_events=True)` output.
    t_switch_us: the switch time (us from the sequence start).
    lo_us, hi_us: the frames scored end in (lo_us, hi_us] (us).
    bin_us: bin width (us); bin b holds the windows whose end lies in
      (t_switch + b * bin, t_switch + (b + 1) * bin] (b < 0 before it).

  Returns:
    Bins in time order, each {t0_ms, t1_ms (the bin's edges, ms since the
    switch), windows (count), AP, AP50 (fractions, None without GT),
    events_per_s (mean over the bin's windows of events / window length)}.
  """
  groups: dict[int, list[dict]] = {}
  for f in frames:
    t = int(f["t_end_us"])
    if lo_us < t <= hi_us:
      b = -(-(t - t_switch_us) // bin_us) - 1
      groups.setdefault(b, []).append(f)
  out = []
  for b in sorted(groups):
    fs = groups[b]
    m = evaluation.config_metrics(fs, eval_cfg=eval_cfg, height=height,
                                  width=width, num_classes=num_classes)
    rates = [len(f["events"]) * 1e6 / (f["t_end_us"] - f["t_start_us"])
             for f in fs]
    out.append({"t0_ms": b * bin_us / 1e3, "t1_ms": (b + 1) * bin_us / 1e3,
                "windows": len(fs), "AP": m["AP"], "AP50": m["AP50"],
                "events_per_s": float(np.mean(rates))})
  return out


def run_switch(data, schedule: Sequence[Entry], *, split: str, model,
               variables, eval_cfg, data_cfg, height: int, width: int,
               num_classes: int, bin_us: int, train_sequences: str = "",
               log: Callable[..., object] = print) -> dict[str, Any]:
  """Evaluates a detector under a switch schedule and its baselines.

  Args:
    data: an `input_pipeline.Dataset` whose configuration names are
      `schedule_text`s (`data_pipeline.resimulated_source.ScheduledDataset`).
    schedule: the parsed schedule.
    split, model, variables, eval_cfg, data_cfg, height, width,
      num_classes, train_sequences, log: as `sensitivity_maps.run_grid`.
    bin_us: the bin width (us).

  Returns:
    {"AP", "AP50", "events_per_s" of the switched run over all windows,
    "windows", "switches": per entry j {index, time_s, from (None for j =
    0), to, bins: {switched, pre (None for j = 0), post}}, "seconds"}.
  """
  t0 = time.perf_counter()
  runs: dict[str, list[dict]] = {}
  step = None
  wanted = [schedule_text(schedule)] + [
      schedule_text(constant(s)) for s in
      dict.fromkeys(e.sensor for e in schedule)]
  if len(schedule) == 1:
    wanted = wanted[:1]
  for name in dict.fromkeys(wanted):
    src = input_pipeline.open_split(data, split, [name], train_sequences)
    runs[name], step = evaluation.predict_split(
        model, variables, src, name, eval_cfg=eval_cfg, data_cfg=data_cfg,
        height=height, width=width, eval_step=step, with_events=True)
    log(f"  streamed {name}: {len(runs[name])} windows")
  main_run = runs[wanted[0]]
  m = evaluation.config_metrics(main_run, eval_cfg=eval_cfg, height=height,
                                width=width, num_classes=num_classes)
  rates = [len(f["events"]) * 1e6 / (f["t_end_us"] - f["t_start_us"])
           for f in main_run]
  end = max(int(f["t_end_us"]) for f in main_run) if main_run else 0
  kw = dict(bin_us=bin_us, eval_cfg=eval_cfg, height=height, width=width,
            num_classes=num_classes)
  switches = []
  for j, e in enumerate(schedule):
    lo = schedule[j - 1].t_us if j else 0
    hi = schedule[j + 1].t_us if j + 1 < len(schedule) else end
    window = dict(t_switch_us=e.t_us, lo_us=lo, hi_us=hi, **kw)
    bins = {"switched": bins_of(main_run, **window), "pre": None,
            "post": None}
    if len(schedule) > 1:
      bins["post"] = bins_of(runs[schedule_text(constant(e.sensor))],
                             **window)
    if j:
      bins["pre"] = bins_of(
          runs[schedule_text(constant(schedule[j - 1].sensor))], **window)
    switches.append({
        "index": j, "time_s": e.t_us / 1e6,
        "from": schedule[j - 1].label if j else None, "to": e.label,
        "carried": None if not j else _carried(schedule[j - 1].sensor,
                                               e.sensor),
        "bins": bins})
  return {"AP": m["AP"], "AP50": m["AP50"],
          "events_per_s": float(np.mean(rates)) if rates else 0.0,
          "windows": len(main_run), "switches": switches,
          "seconds": time.perf_counter() - t0}


def _carried(a: sensors.SensorConfig, b: sensors.SensorConfig) -> str:
  """What a switch from a to b keeps: "simulator" (same FoV and log_eps:
  the DVS state carries over) or "model" (a fresh simulator)."""
  same = (a.fov_deg, a.log_eps) == (b.fov_deg, b.log_eps)
  return "simulator+model" if same else "model"


UNITS = {"time_s": "s from the sequence start", "t0_ms": "ms since the "
         "switch (bin edges; a window is binned by its end time)",
         "AP": "fraction", "AP50": "fraction",
         "events_per_s": "events/s, mean over the bin's windows"}


def write_switch(workdir, name: str, result: dict[str, Any]) -> str:
  """Writes `<workdir>/switch_<name>.json` (temp + rename); returns its
  path."""
  path = pathlib.Path(workdir) / f"switch_{name}.json"
  tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
  tmp.write_text(json.dumps(result, indent=1, sort_keys=True))
  os.replace(tmp, path)
  return str(path)


def plot_switch(result: dict[str, Any], path) -> str:
  """PNG of AP vs time since each switch: the switched run, the run that
  stays on the pre-switch setting and the one on the post-switch setting
  from the start (one panel per switch; the first entry's panel when the
  schedule never switches)."""
  plt = plotting.pyplot()
  panels = [s for s in result["switches"] if s["index"]] or result[
      "switches"][:1]
  fig, axes = plt.subplots(1, len(panels), figsize=(5 * len(panels), 3.6),
                           squeeze=False)
  for ax, s in zip(axes[0], panels):
    for key, style, label in (
        ("switched", "o-", "switched"),
        ("pre", "s--", f"stays {s['from']}"),
        ("post", "^:", f"{s['to']} from start")):
      bins = s["bins"].get(key)
      if not bins:
        continue
      x = [(b["t0_ms"] + b["t1_ms"]) / 2 for b in bins]
      y = [np.nan if b["AP"] is None else 100 * b["AP"] for b in bins]
      ax.plot(x, y, style, label=label)
    ax.axvline(0, color="grey", lw=0.8)
    ax.set_xlabel("time since switch (ms, bin centre)")
    ax.set_ylabel("AP (%)")
    ax.set_title(f"{s['from'] or 'start'} -> {s['to']} at {s['time_s']:g} s",
                 fontsize=9)
    ax.legend(fontsize=7)
  fig.tight_layout()
  fig.savefig(str(path), dpi=110)
  plt.close(fig)
  return str(path)
