"""H2 norms of S5 layers and the band-limited H2 regulariser.

Closed forms (docs/models.md, "The H2 regulariser") for a diagonal system
with P modes, H inputs and H outputs (D excluded: it is frequency-flat):

  (a) discrete H2, complex output:   Σ_ij M_ij / (1 - λ̄_i λ̄_j*)
  (b) real output y = Re(C̃x) (SSMS): (a) on the augmented 2P-mode system
      λᵃ = [λ̄; λ̄*], Bᵃ = [B̄; B̄*], Cᵃ = ½[C̃, C̃*]
  (c) band energy (1/π)∫_{ω1}^{ω2} ‖G(e^{jω})‖_F² dω of the real system, in
      closed form (log antiderivative) and by Gauss–Legendre quadrature
  (d) the continuous-time band energy of G(s) = Cᵃ(sI - Λᵃ)⁻¹Bᵃ

with M(Y, X)_ij = (YᴴY)_ji (XXᴴ)_ij. Frequencies are in rad/step for (a)–(c)
(Nyquist = π) and in rad per time unit of Λ for (d).

Numerics. Discrete poles enter as s = log λ̄ (Re s < 0): near-marginal
modes have |λ̄| within ~1e-7 of 1 after the Re λ <= -1e-4 clamp, where
1 - λ̄_iλ̄_j* computed from λ̄ in float32 is pure rounding; expm1 of s_i + s_j*
is exact to float32 precision. The log antiderivative of (c) is a 0/0 form for
such pairs (numerator and 1 - ab both vanish); `_arc_integral` rewrites it as
log1p(-ε/(1 - a e^{-jω}))/ε, which is accurate, and recovers the integer
branch winding (a resonance inside the band) from the plain formula, whose
absolute error is far below π. The regulariser uses this closed form: it is
exact for arbitrarily sharp in-band resonances (1 - |λ̄| ~ 1e-3 at init),
which a fixed-node quadrature resolves only with ~10⁴ nodes.
"""

from collections.abc import Mapping
from typing import Dict, Optional, Tuple

import jax
import jax.numpy as jnp
import numpy as np

from evdg.models import s5 as s5_lib

SSM_KEYS = ("Lambda", "B", "C", "D", "log_step")
DEFAULT_BAND = (np.pi / 2, np.pi)  # [π·bandlimit, π], bandlimit = 0.5.


# ---------------------------------------------------------------------------
# Elementwise helpers.
# ---------------------------------------------------------------------------


def _cexpm1(w: jax.Array) -> jax.Array:
  """exp(w) - 1 for complex w, accurate when |w| or Re w is tiny."""
  re, im = jnp.real(w), jnp.imag(w)
  real = jnp.expm1(re) * jnp.cos(im) - 2.0 * jnp.sin(0.5 * im) ** 2
  return jax.lax.complex(real, jnp.exp(re) * jnp.sin(im))


def gram_weights(c: jax.Array, b: jax.Array) -> jax.Array:
  """M(C, B)_ij = (CᴴC)_ji (BBᴴ)_ij.

  ‖C diag(g) B‖_F² = Σ_ij M_ij g_i g_j* for any mode weights g.

  Args:
    c: complex [H_out, P].
    b: complex [P, H_in].
  Returns:
    complex [P, P].
  """
  return (c.conj().T @ c).T * (b @ b.conj().T)


def augment_real(s: jax.Array, b: jax.Array, c: jax.Array,
                 conj_sym: bool = False):
  """The complex 2P-mode system whose output equals Re(C̃x) (or 2·Re).

  Args:
    s: complex [P] log discrete poles (or continuous poles: the map is the
      same).
    b: complex [P, H].
    c: complex [H, P].
    conj_sym: S5's conj_sym convention, output 2·Re(C̃x).
  Returns:
    (s_a [2P], b_a [2P, H], c_a [H, 2P]).
  """
  scale = 1.0 if conj_sym else 0.5
  return (jnp.concatenate([s, s.conj()]),
          jnp.concatenate([b, b.conj()], axis=0),
          scale * jnp.concatenate([c, c.conj()], axis=1))


