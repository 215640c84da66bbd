"""Continuous randomisation of the sensor: a setting drawn per sequence.

  python -m evdg.main --config=configs/randomized.py --workdir=workdirs/rand
  python -m evdg.main --config=configs/randomized.py:backbone=ssms ...
  python -m evdg.main --config=configs/randomized.py:smoke --workdir=/tmp/x
  python -m evdg.main --config=configs/randomized.py:discrete ...

Same code and recipe as configs/joint.py; the mixture is "randomized": each
training sequence appears under `randomize.draws_per_sequence` settings,
each drawn once per run (fixed by `seed`, the sequence and the draw index):
th_p and th_n independently log-uniform in [0.25, 1.0] (asymmetric pairs
included), T_r log-uniform in [10 us, 50 ms] (whole us), the FoV from S_train's
rendered 45 / 90 / 160 deg with S_train's shares 1 : 5 : 1 (the test sets'
unseen 65 / 130 / 135 deg are refused). Events are simulated from the dataset's kept frames
(built with --keep_frames when missing). Validation (val/AP, the `best`
checkpoint) is on S_train's validation scenes, as the joint run.

Own arguments (beside those of configs/joint.py):
  discrete   draw from S_train's seven settings instead of the ranges: the
             joint mixture as a special case (events resimulated, equal to
             the dataset's)
  draws=N    settings drawn per training sequence (default 7)
  in_step    simulate nothing ahead: the training step simulates each row
             from the kept frames with the row's setting, the sensor's
             state carried along a stream (evdg.events.sim_histogram;
             one device)

Ranges: --config.randomize.th_p_min=0.2 etc. (`evdg.core.sensor_distribution`).
"""

from configs import common
from evdg.core import sensor_distribution
from evdg.core import sensors


def get_config(arg=None):
  own, rest = common.split_arg(arg, discrete=False, draws=7, in_step=False)
  c = common.base_config(rest, "randomized", "randomized")
  c.randomize = sensor_distribution.config_dict(
      settings=sensors.TRAIN_SET if own.discrete else (),
      draws_per_sequence=own.draws, in_step=own.in_step)
  if own.discrete:
    c.name += "_discrete"
  if own.in_step:
    c.name += "_in_step"
    # Its loader inflates kept frames and lists their changes (tens of ms
    # a batch on `small`): made ahead in a thread while the device trains.
    c.train.prefetch = 2
  return c
