"""Profile: where an RVT / SSMS inference step spends its time on CPU.

Times each piece of the backbone on its own (jitted, float32, batch 1, one
time step at 256x320, the input of `bench_models`' inference row) and reads
its FLOPs from XLA's cost analysis, so every row shows ms, GFLOP and the
achieved GFLOP/s:

  stage k / downsample   strided conv + LayerNorm
  stage k / window       window-partition MaxViT block (LN, MHSA, MLP)
  stage k / grid         grid-partition MaxViT block
  stage k / temporal     LSTM (RVT) or S5 (SSMS) step with the state
  inside one block       partition+unpartition, LN, attention core
                         (qkv -> softmax -> proj), MLP, exact GELU alone
  neck + head            the whole detector minus the backbone pieces

The sum of the pieces is compared with the whole jitted step (XLA fuses
across piece borders, so the sum is an upper bound of the shares).

  ./run.sh bench profile_models                 # rvt_t
  ./run.sh bench profile_models --model=rvt_b --repeats=9
  ./run.sh bench profile_models --train   # forward + backward, batch 2 x L 5
"""

from __future__ import annotations


from absl import flags
import jax
import jax.numpy as jnp

from benchmarks import timing
from evdg.core import command_line as cli
from evdg.models import attention
from evdg.models import backbone as backbone_lib
from evdg.models import presets


def _flops(compiled) -> float:
  cost = compiled.cost_analysis()
  if isinstance(cost, (list, tuple)):  # older JAX: one dict per computation
    cost = cost[0] if cost else {}
  return float((cost or {}).get("flops", 0.0))


def _sum_sq(out):
  return sum(jnp.sum(jnp.real(v * jnp.conj(v)))
             for v in jax.tree.leaves(out) if jnp.issubdtype(v.dtype,
                                                             jnp.inexact))


def time_module(module, *inputs, repeats: int, grad: str = ""):
  """(median ms, GFLOP) of `module.apply(params, *inputs)`, jitted.

  grad: "" (forward only), "params" (forward + backward to the parameters,
  as the first layer of a training step) or "all" (also to the first
  input, as every later layer).
  """
  params = jax.jit(module.init)(jax.random.key(0), *inputs)
  if not grad:
    fn = module.apply
  else:
    argnums = (0,) if grad == "params" else (0, 1)
    fn = jax.grad(lambda p, *a: _sum_sq(module.apply(p, *a)),
                  argnums=argnums)
  compiled = jax.jit(fn).lower(params, *inputs).compile()
  run = lambda: jax.block_until_ready(compiled(params, *inputs))
  run()
  return 1e3 * timing.median_seconds(run, repeats), _flops(compiled) / 1e9


def time_fn(fn, *inputs, repeats: int, grad: str = ""):
  """(median ms, GFLOP) of a plain jitted function (grad: "" or "all",
  the backward to the first input)."""
  if grad:
    fn = jax.grad(lambda *a, f=fn: _sum_sq(f(*a)))
  compiled = jax.jit(fn).lower(*inputs).compile()
  run = lambda: jax.block_until_ready(compiled(*inputs))
  run()
  return 1e3 * timing.median_seconds(run, repeats), _flops(compiled) / 1e9


class _AttentionCore(attention.nn.Module):
  """LN + MHSA on already-partitioned tokens [G, T, C]."""
  dim_head: int

  @attention.nn.compact
  def __call__(self, x):
    return attention.MultiHeadSelfAttention(self.dim_head)(x)


