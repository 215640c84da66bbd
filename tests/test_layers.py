"""The repository's structure, read from its import statements and files.

Layers, bottom up (docs/architecture.md):

  0 foundation      evdg.errors, evdg.sensors, evdg.boxes
  1 events          evdg.events.*
  2 models          evdg.models.*
  3 library         the rest of evdg: input, training, evaluation, results
  4 data, configs   data_pipeline.*, configs.*
  5 entry points    evdg.main, evdg.evaluate, evdg.predict,
                    evdg.visualize_predictions, evdg.sensitivity,
                    evdg.switch, evdg.adaptive (thin wiring)
  6 studies         experiments.*, benchmarks.*

A module imports only from its own layer or below (imports inside
functions count too), no two modules import each other even indirectly,
and every command line parses its flags with absl.
"""

import ast
import pathlib
import subprocess

import pytest

REPO = pathlib.Path(__file__).resolve().parents[1]
PACKAGES = ("evdg", "data_pipeline", "configs", "experiments", "benchmarks")
FOUNDATION = {"evdg", "evdg.errors", "evdg.sensors", "evdg.boxes"}
# evdg.sensitivity: flags and wiring; its maps are evdg.sensitivity_maps
# and its resimulated events data_pipeline.resimulated_source. evdg.switch
# likewise: its bins are evdg.switch_eval, its scheduled events
# data_pipeline.resimulated_source.ScheduledDataset; evdg.adaptive: its
# controller is evdg.adaptive_eval, its events ClosedLoopSplit.
ENTRY_POINTS = {"evdg.main", "evdg.evaluate", "evdg.predict",
                "evdg.visualize_predictions", "evdg.sensitivity",
                "evdg.switch", "evdg.adaptive"}
# "A couple of hundred lines at most": entry points only wire.
ENTRY_POINT_MAX_LINES = 250


def _modules() -> dict[str, pathlib.Path]:
  out = {}
  for pkg in PACKAGES:
    for path in sorted((REPO / pkg).rglob("*.py")):
      parts = list(path.relative_to(REPO).with_suffix("").parts)
      if parts[-1] == "__init__":
        parts = parts[:-1]
      out[".".join(parts)] = path
  return out


MODULES = _modules()


def _imports(name: str, path: pathlib.Path) -> set[str]:
  """The in-repo modules `name` imports (`from pkg import sub` counts as
  the submodule, not the package)."""
  tree = ast.parse(path.read_text(), filename=str(path))
  found = set()
  for node in ast.walk(tree):
    if isinstance(node, ast.Import):
      found.update(a.name for a in node.names)
    elif isinstance(node, ast.ImportFrom):
      if node.level:
        base = name.split(".")
        if path.name != "__init__.py":
          base = base[:-1]
        base = base[:len(base) - (node.level - 1)]
        module = ".".join(base + ([node.module] if node.module else []))
      else:
        module = node.module
      for a in node.names:
        sub = f"{module}.{a.name}"
        found.add(sub if sub in MODULES else module)
  return {m for m in found if m in MODULES and m != name}


GRAPH = {name: _imports(name, path) for name, path in MODULES.items()}


def layer(name: str) -> int:
  top = name.split(".")[0]
  if name in FOUNDATION:
    return 0
  if name == "evdg.events" or name.startswith("evdg.events."):
    return 1
  if name == "evdg.models" or name.startswith("evdg.models."):
    return 2
  if name in ENTRY_POINTS:
    return 5
  if top == "evdg":
    return 3
  if top in ("data_pipeline", "configs"):
    return 4
  return 6


def test_the_layers_are_the_ones_named():
  assert layer("evdg.sensors") < layer("evdg.events.simulator")
  assert layer("evdg.events.histogram") < layer("evdg.models.detector")
  assert layer("evdg.models.detector") < layer("evdg.train")
  assert layer("evdg.train") < layer("data_pipeline.sources")
  assert layer("data_pipeline.sources") < layer("evdg.main")
  assert layer("evdg.main") < layer("experiments.paper_study")
  assert ENTRY_POINTS <= set(MODULES)


