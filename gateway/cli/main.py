"""``reclaimer-gateway``: dispatch to a subcommand module, imported only when chosen."""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence
from types import ModuleType

#: subcommand name -> (module path, one-line summary for the top-level --help). Each module
#: defines HELP (its --help description), add_arguments() and run().
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "check-config": (
        "gateway.cli.check_config",
        "validate a config; print it in full or its errors",
    ),
    "decode": ("gateway.cli.decode", "live view of the devices' decoded CAN signals"),
    "run": ("gateway.cli.run", "the gateway daemon: control the reclaimer over CAN"),
    "demo": ("gateway.cli.demo", "the gateway against the simulated reclaimer, with summary"),
    "sim": ("gateway.cli.sim", "the simulated reclaimer's devices on a CAN bus"),
    "panel": ("gateway.cli.panel", "PLC stand-in: stop|auto|manual|setpoint|estop|reset"),
    "tune": ("gateway.cli.tune", "tune the Smith predictor's PID for the config's model"),
    "log": ("gateway.cli.log", "inspect, export (CSV, BLF, ASC, ...) or recover a recording"),
    "replay": ("gateway.cli.replay", "play a recording's CAN frames onto a bus"),
    "analyze": ("gateway.cli.analyze", "re-identify the plant from recordings; propose a config"),
    "experiment": ("gateway.cli.experiment", "identification experiment: excitation in MANUAL"),
    "fleet": ("gateway.cli.fleet", "re-identify a fleet's recordings on Dask; fleet report"),
    "face": ("gateway.cli.face", "read-only OPC UA server and Prometheus metrics"),
}


def _load(name: str) -> ModuleType:
    return importlib.import_module(SUBCOMMANDS[name][0])


def build_parser(argv: Sequence[str]) -> argparse.ArgumentParser:
    """The parser; only the chosen subcommand's module is imported."""
    parser = argparse.ArgumentParser(
        prog="reclaimer-gateway",
        description="Constant reclaiming-rate control of a bucket/disk reclaimer over CAN.",
        epilog="reclaimer-gateway COMMAND --help shows a command's options.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    chosen = next((a for a in argv if not a.startswith("-")), None)
    for name, (_, summary) in SUBCOMMANDS.items():
        if name == chosen:
            module = _load(name)
            p = sub.add_parser(name, help=module.HELP, description=module.HELP)
            module.add_arguments(p)
            p.set_defaults(_run=module.run)
        else:
            sub.add_parser(name, help=summary, add_help=False)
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
