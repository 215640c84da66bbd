"""Tests for evdg.models.s5: HiPPO init, discretisation, scans, S5Block."""

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import integrate

from evdg.models import s5

L, B, HH, WW, DIM = 10, 2, 2, 3, 8
P = DIM


def _hippo_s_plain(p):
  """S = A + ppᵀ written out entry by entry (the oracle)."""
  s = np.zeros((p, p))
  for n in range(p):
    for k in range(p):
      if n > k:
        a = -math.sqrt((2 * n + 1) * (2 * k + 1))
      elif n == k:
        a = -(n + 1.0)
      else:
        a = 0.0
      s[n, k] = a + math.sqrt(n + 0.5) * math.sqrt(k + 0.5)
  return s


@pytest.fixture(scope="module")
def block_setup():
  # Test data from numpy, results converted to numpy: eager jax ops would
  # each cost a small compile.
  blk = s5.S5Block(dim=DIM, state_dim=P)
  rng = np.random.default_rng(0)
  x = rng.normal(size=(L, B, HH, WW, DIM)).astype(np.float32)
  state0 = (0.3 * (rng.normal(size=(B, HH, WW, P)) + 1j * rng.normal(
      size=(B, HH, WW, P)))).astype(np.complex64)
  params = _jit_init(blk)(jax.random.PRNGKey(2), x, np.zeros_like(state0))
  return blk, jax.tree.map(np.asarray, params), x, state0


# Jitted functions are memoised: a fresh jax.jit of a fresh clone would
# retrace and recompile, and compiles dominate this file's runtime.
@functools.lru_cache(maxsize=None)
def _jit_init(blk):
  return jax.jit(blk.init)


@functools.lru_cache(maxsize=None)
def _jit_apply(blk):
  return jax.jit(blk.apply)


def _apply(blk, **overrides):
  """A jitted apply that always passes a reset mask (one compile per L)."""
  fn = _jit_apply(blk.clone(**overrides) if overrides else blk)

  def run(params, x, state, reset=None):
    if reset is None:
      reset = np.zeros(x.shape[:2], bool)
    return jax.tree.map(np.asarray, fn(params, x, state, reset))

  return run


# ---------------------------------------------------------------------------
# HiPPO and discretisation.
# ---------------------------------------------------------------------------


def test_hippo_facts():
  p = 16
  lam, v = s5.make_dplr_hippo(p)
  np.testing.assert_allclose(lam.real, -0.5, atol=1e-12)
  im = np.sort(lam.imag)
  np.testing.assert_allclose(im, -im[::-1], atol=1e-9)  # ± pairs
  np.testing.assert_allclose(v.conj().T @ v, np.eye(p), atol=1e-10)
  np.testing.assert_allclose(v @ np.diag(lam) @ v.conj().T,
                             _hippo_s_plain(p), atol=1e-9)
  lam64, _ = s5.make_dplr_hippo(64)
  assert abs(np.abs(lam64.imag).min() - 0.26) < 0.01
  assert abs(np.abs(lam64.imag).max() - 1303) < 1
  with pytest.raises(ValueError, match="state size"):
    s5.make_dplr_hippo(0)


