"""Prediction videos: frame drawing, the GIF / MP4 writer and the CLI.

The CLI runs on the session's 2-step smoke model (tests/conftest.py).
"""

import numpy as np
import pytest
from PIL import Image

from data_pipeline import sources
from evdg.applications import video
from evdg.cli import visualize_predictions as vp
from evdg.events import io as evio
from evdg.events.types import empty_events, make_events
from tests import in_memory_data

H, W = 90, 160


pytestmark = pytest.mark.usefixtures("fast_compiles")


def test_frames_show_events_boxes_and_time():
  ev = make_events([0, 5, 9], [100, 101, 100], [10, 10, 10], [0, 1, 1])
  window = {"events": ev, "t_end_us": 1_250_000,
            "gt_boxes": np.array([[20.0, 30.0, 40.0, 20.0]]),
            "det_boxes": np.array([[90.0, 50.0, 30.0, 25.0]]),
            "det_scores": np.array([0.87]), "det_labels": np.array([0])}
  img = video.draw_frame(window, H, W, scale=2)
  assert img.shape == (2 * H, 2 * W, 3) and img.dtype == np.uint8
  x1, y1, x2, y2 = video.box_pixels(window["gt_boxes"][0], 2, H, W)
  assert (x1, y1, x2, y2) == (40, 60, 119, 99)
  for y, x in ((y1, x1), (y1, x2), (y2, x1), (y2, x2), (y1, 80), (80, x1)):
    assert tuple(img[y, x]) == video.GT_RGB
  assert tuple(img[80, 80]) == (128, 128, 128)  # inside: no event
  assert tuple(img[y1 - 1, 80]) == (128, 128, 128)  # just outside
  px1, py1, px2, py2 = video.box_pixels(window["det_boxes"][0], 2, H, W)
  assert tuple(img[py2, (px1 + px2) // 2]) == video.PRED_RGB
  # Events, 2x2 each: the last at (100, 10) was ON, (101, 10) ON.
  assert tuple(img[20, 200]) == tuple(img[21, 203]) == (255, 255, 255)
  # The frame time, in yellow on black in the top-left corner.
  assert (img[:12, :80] == video.TEXT_RGB).all(-1).any()
  frames = video.render_frames([window] * 3, H, W, scale=1)
  assert frames.shape == (3, H, W, 3)


def test_gif_is_written_and_mp4_falls_back_to_it(tmp_path, monkeypatch):
  windows = [{"events": empty_events(), "t_end_us": 50_000 * (k + 1),
              "gt_boxes": np.array([[10.0 + 5 * k, 10.0, 20.0, 20.0]])}
             for k in range(4)]
  frames = video.render_frames(windows, H, W, scale=2)
  path = video.write_video(frames, tmp_path / "a.gif", fps=20)
  with Image.open(path) as im:
    assert im.n_frames == 4 and im.size == (2 * W, 2 * H)
    assert im.info["duration"] == 50
  monkeypatch.setattr(video.shutil, "which", lambda name: None)
  said = []
  path = video.write_video(frames, tmp_path / "b.mp4", log=said.append)
  assert path == tmp_path / "b.gif" and path.exists()
  assert not (tmp_path / "b.mp4").exists()
  assert "ffmpeg is not on PATH" in said[0] and "b.gif" in said[0]


def test_cli_on_a_recording_with_ground_truth(trained_workdir, tmp_path):
  rng = np.random.default_rng(0)
  t = np.sort(rng.integers(0, 300_000, 3000))
  ev = make_events(t, rng.integers(0, W, t.size), rng.integers(0, H, t.size),
                   rng.integers(0, 2, t.size))
  dat = tmp_path / "rec_td.dat"
  evio.write_dat(dat, ev, W, H)
  gt = np.zeros(2, evio.BBOX_DTYPE)
  gt["t"], gt["x"], gt["y"], gt["w"], gt["h"] = 100_000, 30, 20, 40, 30
  gt["x"][1] = 100
  np.save(tmp_path / "rec_bbox.npy", gt)
  out = tmp_path / "rec.gif"
  assert vp.main([f"--workdir={trained_workdir}", "--checkpoint=last",
                  f"--dat={dat}", f"--bbox={tmp_path / 'rec_bbox.npy'}",
                  "--scale=1", f"--out={out}"]) == 0
  with Image.open(out) as im:
    assert im.n_frames == 6 and im.size == (W, H)
    im.seek(1)  # the window (50, 100] ms holds the label at 100 ms
    rgb = np.asarray(im.convert("RGB"))
  assert tuple(rgb[20, 50]) == video.GT_RGB  # top edge of the first box
  assert tuple(rgb[35, 100]) == video.GT_RGB  # left edge of the second
  # The same events as an EVT 3.0 RAW file (--events): the same video.
  raw = tmp_path / "rec_td.raw"
  evio.write_events(raw, ev, W, H, "evt3")
  out_raw = tmp_path / "rec_raw.gif"
  assert vp.main([f"--workdir={trained_workdir}", "--checkpoint=last",
                  f"--events={raw}", f"--bbox={tmp_path / 'rec_bbox.npy'}",
                  "--scale=1", f"--out={out_raw}"]) == 0
  with Image.open(out) as a, Image.open(out_raw) as b:
    assert a.n_frames == b.n_frames
    for k in range(a.n_frames):
      a.seek(k)
      b.seek(k)
      np.testing.assert_array_equal(np.asarray(a.convert("RGB")),
                                    np.asarray(b.convert("RGB")))


def test_cli_on_a_dataset_sequence(trained_workdir, tmp_path, monkeypatch,
                                   capsys):
  # The run's own data source is the smoke preset on disk; the in-memory
  # dataset stands in for it (the wiring is what is tested here).
  data = in_memory_data.dataset(["e3"])
  monkeypatch.setattr(sources, "from_config", lambda config: data)
  monkeypatch.setattr(sources, "ensure", lambda *a, **k: None)
  monkeypatch.setattr(video.shutil, "which", lambda name: None)
  out = tmp_path / "run.mp4"
  assert vp.main([f"--workdir={trained_workdir}", "--checkpoint=last",
                  "--config=e3", "--split=test", "--sequence=0",
                  f"--out={out}"]) == 0
  text = capsys.readouterr().out
  assert "no mp4 encoder" in text and "10 frames" in text
  with Image.open(tmp_path / "run.gif") as im:
    assert im.n_frames == 10 and im.size == (2 * W, 2 * H)
