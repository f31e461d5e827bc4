"""The package's layers: every import goes down the table of docs/architecture.md.

Read from the source (every ``import`` statement, including those inside functions and
under ``TYPE_CHECKING``), so an upward import fails here before it tangles the layers.
"""

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "src" / "continuum_servo"

# Rank of each top-level module or subpackage: a unit imports only units of lower rank.
RANKS = {
    "errors": 0,
    "geometry": 0,
    "camera": 0,
    "signals": 0,
    "config": 1,
    "kinematics": 1,
    "vision": 2,
    "jacobians": 2,
    "sim": 2,
    "excitation": 2,
    "correction": 3,
    "adaptation": 4,
    "control": 5,
    "safety": 6,
    "loop": 7,
    "tasks": 8,
    "logs": 9,
    "recording": 10,
    "estimate_file": 10,
    "replay": 11,
    "teleop": 11,
    "export": 11,
    "hardware": 12,
    "experiments": 13,
    "gym": 14,
    "app": 15,
    "cli": 16,
}


def _unit(path: Path) -> str:
    return path.relative_to(PACKAGE).parts[0].removesuffix(".py")


def _imports(path: Path) -> set[str]:
    found = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [node.module]
        else:
            continue
        found |= {n.split(".")[1] for n in names if n.startswith("continuum_servo.")}
    return found


SOURCES = sorted(p for p in PACKAGE.rglob("*.py") if p.name != "__init__.py" or p.parent != PACKAGE)


def test_every_unit_has_a_rank():
    assert {_unit(p) for p in SOURCES} <= set(RANKS)


@pytest.mark.parametrize("path", SOURCES, ids=lambda p: str(p.relative_to(PACKAGE)))
def test_imports_go_down_the_layers(path):
    unit = _unit(path)
    upward = {u for u in _imports(path) - {unit} if RANKS[u] >= RANKS[unit]}
    assert not upward, f"{unit} (rank {RANKS[unit]}) imports {sorted(upward)}"


def test_only_experiments_application_cli_and_gym_import_experiments():
    users = {_unit(p) for p in SOURCES if "experiments" in _imports(p)}
    assert users <= {"experiments", "app", "cli", "gym"}