def test_discretizations():
  rng = np.random.default_rng(0)
  lam = (-rng.uniform(0.1, 2, 5) + 1j * rng.uniform(-50, 50, 5))
  bt = rng.normal(size=(5, 3)) + 1j * rng.normal(size=(5, 3))
  delta = rng.uniform(1e-3, 1e-1, 5)
  args = [v.astype(t) for v, t in
          ((lam, np.complex64), (bt, np.complex64), (delta, np.float32))]
  (lb, bb), (lz, bz) = jax.tree.map(np.asarray, jax.jit(lambda *a: (
      s5.discretize(*a, method="bilinear"), s5.discretize(*a, method="zoh")))(
          *args))
  np.testing.assert_allclose(
      lb, (1 + delta * lam / 2) / (1 - delta * lam / 2), rtol=1e-5)
  np.testing.assert_allclose(
      bb, (delta / (1 - delta * lam / 2))[:, None] * bt, rtol=1e-5)
  assert np.all(np.abs(lb) < 1)
  np.testing.assert_allclose(lz, np.exp(lam * delta), rtol=1e-5)
  # ZOH B̄ = ∫_0^Δ e^{Λτ} dτ B̃, the exact response to a held input.
  for i in range(5):
    re = integrate.quad(lambda t: np.exp(lam[i] * t).real, 0, delta[i])[0]
    im = integrate.quad(lambda t: np.exp(lam[i] * t).imag, 0, delta[i])[0]
    np.testing.assert_allclose(bz[i], (re + 1j * im) * bt[i], rtol=1e-4)
  with pytest.raises(ValueError, match="discretization"):
    s5.discretize(*args, method="euler")


# ---------------------------------------------------------------------------
# The scan.
# ---------------------------------------------------------------------------


def test_apply_ssm_matches_plain_recurrence():
  rng = np.random.default_rng(1)
  l, n, h, p = 7, 3, 4, 5
  cplx = lambda *s: rng.normal(size=s) + 1j * rng.normal(size=s)
  lam_bar = 0.95 * np.exp(1j * rng.uniform(-np.pi, np.pi, p))
  b_bar, c, x_prev = cplx(p, h), cplx(h, p), cplx(n, p)
  d, u = rng.uniform(size=h), rng.normal(size=(l, n, h))
  reset = np.zeros((l, n), bool)
  reset[3, 1] = reset[0, 2] = True
  args = [np.asarray(v, np.complex64) for v in (lam_bar, b_bar, c)] + [
      np.asarray(d, np.float32), np.asarray(u, np.float32),
      np.asarray(x_prev, np.complex64), reset]
  outs = jax.jit(lambda *a: {scan: s5.apply_ssm(*a, scan=scan)
                             for scan in s5.SCANS})(*args)
  outs = jax.tree.map(np.asarray, outs)
  y_ref = np.zeros((l, n, h))
  x_ref = np.zeros((n, p), complex)
  for j in range(n):
    x = x_prev[j]
    for t in range(l):
      if reset[t, j]:
        x = np.zeros(p)
      x = lam_bar * x + b_bar @ u[t, j]
      y_ref[t, j] = (c @ x).real + d * u[t, j]
    x_ref[j] = x
  for scan, (y, x_last) in outs.items():
    np.testing.assert_allclose(y, y_ref, rtol=1e-4, atol=1e-4, err_msg=scan)
    np.testing.assert_allclose(x_last, x_ref, rtol=1e-4, atol=1e-4,
                               err_msg=scan)
  with pytest.raises(ValueError, match="scan"):
    s5.linear_recurrence(np.ones((2, 1)), np.ones((2, 1)), scan="fft")


def test_block_scans_agree(block_setup):
  blk, params, x, st = block_setup
  y0, s0 = _apply(blk)(params, x, st)
  # "unrolled" is checked against the plain recurrence above.
  y1, s1 = _apply(blk, scan="sequential")(params, x, st)
  np.testing.assert_allclose(y1, y0, atol=1e-5)
  np.testing.assert_allclose(s1, s0, atol=1e-5)
  assert y0.shape == x.shape and y0.dtype == jnp.float32
  assert s0.shape == st.shape and s0.dtype == jnp.complex64


