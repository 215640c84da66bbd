"""Launch helpers for the tests that start JAX processes of their own.

Multi-process JAX on one machine: each process gets its own CPU devices
(XLA_FLAGS) and the processes find each other through JAX's coordinator on
a free loopback port (gloo collectives on CPU), as a multi-host job would.
"""

import contextlib
import os
import pathlib
import socket

from evdg.training import sharding

REPO = pathlib.Path(__file__).resolve().parents[1]


def free_port() -> int:
  """A TCP port on 127.0.0.1 that was free a moment ago."""
  with contextlib.closing(socket.socket()) as s:
    s.bind(("127.0.0.1", 0))
    return s.getsockname()[1]


def env(devices: int, port: int | None = None) -> dict[str, str]:
  """The environment of a child JAX process with `devices` CPU devices.

  Args:
    devices: CPU devices of the process (virtual ones beyond the first).
    port: the coordinator's loopback port of a multi-process job, or None.
  Returns:
    os.environ with the JAX platform, device count and fast compiles set,
    and any launch variables of an enclosing job removed.
  """
  out = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=str(REPO),
             XLA_FLAGS=f"--xla_force_host_platform_device_count={devices}",
             # A few steps of a tiny model: compile time dominates.
             JAX_DISABLE_MOST_OPTIMIZATIONS="1")
  for k in ("JAX_COMPILATION_CACHE_DIR", "JAX_COORDINATOR_BIND_ADDRESS",
            sharding.ENV_COORDINATOR, sharding.ENV_NUM_PROCESSES,
            sharding.ENV_PROCESS_ID):
    out.pop(k, None)
  if port is not None:
    # The coordinator listens on loopback only (JAX's default is [::]).
    out["JAX_COORDINATOR_BIND_ADDRESS"] = f"127.0.0.1:{port}"
  return out


def wait(procs, timeout: float = 600) -> list[str]:
  """The stdouts of `procs` (subprocess.Popen with text pipes) once all
  have exited 0; kills the rest and fails with the stderr tail otherwise."""
  outs = []
  try:
    for p in procs:
      out, err = p.communicate(timeout=timeout)
      outs.append((p.returncode, out, err))
  finally:
    for p in procs:
      if p.poll() is None:
        p.kill()
  for rc, _, err in outs:
    assert rc == 0, err[-3000:]
  return [out for _, out, _ in outs]
