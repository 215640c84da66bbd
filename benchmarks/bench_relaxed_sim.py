"""Benchmark: the differentiable relaxation (`relaxed_sim`) against the
exact in-jit simulator (`sim_histogram.simulate_rows`).

One batch shaped like the `small` preset's training step: B = 4 rows x
3 windows of 5 frame pairs (50 ms windows, 10 ms frames), a 360x640 sensor
binned 4x4 to 90x160, 10 bins per polarity, clip 10 (configs/common.py's
data.n_bins / data.clip), each row its own setting (base, e1, e3 and an
asymmetric 0.3 / 0.6, 2 ms one). The frames are synthetic: a static
textured background with bright and dark discs and boxes (anti-aliased
edges) moving 2-6 pixels per frame, ~3 % of the pixels changing per
frame; the changes of all rows form one list per frame, padded as a
training batch is (`sim_histogram.change_bucket`, at least 2^16).

Rows printed (medians of --repeats rounds after a compiling call each;
a round times one call of every row in turn):
  exact forward             simulate_rows (setting from the log values)
  relaxed forward           relaxed_rows
  relaxed forward+backward  grad of sum(histograms * random weights)
                            w.r.t. the LogSetting
  straight-through fwd+bwd  the same through straight_through_rows
  shared v: reverse / forward mode
                            the gradient w.r.t. one setting v [3] for every
                            row (as the co-design trains it) by jax.grad and
                            by jax.jacfwd (three tangents)
and each one's ratio to the exact forward; then the relaxed / exact total
counts (the relaxation's count bias on this scene).

  ./run.sh bench relaxed_sim                      # ~1-2 min on a CPU
  ./run.sh bench relaxed_sim --repeats 3 --temperature 0.2
"""

from __future__ import annotations

import functools
import statistics
import time

from absl import flags
import jax
import jax.numpy as jnp
import numpy as np

from benchmarks import timing
from evdg.core import command_line as cli
from evdg.events import relaxed_sim as rs
from evdg.events import sim_histogram as sh

SETTINGS = ("base", "e1", "e3",
            {"name": "asym", "pos_threshold": 0.3, "neg_threshold": 0.6,
             "refractory_us": 2000.0, "fov_deg": 90.0})
SENSOR_H, SENSOR_W, SCALE = 360, 640, 4
P, WINDOW_US, FRAME_US = 5, 50_000, 10_000
N_BINS, CLIP = 10, 10

FLAGS = flags.FlagValues()
flags.DEFINE_integer("repeats", 5, "timed calls per row", flag_values=FLAGS)
flags.DEFINE_integer("batch", 4, "rows B", flag_values=FLAGS)
flags.DEFINE_integer("windows", 3, "windows per row", flag_values=FLAGS)
flags.DEFINE_float("temperature", 0.1, "relaxed_rows' temperature and "
                   "refractory_temperature", flag_values=FLAGS)
flags.DEFINE_integer("seed", 0, "seed of the scenes", flag_values=FLAGS)


def moving_shapes(n_frames: int, height: int, width: int, seed: int,
                  n_shapes: int = 14) -> np.ndarray:
  """uint8 [n_frames, height, width]: discs and boxes (gray 10-240, edges
  anti-aliased over ~1.5 px) moving 2-6 px per frame over a static
  textured background."""
  rng = np.random.default_rng(seed)
  yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
  background = (90 + 40 * np.sin(xx / 57.0) * np.cos(yy / 43.0)
                + rng.normal(0, 4, (height, width))).astype(np.float32)
  shapes = []
  for _ in range(n_shapes):
    speed = rng.uniform(2, 6)
    angle = rng.uniform(0, 2 * np.pi)
    shapes.append(dict(
        y=rng.uniform(0, height), x=rng.uniform(0, width),
        vy=speed * np.sin(angle), vx=speed * np.cos(angle),
        ry=rng.uniform(12, 40), rx=rng.uniform(12, 40),
        value=rng.choice([rng.uniform(10, 50), rng.uniform(170, 240)]),
        disc=bool(rng.integers(2))))
  out = np.empty((n_frames, height, width), np.uint8)
  for i in range(n_frames):
    f = background.copy()
    for s in shapes:
      cy, cx = s["y"] + s["vy"] * i, s["x"] + s["vx"] * i
      y0, y1 = int(max(cy - s["ry"] - 2, 0)), int(min(cy + s["ry"] + 3,
                                                      height))
      x0, x1 = int(max(cx - s["rx"] - 2, 0)), int(min(cx + s["rx"] + 3,
                                                      width))
      if y0 >= y1 or x0 >= x1:
        continue
      dy, dx = yy[y0:y1, x0:x1] - cy, xx[y0:y1, x0:x1] - cx
      if s["disc"]:
        d = (np.sqrt((dy / s["ry"]) ** 2 + (dx / s["rx"]) ** 2) - 1) * min(
            s["ry"], s["rx"])
      else:
        d = np.maximum(np.abs(dy) - s["ry"], np.abs(dx) - s["rx"])
      alpha = np.clip(0.5 - d / 1.5, 0, 1)
      f[y0:y1, x0:x1] = f[y0:y1, x0:x1] * (1 - alpha) + s["value"] * alpha
    out[i] = np.clip(np.rint(f), 0, 255).astype(np.uint8)
  return out


