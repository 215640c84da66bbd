"""Tests of the recurrent detector (tiny presets; few compiles)."""

import functools

import chex
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest

from evdg.models import detector as det
from evdg.models import presets
from evdg.models import summary

# Tiny programs: XLA's optimisation passes cost more than they save here
# (compile 3x faster; the same options as jax_disable_most_optimizations).
FAST = dict(compiler_options={"xla_backend_optimization_level": 0,
                              "xla_llvm_disable_expensive_passes": True})
jit = functools.partial(jax.jit, **FAST)

# A non-multiple of 32 (padded to 64 x 64 inside): A = 64 + 16 + 4 anchors.
H, W, B = 40, 60, 2
ANCHORS = 8 * 8 + 4 * 4 + 2 * 2


def _inputs(key, steps):
  return jax.random.randint(key, (steps, B, H, W, 20), 0, 11).astype(
      jnp.float32)


def _scan_config(name):
  # The time loops as lax.scan keep the programs' size independent of L, so
  # L = 10 compiles as fast as L = 1; lax.scan == Python loop is tested in
  # test_backbone.py (LSTM) and test_s5.py (S5).
  cfg = presets.get(name, num_classes=2)
  cfg.backbone.lstm_scan = True
  cfg.backbone.s5.scan = "sequential"
  return det.from_config(cfg)


@functools.lru_cache(maxsize=None)
def _setup(name):
  """Model, init, variables and a jitted eval-mode apply, per preset."""
  model = _scan_config(name)

  def init(key, x):
    state = model.initial_state(B, H, W)
    return model.init(key, x, state, jnp.ones(x.shape[:2], bool))

  def apply(variables, x, state, reset):
    return model.apply(variables, x, state, reset, train=False)

  # chex counts traces per function name: one counter per preset, at most
  # one trace per chunk length used below (5 and 10).
  apply.__name__ = f"apply_{name}"
  init = jit(init)
  apply = jit(chex.assert_max_traces(apply, n=2))
  # Init from the 5-step chunk: the same shapes as `apply` below, so the
  # compiled forward is shared and init adds little.
  variables = init(jax.random.key(0), _inputs(jax.random.key(1), 5))
  return model, init, variables, apply


@pytest.mark.parametrize("name", ["rvt_tiny", "ssms_tiny"])
def test_chunking_equals_one_pass(name):
  """L = 10 at once == two chunks of 5 with the state carried."""
  model, _, variables, apply = _setup(name)
  x = _inputs(jax.random.key(2), 10)
  # Sequence 1 starts fresh at t = 7, inside the second chunk.
  reset = jnp.zeros((10, B), bool).at[0].set(True).at[7, 1].set(True)
  s0 = model.initial_state(B, H, W)
  raw10, s10 = apply(variables, x, s0, reset)
  raw_a, s_a = apply(variables, x[:5], s0, reset[:5])
  raw_b, s_b = apply(variables, x[5:], s_a, reset[5:])
  assert raw10.shape == (10, B, ANCHORS, 5 + 2)
  np.testing.assert_allclose(raw10, jnp.concatenate([raw_a, raw_b]),
                             atol=1e-5, rtol=0)
  chex.assert_trees_all_close(s10, s_b, atol=1e-5, rtol=0)
  # The carried state matters: dropping it changes the second chunk's state
  # (S5's small initial steps make its effect on the outputs small).
  _, s_fresh = apply(variables, x[5:], s0, reset[5:])
  for a, b in zip(jax.tree.leaves(s_fresh), jax.tree.leaves(s_b)):
    assert np.abs(np.asarray(a - b)).max() > 1e-3 * np.abs(np.asarray(b)).max()


@pytest.mark.parametrize("name", ["rvt_tiny", "ssms_tiny"])
def test_reset_zeroes_state_and_single_trace(name):
  model, _, variables, apply = _setup(name)
  x = _inputs(jax.random.key(3), 5)
  s0 = model.initial_state(B, H, W)
  junk = jax.tree.map(lambda a: jnp.full_like(a, 3.0), s0)
  reset = jnp.zeros((5, B), bool).at[0].set(True)
  # Same shapes as the chunking test: no new trace (assert_max_traces).
  raw_junk, _ = apply(variables, x, junk, reset)
  raw_zero, _ = apply(variables, x, s0, reset)
  np.testing.assert_array_equal(raw_junk, raw_zero)


