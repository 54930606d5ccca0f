"""Direction of imports: the daemon and its ports never import pymavlink or zenoh; the
wiring (daemon_cli) is where the adapters meet."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def imported_modules(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            out.add(node.module)
    return out


def test_daemon_ports_and_config_import_no_transport():
    for name in ("daemon.py", "ports.py", "config.py"):
        mods = imported_modules(ROOT / "planner" / name)
        bad = {m for m in mods if m.split(".")[0] in ("pymavlink", "zenoh", "flight", "sim")
               or m in ("planner.peers.bus", "planner.peers.config", "planner.daemon_cli")}
        assert not bad, (name, bad)


def test_importing_the_daemon_loads_no_pymavlink():
    code = "import sys, planner.daemon; print('pymavlink' in sys.modules, 'flight' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT,
                         check=True).stdout.split()
    assert out == ["False", "False"]
