"""The sensor search under an event budget against a dense sensitivity grid.

  ./run.sh bench sensor_search --workdir=W [--budgets=base,e2,e3]
      [--fov=90] [--steps=10] [--lr=0.3] [--smooth_points=4]
      [--figure=docs/sensor_search.png] [--json]

Needs W/sensitivity.json of the same split (`python -m evdg.sensitivity
--workdir=W --split=validation --fovs=90`: the th x T_r and th_p x th_n
maps). For each budget -- the event rate of a paper configuration's cell
on that grid (E_base, E2, E3 by default) -- it runs the search of
`python -m evdg.sensor_search` from E_base under that rate, measures its
setting over the split, and compares it with the grid's best cell at the
FoV whose rate is within the budget: the AP difference (goal: within 1
point) and the evaluations over the whole split (the search's one
against the grid's distinct settings; goal: at most a fifth), with the
search's batch evaluations and both sides' frames beside them. Draws the
trajectories on the two maps (`--figure`) and prints one line per budget,
with --json last a line {"budgets": [...], "grid_evaluations", ...}.
"""

from __future__ import annotations

import json
import math
import os
import sys
import types

import numpy as np
from absl import flags

from evdg.applications import plotting
from evdg.applications import sensitivity as maps_lib
from evdg.cli import sensor_search as search_cli
from evdg.core import command_line as cli
from evdg.core import sensors

FLAGS = flags.FlagValues()
cli.define_workdir(FLAGS, "A trained run with a sensitivity.json of the "
                   "split.")
flags.DEFINE_string("split", "validation", "The split searched and "
                    "evaluated (the grid's).", flag_values=FLAGS)
flags.DEFINE_string("budgets", "base,e2,e3", "Paper configurations whose "
                    "grid rate is a budget.", flag_values=FLAGS)
flags.DEFINE_float("fov", 90.0, "The FoV searched.", flag_values=FLAGS)
flags.DEFINE_integer("steps", 10, "Gradient steps per search.",
                     flag_values=FLAGS)
flags.DEFINE_float("lr", 0.3, "First step's length, log units.",
                   flag_values=FLAGS)
flags.DEFINE_integer("smooth_points", 4, "Gradients averaged per step.",
                     flag_values=FLAGS)
flags.DEFINE_integer("batches", 0, "Batches of 4 sequences (0 = all).",
                     flag_values=FLAGS)
flags.DEFINE_string("figure", "", "PNG of the trajectories on the maps.",
                    flag_values=FLAGS)
flags.DEFINE_bool("json", False, "Print a JSON line last.", flag_values=FLAGS)
cli.define_data_dir(FLAGS, of_run=True)


def grid_cells(result, fov: float) -> list[dict]:
  """The distinct settings of a sensitivity result at `fov` (the th x T_r
  map there and the th_p x th_n map), one record each."""
  out = {}
  for r in result["records"]:
    if r["fov_deg"] != fov:
      continue
    key = (r["th_p"], r["th_n"], r["refractory_us"])
    out.setdefault(key, r)
  return list(out.values())


def budget_rate(cells, config: str) -> float:
  """The grid's event rate at a paper configuration's setting."""
  s = sensors.get(config)
  for r in cells:
    if (math.isclose(r["th_p"], s.pos_threshold)
        and math.isclose(r["th_n"], s.neg_threshold)
        and math.isclose(r["refractory_us"], s.refractory_us)):
      return float(r["events_per_s"])
  raise SystemExit(f"the grid has no cell at {config}'s setting: choose "
                   "budgets among its cells' configurations")


def best_within(cells, budget: float) -> dict | None:
  """The cell of highest AP whose rate is at most `budget`."""
  ok = [r for r in cells if r["AP"] is not None
        and r["events_per_s"] <= budget]
  return max(ok, key=lambda r: r["AP"]) if ok else None


def _position(values, v):
  """A value's place on a map axis of `values` (cells at 0, 1, ...),
  interpolated in log."""
  return float(np.interp(math.log(v), np.log(values),
                         np.arange(len(values))))


