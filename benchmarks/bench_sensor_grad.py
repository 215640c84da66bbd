"""The relaxed sensor's gradient against finite differences of the exact loss.

  ./run.sh bench sensor_grad --workdir=W [--settings=8] [--seed=0]
      [--batches=0] [--modes=soft,straight_through,secant]
      [--fd_step=0.15] [--secant_step=0.15] [--smooth_points=1]
      [--json]

For `--settings` random settings (th_p, th_n log-uniform in S_train's
thresholds 0.25-1.0, T_r log-uniform in 10-50 000 us, FoV 90, drawn from
`--seed`) the gradient check of `python -m evdg.sensor_grad` on the run's
validation split (kept frames; every sequence unless --batches): per mode
the relaxed gradient per unit of log setting, the central differences of
the exact loss and their cosine. Prints one line per setting and mode, then
per mode the share of the components whose signs agree and the mean
cosine (the goals: >= 80 % and >= 0.8), the seconds per check, and with
--json last a line {mode: {"sign_agreement", "mean_cosine", "checks":
[...]}}.
"""

from __future__ import annotations

import json
import statistics
import sys

import numpy as np
from absl import flags

from evdg.applications import sensor_grad
from evdg.cli import sensor_grad as sensor_grad_cli
from evdg.core import command_line as cli
from evdg.core import sensor_distribution
from evdg.events import secant_sim

FLAGS = flags.FlagValues()
cli.define_workdir(FLAGS, "A trained run whose data has kept validation "
                   "frames.")
flags.DEFINE_integer("settings", 8, "Random settings checked.",
                     flag_values=FLAGS)
flags.DEFINE_integer("seed", 0, "Seed of the settings.", flag_values=FLAGS)
flags.DEFINE_integer("batches", 0, "Batches of 4 sequences (0 = all).",
                     flag_values=FLAGS)
flags.DEFINE_string("modes", "soft,straight_through,secant", "Gradients.",
                    flag_values=FLAGS)
flags.DEFINE_float("fd_step", sensor_grad.FD_STEP, "Difference step, log "
                   "units.", flag_values=FLAGS)
flags.DEFINE_float("temperature", 0.1, "Soft crossings' temperature.",
                   flag_values=FLAGS)
flags.DEFINE_float("secant_step", secant_sim.STEP, "The "
                   "secant's half-width, log units.", flag_values=FLAGS)
flags.DEFINE_integer("smooth_points", 1, "Gradients averaged around each "
                     "setting (1, 4 or 8; half-width fd_step / 2).",
                     flag_values=FLAGS)
flags.DEFINE_bool("json", False, "Print a JSON line last.", flag_values=FLAGS)


def random_settings(n: int, seed: int):
  """`n` settings log-uniform in S_train's ranges at FoV 90."""
  d = sensor_distribution.SettingDistribution()
  rng = np.random.default_rng(seed)
  out = []
  for k in range(n):
    lu = lambda r: float(np.exp(rng.uniform(np.log(r[0]), np.log(r[1]))))
    out.append(sensor_grad.setting_of(
        np.log([lu(d.th_p), lu(d.th_n), lu(d.refractory_us)]), 90.0,
        name=f"random{k}"))
  return out


def main(argv=None) -> None:
  cli.parse_flags_only(FLAGS, argv, prog="benchmarks/bench_sensor_grad.py",
                       doc=__doc__)
  f = FLAGS
  if not f.workdir:
    raise SystemExit("--workdir is required")
  settings = random_settings(f.settings, f.seed)
  out = {}
  for mode in [m.strip() for m in f.modes.split(",") if m.strip()]:
    checks = []
    for s in settings:
      probe = sensor_grad_cli.open_probe(
          f.workdir, s, batches=f.batches, mode=mode,
          temperature=f.temperature, secant_step=f.secant_step,
          smooth_points=f.smooth_points, smooth_radius=f.fd_step / 2)
      r = sensor_grad.gradient_check(probe, s, f.fd_step)
      checks.append(r)
      g, d = r["grad"], r["fd"]
      print(f"{mode} {s.pos_threshold:.3f}/{s.neg_threshold:.3f}/"
            f"{s.refractory_us:.0f}us: grad "
            + " ".join(f"{g[k]:+.4f}" for k in sensor_grad.PARAMS)
            + " fd " + " ".join(f"{d[k]:+.4f}" for k in sensor_grad.PARAMS)
            + f" cos {r['cosine'] if r['cosine'] is None else round(r['cosine'], 3)}"
            f" signs {r['signs_agree']}/3 ({r['seconds']:.0f} s)",
            flush=True)
    cos = [c["cosine"] for c in checks if c["cosine"] is not None]
    out[mode] = {
        "sign_agreement": round(sum(c["signs_agree"] for c in checks)
                                / (3 * len(checks)), 3),
        "mean_cosine": round(statistics.mean(cos), 3) if cos else None,
        "seconds_per_check": round(statistics.median(
            c["seconds"] for c in checks), 1),
        "checks": [{k: c[k] for k in ("setting", "grad", "fd", "cosine",
                                      "signs_agree", "loss", "exact_loss")}
                   for c in checks]}
    print(f"{mode}: signs agree on {100 * out[mode]['sign_agreement']:.0f} % "
          f"of the components, mean cosine {out[mode]['mean_cosine']} "
          f"({len(checks)} settings, fd step {f.fd_step})")
  if f.json:
    print(json.dumps(out))


if __name__ == "__main__":
  main(sys.argv[1:])
