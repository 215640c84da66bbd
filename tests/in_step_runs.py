"""The short in-step training runs of the tests: three steps on stream
rows of a kept-frames smoke data dir, a checkpoint after step 2, nothing
validated or evaluated."""


def three_step_run(c, data_dir: str):
  """`c` (a randomized or codesign config) set to the tests' short run on
  `data_dir`; returns it."""
  c.data.data_dir = data_dir
  c.data.build_if_missing = False
  c.progress = False
  c.randomize.validate_on = "base"
  c.randomize.prefetch_workers = 1
  c.eval.at_end = False
  c.train.sampling = "stream"
  c.train.steps = 3
  c.train.eval_every = 0
  c.train.checkpoint_every = 2
  return c


def resume_from_step_2(workdir, c) -> None:
  """The run killed after its step-2 checkpoint, trained again to its
  end (the checkpoints after step 2 removed first)."""
  import shutil  # pylint: disable=g-import-not-at-top
  from data_pipeline import sources  # pylint: disable=g-import-not-at-top
  from evdg.training import loop as train  # pylint: disable=g-import-not-at-top
  for d in (workdir / "checkpoints").iterdir():
    if d.name.isdigit() and int(d.name) > 2:
      shutil.rmtree(d)
  train.train_and_evaluate(c, str(workdir), sources.from_config(c))
