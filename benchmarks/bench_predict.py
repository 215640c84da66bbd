"""Benchmark: detection on recordings (`python -m evdg.predict`'s path).

A trained workdir streams (1) a synthetic recording of --seconds at the
trained frame size, --rate events per second (uniform positions, random
polarity), written with `evdg.events.write_dat`, and (2) every `--dat`
file given, through `evdg.applications.recording.predict_recording` with 50 ms
windows (the state carried, `config.eval.seq_len` windows per call). Reported
per
recording: windows/s and events/s over the whole run and after the first,
compiling, chunk (only the first recording compiles: the step is shared),
and the process's resident memory before and at its peak during the
pass.

  ./run.sh bench predict --workdir=workdirs/rvt_static
  ./run.sh bench predict --workdir=W --dat=FILE_td.dat --seconds=10
  ./run.sh bench predict --workdir=W --quick   # 1 s, a check that it works

Without --workdir (as in `./run.sh bench all`) it says so and skips.
"""

from __future__ import annotations

import pathlib
import tempfile

from absl import flags
import numpy as np

from data_pipeline import sources
from evdg.applications import recording
from evdg.core import command_line as cli
from evdg.evaluation import streaming as evaluation
from evdg.events import io as evio
from evdg.events.types import make_events

FLAGS = flags.FlagValues()
cli.define_workdir(FLAGS, "A trained workdir.")
cli.define_checkpoint(FLAGS, "last")
flags.DEFINE_multi_string("dat", [], "recordings to time as well",
                          flag_values=FLAGS)
flags.DEFINE_float("seconds", 10.0, "length of the synthetic recording",
                   flag_values=FLAGS)
flags.DEFINE_integer("rate", 100_000, "events per second of the synthetic "
                     "recording", flag_values=FLAGS)
flags.DEFINE_integer("window_ms", 50, "window length", flag_values=FLAGS)
flags.DEFINE_bool("quick", False, "a 1 s synthetic recording",
                  flag_values=FLAGS)


def synthetic_recording(path, seconds: float, rate: int, height: int,
                        width: int, seed: int = 0) -> pathlib.Path:
  """Writes `rate * seconds` uniform random events as a DAT file."""
  rng = np.random.default_rng(seed)
  n = int(rate * seconds)
  t = np.sort(rng.integers(0, int(seconds * 1e6), n))
  ev = make_events(t, rng.integers(0, width, n), rng.integers(0, height, n),
                   rng.integers(0, 2, n))
  evio.write_dat(path, ev, width, height)
  return pathlib.Path(path)


def time_recording(path, loaded, window_us) -> dict:
  """`predict_recording`'s stats of one recording (no progress bar).

  Args:
    path: the recording.
    loaded: (config, model, variables, (h, w), eval_step), shared by the
      recordings so that only the first one compiles.
    window_us: window length.
  """
  config, model, variables, (h, w), step = loaded
  dat = recording.open_recording(path, height=h, width=w)
  before = _reset_peak_rss()
  _, stats = recording.predict_recording(
      model, variables, dat, window_us, height=h, width=w,
      data_cfg=config.data, eval_cfg=config.eval, progress=False,
      eval_step=step)
  stats["rss_before_mib"] = before
  stats["peak_rss_mib"] = _status_mib("VmHWM")
  return stats


def _status_mib(key: str) -> float:
  """A `/proc/self/status` memory line (VmRSS, VmHWM) in MiB."""
  with open("/proc/self/status") as f:
    for line in f:
      if line.startswith(key + ":"):
        return int(line.split()[1]) / 1024
  return float("nan")


def _reset_peak_rss() -> float:
  """Resets the peak resident memory (Linux: clear_refs 5) so that it
  measures the pass alone, not the making of the recording; returns the
  resident memory now (MiB)."""
  try:
    with open("/proc/self/clear_refs", "w") as f:
      f.write("5")
  except OSError:
    pass  # then the peak includes what came before
  return _status_mib("VmRSS")


def main(argv=None):
  cli.parse(FLAGS, argv, prog="benchmarks/bench_predict.py", doc=__doc__)
  a = FLAGS
  if not a.workdir:
    # `./run.sh bench all` has no workdir to give: say so, do not fail.
    print("bench_predict: skipped, needs --workdir=<a trained workdir>")
    return
  seconds = 1.0 if a.quick else a.seconds
  window_us = a.window_ms * 1000
  config, model, variables, _, (h, w), _ = sources.load_for_window(
      a.workdir, a.checkpoint, window_us)
  step = evaluation.eval_step_from_config(
      model, eval_cfg=config.eval, data_cfg=config.data, height=h, width=w)
  loaded = (config, model, variables, (h, w), step)
  with tempfile.TemporaryDirectory(prefix="evdg_bench_predict_") as d:
    synth = synthetic_recording(pathlib.Path(d) / "synthetic_td.dat",
                                seconds, a.rate, h, w)
    for name, path in [(f"synthetic {seconds:g} s, {a.rate} ev/s, "
                        f"{w}x{h}", synth)] + [(p, p) for p in a.dat]:
      s = time_recording(path, loaded, window_us)
      steady = ("n/a" if s["steady_windows_per_s"] is None else
                f"{s['steady_windows_per_s']:.2f} windows/s, "
                f"{s['steady_events_per_s']:.0f} ev/s")
      print(f"{name}:\n  {s['windows']} windows, {s['events']} events in "
            f"{s['seconds']:.1f} s: {s['windows_per_s']:.2f} windows/s, "
            f"{s['events_per_s']:.0f} ev/s (after the first chunk: "
            f"{steady}); resident memory {s['rss_before_mib']:.0f} MiB "
            f"before, peak {s['peak_rss_mib']:.0f} MiB during the pass")


if __name__ == "__main__":
  main()