def test_imports_only_point_down():
  bad = sorted(f"{m} (layer {layer(m)}) imports {d} (layer {layer(d)})"
               for m, deps in GRAPH.items() for d in deps
               if layer(d) > layer(m))
  assert not bad, "\n".join(bad)


def test_no_library_module_imports_data_pipeline():
  bad = sorted(f"{m} imports {d}" for m, deps in GRAPH.items()
               if m.startswith("evdg") and m not in ENTRY_POINTS
               for d in deps if d.startswith("data_pipeline"))
  assert not bad, "\n".join(bad)


@pytest.mark.parametrize("name", sorted(ENTRY_POINTS))
def test_entry_points_are_thin(name):
  n = len(MODULES[name].read_text().splitlines())
  assert n <= ENTRY_POINT_MAX_LINES, f"{name} has {n} lines"


def test_no_import_cycles():
  """Tarjan's strongly connected components of the import graph."""
  index, low, stack, on_stack, cycles = {}, {}, [], set(), []

  def visit(v):
    index[v] = low[v] = len(index)
    stack.append(v)
    on_stack.add(v)
    for w in sorted(GRAPH[v]):
      if w not in index:
        visit(w)
        low[v] = min(low[v], low[w])
      elif w in on_stack:
        low[v] = min(low[v], index[w])
    if low[v] == index[v]:
      comp = []
      while True:
        w = stack.pop()
        on_stack.discard(w)
        comp.append(w)
        if w == v:
          break
      if len(comp) > 1:
        cycles.append(sorted(comp))

  for v in sorted(GRAPH):
    if v not in index:
      visit(v)
  assert not cycles, cycles


def test_every_command_line_uses_absl():
  users = sorted(m for m, path in MODULES.items()
                 if any(isinstance(n, (ast.Import, ast.ImportFrom))
                        and "argparse" in ast.dump(n)
                        for n in ast.walk(ast.parse(path.read_text()))))
  assert not users, users


def _repo_files() -> list[pathlib.Path]:
  try:
    out = subprocess.run(["git", "ls-files", "-co", "--exclude-standard"],
                         cwd=REPO, capture_output=True, text=True,
                         check=True).stdout.split("\n")
    return [REPO / f for f in out if f]
  except (OSError, subprocess.CalledProcessError):
    skip = {".git", ".venv", ".cache", "data", "workdirs"}
    return [p for p in REPO.rglob("*") if p.is_file()
            and not skip & set(p.relative_to(REPO).parts)]


def test_the_repository_stands_on_its_own():
  """No file a user's clone has points outside it to ../shared (tests and
  CI may use the reference material when it is there)."""
  bad = []
  for path in _repo_files():
    rel = path.relative_to(REPO)
    if rel.parts[0] in ("tests", ".ci") or not path.is_file():
      continue
    try:
      text = path.read_text()
    except UnicodeDecodeError:
      continue  # images
    for needle in ("../shared", "shared/spec"):
      if needle in text:
        bad.append(f"{rel}: {needle}")
  assert not bad, "\n".join(bad)


def test_checking_a_config_does_not_load_jax():
  """A bad command line fails in a fraction of a second: the config checks,
  the data sources and the input pipeline import without JAX."""
  import sys  # pylint: disable=g-import-not-at-top
  code = ("import sys\n"
          "from evdg import config_check, input_pipeline\n"
          "from data_pipeline import sources\n"
          "from configs import joint\n"
          "sources.validate(joint.get_config('smoke'))\n"
          "assert 'jax' not in sys.modules, 'jax was imported'\n")
  p = subprocess.run([sys.executable, "-c", code], cwd=REPO,
                     capture_output=True, text=True, timeout=120)
  assert p.returncode == 0, p.stderr[-2000:]
