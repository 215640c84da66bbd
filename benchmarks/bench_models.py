"""Benchmark: RVT / SSMS inference and training steps on CPU (float32).

Rows, each a median over repeats after a warm-up call, with the
compile time reported separately:
  inference   batch 1, one time step with the recurrent state carried,
              256x320x20 input, raw head outputs (no decoding, no NMS), for
              RVT-T/S/B and SSMS-S/B;
  train step  batch 2, L = 5, gradients through all 5 steps, YOLOX loss
              (SimOTA) on the last step with 3 boxes per frame, neck and
              head on the labelled (last) step only as in RVT,
              optax.chain(clip(1.0), adam(2e-4)); RVT-T at 128x160 and
              256x320, RVT-B at 256x320.
The PyTorch reference RVT (torch 2.13 CPU, oneDNN, 2 threads; measured on
REF_DATE, so a figure from another sitting) and the evdg targets (1.5x
faster than it) are printed next to each figure.

  ./run.sh bench models            # all rows
  ./run.sh bench models --quick    # RVT-T only, 2 repeats: checks it works
  ./run.sh bench models --json     # + one JSON line: infer_ms, train_ms,
                                   # torch_reference_date
  ./run.sh bench models --platform=gpu
"""

from __future__ import annotations

import json
import time

from absl import flags
import jax
import jax.numpy as jnp
import numpy as np
import optax

from benchmarks import timing
from evdg.core import boxes as boxes_lib
from evdg.core import command_line as cli
from evdg.models import presets
from evdg.training import losses
from evdg.training import runtime

# The PyTorch reference (uzh-rpg/RVT's YoloXDetector, torch 2.13 CPU,
# oneDNN, 2 threads, same shapes), measured on REF_DATE on the 2-core CPU
# machine, and evdg's targets (1.5x faster than it). The
# reference is a figure from another sitting: the column says so, and no
# speed-up is printed against it (rerun the reference beside evdg for
# ratios, see benchmarks/RESULTS.md).
REF_DATE = "2026-12-16"
INFER_REF = {"rvt_t": (37.7, 25), "rvt_s": (68.8, 46), "rvt_b": (105, 70),
             "ssms_s": (None, None), "ssms_b": (None, None)}
TRAIN_REF = {("rvt_t", 128, 160): (310, 207), ("rvt_t", 256, 320): (818, 545),
             ("rvt_b", 256, 320): (2147, 1430)}
NUM_CLASSES = 2


def _histograms(key, steps, batch, height, width):
  # Counts in {0..10}, as the stacked histogram delivers them.
  return jax.random.randint(key, (steps, batch, height, width, 20), 0,
                            11).astype(jnp.float32) * (
                                jax.random.uniform(key, (1, 1, height, width,
                                                         1)) < 0.1)


def _init(model, height, width, batch, steps):
  state = model.initial_state(batch, height, width)
  x = jnp.zeros((steps, batch, height, width, 20), jnp.float32)
  reset = jnp.ones((steps, batch), bool)
  variables = jax.jit(lambda k: model.init(k, x, state, reset))(
      jax.random.key(0))
  return variables, state


def bench_inference(name: str, repeats: int, height=256, width=320,
                    timer=timing.median_ms):
  """(median ms of one streaming inference step, compile seconds) of a
  preset; `timer` times the compiled step (`timing.median_ms`)."""
  model = presets.build(name, num_classes=NUM_CLASSES)
  variables, state = _init(model, height, width, 1, 1)
  x = _histograms(jax.random.key(1), 1, 1, height, width)
  reset = jnp.zeros((1, 1), bool)

  def step(variables, x, state, reset):
    return model.apply(variables, x, state, reset, train=False)

  t0 = time.perf_counter()
  compiled = jax.jit(step).lower(variables, x, state, reset).compile()
  compile_s = time.perf_counter() - t0
  carry = {"state": state}

  def run():
    raw, carry["state"] = compiled(variables, x, carry["state"], reset)
    return raw

  run()  # warm-up
  return timer(run, repeats), compile_s


def _targets(batch, height, width, rng, max_boxes=8):
  """Three random boxes per frame, padded to 8 (cx, cy, w, h, pixels)."""
  gt_boxes = np.zeros((batch, max_boxes, 4), np.float32)
  gt_labels = np.zeros((batch, max_boxes), np.int32)
  gt_valid = np.zeros((batch, max_boxes), bool)
  for f in range(batch):
    wh = rng.uniform(20, 60, (3, 2))
    xy = rng.uniform(0, 1, (3, 2)) * ([width, height] - wh)
    gt_boxes[f, :3] = boxes_lib.xywh_to_cxcywh(
        np.concatenate([xy, wh], -1).astype(np.float32))
    gt_labels[f, :3] = rng.integers(0, NUM_CLASSES, 3)
    gt_valid[f, :3] = True
  return gt_boxes, gt_labels, gt_valid