def profile(name: str, height: int, width: int, repeats: int,
            train: bool = False, batch: int = 1, steps: int = 1) -> list:
  """Rows (label, ms, GFLOP) for model preset `name` at height x width.

  train=False: inference pieces on batch x steps frames (the pieces see
  batch * steps frames, the temporal layer [steps, batch, ...]).
  train=True: forward + backward of every piece (to its parameters and
  input; the stage-1 downsample to its parameters only, its input being
  data), with the whole row a full value_and_grad of the detector's sum of
  squared head outputs.
  """
  g_first, g_rest = ("params", "all") if train else ("", "")
  frames = batch * steps
  cfg = presets.get(name, num_classes=2)
  bb = cfg.backbone
  dims = [bb.embed_dim * m for m in (1, 2, 4, 8)]
  psize = backbone_lib.partition_size(height, width, bb.partition_split)
  hws = backbone_lib.stage_hw(height, width, bb.partition_split)
  rows = []
  key = jax.random.key(1)
  c_in = bb.in_channels
  prev_hw = backbone_lib.padded_hw(height, width, bb.partition_split)
  for i, (dim, (h, w)) in enumerate(zip(dims, hws)):
    stride = 4 if i == 0 else 2
    x_in = jax.random.normal(key, (frames,) + prev_hw + (c_in,))
    x = jax.random.normal(key, (frames, h, w, dim))
    s = f"stage {i + 1} ({h}x{w}x{dim})"
    rows.append((f"{s} downsample", *time_module(
        backbone_lib.ConvDownsample(dim, stride), x_in, repeats=repeats,
        grad=g_first if i == 0 else g_rest)))
    for part in ("window", "grid"):
      rows.append((f"{s} {part}", *time_module(
          attention.PartitionAttentionBlock(part, psize, bb.dim_head,
                                            skip_first_norm=part == "window"),
          x, repeats=repeats, grad=g_rest)))
    layer = backbone_lib.make_temporal(bb.temporal, dim,
                                       s5_kwargs=dict(bb.s5))
    state = backbone_lib.temporal_initial_state(bb.temporal, batch, h, w,
                                                dim)
    rows.append((f"{s} temporal ({bb.temporal})", *time_module(
        layer, x.reshape((steps, batch) + x.shape[1:]), state,
        jnp.zeros((steps, batch), bool), repeats=repeats, grad=g_rest)))
    # Inside the grid block: what its parts cost alone.
    tokens = attention.grid_partition(x, psize)
    rows.append((f"{s}   grid partition+unpartition", *time_fn(
        lambda v: attention.grid_unpartition(
            attention.grid_partition(v, psize) * 1.0, psize, (h, w)), x,
        repeats=repeats, grad=g_rest)))
    rows.append((f"{s}   attention core {tuple(tokens.shape)}", *time_module(
        _AttentionCore(bb.dim_head), tokens, repeats=repeats, grad=g_rest)))
    rows.append((f"{s}   MLP", *time_module(attention.Mlp(4), tokens,
                                           repeats=repeats, grad=g_rest)))
    hidden = jax.random.normal(key, tokens.shape[:-1] + (4 * dim,))
    rows.append((f"{s}   exact GELU alone", *time_fn(
        attention.exact_gelu, hidden, repeats=repeats, grad=g_rest)))
    rows.append((f"{s}   tanh GELU alone (for comparison)", *time_fn(
        lambda v: jax.nn.gelu(v, approximate=True), hidden, repeats=repeats,
        grad=g_rest)))
    prev_hw, c_in = (h, w), dim

  model = presets.build(name, num_classes=2)
  state = model.initial_state(batch, height, width)
  x = jax.random.normal(key, (steps, batch, height, width, bb.in_channels))
  reset = jnp.zeros((steps, batch), bool)
  variables = jax.jit(lambda k: model.init(k, x, state, reset))(
      jax.random.key(0))
  if train:
    def step(v, x, s, r):
      def loss(params):
        out, _ = model.apply({**v, "params": params}, x, s, r, train=True,
                             head_steps=(steps - 1,),
                             mutable=["batch_stats"])
        return _sum_sq(out[0])
      return jax.value_and_grad(loss)(v["params"])
  else:
    step = lambda v, x, s, r: model.apply(v, x, s, r, train=False)
  compiled = jax.jit(step).lower(variables, x, state, reset).compile()
  run = lambda: jax.block_until_ready(compiled(variables, x, state, reset))
  run()
  total = (1e3 * timing.median_seconds(run, repeats),
           _flops(compiled) / 1e9)
  pieces = [r for r in rows if not r[0].split(")", 1)[1].startswith("   ")]
  bb_ms = sum(r[1] for r in pieces)
  bb_gf = sum(r[2] for r in pieces)
  rows.append(("neck + head (total - backbone pieces)",
               total[0] - bb_ms, total[1] - bb_gf))
  rows.append(("whole step (one jit)", *total))
  return rows


FLAGS = flags.FlagValues()
flags.DEFINE_enum("model", "rvt_t", list(presets.PRESETS), "model preset",
                  flag_values=FLAGS)
flags.DEFINE_integer("height", 256, "input height", flag_values=FLAGS)
flags.DEFINE_integer("width", 320, "input width", flag_values=FLAGS)
flags.DEFINE_integer("repeats", 7, "timed repeats", flag_values=FLAGS)
flags.DEFINE_bool("train", False, "forward + backward (bench_models' "
                  "train-step shape: batch 2, L 5)", flag_values=FLAGS)


def main(argv=None):
  jax.config.update("jax_enable_compilation_cache", False)
  cli.parse(FLAGS, argv, prog="benchmarks/bench_profile_models.py",
            doc=__doc__)
  args = FLAGS
  batch, steps = (2, 5) if args.train else (1, 1)
  mode = "forward + backward" if args.train else "inference"
  print(f"jax {jax.__version__} on {jax.devices()[0].platform}: {args.model} "
        f"{args.height}x{args.width}, {mode}, batch {batch} x L {steps}, "
        f"median of {args.repeats}")
  rows = profile(args.model, args.height, args.width, args.repeats,
                 train=args.train, batch=batch, steps=steps)
  total = rows[-1][1]
  print(f"{'piece':<58} {'ms':>8} {'share':>6} {'GFLOP':>7} {'GFLOP/s':>8}")
  for label, ms, gf in rows:
    rate = gf / (ms * 1e-3) if ms > 0 else float("nan")
    print(f"{label:<58} {ms:8.2f} {100 * ms / total:5.1f}% {gf:7.3f} "
          f"{rate:8.1f}", flush=True)


if __name__ == "__main__":
  main()