def log_discrete_poles(lam: jax.Array, delta: jax.Array,
                       method: str = "bilinear") -> jax.Array:
  """s = log λ̄, computed without forming λ̄ (accurate for |λ̄| ≈ 1).

  Args:
    lam: complex64 [P] continuous poles (Re < 0).
    delta: float32 [P] step sizes.
    method: "bilinear" or "zoh" (as in `s5.discretize`).
  Returns:
    complex64 [P], exp(s) = Λ̄ of `s5.discretize`.
  """
  z = lam * delta
  if method == "zoh":
    return z
  if method != "bilinear":
    raise ValueError(f"discretization must be one of "
                     f"{s5_lib.DISCRETIZATIONS}, got {method!r}")
  x, y = jnp.real(z), jnp.imag(z)
  # |1+z/2|² - |1-z/2|² = 2x exactly, so Re s = ½ log1p(2x / |1 - z/2|²).
  re = 0.5 * jnp.log1p(2.0 * x / ((1.0 - 0.5 * x) ** 2 + (0.5 * y) ** 2))
  im = jnp.arctan2(0.5 * y, 1.0 + 0.5 * x) + jnp.arctan2(0.5 * y,
                                                          1.0 - 0.5 * x)
  return jax.lax.complex(re, im)


# ---------------------------------------------------------------------------
# (a), (b): full-band discrete H2.
# ---------------------------------------------------------------------------


def h2_norm_sq(s: jax.Array, b: jax.Array, c: jax.Array) -> jax.Array:
  """(a) Σ_k ‖C Λ̄ᵏ B‖_F² of x_k = Λ̄x_{k-1} + Bu_k, y = Cx (complex output).

  Args:
    s: complex64 [P] log discrete poles, Re s < 0.
    b: complex64 [P, H_in].
    c: complex64 [H_out, P].
  Returns:
    float32 scalar.
  """
  one_minus = -_cexpm1(s[:, None] + s.conj()[None, :])  # 1 - λ̄_i λ̄_j*
  return jnp.real(jnp.sum(gram_weights(c, b) / one_minus))


def h2_norm_sq_real(s: jax.Array, b: jax.Array, c: jax.Array,
                    conj_sym: bool = False) -> jax.Array:
  """(b) Σ_k ‖Re(C Λ̄ᵏ B)‖_F², the H2 norm² of the real-output SSMS layer.

  Args: as `h2_norm_sq`; conj_sym as `augment_real`.
  Returns:
    float32 scalar.
  """
  return h2_norm_sq(*augment_real(s, b, c, conj_sym))


# ---------------------------------------------------------------------------
# (c): band-limited discrete energy.
# ---------------------------------------------------------------------------


def _arc_integral(s: jax.Array, w1: float, w2: float) -> jax.Array:
  """∫_{w1}^{w2} dω / ((1 - a e^{-jω})(1 - b e^{jω})) for all mode pairs.

  a = λ̄_i = e^{s_i}, b = λ̄_j*; -π <= w1 < w2 <= π. Antiderivative
  F = [ω - j Log(1 - a e^{-jω}) + j Log(1 - b e^{jω})]/ε, ε = 1 - ab;
  accurate form: module docstring. The per-mode terms (1 - λ̄ e^{-jω} and its
  log; 1 - b e^{jω} is its conjugate) are computed once per mode, only ε and
  log1p per pair.

  Args:
    s: complex64 [M] log discrete poles, Re < 0.
    w1, w2: the arc, rad/step.
  Returns:
    complex64 [M, M], entry (i, j).
  """
  eps = -_cexpm1(s[:, None] + s.conj()[None, :])
  plain, stable = [], []
  for w in (w1, w2):
    one_minus = -_cexpm1(s - 1j * w)  # 1 - λ̄ e^{-jω}, per mode
    log_om = jnp.log(one_minus)
    plain.append(w - 1j * log_om[:, None] + 1j * log_om.conj()[None, :])
    stable.append(jnp.log1p(-eps / one_minus[:, None]))
  dl = stable[1] - stable[0]
  winding = jnp.round(jnp.real(plain[1] - plain[0] - 1j * dl) / (2 * np.pi))
  return (1j * dl + 2 * np.pi * jax.lax.stop_gradient(winding)) / eps


def check_band(band, upper: float = np.pi) -> Tuple[float, float]:
  """Validates 0 <= ω1 < ω2 <= upper and returns them as floats."""
  try:
    w1, w2 = (float(v) for v in band)
  except (TypeError, ValueError) as e:
    raise ValueError(f"band must be a pair (omega_lo, omega_hi), got "
                     f"{band!r}") from e
  if not 0.0 <= w1 < w2 <= upper:
    raise ValueError(f"band must satisfy 0 <= omega_lo < omega_hi <= "
                     f"{upper}, got {band!r}")
  return w1, w2


