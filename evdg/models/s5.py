"""The S5 temporal layer of SSMS (S5-ViT): HiPPO init, scan, S5SSM, S5Block.

A diagonal complex state-space model run independently at every pixel of a
feature map (shared weights), as in SSMS (docs/models.md, "SSMS"):

  x_t = Λ̄ ⊙ x_{t-1} + B̄ u_t,     y_t = Re(C̃ x_t) + D ⊙ u_t,

with P complex modes (no conjugate symmetry, P = H in SSMS), Λ from the
HiPPO-LegS DPLR diagonalisation, bilinear discretisation by default (ZOH
available) and a learnable per-mode timescale Δ = step_scale · exp(log_step).

Two differences from the released SSMS code, both deliberate:
- The state is carried across chunks (docs/models.md, "Things that are easy
  to get wrong"): the first scan element is (a_0, b_0) = (Λ̄, Λ̄ ⊙ x_prev +
  B̄ u_0). SSMS multiplies x_prev into a_0, which the scan's b-output never
  sees, so every chunk restarts from zero; `carry_bug=True` reproduces that.
- A per-sequence reset mask zeroes the carried factor a_t at reset steps, so
  resets work inside the associative scan.

Shapes: L time steps, N = B·h·w independent sequences, H features, P modes.
"""

import functools
from typing import Optional, Tuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import linen as nn

from evdg.models import init as init_lib

SCANS = ("associative", "sequential", "unrolled")
DISCRETIZATIONS = ("bilinear", "zoh")
LN_EPS = 1e-5  # PyTorch LayerNorm default (Flax's is 1e-6).


# ---------------------------------------------------------------------------
# HiPPO-LegS initialisation (numpy, float64, done once per P).
# ---------------------------------------------------------------------------


def hippo_legs_normal(p: int) -> np.ndarray:
  """The normal part S = A + p pᵀ of the HiPPO-LegS matrix.

  A_nk = -sqrt((2n+1)(2k+1)) for n > k, -(n+1) on the diagonal, 0 above;
  p_n = sqrt(n + 1/2). S = -I/2 + (a real skew-symmetric matrix).

  Args:
    p: state size P (>= 1).
  Returns:
    float64 [P, P].
  """
  n = np.arange(p)
  r = np.sqrt(2 * n + 1.0)
  a = -(np.tril(r[:, None] * r[None, :]) - np.diag(n))
  q = np.sqrt(n + 0.5)
  return a + q[:, None] * q[None, :]


@functools.lru_cache(maxsize=32)
def _dplr_hippo_cached(p: int) -> Tuple[np.ndarray, np.ndarray]:
  s = hippo_legs_normal(p)
  diag = np.diagonal(s)
  # The skew part K = S - diag(S) gives -iK Hermitian; its eigenvectors
  # diagonalise S exactly because diag(S) is the constant -1/2. (SSMS calls
  # eigh(-iS), which reads only the lower triangle and the real part of the
  # diagonal, i.e. exactly this matrix.)
  lam_im, v = np.linalg.eigh(-1j * (s - np.diag(diag)))
  lam = np.mean(diag) + 1j * lam_im
  return lam, v


def make_dplr_hippo(p: int) -> Tuple[np.ndarray, np.ndarray]:
  """Diagonalised HiPPO-LegS: S = V diag(Λ) Vᴴ with V unitary.

  Args:
    p: state size P (>= 1).
  Returns:
    (lam, v): complex128 [P] eigenvalues (Re = -1/2 for every mode, Im in ±
    pairs, ascending) and complex128 [P, P] unitary eigenvectors (columns).
  """
  if p < 1:
    raise ValueError(f"state size must be >= 1, got {p}")
  lam, v = _dplr_hippo_cached(int(p))
  return lam.copy(), v.copy()


# ---------------------------------------------------------------------------
# Discretisation.
# ---------------------------------------------------------------------------


def discretize_bilinear(lam: jax.Array, b_tilde: jax.Array,
                        delta: jax.Array) -> Tuple[jax.Array, jax.Array]:
  """Bilinear (Tustin) discretisation, per mode.

  Λ̄ = (1 - ΔΛ/2)⁻¹ (1 + ΔΛ/2),  B̄ = (1 - ΔΛ/2)⁻¹ Δ B̃.

  Args:
    lam: complex64 [P] continuous-time poles (1/time unit of Δ).
    b_tilde: complex64 [P, H] input matrix in the eigenbasis.
    delta: float32 [P] step sizes.
  Returns:
    (lam_bar complex64 [P], b_bar complex64 [P, H]).
  """
  bl = 1.0 / (1.0 - 0.5 * delta * lam)
  lam_bar = bl * (1.0 + 0.5 * delta * lam)
  b_bar = (bl * delta)[:, None] * b_tilde
  return lam_bar, b_bar


