"""The package's layers: imports point one way (architecture issue; README "Concepts").

    foundation (errors, geometry, robot, chain, files, data, control_newton) -> format
    -> sensors | recordings -> estimators -> replan | evaluation -> report -> tools -> cli

A module may import its own layer and the layers below it, never one above; the
foundation's modules use each other, while ``sensors`` and ``recordings``, and ``replan``
and ``evaluation``, stand side by side and do not import each other. Every import counts,
the ones inside functions and under ``TYPE_CHECKING`` too.

Two more rules, for the modules of ``fusion/`` and ``benchmarks/`` alike:

- no import cycle among modules at module level (outside functions: what runs when the
  module is imported, and ``TYPE_CHECKING`` blocks, a loop of the design even if it never
  runs); ``from package import name`` counts as importing the submodule ``name`` when
  there is one;
- no module takes another module's private (``_name``) name, by an import or as an
  attribute of an imported module, anywhere: what two modules share is a public name,
  if need be of a small module of its own. (``tests/`` may test privates.)
"""

from __future__ import annotations

import ast
import subprocess
import sys
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "fusion"
#: The benchmark scripts: run as ``python benchmarks/run.py``, so their folder is on the
#: path and they import each other by bare name (``from timing import ...``).
BENCHMARKS = PACKAGE.parent / "benchmarks"


#: Layer of each top-level part of the package; equal numbers are peers.
LAYERS = {
    "errors": 0,
    "geometry": 0,
    "robot": 0,
    "chain": 0,
    "files": 0,
    "native": 0,
    "crash": 0,
    "blas": 0,
    "data": 0,
    "control_newton": 0,
    "format": 1,
    "sensors": 2,
    "recordings": 2,
    "estimators": 3,
    "replan": 4,
    "evaluation": 4,
    "report": 5,
    "tools": 6,
    "cli": 7,
}


def part_of(module: str) -> str | None:
    """``fusion.format.records`` -> ``format``; None for ``fusion`` itself."""
    parts = module.split(".")
    return parts[1] if parts[0] == "fusion" and len(parts) > 1 else None


def imported_modules(path: Path) -> list[tuple[int, str]]:
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            if node.module == "fusion":
                found += [(node.lineno, f"fusion.{alias.name}") for alias in node.names]
            else:
                found.append((node.lineno, node.module))
    return [(line, name) for line, name in found if name.split(".")[0] == "fusion"]


def violations() -> list[str]:
    problems = []
    for path in sorted(PACKAGE.rglob("*.py")):
        module = ".".join(path.relative_to(PACKAGE.parent).with_suffix("").parts)
        own = part_of(module.removesuffix(".__init__"))
        if own is None:
            continue
        for line, name in imported_modules(path):
            other = part_of(name)
            if other is None or other == own:
                continue
            if other not in LAYERS:
                problems.append(f"{path.name}:{line}: {name} is in no layer")
            elif LAYERS[other] > LAYERS[own] or LAYERS[other] == LAYERS[own] > 0:
                problems.append(f"{module}:{line} imports {name} ({own} -> {other})")
    return problems


def test_every_part_of_the_package_has_a_layer():
    parts = {p.stem if p.is_file() else p.name for p in PACKAGE.iterdir()}
    parts = {p for p in parts if not p.startswith("_") and p not in ("py", "schemas")}
    assert parts <= set(LAYERS), sorted(parts - set(LAYERS))


def test_no_module_imports_from_a_layer_above_it():
    assert violations() == []


def test_the_walk_sees_an_upward_import(tmp_path, monkeypatch):
    """The check can fail: an upward import inside a function is found."""
    fake = tmp_path / "fusion"
    (fake / "format").mkdir(parents=True)
    (fake / "format" / "bad.py").write_text("def f():\n    from fusion.tools import demo\n")
    monkeypatch.setattr(sys.modules[__name__], "PACKAGE", fake)
    assert violations() == ["fusion.format.bad:2 imports fusion.tools (format -> tools)"]


