"""Detector-sensor co-design: the sensor's setting trained with the detector.

  python -m evdg.main --config=configs/codesign.py \
      --config.codesign.max_events_per_s=2e6 --workdir=workdirs/codesign
  python -m evdg.main --config=configs/codesign.py:backbone=ssms ...
  python -m evdg.main --config=configs/codesign.py:smoke --workdir=/tmp/x

The joint recipe (model, batch, steps, learning rate, validation on
S_train's validation scenes), with every training row simulated in the
step from the kept frames at FoV `codesign.fov` (90 deg) and at a setting
v = (log th_p, log th_n, log T_r) that is trained with the detector: its
own Adam (`codesign.lr`), the event-rate budget `codesign.max_events_per_s`
as a penalty in the loss, its gradient the exact simulator's secant
(`evdg.training.codesign`). It starts at `codesign.init` (E_base) and
moves after `codesign.start_fraction` of the steps (the detector learns
first). The
learned setting is logged (train/sensor/*) and saved with the checkpoints;
results.json records it.

Own arguments (beside those of configs/joint.py):
  budget=R   events per second of the sensor allowed (0 = no budget)
  fov=F      the FoV (one of S_train's rendered 45 / 90 / 160 deg)
"""

from configs import common
from evdg.core import sensor_distribution
from evdg.training import codesign_config


def get_config(arg=None):
  own, rest = common.split_arg(arg, budget=0.0, fov=90.0)
  c = common.base_config(rest, "randomized", "codesign")
  # The rows are drawn at the one FoV; their thresholds and refractory
  # period are replaced by the co-designed setting in the step.
  c.randomize = sensor_distribution.config_dict(
      fovs=f"{float(own.fov):g}", in_step=True)
  c.train.prefetch = 2
  c.codesign = codesign_config.config_dict(
      fov=float(own.fov), max_events_per_s=float(own.budget))
  return c
