"""Helpers shared by subcommands: loading the config with errors printed, not raised."""

from __future__ import annotations

import argparse
import sys
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from gateway.sim.composed import SimGatewayConfig

EXIT_BAD_INPUT = 2


def add_config_argument(parser: argparse.ArgumentParser, *, positional: bool = False) -> None:
    """Add the config file argument (default: the shipped config/reclaimer.yaml)."""
    if positional:
        parser.add_argument("config", nargs="?", default=None, help="config YAML file")
    else:
        parser.add_argument(
            "--config", "-c", default=None, help="config YAML (default: config/reclaimer.yaml)"
        )


def add_duration_argument(
    parser: argparse.ArgumentParser, *, default: float | None = None, help: str
) -> None:
    """Add ``--duration-s`` (dest ``duration_s``, seconds) and the old ``--duration`` spelling
    as a hidden alias of it."""
    parser.add_argument("--duration-s", type=float, default=default, metavar="S", help=help)
    parser.add_argument(
        "--duration",
        type=float,
        dest="duration_s",
        default=argparse.SUPPRESS,
        help=argparse.SUPPRESS,
    )


def report(problems: list[str]) -> None:
    """Print one line per problem to stderr."""
    for line in problems:
        print(line, file=sys.stderr)


def load_or_report(path: str | None) -> SimGatewayConfig | None:
    """Load the config; on failure print one line per problem to stderr and return None.

    The whole file is validated: the production sections and its ``sim:`` section (the file
    format carries the simulated reclaimer; see :mod:`gateway.sim.composed`).
    """
    from gateway.errors import ConfigError
    from gateway.sim.composed import load_sim_config

    try:
        return load_sim_config(path)
    except ConfigError as e:
        report(e.problems)
        return None


def load_checked_or_report(
    path: str | None,
    *,
    interface: str | None = None,
    channel: str | None = None,
    record: bool = True,
) -> SimGatewayConfig | None:
    """:func:`load_or_report`, then the checks against the machine (DBC, bus interface,
    recording directory; :mod:`gateway.preflight`). ``check-config`` and ``run`` both load
    through this one path, so that ``check-config`` exiting 0 means ``run`` starts."""
    cfg = load_or_report(path)
    if cfg is None:
        return None
    from gateway.preflight import preflight_problems

    problems = preflight_problems(cfg, interface=interface, channel=channel, record=record)
    if problems:
        report(problems)
        return None
    return cfg
