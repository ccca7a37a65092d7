"""One CLI convention across subcommands (issue 20, finding 4): ``--duration-s``,
``-i/--interface`` and ``-c/--channel``, a one-line summary per command in ``--help``."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest

from gateway.cli.main import SUBCOMMANDS, _load, main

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
    return {
        "panel": ["stop"],
        "replay": ["x.mcap"],
        "experiment": ["--signal", "prbs", "--duration-s", "1"],
    }.get(name, [])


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


#: Every command that opens a bus.
BUS_COMMANDS = ("run", "decode", "sim", "panel", "replay", "face", "experiment")


@pytest.mark.parametrize("name", BUS_COMMANDS)
def test_interface_and_channel_short_options(name: str) -> None:
    p = _parser(name)
    args = p.parse_args([*_extra(name), "-i", "virtual", "-c", "chan0"])
    assert (args.interface, args.channel) == ("virtual", "chan0")
    args = p.parse_args([*_extra(name), "--interface", "pcan", "--channel", "PCAN_USBBUS1"])
    assert (args.interface, args.channel) == ("pcan", "PCAN_USBBUS1")
    assert "--config" in p.format_help()


@pytest.mark.parametrize("name", [*BUS_COMMANDS, "analyze", "fleet", "check-config", "tune"])
def test_minus_c_never_means_config(
    name: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """``-c`` was ``--config``; a config file given to it is one clear error, exit 2 (never
    opened as a channel name with the shipped config)."""
    cfg = tmp_path / "site.yaml"
    cfg.write_text("{}\n")
    argv = [name, *_extra(name), "-c", str(cfg)]
    if name in ("analyze", "fleet"):
        argv += [str(tmp_path), "--out", str(tmp_path / "out")]
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    if name in BUS_COMMANDS:
        assert "-c is --channel; give the config with --config" in err


@pytest.mark.parametrize(
    "argv",
    [
        ["decode", "-i", "socketcan", "--count", "1"],
        ["panel", "stop", "-i", "socketcan", "--duration-s", "0.1"],
        ["replay", "REC", "-i", "socketcan"],
        ["sim", "-i", "socketcan", "--duration-s", "0.1"],
        ["run", "-i", "socketcan", "--no-record", "--duration-s", "0.1"],
    ],
)
def test_another_interface_needs_its_channel(
    argv: list[str], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The rule holds on every bus command: ``-i`` other than the config's without ``-c``."""
    rec = tmp_path / "r.mcap"
    rec.write_bytes(b"")
    argv = [str(rec) if a == "REC" else a for a in argv]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "'socketcan' needs a channel (--channel)" in err and "Traceback" not in err


def test_top_level_help_has_a_summary_per_command(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """``--help`` lists every command with its one-line summary, not "see --help"."""
    monkeypatch.setenv("COLUMNS", "80")
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    assert "see:" not in out
    lines = out.splitlines()
    for name, (_, summary) in SUBCOMMANDS.items():
        assert len(summary) <= 60 and "\n" not in summary, name
        (i,) = [k for k, line in enumerate(lines) if line.split()[:1] == [name]]
        # the summary follows the name on its line, or alone on the next (a long name)
        row = lines[i] if len(lines[i].split()) > 1 else lines[i + 1]
        assert row.strip().removeprefix(name).strip() == summary, name


def test_every_summary_names_an_importable_command() -> None:
    for name in SUBCOMMANDS:
        module = _load(name)
        assert module.HELP and callable(module.run) and callable(module.add_arguments)
