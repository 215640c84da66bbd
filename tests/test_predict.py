"""Detection on recordings: windows of an event file, `python -m evdg.predict`.

The model is the session's 2-step smoke RVT (tests/conftest.py,
90x160, trained on 50 ms windows). Recordings are synthetic DAT files
written by `evdg.events.write_dat`, the same events in the other
containers (`evdg.events.io.write_events`: RAW EVT 2.0 / 3.0, HDF5,
AEDAT4), and the real N-CARS sample under ../shared when it is there.
"""

import numpy as np
import pytest

from configs import static
from data_pipeline import schema
from data_pipeline import sources
from evdg.applications import recording
from evdg.cli import predict
from evdg.core import errors
from evdg.data import input_pipeline
from evdg.evaluation import streaming as evaluation
from evdg.events import io as evio
from evdg.events.types import make_events
from evdg.events import windows as windows_lib

H, W = 90, 160


pytestmark = pytest.mark.usefixtures("fast_compiles")


def _events(duration_us=600_000, rate_per_s=20_000, gap=(200_000, 320_000),
            size=(H, W), seed=0):
  """Random events over [0, duration) with no events in `gap` (empty
  windows), and a dense blob moving to the right."""
  rng = np.random.default_rng(seed)
  n = int(duration_us * rate_per_s / 1e6)
  t = np.sort(rng.integers(0, duration_us, n))
  t = t[(t < gap[0]) | (t >= gap[1])]
  x = rng.integers(0, size[1], t.size)
  y = rng.integers(0, size[0], t.size)
  blob = rng.random(t.size) < 0.5
  x[blob] = np.clip(20 + t[blob] // 10_000 + rng.integers(0, 15, blob.sum()),
                    0, size[1] - 1)
  y[blob] = 30 + rng.integers(0, 20, blob.sum())
  return make_events(t, x, y, rng.integers(0, 2, t.size))


@pytest.fixture(scope="module")
def dat_file(tmp_path_factory):
  path = tmp_path_factory.mktemp("rec") / "synthetic_td.dat"
  ev = _events()
  evio.write_dat(path, ev, W, H)
  return path, ev


def test_windows_cover_the_recording_and_chunks_do_not_matter(dat_file):
  path, ev = dat_file
  dat = evio.DatFile(path)
  t0, n = windows_lib.window_span(dat, 50_000)
  assert (t0, n) == (0, 12)
  whole = list(windows_lib.dat_windows(dat, 50_000))
  for chunk in (1, 7, 1000):
    parts = list(windows_lib.dat_windows(dat, 50_000, chunk_events=chunk))
    assert [(a, b) for a, b, _ in parts] == [(a, b) for a, b, _ in whole]
    for (_, _, e1), (_, _, e2) in zip(parts, whole):
      np.testing.assert_array_equal(e1, e2)
  assert sum(len(e) for _, _, e in whole) == len(ev)
  for a, b, e in whole:  # the one-shot windowed read
    np.testing.assert_array_equal(e, evio.read_dat(path, a, b))
  assert [len(e) for a, b, e in whole if 200_000 <= a < 300_000] == [0, 0]
  # The pass checks the time order at block boundaries too.
  bad = path.with_name("bad_td.dat")
  raw = bytearray(path.read_bytes())
  off = evio.DatFile(path).offset_of(301)
  t300 = int.from_bytes(raw[off - 8:off - 4], "little")
  raw[off:off + 4] = max(t300 - 1, 0).to_bytes(4, "little")
  bad.write_bytes(bytes(raw))
  assert t300 > 0
  with pytest.raises(errors.DataFileError, match="timestamps decrease"):
    list(windows_lib.dat_windows(evio.DatFile(bad), 50_000,
                                 chunk_events=301))


def _as_examples(windows):
  return [schema.make_example(
      events=e, boxes=np.zeros((0, 4), np.float32),
      labels=np.zeros(0, np.int32), config="base", town=0, route=0,
      sequence_id="rec", frame_index=k, t_start_us=a, t_end_us=b, height=H,
      width=W) for k, (a, b, e) in enumerate(windows)]


@pytest.fixture(scope="module")
def trained(trained_workdir):
  """(config, model, variables, (h, w)) restored once for this module."""
  config, model, variables, _, size = sources.load_trained(trained_workdir,
                                                           "last")
  assert size == (H, W) and config.eval.batch_size == 1
  # A 2-step model scores nothing above the evaluation's 0.001: compare
  # every candidate that survives NMS instead.
  config.eval.conf_threshold = 0.0
  return config, model, variables, size


