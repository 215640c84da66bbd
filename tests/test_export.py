"""The exported detector: `python -m evdg.export` and its loader.

The model is the session's 2-step smoke RVT (tests/conftest.py, 90x160,
50 ms windows), exported once for this module with the confidence
threshold at 0 (such a model scores nothing above 0.001, so every NMS
survivor is compared). The windows are a synthetic DAT recording.
"""

import importlib
import os
import subprocess
import sys
import zipfile

import jax
import numpy as np
import pytest

from data_pipeline import sources
from evdg.applications import exported
from evdg.applications import recording
from evdg.cli import export as export_cli
from evdg.core import errors
from evdg.evaluation import streaming as evaluation
from evdg.events import histogram
from evdg.events import io as evio
from evdg.events import windows as windows_lib
from evdg.events.types import make_events

H, W = 90, 160
REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

pytestmark = pytest.mark.usefixtures("fast_compiles")


def _export(workdir, out, *extra):
  rc = export_cli.main([f"--workdir={workdir}", "--checkpoint=last",
                        f"--out={out}", "--conf_threshold=0", *extra])
  assert rc == 0
  return out


@pytest.fixture(scope="module")
def export_file(trained_workdir, tmp_path_factory):
  return _export(trained_workdir,
                 tmp_path_factory.mktemp("export") / "model.jaxexport")


@pytest.fixture(scope="module")
def windows(tmp_path_factory):
  """Eight 50 ms windows of a DAT recording, the fifth and sixth empty."""
  rng = np.random.default_rng(0)
  t = np.sort(rng.integers(0, 400_000, 8_000))
  t = t[(t < 200_000) | (t >= 300_000)]
  ev = make_events(t, rng.integers(0, W, t.size), rng.integers(0, H, t.size),
                   rng.integers(0, 2, t.size))
  path = tmp_path_factory.mktemp("rec") / "rec_td.dat"
  evio.write_dat(path, ev, W, H)
  out = list(windows_lib.dat_windows(evio.DatFile(path), 50_000))
  assert len(out) == 8 and not len(out[4][2]) and not len(out[5][2])
  return out


def _frame(k, t0, t1, ev):
  return {"events": ev, "t_start_us": t0, "t_end_us": t1,
          "config": recording.RECORDING, "frame_index": k,
          "boxes": np.zeros((0, 4), np.float32),
          "labels": np.zeros((0,), np.int32)}


def test_round_trip_is_bit_for_bit(trained_workdir, export_file, windows):
  config, model, variables, step, (h, w), _ = sources.load_for_window(
      trained_workdir, "last", 50_000)
  config.eval.conf_threshold = 0.0
  eval_step = evaluation.eval_step_from_config(
      model, eval_cfg=config.eval, data_cfg=config.data, height=h, width=w)
  # predict_windows, one window per call (as the export runs).
  preds = list(recording.predict_windows(
      model, variables, windows, height=h, width=w, data_cfg=config.data,
      eval_cfg=config.eval, seq_len=1, eval_step=eval_step))
  det = exported.load(export_file)
  meta, d = det.meta, config.data
  assert meta["input"]["shape"] == [1, 2 * d.n_bins, H, W]
  assert (meta["window_us"], meta["checkpoint_step"]) == (50_000, step)
  assert meta["classes"] == [{"id": 0, "name": "vehicle"}]
  assert [s["name"] for s in meta["state"]][:2] == ["stage1.h", "stage1.c"]
  rnn = evaluation.initial_state(model, variables, 1, h, w)
  state = det.initial_state()
  found = 0
  for k, (t0, t1, ev) in enumerate(windows):
    hist = histogram.stacked_histogram(ev, h, w, t0, t1, d.n_bins, d.clip,
                                       d.binning)
    ours, state = det(hist[None], state, reset=k == 0)
    ref, rnn = evaluation.run_chunk(eval_step, variables, rnn,
                                    [[_frame(k, t0, t1, ev)]],
                                    reset=k == 0, min_events=d.min_events)
    for got, want, p in zip((ours["boxes"], ours["scores"], ours["labels"]),
                            ref[0][0], ("boxes", "scores", "labels")):
      np.testing.assert_array_equal(got, want)
      np.testing.assert_array_equal(got, preds[k][f"det_{p}"])
    for got, want in zip(state, jax.tree.leaves(rnn)):
      np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
    found += len(ours["scores"])
  assert found > 0


