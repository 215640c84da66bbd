"""Tests of evdg.models.attention: partitions and the partition block."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import special

from evdg.models import attention

# One small compile per block instead of one per eager op; optimisation
# passes cost more than they save at these sizes.
_FAST = {"xla_backend_optimization_level": 0,
         "xla_llvm_disable_expensive_passes": True}


@pytest.mark.parametrize("shape,size", [((2, 8, 12, 3), (4, 3)),
                                        ((1, 6, 10, 5), (6, 10)),
                                        ((3, 4, 4, 2), (1, 2))])
def test_window_partition_tokens_and_inverse(shape, size):
  x = np.random.default_rng(0).normal(size=shape).astype(np.float32)
  ph, pw = size
  n, h, w, c = shape
  p = np.asarray(attention.window_partition(jnp.asarray(x), size))
  assert p.shape == (n * (h // ph) * (w // pw), ph * pw, c)
  g = 0
  for b in range(n):
    for r in range(h // ph):
      for s in range(w // pw):
        want = x[b, r * ph:(r + 1) * ph, s * pw:(s + 1) * pw].reshape(-1, c)
        np.testing.assert_array_equal(p[g], want)
        g += 1
  back = attention.window_unpartition(jnp.asarray(p), size, (h, w))
  np.testing.assert_array_equal(np.asarray(back), x)


@pytest.mark.parametrize("shape,size", [((2, 8, 12, 3), (4, 3)),
                                        ((1, 6, 10, 5), (6, 10)),
                                        ((3, 4, 4, 2), (1, 2))])
def test_grid_partition_tokens_and_inverse(shape, size):
  x = np.random.default_rng(1).normal(size=shape).astype(np.float32)
  gh, gw = size
  n, h, w, c = shape
  sh, sw = h // gh, w // gw  # dilation = tile size
  p = np.asarray(attention.grid_partition(jnp.asarray(x), size))
  assert p.shape == (n * sh * sw, gh * gw, c)
  g = 0
  for b in range(n):
    for r in range(sh):
      for s in range(sw):
        # One token from every tile: rows r, r + sh, ...; cols s, s + sw, ...
        want = x[b, r::sh, s::sw].reshape(-1, c)
        np.testing.assert_array_equal(p[g], want)
        g += 1
  back = attention.grid_unpartition(jnp.asarray(p), size, (h, w))
  np.testing.assert_array_equal(np.asarray(back), x)


def test_partition_rejects_indivisible():
  with pytest.raises(ValueError, match="not divisible"):
    attention.window_partition(jnp.zeros((1, 6, 8, 2)), (4, 4))
  with pytest.raises(ValueError, match="not divisible"):
    attention.grid_partition(jnp.zeros((1, 8, 6, 2)), (4, 4))


def _layer_norm(x, p, eps=1e-5):
  mu = x.mean(-1, keepdims=True)
  var = ((x - mu) ** 2).mean(-1, keepdims=True)
  return (x - mu) / np.sqrt(var + eps) * p["scale"] + p["bias"]


def _reference_block(x, params, groups, dim_head, skip_first_norm):
  """NumPy float64 block on explicit token groups (lists of (i, j))."""
  x = np.asarray(x, np.float64)
  params = jax.tree.map(lambda a: np.asarray(a, np.float64), params)
  n, h, w, c = x.shape
  heads = c // dim_head
  out = np.empty_like(x)
  for b in range(n):
    for idx in groups:
      t = np.stack([x[b, i, j] for i, j in idx])  # [T, C]
      y = t if skip_first_norm else _layer_norm(t, params["norm1"])
      a = params["attn"]
      qkv = (y @ a["qkv"]["kernel"] + a["qkv"]["bias"]).reshape(
          len(idx), heads, 3, dim_head)
      o = np.empty((len(idx), heads, dim_head))
      for hd in range(heads):
        q, k, v = qkv[:, hd, 0], qkv[:, hd, 1], qkv[:, hd, 2]
        s = q @ k.T / np.sqrt(dim_head)
        s = np.exp(s - s.max(-1, keepdims=True))
        o[:, hd] = (s / s.sum(-1, keepdims=True)) @ v
      o = o.reshape(len(idx), c) @ a["proj"]["kernel"] + a["proj"]["bias"]
      t = t + o * params["ls1"]["gamma"]
      y = _layer_norm(t, params["norm2"])
      m = params["mlp"]
      y = y @ m["fc1"]["kernel"] + m["fc1"]["bias"]
      y = 0.5 * y * (1.0 + special.erf(y / np.sqrt(2.0)))  # exact GELU
      y = y @ m["fc2"]["kernel"] + m["fc2"]["bias"]
      t = t + y * params["ls2"]["gamma"]
      for (i, j), row in zip(idx, t):
        out[b, i, j] = row
  return out


@pytest.mark.parametrize("partition,skip", [("window", True),
                                            ("grid", False)])
def test_block_matches_reference(partition, skip):
  n, h, w, c, dim_head, size = 2, 4, 6, 8, 4, (2, 3)
  x = jax.random.normal(jax.random.key(0), (n, h, w, c))
  block = attention.PartitionAttentionBlock(partition, size, dim_head,
                                            skip_first_norm=skip)
  params = jax.jit(block.init, compiler_options=_FAST)(
      jax.random.key(1), x)["params"]
  assert ("norm1" in params) == (not skip)
  # LayerScale starts at 1e-5; enlarge it (and perturb the LNs) so the
  # attention and MLP paths are actually visible in the output.
  keys = iter(jax.random.split(jax.random.key(2), 8))
  params["ls1"]["gamma"] = jax.random.uniform(next(keys), (c,)) + 0.5
  params["ls2"]["gamma"] = jax.random.uniform(next(keys), (c,)) + 0.5
  params["norm2"]["scale"] = jax.random.uniform(next(keys), (c,)) + 0.5
  params["norm2"]["bias"] = jax.random.normal(next(keys), (c,))
  got = jax.jit(block.apply, compiler_options=_FAST)({"params": params}, x)
  ph, pw = size
  if partition == "window":
    groups = [[(r * ph + a, s * pw + b) for a in range(ph) for b in range(pw)]
              for r in range(h // ph) for s in range(w // pw)]
  else:
    sh, sw = h // ph, w // pw
    groups = [[(r + a * sh, s + b * sw) for a in range(ph) for b in range(pw)]
              for r in range(sh) for s in range(sw)]
  want = _reference_block(x, params, groups, dim_head, skip)
  np.testing.assert_allclose(np.asarray(got), want, rtol=1e-4, atol=1e-4)


def test_block_init_values_and_param_count():
  c = 16
  block = attention.PartitionAttentionBlock("window", (2, 2), 8)
  params = jax.jit(block.init, compiler_options=_FAST)(
      jax.random.key(0), jnp.zeros((1, 4, 4, c)))["params"]
  np.testing.assert_array_equal(params["ls1"]["gamma"], np.full(c, 1e-5, np.float32))
  # qkv 3C(C+1) + proj C(C+1) + 2 LN + 2 LS + MLP 4C(C+1) + C(4C+1).
  want = 3 * c * (c + 1) + c * (c + 1) + 4 * c + 2 * c + 4 * c * (c + 1) + c * (
      4 * c + 1)
  assert sum(a.size for a in jax.tree.leaves(params)) == want
  bound = 1.0 / np.sqrt(c)
  assert np.abs(params["attn"]["qkv"]["kernel"]).max() <= bound
