"""``reclaimer-gateway check-config FILE``: validate a config and print it in full."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from gateway.cli.common import (
    EXIT_BAD_INPUT,
    add_config_argument,
    config_source,
    load_checked_or_report,
)

HELP = "validate a config file; print the effective config (defaults included) or its errors"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments: the config file (positional or --config)."""
    add_config_argument(parser, positional=True)
    parser.add_argument("--config", dest="config_opt", default=None, help=argparse.SUPPRESS)


def run(args: argparse.Namespace) -> int:
    """Print the effective config and return 0, or its problems and return 2.

    The checks are ``run``'s own (the schema, the DBC against the codecs, the bus interface
    against python-can, the recording directory), so 0 means ``run`` will start."""
    path = args.config_opt or args.config
    cfg = load_checked_or_report(path)
    if cfg is None:
        return EXIT_BAD_INPUT
    source = config_source(path)
    if source is None:
        from gateway.config import DEFAULT_CONFIG_PATH

        shown = f"the shipped {DEFAULT_CONFIG_PATH} (output directories in {Path.cwd()})"
    else:
        shown = str(source)
    sys.stdout.write(f"# effective config of {shown}\n")
    from drivers.bus import in_process_note

    note = in_process_note(cfg.bus.interface)
    if note is not None:
        sys.stdout.write(f"# note: {note}\n")
    sys.stdout.write(cfg.to_yaml())
    return 0
