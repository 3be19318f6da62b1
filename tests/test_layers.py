"""The package's import layers: the engine (the top-level modules and
foam_md.morse_witten) < foam_md.io (file formats) < foam_md.viz (meshes,
pictures, plots) < foam_md.app (config, jobs, Dask, the CLI). No module
imports one of a higher layer and no imports go round in a circle, lazy
imports (inside functions) included. Read from the source with ``ast``."""
import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / 'foam_md'
LAYERS = {'io': 1, 'viz': 2, 'app': 3}


def _name(path: Path) -> str:
  parts = path.relative_to(PACKAGE.parent).with_suffix('').parts
  return '.'.join(parts[:-1] if parts[-1] == '__init__' else parts)


MODULES = {_name(p): p for p in PACKAGE.rglob('*.py')}


def layer(module: str) -> int:
  parts = module.split('.')
  return LAYERS.get(parts[1], 0) if len(parts) > 1 else 0


def _resolve(name: str):
  """The module an imported name is, or is in."""
  while name and name not in MODULES:
    name = name.rpartition('.')[0]
  return name or None


def imports(module: str) -> set:
  """The foam_md modules ``module`` imports, at the top or inside a function."""
  found = set()
  package = module if MODULES[module].name == '__init__.py' else module.rpartition('.')[0]
  for node in ast.walk(ast.parse(MODULES[module].read_text())):
    if isinstance(node, ast.Import):
      found.update(a.name for a in node.names)
    elif isinstance(node, ast.ImportFrom):
      base = node.module or ''
      if node.level:  # relative
        base = '.'.join(package.split('.')[:len(package.split('.')) - node.level + 1]
                        + ([base] if base else []))
      found.update(f'{base}.{a.name}' if f'{base}.{a.name}' in MODULES else base
                   for a in node.names)
  return {m for m in map(_resolve, (f for f in found if f.startswith('foam_md'))) if m and m != module}


GRAPH = {m: imports(m) for m in MODULES}


def test_no_module_imports_a_higher_layer():
  upward = sorted(f'{m} -> {d}' for m, deps in GRAPH.items() for d in deps
                  if layer(d) > layer(m))
  assert upward == []


def _cycles():
  """The strongly connected components of more than one module (Tarjan)."""
  index, low, stack, on, out, counter = {}, {}, [], set(), [], [0]

  def visit(v):
    index[v] = low[v] = counter[0]
    counter[0] += 1
    stack.append(v)
    on.add(v)
    for w in GRAPH[v]:
      if w not in index:
        visit(w)
        low[v] = min(low[v], low[w])
      elif w in on:
        low[v] = min(low[v], index[w])
    if low[v] == index[v]:
      component = set()
      while True:
        w = stack.pop()
        on.discard(w)
        component.add(w)
        if w == v:
          break
      if len(component) > 1:
        out.append(sorted(component))

  for v in sorted(GRAPH):
    if v not in index:
      visit(v)
  return out


def test_no_import_circle():
  assert _cycles() == []


def test_the_layers_are_read():
  # the reader sees the imports it checks: the driver's, a lazy one, a package's
  assert {'foam_md.app.jobs', 'foam_md.app.tasks'} <= GRAPH['foam_md.app.runner']
  assert 'foam_md.viz.render' in GRAPH['foam_md.app.cli']  # imported inside a function
  assert layer('foam_md.scene') == 0 < layer('foam_md.io.trajectory') < layer('foam_md.viz.render') \
      < layer('foam_md.app.cli')
