"""AP against the evaluation rate: frequency generalisation of trained runs.

  python -m experiments.frequency --workdirs=workdirs/rvt_joint,workdirs/ssms_joint
      [--window_ms=10,25,50,100] [--configs=base] [--checkpoint=best]
      [--split=test|validation] [--out=DIR]

A detector trained on windows of P ms (50 ms, 20 Hz, on the synthetic
presets) is streamed again over the test split (or --split=validation, on
which a recipe such as the H2 weight is chosen) in windows of w ms for each
w of --window_ms (`evdg.cli.evaluate.evaluate_workdir(window_ms=w)`, protocol in
`evdg.evaluation.window_length`): the stream then advances w per model step,
i.e. the detector runs at 1000 / w Hz. S5 backbones get the step scale w / P; an
LSTM has no time step and runs as trained. w = P is the default evaluation.

Writes to --out (default: the first workdir; `frequency_<split>.*` for a
split other than test):
  frequency.json  {"records": [...], "meta": {...}}: one record per
                  (workdir, configuration, window): workdir, name (the
                  run's config.name), model (config.model.name), h2_weight,
                  checkpoint, step, split, window_ms, rate_hz,
                  trained_window_ms, config, AP, AP50;
  frequency.png   AP against the evaluation rate (log axis), one line per
                  (run, configuration), the trained rate marked.
An evaluation already on disk (a workdir's `results_window<w>ms.json`, or
`results.json` for w = P; `results_validation*` on the validation split)
is reused when it is of the same checkpoint step
and holds the configuration; otherwise it is run (and written beside the
others, as `python -m evdg.evaluate --window_ms` writes it).
"""

from __future__ import annotations

import json
import pathlib
from typing import Any, Callable, Sequence

from absl import flags
from absl import logging

from data_pipeline import sources
from evdg.applications import plotting
from evdg.cli import evaluate
from evdg.core import command_line as cli
from evdg.core import sensors
from evdg.data import input_pipeline
from evdg.evaluation import results as results_lib
from evdg.evaluation import window_length as eval_windows
from evdg.training import checkpoint as ckpt_lib

PROG = "python -m experiments.frequency"
FLAGS = flags.FlagValues()
_WORKDIRS = flags.DEFINE_list("workdirs", None, "Training workdirs.",
                              flag_values=FLAGS)
_WINDOWS = flags.DEFINE_list("window_ms", ["10", "25", "50", "100"],
                             "Evaluation windows (ms); each must divide the "
                             "trained window or be a multiple of it.",
                             flag_values=FLAGS)
_CONFIGS = flags.DEFINE_string("configs", "base",
                               "all, or comma-separated names.",
                               flag_values=FLAGS)
_CHECKPOINT = cli.define_checkpoint(FLAGS)
_SPLIT = cli.define_split(FLAGS, "test", "Split to evaluate on (choose recipes on " "validation).",
                 choices=("test", "validation"))
_OUT = flags.DEFINE_string("out", None, "Output folder (default: the first "
                           "workdir).", flag_values=FLAGS)


def parse_windows(values: Sequence[str]) -> list[int]:
  """Window lengths (ms, positive ints, sorted, distinct) from text.

  Raises:
    ValueError: a value that is not a positive integer, or a repeat.
  """
  out = []
  for v in values:
    try:
      w = int(str(v).strip())
    except ValueError:
      raise ValueError(f"--window_ms takes integers (ms), got {v!r}") from None
    if w <= 0:
      raise ValueError(f"--window_ms values must be > 0, got {w}")
    if w in out:
      raise ValueError(f"--window_ms lists {w} twice")
    out.append(w)
  return sorted(out)


def _stored(workdir: pathlib.Path, window_ms: int | None, step: int,
            configs: Sequence[str],
            split: str = "test") -> dict[str, Any] | None:
  """A results file of `workdir` on `split` at `window_ms` (None: the
  default windows) for `step` holding every configuration, or None."""
  path = workdir / f"{results_lib.results_stem(split, window_ms)}.json"
  if not path.exists():
    return None
  res = json.loads(path.read_text())
  if res.get("meta", {}).get("step") != step:
    return None
  if not all(c in res.get("per_config", {}) for c in configs):
    return None
  return res


def _trained_window_ms(data, configs: Sequence[str],
                      split: str = "test") -> float:
  """The window P (ms) the run was trained on: its dataset's (a source's
  `window_us()`, else the length of its first test record)."""
  if hasattr(data, "window_us"):
    return data.window_us() / 1000
  src = input_pipeline.open_split(data, split, list(configs), "")
  return eval_windows.record_window_us(src, configs[0]) / 1000