def test_chunking_carries_state(block_setup):
  blk, params, x, st = block_setup
  run = _apply(blk)
  y_full, s_full = run(params, x, st)
  y_a, s_a = run(params, x[:5], st)
  y_b, s_b = run(params, x[5:], s_a)
  np.testing.assert_allclose(np.concatenate([y_a, y_b]), y_full, atol=1e-5)
  np.testing.assert_allclose(s_b, s_full, atol=1e-5)
  # SSMS's bug: the carried state has no effect, so chunking changes the
  # result, and the second chunk equals a fresh start from zero.
  bug = _apply(blk, carry_bug=True)
  yb_full, _ = bug(params, x, st)
  yb_a, sb_a = bug(params, x[:5], st)
  yb_b, _ = bug(params, x[5:], sb_a)
  assert np.max(np.abs(yb_b - yb_full[5:])) > 1e-3
  yb_zero, _ = bug(params, x[5:], np.zeros_like(st))
  np.testing.assert_allclose(yb_b, yb_zero, atol=1e-6)
  y_zero, _ = run(params, x, np.zeros_like(st))
  np.testing.assert_allclose(yb_full, y_zero, atol=1e-5)


def test_reset_semantics(block_setup):
  blk, params, x, st = block_setup
  run = _apply(blk)
  t = 4
  reset = np.zeros((L, B), bool)
  reset[t, 1] = True
  y, s_last = run(params, x, st, reset)
  y_plain, _ = run(params, x, st)
  # Sequence 0 is untouched; sequence 1 restarts from zero at step t.
  np.testing.assert_allclose(y[:, 0], y_plain[:, 0], atol=1e-6)
  np.testing.assert_allclose(y[:t, 1], y_plain[:t, 1], atol=1e-6)
  x_tail = np.concatenate([x[t:], x[t:t + 1].repeat(t, 0)])  # pad to L
  y_fresh, _ = run(params, x_tail, np.zeros_like(st))
  np.testing.assert_allclose(y[t:, 1], y_fresh[:L - t, 1], atol=1e-5)
  assert np.max(np.abs(y[t:, 1] - y_plain[t:, 1])) > 1e-3
  # A reset at step 0 makes the incoming state irrelevant.
  r0 = np.zeros((L, B), bool)
  r0[0] = True
  y_r0, _ = run(params, x, st, r0)
  np.testing.assert_allclose(y_r0, run(params, x, np.zeros_like(st))[0],
                             atol=1e-5)
  with pytest.raises(ValueError, match="reset"):
    blk.apply(params, x, st, reset[:, :1])


# ---------------------------------------------------------------------------
# Parameters and init.
# ---------------------------------------------------------------------------


def test_init_values(block_setup):
  _, params, _, _ = block_setup
  p = params["params"]["s5"]
  lam, v = s5.make_dplr_hippo(P)
  np.testing.assert_allclose(p["Lambda"][:, 0], lam.real, atol=1e-6)
  np.testing.assert_allclose(p["Lambda"][:, 1], lam.imag, rtol=1e-6)
  # B̃ = V⁻¹B₀ with B₀ real, so V B̃ is real.
  b0 = v @ (p["B"][..., 0] + 1j * p["B"][..., 1])
  assert np.max(np.abs(b0.imag)) < 1e-5 and np.std(b0.real) > 0.05
  assert np.all((p["D"] >= 0) & (p["D"] < 1))
  assert np.all((p["log_step"] >= np.log(1e-3)) &
                (p["log_step"] < np.log(1e-1)))


def test_frequency_mask():
  p, h = 64, 4
  ssm = s5.S5SSM(state_dim=p)
  u = np.zeros((1, 1, h), np.float32)
  x0 = np.zeros((1, p), np.complex64)
  init = jax.jit(jax.vmap(lambda seed: ssm.init(jax.random.PRNGKey(seed), u,
                                                 x0)))
  params = jax.tree.map(np.asarray, init(np.arange(32))["params"])
  lam_im = s5.make_dplr_hippo(p)[0].imag
  freqs = np.exp(params["log_step"]) * np.abs(lam_im) / (2 * np.pi)
  col_zero = np.all(params["C"] == 0, axis=(1, 3))  # [seeds, P]
  np.testing.assert_array_equal(col_zero, freqs >= 0.25)
  # Expected masked fraction: P(Δ >= π/(2|Im λ|)) for log Δ uniform.
  lo, hi = np.log(1e-3), np.log(1e-1)
  thresh = np.log(np.pi / (2 * np.abs(lam_im)))
  expected = np.mean(np.clip((hi - thresh) / (hi - lo), 0, 1))
  assert abs(col_zero.mean() - expected) < 0.03
  assert 0.08 < expected < 0.25  # ~16 % at P = 64 (models.md §6.2)
  # Only the masked columns are zero (C₀V is dense otherwise).
  assert np.all(np.any(params["C"] != 0, axis=(1, 3)) == (freqs < 0.25))


