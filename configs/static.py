"""Static training on E_base only (the paper's baseline).

  python -m evdg.main --config=configs/static.py --workdir=workdirs/static

Same code and recipe as configs/joint.py, with a one-element mixture.
"""

from configs import common


def get_config(arg=None):
  return common.base_config(arg, "static", "static")