def discretize_zoh(lam: jax.Array, b_tilde: jax.Array,
                   delta: jax.Array) -> Tuple[jax.Array, jax.Array]:
  """Zero-order-hold discretisation, per mode.

  Λ̄ = exp(ΛΔ),  B̄ = Λ⁻¹ (Λ̄ - 1) B̃.

  Args:
    lam: complex64 [P] continuous-time poles (nonzero).
    b_tilde: complex64 [P, H].
    delta: float32 [P] step sizes.
  Returns:
    (lam_bar complex64 [P], b_bar complex64 [P, H]).
  """
  lam_bar = jnp.exp(lam * delta)
  b_bar = ((lam_bar - 1.0) / lam)[:, None] * b_tilde
  return lam_bar, b_bar


def discretize(lam, b_tilde, delta, method: str = "bilinear"):
  """Dispatches to `discretize_bilinear` or `discretize_zoh` (same Args)."""
  if method == "bilinear":
    return discretize_bilinear(lam, b_tilde, delta)
  if method == "zoh":
    return discretize_zoh(lam, b_tilde, delta)
  raise ValueError(
      f"discretization must be one of {DISCRETIZATIONS}, got {method!r}")


# ---------------------------------------------------------------------------
# The linear recurrence x_t = a_t x_{t-1} + b_t from x_{-1} = 0.
# ---------------------------------------------------------------------------


def _combine(e_i, e_j):
  """(a_i, b_i) • (a_j, b_j) = (a_j a_i, a_j b_i + b_j): apply i, then j."""
  a_i, b_i = e_i
  a_j, b_j = e_j
  return a_j * a_i, a_j * b_i + b_j


def linear_recurrence(a: jax.Array, b: jax.Array,
                      scan: str = "associative") -> jax.Array:
  """All states of x_t = a_t ⊙ x_{t-1} + b_t, x_{-1} = 0, over axis 0.

  An initial state x_prev is folded in by the caller as b_0 += a_0 ⊙ x_prev.

  Args:
    a: complex64 [L, ...] multiplicative factors (broadcastable to b).
    b: complex64 [L, ...] additive terms.
    scan: "associative" (`lax.associative_scan`, O(log L) depth, for
      accelerators), "sequential" (`lax.scan`, faster on CPU) or "unrolled"
      (a Python loop over the static L, fastest inside CPU training steps).
  Returns:
    complex64 [L, ...] states x_0 .. x_{L-1}.
  """
  a = jnp.broadcast_to(a, b.shape)
  if scan == "associative":
    _, x = jax.lax.associative_scan(_combine, (a, b), axis=0)
    return x
  if scan == "sequential":
    def step(x, ab):
      x = ab[0] * x + ab[1]
      return x, x
    _, x = jax.lax.scan(step, jnp.zeros_like(b[0]), (a, b))
    return x
  if scan == "unrolled":
    xs = [b[0]]
    for t in range(1, b.shape[0]):
      xs.append(a[t] * xs[-1] + b[t])
    return jnp.stack(xs)
  raise ValueError(f"scan must be one of {SCANS}, got {scan!r}")


def apply_ssm(lam_bar: jax.Array, b_bar: jax.Array, c_tilde: jax.Array,
              d: jax.Array, u: jax.Array, x_prev: jax.Array,
              reset: Optional[jax.Array] = None, scan: str = "associative",
              carry_bug: bool = False) -> Tuple[jax.Array, jax.Array]:
  """Runs the discretised diagonal SSM over a chunk of L steps.

  x_t = (1 - r_t) Λ̄ ⊙ x_{t-1} + B̄ u_t,  y_t = Re(C̃ x_t) + D ⊙ u_t,
  with x_{-1} = x_prev (or 0 under `carry_bug`).

  Args:
    lam_bar: complex64 [P] discrete poles.
    b_bar: complex64 [P, H].
    c_tilde: complex64 [H, P].
    d: float32 [H] feed-through.
    u: float32 [L, N, H] inputs of N independent sequences.
    x_prev: complex64 [N, P] state after the previous chunk.
    reset: bool [L, N] or None; True at step t zeroes that sequence's state
      before step t.
    scan: see `linear_recurrence`.
    carry_bug: reproduce SSMS, where x_prev has no effect (docs/models.md).
  Returns:
    (y float32 [L, N, H], x_last complex64 [N, P]).
  """
  u = u.astype(jnp.float32)
  # B̄u as two real matmuls: cheaper than a complex matmul of a real input.
  bu = jax.lax.complex(u @ jnp.real(b_bar).T, u @ jnp.imag(b_bar).T)
  a = jnp.broadcast_to(lam_bar, bu.shape)
  if reset is not None:
    keep = 1.0 - reset.astype(jnp.float32)
    a = a * keep[..., None]
  if not carry_bug:
    # The correct injection: b_0 = a_0 ⊙ x_prev + B̄u_0 (a_0 already holds
    # the reset factor, so a reset at t = 0 drops x_prev too).
    bu = bu.at[0].add(a[0] * x_prev.astype(bu.dtype))
  x = linear_recurrence(a, bu, scan)
  y = (jnp.real(x) @ jnp.real(c_tilde).T - jnp.imag(x) @ jnp.imag(c_tilde).T
       + d * u)
  return y, x[-1]


