"""Benchmark: event file readers, evdg's and the registry's, on the same files.

1. Readers. One recording of --events random sorted events (1280 x 720,
   60 s, one row in 20 a same-time burst of 12 events, as an EVT 3.0
   vector word holds them) is written in every container evdg reads: DAT,
   RAW EVT 2.0, RAW EVT 3.0, HDF5 (Metavision's /CD/events uncompressed,
   and the plain events/x,y,t,p with gzip), AEDAT4 (uncompressed and LZ4).
   Each file is read whole by `evdg.events.io.read_events` and, in the
   same run, by the libraries that read it: expelliarmus (DAT, EVT 2.0,
   EVT 3.0), evlib (EVT 2.0, EVT 3.0, plain HDF5, AEDAT4; `load_events`
   collected, then its columns as NumPy), aedat and dv-processing
   (AEDAT4), h5py alone (the plain HDF5 columns, no checks). Each result is
   compared with the events written: "ok", or "WRONG" and how many
   timestamps differ. Also timed: evdg's streaming pass
   (`evdg.events.windows.event_windows`, 50 ms windows, 1 M-event blocks).
   Figures: events/s, the median of --repeats reads (after one untimed
   read). A library that is not installed is skipped with a line.

2. Latency (with --workdir, a trained run): `evdg.applications.recording.
   predict_recording` over a --seconds recording at the run's frame size,
   --rate events/s, in every container: per-window latency p50 / p99 (ms,
   model only and end to end, the first compiling chunk left out) and the
   real-time factor, at the run's eval.seq_len and at --seq_len=1 (after
   one untimed pass that compiles the step for the recording's event
   buckets).

  ./run.sh bench formats                       # 10 M events, 5 repeats
  ./run.sh bench formats --quick               # 1 M events, a check
  ./run.sh bench formats --workdir=W --skip_readers
"""

from __future__ import annotations

import pathlib
import tempfile
import time

from absl import flags
import numpy as np

from benchmarks import timing
from evdg.core import command_line as cli
from evdg.events import io as evio
from evdg.events import windows as windows_lib
from evdg.events.types import EVENT_DTYPE, make_events

W, H = 1280, 720
DURATION_US = 60_000_000

FLAGS = flags.FlagValues()
flags.DEFINE_integer("events", 10_000_000, "events in the recording",
                     flag_values=FLAGS)
flags.DEFINE_integer("repeats", 5, "timed reads per reader",
                     flag_values=FLAGS)
flags.DEFINE_bool("quick", False, "1 M events, 2 repeats",
                  flag_values=FLAGS)
flags.DEFINE_bool("skip_readers", False, "only the latency part",
                  flag_values=FLAGS)
cli.define_workdir(FLAGS, "A trained workdir for the latency part.")
cli.define_checkpoint(FLAGS, "last")
flags.DEFINE_float("seconds", 10.0, "length of the latency recording",
                   flag_values=FLAGS)
flags.DEFINE_integer("rate", 100_000, "events per second of the latency "
                     "recording", flag_values=FLAGS)
flags.DEFINE_integer("window_ms", 50, "window length (latency part)",
                     flag_values=FLAGS)

# (label, write_events format, writer options, file name)
CONTAINERS = [
    ("DAT", "dat", {}, "rec_td.dat"),
    ("RAW EVT 2.0", "evt2", {}, "rec2_td.raw"),
    ("RAW EVT 3.0", "evt3", {}, "rec3_td.raw"),
    ("HDF5 Metavision, uncompressed", "hdf5", {"layout": "metavision"},
     "rec_mv.h5"),
    ("HDF5 plain, gzip", "hdf5", {"layout": "plain", "compression": "gzip"},
     "rec_plain.h5"),
    ("AEDAT4, uncompressed", "aedat4", {}, "rec.aedat4"),
    ("AEDAT4, LZ4", "aedat4", {"compression": "lz4"}, "rec_lz4.aedat4"),
]


