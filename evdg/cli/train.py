"""Entry point: train on a sensor mixture, then evaluate.

  python -m evdg.main --config=configs/joint.py --workdir=workdirs/joint
  python -m evdg.main --config=configs/static.py:backbone=ssms \
      --workdir=workdirs/ssms_static --config.train.steps=500

Multi-host (docs/distributed.md): one process per host or GPU, each
started with the same command plus where the coordinator is and which
process it is:

  python -m evdg.main --config=configs/joint.py:paper \
      --coordinator_address=host0:1234 --num_processes=4 --process_id=$RANK
  srun python -m evdg.main --config=configs/joint.py:paper --distributed=auto

Wiring only: the config is checked (`data_pipeline.sources.validate`), the
data source of `config.data.source` is opened and what the run reads of it
is built if missing (`data_pipeline.sources`: train and validation of the
mixture, the evaluated split of the evaluated configurations), and
`evdg.training.loop.train_and_evaluate` trains and evaluates on it.

Killing and re-running the same command resumes from the last readable
checkpoint. A config that cannot be used (a missing file, an unknown
--config.* key, a value out of range) is refused in one line before the
workdir is created; damaged data files and checkpoints end the run with one
line naming the file and the fix (evdg.core.errors).
"""

import os
import sys

from absl import flags
from absl import logging
from ml_collections import config_flags

from evdg.core import command_line as cli
from evdg.core import errors
from evdg.core import workdir_lock
from evdg.training import config_check

PROG = "python -m evdg.main"
FLAGS = flags.FlagValues()
config_flags.DEFINE_config_file(
    "config", None, "Training config file (configs/*.py[:arg]).",
    lock_config=True, flag_values=FLAGS)
cli.define_workdir(FLAGS, "Where checkpoints, metrics and results are "
                   "written; default workdirs/<config.name>.")
flags.DEFINE_string("platform", None, "Force a JAX platform (cpu, gpu, tpu).",
                    flag_values=FLAGS)
flags.DEFINE_string("compilation_cache", ".cache/jax",
                    "Persistent XLA compilation cache dir ('' to disable).",
                    flag_values=FLAGS)
flags.DEFINE_string(
    "distributed", "",
    "Multi-process training: '' = when --coordinator_address (or "
    "$JAX_COORDINATOR_ADDRESS) is given; 'auto' = always, JAX detects the "
    "cluster (SLURM, Open MPI, ...) for what is not given; 'off' = never.",
    flag_values=FLAGS)
flags.DEFINE_string("coordinator_address", None,
                    "host:port of process 0's coordinator (default "
                    "$JAX_COORDINATOR_ADDRESS).", flag_values=FLAGS)
flags.DEFINE_integer("num_processes", None,
                     "Processes in the job (default $JAX_NUM_PROCESSES).",
                     flag_values=FLAGS)
flags.DEFINE_integer("process_id", None,
                     "This process's index, 0..num_processes-1 (default "
                     "$JAX_PROCESS_ID).", flag_values=FLAGS)
cli.define_verbosity(FLAGS)


def fail(message: str) -> None:
  """Ends the process with `error: message` on stderr, exit status 1."""
  raise SystemExit(f"error: {message}")


def parse_flags(argv=None) -> None:
  """Parses the command line (`argv` without the program name; None:
  sys.argv[1:]), with config faults reported in one line.

  ml_collections raises from inside the parse for an unknown --config.<key>
  (an AttributeError) or a `get_config` argument the file rejects (a
  traceback in the message), and defers a missing file until the config is
  first used (two chained tracebacks); `config_check.diagnose_argv` says
  which it was.
  """
  argv = sys.argv[1:] if argv is None else list(argv)

  def explain(e: Exception) -> str:
    return (config_check.diagnose_argv([PROG, *argv])
            or errors.brief(e, 300))

  cli.parse_flags_only(FLAGS, argv, prog=PROG, doc=__doc__, explain=explain)
  if FLAGS.config is not None:
    try:
      FLAGS.config.keys()  # raises here if the file failed to load
    except Exception as e:  # pylint: disable=broad-except
      fail(explain(e))


def prepare_data(config):
  """The run's data source, with the splits it reads built: train and
  validation of every configuration it trains on, `eval.split` (test) of
  every one it is evaluated on (`sources.run_needs`). What is missing is
  built first, or refused with the build command when
  `data.build_if_missing` is off."""
  from data_pipeline import sources  # pylint: disable=g-import-not-at-top
  from evdg.core import sensors  # pylint: disable=g-import-not-at-top
  from evdg.evaluation import streaming as evaluation  # pylint: disable=g-import-not-at-top
  data = sources.from_config(config)
  mixture, _ = sensors.parse_mixture(
      config.mixture, validate_names=data.names_are_sensors)
  needs = sources.run_needs(
      config, mixture, evaluation.config_names(config,
                                               data.names_are_sensors))
  sources.ensure(data, config, needs,
                 log=print if config.progress else logging.info)
  return data


def run(argv=None) -> None:
  """The command: parses `argv` (None: sys.argv[1:]), trains, evaluates."""
  parse_flags(argv)
  cli.apply_verbosity(FLAGS)
  config = FLAGS.config
  if config is None:
    cli.usage_error(PROG, "--config is required, e.g. "
                    "--config=configs/joint.py")
  from data_pipeline import sources  # pylint: disable=g-import-not-at-top
  try:
    sources.validate(config)  # before anything is written
  except errors.ConfigError as e:
    fail(str(e))
  # Set up JAX before any computation happens.
  import jax  # pylint: disable=g-import-not-at-top
  if FLAGS.platform:
    jax.config.update("jax_platforms", FLAGS.platform)
  cache = os.environ.get("JAX_COMPILATION_CACHE_DIR", FLAGS.compilation_cache)
  if cache:
    jax.config.update("jax_compilation_cache_dir", cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
  from evdg.training import sharding  # pylint: disable=g-import-not-at-top
  try:
    multi = sharding.initialize_distributed(
        FLAGS.distributed, FLAGS.coordinator_address, FLAGS.num_processes,
        FLAGS.process_id)
  except ValueError as e:
    fail(str(e))
  if multi and jax.process_count() > 1:
    # N processes building one missing dataset would race on its files:
    # refuse with the build command instead (run it once, then train).
    config.data.build_if_missing = False
    if jax.process_index() != 0:
      config.progress = False  # one progress bar and results log: process 0
  from evdg.training import loop as train  # pylint: disable=g-import-not-at-top
  workdir = FLAGS.workdir or os.path.join("workdirs", config.name)
  logging.info("workdir: %s", workdir)
  try:
    if jax.process_index() == 0:  # before any build: refuse a busy workdir
      workdir_lock.acquire(workdir, "training")
    data = prepare_data(config)
    if hasattr(data, "write_draws") and jax.process_index() == 0:
      # A randomized run: the settings it trains on, beside its config.
      os.makedirs(workdir, exist_ok=True)
      data.write_draws(os.path.join(workdir, "draws.json"))
    train.train_and_evaluate(config, workdir, data)
  except errors.EvdgError as e:
    # The message is the whole story (file, step, fix); the traceback of a
    # damaged file adds nothing.
    if jax.process_count() > 1:
      # The peers have stopped (told by the watch); JAX's shutdown barrier
      # would wait for them until its own timeout aborts the process.
      print(f"error: {e}", file=sys.stderr, flush=True)
      os._exit(1)  # pylint: disable=protected-access
    fail(str(e))


if __name__ == "__main__":
  run()