def bench_train(name: str, height: int, width: int, repeats: int,
                batch: int = 2, steps: int = 5, timer=timing.median_ms):
  """(median ms of one training step, compile seconds) of a preset; `timer`
  times the compiled step (`timing.median_ms`)."""
  model = presets.build(name, num_classes=NUM_CLASSES)
  variables, state0 = _init(model, height, width, batch, 1)
  grids, strides = (jnp.asarray(a) for a in model.anchor_grids(height,
                                                                width))
  gt = tuple(jnp.asarray(a) for a in _targets(batch, height, width,
                                              np.random.default_rng(0)))
  tx = optax.chain(optax.clip(1.0), optax.adam(2e-4))
  train = {"params": variables["params"],
           "batch_stats": variables["batch_stats"],
           "opt": tx.init(variables["params"]), "state": state0}
  x = _histograms(jax.random.key(2), steps, batch, height, width)
  reset = jnp.zeros((steps, batch), bool)

  def train_step(train, x, reset):
    def loss_fn(params):
      (raw, new_state), upd = model.apply(
          {"params": params, "batch_stats": train["batch_stats"]}, x,
          train["state"], reset, train=True, head_steps=(steps - 1,),
          mutable=["batch_stats"])
      out = losses.yolox_loss(raw[0], grids, strides, *gt)
      return out["loss"], (new_state, upd["batch_stats"])
    (loss, (new_state, bs)), grads = jax.value_and_grad(
        loss_fn, has_aux=True)(train["params"])
    updates, opt = tx.update(grads, train["opt"], train["params"])
    return {"params": optax.apply_updates(train["params"], updates),
            "batch_stats": bs, "opt": opt,
            # TBPTT: the state carries on, its gradient does not.
            "state": jax.lax.stop_gradient(new_state)}, loss

  t0 = time.perf_counter()
  # The trainer's XLA options (evdg.training.loop.jit_train_step).
  options = runtime.train_compiler_options(jax.default_backend())
  compiled = jax.jit(train_step, donate_argnums=(0,),
                     compiler_options=options or None).lower(
                         train, x, reset).compile()
  compile_s = time.perf_counter() - t0
  carry = {"train": train}

  def run():
    carry["train"], loss = compiled(carry["train"], x, reset)
    return loss

  loss = run()  # warm-up
  if not np.isfinite(float(loss)):
    raise RuntimeError(f"non-finite loss {loss} in {name} train step")
  return timer(run, repeats), compile_s


def _row(label, ms, compile_s, ref):
  ref_ms, target = ref
  extra = ""
  if ref_ms:
    ok = "ok" if ms <= target else "MISSED"
    extra = (f"  PyTorch ref ({REF_DATE}) {ref_ms:>6} ms  target <= "
             f"{target:>5} ms  {ok}")
  print(f"{label:<34} {ms:9.1f} ms  (compile {compile_s:5.1f} s){extra}",
        flush=True)


FLAGS = flags.FlagValues()
flags.DEFINE_bool("quick", False, "RVT-T rows only, 2 repeats (a smoke check)",
                  flag_values=FLAGS)
flags.DEFINE_integer("repeats", None, "timed repeats (default 7, 2 with "
                     "--quick)", flag_values=FLAGS)
flags.DEFINE_bool("json", False, "print one JSON object of all figures last",
                  flag_values=FLAGS)
flags.DEFINE_string("platform", None, "force a JAX platform (cpu, gpu)",
                    flag_values=FLAGS)


def main(argv=None):
  # Report real compile times, not persistent-cache loads.
  jax.config.update("jax_enable_compilation_cache", False)
  cli.parse(FLAGS, argv, prog="benchmarks/bench_models.py", doc=__doc__)
  args = FLAGS
  if args.platform:
    jax.config.update("jax_platforms", args.platform)
  repeats = args.repeats or (2 if args.quick else 7)
  print(f"jax {jax.__version__} on {jax.devices()[0].platform} "
        f"({jax.devices()[0].device_kind}), float32, median of {repeats} "
        f"after warm-up, allocator {runtime.active_allocator()}")
  infer = ["rvt_t"] if args.quick else list(INFER_REF)
  trains = ([("rvt_t", 128, 160)] if args.quick else list(TRAIN_REF))
  # The date of the PyTorch figures the printed targets come from: a
  # reference from another sitting, not a same-sitting comparison.
  out = {"infer_ms": {}, "train_ms": {}, "torch_reference_date": REF_DATE}
  for name in infer:
    ms, c = bench_inference(name, repeats)
    _row(f"inference {name} 256x320 b1", ms, c, INFER_REF[name])
    out["infer_ms"][name] = round(ms, 2)
  for name, h, w in trains:
    ms, c = bench_train(name, h, w, repeats)
    _row(f"train step {name} {h}x{w} b2 L5", ms, c, TRAIN_REF[(name, h, w)])
    out["train_ms"][f"{name}_{h}x{w}"] = round(ms, 1)
  if args.json:
    print(json.dumps(out))


if __name__ == "__main__":
  main()
