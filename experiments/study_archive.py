"""A study's finished runs kept apart from their checkpoints, and its sittings.

A study of many seeds takes longer than one sitting at the machine, and the
next sitting may be on another machine, where the study folder (and its
checkpoints, ~30 MB a run) is gone. `--archive=DIR` keeps, for every
finished run, what the report needs and nothing else -- its results, match
records, metrics log, config and time record, ~1 MB -- in DIR/<run>/, small
enough to commit. A later sitting started with the same `--archive`
restores those runs into its study folder, so they count as finished and
are not trained again.

Every invocation that trains is a *sitting*: `<base>/sittings.jsonl` (and
the archive's copy) holds one row per sitting -- when it started and ended,
the machine (host, CPU, instruction set, cores) and the runs it finished --
so the report can say how the study was spread over time and machines.
"""

from __future__ import annotations

import functools
import json
import os
import pathlib
import platform
import shutil
import socket
import time
from typing import Any, Iterable, Mapping, Sequence

# Each run's wall time, written next to its results.json (experiments.
# paper_study keeps it current while the run trains).
RUN_TIME_FILE = "study_run_time.json"
# What a finished run's archive holds: the files the report reads, not the
# checkpoints.
ARCHIVED_FILES: tuple[str, ...] = ("results.json", "config.json",
                                   "best.json", "metrics.jsonl",
                                   RUN_TIME_FILE)
ARCHIVED_DIRS: tuple[str, ...] = ("matches",)
SITTINGS_FILE = "sittings.jsonl"


@functools.cache
def cpu_name() -> str:
  """The CPU's model name (Linux), or the platform's processor string."""
  try:
    for line in pathlib.Path("/proc/cpuinfo").read_text().splitlines():
      if line.startswith("model name"):
        return line.split(":", 1)[1].strip()
  except OSError:
    pass
  return platform.processor() or "unknown"


@functools.cache
def cpu_isa() -> str:
  """"AVX-512" or "AVX2" (or "other"): the vector instructions XLA compiles
  for here, which move a run's numbers by about a point."""
  try:
    flags = pathlib.Path("/proc/cpuinfo").read_text().split()
  except OSError:
    return "other"
  return ("AVX-512" if "avx512f" in flags else
          "AVX2" if "avx2" in flags else "other")


def machine() -> dict[str, Any]:
  """{host, cpu, isa, cores} of this machine."""
  return {"host": socket.gethostname(), "cpu": cpu_name(), "isa": cpu_isa(),
          "cores": os.cpu_count()}


def is_finished(workdir) -> bool:
  """A run is finished once its evaluation wrote results.json."""
  return (pathlib.Path(workdir) / "results.json").exists()


def archive_run(workdir, archive) -> pathlib.Path:
  """Copies a finished run's report files into `archive/<run name>/`.

  The copy is made in a temporary folder beside the target and renamed
  into place, so a kill leaves either the old archive or the new one.

  Returns:
    The run's archive folder.

  Raises:
    ValueError: the run has no results.json (it is not finished).
  """
  wd = pathlib.Path(workdir)
  if not is_finished(wd):
    raise ValueError(f"{wd} has no results.json: only finished runs are "
                     "archived")
  dest = pathlib.Path(archive) / wd.name
  tmp = dest.with_name(dest.name + ".tmp")
  shutil.rmtree(tmp, ignore_errors=True)
  tmp.mkdir(parents=True)
  for name in ARCHIVED_FILES:
    if (wd / name).is_file():
      shutil.copy2(wd / name, tmp / name)
  for name in ARCHIVED_DIRS:
    if (wd / name).is_dir():
      shutil.copytree(wd / name, tmp / name)
  old = dest.with_name(dest.name + ".old")
  shutil.rmtree(old, ignore_errors=True)
  if dest.exists():
    dest.rename(old)
  tmp.rename(dest)
  shutil.rmtree(old, ignore_errors=True)
  return dest


def restore_runs(archive, base, names: Iterable[str]) -> list[str]:
  """Copies the archived finished runs among `names` into `base` where
  `base` has no finished run of that name (a partial run there -- its
  checkpoints -- is kept beside the restored results, which finish it).

  Returns:
    The names restored.
  """
  archive, base = pathlib.Path(archive), pathlib.Path(base)
  out = []
  for name in names:
    src, dest = archive / name, base / name
    if not is_finished(src) or is_finished(dest):
      continue
    dest.mkdir(parents=True, exist_ok=True)
    for item in ARCHIVED_DIRS:
      if (src / item).is_dir():
        shutil.rmtree(dest / item, ignore_errors=True)
        shutil.copytree(src / item, dest / item)
    # results.json last: until it is there the run does not count as done.
    for item in sorted(ARCHIVED_FILES, key=lambda n: n == "results.json"):
      if (src / item).is_file():
        shutil.copy2(src / item, dest / item)
    out.append(name)
  return out


