"""Events of one sequence under any sensor setting, from the kept frames.

  python -m data_pipeline.resimulate --preset=smoke --split=train \\
      --sequence=0 --sensor=th_p=0.5,th_n=0.5,refractory_us=10,fov=90 \\
      --out=/tmp/base.npz
  python -m data_pipeline.resimulate --preset=small --split=test \\
      --sequence=evdg-small-base-t11r00 --sensor=e3 --out=e3.npz

Needs the frames of the sequence at the sensor's FoV, stored by a build
with --keep_frames (python -m data_pipeline.generate --preset=P
--configs=all --keep_frames). --sequence is the index within the split
(the dataset's storage order), tTTrRR, or a sequence id
evdg-<preset>-<config>-tTTrRR. --sensor is a paper configuration name or
th_p=, th_n= (contrast thresholds, log-intensity units), refractory_us=
(us), fov= (degrees) and optionally log_eps=, sigma_pos=, sigma_neg=,
noise_seed=. The output .npz holds t (int64 us), x, y (uint16, the stored
grid), p (uint8, 0 = OFF, 1 = ON) of the events of every label window
[t_end - 50 ms, t_end), window_offsets, t_start_us, t_end_us and meta;
for a paper configuration they equal the dataset's events exactly
(data_pipeline/resimulation.py).
"""

from __future__ import annotations

import os
import sys
from typing import Sequence

from absl import flags

from data_pipeline import layout
from data_pipeline import presets as presets_lib
from data_pipeline import resimulation
from evdg.core import command_line as cli
from evdg.core import errors

FLAGS = flags.FlagValues()
flags.DEFINE_string("preset", presets_lib.DEFAULT_PRESET,
                    f"size preset: {', '.join(presets_lib.PRESETS)}",
                    flag_values=FLAGS)
cli.define_split(FLAGS, "train", choices=presets_lib.SPLITS)
flags.DEFINE_string("sequence", "0",
                    "index within the split, tTTrRR, or a sequence id "
                    "evdg-<preset>-<config>-tTTrRR", flag_values=FLAGS)
flags.DEFINE_string("sensor", None,
                    "a paper configuration (base, e1, ...) or "
                    "th_p=..,th_n=..,refractory_us=..,fov=.. [,log_eps=.., "
                    "sigma_pos=.., sigma_neg=.., noise_seed=..]",
                    flag_values=FLAGS)
flags.DEFINE_string("out", None, "output .npz file", flag_values=FLAGS)
cli.define_data_dir(FLAGS)


def main(argv: Sequence[str] | None = None) -> int:
  """CLI entry point; `argv` without the program name. Returns the exit
  status: 0, 1 for missing or damaged frames, 2 for usage errors."""
  prog = "python -m data_pipeline.resimulate"
  cli.parse_flags_only(FLAGS, argv, prog=prog, doc=__doc__)
  f = FLAGS
  try:
    if not f.sensor or not f.out:
      raise ValueError("--sensor and --out are required")
    sensor = resimulation.sensor_setting(f.sensor)
    town, route = resimulation.parse_sequence(f.preset, f.split, f.sequence)
  except ValueError as e:
    cli.usage_error(prog, str(e))
  data_dir = os.path.abspath(f.data_dir or layout.default_data_dir())
  try:
    w = resimulation.resimulate_windows(f.preset, f.split, f.sequence,
                                        sensor, data_dir)
  except errors.EvdgError as e:
    # The message names the file and the command that fixes it.
    print(f"{prog}: error: {e}", file=sys.stderr)
    return 1
  resimulation.write_events(f.out, w, {
      "preset": f.preset, "split": f.split, "town": town, "route": route,
      "sequence_id": layout.sequence_id(f.preset, sensor.name, town, route),
      "sensor": sensor.to_dict()})
  n = sum(len(e) for e in w.events)
  print(f"{n} events in {len(w.events)} windows "
        f"[{int(w.t_start_us[0])}, {int(w.t_end_us[-1])}) us -> {f.out}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
