"""Entry point: train on a sensor mixture, then evaluate.

  python -m evdg.main --config=configs/joint.py --workdir=workdirs/joint
  python -m evdg.main --config=configs/static.py:backbone=ssms \
      --workdir=workdirs/ssms_static --config.train.steps=500

Killing and re-running the same command resumes from the last checkpoint.
"""

import os

from absl import app
from absl import flags
from absl import logging
from ml_collections import config_flags

FLAGS = flags.FLAGS
config_flags.DEFINE_config_file(
    "config", None, "Training config file (configs/*.py[:arg]).",
    lock_config=True)
flags.DEFINE_string("workdir", None, "Where checkpoints, metrics and results "
                    "are written; default workdirs/<config.name>.")
flags.DEFINE_string("platform", None, "Force a JAX platform (cpu, gpu, tpu).")
flags.DEFINE_string("compilation_cache", ".cache/jax",
                    "Persistent XLA compilation cache dir ('' to disable).")


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f"unexpected arguments: {argv[1:]}")
  if not FLAGS["verbosity"].present:
    # TFDS and orbax log every file they touch at INFO; keep the console to
    # the progress bar and the results unless -v is given.
    logging.set_verbosity(logging.WARNING)
  # Set up JAX before any computation happens.
  import jax  # pylint: disable=g-import-not-at-top
  if FLAGS.platform:
    jax.config.update("jax_platforms", FLAGS.platform)
  cache = os.environ.get("JAX_COMPILATION_CACHE_DIR", FLAGS.compilation_cache)
  if cache:
    jax.config.update("jax_compilation_cache_dir", cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
  from evdg import train  # pylint: disable=g-import-not-at-top
  config = FLAGS.config
  if config is None:
    raise app.UsageError("--config is required, e.g. "
                         "--config=configs/joint.py")
  workdir = FLAGS.workdir or os.path.join("workdirs", config.name)
  logging.info("workdir: %s", workdir)
  train.train_and_evaluate(config, workdir)


if __name__ == "__main__":
  app.run(main)
