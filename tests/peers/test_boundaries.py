"""planner.peers is a standalone adapter: numpy + zenoh, none of the planner's math."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

WIRE = Path(__file__).resolve().parents[2] / "planner" / "peers" / "wire.py"

MATH = ("planner.model", "planner.spline", "planner.gramian", "planner.metrics",
        "planner.estimation", "planner.optimize", "planner.daemon")


def _modules_after(stmt: str) -> set[str]:
    code = f"import sys; {stmt}; print('\\n'.join(sorted(sys.modules)))"
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True)
    return set(out.stdout.split())


def test_peers_imports_no_math_module_and_no_scipy_or_casadi():
    mods = _modules_after("import planner.peers, planner.peers.bench")
    assert not [m for m in mods if m.startswith(MATH)]
    assert "scipy" not in mods and "casadi" not in mods


def test_the_codec_needs_no_zenoh():
    code = ("import sys, importlib.util\n"
            "sys.modules['zenoh'] = None  # any import of zenoh now raises ImportError\n"
            f"spec = importlib.util.spec_from_file_location('cg_wire', {str(WIRE)!r})\n"
            "m = importlib.util.module_from_spec(spec); sys.modules['cg_wire'] = m\n"
            "spec.loader.exec_module(m)\n"
            "print(m.Clock(1.0, 2).encode().hex())\n")
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True)
    assert out.stdout.strip().startswith("4347")  # b"CG"
