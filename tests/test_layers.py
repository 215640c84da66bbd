"""The repository's structure, read from its folders and import statements.

A module's folder says its layer. Bottom up (the README's layer diagram
draws the same order):

  core -> events -> models -> data -> evaluation -> training ->
  applications -> data_pipeline, configs -> cli (and evdg.main) ->
  experiments, benchmarks

A module imports only from its own layer or below (imports inside
functions count too), no two modules import each other even indirectly,
and every command line parses its flags with one helper,
`evdg.core.command_line.parse`.
"""

import ast
import pathlib
import re
import subprocess

import pytest

REPO = pathlib.Path(__file__).resolve().parents[1]
PACKAGES = ("evdg", "data_pipeline", "configs", "experiments", "benchmarks")
# Folders bottom up; a module's layer is the index of its folder.
LAYERS = (
    ("evdg.core",),
    ("evdg.events",),
    ("evdg.models",),
    ("evdg.data",),
    ("evdg.evaluation",),
    ("evdg.training",),
    ("evdg.applications",),
    ("data_pipeline", "configs"),
    ("evdg.cli", "evdg.main"),
    ("experiments", "benchmarks"),
)
# evdg's own top-level modules: the package and the training command.
TOP_LEVEL = {"evdg": 0, "evdg.main": 8}
# "A couple of hundred lines at most": commands only wire.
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
ENTRY_POINTS = {m for m in MODULES
                if m == "evdg.main" or m.startswith("evdg.cli.")}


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
  """The index in LAYERS of the folder that holds module `name`."""
  if name in TOP_LEVEL:
    return TOP_LEVEL[name]
  for i, folders in enumerate(LAYERS):
    if any(name == f or name.startswith(f + ".") for f in folders):
      return i
  raise AssertionError(f"{name} is in no layer's folder")


def test_every_module_is_in_a_layer_folder():
  """evdg holds subpackages and at most three modules of its own."""
  for name in MODULES:
    layer(name)
  top = sorted(p.name for p in (REPO / "evdg").glob("*.py"))
  assert len(top) <= 3, top
  assert {f"evdg.{t[:-3]}" for t in top} - {"evdg.__init__"} <= set(TOP_LEVEL)


def test_the_layers_are_the_ones_named():
  assert layer("evdg.core.sensors") < layer("evdg.events.simulator")
  assert layer("evdg.events.histogram") < layer("evdg.models.detector")
  assert layer("evdg.models.detector") < layer("evdg.data.input_pipeline")
  assert layer("evdg.evaluation.streaming") < layer("evdg.training.loop")
  assert layer("evdg.training.loop") < layer("data_pipeline.sources")
  assert layer("data_pipeline.sources") < layer("evdg.main")
  assert layer("evdg.main") < layer("experiments.paper_study")
  assert {"evdg.main", "evdg.cli.evaluate", "evdg.cli.predict"} <= (
      ENTRY_POINTS)


def test_the_readme_draws_the_layers_in_this_order():
  """The README's layer diagram (top down) names every folder of LAYERS in
  their order: one order, kept here, that the diagram may not drift from."""
  text = (REPO / "README.md").read_text()
  block = re.search(r"## Layers.*?```\n(.*?)```", text, re.S)
  assert block, "README.md has no '## Layers' diagram"
  drawn = re.findall(r"(evdg/[a-z_]+|data_pipeline|configs|experiments|"
                     r"benchmarks)/", block.group(1))
  levels = [layer(d.replace("/", ".")) for d in drawn]
  assert levels == sorted(levels, reverse=True), drawn
  want = {f for folders in LAYERS for f in folders if f != "evdg.main"}
  assert {d.replace("/", ".") for d in drawn} == want, drawn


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


def test_every_command_line_parses_flags_one_way():
  """No argparse, no absl `app.run` or global FLAGS: each command keeps
  its flags in its own FlagValues and parses them with
  `command_line.parse` (so commands import together, in tests too)."""
  bad = []
  for m, path in MODULES.items():
    text = path.read_text()
    for n in ast.walk(ast.parse(text)):
      if isinstance(n, (ast.Import, ast.ImportFrom)) and (
          "argparse" in ast.dump(n)):
        bad.append(f"{m}: argparse")
      if (isinstance(n, ast.Attribute) and isinstance(n.value, ast.Name)
          and (n.value.id, n.attr) in (("app", "run"), ("flags", "FLAGS"))):
        bad.append(f"{m}: {n.value.id}.{n.attr}")
  assert not bad, "\n".join(sorted(set(bad)))


def test_no_module_reaches_into_another_modules_private_names():
  """`other._name` of an imported module is that module's business."""
  bad = []
  for m, path in MODULES.items():
    tree = ast.parse(path.read_text())
    local = {a.asname or a.name for n in ast.walk(tree)
             if isinstance(n, ast.ImportFrom) and n.module and (
                 n.module.split(".")[0] in PACKAGES)
             for a in n.names}
    for n in ast.walk(tree):
      if (isinstance(n, ast.Attribute) and isinstance(n.value, ast.Name)
          and n.value.id in local and n.attr.startswith("_")
          and not n.attr.startswith("__")):
        bad.append(f"{m}: {n.value.id}.{n.attr}")
  assert not bad, "\n".join(sorted(set(bad)))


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
          "from evdg.training import config_check\n"
          "from evdg.data import input_pipeline\n"
          "from data_pipeline import sources\n"
          "from configs import joint\n"
          "sources.validate(joint.get_config('smoke'))\n"
          "assert 'jax' not in sys.modules, 'jax was imported'\n")
  p = subprocess.run([sys.executable, "-c", code], cwd=REPO,
                     capture_output=True, text=True, timeout=120)
  assert p.returncode == 0, p.stderr[-2000:]