def draw(result, runs, fov: float, path: str) -> str:
  """The two maps at `fov` with each search's trajectory (the th x T_r
  map at the geometric mean of th_p and th_n) and its chosen setting (a
  star). `runs`: the --json record's "budgets"."""
  plt = plotting.pyplot()
  aps = [100 * r["AP"] for r in result["records"] if r["AP"] is not None]
  names = [f"th_tr_fov{fov:g}", "thp_thn"]
  fig, axes = plt.subplots(1, 2, figsize=(11, 5.4))
  colours = ("tab:red", "tab:orange", "tab:pink", "tab:cyan")
  for ax, name in zip(axes, names):
    im = maps_lib.draw_map(ax, result, name, 0.0, max(aps),
                           f"{name}: searches under budgets", rates=False)
    rows, cols = maps_lib.map_axes(result, name)[:2]
    for k, run in enumerate(runs):
      c = colours[k % len(colours)]
      pts = [t["setting"] for t in run["trajectory"]]
      pts.append(run["search"]["setting"])
      if name == "thp_thn":
        xy = [(_position(cols, p["th_n"]), _position(rows, p["th_p"]))
              for p in pts]
      else:
        xy = [(_position(cols, p["refractory_us"]),
               _position(rows, math.sqrt(p["th_p"] * p["th_n"])))
              for p in pts]
      xs, ys = zip(*xy[:-1])
      ax.plot(xs, ys, "-o", color=c, ms=3, lw=1.2,
              label=f"budget {sensors.DISPLAY_NAMES[run['budget_config']]}"
                    f"'s rate, {run['budget'] / 1e3:.3g}k ev/s: AP "
                    f"{100 * run['search']['AP']:.1f} %")
      ax.plot(*xy[-1], "*", color=c, ms=12, mec="black")
  handles, labels = axes[0].get_legend_handles_labels()
  fig.legend(handles, labels, loc="lower center", ncol=len(runs),
             fontsize=7, title="searches from E_base (star: the setting "
             "chosen)", title_fontsize=7)
  fig.subplots_adjust(bottom=0.24)
  fig.colorbar(im, ax=axes, label="AP %")
  return plotting.save(fig, path)


def main(argv=None) -> None:
  cli.parse_flags_only(FLAGS, argv, prog="benchmarks/bench_sensor_search.py",
                       doc=__doc__)
  f = FLAGS
  if not f.workdir:
    raise SystemExit("--workdir is required")
  path = os.path.join(f.workdir, maps_lib.SENSITIVITY_FILE)
  if not os.path.exists(path):
    raise SystemExit(f"{path} is missing: run python -m evdg.sensitivity "
                     f"--workdir={f.workdir} --split={f.split} "
                     f"--fovs={f.fov:g} first")
  result = maps_lib.load_sensitivity(path)
  if result["meta"]["split"] != f.split:
    raise SystemExit(f"{path} is of the {result['meta']['split']} split, "
                     f"not {f.split}")
  cells = grid_cells(result, f.fov)
  init = sensors.get("base").replace(name="init", fov_deg=float(f.fov))
  runs = []
  for config in [c.strip() for c in f.budgets.split(",") if c.strip()]:
    budget = budget_rate(cells, config)
    opts = types.SimpleNamespace(
        workdir=f.workdir, checkpoint="best", split=f.split,
        batches=f.batches, batch_size=4, seq_len=0, temperature=0.2,
        smooth_points=f.smooth_points, data_dir=f.data_dir,
        max_events_per_s=budget, steps=f.steps, lr=f.lr)
    res = search_cli.search_workdir(opts, init, log=lambda *_: None)
    best = best_within(cells, budget)
    frames_grid = sum(int(r.get("windows") or 0) for r in cells)
    run = {
        "budget_config": config, "budget": budget,
        "search": {k: res[k] for k in ("setting", "AP", "AP50",
                                       "events_per_s", "evaluations",
                                       "loss_evaluations",
                                       "rate_evaluations")},
        # Each batch step evaluates the setting and, smoothed, the
        # design's points around it.
        "search_batch_frames": res["loss_evaluations"]
        * res["frames_per_loss"]
        * (1 + (f.smooth_points if f.smooth_points > 1 else 0)),
        "trajectory": res["trajectory"],
        "grid_best": None if best is None else {
            k: best[k] for k in ("th_p", "th_n", "refractory_us", "AP",
                                 "AP50", "events_per_s")},
        "grid_evaluations": len(cells), "grid_frames": frames_grid}
    if best is not None and res["AP"] is not None:
      run["ap_difference_points"] = 100 * (res["AP"] - best["AP"])
    runs.append(run)
    s = res["setting"]
    print(f"budget {config} ({budget:.4g} ev/s): search th_p "
          f"{s['th_p']:.3f} th_n {s['th_n']:.3f} T_r "
          f"{s['refractory_us']:.0f} us AP {100 * (res['AP'] or 0):.2f} % "
          f"at {res['events_per_s']:.4g} ev/s; grid best "
          + ("none" if best is None else
             f"{best['th_p']:g}/{best['th_n']:g}/{best['refractory_us']:g}"
             f" AP {100 * best['AP']:.2f} % at {best['events_per_s']:.4g}")
          + f"; evaluations {res['evaluations']} vs {len(cells)} "
          f"({res['loss_evaluations']} batch steps)", flush=True)
  if f.figure:
    print(f"wrote {draw(result, runs, f.fov, f.figure)}")
  if f.json:
    print(json.dumps({"budgets": runs, "grid_evaluations": len(cells),
                      "workdir": f.workdir, "split": f.split,
                      "smooth_points": f.smooth_points, "steps": f.steps}))


if __name__ == "__main__":
  main(sys.argv[1:])