def test_predictions_equal_the_streaming_evaluation(trained, dat_file):
  config, model, variables, (h, w) = trained
  windows = list(windows_lib.dat_windows(evio.DatFile(dat_file[0]), 50_000))
  source = input_pipeline.InMemorySource(_as_examples(windows))
  ref, step = evaluation.predict_split(model, variables, source, "base",
                                       eval_cfg=config.eval,
                                       data_cfg=config.data, height=h,
                                       width=w)
  # One compiled step for both (compiling is most of the test's time).
  ours = list(recording.predict_windows(
      model, variables, windows, height=h, width=w, data_cfg=config.data,
      eval_cfg=config.eval, eval_step=step))
  assert len(ours) == len(ref) == 12
  assert sum(len(p["det_scores"]) for p in ours) > 0
  for p, r in zip(ours, ref):
    assert p["t_end_us"] == r["t_end_us"]
    for k in ("det_boxes", "det_scores", "det_labels"):
      np.testing.assert_array_equal(p[k], r[k])  # exact: the same program


def test_cli_writes_prophesee_boxes_and_reports_throughput(
    trained_workdir, dat_file, tmp_path, capsys):
  out = tmp_path / "pred.npy"
  rc = predict.main([f"--workdir={trained_workdir}", f"--dat={dat_file[0]}",
                     "--window_ms=50", f"--out={out}", "--noprogress",
                     "--conf_threshold=0", "--max_detections=5"])
  assert rc == 0
  text = capsys.readouterr().out
  assert "12 windows of 50 ms" in text and "events/s" in text
  boxes = np.load(out)
  assert boxes.dtype.names == evio.BBOX_DTYPE.names
  back = evio.read_boxes_npy(out)  # the repo's reader takes it back
  for k in evio.BBOX_DTYPE.names:
    np.testing.assert_array_equal(back[k], boxes[k])
  ends = set(range(50_000, 650_000, 50_000))
  assert len(boxes) and set(boxes["t"].tolist()) <= ends
  assert np.bincount(np.searchsorted(sorted(ends), boxes["t"])).max() <= 5
  assert (boxes["track_id"] == 0).all()
  assert ((boxes["class_confidence"] >= 0)
          & (boxes["class_confidence"] <= 1)).all()


def test_window_length_and_chunked_reading(trained, dat_file):
  config, model, variables, (h, w) = trained
  step = evaluation.eval_step_from_config(
      model, eval_cfg=config.eval, data_cfg=config.data, height=h, width=w)

  def run(window_us, chunk_events=1 << 20):
    return recording.predict_recording(
        model, variables, evio.DatFile(dat_file[0]), window_us, height=h,
        width=w, data_cfg=config.data, eval_cfg=config.eval,
        chunk_events=chunk_events, progress=False, eval_step=step)

  b50, s50 = run(50_000)
  b25, s25 = run(25_000)
  assert (s50["windows"], s25["windows"]) == (12, 24)
  assert s50["events"] == s25["events"] == len(dat_file[1])
  assert len(b50) and set(np.unique(b50["t"]) % 50_000) == {0}
  assert len(np.unique(b25["t"])) > len(np.unique(b50["t"]))
  small, _ = run(50_000, chunk_events=333)
  np.testing.assert_array_equal(small, b50)


def test_ssms_step_scale_follows_the_window():
  ssms = static.get_config("smoke,backbone=ssms").model
  model = recording.step_scaled_model(ssms, 25 / 50)
  assert model.s5_kwargs["step_scale"] == 0.5
  assert ssms.backbone.s5.step_scale == 1.0  # the config is not changed
  rvt = static.get_config("smoke").model
  assert recording.step_scaled_model(rvt, 0.5).s5_kwargs is None


def test_the_real_ncars_sample(trained_workdir, shared_dir, tmp_path):
  dat = shared_dir / "data" / "prophesee" / "ncars_sample.dat"
  if not dat.exists():
    pytest.skip(f"{dat} not found")
  out = tmp_path / "ncars_pred.npy"
  assert predict.main([f"--workdir={trained_workdir}", f"--dat={dat}",
                       "--checkpoint=last", f"--out={out}",
                       "--noprogress"]) == 0
  boxes = evio.read_boxes_npy(out)
  assert set(boxes["t"].tolist()) <= {50_000, 100_000}


def test_bad_recordings_give_one_line_errors(trained_workdir, dat_file,
                                             tmp_path, capsys):
  path, ev = dat_file
  cut = tmp_path / "cut_td.dat"
  cut.write_bytes(path.read_bytes()[:-3])
  assert predict.main([f"--workdir={trained_workdir}", f"--dat={cut}",
                       "--noprogress"]) == 1
  err = capsys.readouterr().err
  assert err.startswith("error: ") and "partial record at byte offset" in err
  big = tmp_path / "big_td.dat"
  evio.write_dat(big, ev, W + 64, H)
  with pytest.raises(errors.DataFileError, match="trained at 160x90"):
    recording.open_recording(big, height=H, width=W)
  dat = recording.open_recording(big, height=H, width=W, crop=True)
  kept = sum(len(e) for _, _, e in recording.recording_windows(
      dat, 50_000, height=H, width=W, crop=True))
  assert kept == len(ev)  # every event of `ev` lies inside 160x90
  # A header without a size: checked against the trained frame.
  wide = make_events([0, 10], [5, W + 3], [1, 2], [1, 0])
  evio.write_dat(tmp_path / "nosize_td.dat", wide, W + 64, H)
  raw = (tmp_path / "nosize_td.dat").read_bytes()
  raw = raw.replace(f"% Width {W + 64}\n".encode(), b"")
  (tmp_path / "nosize_td.dat").write_bytes(raw)
  dat = recording.open_recording(tmp_path / "nosize_td.dat", height=H,
                                 width=W)
  with pytest.raises(errors.DataFileError, match="outside the declared"):
    list(windows_lib.dat_windows(dat, 50_000))


