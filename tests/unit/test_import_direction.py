"""Direction of imports (docs/architecture.md): the pure core sees numpy, scipy and casadi
only; neither planner/ nor flight/ imports sim/."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PURE = ("model", "spline", "gramian", "metrics", "estimation", "optimize", "backend", "safety",
        "rejoin", "consistency")
ALLOWED_PURE = {"numpy", "scipy", "casadi", "planner", "__future__", "dataclasses", "enum",
                "typing", "math", "logging", "time", "functools", "collections"}


def top_level_imports(path: Path) -> set[str]:
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.add(node.module.split(".")[0])
    return out


def test_pure_core_imports_only_math():
    for name in PURE:
        bad = top_level_imports(ROOT / "planner" / f"{name}.py") - ALLOWED_PURE
        assert not bad, (name, bad)


def test_planner_and_flight_never_import_sim():
    for package in ("planner", "flight"):
        for path in (ROOT / package).rglob("*.py"):
            assert "sim" not in top_level_imports(path), path
