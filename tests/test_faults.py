"""Fault injection: the faults a user meets give one clear line, lose nothing.

Each test damages real files the way a kill, a full disk or a wrong file
does (a truncated newest checkpoint, a truncated dataset shard, a text file
named .dat, box files with wrapped values, a mistyped config key) and checks
the message (what, which file, what to do) and that nothing already written
is gone. The number in a test's name is the fault it covers:

  1 a damaged newest checkpoint blocks resume    5 headerless DAT decoded
  2 a damaged dataset shard is not named         6 box values converted
  3 config values and keys not validated         7 make_events wraps
  4 resume is silent                             8 np.float32 / float edges
  9 the newer commands' bad flags and files (predict, evaluate, DAT)

The faults of long, parallel and shared runs (a dead peer, a full disk,
two writers, a study rerun) are tests/test_faults_at_scale.py.

Everything here is small: checkpoints of a toy train state, a dataset built
with the fake world of tests/data_pipeline/fakes.py, and command lines that
fail before JAX is imported. Faults are caught as the builtin type they
derive from and then checked to be `evdg.core.errors` types, so that against
code without these checks each test fails on the behaviour (no error, a wrong
message), not on an import.
"""

import json
import logging
import os
import pathlib
import shutil
import subprocess
import sys

import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
import pytest

from data_pipeline import carla_collect
from data_pipeline import evdg_dataset
from data_pipeline import generate
from data_pipeline import layout
from data_pipeline import prophesee
from data_pipeline import reader
from data_pipeline import rvt_format
from evdg.core import sensors
from evdg.events import histogram
from evdg.events import io as evio
from evdg.events.types import make_events
from evdg.training import checkpoint as ckpt_lib
from evdg.training import loop as train
from evdg.training import state as train_state
from tests.data_pipeline import fakes

REPO = pathlib.Path(__file__).resolve().parents[1]


def _one_line(message: str) -> str:
  assert "\n" not in message.strip(), message
  return message


def _user_error(e: BaseException, kind: str = "EvdgError") -> None:
  """Asserts `e` is the evdg.core.errors type `kind` (printed as one line by the
  entry points)."""
  from evdg.core import errors  # pylint: disable=g-import-not-at-top
  assert isinstance(e, getattr(errors, kind)), type(e)
  _one_line(str(e))


def _tree_bytes(root: pathlib.Path) -> dict[str, bytes]:
  """Every file under root (relative path -> bytes)."""
  return {str(p.relative_to(root)): p.read_bytes()
          for p in sorted(root.rglob("*")) if p.is_file()}


# ---------------------------------------------------------------------------
# 1, 4: checkpoints. A toy TrainState through the real orbax files and the
# real resume call site (train.restore_or_init).


def _toy_state(step: int) -> train_state.TrainState:
  params = {"w": jnp.arange(4096, dtype=jnp.float32) * (step + 1),
            "b": jnp.full((4, 3), float(step))}
  return train_state.TrainState(
      step=jnp.int32(step), params=params,
      batch_stats={"mean": jnp.zeros(3) + step},
      opt_state=optax.adam(1e-3).init(params),
      rng=jnp.array([0, step], jnp.uint32), rnn={"h": jnp.ones((2, 5))})


class _Sampler:
  restored = None

  def restore(self, state):
    self.restored = state


def _save_steps(workdir, steps=(2, 4)):
  ck = ckpt_lib.Checkpointer(workdir, keep=3)
  for s in steps:
    ck.save(s, _toy_state(s), {"sampler": {"position": s}})
  ck.close()
  return pathlib.Path(workdir) / "checkpoints"


def _resume(workdir, monkeypatch):
  """train.restore_or_init as the training loop calls it."""
  monkeypatch.setattr(train.train_state_lib, "create_train_state",
                      lambda *a, **k: _toy_state(0))
  ck = ckpt_lib.Checkpointer(workdir, keep=3)
  sampler = _Sampler()
  try:
    state, start = train.restore_or_init(
        ml_collections.ConfigDict({"seed": 0}), None, None, 8, 8, ck,
        sampler)
  except BaseException:
    ck.close()
    raise
  return ck, state, start, sampler


