"""absl flags for the command lines that are modules' side jobs.

`python -m evdg.main` and the experiments parse absl's global flags with
`app.run`. The data tools (`python -m data_pipeline.generate`, `.stats`,
`.visualize`, `.prophesee`), the benchmarks and `experiments.figures` can
be imported together (tests, other benchmarks), so each keeps its flags in
its own `flags.FlagValues` and parses them here:

  FLAGS = flags.FlagValues()
  flags.DEFINE_string("preset", "small", "...", flag_values=FLAGS)

  def main(argv=None) -> int:
    rest = cli.parse(FLAGS, argv, prog="python -m data_pipeline.stats",
                     doc=__doc__)

Flags are absl's: `--name=value` or `--name value`, booleans `--name` /
`--noname`. A bad or unknown flag prints the usage and the error on stderr
and exits with status 2 (`usage_error`); `--help` prints the module's
docstring and its flags.
"""

from __future__ import annotations

import sys
from typing import NoReturn, Sequence

from absl import flags


def usage_error(prog: str, message: str) -> NoReturn:
  """Ends the process as a usage error: exit status 2, message on stderr."""
  print(f"usage: {prog} [--flag=value ...] (--help lists the flags)\n"
        f"{prog}: error: {message}", file=sys.stderr)
  raise SystemExit(2)


def parse(flag_values: flags.FlagValues, argv: Sequence[str] | None, *,
          prog: str, doc: str = "", known_only: bool = False) -> list[str]:
  """Parses `argv` into `flag_values` (from their defaults each call).

  Args:
    flag_values: the module's flags.
    argv: the arguments without the program name (None: sys.argv[1:]).
    prog: how the command is run, for messages.
    doc: printed first by --help (the module docstring).
    known_only: leave flags it does not know in the result instead of
      refusing them (options passed on to another parser, e.g. Beam's).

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
  except flags.Error as e:
    usage_error(prog, str(e))
  return rest[1:]


def parse_flags_only(flag_values: flags.FlagValues,
                     argv: Sequence[str] | None, *, prog: str,
                     doc: str = "") -> None:
  """`parse` for commands that take flags only: any other argument is a
  usage error."""
  rest = parse(flag_values, argv, prog=prog, doc=doc)
  if rest:
    usage_error(prog, f"unexpected arguments: {rest}")
