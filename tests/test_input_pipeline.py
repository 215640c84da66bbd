"""Tests for the [B, L] mixture sampler and the collate step."""

import collections
import time

import numpy as np
import pytest

from data_pipeline import schema
from evdg.data import input_pipeline as ip
from evdg.events.types import make_events


def _frames(config, seq, n, rng, height=16, width=20):
  out = []
  for i in range(n):
    k = int(rng.integers(0, 50))
    t = np.sort(rng.integers(i * 50_000, (i + 1) * 50_000, k))
    ev = make_events(t, rng.integers(0, width, k), rng.integers(0, height, k),
                     rng.integers(0, 2, k))
    m = int(rng.integers(0, 3))
    out.append(schema.make_example(
        events=ev, boxes=rng.uniform(1, 8, (m, 4)), labels=np.zeros(m),
        config=config, town=0, route=0, sequence_id=seq, frame_index=i,
        t_start_us=i * 50_000, t_end_us=(i + 1) * 50_000, height=height,
        width=width))
  return out


@pytest.fixture
def source():
  rng = np.random.default_rng(0)
  ex = []
  for c in ("base", "e1", "e3"):
    for s, n in (("a", 7), ("b", 12), ("c", 3)):
      ex += _frames(c, f"{c}/{s}", n, rng)
  return ip.InMemorySource(ex)


def test_mixture_frequencies_follow_weights(source):
  smp = ip.MixtureSampler(source, ["base", "e1", "e3"], [0.6, 0.3, 0.1],
                          batch_size=8, seq_len=4, mode="random", seed=1)
  counts = collections.Counter(
      s.config for _ in range(500) for s in smp.next_slots())
  freq = np.array([counts[n] for n in ("base", "e1", "e3")]) / 4000
  np.testing.assert_allclose(freq, [0.6, 0.3, 0.1], atol=0.025)


def test_random_rows_are_valid_chunks(source):
  smp = ip.MixtureSampler(source, ["base"], [1.0], batch_size=4, seq_len=4,
                          mode="random")
  for _ in range(50):
    for s in smp.next_slots():
      assert s.reset and s.sequence_id != "base/c"  # 3 frames < L
      assert 0 <= s.start <= source.num_frames(s.config, s.sequence_id) - 4


def test_stream_rows_walk_sequences(source):
  smp = ip.MixtureSampler(source, ["e1"], [1.0], batch_size=2, seq_len=3,
                          mode="stream", seed=3)
  history = [smp.next_slots()[0] for _ in range(12)]
  for prev, cur in zip(history, history[1:]):
    if not cur.reset:
      assert (cur.sequence_id, cur.start) == (prev.sequence_id,
                                              prev.start + 3)
    else:
      assert cur.start == 0
  assert any(not s.reset for s in history)


def test_mixed_layout_and_resume(source):
  a = ip.MixtureSampler(source, ["base", "e1"], [1, 1], batch_size=5,
                        seq_len=3, mode="mixed", seed=7)
  # RVT: B - min(round(B/2), B-1); Python rounds 2.5 to 2, so 5 - 2.
  assert a.n_stream == 3
  for _ in range(4):
    a.next_slots()
  saved = a.state()
  expect = [a.next_slots() for _ in range(6)]
  b = ip.MixtureSampler(source, ["base", "e1"], [1, 1], batch_size=5,
                        seq_len=3, mode="mixed", seed=7)
  b.restore(saved)
  assert [b.next_slots() for _ in range(6)] == expect


def test_collate_shapes_and_padding(source):
  smp = ip.MixtureSampler(source, ["base", "e3"], [1, 1], batch_size=3,
                          seq_len=4, mode="random")
  it = ip.BatchIterator(source, smp, max_boxes=2, min_events=16)
  slots, batch = next(it)
  ev = batch["events"]
  n = ev["t"].shape[-1]
  assert n >= 16 and n & (n - 1) == 0
  assert batch["boxes"].shape == (3, 4, 2, 4) and batch["reset"].all()
  f = source.frame(slots[1].config, slots[1].sequence_id, slots[1].start + 2)
  k = f["events"].shape[0]
  assert ev["valid"][1, 2].sum() == k
  np.testing.assert_array_equal(ev["x"][1, 2, :k], f["events"]["x"])
  # Whole microseconds from the window start, exactly.
  np.testing.assert_array_equal(ev["t"][1, 2, :k],
                                f["events"]["t"] - f["t_start_us"])
  assert ev["t"].dtype == np.int32
  assert np.all((ev["t"][1, 2, :k] >= 0)
                & (ev["t"][1, 2, :k] < batch["window_us"][1, 2]))
  assert batch["window_us"][1, 2] == 50_000


