"""Import directions: the one-way flow drivers <- gateway, production schema <- simulator.

Imports are read with :mod:`ast` (not by importing), so a function-local import, a relative
import, a ``TYPE_CHECKING`` import and ``importlib.import_module("...")`` with a literal name all
count.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def _module_name(file: Path) -> str:
    rel = file.relative_to(ROOT).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def imported_modules(source: str, module: str, *, is_package: bool = False) -> set[str]:
    """Every module name ``source`` (the text of ``module``) imports, anywhere in the file."""
    tree = ast.parse(source)
    package = module if is_package else module.rpartition(".")[0]
    found: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)] if node.level > 1 else base
                prefix = ".".join(base)
                target = f"{prefix}.{node.module}" if node.module else prefix
            else:
                target = node.module or ""
            found.add(target)
            found.update(f"{target}.{alias.name}" for alias in node.names)
        elif (
            isinstance(node, ast.Call)
            and isinstance(node.func, ast.Attribute | ast.Name)
            and (node.func.attr if isinstance(node.func, ast.Attribute) else node.func.id)
            in ("import_module", "__import__")
            and node.args
            and isinstance(node.args[0], ast.Constant)
            and isinstance(node.args[0].value, str)
        ):
            found.add(node.args[0].value)
    return found


def imports_of(file: Path) -> set[str]:
    return imported_modules(
        file.read_text(encoding="utf-8"), _module_name(file), is_package=file.name == "__init__.py"
    )


def _under(name: str, package: str) -> bool:
    return name == package or name.startswith(package + ".")


def test_the_import_reader_sees_every_form_of_import() -> None:
    source = (
        "from typing import TYPE_CHECKING\n"
        "import gateway.errors\n"
        "if TYPE_CHECKING:\n"
        "    from gateway.config import BusConfig\n"
        "def f():\n"
        "    from ..gateway import sim\n"
        "    import importlib\n"
        "    importlib.import_module('gateway.sim.plant')\n"
        "from . import common\n"
    )
    found = imported_modules(source, "drivers.bus")
    assert {"gateway.errors", "gateway.config", "gateway.sim.plant", "drivers.common"} <= found
    # "from ..gateway import sim" from drivers.bus resolves above the top level: ".gateway"
    assert any(name.endswith("gateway.sim") for name in found)


def test_drivers_import_nothing_of_gateway() -> None:
    offenders = {
        str(f.relative_to(ROOT)): sorted(n for n in imports_of(f) if _under(n, "gateway"))
        for f in sorted((ROOT / "drivers").rglob("*.py"))
    }
    offenders = {k: v for k, v in offenders.items() if v}
    assert offenders == {}


def test_production_schema_does_not_know_the_simulator() -> None:
    names = imports_of(ROOT / "gateway" / "config.py")
    assert sorted(n for n in names if _under(n, "gateway.sim")) == []


def test_control_does_not_import_the_simulator() -> None:
    offenders = {
        str(f.relative_to(ROOT)): sorted(n for n in imports_of(f) if _under(n, "gateway.sim"))
        for f in sorted((ROOT / "gateway" / "control").rglob("*.py"))
    }
    offenders = {k: v for k, v in offenders.items() if v}
    assert offenders == {}


def test_one_exception_tree_rooted_in_drivers() -> None:
    import drivers.errors
    import gateway.errors as ge

    # the same class objects, not look-alikes
    assert ge.DriverError is drivers.errors.DriverError
    assert ge.BusError is drivers.errors.BusError
    assert ge.GatewayError is drivers.errors.GatewayError
    for cls in (
        ge.DriverError,
        ge.BusError,
        ge.ConfigError,
        ge.ControlError,
        ge.RecordingError,
        ge.SafetyError,
    ):
        assert issubclass(cls, ge.GatewayError)
    assert isinstance(drivers.errors.DriverError("x"), ge.GatewayError)
    assert not issubclass(ge.DriverError, ge.BusError)
    assert not issubclass(ge.ConfigError, ge.DriverError)


def test_a_codec_failure_is_caught_as_a_gateway_error(tmp_path: Path) -> None:
    from drivers.common import load_dbc
    from gateway.errors import GatewayError

    bad = tmp_path / "bad.dbc"
    bad.write_text("this is not a DBC\n", encoding="utf-8")
    with pytest.raises(GatewayError):
        load_dbc(str(bad))