def run_curve(workdir, windows_ms: Sequence[int], configs: Sequence[str],
              checkpoint: str = "best", *, data=None, split: str = "test",
              log: Callable[..., object] = print) -> list[dict[str, Any]]:
  """AP and AP50 of one trained run at each evaluation window.

  Args:
    workdir: a training workdir.
    windows_ms: evaluation windows in ms.
    configs: the configurations to evaluate (paper names, or the run's
      recording sources).
    checkpoint: best | last | STEP.
    data: the dataset to evaluate on (default the run's own source).
    split: "test" or "validation".
    log: progress lines.

  Returns:
    One record per (configuration, window), as in frequency.json.
  """
  workdir = pathlib.Path(workdir)
  config = ckpt_lib.load_config(workdir)
  ck = ckpt_lib.Checkpointer(workdir, keep=config.train.keep_checkpoints)
  try:
    step = ck.resolve(checkpoint)
  finally:
    ck.close()
  trained_ms = _trained_window_ms(data or sources.from_config(config),
                                  configs, split)
  out = []
  for w in windows_ms:
    # The trained window is the default evaluation (exactly: eval_windows).
    key = None if w == trained_ms else w
    res = _stored(workdir, key, step, configs, split)
    if res is None:
      res = evaluate.evaluate_workdir(workdir, checkpoint, ",".join(configs),
                                      split, log=log, window_ms=key,
                                      data=data)
    for c in configs:
      m = res["per_config"][c]
      out.append({
          "workdir": str(workdir), "name": config.name,
          "model": config.model.name,
          "h2_weight": float(config.loss.get("h2_weight", 0.0)),
          "checkpoint": checkpoint, "step": int(step), "split": split,
          "window_ms": int(w),
          "rate_hz": 1000.0 / w, "trained_window_ms": trained_ms,
          "config": c, "AP": m["AP"], "AP50": m["AP50"]})
  return out


def plot(records: Sequence[dict[str, Any]], out_path) -> str:
  """AP (%) against the evaluation rate (Hz, log axis): one line per (run,
  configuration); a hollow marker at each run's trained rate."""
  plt = plotting.pyplot()
  fig, ax = plt.subplots(figsize=(5.5, 3.6))
  lines: dict[tuple[str, str], list[dict[str, Any]]] = {}
  for r in records:
    lines.setdefault((r["workdir"], r["config"]), []).append(r)
  for (wd, c), rs in lines.items():
    rs = sorted(rs, key=lambda r: r["rate_hz"])
    ap = [100 * r["AP"] if r["AP"] is not None else float("nan") for r in rs]
    label = f"{rs[0]['name']} ({rs[0]['model']}"
    label += f", H2 {rs[0]['h2_weight']:g})" if rs[0]["h2_weight"] else ")"
    label += f" {sensors.DISPLAY_NAMES.get(c, c)}" if len(
        {k[1] for k in lines}) > 1 else ""
    (ln,) = ax.plot([r["rate_hz"] for r in rs], ap, "o-", label=label)
    for r, a in zip(rs, ap):
      if r["window_ms"] == r["trained_window_ms"]:
        ax.plot([r["rate_hz"]], [a], "o", ms=11, mfc="none",
                color=ln.get_color())
  ax.set_xscale("log")
  rates = sorted({r["rate_hz"] for r in records})
  ax.set_xticks(rates)
  ax.set_xticklabels([f"{v:g}" for v in rates])
  ax.set_xlabel("evaluation rate (Hz) = 1000 / window (ms)")
  ax.set_ylabel("AP (%)")
  ax.set_ylim(bottom=0)  # differences read against the whole AP
  splits = {r.get("split", "test") for r in records}
  which = f"{splits.pop().capitalize()} " if len(splits) == 1 else ""
  ax.set_title(f"{which}AP against the evaluation rate (circle: trained)")
  ax.grid(alpha=0.3)
  ax.legend(fontsize=7)
  fig.tight_layout()
  return plotting.save(fig, out_path)


def main(argv=None) -> None:
  """The command: `argv` without the program name (None: sys.argv[1:])."""
  cli.parse_flags_only(FLAGS, argv, prog=PROG, doc=__doc__)
  logging.set_verbosity(logging.WARNING)
  if not _WORKDIRS.value:
    cli.usage_error(PROG, "--workdirs is required")
  try:
    windows = parse_windows(_WINDOWS.value)
    configs = sensors.parse_names(_CONFIGS.value)
  except ValueError as e:
    cli.usage_error(PROG, str(e))
  records = []
  for wd in _WORKDIRS.value:
    records += run_curve(wd, windows, configs, _CHECKPOINT.value,
                         split=_SPLIT.value)
  out = pathlib.Path(_OUT.value or _WORKDIRS.value[0])
  out.mkdir(parents=True, exist_ok=True)
  stem = "frequency" if _SPLIT.value == "test" else f"frequency_{_SPLIT.value}"
  (out / f"{stem}.json").write_text(json.dumps(
      {"records": records, "meta": {"windows_ms": windows,
                                    "configs": list(configs),
                                    "split": _SPLIT.value,
                                    "checkpoint": _CHECKPOINT.value}},
      indent=1))
  png = plot(records, out / f"{stem}.png")
  for r in records:
    ap = "-" if r["AP"] is None else f"{100 * r['AP']:.2f}"
    h2 = f" H2 {r['h2_weight']:g}" if r["h2_weight"] else ""
    print(f"{r['name']}{h2} {r['config']} {r['window_ms']:>4} ms "
          f"({r['rate_hz']:g} Hz): AP {ap} %")
  print(f"wrote {out / (stem + '.json')} and {png}")


if __name__ == "__main__":
  main()