def test_initial_state_shapes():
  rvt = presets.build("rvt_t")
  s = rvt.initial_state(3, 240, 304)  # padded to 256 x 320
  for (h, c), (hh, ww), d in zip(s, [(64, 80), (32, 40), (16, 20), (8, 10)],
                                 (32, 64, 128, 256)):
    assert h.shape == c.shape == (3, hh, ww, d) and h.dtype == jnp.float32
  ssms = presets.build("ssms_s")
  s = ssms.initial_state(1, 256, 320)
  assert [x.shape for x in s] == [(1, 64, 80, 48), (1, 32, 40, 96),
                                  (1, 16, 20, 192), (1, 8, 10, 384)]
  assert all(x.dtype == jnp.complex64 for x in s)
  grids, strides = rvt.anchor_grids(240, 304)
  assert grids.shape == (1680, 2) and strides.shape == (1680,)


def test_determinism_and_seed():
  _, init, variables, _ = _setup("rvt_tiny")
  x = _inputs(jax.random.key(1), 5)
  again = init(jax.random.key(0), x)
  chex.assert_trees_all_equal(again, variables)
  other = init(jax.random.key(5), x)
  k0 = variables["params"]["backbone"]["stage1"]["downsample"]["conv"]
  k1 = other["params"]["backbone"]["stage1"]["downsample"]["conv"]
  assert not np.allclose(k0["kernel"], k1["kernel"])


def test_train_step_gradients_finite_and_batch_stats():
  """Gradients through all L steps; BatchNorm stats update in train mode.

  Runs the default (Python-unrolled) time loop, as the training step does.
  """
  _, _, variables, _ = _setup("rvt_tiny")
  model = presets.build("rvt_tiny", num_classes=2)
  x = _inputs(jax.random.key(4), 2)
  s0 = model.initial_state(B, H, W)
  reset = jnp.zeros((2, B), bool).at[0].set(True)

  @jit
  def loss_grad(params, batch_stats):
    def loss(p):
      # Neck and head on the last (labelled) step only, as in training.
      (raw, _), upd = model.apply(
          {"params": p, "batch_stats": batch_stats}, x, s0, reset,
          train=True, head_steps=(1,), mutable=["batch_stats"])
      assert raw.shape == (1, B, ANCHORS, 7)
      return jnp.mean(raw[0] ** 2), upd
    return jax.value_and_grad(loss, has_aux=True)(params)

  (value, upd), grads = loss_grad(variables["params"],
                                  variables["batch_stats"])
  assert np.isfinite(float(value))
  leaves = jax.tree.leaves(grads)
  assert all(np.isfinite(np.asarray(g)).all() for g in leaves)
  # The recurrent half of each LSTM kernel multiplies h_{t-1}, which is zero
  # at step 0 (reset): its gradient is nonzero only if the loss on the last
  # step reaches back through the state to step 0.
  for i in range(1, 5):
    temporal = grads["backbone"][f"stage{i}"]["temporal"]["kernel"]
    dim = temporal.shape[0] // 2
    assert np.abs(np.asarray(temporal[dim:])).max() > 0
  old = jax.tree.leaves(variables["batch_stats"])
  new = jax.tree.leaves(upd["batch_stats"])
  assert any(not np.allclose(a, b) for a, b in zip(old, new))


@pytest.mark.parametrize("name,want", [
    ("rvt_t", 4.41e6), ("rvt_s", 9.87e6), ("rvt_b", 18.54e6),
    ("ssms_s", 9.68e6), ("ssms_b", 18.19e6)])
def test_param_counts(name, want):
  """models.md §5 at 256 x 320 with 2 classes, via eval_shape."""
  model = presets.build(name, num_classes=2)
  n = det.param_count(det.abstract_variables(model, 256, 320))
  assert abs(n / want - 1) < 0.01, (name, n)


def test_param_counts_exact_one_class():
  for name, want in (("rvt_b", 18536082), ("ssms_b", 18191762)):
    model = presets.build(name, num_classes=1)
    assert det.param_count(det.abstract_variables(model, 256, 320)) == want


def test_presets_reject_unknown():
  with pytest.raises(ValueError, match="unknown model preset"):
    presets.get("rvt_xl")
  cfg = presets.get("rvt_t")
  cfg.backbone.temporal = "gru"
  with pytest.raises(ValueError, match="temporal"):
    det.from_config(cfg)


def test_summary_table_sums_to_total():
  s = summary.summarise("rvt_t", 240, 304, 2, depth=2)
  assert s["params"] == 4405141 and s["anchors"] == 1680
  assert sum(s["table"].values()) == s["params"]
  assert s["table"]["backbone/stage1"] == 65216


