"""A list of names on a command line or in a config: "all" or "a,b,c"."""

from __future__ import annotations

from typing import Sequence


def parse_name_list(spec: str | Sequence[str], all_names: Sequence[str],
                    what: str, known_hint: str = "") -> list[str]:
  """The names `spec` lists, before any check of the names themselves.

  Args:
    spec: "all" (any case; gives `all_names`), comma-separated names, or a
      sequence of names.
    all_names: what "all" stands for.
    what: the kind of name, for the message ("split", "configuration").
    known_hint: appended to the message after the kind, e.g. " (train,
      validation, test)".

  Returns:
    The names, stripped, in the order given.

  Raises:
    ValueError: an empty list or an empty name.
  """
  if isinstance(spec, str):
    if spec.strip().lower() == "all":
      return list(all_names)
    names = [s.strip() for s in spec.split(",")]
  else:
    names = list(spec)
  if not names or any(not n for n in names):
    raise ValueError(f"a {what} list must be 'all' or comma-separated {what} "
                     f"names{known_hint}, got {spec!r}")
  return names