def test_the_loader_needs_no_model_code(export_file):
  code = (
      "import sys\nimport numpy as np\n"
      "from evdg.applications import exported\n"
      f"m = exported.load({str(export_file)!r})\n"
      "det, s = m(np.zeros(m.input_shape, np.uint8), m.initial_state(), "
      "True)\n"
      "det, s = m(np.ones(m.input_shape, np.uint8), s)\n"
      "bad = sorted(k for k in sys.modules if k.startswith(('evdg.models', "
      "'evdg.evaluation', 'evdg.training', 'flax', 'orbax', "
      "'data_pipeline')))\n"
      "assert not bad, bad\n"
      "print(len(s), det['boxes'].shape[1])\n")
  env = dict(os.environ, JAX_PLATFORMS="cpu",
             JAX_DISABLE_MOST_OPTIMIZATIONS="true")
  p = subprocess.run([sys.executable, "-c", code], cwd=REPO, env=env,
                     capture_output=True, text=True, timeout=300)
  assert p.returncode == 0, p.stderr[-2000:]
  assert p.stdout.split() == ["8", "4"]


def test_one_module_for_cpu_and_cuda(trained_workdir, export_file, windows,
                                     tmp_path):
  both = exported.load(_export(trained_workdir, tmp_path / "both.jaxexport",
                               "--platforms=cpu,cuda"))
  cpu = exported.load(export_file)
  assert both.meta["platforms"] == ["cpu", "cuda"]
  assert cpu.meta["platforms"] == ["cpu"]
  s1, s2 = cpu.initial_state(), both.initial_state()
  for k, (t0, t1, ev) in enumerate(windows[:2]):
    hist = histogram.stacked_histogram(ev, H, W, t0, t1)[None]
    d1, s1 = cpu(hist, s1, reset=k == 0)
    d2, s2 = both(hist, s2, reset=k == 0)
    for key in d1:
      np.testing.assert_array_equal(d1[key], d2[key])


def test_command_line_errors(trained_workdir, tmp_path, capsys):
  assert importlib.import_module("evdg.export") is export_cli
  bare = tmp_path / "bare"
  bare.mkdir()
  (bare / "config.json").write_bytes(
      (trained_workdir / "config.json").read_bytes())
  assert export_cli.main([f"--workdir={bare}",
                          f"--out={tmp_path / 'm.jaxexport'}"]) == 1
  err = capsys.readouterr().err
  assert err.startswith("error: no checkpoints in ") and "train first" in err
  assert err.count("\n") == 1
  for out, words in ((tmp_path / "nope" / "m.jaxexport", "mkdir -p"),
                     (tmp_path, "is a directory")):
    with pytest.raises(SystemExit) as e:
      export_cli.main([f"--workdir={trained_workdir}", f"--out={out}"])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert f"--out={out}" in err and words in err
  assert not (tmp_path / "m.jaxexport").exists()
  with pytest.raises(SystemExit):
    export_cli.main([f"--workdir={trained_workdir}",
                     f"--out={tmp_path / 'm.jaxexport'}",
                     "--platforms=cpu,vulkan"])
  assert "cpu,cuda" in capsys.readouterr().err


def test_damaged_exports_are_refused_with_the_fix(export_file, tmp_path):
  raw = export_file.read_bytes()
  cut = tmp_path / "cut.jaxexport"
  cut.write_bytes(raw[:len(raw) // 2])
  other = tmp_path / "other.jaxexport"
  with zipfile.ZipFile(other, "w") as z:
    z.writestr(exported.META_MEMBER, '{"format": "something-else"}')
  flipped = tmp_path / "flipped.jaxexport"
  with zipfile.ZipFile(export_file) as src, zipfile.ZipFile(flipped,
                                                             "w") as dst:
    dst.writestr(exported.META_MEMBER, src.read(exported.META_MEMBER))
    dst.writestr(exported.MODEL_MEMBER, b"\x00" * 64)
  for path in (cut, other, flipped, tmp_path / "missing.jaxexport"):
    with pytest.raises(errors.DataFileError) as e:
      exported.load(path)
    msg = str(e.value)
    assert msg.startswith(f"{path}: ") and "\n" not in msg
    assert f"python -m evdg.export --workdir=W --out={path}" in msg
  det = exported.load(export_file)
  with pytest.raises(ValueError, match=r"uint8 \[1, 20, 90, 160\]"):
    det(np.zeros((1, 20, 90, 160), np.float32), det.initial_state())
  with pytest.raises(ValueError, match="stage1.h"):
    det(np.zeros((20, 90, 160), np.uint8), det.initial_state()[::-1])
