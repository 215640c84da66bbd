"""Benchmark: stacked histograms inside jit vs NumPy, same run.

2 M events into (20, H, W) at 240x304 and 720x1280 (10 bins, clip 10, one
50 ms window). JAX inputs are device-resident and the compile is timed
separately; figures are medians over repeats. Baselines, timed in the same
run on the same events:
  numpy full      the whole histogram in NumPy (integer binning, flat index,
                  np.bincount, clip), the same work the JAX function does;
  numpy bincount  `np.bincount` of a precomputed flat index only (the
                  usual NumPy reference).
Every JAX variant is checked to be identical to the NumPy result.

Targets: >= 150 M events/s inside jit, >= 3x np.bincount.

  ./run.sh bench histogram            # full run
  ./run.sh bench histogram --quick    # a short check that it works
"""

from __future__ import annotations

import time

from absl import flags
import jax
import jax.numpy as jnp
import numpy as np

from benchmarks import timing
from evdg.core import command_line as cli
from evdg.events import histogram

N_BINS, CLIP, SPAN_US = 10, 10, 50_000



def _events(n, height, width, seed=0):
  rng = np.random.default_rng(seed)
  t_us = np.sort(rng.integers(0, SPAN_US, n))
  return {
      "t_us": t_us,
      "t": t_us.astype(np.int32),  # whole us from the window start
      "x": rng.integers(0, width, n).astype(np.uint16),
      "y": rng.integers(0, height, n).astype(np.uint16),
      "p": rng.integers(0, 2, n).astype(np.uint8),
  }


def _numpy_flat_index(ev, height, width):
  b = ev["t_us"] * N_BINS // SPAN_US
  return ((ev["p"].astype(np.int64) * N_BINS + b) * height
          + ev["y"]) * width + ev["x"]


def _numpy_full(ev, height, width):
  size = 2 * N_BINS * height * width
  counts = np.bincount(_numpy_flat_index(ev, height, width), minlength=size)
  return np.minimum(counts, CLIP).astype(np.uint8).reshape(
      2 * N_BINS, height, width)


def _variant_fns(height, width):
  """Alternative exact formulations, kept for comparison."""
  size = 2 * N_BINS * height * width

  def flat_index(t, x, y, p):
    b = jnp.clip(jnp.floor(t.astype(jnp.float32) * (N_BINS / SPAN_US)), 0,
                 N_BINS - 1)
    return ((p.astype(jnp.int32) * N_BINS + b.astype(jnp.int32)) * height
            + y.astype(jnp.int32)) * width + x.astype(jnp.int32)

  def float_acc(t, x, y, p, valid):
    idx = jnp.where(valid, flat_index(t, x, y, p), size)
    c = jnp.zeros((size,), jnp.float32).at[idx].add(1.0, mode="drop")
    return jnp.minimum(c, CLIP).astype(jnp.uint8)

  def segment_sum(t, x, y, p, valid):
    idx = jnp.where(valid, flat_index(t, x, y, p), size)
    c = jax.ops.segment_sum(valid.astype(jnp.int32), idx, num_segments=size)
    return jnp.minimum(c, CLIP).astype(jnp.uint8)

  # Bins from a float reciprocal (what XLA makes of `/ span`): not exact on
  # bin edges in general, shown only to price the exact correction.
  return {"float32 scatter-add, float bins": float_acc,
          "segment_sum, float bins": segment_sum}


def run(n_events: int, shapes, repeats: int) -> None:
  print(f"jax {jax.__version__} on {jax.devices()[0].platform}, "
        f"{n_events:,} events, {2 * N_BINS} channels, clip {CLIP}, "
        f"median of {repeats}")
  for height, width in shapes:
    ev = _events(n_events, height, width)
    ref = _numpy_full(ev, height, width)
    flat = _numpy_flat_index(ev, height, width)
    size = ref.size
    t_np_full = timing.median_seconds(
        lambda: _numpy_full(ev, height, width), repeats)
    t_np_bc = timing.median_seconds(
        lambda: np.bincount(flat, minlength=size), repeats)

    dev = {k: jax.device_put(ev[k]) for k in ("t", "x", "y", "p")}
    dev["valid"] = jax.device_put(np.ones(n_events, bool))
    span = jax.device_put(np.int32(SPAN_US))
    fns = {}
    for binning, acc in (("window", "saturate"), ("rvt", "saturate"),
                         ("window", "int32"), ("rvt", "int32")):
      fns[f"stacked_histogram_jax[{acc},{binning}]"] = (
          jax.jit(lambda t, x, y, p, v, s, b=binning, a=acc:
                  histogram.stacked_histogram_jax(
                      t, x, y, p, v, s, height=height, width=width,
                      n_bins=N_BINS, clip=CLIP, binning=b, accumulate=a)),
          True)
    for name, fn in _variant_fns(height, width).items():
      fns[name] = (jax.jit(fn), False)

    print(f"\n{height}x{width}:")
    print(f"  numpy full          {t_np_full * 1e3:8.2f} ms "
          f"{n_events / t_np_full / 1e6:8.1f} M ev/s")
    print(f"  numpy bincount only {t_np_bc * 1e3:8.2f} ms "
          f"{n_events / t_np_bc / 1e6:8.1f} M ev/s")
    for name, (fn, takes_span) in fns.items():
      args = [dev[k] for k in ("t", "x", "y", "p", "valid")]
      if takes_span:
        args.append(span)
      t0 = time.perf_counter()
      out = fn(*args).block_until_ready()
      compile_s = time.perf_counter() - t0
      exact = np.array_equal(np.asarray(out).reshape(ref.shape), ref)
      if name.endswith("rvt]"):
        # Different normalisation: compare against the RVT rule instead.
        t0_, t1_ = ev["t_us"].min(), ev["t_us"].max()
        b = np.minimum((ev["t_us"] - t0_) * N_BINS // max(t1_ - t0_, 1),
                       N_BINS - 1)
        idx = ((ev["p"].astype(np.int64) * N_BINS + b) * height
               + ev["y"]) * width + ev["x"]
        ref_rvt = np.minimum(np.bincount(idx, minlength=size), CLIP)
        exact = np.array_equal(np.asarray(out).ravel(), ref_rvt)
      dt = timing.median_seconds(lambda: fn(*args).block_until_ready(), repeats)
      print(f"  {name:38s} {dt * 1e3:8.2f} ms "
            f"{n_events / dt / 1e6:8.1f} M ev/s  "
            f"x{t_np_bc / dt:5.2f} vs bincount  x{t_np_full / dt:5.2f} vs "
            f"numpy full  (compile {compile_s:.2f} s, "
            f"{'identical' if exact else 'DIFFERENT'})")


FLAGS = flags.FlagValues()
flags.DEFINE_bool("quick", False,
                  "fewer events and repeats, only check it works",
                  flag_values=FLAGS)
flags.DEFINE_integer("events", 2_000_000, "events per histogram",
                     flag_values=FLAGS)
flags.DEFINE_integer("repeats", 20, "timed repeats", flag_values=FLAGS)


def main(argv=None):
  cli.parse(FLAGS, argv, prog="benchmarks/bench_histogram.py", doc=__doc__)
  args = FLAGS
  if args.quick:
    run(200_000, [(240, 304)], 3)
  else:
    run(args.events, [(240, 304), (720, 1280)], args.repeats)


if __name__ == "__main__":
  main()