def test_collate_caps_boxes_and_events():
  rng = np.random.default_rng(0)
  f = _frames("base", "s", 1, rng)[0]
  f = dict(f, boxes=np.array([[0, 0, 1, 1], [0, 0, 5, 5], [0, 0, 3, 3]],
                             np.float32), labels=np.zeros(3, np.int32))
  out = ip.collate([[f]], max_boxes=2, config_index={"base": 0}, min_events=8)
  np.testing.assert_array_equal(out["boxes"][0, 0, :, 2], [5, 3])
  big = dict(f, events=make_events(np.arange(40), np.zeros(40), np.zeros(40),
                                   np.zeros(40)))
  with pytest.raises(ValueError, match="max_events"):
    ip.collate([[big]], 2, {"base": 0}, min_events=8, max_events=32)


def test_collate_stacks_given_histograms_as_stored():
  rng = np.random.default_rng(1)
  f = _frames("base", "s", 2, rng)
  given = [{k: v for k, v in x.items() if k != "events"} |
           {"histogram": rng.integers(0, 255, (4, 6, 8)).astype(np.uint8)}
           for x in f]
  out = ip.collate([given], max_boxes=2, config_index={"base": 0})
  assert "events" not in out and out["histograms"].dtype == np.uint8
  np.testing.assert_array_equal(out["histograms"][0],
                                [g["histogram"] for g in given])
  np.testing.assert_array_equal(out["window_us"], 50_000)
  with pytest.raises(ValueError, match="mixes examples with events"):
    ip.collate([[f[0], given[1]]], 2, {"base": 0})


def test_bad_source_and_mode(source):
  with pytest.raises(ValueError, match="no sequence with >= 20 frames"):
    ip.MixtureSampler(source, ["base"], [1], 2, 20)
  with pytest.raises(ValueError, match="unknown sampling mode"):
    ip.MixtureSampler(source, ["base"], [1], 2, 2, mode="bogus")


def _iterator(source, seed=7):
  smp = ip.MixtureSampler(source, ["base", "e1"], [1, 1], batch_size=3,
                          seq_len=3, mode="mixed", seed=seed)
  return ip.BatchIterator(source, smp, max_boxes=2, min_events=16)


def test_prefetcher_gives_the_iterators_batches_and_the_consumed_state(
    source):
  """The batches made in the thread are the plain iterator's, and the
  state to checkpoint is the one after the batches taken, not the
  producer's (which runs up to depth + 1 batches ahead): a sampler
  restored from it continues with the next batch the loop would get."""
  plain = _iterator(source)
  want = [next(plain) for _ in range(6)]
  ahead = ip.Prefetcher(_iterator(source), depth=2)
  try:
    got = [next(ahead) for _ in range(3)]
    saved = ahead.consumed_state()
    time.sleep(0.2)  # the producer fills its queue meanwhile
    assert ahead.batches.sampler.state()["step"] > saved["step"] == 3
    for (s1, b1), (s2, b2) in zip(got, want):
      assert s1 == s2
      np.testing.assert_array_equal(b1["events"]["t"], b2["events"]["t"])
      np.testing.assert_array_equal(b1["boxes"], b2["boxes"])
  finally:
    ahead.close()
  resumed = _iterator(source)
  resumed.sampler.restore(saved)
  assert [next(resumed)[0] for _ in range(3)] == [s for s, _ in want[3:]]


def test_prefetcher_raises_the_producers_error_at_its_batch(source):
  class Failing:
    sampler = _iterator(source).sampler

    def __init__(self):
      self.n = 0

    def __next__(self):
      self.n += 1
      if self.n == 3:
        raise OSError("disk gone")
      self.sampler.next_slots()
      return [], {"n": self.n}

  ahead = ip.Prefetcher(Failing(), depth=1)
  try:
    assert [next(ahead)[1]["n"] for _ in range(2)] == [1, 2]
    with pytest.raises(OSError, match="disk gone"):
      next(ahead)
  finally:
    ahead.close()
  with pytest.raises(ValueError, match="depth must be >= 1"):
    ip.Prefetcher(_iterator(source), depth=0)
