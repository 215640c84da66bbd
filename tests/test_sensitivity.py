"""Sensitivity maps (`python -m evdg.sensitivity`) on the smoke preset.

One module build of smoke base (90 deg) and e9 (160 deg) with
--keep_frames, one static smoke workdir trained 2 steps on it, and one run
of the CLI with --grid=small (10 distinct settings), shared by the tests.
The grid and error checks need neither a model nor frames, or fail before
a checkpoint is restored.
"""

import json
import pathlib
import shutil

import jax
import numpy as np
import pytest

from data_pipeline import layout
from data_pipeline import reader
from data_pipeline import resimulated_source
from data_pipeline import resimulation as resimulation_lib
from data_pipeline import sources
from evdg.applications import sensitivity as maps_lib
from evdg.cli import evaluate
from evdg.cli import sensitivity
from evdg.core import errors
from evdg.core import sensors
from evdg.evaluation import streaming as evaluation

pytestmark = pytest.mark.usefixtures("fast_compiles")

FIELDS = {"map", "row", "col", "setting", "th_p", "th_n", "refractory_us",
          "fov_deg", "AP", "AP50", "events_per_s", "windows",
          "paper_config"}


@pytest.fixture(scope="module")
def built(kept_run):
  """(data dir, trained workdir): smoke base + e9 with kept frames."""
  return kept_run


@pytest.fixture(scope="module")
def small_run(built):
  """The CLI's --grid=small run on the trained workdir: (stdout lines
  are printed; returns sensitivity.json)."""
  _, wd = built
  assert sensitivity.main([f"--workdir={wd}", "--grid=small",
                           "--checkpoint=last"]) == 0
  return json.loads((wd / "sensitivity.json").read_text())


def _cell(res, map_name, **values):
  out = [r for r in res["records"] if r["map"] == map_name
         and all(r[k] == v for k, v in values.items())]
  assert len(out) == 1, (map_name, values)
  return out[0]


def test_grid_cells_names_and_paper_configurations():
  g = maps_lib.make_grid("small", fovs=[160, 90])
  assert g.fovs == (90.0, 160.0) and g.needed_fovs() == (90.0, 160.0)
  cells = maps_lib.cells(g)
  assert len(cells) == 2 * 2 * 2 + 2 * 2
  marked = {(c.map, maps_lib.paper_config(c.sensor)) for c in cells
            if maps_lib.paper_config(c.sensor)}
  assert marked == {("th_tr_fov90", "base"), ("th_tr_fov90", "e3"),
                    ("th_tr_fov90", "e4"), ("th_tr_fov160", "e9"),
                    ("thp_thn", "base"), ("thp_thn", "e3")}
  for c in cells:  # the names read back as the same sensor
    back = sensors.parse_setting(c.sensor.name)
    assert back.replace(name=c.sensor.name) == c.sensor
  # The default grid: 5 x 5 per map, 11 of the 14 paper configurations
  # at the six rendered FoVs (not E11, E12, E13).
  d = maps_lib.make_grid("default", fovs=sensors.distinct_fovs())
  names = {maps_lib.paper_config(c.sensor) for c in maps_lib.cells(d)}
  assert len(maps_lib.cells(d)) == 6 * 25 + 25
  assert names - {None} == set(sensors.ALL_CONFIGS) - {"e11", "e12", "e13"}
  only = maps_lib.make_grid("small", fovs=(), maps=["thp_thn"],
                            thresholds="0.3,0.9")
  assert only.name == "custom" and only.needed_fovs() == (90.0,)
  assert len(maps_lib.cells(only)) == 4


@pytest.mark.parametrize("kwargs, match", [
    ({"thresholds": "0,0.5"}, "out of range.*pos_threshold"),
    ({"thresholds": "0.5,0.5"}, "given twice"),
    ({"thresholds": "0.5,x"}, "not a list of numbers"),
    ({"refractory_us": "-10,10"}, "out of range.*refractory_us"),
    ({"fovs": (90, 180)}, "out of range.*fov_deg"),
    ({"name": "huge"}, "unknown grid"),
    ({"maps": ["th_tr", "nope"]}, "maps must be"),
])
def test_invalid_grid_values_are_refused(kwargs, match):
  kwargs = {"fovs": (90,), **kwargs}
  with pytest.raises(ValueError, match=match):
    maps_lib.make_grid(kwargs.pop("name", "small"), **kwargs)


