"""Benchmark: Prophesee DAT decoding and Gen1 conversion throughput.

1. Decoding. A generated 10 M-event DAT file (304 x 240, sorted times) is
   read whole by `evdg.events.io.read_dat` and by a plain baseline in the
   same run: `np.fromfile` of the records + the bit masks into EVENT_DTYPE,
   with no checks. Also timed: 200 random 50 ms window reads (binary search
   on the memory-mapped time column, then decoding the slice). The decoded
   arrays are checked to be identical.

2. Conversion. One 60 s Gen1-sized synthetic sequence (304 x 240) with
   labels at 4 Hz (240 label frames, 3 boxes each) through
   `data_pipeline.prophesee.convert_sequence` (windows, label filters,
   schema validation), and the .npz write. Event rate: 20 M events per
   60 s (333 k ev/s) by default: Gen1 is ~750 GB raw over ~39 h at 8 bytes
   per event, i.e. ~40 M events per minute on average, and quiet recordings
   are far below that (`--events-per-minute` to change it).

Figures are medians over repeats; files go to a temporary folder that is
removed at the end.

  ./run.sh bench io            # full run
  ./run.sh bench io --quick    # a short check that it works (1 M events)
"""

from __future__ import annotations

import pathlib
import tempfile

from absl import flags
import numpy as np

from benchmarks import timing
from data_pipeline import prophesee
from evdg.core import command_line as cli
from evdg.events import io as evio
from evdg.events.types import EVENT_DTYPE

W, H = 304, 240



def _write_events(path, n, duration_us, seed=0):
  """Writes n random sorted events over duration_us in 1 M chunks (bounded
  memory)."""
  rng = np.random.default_rng(seed)
  t = np.sort(rng.integers(0, duration_us, n))
  ev = np.empty(n, EVENT_DTYPE)
  ev["t"] = t
  ev["x"] = rng.integers(0, W, n)
  ev["y"] = rng.integers(0, H, n)
  ev["p"] = rng.integers(0, 2, n)
  evio.write_dat(path, ev, W, H)
  return ev


def _baseline_read(path):
  """np.fromfile + bit masks, no validation."""
  off = evio.dat_header(path).data_offset
  raw = np.fromfile(path, dtype=np.uint32, offset=off).reshape(-1, 2)
  w = raw[:, 1]
  ev = np.empty(raw.shape[0], EVENT_DTYPE)
  ev["t"] = raw[:, 0]
  ev["x"] = w & 0x3FFF
  ev["y"] = (w & 0x0FFFC000) >> 14
  ev["p"] = (w & 0x10000000) >> 28
  return ev


def bench_decode(tmp, n, repeats):
  path = tmp / "decode_td.dat"
  _write_events(path, n, 60_000_000)
  a, b = evio.read_dat(path), _baseline_read(path)
  assert np.array_equal(a, b), "reader and baseline disagree"
  s_ours = timing.median_seconds(lambda: evio.read_dat(path), repeats)
  s_base = timing.median_seconds(lambda: _baseline_read(path), repeats)
  rng = np.random.default_rng(1)
  starts = rng.integers(0, 60_000_000 - 50_000, 200)
  def windows():
    return sum(evio.read_dat(path, int(s), int(s) + 50_000).size
               for s in starts)
  n_win = windows()
  s_win = timing.median_seconds(windows, repeats)
  print(f"decode {n / 1e6:.0f} M events ({path.stat().st_size / 2**20:.0f} "
        "MiB):")
  print(f"  read_dat full           {n / s_ours / 1e6:8.1f} M ev/s "
        f"({s_ours * 1e3:.0f} ms)")
  print(f"  np.fromfile + masks     {n / s_base / 1e6:8.1f} M ev/s "
        f"({s_base * 1e3:.0f} ms)")
  print(f"  ratio read_dat/baseline {s_base / s_ours:8.2f} x speed")
  print(f"  200 x 50 ms windows     {s_win / 200 * 1e6:8.0f} us/window "
        f"({n_win / s_win / 1e6:.1f} M ev/s)")


def bench_convert(tmp, events_per_minute, repeats):
  dat = tmp / "conv_td.dat"
  _write_events(dat, events_per_minute, 60_000_000, seed=2)
  label_t = np.arange(1, 241) * 250_000
  rows = []
  for t in label_t:
    rows += [(t, 10, 20, 60, 40, 0, 1.0, 1), (t, 150, 80, 20, 50, 1, 1.0, 2),
             (t, 200, 200, 5, 5, 0, 1.0, 3)]
  bbox = tmp / "conv_bbox.npy"
  np.save(bbox, np.array(rows, [("ts", "<u8"), ("x", "<f4"), ("y", "<f4"),
                                ("w", "<f4"), ("h", "<f4"),
                                ("class_id", "u1"), ("confidence", "<f4"),
                                ("track_id", "<u4")]))
  conv = lambda: prophesee.convert_sequence(dat, bbox, "gen1")
  exs = conv()
  s_conv = timing.median_seconds(conv, repeats)
  s_write = timing.median_seconds(
      lambda: prophesee.write_sequence_npz(tmp / "conv.npz", exs,
                                           prophesee.GEN1.class_names),
      repeats)
  n_win = sum(ex["events"].size for ex in exs)
  print(f"convert 60 s Gen1 sequence, {events_per_minute / 1e6:.1f} M events,"
        f" {len(exs)} label frames ({n_win / 1e6:.2f} M events in windows):")
  print(f"  convert_sequence        {s_conv * 1e3:8.0f} ms "
        f"({len(exs) / s_conv:.0f} frames/s, "
        f"{events_per_minute / s_conv / 1e6:.1f} M file ev/s)")
  print(f"  write_sequence_npz      {s_write * 1e3:8.0f} ms")
  print(f"  realtime factor         {60.0 / (s_conv + s_write):8.0f} x")


FLAGS = flags.FlagValues()
flags.DEFINE_bool("quick", False, "small sizes, a smoke check",
                  flag_values=FLAGS)
flags.DEFINE_integer("events", 10_000_000, "events in the decoded DAT file",
                     flag_values=FLAGS)
flags.DEFINE_integer("events-per-minute", 20_000_000,
                     "event rate of the converted recording",
                     flag_values=FLAGS)
flags.DEFINE_integer("repeats", 5, "timed repeats", flag_values=FLAGS)


def main(argv=None):
  cli.parse(FLAGS, argv, prog="benchmarks/bench_io.py", doc=__doc__)
  a = FLAGS
  n, epm, rep = a.events, a["events-per-minute"].value, a.repeats
  if a.quick:
    n, epm, rep = 1_000_000, 1_000_000, 2
  with tempfile.TemporaryDirectory(prefix="evdg_bench_io_") as d:
    tmp = pathlib.Path(d)
    bench_decode(tmp, n, rep)
    bench_convert(tmp, epm, rep)


if __name__ == "__main__":
  main()