# The same events in every container evdg reads.
CONTAINERS = (("evt2", "synthetic_td.raw", {}),
              ("evt3", "synthetic3_td.raw", {}),
              ("hdf5", "synthetic_td.h5", {"layout": "metavision"}),
              ("aedat4", "synthetic_td.aedat4", {"compression": "lz4"}))


@pytest.fixture(scope="module")
def containers(dat_file):
  path, ev = dat_file
  out = {"dat": path}
  for fmt, name, kw in CONTAINERS:
    evio.write_events(path.with_name(name), ev, W, H, fmt, **kw)
    out[fmt] = path.with_name(name)
  return out


def test_every_container_gives_the_same_boxes(trained, trained_workdir,
                                              containers):
  # Through the command's predict_file, with one restore and one compiled
  # step for the five files.
  config, model, variables, (h, w) = trained
  loaded = (config, model, variables, 2, (h, w), 50_000)
  step = evaluation.eval_step_from_config(
      model, eval_cfg=config.eval, data_cfg=config.data, height=h, width=w)
  results = {}
  for fmt, path in containers.items():
    results[fmt] = predict.predict_file(
        trained_workdir, path, window_us=50_000, conf_threshold=0.0,
        max_detections=5, progress=False, loaded=loaded, eval_step=step)
  ref, ref_stats = results.pop("dat")
  assert len(ref) and ref_stats["windows"] == 12
  for fmt, (boxes, stats) in results.items():
    assert stats["format"] == evio.FORMATS[fmt]
    assert boxes.dtype == ref.dtype
    np.testing.assert_array_equal(boxes, ref, err_msg=fmt)
    assert (stats["windows"], stats["events"]) == (12, ref_stats["events"])
  lat = ref_stats["latency"]
  # 12 windows in chunks of eval.seq_len 4: the first, compiling, one out.
  assert (lat["chunks"], lat["timed_windows"], ref_stats["seq_len"]) == (
      3, 8, 4)
  assert 0 < lat["model_ms_p50"] <= lat["model_ms_p99"]
  assert lat["model_ms_p50"] <= lat["e2e_ms_p50"] <= lat["e2e_ms_p99"]
  assert ref_stats["recording_s"] == 0.6 and ref_stats["realtime_factor"] > 0


def test_cli_reads_any_format_and_prints_latency(trained_workdir, containers,
                                                 tmp_path, capsys):
  out = tmp_path / "pred3.npy"
  rc = predict.main([f"--workdir={trained_workdir}",
                     f"--events={containers['evt3']}", "--window_ms=50",
                     f"--out={out}", "--noprogress", "--conf_threshold=0",
                     "--max_detections=5"])
  assert rc == 0
  text = capsys.readouterr().out
  assert "12 windows of 50 ms" in text and len(np.load(out))
  assert "latency per window (chunks of 4, the first, compiling, one left " \
         "out): model p50" in text and "real-time factor" in text


def test_events_and_dat_flags_are_exclusive(trained_workdir, containers,
                                            capsys):
  for args in ([f"--events={containers['dat']}",
                f"--dat={containers['dat']}"], []):
    with pytest.raises(SystemExit) as e:
      predict.main([f"--workdir={trained_workdir}", *args])
    assert e.value.code == 2
  assert "--events" in capsys.readouterr().err
  with pytest.raises(SystemExit):
    predict.main([f"--workdir={trained_workdir}",
                  f"--events={containers['dat'].parent}"])
  assert "is a directory" in capsys.readouterr().err


def test_damaged_containers_fail_before_the_restore(trained_workdir,
                                                    containers, tmp_path,
                                                    capsys):
  for fmt, keep in (("evt3", -1), ("aedat4", 0.5)):
    data = containers[fmt].read_bytes()
    cut = tmp_path / f"cut_{containers[fmt].name}"
    # EVT 3.0: a partial last word; AEDAT4: cut inside a packet.
    cut.write_bytes(data[:keep] if keep == -1 else data[:len(data) // 2])
    assert predict.main([f"--workdir={trained_workdir}", f"--events={cut}",
                         "--noprogress"]) == 1
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "byte offset" in err
    assert err.count("\n") == 1, err
  junk = tmp_path / "junk.bin"
  junk.write_bytes(b"GIF89a" + bytes(30))
  assert predict.main([f"--workdir={trained_workdir}", f"--events={junk}",
                       "--noprogress"]) == 1
  assert "unknown event file format" in capsys.readouterr().err