def recording(n: int, seed: int = 0, width: int = W, height: int = H,
              duration_us: int = DURATION_US) -> np.ndarray:
  """n sorted random events; bursts of 12 on one row at one time."""
  rng = np.random.default_rng(seed)
  t = np.sort(rng.integers(0, duration_us, n))
  x = rng.integers(0, width, n)
  y = rng.integers(0, height, n)
  p = rng.integers(0, 2, n)
  starts = np.arange(0, n - 12, 240)  # 12 of every 240 events: 1 row in 20
  idx = (starts[:, None] + np.arange(12)).reshape(-1)
  t[idx] = np.repeat(t[starts], 12)
  y[idx] = np.repeat(y[starts], 12)
  p[idx] = np.repeat(p[starts], 12)
  x[idx] = (np.repeat(x[starts] // 12 * 12, 12)
            + np.tile(np.arange(12), starts.size)) % width
  order = np.lexsort((x, t))  # sorted by t, bursts by x
  return make_events(t[order], x[order], y[order], p[order])


def _as_events(t, x, y, p) -> np.ndarray:
  ev = np.empty(len(t), EVENT_DTYPE)
  ev["t"], ev["x"], ev["y"], ev["p"] = t, x, y, np.asarray(p) > 0
  return ev


def _libraries():
  """{container label: [(reader label, fn(path) -> EVENT_DTYPE)]}, the
  installed libraries only (a line says which are missing)."""
  out = {c[0]: [] for c in CONTAINERS}
  try:
    import expelliarmus  # pylint: disable=g-import-not-at-top
    for label, enc in (("DAT", "DAT"), ("RAW EVT 2.0", "EVT2"),
                       ("RAW EVT 3.0", "EVT3")):
      def read(path, enc=enc):
        a = expelliarmus.Wizard(encoding=enc).read(path)
        return _as_events(a["t"], a["x"], a["y"], a["p"])
      out[label].append(("expelliarmus " + expelliarmus_version(), read))
  except ImportError:
    print("  (expelliarmus not installed: skipped)")
  try:
    import evlib  # pylint: disable=g-import-not-at-top

    def read_evlib(path):
      df = evlib.load_events(str(path), sort=False).collect()
      return _as_events(df["t"].dt.total_microseconds().to_numpy(),
                        df["x"].to_numpy(), df["y"].to_numpy(),
                        df["polarity"].to_numpy())
    for label in ("RAW EVT 2.0", "RAW EVT 3.0", "HDF5 plain, gzip",
                  "AEDAT4, uncompressed", "AEDAT4, LZ4"):
      out[label].append((f"evlib {_version('evlib')}", read_evlib))
  except ImportError:
    print("  (evlib not installed: skipped)")
  try:
    import aedat  # pylint: disable=g-import-not-at-top

    def read_aedat(path):
      parts = [p["events"] for p in aedat.Decoder(str(path)) if "events" in p]
      a = np.concatenate(parts)
      return _as_events(a["t"], a["x"], a["y"], a["on"])
    for label in ("AEDAT4, uncompressed", "AEDAT4, LZ4"):
      out[label].append((f"aedat {_version('aedat')}", read_aedat))
  except ImportError:
    print("  (aedat not installed: skipped)")
  try:
    import dv_processing as dv  # pylint: disable=g-import-not-at-top

    def read_dv(path):
      rec = dv.io.MonoCameraRecording(str(path))
      parts = []
      while rec.isRunning():
        batch = rec.getNextEventBatch()
        if batch is not None:
          parts.append(batch.numpy())
      a = np.concatenate(parts)
      return _as_events(a["timestamp"], a["x"], a["y"], a["polarity"])
    for label in ("AEDAT4, uncompressed", "AEDAT4, LZ4"):
      out[label].append((f"dv-processing {_version('dv-processing')}",
                         read_dv))
  except ImportError:
    print("  (dv-processing not installed: skipped)")
  import h5py  # pylint: disable=g-import-not-at-top

  def read_h5py(path):
    with h5py.File(path, "r") as f:
      g = f["events"]
      return _as_events(g["t"][...], g["x"][...], g["y"][...], g["p"][...])
  out["HDF5 plain, gzip"].append(
      (f"h5py {h5py.__version__} columns, no checks", read_h5py))
  return out


def _version(dist: str) -> str:
  from importlib import metadata  # pylint: disable=g-import-not-at-top
  try:
    return metadata.version(dist)
  except metadata.PackageNotFoundError:
    return "?"


def expelliarmus_version() -> str:
  return _version("expelliarmus")


def _verdict(got: np.ndarray, ev: np.ndarray) -> str:
  if got.size != ev.size:
    return f"WRONG: {got.size} events, not {ev.size}"
  bad = {k: int(np.count_nonzero(got[k] != ev[k])) for k in "txyp"}
  if not any(bad.values()):
    return "ok"
  return "WRONG: " + ", ".join(f"{v} {k}" for k, v in bad.items() if v)


def _stream(path) -> int:
  with evio.open_events(path) as f:
    return sum(e.size for _, _, e in windows_lib.event_windows(f, 50_000))


def bench_readers(tmp: pathlib.Path, n: int, repeats: int) -> None:
  t0 = time.perf_counter()
  ev = recording(n)
  paths = {}
  for label, fmt, kw, name in CONTAINERS:
    evio.write_events(tmp / name, ev, W, H, fmt, **kw)
    paths[label] = tmp / name
  print(f"readers: {n / 1e6:g} M events, {W}x{H}, 60 s (files written in "
        f"{time.perf_counter() - t0:.0f} s); M events/s, median of "
        f"{repeats}")
  libs = _libraries()
  for label, _, _, _ in CONTAINERS:
    path = paths[label]
    size = path.stat().st_size / 2**20
    print(f"{label} ({size:.0f} MiB):")
    readers = [("evdg read_events", evio.read_events)] + libs[label]
    for name, fn in readers:
      try:
        got = fn(path)
      except Exception as e:  # pylint: disable=broad-except
        print(f"  {name:44s}   fails: {type(e).__name__}: "
              f"{str(e).splitlines()[0][:100]}")
        continue
      verdict = _verdict(got, ev)
      del got
      s = timing.median_seconds(lambda fn=fn: fn(path), repeats)
      print(f"  {name:44s} {n / s / 1e6:7.1f} ({s * 1e3:6.0f} ms) {verdict}")
    s = timing.median_seconds(lambda: _stream(path), repeats)
    print(f"  {'evdg event_windows, 50 ms, 1 M-event blocks':44s} "
          f"{n / s / 1e6:7.1f} ({s * 1e3:6.0f} ms)")


def bench_latency(tmp: pathlib.Path, a) -> None:
  from data_pipeline import sources  # pylint: disable=g-import-not-at-top
  from evdg.applications import recording as rec_lib  # pylint: disable=g-import-not-at-top
  from evdg.evaluation import streaming as evaluation  # pylint: disable=g-import-not-at-top
  window_us = a.window_ms * 1000
  config, model, variables, step, (h, w), _ = sources.load_for_window(
      a.workdir, a.checkpoint, window_us)
  seconds = 1.0 if a.quick else a.seconds
  ev = recording(int(a.rate * seconds), width=w, height=h,
                 duration_us=int(seconds * 1e6))
  print(f"latency: {a.workdir} (step {step}, model {config.model.name} "
        f"{w}x{h}, eval.seq_len {config.eval.seq_len}), {seconds:g} s at "
        f"{a.rate} ev/s, {a.window_ms} ms windows; ms per window, the "
        "first (compiling) chunk left out")
  for seq_len in (int(config.eval.seq_len), 1):
    eval_step = evaluation.eval_step_from_config(
        model, eval_cfg=config.eval, data_cfg=config.data, height=h,
        width=w)
    # One untimed pass first: it compiles the step for every event bucket
    # the recording needs, which would otherwise land in the first file's
    # percentiles.
    warm = tmp / "lat_warm_td.dat"
    evio.write_dat(warm, ev, w, h)
    with rec_lib.open_recording(warm, height=h, width=w) as f:
      rec_lib.predict_recording(
          model, variables, f, window_us, height=h, width=w,
          data_cfg=config.data, eval_cfg=config.eval, progress=False,
          eval_step=eval_step, seq_len=seq_len)
    for label, fmt, kw, name in CONTAINERS:
      path = tmp / f"lat_{name}"
      evio.write_events(path, ev, w, h, fmt, **kw)
      with rec_lib.open_recording(path, height=h, width=w) as f:
        _, s = rec_lib.predict_recording(
            model, variables, f, window_us, height=h, width=w,
            data_cfg=config.data, eval_cfg=config.eval, progress=False,
            eval_step=eval_step, seq_len=seq_len)
      lat = s["latency"]
      print(f"  L={seq_len:<2d} {label:30s} model p50 "
            f"{lat['model_ms_p50']:6.2f} p99 {lat['model_ms_p99']:6.2f}, "
            f"end to end p50 {lat['e2e_ms_p50']:6.2f} p99 "
            f"{lat['e2e_ms_p99']:6.2f}; real-time factor "
            f"{s['realtime_factor']:5.1f}x ("
            f"{s['steady_realtime_factor']:5.1f}x steady)")


def main(argv=None):
  cli.parse(FLAGS, argv, prog="benchmarks/bench_formats.py", doc=__doc__)
  a = FLAGS
  n, repeats = (1_000_000, 2) if a.quick else (a.events, a.repeats)
  with tempfile.TemporaryDirectory(prefix="evdg_bench_formats_") as d:
    tmp = pathlib.Path(d)
    if not a.skip_readers:
      bench_readers(tmp, n, repeats)
    if a.workdir:
      bench_latency(tmp, a)
    else:
      print("latency: skipped, needs --workdir=<a trained workdir>")


if __name__ == "__main__":
  main()
