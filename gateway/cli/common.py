"""Helpers shared by subcommands: loading the config with errors printed, not raised."""

from __future__ import annotations

import argparse
import sys
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from gateway.config import GatewayConfig

EXIT_BAD_INPUT = 2


def add_config_argument(parser: argparse.ArgumentParser, *, positional: bool = False) -> None:
    """Add the config file argument (default: the shipped config/reclaimer.yaml)."""
    if positional:
        parser.add_argument("config", nargs="?", default=None, help="config YAML file")
    else:
        parser.add_argument(
            "--config", "-c", default=None, help="config YAML (default: config/reclaimer.yaml)"
        )


def load_or_report(path: str | None) -> GatewayConfig | None:
    """Load the config; on failure print one line per problem to stderr and return None."""
    from gateway.config import load_config
    from gateway.errors import ConfigError

    try:
        return load_config(path)
    except ConfigError as e:
        for line in e.problems:
            print(line, file=sys.stderr)
        return None
