"""Runs a sweep defined next to a config, one workdir per run, then a summary.

A config file defines `sweep(add, arg=None)` that calls
`add(name=..., arg=..., **overrides)` once per run (`arg` optional: it
replaces the config argument for that run; overrides are dotted config
fields). Each run is

  python -m evdg.main --config=<file>:<arg> --config.<k>=<v> ...
      --workdir=<base>/<name>

run sequentially (a finished run is skipped, a killed one resumes). At the
end the tables of all runs are rendered side by side into
<base>/summary.md.

  python -m experiments.sweep --config=configs/joint.py --arg=smoke \
      --base=workdirs/sweep [--only=mixture_] [--dry_run]
"""

import importlib.util
import pathlib
import subprocess
import sys

from absl import flags

from evdg.core import command_line as cli

PROG = "python -m experiments.sweep"
FLAGS = flags.FlagValues()
flags.DEFINE_string("config", "configs/joint.py", "Config file with sweep().",
                    flag_values=FLAGS)
flags.DEFINE_string("arg", "", "Config argument shared by every run.",
                    flag_values=FLAGS)
flags.DEFINE_string("base", "workdirs/sweep", "Parent of the run workdirs.",
                    flag_values=FLAGS)
flags.DEFINE_string("only", "", "Run only names starting with this prefix.",
                    flag_values=FLAGS)
flags.DEFINE_bool("dry_run", False, "Print the commands only.",
                  flag_values=FLAGS)


def _merge_arg(shared: str, own: str | None) -> str:
  parts = [p for p in (shared, own) if p]
  return ",".join(parts)


def collect_runs(config_file: str, arg: str) -> list[dict]:
  """Imports the config module and records its sweep's `add` calls."""
  spec = importlib.util.spec_from_file_location("_sweep_cfg", config_file)
  module = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(module)
  if not hasattr(module, "sweep"):
    raise SystemExit(f"{config_file} defines no sweep()")
  runs = []

  def add(name, arg=None, **overrides):  # pylint: disable=redefined-outer-name
    if any(r["name"] == name for r in runs):
      raise ValueError(f"duplicate sweep run name {name!r}")
    runs.append({"name": name, "arg": arg, "overrides": overrides})

  module.sweep(add, arg or None)
  return runs


def command(config_file, shared_arg, run, base) -> list[str]:
  arg = _merge_arg(shared_arg, run["arg"])
  cmd = [sys.executable, "-m", "evdg.main",
         f"--config={config_file}" + (f":{arg}" if arg else ""),
         f"--workdir={pathlib.Path(base) / run['name']}"]
  cmd += [f"--config.{k}={v}" for k, v in run["overrides"].items()]
  return cmd


def main(argv=None) -> None:
  """The command: `argv` without the program name (None: sys.argv[1:])."""
  cli.parse_flags_only(FLAGS, argv, prog=PROG, doc=__doc__)
  runs = [r for r in collect_runs(FLAGS.config, FLAGS.arg)
          if r["name"].startswith(FLAGS.only)]
  base = pathlib.Path(FLAGS.base)
  done = []
  for r in runs:
    cmd = command(FLAGS.config, FLAGS.arg, r, base)
    print(" ".join(cmd), flush=True)
    if FLAGS.dry_run:
      continue
    wd = base / r["name"]
    if not (wd / "results.json").exists():
      subprocess.run(cmd, check=True)
    done.append(str(wd))
  if done:
    from evdg.evaluation import results as results_lib  # pylint: disable=g-import-not-at-top
    md = results_lib.compare(done)
    (base / "summary.md").write_text(md)
    print(md)


if __name__ == "__main__":
  main()