def main(argv=None):
  cli.parse(FLAGS, argv, prog="benchmarks/bench_relaxed_sim.py", doc=__doc__)
  a = FLAGS
  b, wn = a.batch, a.windows
  h, w = SENSOR_H // SCALE, SENSOR_W // SCALE
  print(f"jax {jax.__version__} on {jax.devices()[0].platform}; B x L = "
        f"{b} x {wn}, {P} frame pairs per window, sensor {SENSOR_H}x"
        f"{SENSOR_W} -> {h}x{w}, {N_BINS} bins, clip {CLIP}; temperature "
        f"{a.temperature:g}; medians of {a.repeats}", flush=True)
  rows = [moving_shapes(1 + wn * P, SENSOR_H, SENSOR_W, a.seed + r)
          for r in range(b)]
  idx, val, n = sh.batch_deltas(rows, sh.change_bucket)
  share = np.median(n) / b / rows[0][0].size
  print(f"changed pixels per frame: median {share:.1%} of each row's, "
        f"{int(n.max())} at most over the rows, list padded to "
        f"{idx.shape[1]}", flush=True)
  idx = jnp.asarray(idx.reshape(wn, P, -1))
  val = jnp.asarray(val.reshape(wn, P, -1))
  times = np.arange(1, wn * P + 1, dtype=np.int32) * FRAME_US
  times = jnp.asarray(np.stack([times.reshape(wn, P)] * b))
  table = jnp.asarray(sh.log_table())
  init = jax.jit(functools.partial(sh.init_state, height=h, width=w))
  states = jax.tree.map(lambda *x: jnp.stack(x),
                        *[init(jnp.asarray(r[0]), table) for r in rows])
  relaxed = rs.relaxed_state_from_exact(states)
  log = jax.tree.map(jnp.asarray, rs.log_setting(SETTINGS[r % len(SETTINGS)]
                                                  for r in range(b)))
  weights = jnp.asarray(np.random.default_rng(a.seed).uniform(
      size=(b, wn, 2 * N_BINS, h, w)).astype(np.float32))
  static = dict(sensor_width=SENSOR_W, window_us=WINDOW_US, scale=SCALE,
                n_bins=N_BINS, clip=CLIP)
  temps = dict(temperature=a.temperature,
               refractory_temperature=a.temperature)

  # The states, changes and weights are arguments (as in a training step),
  # not constants folded into the computations.
  data = (states, relaxed, idx, val, times, weights)

  def exact(log, data):
    states, _, idx, val, times, _ = data
    return sh.simulate_rows(states, idx, val, times, rs.exact_setting(log),
                            table, **static)[0]

  def relaxed_hist(log, data):
    _, relaxed, idx, val, times, _ = data
    return rs.relaxed_rows(relaxed, idx, val, times, log, table, **temps,
                           **static)[0]

  def straight(log, data):
    states, _, idx, val, times, _ = data
    return rs.straight_through_rows(states, idx, val, times, log, table,
                                    **temps, **static)[0]

  weighted = lambda fn: lambda log, data: jnp.sum(fn(log, data) * data[-1])

  def shared(v, data):
    # One setting v [3] for every row, as the co-design trains it.
    rows = log.log_pos.shape[0]
    return weighted(relaxed_hist)(
        rs.LogSetting(*(jnp.broadcast_to(v[i], (rows,)) for i in range(3))),
        data)

  v0 = jnp.stack([log.log_pos[0], log.log_neg[0], log.log_refractory_us[0]])
  cases = [("exact forward", jax.jit(exact)),
           ("relaxed forward", jax.jit(relaxed_hist)),
           ("relaxed forward+backward",
            jax.jit(jax.grad(weighted(relaxed_hist)))),
           ("straight-through fwd+bwd", jax.jit(jax.grad(weighted(straight)))),
           ("shared v: reverse mode", jax.jit(jax.grad(shared))),
           ("shared v: forward mode", jax.jit(jax.jacfwd(shared)))]
  args = {"shared v: reverse mode": v0, "shared v: forward mode": v0}
  results, compile_s = {}, {}
  for name, fn in cases:
    t0 = time.perf_counter()
    results[name] = jax.block_until_ready(fn(args.get(name, log), data))
    compile_s[name] = time.perf_counter() - t0
  # Rounds of one call of each, so that the machine's drift (other jobs)
  # reaches every case alike.
  times_ms = {name: [] for name, _ in cases}
  for _ in range(a.repeats):
    for name, fn in cases:
      x = args.get(name, log)
      times_ms[name].append(timing.median_ms(lambda fn=fn, x=x: fn(x, data),
                                             1))
  base = statistics.median(times_ms[cases[0][0]])
  for name, _ in cases:
    ms = statistics.median(times_ms[name])
    print(f"  {name:26s} {ms:9.1f} ms  x{ms / base:5.2f} of the exact "
          f"forward  (first call {compile_s[name]:.1f} s)", flush=True)
  he = np.asarray(results["exact forward"]).astype(np.float64)
  hr = np.asarray(results["relaxed forward"], np.float64)
  st = np.asarray(jax.jit(straight)(log, data))
  if not np.array_equal(st, he):
    raise AssertionError("straight-through forward != exact histograms")
  fwd, rev = (np.asarray(results[f"shared v: {m} mode"], np.float64)
              for m in ("forward", "reverse"))
  if not np.allclose(fwd, rev, rtol=1e-3, atol=1e-3 * np.abs(rev).max()):
    raise AssertionError(f"forward-mode gradient {fwd} != reverse {rev}")
  g = results["relaxed forward+backward"]
  print("relaxed / exact total count per row: "
        + ", ".join(f"{x:.3f}" for x in hr.sum((1, 2, 3, 4))
                    / np.maximum(he.sum((1, 2, 3, 4)), 1))
        + f" (exact totals {he.sum((1, 2, 3, 4)).astype(int).tolist()})")
  print("gradient of the weighted sum (rows): "
        + "; ".join(f"{f} " + " ".join(f"{v:.4g}" for v in np.asarray(x))
                    for f, x in zip(rs.LogSetting._fields, g)))


if __name__ == "__main__":
  main()
