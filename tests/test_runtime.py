"""The allocator report reads the process memory map; the training step's
XLA options are accepted by this jax and leave convolutions to XLA."""

import re

import jax
import jax.numpy as jnp

from evdg.training import runtime


def test_names_the_preloaded_allocator(tmp_path):
  maps = tmp_path / "maps"
  maps.write_text("7f00-7f01 r-xp 0 08:01 1 /usr/lib/libc.so.6\n"
                  "7f02-7f03 r-xp 0 08:01 2 /venv/cmeel.prefix/lib/"
                  "libmimalloc.so.3\n")
  assert runtime.active_allocator(str(maps)) == "mimalloc"
  maps.write_text("7f00-7f01 r-xp 0 08:01 1 /usr/lib/libc.so.6\n")
  assert runtime.active_allocator(str(maps)) == "glibc"
  assert runtime.active_allocator(str(tmp_path / "absent")) == "system"


def test_this_process_reports_a_name():
  assert runtime.active_allocator() in ("tcmalloc", "mimalloc", "jemalloc",
                                        "glibc", "system")


def _ynn_convolutions(hlo_text: str) -> int:
  """YNNPACK fusions whose computation holds a convolution."""
  bodies, current = {}, None
  for line in hlo_text.splitlines():
    m = re.match(r"^%?([\w.\-]+) .*\{$", line)
    if m:
      current = m.group(1)
      bodies[current] = ""
    elif current:
      bodies[current] += line + "\n"
  return sum(" convolution(" in bodies.get(m.group(1), "")
             for m in re.finditer(r'calls=%([\w.\-]+)[^\n]*"__ynn_fusion"',
                                  hlo_text))


def test_train_compiler_options(monkeypatch):
  # XLA reads XLA_FLAGS when the backend starts: compile before touching it.
  options = dict(runtime.CPU_TRAIN_COMPILER_OPTIONS)

  def f(x, k):  # a convolution and both of its gradients (sizes at which
    # XLA picks YNNPACK by default)
    y = jax.lax.conv_general_dilated(x, k, (1, 1), ((1, 1), (1, 1)),
                                     dimension_numbers=("NHWC", "HWIO",
                                                        "NHWC"))
    return jnp.sum(y ** 2)

  lowered = jax.jit(jax.grad(f, argnums=(0, 1))).lower(
      jnp.ones((4, 12, 20, 32)), jnp.ones((3, 3, 32, 32)))
  if jax.default_backend() == "cpu":
    assert _ynn_convolutions(lowered.compile().as_text()) > 0
    # This jax accepts the options, and they take convolutions off YNNPACK.
    assert _ynn_convolutions(lowered.compile(
        compiler_options=options).as_text()) == 0

  monkeypatch.delenv("XLA_FLAGS", raising=False)
  assert runtime.train_compiler_options("gpu") == {}
  assert runtime.train_compiler_options("cpu") == options
  # A flag the user set in XLA_FLAGS wins: the option is left out.
  monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_experimental_ynn_fusion_type=")
  assert runtime.train_compiler_options("cpu") == {}