@pytest.mark.parametrize("modules", ["fusion.format, fusion.estimators.registry"])
def test_the_lower_layers_import_alone(modules):
    subprocess.run([sys.executable, "-c", f"import {modules}"], check=True)


# -- module-level cycles and private names ---------------------------------------------


@dataclass(frozen=True)
class Import:
    """One imported name: ``module`` (dotted, absolute) and ``name`` (None for
    ``import module``), its line, and whether it is at module level (in no function)."""

    line: int
    module: str
    name: str | None
    top_level: bool
    asname: str | None = None

    @property
    def binding(self) -> tuple[str, str]:
        """The name the import binds in the importer, and the dotted name it stands for."""
        if self.name is not None:
            return self.asname or self.name, f"{self.module}.{self.name}"
        if self.asname is not None:
            return self.asname, self.module
        first = self.module.split(".")[0]  # import a.b binds a
        return first, first


def modules() -> dict[str, Path]:
    """Every module of the package and of the benchmarks by dotted name (a package by its
    own: ``fusion.sensors``), read at call time so a test can point them at a fake tree."""
    found = {}
    for root in (PACKAGE, BENCHMARKS):
        for path in sorted(root.rglob("*.py")):
            parts = path.relative_to(root.parent).with_suffix("").parts
            found[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return found


def imports_of(module: str, path: Path) -> list[Import]:
    """Every import of a module, relative ones made absolute."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    found: list[Import] = []

    def visit(node: ast.AST, top_level: bool) -> None:
        if isinstance(node, ast.Import):
            found.extend(Import(node.lineno, a.name, None, top_level, a.asname) for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = package.rsplit(".", node.level - 1)[0] if node.level else ""
            source = ".".join(p for p in (base, node.module) if p)
            found.extend(
                Import(node.lineno, source, a.name, top_level, a.asname) for a in node.names
            )
        inside = top_level and not isinstance(
            node, ast.FunctionDef | ast.AsyncFunctionDef | ast.Lambda
        )
        for child in ast.iter_child_nodes(node):
            visit(child, inside)

    visit(tree, True)
    return found


def resolve(name: str, known: dict[str, Path]) -> str | None:
    """The module ``name`` is, or None when it is none of ours; a benchmark's bare name
    (``run``) is ``benchmarks.run``."""
    for candidate in (name, f"{BENCHMARKS.name}.{name}"):
        if candidate in known:
            return candidate
    return None


def imported(item: Import, known: dict[str, Path]) -> tuple[str | None, str | None]:
    """The module an import loads, and the name it takes from it (None when it takes the
    module itself: ``import m``, or ``from package import submodule``)."""
    if item.name is not None:
        submodule = resolve(f"{item.module}.{item.name}", known)
        if submodule is not None:
            return submodule, None
    return resolve(item.module, known), item.name


def module_graph() -> dict[str, set[str]]:
    """Each module's imports outside functions, among our modules."""
    known = modules()
    graph: dict[str, set[str]] = {module: set() for module in known}
    for module, path in known.items():
        for item in imports_of(module, path):
            target = imported(item, known)[0]
            if item.top_level and target not in (None, module):
                graph[module].add(target)
    return graph


def shortest_cycle(graph: dict[str, set[str]], start: str) -> list[str] | None:
    """The shortest import chain from ``start`` back to it (breadth first), or None."""
    parents: dict[str, str | None] = {start: None}
    queue = deque([start])
    while queue:
        module = queue.popleft()
        for target in sorted(graph[module]):
            if target == start:
                chain = [module]
                while chain[-1] != start:
                    chain.append(parents[chain[-1]])
                return [*reversed(chain), start]
            if target not in parents:
                parents[target] = module
                queue.append(target)
    return None


def cycles() -> list[str]:
    """Each module-level import cycle once, as ``a -> b -> a`` from its first module."""
    graph, found = module_graph(), set()
    for module in graph:
        cycle = shortest_cycle(graph, module)
        if cycle is not None:
            first = cycle.index(min(cycle[:-1]))
            found.add(" -> ".join([*cycle[first:-1], *cycle[:first], cycle[first]]))
    return sorted(found)


def is_private(name: str) -> bool:
    return name.startswith("_") and not name.startswith("__")


def private_imports() -> list[tuple[str, int]]:
    """``(importer imports module._name, line)`` for every private name one of our modules
    takes from another: imported by name, or read as an attribute of an imported module
    (``import fusion.x as x; x._y``). Imports inside functions count too."""
    known, found = modules(), []
    for module, path in known.items():
        items = imports_of(module, path)
        for item in items:
            target, name = imported(item, known)
            if target not in (None, module) and name is not None and is_private(name):
                found.append((f"{module} imports {target}.{name}", item.line))
        found += private_attributes(module, path, items, known)
    return sorted(found)


def private_attributes(
    module: str, path: Path, items: list[Import], known: dict[str, Path]
) -> list[tuple[str, int]]:
    """Private attributes read from the modules this one imports (``alias._name``)."""
    bound = dict(item.binding for item in items)  # name -> the dotted name it stands for
    found = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Attribute) and is_private(node.attr):
            dotted = ast.unparse(node.value).split(".")
            target = resolve(".".join([bound.get(dotted[0], ""), *dotted[1:]]), known)
            if target not in (None, module):
                found.append((f"{module} imports {target}.{node.attr}", node.lineno))
    return found