def test_head_steps_rejects_bad_steps():
  model, _, variables, _ = _setup("rvt_tiny")
  x = _inputs(jax.random.key(6), 5)
  s0 = model.initial_state(B, H, W)
  with pytest.raises(ValueError, match="head_steps"):
    model.apply(variables, x, s0, jnp.zeros((5, B), bool), head_steps=(5,))


def test_layer_scale_init_sets_every_gamma():
  """backbone.layer_scale_init is the initial value of all LayerScale gammas
  (RVT's 1e-5 by default); invalid values are refused when building."""
  cfg = presets.get("rvt_tiny", num_classes=1)
  assert cfg.backbone.layer_scale_init == 1e-5
  cfg.backbone.layer_scale_init = 0.1
  model = det.from_config(cfg)
  x = jnp.zeros((1, 1, 64, 64, 20), jnp.float32)
  params = jit(
      lambda: model.init(jax.random.key(0), x, model.initial_state(1, 64, 64),
                         jnp.ones((1, 1), bool)))()["params"]
  gammas = [v for p, v in jax.tree_util.tree_flatten_with_path(params)[0]
            if "ls1" in str(p) or "ls2" in str(p)]
  assert len(gammas) == 16  # 4 stages x 2 blocks x 2 branches
  assert all(np.all(np.asarray(g) == np.float32(0.1)) for g in gammas)
  for bad in (-1.0, float("nan")):
    cfg.backbone.layer_scale_init = bad
    with pytest.raises(ValueError, match="layer_scale_init"):
      det.from_config(cfg)


def test_fpn_stages_move_the_head_to_strides_4_8_16():
  """fpn.stages = (1, 2, 3) feeds backbone stages 1-3 to the neck: the head
  runs at strides 4 / 8 / 16, the anchors are those levels' cells (the
  grids `anchor_grids` gives, in the head's order) and the raw output has
  one row per anchor; the default is RVT's (2, 3, 4); anything but three
  consecutive stages is refused when building."""
  cfg = presets.get("rvt_tiny", num_classes=2)
  assert tuple(cfg.fpn.stages) == (2, 3, 4)
  assert det.from_config(cfg).head_strides == (8, 16, 32)
  cfg.fpn.stages = (1, 2, 3)
  model = det.from_config(cfg)
  assert model.head_strides == (4, 8, 16)
  grids, strides = model.anchor_grids(H, W)
  # Padded to 64 x 64: 16 x 16 + 8 x 8 + 4 x 4 cells.
  assert grids.shape == (16 * 16 + 8 * 8 + 4 * 4, 2)
  np.testing.assert_array_equal(np.unique(strides), [4, 8, 16])
  assert np.sum(strides == 4) == 256
  x = _inputs(jax.random.key(3), 1)
  s0 = model.initial_state(B, H, W)
  raw, _ = jax.eval_shape(
      lambda: model.init_with_output(jax.random.key(0), x, s0,
                                     jnp.ones((1, B), bool))[0])
  assert raw.shape == (1, B, grids.shape[0], 5 + 2)
  for bad in ((1, 2), (2, 3, 5), (0, 1, 2), (1, 3, 4), (2, 4, 3)):
    cfg.fpn.stages = bad
    with pytest.raises(ValueError, match="fpn.stages"):
      det.from_config(cfg)


def test_head_hidden_sets_the_head_width():
  """head.hidden sets the YOLOX head's hidden channels (every stem and
  branch convolution); 0 keeps RVT's rule, 256 * C4 / 1024 (the tiny
  model's C4 = 64 gives 16); negative or non-int values are refused."""
  cfg = presets.get("rvt_tiny", num_classes=2)
  assert cfg.head.hidden == 0
  x = _inputs(jax.random.key(3), 1)

  def head_widths(cfg):
    model = det.from_config(cfg)
    s0 = model.initial_state(B, H, W)
    shapes = jax.eval_shape(lambda: model.init(
        jax.random.key(0), x, s0, jnp.ones((1, B), bool)))["params"]["head"]
    return {name: leaf["bn"]["scale"].shape[-1] for name, leaf in shapes.items()
            if name.startswith(("stems_", "cls_convs_", "reg_convs_"))}

  widths = head_widths(cfg)
  assert len(widths) == 3 * 5 and set(widths.values()) == {16}
  cfg.head.hidden = 40
  widths = head_widths(cfg)
  assert len(widths) == 15 and set(widths.values()) == {40}
  for bad in (-1, 2.5, True):
    cfg.head = ml_collections.ConfigDict({"hidden": bad})
    with pytest.raises(ValueError, match="head.hidden"):
      det.from_config(cfg)


