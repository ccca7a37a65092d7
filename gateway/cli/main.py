"""``reclaimer-gateway``: dispatch to a subcommand module, imported only when chosen."""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence
from types import ModuleType

#: subcommand name -> module path. Each module defines HELP, add_arguments() and run().
SUBCOMMANDS: dict[str, str] = {
    "check-config": "gateway.cli.check_config",
    "decode": "gateway.cli.decode",
    "run": "gateway.cli.run",
    "demo": "gateway.cli.demo",
    "sim": "gateway.cli.sim",
    "panel": "gateway.cli.panel",
    "tune": "gateway.cli.tune",
    "log": "gateway.cli.log",
    "replay": "gateway.cli.replay",
    "analyze": "gateway.cli.analyze",
    "experiment": "gateway.cli.experiment",
    "fleet": "gateway.cli.fleet",
    "face": "gateway.cli.face",
}


def _load(name: str) -> ModuleType:
    return importlib.import_module(SUBCOMMANDS[name])


def build_parser(argv: Sequence[str]) -> argparse.ArgumentParser:
    """The parser; only the chosen subcommand's module is imported."""
    parser = argparse.ArgumentParser(
        prog="reclaimer-gateway",
        description="Constant reclaiming-rate control of a bucket/disk reclaimer over CAN.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    chosen = next((a for a in argv if not a.startswith("-")), None)
    for name in SUBCOMMANDS:
        if name == chosen:
            module = _load(name)
            p = sub.add_parser(name, help=module.HELP, description=module.HELP)
            module.add_arguments(p)
            p.set_defaults(_run=module.run)
        else:
            sub.add_parser(name, help=f"see: reclaimer-gateway {name} --help", add_help=False)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the console script; returns the exit code."""
    args_list = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser(args_list)
    args = parser.parse_args(args_list)
    run = getattr(args, "_run", None)
    if run is None:  # pragma: no cover - argparse requires a known subcommand
        parser.print_help()
        return 2
    try:
        code: int = run(args)
    except KeyboardInterrupt:
        return 130
    return code


if __name__ == "__main__":
    sys.exit(main())
