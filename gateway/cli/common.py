"""Helpers shared by subcommands: loading the config with errors printed, not raised."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from gateway.sim.composed import SimGatewayConfig

EXIT_BAD_INPUT = 2

#: The config a command reads when none is given: ``config/reclaimer.yaml`` in the current
#: working directory (the shipped one is the fallback, see :func:`load_or_report`).
LOCAL_CONFIG = Path("config") / "reclaimer.yaml"


def add_config_argument(parser: argparse.ArgumentParser, *, positional: bool = False) -> None:
    """Add the config file argument (default: ``config/reclaimer.yaml`` in the current
    directory, else the shipped one)."""
    text = "config YAML (default: ./config/reclaimer.yaml, else the shipped one)"
    if positional:
        parser.add_argument("config", nargs="?", default=None, help=text)
    else:
        parser.add_argument("--config", default=None, help=text)


def _channel(value: str) -> str:
    """argparse type of ``--channel``: a config file given as ``-c`` (its meaning before it
    became ``--channel``) is refused, not opened as a channel name."""
    if value.lower().endswith((".yaml", ".yml")):
        raise argparse.ArgumentTypeError(
            f"{value!r} is a config file: -c is --channel; give the config with --config"
        )
    return value


def add_bus_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``-i/--interface`` and ``-c/--channel``, the python-can overrides of ``bus:``
    (the short options are python-can's own, as in ``can.logger -i virtual -c x``).

    An interface other than the config's needs its channel (:func:`drivers.bus.open_bus`)."""
    parser.add_argument(
        "--interface", "-i", default=None, help="python-can interface (default: bus.interface)"
    )
    parser.add_argument(
        "--channel",
        "-c",
        type=_channel,
        default=None,
        help="python-can channel (default: bus.channel; needed with another --interface)",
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


def bus_arguments_problem(
    cfg: SimGatewayConfig, interface: str | None, channel: str | None
) -> str | None:
    """The usage error of ``-i`` without ``-c`` (another interface than the config's needs its
    own channel), the one line :func:`drivers.bus.open_bus` raises; None if none. For the
    commands whose bus failures exit 1, so that this bad input exits 2 as everywhere."""
    from drivers.bus import missing_channel_problem

    return missing_channel_problem(cfg.bus, interface, channel)


def report(problems: list[str]) -> None:
    """Print one line per problem to stderr."""
    for line in problems:
        print(line, file=sys.stderr)


def _outputs_here(cfg: SimGatewayConfig) -> SimGatewayConfig:
    """The shipped config with the directories it writes into (recordings, the face's PKI and
    cache) resolved as if it were ``./config/reclaimer.yaml``: in the current directory, not
    the install tree (``recording.directory: ../logs`` becomes ``./logs``). Its inputs (the
    DBC) stay where they ship."""
    here = Path.cwd() / LOCAL_CONFIG.parent

    def out(d: str) -> str:
        return d if Path(d).is_absolute() else str((here / d).resolve())

    o = cfg.face.opcua
    face = cfg.face.model_copy(
        update={
            "opcua": o.model_copy(
                update={
                    "pki_directory": out(o.pki_directory),
                    "address_space_cache": None
                    if o.address_space_cache is None
                    else out(o.address_space_cache),
                }
            )
        }
    )
    recording = cfg.recording.model_copy(update={"directory": out(cfg.recording.directory)})
    return cfg.model_copy(update={"recording": recording, "face": face})


def config_source(path: str | None) -> Path | None:
    """The file a command reads: ``path`` (relative to the current directory), else
    ``./config/reclaimer.yaml`` if there is one, else None (the shipped config)."""
    if path is not None:
        return Path(path)
    local = Path.cwd() / LOCAL_CONFIG
    return local if local.is_file() else None


def load_or_report(path: str | None, *, quiet: bool = False) -> SimGatewayConfig | None:
    """Load the config; on failure print one line per problem to stderr and return None.

    ``path`` None reads ``./config/reclaimer.yaml`` or, if the current directory has none,
    the shipped config, saying so in one line on stderr (unless ``quiet``) with its output
    directories moved into the current directory (:func:`_outputs_here`).

    The whole file is validated: the production sections and its ``sim:`` section (the file
    format carries the simulated reclaimer; see :mod:`gateway.sim.composed`).
    """
    from gateway.errors import ConfigError
    from gateway.sim.composed import load_sim_config

    source = config_source(path)
    try:
        cfg = load_sim_config(source)
    except ConfigError as e:
        report(e.problems)
        return None
    if source is None:
        from gateway.config import DEFAULT_CONFIG_PATH

        cfg = _outputs_here(cfg)
        if not quiet:
            print(
                f"config: no {LOCAL_CONFIG} in {Path.cwd()}; using the shipped "
                f"{DEFAULT_CONFIG_PATH} (recordings into {cfg.recording_dir})",
                file=sys.stderr,
            )
    return cfg


def say_writing(command: str, where: Path | str, *, file: bool = False) -> None:
    """The one line a command that writes files prints (stdout) at its start: the folder
    they go into (or the ``file``). Problems alone go to stderr."""
    into = "" if file else "into "
    print(f"{command}: writing {into}{where}", flush=True)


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
    from gateway.preflight import interface_problems, preflight_problems

    # -i without -c, before the device check, which would look for the config's channel name
    problem = (
        None
        if interface_problems(cfg, interface)
        else bus_arguments_problem(cfg, interface, channel)
    )
    if problem is not None:
        report([problem])
        return None

    problems = preflight_problems(cfg, interface=interface, channel=channel, record=record)
    if problems:
        report(problems)
        return None
    return cfg
