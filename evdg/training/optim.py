"""The optimiser of RVT/SSMS: value clipping, Adam, a linear two-phase
one-cycle schedule.

RVT uses PyTorch's OneCycleLR with `anneal_strategy='linear'`,
`div_factor=20` and an end LR of lr/1e4: linear from lr/20 to lr over the
warm-up, then linear down to lr/1e4 at the last step. optax's
`linear_onecycle_schedule` is a three-phase schedule with another shape, so
the schedule is two joined linear pieces.

RVT trains without weight decay; `weight_decay` > 0 switches Adam for AdamW
(decoupled decay, scaled by the schedule's learning rate) on the weight
matrices and convolution kernels only (arrays of rank >= 2): biases,
normalisation scales and LayerScale gammas are not pulled towards zero.
"""

from __future__ import annotations

import jax
import optax


def onecycle_schedule(peak_lr: float, total_steps: int, warmup_steps: int,
                      div_factor: float = 20.0,
                      final_div_factor: float = 1e4) -> optax.Schedule:
  """Linear warm-up from peak/div to peak, then linear to peak/final_div.

  Args:
    peak_lr: the maximum learning rate.
    total_steps: number of optimiser steps; the last one (total_steps - 1)
      gets peak_lr / final_div_factor.
    warmup_steps: the step at which the peak is reached (RVT: 1999 of 400k).
    div_factor: start LR = peak_lr / div_factor.
    final_div_factor: end LR = peak_lr / final_div_factor.
  Returns:
    An optax schedule, step -> learning rate.
  """
  if total_steps < 2:
    return optax.constant_schedule(peak_lr)
  warmup_steps = max(1, min(int(warmup_steps), total_steps - 1))
  up = optax.linear_schedule(peak_lr / div_factor, peak_lr, warmup_steps)
  down = optax.linear_schedule(peak_lr, peak_lr / final_div_factor,
                               max(total_steps - 1 - warmup_steps, 1))
  return optax.join_schedules([up, down], boundaries=[warmup_steps])


def make_optimizer(config, total_steps: int
                   ) -> tuple[optax.GradientTransformation, optax.Schedule]:
  """`chain(clip(clip_value), adam(onecycle))` from a config block with
  fields lr, warmup_steps, div_factor, final_div_factor, clip_value, b1, b2,
  eps and optionally weight_decay (AdamW on rank >= 2 arrays when > 0);
  `total_steps` is the length of the run."""
  sched = onecycle_schedule(config.lr, total_steps,
                            config.warmup_steps, config.div_factor,
                            config.final_div_factor)
  parts = []
  if config.clip_value and config.clip_value > 0:
    # RVT clips gradients by value (element-wise), not by global norm.
    parts.append(optax.clip(config.clip_value))
  wd = float(config.get("weight_decay", 0.0))
  if wd > 0:
    parts.append(optax.adamw(sched, b1=config.b1, b2=config.b2,
                             eps=config.eps, weight_decay=wd,
                             mask=decay_mask))
  else:
    # Plain Adam keeps the optimiser state of runs from before the option.
    parts.append(optax.adam(sched, b1=config.b1, b2=config.b2,
                            eps=config.eps))
  return optax.chain(*parts), sched


def decay_mask(params):
  """True for the arrays weight decay applies to: rank >= 2 (kernels)."""
  return jax.tree.map(lambda x: x.ndim >= 2, params)
