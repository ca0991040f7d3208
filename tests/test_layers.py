"""The package's layers: imports point one way (architecture issue; README "Concepts").

    foundation (errors, geometry, robot, files, data, control_newton) -> format -> sensors
    -> estimators -> replan | evaluation -> report -> tools -> cli

A module may import its own layer and the layers below it, never one above; the
foundation's modules use each other, while ``replan`` and ``evaluation`` stand side by
side and do not import each other. Every import counts,
the ones inside functions and under ``TYPE_CHECKING`` too.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "fusion"

#: Layer of each top-level part of the package; equal numbers are peers.
LAYERS = {
    "errors": 0,
    "geometry": 0,
    "robot": 0,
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