def read_sittings(folder) -> list[dict[str, Any]]:
  """The sittings recorded in `folder/sittings.jsonl`, oldest first ([]
  when there is none; a torn last line is ignored)."""
  f = pathlib.Path(folder) / SITTINGS_FILE
  try:
    lines = f.read_text().splitlines()
  except OSError:
    return []
  rows = []
  for line in lines:
    try:
      rows.append(json.loads(line))
    except ValueError:
      continue
  return rows


def _write_sittings(folder, rows: Sequence[Mapping[str, Any]]) -> None:
  folder = pathlib.Path(folder)
  folder.mkdir(parents=True, exist_ok=True)
  tmp = folder / (SITTINGS_FILE + ".tmp")
  tmp.write_text("".join(json.dumps(r) + "\n" for r in rows))
  tmp.replace(folder / SITTINGS_FILE)


def _key(row: Mapping[str, Any]) -> tuple:
  """A sitting's identity: its id (host, process, start in ns), or for
  rows written without one its start and host."""
  return (row.get("id"),) if row.get("id") else (row.get("started"),
                                                 row.get("host"))


def _merged(*lists: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
  """Sittings of several copies, each once (`_key`), oldest first; of two
  copies of one sitting the one that finished more runs."""
  by_key: dict[tuple, dict[str, Any]] = {}
  for rows in lists:
    for r in rows:
      k = _key(r)
      if k not in by_key or (len(r.get("finished", []))
                             > len(by_key[k].get("finished", []))):
        by_key[k] = dict(r)
  return sorted(by_key.values(), key=lambda r: (str(r.get("started")),
                                                str(r.get("id"))))


class Sitting:
  """One invocation of a study that trains: recorded at its start, updated
  as each run finishes, closed at its end, in `base` and (if given) the
  archive."""

  def __init__(self, base, archive=None):
    self.folders = [pathlib.Path(base)] + ([pathlib.Path(archive)]
                                           if archive else [])
    m = machine()
    self.row = dict(id=f"{m['host']}:{os.getpid()}:{time.time_ns()}",
                    started=time.strftime("%Y-%m-%d %H:%M:%S %Z"),
                    ended=None, finished=[], **m)
    self._save()

  def _save(self) -> None:
    rows = _merged(*(read_sittings(f) for f in self.folders))
    rows = [r for r in rows if _key(r) != _key(self.row)]
    rows = _merged(rows, [self.row])
    for f in self.folders:
      _write_sittings(f, rows)

  def finished(self, name: str) -> None:
    """Records that this sitting finished run `name`."""
    self.row["finished"].append(name)
    self._save()

  def close(self) -> None:
    """Records the sitting's end."""
    self.row["ended"] = time.strftime("%Y-%m-%d %H:%M:%S %Z")
    self._save()


def sittings_summary(sittings: Sequence[Mapping[str, Any]],
                     runs: Sequence[Mapping[str, Any]]) -> str:
  """One markdown paragraph: how many runs the study has, over how many
  sittings and dates, on which machines, and how its model comparisons are
  paired across kinds of CPU.

  Args:
    sittings: `read_sittings` rows.
    runs: the report's run records ({"model", "seed", "cpu", "isa"}).
  """
  if not runs:
    return "No finished run."
  worked = [s for s in sittings if s.get("finished")]
  dates = sorted({str(s["started"])[:10] for s in worked})
  kinds = sorted({f"{r.get('cpu')} ({r.get('isa')})" for r in runs})
  text = f"{len(runs)} runs"
  if worked:
    span = dates[0] if len(dates) == 1 else f"{dates[0]} to {dates[-1]}"
    text += (f", trained in {len(worked)} sitting"
             f"{'s' if len(worked) != 1 else ''} ({span})")
  text += f", on {', '.join(kinds)}. " + pairing_note(runs)
  return text


def pairing_note(runs: Sequence[Mapping[str, Any]]) -> str:
  """How the runs' kinds of CPU line up across models: one kind for all;
  every model's seed k on one kind (the comparisons are paired by seed);
  or the seeds whose models ran on different kinds."""
  isas = {r.get("isa") for r in runs}
  if len(isas) == 1:
    return f"Every run on {next(iter(isas))}."
  by_seed: dict[int, set] = {}
  for r in runs:
    by_seed.setdefault(int(r["seed"]), set()).add(r.get("isa"))
  mixed = sorted(k for k, v in by_seed.items() if len(v) > 1)
  if not mixed:
    return ("The runs span kinds of CPU, and every model's seed k ran on "
            "the same kind, so each comparison of two models pairs seed k "
            "with seed k on one kind: " + "; ".join(
                f"seed {k} {next(iter(v))}" for k, v in
                sorted(by_seed.items())) + ".")
  return ("The runs span kinds of CPU and seeds " + ", ".join(map(str, mixed))
          + " ran on different kinds for different models: comparisons "
          "over those seeds mix the kinds' ~1 point difference into the "
          "model difference.")


def sync_sittings(base, archive) -> list[dict[str, Any]]:
  """Merges the sittings recorded in `base` and in `archive` into both
  (each sitting once); returns them, oldest first."""
  rows = _merged(read_sittings(base), read_sittings(archive))
  for f in (base, archive):
    _write_sittings(f, rows)
  return rows
