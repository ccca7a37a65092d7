"""gateway.control holds no plant truth: nothing in it imports gateway.sim (not even lazily)."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import gateway.control

CONTROL_DIR = Path(gateway.control.__file__).parent


def _imported_modules(path: Path) -> list[str]:
    """Every module an ``import`` or ``from ... import`` in ``path`` names (any nesting)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    names: list[str] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.extend(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module is not None and node.level == 0:
            names.append(node.module)
            names.extend(f"{node.module}.{a.name}" for a in node.names)
    return names


def test_no_control_module_imports_the_simulator() -> None:
    files = sorted(CONTROL_DIR.rglob("*.py"))
    assert len(files) >= 5  # the package really was found
    offenders = {
        f"{f.relative_to(CONTROL_DIR)}: {m}"
        for f in files
        for m in _imported_modules(f)
        if m == "gateway.sim" or m.startswith("gateway.sim.")
    }
    assert not offenders, sorted(offenders)


def test_importing_every_control_module_loads_no_simulator_module() -> None:
    mods = [
        f"gateway.control.{f.stem}"
        for f in sorted(CONTROL_DIR.glob("*.py"))
        if f.stem != "__init__"
    ]
    code = (
        "import importlib, sys\n"
        f"for m in {mods!r}: importlib.import_module(m)\n"
        "print(sorted(m for m in sys.modules\n"
        "             if m == 'gateway.sim' or m.startswith('gateway.sim.')))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], check=True, capture_output=True, text=True
    ).stdout.strip()
    assert out == "[]"
