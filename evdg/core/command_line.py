"""absl flags for every command line, parsed one way.

Each command (`python -m evdg.main`, `evdg.evaluate`, the data tools, the
experiments, the benchmarks) keeps its flags in its own `flags.FlagValues`,
so that any of them can be imported beside the others (tests, other
benchmarks), and parses them here:

  FLAGS = flags.FlagValues()
  flags.DEFINE_string("preset", "small", "...", flag_values=FLAGS)
  cli.define_workdir(FLAGS)

  def main(argv=None) -> int:
    rest = cli.parse(FLAGS, argv, prog="python -m data_pipeline.stats",
                     doc=__doc__)

The flags many commands share (--workdir, --checkpoint, --split,
--data_dir, -v) are defined by the `define_*` helpers, with one meaning
everywhere.

Flags are absl's: `--name=value` or `--name value`, booleans `--name` /
`--noname`. A bad or unknown flag prints the usage and the error on stderr
and exits with status 2 (`usage_error`); `--help` prints the module's
docstring and its flags.
"""

from __future__ import annotations

import sys
from typing import Callable, NoReturn, Sequence

from absl import flags

SPLITS = ("train", "validation", "test")


def usage_error(prog: str, message: str) -> NoReturn:
  """Ends the process as a usage error: exit status 2, message on stderr."""
  print(f"usage: {prog} [--flag=value ...] (--help lists the flags)\n"
        f"{prog}: error: {message}", file=sys.stderr)
  raise SystemExit(2)


def parse(flag_values: flags.FlagValues, argv: Sequence[str] | None, *,
          prog: str, doc: str = "", known_only: bool = False,
          explain: Callable[[Exception], str | None] | None = None
          ) -> list[str]:
  """Parses `argv` into `flag_values` (from their defaults each call).

  Args:
    flag_values: the module's flags.
    argv: the arguments without the program name (None: sys.argv[1:]).
    prog: how the command is run, for messages.
    doc: printed first by --help (the module docstring).
    known_only: leave flags it does not know in the result instead of
      refusing them (options passed on to another parser, e.g. Beam's).
    explain: for a flag whose value fails to load (a config file): the
      one-line reason, ending the process as `error: <reason>` (status 1);
      None falls back to the usage error.

  Returns:
    The arguments that are not flags (and, with known_only, unknown flags).
  """
  argv = sys.argv[1:] if argv is None else [str(a) for a in argv]
  if any(a in ("-h", "--help", "--helpshort", "--helpfull") for a in argv):
    print(f"{doc.strip()}\n\nflags of {prog}:{flag_values.get_help()}")
    raise SystemExit(0)
  flag_values.unparse_flags()
  try:
    rest = flag_values([prog, *argv], known_only=known_only)
  except Exception as e:  # pylint: disable=broad-except
    reason = explain(e) if explain is not None else None
    if reason:
      raise SystemExit(f"error: {reason}") from None
    if not isinstance(e, flags.Error):
      raise
    usage_error(prog, str(e))
  return rest[1:]


def parse_flags_only(flag_values: flags.FlagValues,
                     argv: Sequence[str] | None, *, prog: str,
                     doc: str = "", explain=None) -> None:
  """`parse` for commands that take flags only: any other argument is a
  usage error."""
  rest = parse(flag_values, argv, prog=prog, doc=doc, explain=explain)
  if rest:
    usage_error(prog, f"unexpected arguments: {rest}")


def define_workdir(flag_values: flags.FlagValues,
                   help_text: str = "A training workdir."
                   ) -> flags.FlagHolder:
  """--workdir: a training run's directory (checkpoints, config.json)."""
  return flags.DEFINE_string("workdir", None, help_text,
                             flag_values=flag_values)


def define_checkpoint(flag_values: flags.FlagValues,
                      default: str = "best") -> flags.FlagHolder:
  """--checkpoint: best | last | STEP of the workdir's checkpoints."""
  return flags.DEFINE_string("checkpoint", default, "best | last | STEP",
                      flag_values=flag_values)


def define_split(flag_values: flags.FlagValues, default: str = "test",
                 help_text: str = "Dataset split.",
                 choices: Sequence[str] = SPLITS) -> flags.FlagHolder:
  """--split: one of the dataset's splits (train, validation, test)."""
  return flags.DEFINE_enum("split", default, list(choices), help_text,
                    flag_values=flag_values)


def define_data_dir(flag_values: flags.FlagValues, *,
                    of_run: bool = False) -> flags.FlagHolder:
  """--data_dir: the dataset root; by default the run's `data.data_dir`
  (`of_run`, commands that restore a workdir) or $EVDG_DATA_DIR, else
  <repo>/data."""
  return flags.DEFINE_string(
      "data_dir", None,
      "Dataset root (default: the run's data.data_dir)." if of_run else
      "Dataset root (default $EVDG_DATA_DIR or <repo>/data).",
      flag_values=flag_values)


def define_verbosity(flag_values: flags.FlagValues) -> None:
  """-v / --verbosity: absl's log level (default: warnings and above, so
  that TFDS and orbax do not log every file they touch)."""
  flags.DEFINE_integer("verbosity", -1, "Log level: 0 info, 1 debug; "
                       "default warnings only.", short_name="v",
                       flag_values=flag_values)


def apply_verbosity(flag_values: flags.FlagValues) -> None:
  """Sets absl's log level from --verbosity (`define_verbosity`)."""
  from absl import logging  # pylint: disable=g-import-not-at-top
  v = flag_values.verbosity
  logging.set_verbosity(logging.WARNING if v < 0 else v)
