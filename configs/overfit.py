"""The overfit check: can the detector fit one training sequence?

  python -m evdg.main --config=configs/overfit.py
  python -m evdg.main --config=configs/overfit.py:backbone=ssms,steps=600

Trains the default CPU model on E_base of ONE training sequence (position
`data.train_sequences`, default the first), without augmentation, and
evaluates the last checkpoint on that same sequence (the train split,
`results_train.json`). A pipeline that can learn reaches a high AP here;
one that cannot points to a bug in the labels, the input or the loss rather
than to too little training. Not a generalisation result.
"""

from configs import common


def get_config(arg=None):
  c = common.base_config(arg, "static", "overfit")
  c.data.train_sequences = "0"
  c.augment.random.enabled = False
  c.augment.stream.enabled = False
  if c.train.steps == common.BY_MODE["cpu"]["steps"]:
    c.train.steps = 300  # the cpu default is replaced; `steps=N` overrides
  c.train.eval_every = 0  # no validation: the check is on the train split
  c.train.checkpoint_every = 100
  c.eval.checkpoint = "last"
  c.eval.split = "train"
  c.eval.configs = "base"
  return c
