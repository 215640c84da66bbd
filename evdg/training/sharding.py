"""Data parallelism with JAX itself: one `Mesh` over `jax.devices()`, the
batch axis sharded, parameters and optimiser state replicated.

Multi-host runs (docs/distributed.md) start one process per host (or per
GPU); `initialize_distributed` connects them through JAX's own distributed
runtime before any computation, after which `jax.devices()` spans every
process and the same mesh, step and shardings run unchanged. What differs
is only where host data enters and leaves:

  * each process loads only the batch rows that its own devices hold
    (`process_rows`) and `shard_batch` assembles the global batch from the
    per-process pieces (`jax.make_array_from_process_local_data`);
  * state built on the host (the initial parameters) is placed with
    `put_global`, every process supplying its own shards;
  * host code that needs the values themselves (validation) reads the
    replicated arrays through `host_local`.

With one process every helper takes the single-host path it always took,
so a one-process run stays bit-identical.
"""

from __future__ import annotations

import os
from typing import Any, Mapping

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

DATA_AXIS = "data"

# Environment fallbacks of the --coordinator_address / --num_processes /
# --process_id flags. JAX reads the first one itself as well.
ENV_COORDINATOR = "JAX_COORDINATOR_ADDRESS"
ENV_NUM_PROCESSES = "JAX_NUM_PROCESSES"
ENV_PROCESS_ID = "JAX_PROCESS_ID"
DISTRIBUTED_MODES = ("", "auto", "off")


def _env_int(environ: Mapping[str, str], key: str) -> int | None:
  value = environ.get(key, "").strip()
  if not value:
    return None
  try:
    return int(value)
  except ValueError:
    raise ValueError(f"${key}={value!r} is not an integer") from None


def distributed_args(mode: str = "", coordinator_address: str | None = None,
                     num_processes: int | None = None,
                     process_id: int | None = None,
                     environ: Mapping[str, str] | None = None
                     ) -> dict[str, Any] | None:
  """The `jax.distributed.initialize` arguments of a launch, or None.

  Args:
    mode: "" (default): initialise when a coordinator address is given (flag
      or $JAX_COORDINATOR_ADDRESS), which then needs the process count and
      id too; "auto": always initialise, passing only what is given, so that
      JAX detects the rest from the cluster (SLURM, Open MPI, Kubernetes,
      Cloud TPU); "off": never (one process).
    coordinator_address: "host:port" of process 0's coordinator service.
    num_processes: processes in the job (>= 1).
    process_id: this process's index in [0, num_processes).
    environ: where the fallbacks are read (default os.environ).

  Returns:
    keyword arguments for `jax.distributed.initialize` (None values left
    out), or None when this is a one-process run.

  Raises:
    ValueError: an unknown mode, an incomplete or inconsistent launch.
  """
  if mode not in DISTRIBUTED_MODES:
    raise ValueError(f"--distributed must be one of {DISTRIBUTED_MODES[1:]} "
                     f"or empty, got {mode!r}")
  if mode == "off":
    return None
  environ = os.environ if environ is None else environ
  address = coordinator_address or environ.get(ENV_COORDINATOR) or None
  count = (num_processes if num_processes is not None
           else _env_int(environ, ENV_NUM_PROCESSES))
  index = (process_id if process_id is not None
           else _env_int(environ, ENV_PROCESS_ID))
  if count is not None and count < 1:
    raise ValueError(f"--num_processes must be >= 1, got {count}")
  if count is not None and index is not None and not 0 <= index < count:
    raise ValueError(f"--process_id must be in [0, {count}), got {index}")
  if mode == "":
    if address is None:
      if count not in (None, 1) or index not in (None, 0):
        raise ValueError(
            "--num_processes/--process_id need --coordinator_address (or "
            f"${ENV_COORDINATOR}), or --distributed=auto on a cluster JAX "
            "detects")
      return None
    if count is None or index is None:
      raise ValueError(
          "--coordinator_address needs --num_processes and --process_id "
          f"(or ${ENV_NUM_PROCESSES} and ${ENV_PROCESS_ID}); use "
          "--distributed=auto to let JAX detect them from the cluster")
    if count == 1:
      return None  # a one-process "cluster" needs no coordinator
  args = {"coordinator_address": address, "num_processes": count,
          "process_id": index}
  return {k: v for k, v in args.items() if v is not None}


def initialize_distributed(mode: str = "",
                           coordinator_address: str | None = None,
                           num_processes: int | None = None,
                           process_id: int | None = None,
                           environ: Mapping[str, str] | None = None) -> bool:
  """Connects this process to the others of a multi-process job.

  Must run before any JAX computation (JAX refuses afterwards). The
  arguments are those of `distributed_args`.

  Returns:
    True when `jax.distributed.initialize` was called.
  """
  args = distributed_args(mode, coordinator_address, num_processes,
                          process_id, environ)
  if args is None:
    return False
  # CPU processes exchange gradients over TCP with gloo. jax 0.10 defaults
  # to it; older releases default to no cross-process CPU collectives at all,
  # and a user's explicit choice (mpi) is kept.
  if not jax.config.jax_cpu_collectives_implementation:
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
  jax.distributed.initialize(**args)
  return True