# 3.5 min on 2 cores from a cold cache (two compiles of the default model's
# whole training step), the slowest test of the suite; each formulation is
# also checked alone in the default run (test_yolox: PointwiseConv ==
# nn.Conv; test_backbone: split_gates; test_histogram: NHWC batches;
# test_runtime: the compiler options). Run with ./run.sh test-slow.
@pytest.mark.slow
def test_fast_formulations_keep_the_first_step_numbers(monkeypatch):
  """The training step's speed formulations change no parameter and move
  the loss and its gradients only by float32 rounding: 1x1 convolutions
  as matrix products (pafpn.POINTWISE_AS_DOT), the LSTM gates split with
  a concatenating gradient (lstm.SPLIT_GATES) and the CPU compiler options
  of the training step (runtime.train_compiler_options), against nn.Conv,
  sliced gates and XLA's defaults. The default CPU model (E = 16) on a
  64 x 96 input, L = 2 (RVT runs the head on every training step), the
  YOLOX loss against a few boxes."""
  from configs import joint  # pylint: disable=g-import-not-at-top
  from evdg.models import lstm  # pylint: disable=g-import-not-at-top
  from evdg.models import pafpn  # pylint: disable=g-import-not-at-top
  from evdg.training import losses  # pylint: disable=g-import-not-at-top
  from evdg.training import runtime  # pylint: disable=g-import-not-at-top

  h, w, b, steps = 64, 96, 2, 2
  model = det.from_config(joint.get_config("").model)  # the default run's
  x = jax.random.randint(jax.random.key(5), (steps, b, h, w, 20), 0,
                         11).astype(jnp.float32)
  s0 = model.initial_state(b, h, w)
  reset = jnp.zeros((steps, b), bool).at[0].set(True)
  grids, strides = model.anchor_grids(h, w)
  gt = jnp.tile(jnp.array([[[20.0, 30.0, 16.0, 12.0], [60.0, 20.0, 24.0,
                                                       20.0]]]),
                (steps * b, 1, 1))
  labels = jnp.zeros((steps * b, 2), jnp.int32)
  valid = jnp.ones((steps * b, 2), bool)

  def run(fast):
    monkeypatch.setattr(pafpn, "POINTWISE_AS_DOT", fast)
    monkeypatch.setattr(lstm, "SPLIT_GATES", fast)
    variables = jax.jit(model.init)(jax.random.key(0), x, s0, reset)

    def loss(p):
      (raw, _), _ = model.apply(
          {"params": p, "batch_stats": variables["batch_stats"]}, x, s0,
          reset, train=True, mutable=["batch_stats"])
      terms = losses.yolox_loss(raw.reshape((-1,) + raw.shape[2:]), grids,
                                strides, gt, labels, valid)
      return terms["loss"], terms

    options = runtime.train_compiler_options("cpu") if fast else {}
    f = jax.jit(jax.value_and_grad(loss, has_aux=True),
                compiler_options=options or None)
    (_, terms), grads = f(variables["params"])
    return jax.device_get((variables, terms, grads))

  (v_new, t_new, g_new), (v_old, t_old, g_old) = run(True), run(False)
  # The same parameters: names, shapes and initial values.
  chex.assert_trees_all_equal(v_new, v_old)
  assert t_old["num_fg"] > 0
  for k in ("loss", "iou_loss", "conf_loss", "cls_loss", "num_fg"):
    np.testing.assert_allclose(t_new[k], t_old[k], rtol=1e-5, err_msg=k)
  # Per leaf, the largest difference relative to the leaf's largest
  # gradient. The float32 floor: the old formulation compiled at XLA
  # optimisation level 0 differs from itself at the default level by up to
  # 2.6e-5, without YNNPACK by 7.3e-5; the fast one by 2-5e-5. A wrong
  # formula gives O(1).
  flat_new = jax.tree_util.tree_flatten_with_path(g_new)[0]
  worst = max(
      (float(np.abs(a - b_).max() / (np.abs(b_).max() + 1e-30)),
       jax.tree_util.keystr(path))
      for (path, a), b_ in zip(flat_new, jax.tree.leaves(g_old)))
  assert worst[0] < 1e-4, worst
