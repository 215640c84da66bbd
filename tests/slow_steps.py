"""Slows a training run's steps, for tests that kill a run mid-way.

A test's child process calls `install(delay_s)` before training: every
step then waits `delay_s` first, so the test can act between two steps
(a kill after a given checkpoint) however fast the machine is.
"""

import time

from evdg.training import step as step_lib


def install(delay_s: float) -> None:
  """Makes every jitted training step of this process wait `delay_s`."""
  jit_step = step_lib.jit_train_step

  def slow_step(*a, **k):
    fn = jit_step(*a, **k)

    def run(state, batch):
      time.sleep(delay_s)
      return fn(state, batch)
    return run

  step_lib.jit_train_step = slow_step
