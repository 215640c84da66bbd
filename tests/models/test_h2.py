"""Tests for evdg.models.h2: closed forms vs impulse sums and quadrature."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import linen as nn

from evdg.models import h2
from evdg.models import s5

P, H = 6, 3

# Each test jits one function returning everything it checks: a few small
# compiles instead of many eager ops (the CPU budget is tight).
_band = jax.jit(h2.band_energy, static_argnames=("band",))


def _random_system(seed, min_decay, p=P, h=H):
  """A stable discrete system with 1 - |λ̄| in [min_decay, 0.5] (float64)."""
  rng = np.random.default_rng(seed)
  r = 1 - np.exp(rng.uniform(np.log(min_decay), np.log(0.5), p))
  lam = r * np.exp(1j * rng.uniform(-np.pi, np.pi, p))
  b = rng.normal(size=(p, h)) + 1j * rng.normal(size=(p, h))
  c = rng.normal(size=(h, p)) + 1j * rng.normal(size=(h, p))
  return lam, b, c


def _jax(lam, b, c):
  # numpy in, numpy out: eager jax ops would each cost a small compile.
  return (np.log(lam).astype(np.complex64), b.astype(np.complex64),
          c.astype(np.complex64))


def _impulse_energy(lam, b, c, k_max, out=lambda h: h):
  """Σ_{k<K} ‖out(C Λ̄ᵏ B)‖_F², written plainly."""
  total, powers = 0.0, np.ones_like(lam)
  for _ in range(k_max):
    total += np.sum(np.abs(out((c * powers) @ b)) ** 2)
    powers = powers * lam
  return total


def _band_closed_f64(lam, b, c, w1, w2):
  """models.md §7(c) verbatim in float64 (principal logs, augmented system)."""
  la = np.concatenate([lam, lam.conj()])
  ba = np.concatenate([b, b.conj()])
  ca = 0.5 * np.concatenate([c, c.conj()], axis=1)
  m = (ca.conj().T @ ca).T * (ba @ ba.conj().T)
  a, bb = la[:, None], la.conj()[None, :]

  def f(w):
    return (w - 1j * np.log(1 - a * np.exp(-1j * w))
            + 1j * np.log(1 - bb * np.exp(1j * w))) / (1 - a * bb)

  return np.real(np.sum(m * (f(w2) - f(w1) + f(-w1) - f(-w2)))) / (2 * np.pi)


# ---------------------------------------------------------------------------
# (a), (b)
# ---------------------------------------------------------------------------


def test_h2_complex_and_real_output_vs_impulse_sums():
  lam, b, c = _random_system(0, 0.02)
  got = jax.jit(lambda *sys_: (
      h2.h2_norm_sq(*sys_), h2.h2_norm_sq_real(*sys_),
      h2.h2_norm_sq_real(*sys_, conj_sym=True)))(*_jax(lam, b, c))
  k = 3000  # 0.98^3000 ~ 1e-26
  real = _impulse_energy(lam, b, c, k, out=np.real)
  np.testing.assert_allclose(got[0], _impulse_energy(lam, b, c, k),
                             rtol=2e-5)
  np.testing.assert_allclose(got[1], real, rtol=2e-5)
  np.testing.assert_allclose(
      got[2], _impulse_energy(lam, b, c, k, out=lambda v: 2 * v.real),
      rtol=2e-5)
  # models.md §7(b) written without augmentation.
  m = (c.conj().T @ c).T * (b @ b.conj().T)
  li, lj = lam[:, None], lam[None, :]
  explicit = (0.5 * np.sum(m / (1 - li * lj.conj())).real + 0.5 * np.real(
      np.sum((c.T @ c) * (b @ b.T) / (1 - li * lj))))
  np.testing.assert_allclose(real, explicit, rtol=1e-10)


# ---------------------------------------------------------------------------
# (c)
# ---------------------------------------------------------------------------


def test_full_band_quadrature_equals_closed_form():
  lam, b, c = _random_system(1, 0.05)
  full, closed, quad = jax.jit(lambda *sys_: (
      h2.h2_norm_sq_real(*sys_), h2.band_energy(*sys_, band=(0, np.pi)),
      h2.band_energy_quadrature(*sys_, band=(0, np.pi))))(*_jax(lam, b, c))
  np.testing.assert_allclose(closed, full, rtol=2e-5)
  np.testing.assert_allclose(quad, full, rtol=2e-5)
  np.testing.assert_allclose(
      full, _impulse_energy(lam, b, c, 2000, out=np.real), rtol=2e-5)


def test_band_limited_closed_form_equals_quadrature():
  lam, b, c = _random_system(2, 0.05)
  bands = ((np.pi / 2, np.pi), (0.3, 1.1))

  def energies(*sys_):
    out = []
    for w1, w2 in bands:
      parts = [h2.band_energy(*sys_, band=bd) for bd in
               ((0, w1), (w1, w2), (w2, np.pi)) if bd[0] < bd[1]]
      out.append((h2.band_energy(*sys_, band=(w1, w2)),
                  h2.band_energy_quadrature(*sys_, band=(w1, w2)),
                  sum(parts)))
    return out, h2.h2_norm_sq_real(*sys_)

  out, full = jax.jit(energies)(*_jax(lam, b, c))
  for band, (closed, quad, parts) in zip(bands, out):
    np.testing.assert_allclose(closed, quad, rtol=2e-5)
    np.testing.assert_allclose(closed, _band_closed_f64(lam, b, c, *band),
                               rtol=2e-5)
    np.testing.assert_allclose(parts, full, rtol=2e-5)


def test_band_closed_form_is_accurate_for_near_marginal_modes():
  # 1 - |λ̄| down to 1e-5: the plain log formula in float32 is a 0/0 here,
  # both with the resonances inside and outside the band.
  lam, b, c = _random_system(3, 1e-5, p=8)
  bands = ((np.pi / 2, np.pi), (0.3, 1.1))
  got = jax.jit(lambda *sys_: [h2.band_energy(*sys_, band=bd)
                               for bd in bands])(*_jax(lam, b, c))
  for value, band in zip(got, bands):
    np.testing.assert_allclose(value, _band_closed_f64(lam, b, c, *band),
                               rtol=1e-5)


def test_bad_band():
  sj, bj, cj = _jax(*_random_system(0, 0.1))
  for band in [(1.0, 0.5), (-0.1, 1.0), (0.0, 4.0), (1.0,), "pi"]:
    with pytest.raises(ValueError, match="band"):
      _band(sj, bj, cj, band)


# ---------------------------------------------------------------------------
# (d)
# ---------------------------------------------------------------------------


def test_continuous_band_energy():
  rng = np.random.default_rng(4)
  lam = -rng.uniform(0.05, 1.0, P) + 1j * rng.uniform(-5, 5, P)
  b = rng.normal(size=(P, H)) + 1j * rng.normal(size=(P, H))
  c = rng.normal(size=(H, P)) + 1j * rng.normal(size=(H, P))
  lj, bj, cj = (v.astype(np.complex64) for v in (lam, b, c))

  def quad(w1, w2, panels=200, order=16):
    """Composite Gauss–Legendre in float64 of the real system's ‖G(jω)‖²."""
    x, wq = np.polynomial.legendre.leggauss(order)
    edges = np.linspace(w1, w2, panels + 1)
    half = 0.5 * np.diff(edges)[:, None]
    w = (0.5 * (edges[:-1] + edges[1:])[:, None] + half * x).ravel()
    g = (c[None] / (1j * w[:, None, None] - lam)) @ b
    g = 0.5 * (g + ((c.conj()[None] / (1j * w[:, None, None] - lam.conj()))
                    @ b.conj()))
    power = np.sum(np.abs(g) ** 2, axis=(1, 2))
    return np.sum((half * wq).ravel() * power) / np.pi

  band, full = jax.jit(lambda *sys_: (
      h2.band_energy_continuous(*sys_, band=(0.5, 3.0)),
      h2.band_energy_continuous(*sys_, band=(0.0, np.inf))))(lj, bj, cj)
  np.testing.assert_allclose(band, quad(0.5, 3.0), rtol=1e-5)
  # Full line = Lyapunov form of the augmented system.
  la = np.concatenate([lam, lam.conj()])
  ba = np.concatenate([b, b.conj()])
  ca = 0.5 * np.concatenate([c, c.conj()], axis=1)
  m = (ca.conj().T @ ca).T * (ba @ ba.conj().T)
  lyap = np.real(np.sum(m * -1 / (la[:, None] + la.conj()[None, :])))
  np.testing.assert_allclose(full, lyap, rtol=2e-5)


