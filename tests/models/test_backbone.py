"""Tests of the per-pixel LSTM and the recurrent backbone."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from evdg.models import backbone as bb
from evdg.models import lstm

_FAST = {"xla_backend_optimization_level": 0,
         "xla_llvm_disable_expensive_passes": True}


def _jit(fn):
  """jax.jit for tiny test programs (cheap compile, not optimised)."""
  return jax.jit(fn, compiler_options=_FAST)


def _np_lstm(x, h, c, reset, kernel, bias):
  """Float64 NumPy LSTM on [x, h] with gate order f, i, o, g."""
  sig = lambda v: 1.0 / (1.0 + np.exp(-v))
  x, h, c, kernel, bias = (np.asarray(a, np.float64)
                           for a in (x, h, c, kernel, bias))
  dim = h.shape[-1]
  ys = []
  for t in range(x.shape[0]):
    keep = ~np.asarray(reset[t])[:, None, None, None]
    h, c = h * keep, c * keep
    z = np.concatenate([x[t], h], -1) @ kernel + bias
    f, i, o = (sig(z[..., k * dim:(k + 1) * dim]) for k in range(3))
    g = np.tanh(z[..., 3 * dim:])
    c = f * c + i * g
    h = o * np.tanh(c)
    ys.append(h)
  return np.stack(ys), h, c


def test_lstm_matches_reference_and_scan():
  l, b, hh, ww, c = 4, 2, 3, 2, 5
  k = jax.random.split(jax.random.key(0), 3)
  x = jax.random.normal(k[0], (l, b, hh, ww, c))
  state = tuple(jax.random.normal(kk, (b, hh, ww, c)) for kk in k[1:])
  reset = jnp.array([[False, True], [False, False], [True, False],
                     [False, False]])
  layer = lstm.ConvLSTM1x1(c)
  params = _jit(layer.init)(jax.random.key(1), x, state, reset)
  assert params["params"]["kernel"].shape == (2 * c, 4 * c)
  y, (h, cc) = _jit(layer.apply)(params, x, state, reset)
  want_y, want_h, want_c = _np_lstm(x, *state, reset,
                                    params["params"]["kernel"],
                                    params["params"]["bias"])
  np.testing.assert_allclose(y, want_y, atol=1e-5)
  np.testing.assert_allclose(h, want_h, atol=1e-5)
  np.testing.assert_allclose(cc, want_c, atol=1e-5)
  y2, s2 = _jit(lstm.ConvLSTM1x1(c, use_scan=True).apply)(params, x, state,
                                                         reset)
  np.testing.assert_allclose(y2, y, atol=1e-6)
  np.testing.assert_allclose(s2[1], cc, atol=1e-6)


def test_lstm_reset_zeroes_state():
  l, b, c = 3, 2, 4
  x = jax.random.normal(jax.random.key(0), (l, b, 2, 2, c))
  junk = tuple(jnp.full((b, 2, 2, c), 7.0) for _ in range(2))
  zero = lstm.lstm_initial_state(b, 2, 2, c)
  layer = lstm.ConvLSTM1x1(c)
  params = _jit(layer.init)(jax.random.key(1), x, zero,
                            jnp.zeros((l, b), bool))
  apply = _jit(layer.apply)
  reset = jnp.zeros((l, b), bool).at[0].set(True)
  y_reset, _ = apply(params, x, junk, reset)
  y_zero, _ = apply(params, x, zero, jnp.zeros((l, b), bool))
  np.testing.assert_array_equal(y_reset, y_zero)
  # Without the reset the junk state changes the output.
  y_junk, _ = apply(params, x, junk, jnp.zeros((l, b), bool))
  assert np.abs(np.asarray(y_junk - y_zero)).max() > 1e-3


def test_lstm_rejects_bad_shapes():
  layer = lstm.ConvLSTM1x1(4)
  s = lstm.lstm_initial_state(1, 2, 2, 4)
  with pytest.raises(ValueError, match="expects"):
    layer.init(jax.random.key(0), jnp.zeros((2, 1, 2, 2, 3)), s,
               jnp.zeros((2, 1), bool))
  with pytest.raises(ValueError, match="reset"):
    layer.init(jax.random.key(0), jnp.zeros((2, 1, 2, 2, 4)), s,
               jnp.zeros((2,), bool))


@pytest.mark.parametrize("hw,split,want_pad,want_part", [
    ((240, 304), 1, (256, 320), (8, 10)),
    ((360, 640), 2, (384, 640), (6, 10)),
    ((720, 1280), 2, (768, 1280), (12, 20)),
    ((64, 64), 1, (64, 64), (2, 2)),
])
def test_padding_and_partition_size(hw, split, want_pad, want_part):
  assert bb.padded_hw(*hw, split) == want_pad
  assert bb.partition_size(*hw, split) == want_part
  with pytest.raises(ValueError):
    bb.padded_hw(0, 10)


def _tiny(**kw):
  return bb.RecurrentBackbone(embed_dim=8, dim_head=8, in_channels=4, **kw)


def _abstract_run(model, hw, steps=2, batch=1, channels=4):
  """Shapes of init + apply via eval_shape (traces, compiles nothing)."""
  x = jax.ShapeDtypeStruct((steps, batch) + tuple(hw) + (channels,),
                           jnp.float32)
  reset = jax.ShapeDtypeStruct((steps, batch), jnp.bool_)
  state = jax.eval_shape(lambda: model.initial_state(batch, *hw))

  def run(k, x, s, r):
    variables = model.init(k, x, s, r)
    return model.apply(variables, x, s, r)

  return state, jax.eval_shape(run, jax.random.key(0), x, state, reset)


@pytest.mark.parametrize("hw,split", [((64, 96), 1), ((50, 70), 1),
                                      ((100, 64), 2), ((720, 1280), 2)])
def test_backbone_shapes(hw, split):
  """Several resolutions, incl. non-multiples of 32 (padded inside)."""
  model = _tiny(partition_split=split)
  state, (feats, new_state) = _abstract_run(model, hw)
  hp, wp = bb.padded_hw(*hw, split)
  for f, s, d, st, ns in zip(feats, bb.STRIDES, (8, 16, 32, 64), state,
                             new_state):
    assert f.shape == (2, 1, hp // s, wp // s, d)
    assert f.dtype == jnp.float32
    assert jax.tree.map(lambda a: (a.shape, a.dtype), st) == jax.tree.map(
        lambda a: (a.shape, a.dtype), ns)


def test_backbone_s5_shapes():
  model = _tiny(temporal="s5")
  state, (feats, new_state) = _abstract_run(model, (40, 60))
  assert [f.shape[2:] for f in feats] == [(16, 16, 8), (8, 8, 16),
                                          (4, 4, 32), (2, 2, 64)]
  for st, ns, d in zip(state, new_state, (8, 16, 32, 64)):
    assert st.dtype == ns.dtype == jnp.complex64
    assert st.shape == ns.shape and st.shape[-1] == d


def test_backbone_param_counts_and_resolution_independence():
  """Exact counts of models.md §5 via eval_shape (no real init)."""
  def count(model, h, w):
    x = jax.ShapeDtypeStruct((1, 1, h, w, 20), jnp.float32)
    r = jax.ShapeDtypeStruct((1, 1), jnp.bool_)
    st = jax.eval_shape(lambda: model.initial_state(1, h, w))
    v = jax.eval_shape(model.init, jax.random.key(0), x, st, r)
    return {k: sum(a.size for a in jax.tree.leaves(s))
            for k, s in v["params"].items()}
  rvt_b = count(bb.RecurrentBackbone(64, 32), 256, 320)
  assert [rvt_b[f"stage{i}"] for i in range(1, 5)] == [
      195968, 602368, 2400768, 9585664]  # 0.196 / 0.602 / 2.401 / 9.586 M
  assert sum(rvt_b.values()) == 12784768
  assert count(bb.RecurrentBackbone(64, 32, partition_split=2),
               720, 1280) == rvt_b
  assert sum(count(bb.RecurrentBackbone(48, 24), 256, 320).values()) == (
      7209312)
  assert sum(count(bb.RecurrentBackbone(32, 32), 256, 320).values()) == (
      3220032)
  s5_b = count(bb.RecurrentBackbone(64, 32, temporal="s5"), 256, 320)
  # 0.192 / 0.587 / 2.336 / 9.326 M; S5 block 7H^2 + 8H vs LSTM 8H^2 + 4H.
  assert sum(s5_b.values()) == 12440448
  for i, h in enumerate((64, 128, 256, 512)):
    assert rvt_b[f"stage{i + 1}"] - s5_b[f"stage{i + 1}"] == h * h - 4 * h


def test_backbone_rejects_bad_input():
  model = _tiny()
  st = model.initial_state(1, 64, 64)
  with pytest.raises(ValueError, match="in_channels|backbone input"):
    model.init(jax.random.key(0), jnp.zeros((1, 1, 64, 64, 3)), st,
               jnp.zeros((1, 1), bool))
  with pytest.raises(ValueError, match="temporal"):
    bb.temporal_initial_state("gru", 1, 2, 2, 4)


def test_split_gates_keeps_the_gradients(monkeypatch):
  """The gates split by `lstm.split_gates` (a concatenate in the backward
  pass) give the outputs and gradients of plain slicing."""
  l, b, hh, ww, c = 3, 2, 3, 4, 6
  k = jax.random.split(jax.random.key(2), 3)
  x = jax.random.normal(k[0], (l, b, hh, ww, c))
  state = tuple(jax.random.normal(kk, (b, hh, ww, c)) for kk in k[1:])
  reset = jnp.array([[True, False], [False, False], [False, True]])
  layer = lstm.ConvLSTM1x1(c)
  params = layer.init(jax.random.key(3), x, state, reset)

  def loss(p, x, state):
    y, (h, cc) = layer.apply(p, x, state, reset)
    return jnp.sum(jnp.sin(y)) + jnp.sum(h * cc)

  out = {}
  for split in (True, False):
    monkeypatch.setattr(lstm, "SPLIT_GATES", split)
    out[split] = jax.jit(jax.value_and_grad(loss, argnums=(0, 1, 2)))(
        params, x, state)
  for a, b_ in zip(jax.tree.leaves(out[True]), jax.tree.leaves(out[False])):
    np.testing.assert_allclose(a, b_, rtol=1e-6, atol=1e-6)
