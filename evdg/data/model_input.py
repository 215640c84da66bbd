"""What the detector sees, made inside jit from a collated batch.

Training and evaluation share these two steps:

* `event_histograms`: the padded events of every (row, step) of a batch
  (`input_pipeline.collate`: int32 microseconds from each window's start)
  -> stacked histograms, float32 [B, L, H, W, 2 * n_bins] (NHWC per step);
  a batch from a source that supplies its histograms ready made (RVT's
  preprocessed data) has `histograms` uint8 [B, L, 2 n_bins, H, W]
  instead, which are only transposed and cast;
* `simulated_histograms`: a batch from a source that gives frames instead
  of events (in-step simulation, `data_pipeline.randomized_source`) ->
  the rows' stacked histograms, simulated inside the step with each row's
  sensor setting and carried simulator state;
* `reset_mask`: which rows start a new sequence -> the per-step reset flags
  the recurrent detector takes.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from evdg.events import histogram
from evdg.events import sim_histogram


def event_histograms(batch, *, height: int, width: int, n_bins: int,
                     clip: int, binning: str,
                     dtype: jnp.dtype | None = jnp.float32) -> jax.Array:
  """Padded events [B, L, N] -> model input [B, L, H, W, 2*n_bins].

  Args:
    batch: a collated batch with `events` ({t, x, y, p, valid}, each
      [B, L, N]) and `window_us` (int32 [B, L] window lengths), or with
      given `histograms` (uint8 [B, L, 2 n_bins, H, W], used as stored:
      `clip` and `binning` were the preprocessing's business).
    height, width: the input size in pixels.
    n_bins, clip, binning: the histogram settings (`config.data`).
    dtype: of the result, float32 (what the detector takes), or None for
      the counts as made (uint8; given histograms keep their dtype): the
      training step augments those, a quarter of the bytes, and casts
      after.

  Raises:
    ValueError: given histograms whose shape is not [.., 2 n_bins, height,
      width] (at trace time; the data source checks this first, with the
      file's name).
  """
  if "histograms" in batch:
    given = batch["histograms"]
    want = (2 * n_bins, height, width)
    if tuple(given.shape[2:]) != want:
      raise ValueError(f"given histograms are [C, H, W] = "
                       f"{tuple(given.shape[2:])}, the model expects "
                       f"{want} (data.n_bins={n_bins})")
    return jnp.moveaxis(given, 2, -1).astype(dtype or given.dtype)
  hist = histogram.stacked_histogram_batch(
      batch["events"], batch["window_us"], height=height, width=width,
      n_bins=n_bins, clip=clip, binning=binning, channels_last=True)
  return hist if dtype is None else hist.astype(dtype)


def simulated_histograms(states: sim_histogram.SimState, sim, reset, *,
                         geometry, n_bins: int, clip: int):
  """The rows' stacked histograms simulated from their frames, in the step.

  A row that starts (`reset`) begins from its first frame: its state is
  `init_state` of that frame (the frame before the row's first window) at
  that frame's time, as the sensor of a sequence that starts there. For a
  stream row at the start of its sequence this is the offline
  simulation's start, and carrying `states` from one step to the next
  makes the stream exactly the offline simulation (tested); a random row
  starting mid-sequence begins with the sensor switched on at its first
  frame instead of after the whole sequence before it.

  Args:
    states: the rows' `SimState`s (leading [B]) after their previous chunk.
    sim: the batch's `sim` block (`input_pipeline.collate` of frame
      examples): idx int32 [L, P, M] / val uint8 [L, P, M] the changes of
      all rows (`sim_histogram.batch_deltas`), times int32 [B, L, P] the
      frame times, first uint8 [B, Hs, Ws] and first_time int32 [B] the
      frame before each row's chunk, and the rows' settings
      pos_threshold / neg_threshold / refractory_us uint32 [B, 2].
    reset: bool [B] rows that start a sequence.
    geometry: the source's `SimGeometry` (sensor size, scale, window,
      log_eps; static).
    n_bins, clip: the histogram settings (`config.data`).

  Returns:
    (uint8 [B, L, 2 * n_bins, H, W] counts, as a source's given
    `histograms`; the rows' new states).
  """
  g = geometry
  states = start_states(states, sim, reset, geometry=g)
  settings = sim_histogram.Setting(sim["pos_threshold"], sim["neg_threshold"],
                                   sim["refractory_us"])
  hist, states = sim_histogram.simulate_rows(
      states, sim["idx"], sim["val"], sim["times"], settings,
      jnp.asarray(sim_histogram.log_table(g.log_eps)),
      sensor_width=g.sensor_width, window_us=g.window_us, scale=g.scale,
      n_bins=n_bins, clip=clip)
  return hist, states


def start_states(states: sim_histogram.SimState, sim, reset, *, geometry
                 ) -> sim_histogram.SimState:
  """The rows' simulator states before their chunk: a row that starts
  (`reset`, bool [B]) from its first frame (`sim["first"]` uint8 [B, Hs,
  Ws] at `sim["first_time"]` int32 [B] µs), the others as carried
  (`simulated_histograms`)."""
  g = geometry
  h, w = g.sensor_height // g.scale, g.sensor_width // g.scale
  table = jnp.asarray(sim_histogram.log_table(g.log_eps))
  fresh = jax.vmap(lambda f: sim_histogram.init_state(
      f, table, height=h, width=w))(sim["first"])
  fresh = fresh._replace(time=sim["first_time"])
  start = lambda a, b: jnp.where(
      reset.reshape((-1,) + (1,) * (a.ndim - 1)), a, b)
  return jax.tree.map(start, fresh, states)


def reset_mask(reset_rows: jax.Array, seq_len: int) -> jax.Array:
  """bool [B] 'reset before the chunk' -> bool [L, B] (True only at l=0)."""
  first = jnp.arange(seq_len)[:, None] == 0
  return first & reset_rows[None, :]
