"""The Apache Beam build path writes the same records as the process pool.

Real world and simulator on the smoke preset (Beam workers import the
modules by name, so the fakes of test_generate.py cannot be used), two FoV
groups so that the pipeline has several units to spread.
"""

import os
import pathlib
import time

import pytest

from data_pipeline import generate
from data_pipeline import layout
from data_pipeline import stats
from tests.data_pipeline.test_generate import _assert_examples_equal
from tests.data_pipeline.test_generate import _read_all

# base and e3 share the 90 deg render, e7 has its own (45 deg): 2 units per
# split.
CONFIGS = ["base", "e3", "e7"]
REPO = pathlib.Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("argv, message", [
    (["--preset=smoke", "--direct_num_workers=2"],
     "pipeline options need --beam_runner"),
    (["--preset=smoke", "--beam_runner=DirectRunner", "--workers=2"],
     "--workers is for the local pool"),
])
def test_cli_beam_arguments(argv, message, capsys):
  with pytest.raises(SystemExit) as e:
    generate.main(argv)
  assert e.value.code == 2
  assert message in capsys.readouterr().err


def test_beam_and_process_pool_write_identical_records(tmp_path, monkeypatch):
  pytest.importorskip("apache_beam")
  # The DirectRunner's worker processes import data_pipeline by name.
  monkeypatch.setenv("PYTHONPATH", os.pathsep.join(
      [str(REPO)] + [p for p in [os.environ.get("PYTHONPATH")] if p]))
  pool, beam = tmp_path / "pool", tmp_path / "beam"
  t0 = time.perf_counter()
  generate.run("smoke", CONFIGS, str(pool), progress=False, workers=2)
  t1 = time.perf_counter()
  summary = generate.run(
      "smoke", CONFIGS, str(beam), progress=False, beam_runner="DirectRunner",
      beam_options=["--direct_num_workers=2",
                    "--direct_running_mode=multi_processing"])
  t2 = time.perf_counter()
  print(f"process pool {t1 - t0:.1f} s, Beam DirectRunner {t2 - t1:.1f} s")
  assert summary["built"] == CONFIGS
  assert len(summary["unit_seconds"]) == 6  # 3 splits x 2 FoV groups
  assert stats.dataset_checksums("smoke", CONFIGS, str(beam)) == (
      stats.dataset_checksums("smoke", CONFIGS, str(pool)))
  _assert_examples_equal(_read_all(beam, CONFIGS), _read_all(pool, CONFIGS))
  # Nothing of the pipeline is left beside the dataset.
  assert not list((beam / layout.RAW_DIRNAME).glob("smoke/beam-*"))
  # A second run finds everything built and starts no pipeline.
  again = generate.run("smoke", CONFIGS, str(beam), progress=False,
                       beam_runner="DirectRunner")
  assert again["built"] == [] and again["skipped"] == CONFIGS