def test_cli_small_grid_writes_records_and_maps(built, small_run):
  _, wd = built
  res = small_run
  assert len(res["records"]) == 12
  for r in res["records"]:
    assert set(r) == FIELDS
    assert r["windows"] == 10  # the smoke test sequence's label frames
    assert r["AP"] is not None and 0 <= r["AP"] <= 1
    assert r["events_per_s"] > 0
  meta = res["meta"]
  assert meta["split"] == "test" and meta["checkpoint"] == "last"
  assert meta["preset"] == "smoke" and meta["step"] == 2
  assert meta["grid"]["name"] == "small"
  assert meta["grid"]["thresholds"] == [0.5, 1.0]
  assert meta["grid"]["refractory_us"] == [10.0, 10000.0]
  assert meta["grid"]["fovs"] == [90.0, 160.0]  # every stored FoV
  assert meta["maps"] == ["th_tr_fov90", "th_tr_fov160", "thp_thn"]
  assert meta["settings"] == 10  # the thp_thn diagonal is evaluated once
  assert len(meta["costs"]) == 10
  asym = _cell(res, "thp_thn", th_p=1.0, th_n=0.5)
  assert asym["refractory_us"] == 10.0 and asym["fov_deg"] == 90.0
  for name in meta["maps"]:
    png = wd / f"sensitivity_{name}.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_paper_cells_give_the_evaluations_ap(built, small_run):
  """The base (90 deg) and e9 (160 deg) cells score exactly what
  `python -m evdg.evaluate` scores, and the resimulated frames are the
  dataset's, detections included (the 2-step model's AP is 0)."""
  data, wd = built
  res = evaluate.evaluate_workdir(wd, "last", "base,e9", "test",
                                  log=lambda *a: None)
  for name, fov in (("base", 90.0), ("e9", 160.0)):
    cell = _cell(small_run, f"th_tr_fov{fov:g}", th_p=0.5,
                 refractory_us=10.0)
    assert cell["paper_config"] == name
    assert cell["AP"] == res["per_config"][name]["AP"]
    assert cell["AP50"] == res["per_config"][name]["AP50"]

  config, model, variables, _, (h, w) = sources.load_trained(wd, "last")
  resim = resimulated_source.ResimulatedDataset("smoke", str(data))
  step = None
  for name in ("base", "e9"):
    setting = maps_lib.setting_name(sensors.get(name))
    got = resim.split("test", [setting])
    want = reader.FrameSource("smoke", "test", [name], str(data))
    sid = got.sequences(setting)[0]
    assert sid == "t11r00"
    for i in range(got.num_frames(setting, sid)):
      a = got.frame(setting, sid, i)
      b = want.frame(name, want.sequences(name)[0], i)
      for k, v in b.items():
        if k not in ("config", "sequence_id"):
          np.testing.assert_array_equal(a[k], v, err_msg=k)
    runs = []
    for src, n in ((got, setting), (want, name)):
      frames, step = evaluation.predict_split(
          model, variables, src, n, eval_cfg=config.eval,
          data_cfg=config.data, height=h, width=w, eval_step=step)
      runs.append(frames)
    assert sum(len(f["det_scores"]) for f in runs[0]) > 0
    for fa, fb in zip(*runs):
      for k in ("det_boxes", "det_scores", "det_labels", "gt_boxes"):
        np.testing.assert_array_equal(fa[k], fb[k])


def test_events_per_second_follow_the_settings(small_run):
  """More events at a lower threshold (fixed T_r, FoV); never more at a
  longer refractory period (fixed threshold, FoV)."""
  res = small_run
  for fov in (90.0, 160.0):
    m = f"th_tr_fov{fov:g}"
    for tr in (10.0, 10000.0):
      lo = _cell(res, m, th_p=0.5, refractory_us=tr)["events_per_s"]
      hi = _cell(res, m, th_p=1.0, refractory_us=tr)["events_per_s"]
      assert lo > hi > 0
    for th in (0.5, 1.0):
      short = _cell(res, m, th_p=th, refractory_us=10.0)["events_per_s"]
      long = _cell(res, m, th_p=th, refractory_us=10000.0)["events_per_s"]
      assert long <= short
  rate = {(r["th_p"], r["th_n"]): r["events_per_s"] for r in res["records"]
          if r["map"] == "thp_thn"}
  assert rate[0.5, 0.5] > rate[0.5, 1.0] > rate[1.0, 1.0]
  assert rate[0.5, 0.5] > rate[1.0, 0.5] > rate[1.0, 1.0]
  # The thp_thn diagonal is the th_tr map's first column at 90 deg.
  assert rate[0.5, 0.5] == _cell(res, "th_tr_fov90", th_p=0.5,
                                 refractory_us=10.0)["events_per_s"]


