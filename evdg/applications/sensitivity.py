"""Sensitivity maps: a trained detector's AP over a grid of sensor settings.

Two kinds of map (`Grid`, `cells`):

  th_tr_fov<F>  symmetric contrast threshold th = th_p = th_n (rows) x
                refractory period T_r (columns), one map per FoV F;
  thp_thn       ON threshold th_p (rows) x OFF threshold th_n (columns) at
                E_base's refractory period (10 us) and FoV (90 deg).

`run_grid` evaluates every distinct setting of the grid once, on a dataset
whose configuration names are settings (`setting_name`; e.g.
`data_pipeline.resimulated_source.ResimulatedDataset`, which simulates the
events again on the kept frames), with the evaluation's own streaming
prediction and COCO scoring (`evdg.evaluation.streaming.predict_split`,
`config_metrics`): a cell whose setting is a paper configuration gives the
AP `python -m evdg.evaluate` gives for that configuration. It also measures
the events per second the setting produces (mean over the split's windows).

`sensitivity_result` / `write_sensitivity` make `<workdir>/sensitivity.json`
(one record per map cell, plus meta), `write_heatmaps` the PNGs
(`sensitivity_<map>.png`, AP % in every cell, the paper configurations on
the grid outlined and named) and `compare_figure` renders several runs'
maps side by side. The command line is `python -m evdg.sensitivity`.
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
from evdg.core import sensors
from evdg.data import input_pipeline
from evdg.evaluation import streaming as evaluation

MAPS = ("th_tr", "thp_thn")
# Default values: the paper's ranges (Table 1: thresholds 0.25-1.0 log
# units, refractory 0.01-50 ms), one step beyond at the sensitive end
# (0.1), and every paper value of a symmetric configuration at 90 deg
# (E1, E_base, E2, E3; E4, E5, E6), so those configurations fall on it.
GRIDS: dict[str, dict[str, tuple[float, ...]]] = {
    "default": {"thresholds": (0.1, 0.25, 0.5, 0.75, 1.0),
                "refractory_us": (10.0, 1000.0, 10000.0, 25000.0, 50000.0)},
    # 2 x 2: tests and quick looks (E_base, E3, E4 on the th x T_r map).
    "small": {"thresholds": (0.5, 1.0), "refractory_us": (10.0, 10000.0)},
}
SENSITIVITY_FILE = "sensitivity.json"
BASE = sensors.PAPER_CONFIGS["base"]


@dataclasses.dataclass(frozen=True)
class Grid:
  """The settings of the maps.

  Attributes:
    name: "default", "small" or "custom" (values given explicitly).
    thresholds: ascending contrast thresholds (log-intensity units): the
      th axis of the th_tr maps and both axes of the thp_thn map.
    refractory_us: ascending refractory periods (microseconds), the T_r
      axis of the th_tr maps.
    fovs: ascending FoVs (degrees), one th_tr map each.
    kinds: which kinds of map ("th_tr", "thp_thn").
    asym_refractory_us: T_r of the thp_thn map (E_base's, us).
    asym_fov_deg: FoV of the thp_thn map (E_base's, degrees).
  """
  name: str
  thresholds: tuple[float, ...]
  refractory_us: tuple[float, ...]
  fovs: tuple[float, ...]
  kinds: tuple[str, ...] = MAPS
  asym_refractory_us: float = BASE.refractory_us
  asym_fov_deg: float = BASE.fov_deg

  def to_dict(self) -> dict[str, Any]:
    """JSON-able: every field, tuples as lists."""
    return {k: list(v) if isinstance(v, tuple) else v
            for k, v in dataclasses.asdict(self).items()}

  def needed_fovs(self) -> tuple[float, ...]:
    """The FoVs (degrees, ascending) whose events the grid needs."""
    out = set(self.fovs) if "th_tr" in self.kinds else set()
    if "thp_thn" in self.kinds:
      out.add(self.asym_fov_deg)
    return tuple(sorted(out))


def parse_values(spec: str | Sequence[float], what: str) -> tuple[float, ...]:
  """"0.1,0.5,1" or a sequence -> a sorted tuple of distinct floats.

  Raises:
    ValueError: an empty list, a value that is not a finite number, or a
      value given twice; the message names `what` (e.g. "--thresholds").
  """
  items = ([s.strip() for s in spec.split(",")] if isinstance(spec, str)
           else list(spec))
  if not items or any(isinstance(v, str) and not v for v in items):
    raise ValueError(f"{what}: give comma-separated numbers, got {spec!r}")
  try:
    values = [float(v) for v in items]
  except ValueError:
    raise ValueError(f"{what}: {spec!r} is not a list of numbers") from None
  if not all(math.isfinite(v) for v in values):
    raise ValueError(f"{what}: values must be finite, got {spec!r}")
  if len(set(values)) != len(values):
    raise ValueError(f"{what}: a value is given twice in {spec!r}")
  return tuple(sorted(values))


def make_grid(name: str = "default", *, fovs: Sequence[float],
              thresholds=None, refractory_us=None,
              maps: Sequence[str] = MAPS) -> Grid:
  """A validated `Grid`.

  Args:
    name: a preset of `GRIDS` ("default", "small") giving the values not
      passed explicitly.
    fovs: the FoVs (degrees) of the th_tr maps.
    thresholds: thresholds (log units; `parse_values` input) or None.
    refractory_us: refractory periods (us) or None.
    maps: kinds of map, a subset of `MAPS`.

  Returns:
    The grid; its `name` is "custom" when values were given.

  Raises:
    ValueError: an unknown grid or map, or a value no sensor can have
      (thresholds <= 0, T_r < 0, FoV outside (0, 180); `SensorConfig`'s
      message).
  """
  if name not in GRIDS:
    raise ValueError(f"unknown grid {name!r}; known: {', '.join(GRIDS)}")
  maps = tuple(dict.fromkeys(maps))
  bad = [m for m in maps if m not in MAPS]
  if bad or not maps:
    raise ValueError(f"maps must be some of {', '.join(MAPS)}, got "
                     f"{list(maps)}")
  preset = GRIDS[name]
  th = parse_values(preset["thresholds"] if thresholds is None
                    else thresholds, "thresholds")
  tr = parse_values(preset["refractory_us"] if refractory_us is None
                    else refractory_us, "refractory_us")
  fv = parse_values(fovs, "fovs") if "th_tr" in maps else ()
  custom = thresholds is not None or refractory_us is not None
  grid = Grid("custom" if custom else name, th, tr, fv, maps)
  try:
    cells(grid)  # every setting must be a valid sensor
  except ValueError as e:
    raise ValueError(f"grid value out of range: {e}") from None
  return grid


@dataclasses.dataclass(frozen=True)
class Cell:
  """One cell of one map.

  Attributes:
    map: "th_tr_fov<F>" or "thp_thn".
    sensor: its setting.
    row, col: its place on the map (row = threshold / th_p index, col =
      T_r / th_n index).
  """
  map: str
  sensor: sensors.SensorConfig
  row: int
  col: int


def map_name(kind: str, fov_deg: float | None = None) -> str:
  """"th_tr_fov90" (kind th_tr at 90 deg) or "thp_thn"."""
  return f"th_tr_fov{fov_deg:g}" if kind == "th_tr" else kind


def _sensor(th_p, th_n, refractory_us, fov_deg) -> sensors.SensorConfig:
  s = sensors.SensorConfig("cell", th_p, th_n, refractory_us, fov_deg)
  return s.replace(name=setting_name(s))


def cells(grid: Grid) -> list[Cell]:
  """Every cell of every map, maps in order (th_tr by FoV, then thp_thn),
  row-major within a map.

  Raises:
    ValueError: a setting `SensorConfig` refuses.
  """
  out = []
  if "th_tr" in grid.kinds:
    for fov in grid.fovs:
      for i, th in enumerate(grid.thresholds):
        for j, tr in enumerate(grid.refractory_us):
          out.append(Cell(map_name("th_tr", fov), _sensor(th, th, tr, fov),
                          i, j))
  if "thp_thn" in grid.kinds:
    for i, tp in enumerate(grid.thresholds):
      for j, tn in enumerate(grid.thresholds):
        out.append(Cell("thp_thn", _sensor(tp, tn, grid.asym_refractory_us,
                                           grid.asym_fov_deg), i, j))
  return out


def _num(v: float) -> str:
  """Shortest text that reads back as the same float ("0.5", "10")."""
  text = repr(float(v))
  return text[:-2] if text.endswith(".0") else text


def setting_name(sensor: sensors.SensorConfig) -> str:
  """The setting as `sensors.parse_setting` reads it back, exactly:
  "th_p=0.5,th_n=0.5,refractory_us=10,fov=90" (log_eps and the threshold
  noise only when not the defaults)."""
  s = sensor
  text = (f"th_p={_num(s.pos_threshold)},th_n={_num(s.neg_threshold)},"
          f"refractory_us={_num(s.refractory_us)},fov={_num(s.fov_deg)}")
  default = sensors.SensorConfig("d", 1.0, 1.0, 0.0, 90.0)
  for key, field in (("log_eps", "log_eps"), ("sigma_pos", "sigma_pos"),
                     ("sigma_neg", "sigma_neg"), ("noise_seed", "noise_seed")):
    if getattr(s, field) != getattr(default, field):
      text += f",{key}={_num(getattr(s, field))}"
  return text


def paper_config(sensor: sensors.SensorConfig) -> str | None:
  """The paper configuration with this setting (every field but the
  name), e.g. "base", or None."""
  mine = sensor.replace(name="x")
  for name, c in sensors.PAPER_CONFIGS.items():
    if c.replace(name="x") == mine:
      return name
  return None


def events_per_second(source, config: str) -> tuple[float, int]:
  """The mean event rate of a configuration over a source's windows.

  Args:
    source: an `input_pipeline.FrameSource`.
    config: its configuration name.

  Returns:
    (events/s, number of windows): the mean over every window of every
    sequence of len(events) / (t_end_us - t_start_us) x 1e6.
  """
  rates = []
  for sid in source.sequences(config):
    for i in range(source.num_frames(config, sid)):
      f = source.frame(config, sid, i)
      rates.append(len(f["events"]) * 1e6 / (f["t_end_us"] - f["t_start_us"]))
  return (float(np.mean(rates)) if rates else 0.0), len(rates)


def evaluate_setting(name: str, data, *, split: str, model, variables,
                     eval_cfg, data_cfg, height: int, width: int,
                     num_classes: int, train_sequences: str = "",
                     eval_step=None) -> tuple[dict, dict, Any]:
  """A trained detector's AP at one sensor setting, and its event rate.

  `data.split(split, [name])` is opened for the setting alone (its events
  live while it is evaluated), streamed through the detector as
  `evdg.evaluate` does (`evaluation.predict_split`) and scored by
  `evaluation.config_metrics`.

  Args:
    name: the setting (`setting_name`).
    data: a dataset whose configuration names are settings
      (`ResimulatedDataset`).
    split, model, variables, eval_cfg, data_cfg, height, width,
      num_classes, train_sequences: as `run_grid`.
    eval_step: a compiled step to reuse (None: compile one).

  Returns:
    ({AP, AP50 (fractions, None without GT), events_per_s, windows},
    {setting, events_s, evaluate_s} seconds, the eval step).
  """
  t1 = time.perf_counter()
  src = input_pipeline.open_split(data, split, [name], train_sequences)
  rate, n = events_per_second(src, name)  # simulates every sequence
  t2 = time.perf_counter()
  frames, step = evaluation.predict_split(
      model, variables, src, name, eval_cfg=eval_cfg, data_cfg=data_cfg,
      height=height, width=width, eval_step=eval_step)
  m = evaluation.config_metrics(frames, eval_cfg=eval_cfg, height=height,
                                width=width, num_classes=num_classes)
  del src, frames  # this setting's events
  return ({"AP": m["AP"], "AP50": m["AP50"], "events_per_s": rate,
           "windows": n},
          {"setting": name, "events_s": t2 - t1,
           "evaluate_s": time.perf_counter() - t2}, step)


def run_grid(grid: Grid, data, *, split: str, model, variables, eval_cfg,
             data_cfg, height: int, width: int, num_classes: int,
             train_sequences: str = "",
             log: Callable[..., object] = print) -> tuple[list[dict], dict]:
  """Evaluates a trained detector on every cell of a grid.

  Each distinct setting is evaluated once (the thp_thn diagonal at the
  th_tr map's T_r and FoV repeats th_tr cells): `data.split(split,
  [setting_name])` is opened for it alone (its events live while it is
  evaluated), streamed through the detector as `evdg.evaluate` does
  (`evaluation.predict_split`) and scored by `evaluation.config_metrics`.

  Args:
    grid: the grid.
    data: an `input_pipeline.Dataset` whose configuration names are
      `setting_name`s (`ResimulatedDataset`).
    split: "train", "validation" or "test".
    model, variables: the restored detector.
    eval_cfg, data_cfg: the run's `config.eval` and `config.data`.
    height, width: the trained input size (pixels).
    num_classes: `config.model.num_classes`.
    train_sequences: `config.data.train_sequences` (the train split is
      restricted to those positions, as the evaluation does).
    log: progress lines.

  Returns:
    (records, timing): records as `cells(grid)` orders them, each a dict
    with map, row, col, setting, th_p, th_n (log units), refractory_us
    (us), fov_deg (deg), AP, AP50 (fractions, None without GT), events_per_s
    (events/s), windows (count) and paper_config (name or None); timing
    {settings: distinct settings evaluated, seconds: wall time of all,
    seconds_per_setting: the mean, costs: per setting in evaluation order
    {setting, events_s: seconds to simulate its events (and build its
    frames), evaluate_s: seconds to stream and score them (the first
    includes compiling the step)}}.
  """
  done: dict[str, dict] = {}
  step, t0 = None, time.perf_counter()
  records, costs = [], []
  all_cells = cells(grid)
  n_settings = len({c.sensor.name for c in all_cells})
  for c in all_cells:
    name = c.sensor.name
    if name not in done:
      done[name], cost, step = evaluate_setting(
          name, data, split=split, model=model, variables=variables,
          eval_cfg=eval_cfg, data_cfg=data_cfg, height=height, width=width,
          num_classes=num_classes, train_sequences=train_sequences,
          eval_step=step)
      costs.append(cost)
      rate, ap = done[name]["events_per_s"], done[name]["AP"]
      log(f"  [{len(done)}/{n_settings}] {name}: AP "
          f"{'n/a' if ap is None else f'{100 * ap:.2f} %'}, "
          f"{rate:.4g} events/s")
    s = c.sensor
    records.append({
        "map": c.map, "row": c.row, "col": c.col, "setting": name,
        "th_p": s.pos_threshold, "th_n": s.neg_threshold,
        "refractory_us": s.refractory_us, "fov_deg": s.fov_deg,
        **done[name], "paper_config": paper_config(s)})
  seconds = time.perf_counter() - t0
  return records, {"settings": len(done), "seconds": seconds,
                   "seconds_per_setting": seconds / max(len(done), 1),
                   "costs": costs}


def sensitivity_result(records: list[dict], grid: Grid,
                       meta: dict[str, Any]) -> dict[str, Any]:
  """The content of sensitivity.json: {"meta": meta + the grid
  definition and the units, "records": records}."""
  return {"meta": {**meta, "grid": grid.to_dict(),
                   "maps": list(dict.fromkeys(r["map"] for r in records)),
                   "units": {"th_p": "log intensity", "th_n":
                             "log intensity", "refractory_us": "us",
                             "fov_deg": "deg", "AP": "fraction",
                             "AP50": "fraction",
                             "events_per_s": "events/s, mean over the "
                             "split's windows"}},
          "records": records}


def write_sensitivity(workdir, result: dict[str, Any]) -> str:
  """Writes `<workdir>/sensitivity.json` (temp + rename); returns its
  path."""
  path = pathlib.Path(workdir) / SENSITIVITY_FILE
  tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
  tmp.write_text(json.dumps(result, indent=1) + "\n")
  os.replace(tmp, path)
  return str(path)


def load_sensitivity(path) -> dict[str, Any]:
  """sensitivity.json of a workdir (or the file itself).

  Raises:
    FileNotFoundError: none; the message says how to make it.
  """
  p = pathlib.Path(path)
  if p.is_dir():
    p = p / SENSITIVITY_FILE
  if not p.is_file():
    raise FileNotFoundError(f"{p} does not exist; make it with python -m "
                            f"evdg.sensitivity --workdir={p.parent}")
  return json.loads(p.read_text())


def _map_records(result, name):
  return [r for r in result["records"] if r["map"] == name]


def map_axes(result, name):
  """(row values, column values, row label, column label) of a map of a
  sensitivity result (`load_sensitivity`), `name` as in its records'
  "map" ("th_tr_fov90", "thp_thn")."""
  g = result["meta"]["grid"]
  if name == "thp_thn":
    return (g["thresholds"], g["thresholds"], "th_p (ON, log units)",
            "th_n (OFF, log units)")
  return (g["thresholds"], g["refractory_us"], "th = th_p = th_n (log units)",
          "refractory period T_r")


def _rate(v: float) -> str:
  for div, unit in ((1e6, "M"), (1e3, "k")):
    if v >= div:
      return f"{v / div:.3g}{unit}"
  return f"{v:.3g}"


def draw_map(ax, result, name, vmin, vmax, title, rates=True):
  """One map of a sensitivity result on the matplotlib axes `ax`: AP %
  per cell (colour scale vmin..vmax %; with `rates`, events/s below it),
  paper configurations outlined and named; cell (row, col) centred at
  (x = col, y = row). Returns the image."""
  import matplotlib  # pylint: disable=g-import-not-at-top
  from matplotlib import patches  # pylint: disable=g-import-not-at-top
  rows, cols, ylabel, xlabel = map_axes(result, name)
  ap = np.full((len(rows), len(cols)), np.nan)
  recs = _map_records(result, name)
  for r in recs:
    if r["AP"] is not None:
      ap[r["row"], r["col"]] = 100 * r["AP"]
  # Grey: no AP (no labelled frame).
  cmap = matplotlib.colormaps["viridis"].with_extremes(bad="lightgrey")
  im = ax.imshow(ap, origin="lower", cmap=cmap, vmin=vmin, vmax=vmax,
                 aspect="auto")
  for r in recs:
    text = "n/a" if r["AP"] is None else f"{100 * r['AP']:.1f}"
    if rates:
      text += f"\n{_rate(r['events_per_s'])} ev/s"
    v = ap[r["row"], r["col"]]
    light = not np.isnan(v) and v < vmin + 0.6 * (vmax - vmin)
    ax.text(r["col"], r["row"], text, ha="center", va="center",
            fontsize=7 if rates else 8, color="white" if light else "black")
    if r["paper_config"]:
      # Inset, so that neighbouring marks stay apart.
      ax.add_patch(patches.Rectangle((r["col"] - 0.46, r["row"] - 0.46),
                                     0.92, 0.92, fill=False,
                                     edgecolor="red", lw=1.5))
      ax.text(r["col"] - 0.4, r["row"] + 0.4,
              sensors.DISPLAY_NAMES[r["paper_config"]], ha="left",
              va="top", fontsize=6, color="red", fontweight="bold",
              bbox={"facecolor": "white", "alpha": 0.7, "pad": 0.5,
                    "linewidth": 0})
  ax.set_xticks(range(len(cols)))
  ax.set_xticklabels([f"{c:g}" if name == "thp_thn" else f"{c / 1000:g} ms"
                      for c in cols], fontsize=7)
  ax.set_yticks(range(len(rows)))
  ax.set_yticklabels([f"{v:g}" for v in rows], fontsize=7)
  ax.set_xlabel(xlabel, fontsize=8)
  ax.set_ylabel(ylabel, fontsize=8)
  ax.set_title(title, fontsize=8)
  return im


def _map_title(result, name):
  g = result["meta"]["grid"]
  if name == "thp_thn":
    return (f"AP % by th_p x th_n, T_r {g['asym_refractory_us'] / 1000:g} ms,"
            f" FoV {g['asym_fov_deg']:g} deg")
  return f"AP % by th x T_r, FoV {name[len('th_tr_fov'):]} deg"


def _ap_range(results) -> tuple[float, float]:
  aps = [100 * r["AP"] for res in results for r in res["records"]
         if r["AP"] is not None]
  hi = max(aps) if aps else 1.0
  return 0.0, hi if hi > 0 else 1.0


def write_heatmaps(workdir, result: dict[str, Any]) -> list[str]:
  """One PNG per map, `<workdir>/sensitivity_<map>.png` (e.g.
  sensitivity_th_tr_fov90.png, sensitivity_thp_thn.png); one colour scale
  (AP %, 0 to the best cell) for all maps of the run. Returns the paths."""
  plt = plotting.pyplot()
  vmin, vmax = _ap_range([result])
  meta = result["meta"]
  who = f"{meta.get('name', '')} step {meta.get('step', '?')}, {meta['split']}"
  out = []
  for name in meta["maps"]:
    fig, ax = plt.subplots(figsize=(5.2, 4.2))
    im = draw_map(ax, result, name, vmin, vmax,
               f"{_map_title(result, name)}\n{who}")
    fig.colorbar(im, ax=ax, label="AP %")
    fig.tight_layout()
    path = os.path.join(str(workdir), f"sensitivity_{name}.png")
    fig.savefig(path, dpi=120)
    plt.close(fig)
    out.append(path)
  return out


def compare_figure(results: dict[str, dict[str, Any]], out_path) -> str:
  """Several runs' maps side by side: one row per map (those of the
  first run), one column per run, AP % per cell on one colour scale
  (events/s are in each run's own PNGs). Returns the path.

  Args:
    results: {column title: sensitivity.json content}.
    out_path: the PNG to write.
  """
  plt = plotting.pyplot()
  names = list(results)
  maps = list(results[names[0]]["meta"]["maps"])
  vmin, vmax = _ap_range(results.values())
  fig, axes = plt.subplots(len(maps), len(names), squeeze=False,
                           figsize=(4.2 * len(names) + 1, 3.6 * len(maps)),
                           layout="constrained")
  im = None
  for i, m in enumerate(maps):
    for j, n in enumerate(names):
      ax = axes[i][j]
      if m not in results[n]["meta"]["maps"]:
        ax.set_axis_off()
        ax.set_title(f"{n}: no {m} map", fontsize=8)
        continue
      im = draw_map(ax, results[n], m, vmin, vmax,
                 f"{n}\n{_map_title(results[n], m)}", rates=False)
  if im is not None:
    fig.colorbar(im, ax=axes, label="AP %", shrink=0.8)
  os.makedirs(os.path.dirname(os.path.abspath(str(out_path))), exist_ok=True)
  fig.savefig(str(out_path), dpi=110)
  plt.close(fig)
  return str(out_path)


def markdown(result: dict[str, Any]) -> str:
  """The maps as markdown tables: AP % (events/s) per cell, paper
  configurations named in brackets."""
  lines = []
  for name in result["meta"]["maps"]:
    rows, cols, ylabel, xlabel = map_axes(result, name)
    cell = {(r["row"], r["col"]): r for r in _map_records(result, name)}
    head = [f"{c:g}" if name == "thp_thn" else f"{c / 1000:g} ms"
            for c in cols]
    lines += [f"### {_map_title(result, name)}", "",
              f"rows: {ylabel}; columns: {xlabel}", "",
              "| | " + " | ".join(head) + " |",
              "|---" * (len(cols) + 1) + "|"]
    for i in reversed(range(len(rows))):
      out = []
      for j in range(len(cols)):
        r = cell[i, j]
        ap = "n/a" if r["AP"] is None else f"{100 * r['AP']:.2f}"
        tag = (f" [{sensors.DISPLAY_NAMES[r['paper_config']]}]"
               if r["paper_config"] else "")
        out.append(f"{ap} ({_rate(r['events_per_s'])} ev/s){tag}")
      lines.append(f"| {rows[i]:g} | " + " | ".join(out) + " |")
    lines.append("")
  return "\n".join(lines)
