"""A study over several sittings: seed-major order, the archive of finished
runs (restored on another machine), the sittings record and the report of a
study under way."""

import json
import pathlib

import pytest

from experiments import paper_study
from experiments import study_archive
from tests import test_experiments as study_fixtures


def test_seed_order_runs_every_models_seed_k_before_seed_k_plus_1():
  runs = paper_study.study_runs("smoke", ["rvt_static", "ssms_joint"],
                                seeds=3, order="seed")
  assert [r["name"] for r in runs] == [
      "rvt_static_s0", "ssms_joint_s0", "rvt_static_s1", "ssms_joint_s1",
      "rvt_static_s2", "ssms_joint_s2"]
  assert [r["overrides"]["seed"] for r in runs] == [0, 0, 1, 1, 2, 2]
  with pytest.raises(ValueError, match="order must be one of"):
    paper_study.study_runs("smoke", order="random")


def test_archive_keeps_the_report_files_and_restores_them(tmp_path):
  base, archive = tmp_path / "study", tmp_path / "archive"
  base.mkdir()
  wds = study_fixtures._synthetic_seeded(base, seeds=2)
  wd = pathlib.Path(wds[0])
  (wd / "checkpoints").mkdir()
  (wd / "checkpoints" / "big").write_bytes(b"x" * 1000)
  (wd / study_archive.RUN_TIME_FILE).write_text(json.dumps(
      {"wall_s": 60.0, "complete": True, "cpu": "c", "isa": "AVX2"}))
  dest = study_archive.archive_run(wd, archive)
  assert not (dest / "checkpoints").exists()
  assert (dest / "results.json").read_bytes() == (
      wd / "results.json").read_bytes()
  assert sorted(p.name for p in (dest / "matches").iterdir()) == sorted(
      p.name for p in (wd / "matches").iterdir())
  # Archiving again replaces the copy whole, leaving no temporary folder.
  study_archive.archive_run(wd, archive)
  assert sorted(p.name for p in archive.iterdir()) == [wd.name]
  with pytest.raises(ValueError, match="only finished runs"):
    study_archive.archive_run(tmp_path / "nothing", archive)
  # Another machine: an empty study folder gets the finished run back, and
  # a run it already has finished is left alone.
  other = tmp_path / "other"
  assert study_archive.restore_runs(archive, other,
                                    [wd.name, "rvt_joint_s9"]) == [wd.name]
  assert paper_study.is_finished(other / wd.name)
  assert paper_study.recorded_time(other / wd.name) == 60.0
  assert study_archive.restore_runs(archive, other, [wd.name]) == []


def test_a_study_over_two_sittings_reports_them(tmp_path, monkeypatch):
  """Sitting 1 (machine A) finished every model's seed 0; sitting 2
  (machine B, an empty study folder) restores them from the archive and
  reports the study under way, then finishes seed 1."""
  archive = tmp_path / "archive"
  src = tmp_path / "src"
  src.mkdir()
  wds = study_fixtures._synthetic_seeded(src, seeds=2)
  runs = paper_study.study_runs("smoke", seeds=2, order="seed")
  assert {pathlib.Path(w).name for w in wds} == {r["name"] for r in runs}

  def fake_run(isa):
    def run(cmd, workdir, env, heartbeat_s=0):
      # "Trains" by copying the synthetic run's results in.
      study_archive.restore_runs(src, pathlib.Path(workdir).parent,
                                 [pathlib.Path(workdir).name])
      (pathlib.Path(workdir) / study_archive.RUN_TIME_FILE).write_text(
          json.dumps({"wall_s": 30.0, "complete": True, "cpu": "EPYC",
                      "isa": isa}))
      return 30.0
    return run

  class Stop(Exception):
    pass

  # Sitting 1 stops (a kill) after the four seed-0 runs.
  base1 = tmp_path / "a"
  done = []

  def first_sitting(cmd, workdir, env, heartbeat_s=0):
    if len(done) == 4:
      raise Stop()
    done.append(pathlib.Path(workdir).name)
    return fake_run("AVX-512")(cmd, workdir, env)

  monkeypatch.setattr(paper_study, "_run_timed", first_sitting)
  with pytest.raises(Stop):
    paper_study.run_all(runs, base1, log=lambda _: None, archive=archive)
  assert sorted(p.name for p in archive.iterdir() if p.is_dir()) == sorted(
      r["name"] for r in runs[:4])
  (s1,) = study_archive.read_sittings(archive)
  assert s1["finished"] == done and s1["ended"] is not None
  assert s1["isa"] == study_archive.cpu_isa()

  # Sitting 2, elsewhere: the report of the study under way.
  base2 = tmp_path / "b"
  times = paper_study.report_runs(runs, base2, archive)
  assert sorted(times) == sorted(done)
  md = paper_study.write_study([str(base2 / n) for n in times], base2,
                               "smoke", times, figures=False, n_boot=20,
                               planned=[r["name"] for r in runs])
  assert "**A study under way**: 4 of 8 runs finished" in md
  assert "4 runs, trained in 1 sitting (" in md
  assert "Every run on AVX-512." in md
  with pytest.raises(paper_study.StudyError, match="no run of this study"):
    paper_study.report_runs(runs, tmp_path / "empty")

  # Sitting 2 trains seed 1 on an AVX2 machine: the kinds differ, but every
  # model's seed k ran on one kind.
  monkeypatch.setattr(paper_study, "_run_timed", fake_run("AVX2"))
  logs = []
  times = paper_study.run_all(runs, base2, log=logs.append, archive=archive)
  assert sum("skipped" in line for line in logs) == 4
  assert len(study_archive.read_sittings(base2)) == 2
  md = paper_study.write_study([str(base2 / r["name"]) for r in runs],
                               base2, "smoke", times, figures=False,
                               n_boot=20, planned=[r["name"] for r in runs])
  assert "A study under way" not in md
  assert "8 runs, trained in 2 sittings (" in md
  assert "every model's seed k ran on the same kind" in md
  assert "seed 0 AVX-512; seed 1 AVX2" in md
  meta = json.loads((base2 / "study.json").read_text())
  assert len(meta["sittings"]) == 2
  assert {r["isa"] for r in meta["runs"]} == {"AVX-512", "AVX2"}


def test_pairing_note_names_the_seeds_that_mix_kinds():
  runs = [{"model": "a", "seed": 0, "isa": "AVX2"},
          {"model": "b", "seed": 0, "isa": "AVX-512"},
          {"model": "a", "seed": 1, "isa": "AVX2"},
          {"model": "b", "seed": 1, "isa": "AVX2"}]
  note = study_archive.pairing_note(runs)
  assert "seeds 0 ran on different kinds" in note
