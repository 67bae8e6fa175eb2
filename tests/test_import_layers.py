"""The package's import graph runs one way (read with `ast`: nothing is imported).

The layers of training, importing and exporting (vid2depth_indoor/checkpoints.py):
model <- checkpoints <- export_lib <- checkpoint_import <- train_lib, every import of these
modules at module level.
"""

import ast
import pathlib
from typing import Dict, List, Set

from tests.conftest import REPO_ROOT

PACKAGE = 'vid2depth_indoor'
LAYERS = ('checkpoints', 'export_lib', 'checkpoint_import', 'train_lib')  # Lowest first.
TOP_LEVEL_ONLY = ('train_lib', 'checkpoint_import', 'export_lib', 'checkpoints')


def _modules() -> Dict[str, pathlib.Path]:
  """Module name -> source file, for every module of the package."""
  root = pathlib.Path(REPO_ROOT)
  modules = {}
  for path in sorted((root / PACKAGE).rglob('*.py')):
    parts = list(path.relative_to(root).with_suffix('').parts)
    if parts[-1] == '__init__':
      parts.pop()
    modules['.'.join(parts)] = path
  return modules


def _imported(node: ast.AST, module: str, modules: Dict[str, pathlib.Path]) -> List[str]:
  """The package modules an Import/ImportFrom node names (`from a import b`: a.b if a module)."""
  if isinstance(node, ast.Import):
    names = [alias.name for alias in node.names]
  else:
    base = node.module or ''
    if node.level:  # Relative: resolve against the importing module's package.
      package = module.split('.')
      if modules[module].name != '__init__.py':
        package.pop()
      package = package[:len(package) - node.level + 1]
      base = '.'.join(package + ([base] if base else []))
    names = [f'{base}.{alias.name}' if f'{base}.{alias.name}' in modules else base
             for alias in node.names]
  found = []
  for name in names:
    while name not in modules and '.' in name:  # e.g. `import a.b.func` style leftovers
      name = name.rsplit('.', 1)[0]
    if name in modules and name != module:
      found.append(name)
  return found


def _graph() -> Dict[str, Set[str]]:
  """Module -> the package modules it imports anywhere in its file (functions included)."""
  modules = _modules()
  graph = {}
  for module, path in modules.items():
    tree = ast.parse(path.read_text(), filename=str(path))
    graph[module] = {target for node in ast.walk(tree)
                     if isinstance(node, (ast.Import, ast.ImportFrom))
                     for target in _imported(node, module, modules)}
  return graph


def _find_cycle(graph: Dict[str, Set[str]]) -> List[str]:
  """One import cycle as [a, b, ..., a], or [] if the graph is acyclic."""
  state: Dict[str, int] = {}  # 1: on the current path, 2: done.
  path: List[str] = []

  def visit(node: str) -> List[str]:
    state[node] = 1
    path.append(node)
    for target in sorted(graph[node]):
      if state.get(target) == 1:
        return path[path.index(target):] + [target]
      if target not in state:
        cycle = visit(target)
        if cycle:
          return cycle
    path.pop()
    state[node] = 2
    return []

  for node in sorted(graph):
    if node not in state:
      cycle = visit(node)
      if cycle:
        return cycle
  return []


def test_find_cycle_finds_one():
  assert _find_cycle({'a': {'b'}, 'b': {'c'}, 'c': {'a'}, 'd': set()}) == ['a', 'b', 'c', 'a']
  assert _find_cycle({'a': {'b'}, 'b': set()}) == []


def test_the_package_imports_one_way():
  cycle = _find_cycle(_graph())
  assert not cycle, 'import cycle: ' + ' -> '.join(cycle)


def test_the_training_import_and_export_layers_import_downwards_only():
  graph = _graph()
  for i, lower in enumerate(LAYERS):
    for higher in LAYERS[i + 1:]:
      assert f'{PACKAGE}.{higher}' not in graph.get(f'{PACKAGE}.{lower}', ()), (lower, higher)
  assert f'{PACKAGE}.checkpoints' in graph[f'{PACKAGE}.export_lib']
  assert f'{PACKAGE}.export_lib' in graph[f'{PACKAGE}.checkpoint_import']
  assert f'{PACKAGE}.checkpoint_import' in graph[f'{PACKAGE}.train_lib']


def _nested_imports(node: ast.AST, inside: bool = False) -> List[ast.AST]:
  """The imports under `node` that sit inside a function or class (pylint's
  import-outside-toplevel; a module-level `try:` or `if` is still the top level)."""
  found = []
  for child in ast.iter_child_nodes(node):
    if isinstance(child, (ast.Import, ast.ImportFrom)) and inside:
      found.append(child)
    found += _nested_imports(child, inside or isinstance(
        child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef, ast.Lambda)))
  return found


def test_no_function_level_imports_in_the_layers():
  root = pathlib.Path(REPO_ROOT)
  nested = []
  for name in TOP_LEVEL_ONLY:
    path = root / PACKAGE / f'{name}.py'
    tree = ast.parse(path.read_text(), filename=str(path))
    nested += [f'{name}.py:{node.lineno}' for node in _nested_imports(tree)]
  assert not nested, f'imports inside functions or classes: {nested}'