def band_energy(s: jax.Array, b: jax.Array, c: jax.Array,
                band=DEFAULT_BAND, conj_sym: bool = False) -> jax.Array:
  """(c) (1/π)∫_{ω1}^{ω2} ‖G(e^{jω})‖_F² dω of the real-output system, closed.

  G(z) = Re-part system of C(I - Λ̄z⁻¹)⁻¹B, i.e. y_k = Re(C x_k). The band
  (0, π) gives `h2_norm_sq_real`.

  Args:
    s: complex64 [P] log discrete poles, Re s < 0.
    b: complex64 [P, H].
    c: complex64 [H, P].
    band: (ω1, ω2) rad/step, 0 <= ω1 < ω2 <= π.
    conj_sym: as `augment_real`.
  Returns:
    float32 scalar.
  """
  w1, w2 = check_band(band)
  sa, ba, ca = augment_real(s, b, c, conj_sym)
  m = gram_weights(ca, ba)
  arc = _arc_integral(sa, w1, w2)
  # The spectrum of a real system is even: the [-ω2, -ω1] arc is the complex
  # conjugate of the [ω1, ω2] one, so (1/2π)·2·Re(...).
  return jnp.real(jnp.sum(m * arc)) / np.pi


def band_energy_quadrature(s: jax.Array, b: jax.Array, c: jax.Array,
                           band=DEFAULT_BAND, num_panels: int = 64,
                           order: int = 8,
                           conj_sym: bool = False) -> jax.Array:
  """(c) by composite Gauss–Legendre quadrature of ‖G(e^{jω})‖_F².

  Evaluates G = Cᵃ diag(1/(1 - λᵃe^{-jω})) Bᵃ directly at every node, so it
  is independent of the closed form. Accurate when the band holds no
  resonance much narrower than (ω2 - ω1)/num_panels.

  Args:
    s, b, c, band, conj_sym: as `band_energy`.
    num_panels: equal sub-intervals of the band.
    order: Gauss–Legendre nodes per panel.
  Returns:
    float32 scalar.
  """
  w1, w2 = check_band(band)
  if num_panels < 1 or order < 1:
    raise ValueError(f"num_panels and order must be >= 1, got {num_panels}, "
                     f"{order}")
  x, wq = np.polynomial.legendre.leggauss(order)
  edges = np.linspace(w1, w2, num_panels + 1)
  half = 0.5 * np.diff(edges)[:, None]
  nodes = (0.5 * (edges[:-1] + edges[1:])[:, None] + half * x).ravel()
  weights = (half * wq).ravel()
  sa, ba, ca = augment_real(s, b, c, conj_sym)
  nodes = jnp.asarray(nodes, jnp.float32)
  g = 1.0 / -_cexpm1(sa[None, :] - 1j * nodes[:, None])  # [K, 2P]
  resp = jnp.einsum("hp,kp,pi->khi", ca, g, ba)
  power = jnp.sum(jnp.abs(resp) ** 2, axis=(1, 2))
  return jnp.sum(jnp.asarray(weights, jnp.float32) * power) / np.pi


# ---------------------------------------------------------------------------
# (d): band-limited continuous-time energy.
# ---------------------------------------------------------------------------


def band_energy_continuous(lam: jax.Array, b: jax.Array, c: jax.Array,
                           band=(0.0, np.inf),
                           conj_sym: bool = False) -> jax.Array:
  """(d) (1/π)∫_{ω1}^{ω2} ‖G(jω)‖_F² dω, G(s) = real part of C(sI - Λ)⁻¹B.

  ω2 may be inf ("everything beyond ω1"); (0, inf) is the continuous H2
  norm², Σ_ij Mᵃ_ij · (-1/(λᵃ_i + λᵃ_j*)). For rad/step pass Δ⊙λ and Δ⊙B.

  Args:
    lam: complex64 [P] continuous poles, Re < 0 (1/time unit).
    b: complex64 [P, H].
    c: complex64 [H, P].
    band: (ω1, ω2), 0 <= ω1 < ω2 <= inf, rad per time unit.
    conj_sym: as `augment_real`.
  Returns:
    float32 scalar.
  """
  w1, w2 = check_band(band, upper=np.inf)
  la, ba, ca = augment_real(lam, b, c, conj_sym)
  a, bb = la[:, None], la.conj()[None, :]
  eps = a + bb

  # E(ω) = j[Log(jω - a) - Log(-jω - b)]/ε; the bracket D ≡ jπ - ℓ(ω) mod
  # 2πj with ℓ = log1p(-ε/(a - jω)), accurate as ε -> 0.
  def plain(w):
    return jnp.log(1j * w - a) - jnp.log(-1j * w - bb)

  def stable(w):
    return jnp.log1p(-eps / (a - 1j * w))

  if np.isinf(w2):
    d2_plain, l2 = 1j * np.pi, jnp.zeros_like(eps)
  else:
    d2_plain, l2 = plain(w2), stable(w2)
  dl = l2 - stable(w1)
  winding = jnp.round(jnp.imag(d2_plain - plain(w1) + dl) / (2 * np.pi))
  dd = -dl + 2j * np.pi * jax.lax.stop_gradient(winding)
  integral = 1j * dd / eps
  return jnp.real(jnp.sum(gram_weights(ca, ba) * integral)) / np.pi