def test_no_import_cycle_among_modules_at_module_level():
    assert cycles() == []


def test_no_module_imports_another_modules_private_name():
    found = [f"{what} (line {line})" for what, line in private_imports()]
    assert found == []


def test_the_walk_sees_a_module_level_cycle(tmp_path, monkeypatch):
    """The check can fail: a cycle through a submodule imported from its package
    (``from fusion import b``) and a benchmark's bare import is found; an import inside a
    function, which runs only when called, closes no cycle."""
    files = {
        "fusion/__init__.py": "",
        "fusion/a.py": "from fusion import b\nfrom fusion.c import helper\n",
        "fusion/b.py": "if True:\n    import fusion.a\n",
        "fusion/c.py": "def helper():\n    from fusion import a\n",
        "benchmarks/run.py": "import replan\n",
        "benchmarks/replan.py": "try:\n    from run import x\nexcept ImportError:\n    pass\n",
    }
    monkeypatch_tree(tmp_path, monkeypatch, files)
    assert cycles() == [
        "benchmarks.replan -> benchmarks.run -> benchmarks.replan",
        "fusion.a -> fusion.b -> fusion.a",
    ]


def test_the_walk_sees_a_private_name_taken(tmp_path, monkeypatch):
    """The check can fail: a private name imported (inside a function too), or read off an
    imported module, is found; dunders, a module's own privates and others' modules are not."""
    files = {
        "fusion/__init__.py": "",
        "fusion/a.py": "def _x():\n    pass\n_x()\n",
        "fusion/b.py": "def f():\n    from fusion.a import __doc__, _x\n",
        "fusion/c.py": "import fusion.a as a\nimport os\na._x()\nos._exit\n",
        "fusion/d.py": "import fusion.a\nfusion.a._x()\n",
        "benchmarks/run.py": "from fusion import a\na._x()\n",
    }
    monkeypatch_tree(tmp_path, monkeypatch, files)
    assert private_imports() == [
        ("benchmarks.run imports fusion.a._x", 2),
        ("fusion.b imports fusion.a._x", 2),
        ("fusion.c imports fusion.a._x", 3),
        ("fusion.d imports fusion.a._x", 2),
    ]


def monkeypatch_tree(tmp_path: Path, monkeypatch, files: dict[str, str]) -> None:
    """Write ``files`` (path -> text) under tmp_path and point the walk at them."""
    for name, text in files.items():
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_text(text)
    monkeypatch.setattr(sys.modules[__name__], "PACKAGE", tmp_path / "fusion")
    monkeypatch.setattr(sys.modules[__name__], "BENCHMARKS", tmp_path / "benchmarks")