@pytest.mark.parametrize("p,h", [(8, 8), (12, 8)])
def test_param_count(p, h):
  blk = s5.S5Block(dim=h, state_dim=p)
  shapes = jax.eval_shape(
      blk.init, jax.random.PRNGKey(0),
      jax.ShapeDtypeStruct((2, 1, 2, 2, h), jnp.float32),
      jax.ShapeDtypeStruct((1, 2, 2, p), jnp.complex64))
  count = sum(math.prod(a.shape) for a in jax.tree.leaves(shapes))
  assert count == 4 * p * h + 3 * p + 3 * h * h + 5 * h
  if p == h:
    assert count == 7 * h * h + 8 * h


def test_step_scale(block_setup):
  blk, params, x, st = block_setup
  scale = 0.25
  y_scaled, _ = _apply(blk, step_scale=scale)(params, x, st)
  shifted = jax.tree.map(lambda a: a, params)
  shifted["params"]["s5"]["log_step"] = (
      params["params"]["s5"]["log_step"] + np.log(scale))
  y_shift, _ = _apply(blk)(shifted, x, st)
  np.testing.assert_allclose(y_scaled, y_shift, atol=1e-5)
  assert np.max(np.abs(y_scaled - _apply(blk)(params, x, st)[0])) > 1e-3


def test_gradients_finite(block_setup):
  blk, params, x, st = block_setup

  def loss(prm, xx, s0):
    y, s1 = blk.apply(prm, xx, s0)
    return jnp.sum(y ** 2) + jnp.sum(jnp.abs(s1) ** 2)

  g_p, g_x, g_s = jax.tree.map(np.asarray, jax.jit(
      jax.grad(loss, argnums=(0, 1, 2)))(params, x[:5], st))
  leaves = jax.tree.leaves((g_p, g_x, g_s))
  assert all(np.all(np.isfinite(a)) for a in leaves)
  assert all(np.any(a != 0) for a in jax.tree.leaves(g_p))
  assert np.any(g_s != 0)  # the carried state is differentiable


def test_determinism(block_setup):
  blk, params, x, st = block_setup
  init = _jit_init(blk)
  same = init(jax.random.PRNGKey(2), x, np.zeros_like(st))
  for a, b in zip(jax.tree.leaves(same), jax.tree.leaves(params)):
    np.testing.assert_array_equal(a, b)
  other = jax.tree.map(np.asarray, init(jax.random.PRNGKey(9), x,
                                        np.zeros_like(st))["params"])
  for name in ("B", "C", "D", "log_step"):
    assert np.any(other["s5"][name] != params["params"]["s5"][name])
  run = _apply(blk)
  np.testing.assert_array_equal(run(params, x, st)[0], run(params, x, st)[0])


def test_bad_inputs(block_setup):
  blk, params, x, st = block_setup
  with pytest.raises(ValueError, match="x must be"):
    blk.apply(params, x[..., :4], st)
  with pytest.raises(ValueError, match="state must be"):
    blk.apply(params, x, st[:1])
  with pytest.raises(ValueError, match="scan"):
    blk.clone(scan="fft").apply(params, x, st)
  with pytest.raises(ValueError, match="discretization"):
    blk.clone(discretization="euler").apply(params, x, st)
  with pytest.raises(ValueError, match="batch"):
    s5.s5_initial_state(0, 2, 2, 4)
  z = s5.s5_initial_state(2, 3, 4, 5)
  assert z.shape == (2, 3, 4, 5) and z.dtype == jnp.complex64
  assert not np.any(np.asarray(z))
