"""Statistics: closed-form checks on hand-made examples, and the CLI."""

import json

import numpy as np
import pytest

from data_pipeline import generate
from data_pipeline import schema
from data_pipeline import stats
from data_pipeline import visualize
from evdg.events.types import make_events
from tests.data_pipeline import fakes


def _example(n_on, n_off, boxes):
  n = n_on + n_off
  ev = make_events(np.arange(n), np.arange(n) % 7, np.zeros(n),
                   np.r_[np.ones(n_on), np.zeros(n_off)].astype(np.uint8))
  ev = ev[np.argsort(ev["t"], kind="stable")]
  boxes = np.asarray(boxes, np.float32).reshape(-1, 4)
  return schema.make_example(
      events=ev, boxes=boxes, labels=np.zeros(len(boxes)), config="base",
      town=0, route=0, sequence_id="s", frame_index=0, t_start_us=0,
      t_end_us=50_000, height=10, width=10)


def test_example_stats_closed_form():
  exs = [_example(3, 1, [[0, 0, 4, 9], [1, 1, 2, 2]]), _example(0, 6, []),
         _example(2, 0, [[0, 0, 1, 4]])]
  st = stats.example_stats(exs)
  assert st["events_per_window"]["n"] == 3
  assert st["events_per_window"]["mean"] == pytest.approx(4.0)
  assert st["events_per_window"]["p50"] == pytest.approx(4.0)
  assert st["on_fraction"] == pytest.approx(5 / 12)
  assert st["boxes_per_frame"]["mean"] == pytest.approx(1.0)
  # sqrt(w h) = 6, 2, 2 -> median 2; heights 9, 2, 4 -> median 4.
  assert st["box_size_px"]["n"] == 3
  assert st["box_size_px"]["p50"] == pytest.approx(2.0)
  assert st["box_size_px"]["mean"] == pytest.approx(10 / 3)
  assert st["box_height_px"]["p50"] == pytest.approx(4.0)


def test_saliency_closed_form():
  # Window 1: 4 events at x = 0..3, y = 0, all inside the union of its boxes
  # (36 of 100 pixels); window 2 has no box (left out); window 3: 2 events,
  # 1 inside its 4-pixel box. (5 / 6) / (40 / 200) = 25 / 6.
  exs = [_example(3, 1, [[0, 0, 4, 9], [1, 1, 2, 2]]), _example(0, 6, []),
         _example(2, 0, [[0, 0, 1, 4]])]
  assert stats.example_stats(exs)["box_saliency"] == pytest.approx(25 / 6)
  # Uniform events: saliency 1 whatever the box.
  ev = make_events(np.arange(100), np.arange(100) % 10, np.arange(100) // 10,
                   np.ones(100, np.uint8))
  c = stats.saliency_counts(ev["x"], ev["y"], np.array([[2.5, 1, 3, 4]]),
                            10, 10)
  np.testing.assert_array_equal(c, [12, 100, 12, 100])
  assert stats.saliency(c) == pytest.approx(1.0)
  assert np.isnan(stats.saliency(np.zeros(4)))


def test_example_stats_empty():
  st = stats.example_stats([_example(0, 0, [])])
  assert st["events_per_window"]["mean"] == 0
  assert np.isnan(st["on_fraction"]) and st["box_size_px"] == {"n": 0}


def test_event_frame_colours():
  ev = make_events([0, 1, 2], [1, 2, 1], [0, 0, 0], [1, 0, 0])
  img = visualize.event_frame(ev, 2, 3)
  # (0,1): ON then OFF -> the later OFF wins (black); (0,2) OFF; rest grey.
  np.testing.assert_array_equal(img, [[128, 0, 0], [128, 128, 128]])


def test_stats_cli_on_a_built_dataset(tmp_path, capsys):
  generate.run("smoke", "base,e1,e9", str(tmp_path), progress=False,
               world=fakes.World(), simulator=fakes.simulator)
  out = tmp_path / "s.json"
  assert stats.main(["--preset=smoke", "--configs=base,e1,e9",
                     "--split=train", f"--data_dir={tmp_path}",
                     f"--json={out}"]) == 0
  table = capsys.readouterr().out
  assert "ev/win mean" in table and "e9" in table
  st = json.loads(out.read_text())
  assert set(st["configs"]) == {"base", "e1", "e9"}
  assert set(st["fov"]) == {"90", "160"}
  # The fake's box scales with 1/FoV: 160 deg boxes are smaller.
  assert (st["fov"]["160"]["box_size_px"]["p50"]
          < st["fov"]["90"]["box_size_px"]["p50"])
  with pytest.raises(SystemExit):
    stats.main(["--preset=smoke", "--configs=e5", f"--data_dir={tmp_path}"])
  assert "generate --preset=smoke --configs=e5" in capsys.readouterr().err


def test_events_per_box_and_border_share():
  st = stats.example_stats([_example(3, 1, [[0, 0, 4, 9], [5, 5, 2, 2]])])
  # Events sit at x = 0..3, y = 0: all four inside the first box, none in
  # the second; the first box touches the image border, the second not.
  assert st["events_per_box"]["n"] == 2
  assert st["share_boxes_lt10_events"] == pytest.approx(1.0)
  assert st["share_boxes_at_border"] == pytest.approx(0.5)


def test_checksum_is_stable_and_sensitive(tmp_path, capsys):
  a, b = tmp_path / "a", tmp_path / "b"
  for d in (a, b):
    generate.run("smoke", "base,e3", str(d), progress=False,
                 world=fakes.World(), simulator=fakes.simulator)
  sa = stats.dataset_checksums("smoke", "base,e3", str(a))
  assert sa == stats.dataset_checksums("smoke", "base,e3", str(b))
  assert sa["base"] != sa["e3"] and len(sa["base"]) == 64
  assert stats.main(["--preset=smoke", "--configs=base", "--checksum",
                     f"--data_dir={a}"]) == 0
  assert f"smoke/base  sha256 {sa['base']}" in capsys.readouterr().out
  # One changed event changes the digest.
  import hashlib
  ex = stats.reader_lib.open_split("smoke", "base", "train", str(a))[0]
  h1, h2 = hashlib.sha256(), hashlib.sha256()
  stats.example_digest(ex, h1)
  ex["events"]["x"][0] ^= 1
  stats.example_digest(ex, h2)
  assert h1.hexdigest() != h2.hexdigest()
