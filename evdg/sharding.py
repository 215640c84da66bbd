"""Data parallelism with JAX itself: one `Mesh` over `jax.devices()`, the
batch axis sharded, parameters and optimiser state replicated.

Multi-host runs call `jax.distributed.initialize()` first (see
`maybe_initialize_distributed`); after that `jax.devices()` spans all hosts
and the same code runs unchanged.
"""

from __future__ import annotations

import os

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

DATA_AXIS = "data"


def maybe_initialize_distributed(enabled: bool) -> None:
  """Initialises multi-host JAX when asked (coordinator from the env)."""
  if enabled and jax.process_count() == 1 and os.environ.get(
      "JAX_COORDINATOR_ADDRESS"):
    jax.distributed.initialize()


def make_mesh(num_devices: int | None = None) -> Mesh:
  """A 1-D mesh with axis 'data' over the first `num_devices` devices."""
  devices = jax.devices()
  if num_devices:
    if num_devices > len(devices):
      raise ValueError(f"asked for {num_devices} devices, have "
                       f"{len(devices)}")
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


def shard_batch(batch, mesh: Mesh):
  """Places a host batch (leading axis = batch) on the mesh, sharded."""
  sharding = batch_sharded(mesh)
  return jax.tree.map(lambda x: jax.device_put(x, sharding), batch)