# ---------------------------------------------------------------------------
# The S5 parameters and the regulariser.
# ---------------------------------------------------------------------------


def test_log_discrete_poles():
  rng = np.random.default_rng(5)
  lam = (-rng.uniform(1e-4, 1, 8) + 1j * rng.uniform(-900, 900, 8)).astype(
      np.complex64)
  delta = rng.uniform(1e-3, 1e-1, 8).astype(np.float32)
  # Also a pole whose λ̄ rounds onto the unit circle in float32.
  z = np.complex128(-1e-7 + 2.0j)
  methods = s5.DISCRETIZATIONS

  @jax.jit
  def run(lam, delta):
    out = {}
    for m in methods:
      lam_bar, _ = s5.discretize(lam, jnp.ones((8, 1), jnp.complex64), delta,
                                 m)
      out[m] = (h2.log_discrete_poles(lam, delta, m), lam_bar,
                h2.log_discrete_poles(jnp.asarray([z], jnp.complex64),
                                      jnp.ones(1, jnp.float32), m))
    return out

  for m, (s, lam_bar, s_edge) in run(lam, delta).items():
    np.testing.assert_allclose(np.exp(s), lam_bar, rtol=1e-5, atol=1e-6)
    ref = np.log((1 + z / 2) / (1 - z / 2)) if m == "bilinear" else z
    np.testing.assert_allclose(np.real(s_edge[0]), ref.real, rtol=1e-5)
  with pytest.raises(ValueError, match="discretization"):
    h2.log_discrete_poles(lam, delta, "euler")


