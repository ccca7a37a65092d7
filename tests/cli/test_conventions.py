"""One CLI convention across subcommands (issue 20, finding 4): ``--duration-s``,
``-i/--interface`` and ``-c/--channel``, a one-line summary per command in ``--help``."""

from __future__ import annotations

import argparse

import pytest

from gateway.cli.main import _load, main

#: Every command that takes a duration.
DURATION_COMMANDS = ("run", "decode", "demo", "face", "sim", "panel")
#: Commands whose old spelling was ``--duration``: it stays, hidden.
OLD_DURATION_COMMANDS = ("run", "decode", "demo", "face")


def _parser(name: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=name)
    _load(name).add_arguments(p)
    return p


def _extra(name: str) -> list[str]:
    """Positional arguments a command needs to parse."""
    return {"panel": ["stop"], "replay": ["x.mcap"], "experiment": ["--signal", "prbs"]}.get(
        name, []
    )


@pytest.mark.parametrize("name", DURATION_COMMANDS)
def test_duration_s_everywhere(name: str) -> None:
    p = _parser(name)
    assert p.parse_args([*_extra(name), "--duration-s", "2.5"]).duration_s == 2.5
    assert "--duration-s" in p.format_help()


@pytest.mark.parametrize("name", OLD_DURATION_COMMANDS)
def test_old_duration_is_a_hidden_alias(name: str) -> None:
    p = _parser(name)
    assert p.parse_args(["--duration", "1.5"]).duration_s == 1.5
    default = p.parse_args([]).duration_s
    assert default == (240.0 if name == "demo" else None)
    assert "--duration " not in p.format_help() and "--duration\n" not in p.format_help()


@pytest.mark.parametrize("flag", ["--duration-s", "--duration"])
def test_run_stops_after_duration_s(flag: str) -> None:
    """The flag is wired through: ``run`` on a virtual bus stops by itself, exit 0."""
    import time

    t0 = time.monotonic()
    argv = ["run", "-i", "virtual", "--channel", f"conv-{flag}", "--no-record"]
    assert main([*argv, flag, "0.2", "--log-level", "ERROR"]) == 0
    assert time.monotonic() - t0 < 20.0
