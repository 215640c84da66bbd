"""Joint-distribution training over S_train (the paper's method).

  python -m evdg.main --config=configs/joint.py --workdir=workdirs/joint
  python -m evdg.main --config=configs/joint.py:backbone=ssms --workdir=...
  python -m evdg.main --config=configs/joint.py:smoke --workdir=/tmp/x
  python -m evdg.main --config=configs/joint.py:paper,backbone=ssms ...

Default: the CPU-sized run on the built-in `small` dataset (built first if
missing), RVT with E = 16, batch 4 x L 3, 7000 steps, then evaluation on the
test towns of all 14 configurations. `:paper` is the paper's recipe
(RVT-B / SSMS-B, 720x1280, batch 8, L 5, lr 2e-4, 400k steps) for GPUs.
"""

from configs import common


def get_config(arg=None):
  return common.base_config(arg, "joint", "joint")


def sweep(add, arg=None):
  """The mixture ablation and the H2-weight sweep (see experiments/sweep.py).

  Every run uses this file's config with the sweep's shared arg (plus the
  run's own `arg`) and the overrides given.
  """
  del arg
  for name in ("joint", "static", "joint_no_fov", "joint_no_threshold"):
    mix = common.mixture(name)
    add(name=f"mixture_{name}", **{"mixture.names": mix.names,
                                   "mixture.weights": mix.weights})
  # The H2 regulariser exists for the S5 layers only: SSMS runs. What each
  # weight does to the band energy: docs/models.md; 100 is the default.
  for w in (0.0, 1.0, 10.0, 100.0):
    add(name=f"h2_{w:g}", arg="backbone=ssms", **{"loss.h2_weight": w})