def _damage(step_dir: pathlib.Path, how: str) -> None:
  state_dir = step_dir / "state"
  if how == "truncate":  # the largest array file, cut in half
    f = max((p for p in state_dir.rglob("*") if p.is_file()),
            key=lambda p: p.stat().st_size)
    f.write_bytes(f.read_bytes()[:f.stat().st_size // 2])
  elif how == "no_manifest":
    (state_dir / "manifest.ocdbt").unlink()
  elif how == "flipped":  # readable, wrong bytes: only the checksum sees it
    f = max((p for p in (state_dir / "ocdbt.process_0" / "d").iterdir()),
            key=lambda p: p.stat().st_size)
    data = bytearray(f.read_bytes())
    data[len(data) // 2] ^= 0xFF
    f.write_bytes(bytes(data))


@pytest.mark.parametrize("how", ["truncate", "no_manifest", "flipped"])
def test_1_damaged_newest_checkpoint_falls_back_to_older_step(
    tmp_path, monkeypatch, caplog, how):
  ckdir = _save_steps(tmp_path)
  _damage(ckdir / "4", how)
  damaged = _tree_bytes(ckdir / "4")
  older = _tree_bytes(ckdir / "2")
  with caplog.at_level(logging.WARNING):
    ck, state, start, sampler = _resume(tmp_path, monkeypatch)
  assert start == 2 and sampler.restored == {"position": 2}
  np.testing.assert_array_equal(state.params["w"],
                                _toy_state(2).params["w"])
  warnings = [r.getMessage() for r in caplog.records
              if r.levelno == logging.WARNING]
  assert any(_one_line(w).startswith(f"checkpoint step 4 in {ckdir} is "
                                     "unreadable") and "4.unreadable" in w
             for w in warnings), warnings
  assert f"resuming from step 2 of {ckdir}" in warnings
  # Nothing written is lost: the bad step is set aside byte for byte, the
  # good one untouched, and the run can save step 4 again.
  assert _tree_bytes(ckdir / "4.unreadable") == damaged
  assert _tree_bytes(ckdir / "2") == older
  assert ck.all_steps() == [2]
  ck.save(4, _toy_state(4), {"sampler": {"position": 4}})
  assert ck.all_steps() == [2, 4] and (ckdir / "4.unreadable").is_dir()
  ck.close()


def test_1_no_readable_checkpoint_is_one_clear_error(tmp_path, monkeypatch):
  ckdir = _save_steps(tmp_path)
  _damage(ckdir / "4", "truncate")
  _damage(ckdir / "2", "no_manifest")
  before = _tree_bytes(ckdir)
  with pytest.raises(ValueError) as e:
    _resume(tmp_path, monkeypatch)
  _user_error(e.value, "CheckpointError")
  msg = str(e.value)
  assert msg.startswith(f"no readable checkpoint in {ckdir} (step 4: ")
  assert "step 2: " in msg and f"mv {ckdir} {ckdir}.old" in msg
  assert len(msg) < 800
  assert _tree_bytes(ckdir) == before  # nothing moved or deleted


def test_1_restoring_a_damaged_chosen_step_names_it(tmp_path):
  ckdir = _save_steps(tmp_path)
  _damage(ckdir / "2", "flipped")
  ck = ckpt_lib.Checkpointer(tmp_path, keep=3)
  with pytest.raises(ValueError,
                     match=r"checkpoint step 2 in .* is unreadable \(its "
                           r"state does not match the checksum.*\[4\]") as e:
    ck.restore(ck.resolve(2), _toy_state(0))
  ck.close()
  _user_error(e.value, "CheckpointError")


def test_4_resume_says_from_which_step(tmp_path, monkeypatch, caplog):
  ckdir = _save_steps(tmp_path)
  with caplog.at_level(logging.WARNING):
    ck, _, start, _ = _resume(tmp_path, monkeypatch)
  ck.close()
  assert start == 4
  # asyncio may log here a TensorStore future an earlier test's damaged
  # checkpoint left unread, whenever the garbage collector reaches it.
  assert [r.getMessage() for r in caplog.records
          if r.levelno >= logging.WARNING and r.name != "asyncio"] == [
              f"resuming from step 4 of {ckdir}"]


# ---------------------------------------------------------------------------
# 2: a dataset shard, built with the fake world (about a second).


@pytest.fixture(scope="module")
def fake_dataset(tmp_path_factory):
  d = tmp_path_factory.mktemp("fault_data")
  generate.run("smoke", ["base"], str(d), progress=False,
               world=fakes.World(), simulator=fakes.simulator)
  return d


def _copy(fake_dataset, tmp_path) -> pathlib.Path:
  d = tmp_path / "data"
  shutil.copytree(fake_dataset, d)
  return d


def _built(data_dir) -> pathlib.Path:
  return (pathlib.Path(data_dir) / evdg_dataset.BUILDER_NAME / "smoke_base"
          / str(evdg_dataset.EvdgDataset.VERSION))


def _shard(data_dir, split="train") -> pathlib.Path:
  (path,) = _built(data_dir).glob(f"evdg_dataset-{split}.array_record-*")
  return path


def _rebuild_hint(data_dir) -> str:
  return (f"rebuild it with: rm -r {_built(data_dir)} && python -m "
          "data_pipeline.generate --preset=smoke --configs=base "
          f"--data_dir={data_dir}")


def test_2_truncated_shard_is_named_with_the_rebuild_command(
    fake_dataset, tmp_path):
  d = _copy(fake_dataset, tmp_path)
  shard = _shard(d)
  shard.write_bytes(shard.read_bytes()[:1000])
  with pytest.raises(ValueError) as e:
    reader.open_split("smoke", "base", "train", str(d))
  _user_error(e.value, "DataFileError")
  msg = str(e.value)
  assert msg.startswith(f"{shard}: damaged dataset shard (RuntimeError: ")
  assert msg.endswith(_rebuild_hint(d))
  # The other splits of the configuration still read.
  assert len(reader.open_split("smoke", "base", "test", str(d))) > 0
  # And the command given rebuilds it (here with the fake world again).
  shutil.rmtree(_built(d))
  generate.run("smoke", ["base"], str(d), progress=False,
               world=fakes.World(), simulator=fakes.simulator)
  assert len(reader.open_split("smoke", "base", "train", str(d))) > 0


def test_2_damaged_record_is_named_when_read(fake_dataset, tmp_path):
  d = _copy(fake_dataset, tmp_path)
  shard = _shard(d)
  data = bytearray(shard.read_bytes())
  data[1000:1008] = bytes(b ^ 0xFF for b in data[1000:1008])  # 2nd chunk
  shard.write_bytes(bytes(data))
  src = reader.FrameSource("smoke", "train", ["base"], str(d))
  sid = src.sequences("base")[0]
  with pytest.raises(ValueError) as e:
    for i in range(src.num_frames("base", sid)):
      src.frame("base", sid, i)
  _user_error(e.value, "DataFileError")
  msg = str(e.value)
  assert msg.startswith(f"{shard}: damaged dataset shard (RuntimeError: "
                        "Corrupted Riegeli/records file")
  assert msg.endswith(_rebuild_hint(d))


def test_2_damaged_metadata_and_raw_shard_are_named(fake_dataset, tmp_path):
  d = _copy(fake_dataset, tmp_path)
  features = _built(d) / "features.json"
  features.write_text(features.read_text()[:100])
  with pytest.raises(ValueError,
                     match=rf"^{features}: unreadable feature spec .*"
                           r"rm -r .* && python -m data_pipeline.generate"):
    reader.open_split("smoke", "base", "train", str(d))
  raw = tmp_path / "t00r00.npz"
  raw.write_bytes(b"PK\x03\x04 not a zip")
  with pytest.raises(ValueError,
                     match=rf"^{raw}: damaged raw shard .*delete it") as e:
    layout.read_shard(str(raw))
  _user_error(e.value, "DataFileError")


# ---------------------------------------------------------------------------
# 3: the command line. Each run fails before JAX is imported (< 1 s).


def _main(tmp_path, *args):
  workdir = tmp_path / "workdir"
  # Were a check missing, the run must still fail fast: no dataset build.
  argv = [sys.executable, "-m", "evdg.main", f"--workdir={workdir}",
          *args, "--config.data.build_if_missing=false",
          f"--config.data.data_dir={tmp_path / 'no_data'}"]
  env = dict(os.environ, PYTHONPATH=str(REPO), JAX_PLATFORMS="cpu")
  p = subprocess.run(argv, cwd=REPO, env=env, capture_output=True,
                     text=True, timeout=300)
  return p, workdir


@pytest.mark.parametrize("args,message", [
    (["--config=configs/joint.py:smoke", "--config.train.steps=-5"],
     "error: invalid config: train.steps=-5 must be an int >= 1 (fix the "
     "--config.* overrides or the config file)"),
    (["--config=configs/joint.py:smoke", "--config.train.stepz=3"],
     "error: unknown config key --config.train.stepz; did you mean "
     "--config.train.steps?"),
    (["--config=configs/jiont.py:smoke"],
     "error: config file configs/jiont.py not found"),
    (["--config=configs/joint.py:smokey"],
     "error: --config=configs/joint.py:smokey: ValueError: unknown config "
     "argument 'smokey'"),
])
def test_3_bad_config_is_one_line_and_writes_nothing(tmp_path, args,
                                                      message):
  p, workdir = _main(tmp_path, *args)
  assert p.returncode == 1, p.stderr[-2000:]
  assert p.stderr.strip().startswith(message), p.stderr[-2000:]
  assert len(p.stderr.strip().splitlines()) == 1, p.stderr[-2000:]
  assert not workdir.exists()


def test_3_validate_reports_every_bad_field():
  from configs import joint  # pylint: disable=g-import-not-at-top
  from evdg.training import config_check  # pylint: disable=g-import-not-at-top
  for arg in ("smoke", None, "paper,backbone=ssms"):
    config_check.validate(joint.get_config(arg))  # the shipped configs pass
  c = joint.get_config("smoke")
  c.train.steps, c.optim.lr, c.data.clip = 0, -1.0, 300
  c.eval.checkpoint, c.mixture.names = "newest", "base,e99"
  c.train.compute_dtype, c.optim.ema_decay = "float16", 1.0
  c.data.cache_mb, c.loss.l1_weight = -1.0, -0.5
  with pytest.raises(ValueError) as e:
    config_check.validate(c)
  _user_error(e.value, "ConfigError")
  msg = str(e.value)
  for part in ("train.steps=0 must be an int >= 1",
               "optim.lr=-1.0 must be a number > 0.0",
               "data.clip=300 must be an int in [1, 255]",
               "eval.checkpoint='newest' must be best, last or a step number",
               "mixture: unknown sensor configuration 'e99'",
               "train.compute_dtype='float16' must be one of float32, "
               "bfloat16",
               "optim.ema_decay=1.0 must be a number in [0.0, 1.0)",
               "data.cache_mb=-1.0 must be a number >= 0.0",
               "loss.l1_weight=-0.5 must be a number >= 0.0"):
    assert part in msg, msg
  c = joint.get_config("smoke")
  c.eval.protocol = "gen4_ds2"  # RVT's half-resolution 1 Mpx limits
  config_check.validate(c)
  c.eval.protocol = "gen4_ds4"
  with pytest.raises(ValueError, match="eval.protocol='gen4_ds4'"):
    config_check.validate(c)
  assert config_check.unknown_override(c, ["model.backbone.embed_dm"]) == (
      "unknown config key --config.model.backbone.embed_dm; did you mean "
      "--config.model.backbone.embed_dim?")


# ---------------------------------------------------------------------------
# 5: DAT recordings.


@pytest.mark.parametrize("text", [b"aaaa1234zzzz5678", b"hello, world! :)"])
def test_5_headerless_file_is_refused(tmp_path, text):
  junk = tmp_path / "notes_td.dat"
  junk.write_bytes(text)  # 16 bytes: two "records" to a headerless reader
  with pytest.raises(ValueError, match="no DAT header") as e:
    evio.read_dat(junk)
  _user_error(e.value, "DataFileError")
  assert str(e.value).startswith(
      f"{junk}: no DAT header (the file does not start with '% ' lines)")
  assert "pass width= and height=" in str(e.value)
  assert junk.read_bytes() == text


def test_5_headerless_file_with_a_size_is_checked(tmp_path):
  ordered = tmp_path / "ordered_td.dat"
  ordered.write_bytes(b"aaaa1234zzzz5678")  # increasing "times"
  with pytest.raises(ValueError,
                     match=rf"^{ordered}: event \(x=12849, y=4300\) at "
                           r"byte offset 0 is outside the declared 304x240 "
                           "sensor"):
    evio.read_dat(ordered, width=304, height=240)
  junk = tmp_path / "notes_td.dat"
  junk.write_bytes(b"hello, world! :)")  # "orld" < "hell" as uint32 times
  with pytest.raises(ValueError,
                     match=rf"^{junk}: timestamps decrease at byte offset 8"):
    evio.read_dat(junk, width=304, height=240)


def test_5_real_recording_still_reads(shared_dir):
  ev = evio.read_dat(shared_dir / "data" / "prophesee" / "ncars_sample.dat")
  assert ev.size == 4407


def test_5_coordinates_outside_the_header_size(tmp_path):
  path = tmp_path / "a_td.dat"
  ev = make_events(np.arange(10), np.arange(10), np.zeros(10),
                   np.ones(10))
  evio.write_dat(path, ev, 304, 240)
  data = bytearray(path.read_bytes())
  off = evio.dat_header(path).data_offset + 8 * 3
  data[off + 4:off + 8] = np.uint32(400).tobytes()  # x = 400 >= 304
  path.write_bytes(bytes(data))
  with pytest.raises(ValueError,
                     match=rf"^{path}: event \(x=400, y=0\) at byte offset "
                           rf"{off} is outside the declared 304x240"):
    evio.read_dat(path)


# ---------------------------------------------------------------------------
# 6: box files.

_BOX = [("t", "<i8"), ("x", "<f4"), ("y", "<f4"), ("w", "<f4"), ("h", "<f4"),
        ("class_id", "<i4"), ("track_id", "<u4")]


def _box_file(tmp_path, name="a_bbox.npy", dtype=_BOX, **column):
  b = np.zeros(3, dtype)
  b["t"], b["w"], b["h"] = [50_000, 100_000, 150_000], 10, 8
  for k, v in column.items():
    b[k] = v
  path = tmp_path / name
  np.save(path, b)
  return path


@pytest.mark.parametrize("column,match", [
    ({"class_id": [0, -1, 1]},
     r"box field 'class_id' holds -1 at row 1, outside \[0, 4294967295\]"),
    ({"w": [10, -4, 10]}, r"negative box field 'w' = -4.0 at row 1"),
    ({"t": [50_000.0, 100_000.5, 150_000.0]},
     r"box field 't' holds the non-integer value 100000.5 at row 1"),
])
def test_6_bad_box_values_are_refused_with_the_field(tmp_path, column,
                                                     match):
  dtype = [("t", "<f8") if k == "t" else (k, f) for k, f in _BOX]
  path = _box_file(tmp_path, dtype=dtype if "t" in column else _BOX,
                   **column)
  before = path.read_bytes()
  with pytest.raises(ValueError, match=rf"^{path}: {match}") as e:
    evio.read_boxes_npy(path)
  _user_error(e.value, "DataFileError")
  assert path.read_bytes() == before


def test_6_wrong_type_and_text_file_name_the_file(tmp_path):
  dtype = [("x", "<U4") if k == "x" else (k, f) for k, f in _BOX]
  path = _box_file(tmp_path, dtype=dtype)
  with pytest.raises(ValueError,
                     match=rf"^{path}: box field 'x' has dtype <U4, not a "
                           "number"):
    evio.read_boxes_npy(path)
  text = tmp_path / "b_bbox.npy"
  text.write_text("t,x,y,w,h,class_id\n0,1,2,3,4,0\n")
  with pytest.raises(ValueError,
                     match=rf"^{text}: not a readable \.npy box file"):
    evio.read_boxes_npy(text)
  # Whole-valued float times convert exactly and are still accepted.
  b = np.zeros(2, [("ts", "<f8")] + _BOX[1:])
  b["ts"], b["w"] = [50_000.0, 100_000.0], 4
  np.save(tmp_path / "c_bbox.npy", b)
  assert evio.read_boxes_npy(tmp_path / "c_bbox.npy")["t"].tolist() == [
      50_000, 100_000]


# ---------------------------------------------------------------------------
# 7, 8: constructors and scalars.


@pytest.mark.parametrize("x", [70_000, -1])
def test_7_make_events_refuses_instead_of_wrapping(x):
  with pytest.raises(ValueError,
                     match=rf"event column x holds {x} at index 1, outside "
                           r"the uint16 range \[0, 65535\]"):
    make_events([0, 1], [5, x], [0, 0], [1, 0])
  ev = make_events([0, 1], [5, 65_535], [0, 0], [1, 0])
  assert ev["x"].tolist() == [5, 65_535]


def test_8_sensor_config_accepts_numpy_scalars_alike():
  base = sensors.get("base")
  a = base.replace(pos_threshold=np.float32(0.25), fov_deg=np.float64(60),
                   refractory_us=np.int64(100), noise_seed=np.int32(3))
  b = base.replace(pos_threshold=float(np.float32(0.25)), fov_deg=60.0,
                   refractory_us=100.0, noise_seed=3)
  assert a == b and type(a.pos_threshold) is float
  json.dumps(a.to_dict())  # NumPy scalars would not serialise
  with pytest.raises(ValueError, match="must be a number"):
    base.replace(fov_deg=np.bool_(True))


def test_8_histogram_refuses_fractional_window_edges():
  ev = make_events([10, 40, 49], [1, 2, 3], [1, 1, 1], [1, 0, 1])
  exact = histogram.stacked_histogram(ev, 4, 4, 0, 50)
  np.testing.assert_array_equal(
      histogram.stacked_histogram(ev, 4, 4, np.int64(0), 50.0), exact)
  with pytest.raises(ValueError,
                     match=r"t_end_us must be whole microseconds, got 49.5"):
    histogram.stacked_histogram(ev, 4, 4, 0, 49.5)


# ---------------------------------------------------------------------------
# The other readers name their files too.


def test_carla_and_rvt_and_converted_files_name_themselves(tmp_path):
  # A CARLA recording cut mid-record.
  rec = tmp_path / "rec"
  rec.mkdir()
  ev = make_events(np.arange(20) * 1000, np.arange(20), np.zeros(20),
                   np.ones(20))
  (rec / "dvs_base.bin").write_bytes(evio.encode_carla_dvs(ev)[:-5])
  carla_collect.write_label_file(rec / "labels_fov90.npz", [10_000_000],
                                 [([], [], [])])
  carla_collect.write_meta(rec, town=0, route=0, width=32, height=32,
                           configs=["base"], tick_s=0.005,
                           label_period_s=0.05, t_origin_ns=0)
  with pytest.raises(ValueError,
                     match=rf"^{rec / 'dvs_base.bin'}: 255 bytes .* partial "
                           "record at byte offset 247"):
    carla_collect.convert_recording(rec)
  # An RVT sequence whose HDF5 file was truncated.
  hist = np.zeros((2, 20, 8, 8), np.uint8)
  seq = rvt_format.write_rvt_sequence(
      tmp_path / "rvt" / "seq", hist, [50_000, 100_000], [1],
      [np.zeros(0, evio.BBOX_DTYPE)])
  (h5,) = seq.rglob("*.h5")
  h5.write_bytes(h5.read_bytes()[:200])
  with pytest.raises(ValueError,
                     match=rf"^{h5}: unreadable HDF5 file .*"
                           "preprocess_dataset.py"):
    rvt_format.RVTSequence(seq)
  # A converted Prophesee sequence that is not one.
  npz = tmp_path / "seq.npz"
  np.savez(npz, events=np.zeros(3))
  with pytest.raises(ValueError,
                     match=rf"^{npz}: not a readable converted sequence"):
    prophesee.read_sequence_npz(npz)


def test_new_data_and_eval_fields_are_validated():
  """train_sequences, build_workers and eval.split are checked up front."""
  from configs import joint
  from evdg.core import errors as errors_lib
  from evdg.training import config_check
  c = joint.get_config("smoke")
  config_check.validate(c)
  for field, value in (("data.train_sequences", "2-1"),
                       ("data.build_workers", 0), ("eval.split", "val")):
    bad = joint.get_config("smoke")
    section, key = field.split(".")
    bad[section][key] = value
    with pytest.raises(errors_lib.ConfigError, match=field.replace(".", r"\.")):
      config_check.validate(bad)


# ---------------------------------------------------------------------------
# 9: the newer commands' bad inputs: one line naming the flag or file.


@pytest.mark.parametrize("args,message", [
    (["--window_ms=nan"], "--window_ms=nan must be a positive number"),
    (["--window_ms=inf"], "--window_ms=inf must be a positive number"),
    (["--window_ms=-5"], "--window_ms=-5 must be a positive number"),
    (["--chunk_events=0"], "--chunk_events=0 must be >= 1"),
    (["--max_detections=-1"], "--max_detections=-1 must be >= 1"),
    (["--max_detections=0"], "--max_detections=0 must be >= 1"),
    (["--conf_threshold=-1"], "--conf_threshold=-1 must be a score in [0, 1]"),
    (["--score_threshold=2"], "--score_threshold=2 must be a score in [0, 1]"),
    (["--out=x.txt"], "--out=x.txt must end in .npy"),
])
def test_9_predict_refuses_bad_flags_in_one_line(tmp_path, capsys, args,
                                                 message):
  from evdg.cli import predict  # pylint: disable=g-import-not-at-top
  dat = tmp_path / "rec_td.dat"
  evio.write_dat(dat, make_events([1], [1], [1], [1]), width=8, height=8)
  with pytest.raises(SystemExit) as e:
    predict.main([f"--workdir={tmp_path}", f"--dat={dat}", *args])
  assert e.value.code == 2
  err = capsys.readouterr().err.strip().splitlines()
  assert err[-1] == f"python -m evdg.predict: error: {message}" or (
      err[-1].startswith(f"python -m evdg.predict: error: {message}")), err


def test_9_predict_refuses_a_directory_as_the_recording(tmp_path, capsys):
  from evdg.cli import predict  # pylint: disable=g-import-not-at-top
  with pytest.raises(SystemExit) as e:
    predict.main([f"--workdir={tmp_path}", f"--dat={tmp_path}"])
  assert e.value.code == 2
  assert "is a directory; give one recording file" in capsys.readouterr().err


def test_9_a_zero_byte_dat_is_refused(tmp_path):
  empty = tmp_path / "empty_td.dat"
  empty.write_bytes(b"")
  with pytest.raises(ValueError, match=rf"^{empty}: empty file \(0 bytes"):
    evio.DatFile(empty)
  with pytest.raises(ValueError) as e:
    evio.read_dat(empty)
  _user_error(e.value, "DataFileError")


def test_9_select_refuses_a_negative_cap():
  from evdg.applications import recording  # pylint: disable=g-import-not-at-top
  pred = {"det_scores": np.array([0.9, 0.5]),
          "det_boxes": np.zeros((2, 4)), "det_labels": np.zeros(2, int)}
  assert len(recording.select(pred, 0.0, 1)["det_scores"]) == 1
  with pytest.raises(ValueError, match="max_detections must be >= 1"):
    recording.select(pred, 0.0, -1)


@pytest.mark.parametrize("configs", ["nosuch", ""])
def test_9_evaluate_refuses_unknown_configs_in_one_line(smoke_workdir,
                                                        configs):
  """`evdg.evaluate --configs=nosuch` (or empty) on a trained workdir."""
  from evdg.cli import evaluate  # pylint: disable=g-import-not-at-top
  from tests import in_memory_data  # pylint: disable=g-import-not-at-top
  from tests.test_train import SMOKE_CONFIGS  # pylint: disable=g-import-not-at-top
  wd = smoke_workdir
  with pytest.raises(ValueError) as e:
    evaluate.evaluate_workdir(str(wd), "last", configs, "test",
                              log=lambda *_: 0,
                              data=in_memory_data.dataset(SMOKE_CONFIGS))
  _user_error(e.value, "ConfigError")
  assert str(e.value).startswith(f"--configs={configs!r}: "), str(e.value)


def test_9_compare_of_one_workdir_twice_is_one_line(tmp_path):
  wd = tmp_path / "run"
  wd.mkdir()
  (wd / "results.json").write_text(json.dumps(
      {"meta": {"name": "a"}, "per_config": {}, "test_sets": {}}))
  p = subprocess.run([sys.executable, "-m", "evdg.evaluate", "--compare",
                      str(wd), str(wd)], cwd=REPO, capture_output=True,
                     text=True, env=dict(os.environ, PYTHONPATH=str(REPO)),
                     timeout=120)
  assert p.returncode == 1, p.stderr[-2000:]
  assert p.stderr.strip().splitlines() == [
      f"error: workdirs with the same name cannot be compared: "
      f"{[str(wd), str(wd)]} (give each workdir once)"]


def test_9_the_overfit_check_has_a_workdir_of_its_own():
  from configs import overfit, static  # pylint: disable=g-import-not-at-top
  assert overfit.get_config().name == "rvt_overfit"
  assert static.get_config().name == "rvt_static"
  assert overfit.get_config("backbone=ssms,smoke").name == (
      "ssms_overfit_smoke")


@pytest.fixture(scope="module")
def smoke_workdir(tmp_path_factory) -> pathlib.Path:
  """A 1-step smoke run on in-memory data (its last checkpoint)."""
  tmp_path = tmp_path_factory.mktemp("smoke")
  from configs import joint  # pylint: disable=g-import-not-at-top
  from tests import in_memory_data  # pylint: disable=g-import-not-at-top
  from tests.test_train import SMOKE_CONFIGS  # pylint: disable=g-import-not-at-top
  c = joint.get_config("smoke")
  c.progress = False
  c.train.steps = 1
  c.train.eval_every = 0
  c.eval.at_end = False
  c.data.build_if_missing = False
  wd = tmp_path / "smoke"
  train.train_and_evaluate(c, str(wd), in_memory_data.dataset(SMOKE_CONFIGS))
  return wd
