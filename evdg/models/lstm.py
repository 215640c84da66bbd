"""RVT's per-pixel (1x1-conv) LSTM, run over a chunk of L time steps.

RVT's `DWSConvLSTM2d` with `dws_conv=False` is an LSTM applied independently
at every pixel: the gates come from one 1x1 conv with bias on [x_t, h_{t-1}]
(2C -> 4C); the first 3C go through a sigmoid and split in the order
(f, i, o), the last C through tanh (g):
  c_t = f * c_{t-1} + i * g,   h_t = o * tanh(c_t).
See docs/models.md, "The RVT backbone".

Speed: the 2C -> 4C kernel is stored as one [2C, 4C] matrix (same parameters
as the reference) but applied as x @ W[:C] for all L steps in one matmul plus
h @ W[C:] per step, so only the recurrent half is inside the time loop. The
loop over L is a Python loop by default (lax.scan in a CPU training step is
3-6x slower; docs/architecture.md, "Performance notes") or a `lax.scan`
(`use_scan=True`, for long inference streams); both give the same numbers.

Temporal-layer interface shared with S5Block (evdg/models/s5.py):
  y, new_state = layer(x, state, reset)
x float32 [L, B, h, w, C]; reset bool [L, B] (True at step t for sequence b:
that sequence's state is zeroed before step t); y [L, B, h, w, C]; state a
pytree with leaves [B, h, w, ...].
"""

from typing import Tuple

import jax
import jax.numpy as jnp
from flax import linen as nn

from evdg.models import init as init_lib

LstmState = Tuple[jax.Array, jax.Array]


def lstm_initial_state(batch: int, height: int, width: int,
                       dim: int) -> LstmState:
  """Zero LSTM state.

  Args:
    batch: B.
    height, width: feature-map size (h, w) of the stage.
    dim: channels C.
  Returns:
    (h, c), each float32 zeros [B, height, width, dim].
  """
  shape = (batch, height, width, dim)
  # Two distinct buffers: a train step that donates its state must not see
  # the same array twice.
  return (jnp.zeros(shape, jnp.float32), jnp.zeros(shape, jnp.float32))


def _reset_state(state: LstmState, reset_t: jax.Array) -> LstmState:
  """Zeroes the state of the sequences with reset_t True ([B] bool)."""
  keep = ~reset_t[:, None, None, None]
  return tuple(jnp.where(keep, s, 0.0) for s in state)


# Whether `_cell` splits the gates with `split_gates` (a concatenate in the
# backward pass); False only to measure or test against plain slicing.
SPLIT_GATES = True


@jax.custom_vjp
def split_gates(gates: jax.Array) -> Tuple[jax.Array, ...]:
  """The four C-wide channel blocks of the gates, (f, i, o, g).

  The same values as slicing `gates[..., k C:(k + 1) C]`; only the
  gradient is built differently: one concatenate of the four cotangents,
  where autodiff of the slices pads each back to 4C and adds the four.
  XLA:CPU emits each padded operand with a per-element bounds branch, and
  those add-of-pad fusions made most of the LSTM's backward pass (measured:
  benchmarks/RESULTS.md, 2026-12-17, "the default training step").

  Args:
    gates: [..., 4C].
  Returns:
    (f, i, o, g) pre-activations, each [..., C].
  """
  dim = gates.shape[-1] // 4
  return tuple(gates[..., k * dim:(k + 1) * dim] for k in range(4))


def _split_gates_fwd(gates):
  return split_gates(gates), None


def _split_gates_bwd(_, cotangents):
  return (jnp.concatenate(cotangents, axis=-1),)


split_gates.defvjp(_split_gates_fwd, _split_gates_bwd)


def _cell(gx_t: jax.Array, state: LstmState,
          kernel_h: jax.Array) -> LstmState:
  """One LSTM step given the input part of the gates.

  Args:
    gx_t: [B, h, w, 4C], x_t @ W_x + bias.
    state: (h, c), each [B, h, w, C].
    kernel_h: [C, 4C], the recurrent half of the gate kernel.
  Returns:
    (h_t, c_t).
  """
  h, c = state
  dim = h.shape[-1]
  gates = gx_t + jnp.dot(h, kernel_h)
  if SPLIT_GATES:
    f, i, o, g = split_gates(gates)
    f, i, o = jax.nn.sigmoid(f), jax.nn.sigmoid(i), jax.nn.sigmoid(o)
  else:
    sig = jax.nn.sigmoid(gates[..., :3 * dim])
    f, i, o = sig[..., :dim], sig[..., dim:2 * dim], sig[..., 2 * dim:]
    g = gates[..., 3 * dim:]
  g = jnp.tanh(g)
  c = f * c + i * g
  return (o * jnp.tanh(c), c)


class ConvLSTM1x1(nn.Module):
  """Per-pixel LSTM over L steps.

  Attributes:
    dim: channels C (input = hidden = cell).
    use_scan: run the time loop as `lax.scan` instead of a Python loop.
  """
  dim: int
  use_scan: bool = False

  @nn.compact
  def __call__(self, x: jax.Array, state: LstmState,
               reset: jax.Array) -> Tuple[jax.Array, LstmState]:
    """Runs the LSTM over a chunk.

    Args:
      x: float32 [L, B, h, w, C].
      state: (h, c), each float32 [B, h, w, C].
      reset: bool [L, B].
    Returns:
      (y, new_state): y float32 [L, B, h, w, C] = h_t for every step;
      new_state = (h_L, c_L).
    """
    c = self.dim
    if x.ndim != 5 or x.shape[-1] != c:
      raise ValueError(f"ConvLSTM1x1(dim={c}) expects [L, B, h, w, {c}], "
                       f"got {x.shape}")
    if reset.shape != x.shape[:2]:
      raise ValueError(f"reset must be [L, B] = {x.shape[:2]}, got "
                       f"{reset.shape}")
    # One 1x1 conv on [x, h] (fan_in 2C), as in the reference.
    kernel = self.param("kernel", init_lib.torch_kernel_init, (2 * c, 4 * c),
                        jnp.float32)
    bias = self.param("bias", init_lib.torch_bias_init(2 * c), (4 * c,),
                      jnp.float32)
    gx = jnp.dot(x, kernel[:c]) + bias
    kernel_h = kernel[c:]
    reset = reset.astype(bool)

    if self.use_scan:
      def step(carry, inputs):
        gx_t, reset_t = inputs
        carry = _cell(gx_t, _reset_state(carry, reset_t), kernel_h)
        return carry, carry[0]
      state, ys = jax.lax.scan(step, tuple(state), (gx, reset))
      return ys, state

    ys = []
    state = tuple(state)
    for t in range(x.shape[0]):
      state = _cell(gx[t], _reset_state(state, reset[t]), kernel_h)
      ys.append(state[0])
    return jnp.stack(ys), state