def make_mesh(num_devices: int | None = None) -> Mesh:
  """A 1-D mesh with axis 'data' over the first `num_devices` devices.

  Under several processes the mesh must span all of their devices (a
  process without a device in it would have no rows to load).
  """
  devices = jax.devices()
  if num_devices:
    if num_devices > len(devices):
      raise ValueError(f"asked for {num_devices} devices, have "
                       f"{len(devices)}")
    if jax.process_count() > 1 and num_devices != len(devices):
      raise ValueError(f"num_devices={num_devices} under "
                       f"{jax.process_count()} processes: a multi-process "
                       f"mesh spans all {len(devices)} devices (use 0)")
    devices = devices[:num_devices]
  return Mesh(np.asarray(devices), (DATA_AXIS,))


def replicated(mesh: Mesh) -> NamedSharding:
  return NamedSharding(mesh, P())


def batch_sharded(mesh: Mesh) -> NamedSharding:
  """Shards the leading (batch) axis over 'data'."""
  return NamedSharding(mesh, P(DATA_AXIS))


def check_batch_divisible(batch_size: int, mesh: Mesh) -> None:
  n = mesh.devices.size
  if batch_size % n:
    raise ValueError(f"batch size {batch_size} is not divisible by the "
                     f"{n} devices of the mesh")


def process_rows(batch_size: int, mesh: Mesh) -> tuple[int, int]:
  """The rows [lo, hi) of a global batch that this process's devices hold.

  Args:
    batch_size: B, the global batch size (divisible by the mesh).
    mesh: the 1-D data mesh.

  Returns:
    (lo, hi); (0, B) with one process.

  Raises:
    ValueError: this process's rows are not one contiguous range (a device
      order that interleaves processes), which `shard_batch` cannot feed.
  """
  index = batch_sharded(mesh).addressable_devices_indices_map((batch_size,))
  rows = sorted({(s.start or 0, batch_size if s.stop is None else s.stop)
                 for (s,) in index.values()})
  lo, hi = rows[0][0], rows[-1][1]
  if sum(b - a for a, b in rows) != hi - lo:
    raise ValueError(f"process {jax.process_index()} holds batch rows {rows}"
                     ", not one contiguous range")
  return lo, hi


def shard_batch(batch, mesh: Mesh, batch_size: int | None = None):
  """Places a batch (leading axis = batch) on the mesh, sharded.

  Args:
    batch: a pytree of host arrays. With one process: the whole batch. With
      several: this process's rows `process_rows(batch_size, mesh)` only.
    mesh: the 1-D data mesh.
    batch_size: the global batch size B (needed with several processes).

  Returns:
    The pytree of global jax.Arrays [B, ...] sharded over 'data'.
  """
  sharding = batch_sharded(mesh)
  if jax.process_count() == 1:
    return jax.tree.map(lambda x: jax.device_put(x, sharding), batch)
  if batch_size is None:
    raise ValueError("shard_batch needs the global batch_size under several "
                     "processes")
  return jax.tree.map(
      lambda x: jax.make_array_from_process_local_data(
          sharding, np.asarray(x), (batch_size,) + np.shape(x)[1:]), batch)


def put_global(tree, shardings):
  """Places a host-built pytree (the same on every process) on the mesh.

  With several processes `jax.device_put` refuses arrays committed to a
  local device; here every process cuts its own shards from its copy.
  """
  if jax.process_count() == 1:
    return jax.device_put(tree, shardings)
  host = jax.device_get(tree)
  return jax.tree.map(
      lambda x, s: jax.make_array_from_callback(
          np.shape(x), s, lambda idx, x=np.asarray(x): x[idx]), host,
      shardings)


def host_local(tree):
  """Host copies of a pytree of replicated arrays, for host-side code.

  Identity with one process. With several, each replicated leaf becomes
  this process's copy (NumPy), which jit can take as a plain input on the
  local device; a leaf sharded across processes raises (its values are not
  all here).
  """
  if jax.process_count() == 1:
    return tree

  def local(x):
    if not isinstance(x, jax.Array) or x.is_fully_addressable:
      return x
    if not x.is_fully_replicated:
      raise ValueError(f"an array of shape {x.shape} is sharded across "
                       "processes; only replicated arrays have a host copy")
    return np.asarray(x.addressable_data(0))

  return jax.tree.map(local, tree)


def process_max(value: int) -> int:
  """The maximum of an integer (< 2**31) over all processes (a collective:
  every process must call it at the same point)."""
  if jax.process_count() == 1:
    return int(value)
  from jax.experimental import multihost_utils  # pylint: disable=g-import-not-at-top
  return int(np.max(multihost_utils.process_allgather(
      np.asarray(value, np.int32))))


def process_allgather_f64(values: np.ndarray) -> np.ndarray:
  """Gathers a float64 array from every process, bit-exactly.

  Args:
    values: float64 array of the same shape S on every process.

  Returns:
    float64 [num_processes, *S]. (JAX's own gather would round through
    float32 unless x64 is on; the bits travel as uint32 pairs instead.)
  """
  values = np.ascontiguousarray(values, np.float64)
  if jax.process_count() == 1:
    return values[None]
  from jax.experimental import multihost_utils  # pylint: disable=g-import-not-at-top
  words = np.asarray(multihost_utils.process_allgather(
      values.view(np.uint32)))
  return np.ascontiguousarray(words, np.uint32).view(np.float64).reshape(
      (-1,) + values.shape)