# ---------------------------------------------------------------------------
# Parameter initialisers.
# ---------------------------------------------------------------------------


def log_step_init(dt_min: float = 1e-3, dt_max: float = 1e-1):
  """log Δ ~ U[log dt_min, log dt_max), float32 [P]."""
  def init(key, shape, dtype=jnp.float32):
    return jax.random.uniform(key, shape, dtype, np.log(dt_min),
                              np.log(dt_max))
  return init


def frequency_mask(log_step: jax.Array, lam_im: jax.Array,
                   bandlimit: float) -> jax.Array:
  """SSMS's init-time mask of C's state columns (docs/models.md, "SSMS").

  f_p = exp(log_step_p) |Im Λ_p| / 2π (cycles/step) is kept iff f_p <
  bandlimit / 2. step_scale cancels in SSMS's formula, so it is absent here.

  Args:
    log_step: float32 [P].
    lam_im: float32 [P] imaginary parts of Λ.
    bandlimit: float, fraction of the Nyquist rate (0.5 -> 0.25 cycles/step).
  Returns:
    float32 [P] in {0, 1}.
  """
  freqs = jnp.exp(log_step) * jnp.abs(lam_im) / (2 * np.pi)
  return (freqs < 0.5 * bandlimit).astype(jnp.float32)


def as_complex(t: jax.Array) -> jax.Array:
  """float32 [..., 2] (re, im) parameter -> complex64 [...]."""
  return jax.lax.complex(t[..., 0], t[..., 1])


def _as_real(t: jax.Array) -> jax.Array:
  return jnp.stack([jnp.real(t), jnp.imag(t)], axis=-1)


# ---------------------------------------------------------------------------
# Modules.
# ---------------------------------------------------------------------------


class S5SSM(nn.Module):
  """The SSMS S5 layer (no conjugate symmetry, one HiPPO block of size P).

  Parameters (real float32 tensors, names as in SSMS):
    Lambda [P, 2] (re, im) of Λ, unclipped; B [P, H, 2] = V⁻¹ B₀ with B₀
    LeCun-normal (fan_in P); C [H, P, 2] = C₀ V with C₀'s real and imaginary
    parts LeCun-normal on [H, P, 2] (fan_in P·H), then masked; D [H] ~
    U[0, 1); log_step [P] ~ U[log dt_min, log dt_max).

  Attributes:
    state_dim: P.
    step_scale: multiplies Δ at run time (e.g. f_train / f_test).
    bandlimit: init mask of C (None = no mask).
    discretization: "bilinear" (SSMS) or "zoh" (S5's default).
    scan: see `linear_recurrence`.
    carry_bug: reproduce SSMS's dropped state (default False).
    dt_min, dt_max: range of the initial Δ.

  Call: (u float32 [L, N, H], x_prev complex64 [N, P], reset bool [L, N] or
  None) -> (y float32 [L, N, H], x_last complex64 [N, P]).
  """
  state_dim: int
  step_scale: float = 1.0
  bandlimit: Optional[float] = 0.5
  discretization: str = "bilinear"
  scan: str = "associative"
  carry_bug: bool = False
  dt_min: float = 1e-3
  dt_max: float = 1e-1

  @nn.compact
  def __call__(self, u, x_prev, reset=None):
    p, h = self.state_dim, u.shape[-1]
    if self.discretization not in DISCRETIZATIONS:
      raise ValueError(f"discretization must be one of {DISCRETIZATIONS}, "
                       f"got {self.discretization!r}")
    if self.scan not in SCANS:
      raise ValueError(f"scan must be one of {SCANS}, got {self.scan!r}")
    lam0, v = make_dplr_hippo(p)
    lam_init = np.stack([lam0.real, lam0.imag], -1).astype(np.float32)

    lam = self.param("Lambda", lambda key, shape: jnp.asarray(lam_init),
                     (p, 2))
    log_step = self.param("log_step", log_step_init(self.dt_min, self.dt_max),
                          (p,))
    lecun = nn.initializers.lecun_normal()

    def b_init(key, shape):
      b0 = lecun(key, shape[:2], jnp.float32).astype(jnp.complex64)
      return _as_real(jnp.asarray(v.conj().T, jnp.complex64) @ b0)

    def c_init(key, shape):
      c = as_complex(lecun(key, shape, jnp.float32)) @ jnp.asarray(
          v, jnp.complex64)
      if self.bandlimit is not None:
        # log_step is the freshly initialised value here: init only.
        c = c * frequency_mask(log_step, lam_init[:, 1], self.bandlimit)
      return _as_real(c)

    b = self.param("B", b_init, (p, h, 2))
    c = self.param("C", c_init, (h, p, 2))
    d = self.param("D", nn.initializers.uniform(1.0), (h,))

    delta = self.step_scale * jnp.exp(log_step)
    lam_bar, b_bar = discretize(as_complex(lam), as_complex(b), delta,
                                self.discretization)
    return apply_ssm(lam_bar, b_bar, as_complex(c), d, u, x_prev, reset,
                     scan=self.scan, carry_bug=self.carry_bug)