# ---------------------------------------------------------------------------
# The regulariser over a Flax params tree.
# ---------------------------------------------------------------------------


def discrete_system(ssm_params: Mapping, step_scale: float = 1.0,
                    discretization: str = "bilinear",
                    max_real: Optional[float] = -1e-4):
  """The discretised system an S5SSM runs, from its params.

  Args:
    ssm_params: one S5SSM's params: Lambda [P, 2], B [P, H, 2], C [H, P, 2],
      log_step [P] (float32).
    step_scale: Δ multiplier (1.0 in training).
    discretization: "bilinear" or "zoh", as the module's field.
    max_real: clamp Re Λ <= max_real (SSMS leaves Λ unclipped; the H2 norm
      needs |λ̄| < 1). None = no clamp.
  Returns:
    (s complex64 [P] log poles, b_bar complex64 [P, H], c complex64 [H, P]).
  """
  lam_p = jnp.asarray(ssm_params["Lambda"], jnp.float32)
  re = lam_p[:, 0]
  if max_real is not None:
    re = jnp.minimum(re, max_real)
  lam = jax.lax.complex(re, lam_p[:, 1])
  b = s5_lib.as_complex(jnp.asarray(ssm_params["B"], jnp.float32))
  c = s5_lib.as_complex(jnp.asarray(ssm_params["C"], jnp.float32))
  delta = step_scale * jnp.exp(jnp.asarray(ssm_params["log_step"],
                                           jnp.float32))
  _, b_bar = s5_lib.discretize(lam, b, delta, discretization)
  return log_discrete_poles(lam, delta, discretization), b_bar, c


def find_ssm_params(params: Mapping, prefix: str = "") -> Dict[str, Mapping]:
  """Every S5SSM params dict in a (nested) Flax params tree.

  Args:
    params: a Mapping (dict/FrozenDict), e.g. variables["params"] or the
      whole variables dict.
    prefix: path prefix for the returned keys.
  Returns:
    {"path/to/s5": its params}, in tree order.
  """
  found = {}
  if not isinstance(params, Mapping):
    return found
  if all(k in params for k in SSM_KEYS):
    found[prefix or "/"] = params
    return found
  for k, v in params.items():
    found.update(find_ssm_params(v, f"{prefix}/{k}" if prefix else str(k)))
  return found


def h2_per_layer(params: Mapping, band=DEFAULT_BAND, step_scale: float = 1.0,
                 discretization: str = "bilinear",
                 max_real: Optional[float] = -1e-4,
                 method: str = "closed") -> Dict[str, jax.Array]:
  """Band-limited H2 energy of every S5SSM in `params` (for logging).

  Args: as `h2_regularizer` (without weight).
  Returns:
    {path: float32 scalar}.
  """
  check_band(band)
  if method not in ("closed", "quadrature"):
    raise ValueError(f"method must be 'closed' or 'quadrature', got "
                     f"{method!r}")
  energy = band_energy if method == "closed" else band_energy_quadrature
  out = {}
  for path, p in find_ssm_params(params).items():
    s, b_bar, c = discrete_system(p, step_scale, discretization, max_real)
    out[path] = energy(s, b_bar, c, band)
  return out


def h2_regularizer(params: Mapping, band=DEFAULT_BAND, weight: float = 1.0,
                   step_scale: float = 1.0, discretization: str = "bilinear",
                   max_real: Optional[float] = -1e-4,
                   method: str = "closed") -> jax.Array:
  """weight · Σ over S5 layers of (1/π)∫_band ‖G_layer(e^{jω})‖_F² dω.

  Penalises each layer's response (C̃, B̄, Λ̄; D excluded) in the band of
  discrete frequencies the training config names (default [π/2, π] rad/step,
  the same 0.25 cycles/step cut as SSMS's init mask).

  Args:
    params: a Flax params tree holding any number of S5SSM param dicts.
    band: (ω_lo, ω_hi) rad/step, 0 <= ω_lo < ω_hi <= π.
    weight: λ_H2 multiplier.
    step_scale, discretization: as the S5 modules (not stored in params).
    max_real: Re Λ clamp (see `discrete_system`).
    method: "closed" (default; exact for sharp resonances) or "quadrature".
  Returns:
    float32 scalar (0.0 if the tree holds no S5SSM).
  """
  per_layer = h2_per_layer(params, band, step_scale, discretization,
                           max_real, method)
  total = sum(per_layer.values(), jnp.asarray(0.0, jnp.float32))
  return weight * total