def _fails(capsys, *args, status=1):
  with pytest.raises(SystemExit) as e:
    rc = sensitivity.main(list(args))
    raise SystemExit(rc)
  assert e.value.code == status
  return capsys.readouterr().err


def test_clear_errors(built, tmp_path, capsys):
  data, wd = built
  # No frames at all: the build command that keeps them.
  err = _fails(capsys, f"--workdir={wd}", f"--data_dir={tmp_path}")
  assert "no kept frames" in err
  assert "python -m data_pipeline.generate --preset=smoke" in err
  assert "--keep_frames" in err
  # A rendered FoV whose frames were not kept: the command for that FoV.
  err = _fails(capsys, f"--workdir={wd}", "--fovs=45")
  assert "FoV 45 deg" in err and "stored FoVs of this sequence: 90, 160" in err
  assert "--configs=e7,e10 --keep_frames" in err
  # A FoV no configuration renders.
  err = _fails(capsys, f"--workdir={wd}", "--fovs=100")
  assert "cannot store" in err
  # Frames without a built configuration of their FoV to take boxes from.
  shutil.copytree(data / layout.FRAMES_DIRNAME,
                  tmp_path / "only_frames" / layout.FRAMES_DIRNAME)
  err = _fails(capsys, f"--workdir={wd}", f"--data_dir={tmp_path / 'only_frames'}",
               "--grid=small")
  assert "none is built" in err and "--configs=base" in err
  # Bad grid values: usage errors (status 2), before anything loads.
  for bad in ("--thresholds=0,0.5", "--refractory_us=-1", "--grid=huge",
              "--maps=th_tr,nope", "--fovs=90,x"):
    err = _fails(capsys, f"--workdir={wd}", bad, status=2)
    assert "error:" in err
  err = _fails(capsys, f"--workdir={tmp_path / 'nothing'}", "--grid=small")
  assert "config.json not found" in err


def test_compare_draws_runs_side_by_side(small_run, tmp_path):
  for name in ("a", "b"):
    (tmp_path / name).mkdir()
    res = dict(small_run, meta=dict(small_run["meta"], name=f"model_{name}"))
    maps_lib.write_sensitivity(tmp_path / name, res)
  out = tmp_path / "cmp.png"
  assert sensitivity.main(["--compare", str(tmp_path / "a"),
                           str(tmp_path / "b"), f"--out={out}"]) == 0
  assert out.read_bytes()[:4] == b"\x89PNG"
  md = maps_lib.markdown(small_run)
  assert "[E_base]" in md and "[E9]" in md and "ev/s" in md


def test_frames_of_another_build_are_refused(built, monkeypatch):
  """Resimulated windows that end elsewhere than the dataset's records
  (frames of another build) stop with the command that renders them
  again, for one setting and for a schedule."""
  from evdg.applications import switch as switch_eval  # pylint: disable=g-import-not-at-top
  data, _ = built

  def shifted(windows):
    return windows._replace(t_end_us=windows.t_end_us + 1)

  real_w = resimulation_lib.resimulate_windows
  real_s = resimulation_lib.resimulate_schedule
  monkeypatch.setattr(resimulation_lib, "resimulate_windows",
                      lambda *a, **k: shifted(real_w(*a, **k)))
  monkeypatch.setattr(resimulation_lib, "resimulate_schedule",
                      lambda *a, **k: (shifted(real_s(*a, **k)[0]),
                                       real_s(*a, **k)[1]))
  resim = resimulated_source.ResimulatedDataset("smoke", str(data))
  setting = maps_lib.setting_name(sensors.get("base"))
  src = resim.split("test", [setting])
  with pytest.raises(errors.DataFileError,
                     match=r"smoke/test/t11r00 end their windows.*"
                           r"--keep_frames"):
    src.frame(setting, "t11r00", 0)
  sched = resimulated_source.ScheduledDataset(
      resim, lambda text: [(e.t_us, e.sensor)
                           for e in switch_eval.parse_schedule(text)])
  src = sched.split("test", ["base@0;e9@0.25"])
  with pytest.raises(errors.DataFileError, match="--keep_frames") as e:
    src.frame("base@0;e9@0.25", "t11r00", 0)
  # Both FoVs of the schedule get their command.
  assert "--configs=base" in str(e.value) and "e9" in str(e.value)