def _geglu(v):
  x, gates = jnp.split(v, 2, axis=-1)
  return x * nn.gelu(gates, approximate=False)


class S5Block(nn.Module):
  """SSMS's S5Block over a chunk of feature maps, every pixel a sequence.

  z = LN₁(x);  a = GELU(S5(z)) + z;  w = LN₂(a);
  out = W_dec(GEGLU(W_enc w)) + w   (W_enc H -> 2H, W_dec H -> H, no bias).
  Residuals add the *normalised* inputs, as in SSMS. Parameter count
  4PH + 3P + 3H² + 5H.

  Attributes:
    dim: H = C, the channel count.
    state_dim: P.
    step_scale, scan, carry_bug, bandlimit, discretization, dt_min, dt_max:
      see S5SSM.

  Call: (x float32 [L, B, h, w, dim], state complex64 [B, h, w, P], reset
  bool [L, B] or None) -> (y float32 [L, B, h, w, dim], new_state complex64
  [B, h, w, P]).
  """
  dim: int
  state_dim: int
  step_scale: float = 1.0
  scan: str = "associative"
  carry_bug: bool = False
  bandlimit: Optional[float] = 0.5
  discretization: str = "bilinear"
  dt_min: float = 1e-3
  dt_max: float = 1e-1

  @nn.compact
  def __call__(self, x, state, reset=None):
    if self.scan not in SCANS:
      raise ValueError(f"scan must be one of {SCANS}, got {self.scan!r}")
    if self.discretization not in DISCRETIZATIONS:
      raise ValueError(f"discretization must be one of {DISCRETIZATIONS}, "
                       f"got {self.discretization!r}")
    if x.ndim != 5 or x.shape[-1] != self.dim:
      raise ValueError(f"x must be [L, B, h, w, {self.dim}], got {x.shape}")
    l, bsz, hh, ww, c = x.shape
    if state.shape != (bsz, hh, ww, self.state_dim):
      raise ValueError(f"state must be {(bsz, hh, ww, self.state_dim)}, got "
                       f"{state.shape}")
    if reset is not None and reset.shape != (l, bsz):
      raise ValueError(f"reset must be {(l, bsz)}, got {reset.shape}")
    n = bsz * hh * ww
    z = nn.LayerNorm(epsilon=LN_EPS, name="attn_norm")(x)
    r = None
    if reset is not None:
      r = jnp.broadcast_to(reset[:, :, None], (l, bsz, hh * ww)).reshape(l, n)
    ys, x_last = S5SSM(
        self.state_dim, step_scale=self.step_scale, bandlimit=self.bandlimit,
        discretization=self.discretization, scan=self.scan,
        carry_bug=self.carry_bug, dt_min=self.dt_min, dt_max=self.dt_max,
        name="s5")(z.reshape(l, n, c), state.reshape(n, self.state_dim), r)
    # ys is float32 (the S5 parameters stay float32 under mixed precision,
    # evdg.training.precision); the block goes on in z's dtype.
    a = nn.gelu(ys.reshape(x.shape).astype(z.dtype), approximate=False) + z
    w = nn.LayerNorm(epsilon=LN_EPS, name="ff_norm")(a)
    f = nn.Dense(2 * c, use_bias=False, kernel_init=init_lib.torch_kernel_init,
                 name="ff_enc")(w)
    out = nn.Dense(c, use_bias=False, kernel_init=init_lib.torch_kernel_init,
                   name="ff_dec")(_geglu(f)) + w
    return out, x_last.reshape(state.shape)


def s5_initial_state(batch: int, h: int, w: int, state_dim: int) -> jax.Array:
  """The zero S5 state of a batch of feature maps.

  Args:
    batch, h, w: batch size and feature-map size of the stage.
    state_dim: P.
  Returns:
    complex64 zeros [batch, h, w, state_dim].
  """
  for name, val in (("batch", batch), ("h", h), ("w", w),
                    ("state_dim", state_dim)):
    if int(val) < 1:
      raise ValueError(f"{name} must be >= 1, got {val}")
  return jnp.zeros((batch, h, w, state_dim), jnp.complex64)