class _TwoStages(nn.Module):
  """Two S5Blocks of different sizes, nested like a backbone's stages."""

  @nn.compact
  def __call__(self, x4, x8):
    y4 = s5.S5Block(4, 4, name="temporal")(x4, s5.s5_initial_state(
        1, 1, 1, 4))[0]
    stage2 = nn.Dense(8, name="conv")(x8)
    y8 = s5.S5Block(8, 8, name="temporal2")(stage2, s5.s5_initial_state(
        1, 1, 1, 8))[0]
    return y4, y8


@pytest.fixture(scope="module")
def model_params():
  x4 = np.zeros((1, 1, 1, 1, 4), np.float32)
  x8 = np.zeros((1, 1, 1, 1, 8), np.float32)
  params = jax.jit(_TwoStages().init)(jax.random.PRNGKey(0), x4, x8)
  return jax.tree.map(np.asarray, params["params"])


def test_regulariser_sums_over_layers(model_params):
  found = h2.find_ssm_params(model_params)
  assert list(found) == ["temporal/s5", "temporal2/s5"]

  @jax.jit
  def run(params):
    manual = [h2.band_energy(*h2.discrete_system(p), band=h2.DEFAULT_BAND)
              for p in h2.find_ssm_params(params).values()]
    return (h2.h2_regularizer(params, weight=0.5), h2.h2_per_layer(params),
            manual)

  total, per, manual = run(model_params)
  np.testing.assert_allclose(total, 0.5 * sum(manual), rtol=1e-6)
  assert list(per) == list(found)
  np.testing.assert_allclose(list(per.values()), manual, rtol=1e-6)
  assert all(float(v) > 0 for v in manual)
  assert float(h2.h2_regularizer({"conv": {"kernel": np.ones(3)}})) == 0.0
  with pytest.raises(ValueError, match="method"):
    h2.h2_regularizer(model_params, method="fft")
  with pytest.raises(ValueError, match="band"):
    h2.h2_regularizer(model_params, band=(0.0, 5.0))


def test_regulariser_gradients_finite(model_params):
  params = {"temporal2": jax.tree.map(np.copy, model_params["temporal2"])}
  # An unstable mode (Re Λ > 0, SSMS leaves Λ unclipped) is clamped.
  params["temporal2"]["s5"]["Lambda"][0, 0] = 0.3
  value, grads = jax.tree.map(np.asarray, jax.jit(
      jax.value_and_grad(h2.h2_regularizer))(params))
  assert np.isfinite(value)
  for leaf in jax.tree.leaves(grads):
    assert np.all(np.isfinite(leaf))
  g = grads["temporal2"]["s5"]
  for name in ("B", "C", "log_step", "Lambda"):
    assert np.any(g[name] != 0), name
  assert g["Lambda"][0, 0] == 0  # clamped: no gradient through the clamp


def test_h2_of_module_equals_its_impulse_response(model_params):
  """discrete_system + (b) match the energy of what S5SSM actually outputs."""
  p = h = 4
  k = 300
  ssm = s5.S5SSM(state_dim=p, scan="sequential")
  u0 = np.zeros((k, h, h), np.float32)
  u0[0] = np.eye(h)  # one impulse per input
  x0 = np.zeros((h, p), np.complex64)
  params = dict(model_params["temporal"]["s5"])
  # Faster decay so that K steps hold the whole response; C unmasked.
  params["log_step"] = np.log(np.linspace(0.1, 0.4, p)).astype(np.float32)
  params["C"] = params["C"] + 0.1

  @jax.jit
  def run(params):
    y, _ = ssm.apply({"params": params}, u0, x0)
    y = y.at[0].add(-params["D"] * jnp.eye(h))  # drop D
    sys_ = h2.discrete_system(params)
    return (jnp.sum(y ** 2), h2.h2_norm_sq_real(*sys_),
            h2.band_energy(*sys_, band=(0, np.pi)))

  energy, full, band = run(params)
  np.testing.assert_allclose(full, energy, rtol=1e-4)
  np.testing.assert_allclose(band, energy, rtol=1e-4)
