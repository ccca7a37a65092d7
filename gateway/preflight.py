"""What ``run`` needs beyond a valid schema, checked before it starts (and by ``check-config``).

The schema (:mod:`gateway.config`) checks the file on its own; this module checks the config
against the machine, so that ``check-config`` exiting 0 means ``run`` will start:

- the DBC file is a regular file that loads and carries every message and signal the codecs
  speak (:func:`drivers.codecs.build_codecs` is the check: the very codecs ``run`` builds);
- the bus interface is one python-can knows (``can.interfaces.VALID_INTERFACES``) and, on
  socketcan, the channel names a network interface of this machine; on udp_multicast, it is
  a multicast group address;
- the recording directory, when recording, is a directory or can be created as one, and is
  writable.

Each problem is one ``"yaml.path: message"`` line.
"""

from __future__ import annotations

import ipaddress
import os
import socket
from pathlib import Path

import can

from drivers.codecs import Codecs, build_codecs
from gateway.config import GatewayConfig
from gateway.errors import DriverError
from gateway.strictyaml import StrictYamlError, read_regular_file

#: Largest DBC file accepted, in bytes (the shipped one is ~6 kB).
MAX_DBC_BYTES = 16 << 20


def known_interfaces() -> frozenset[str]:
    """python-can's interface names (``can.interfaces.VALID_INTERFACES``)."""
    return frozenset(can.interfaces.VALID_INTERFACES)


def _resolved(base: Path, rel: str) -> Path | str:
    """``base / rel`` resolved, or the reason it cannot be (a symlink loop, a NUL byte)."""
    try:
        return (base / rel).resolve()
    except (OSError, RuntimeError, ValueError) as e:
        return " ".join(str(e).split())[:200] or type(e).__name__


def dbc_problems(cfg: GatewayConfig) -> tuple[list[str], Codecs | None]:
    """Problems of the DBC file, and the codecs built from it when there are none."""
    path = _resolved(cfg.base_dir, cfg.dbc.path)
    if isinstance(path, str):
        return [f"dbc.path: {cfg.dbc.path[:200]!r}: {path}"], None
    try:
        read_regular_file(path, MAX_DBC_BYTES, "DBC file")
    except StrictYamlError as e:
        return [f"dbc.path: {e.line}"], None
    try:
        codecs = build_codecs(cfg)
    except DriverError as e:
        return [f"dbc.path: {' '.join(str(e).split())[:300]}"], None
    except Exception as e:  # cantools can fail in ways its wrapper does not name
        return [f"dbc.path: {path}: invalid DBC ({type(e).__name__})"], None
    return [], codecs


def interface_problems(cfg: GatewayConfig, override: str | None = None) -> list[str]:
    """The bus interface (or the ``--interface`` override) is unknown to python-can."""
    iface = override if override is not None else cfg.bus.interface
    where = "--interface" if override is not None else "bus.interface"
    known = known_interfaces()
    if iface in known:
        return []
    return [
        f"{where}: {iface[:40]!r} is not a python-can interface (known: {', '.join(sorted(known))})"
    ]


def channel_problems(
    cfg: GatewayConfig, interface: str | None = None, channel: str | None = None
) -> list[str]:
    """On socketcan, the channel must name a network interface of this machine (checked by
    name, without opening it); on udp_multicast it must be a multicast group address (IPv4
    224.0.0.0/4 or IPv6 ff00::/8). Other interfaces' channels are checked when the bus
    opens."""
    iface = interface if interface is not None else cfg.bus.interface
    chan = channel if channel is not None else cfg.bus.channel
    where = "--channel" if channel is not None else "bus.channel"
    if iface == "udp_multicast":
        try:
            multicast = ipaddress.ip_address(chan).is_multicast
        except ValueError:
            multicast = False
        if not multicast:
            return [
                f"{where}: interface='udp_multicast' channel={chan[:40]!r}: not a multicast "
                "group address (e.g. 239.74.163.2)"
            ]
        return []
    if iface != "socketcan":
        return []
    try:
        socket.if_nametoindex(chan)
    except (OSError, ValueError):
        return [
            f"{where}: interface='socketcan' channel={chan[:40]!r}: no such network interface "
            "on this machine"
        ]
    return []


def recording_problems(cfg: GatewayConfig) -> list[str]:
    """The recording directory is not a directory, cannot be created or is not writable."""
    if not cfg.recording.enabled:
        return []
    resolved = _resolved(cfg.base_dir, cfg.recording.directory)
    if isinstance(resolved, str):
        return [f"recording.directory: {cfg.recording.directory[:200]!r}: {resolved}"]
    where = f"recording.directory: {resolved}"
    probe = resolved
    try:
        while not probe.exists():
            if probe.parent == probe:
                return [f"{where}: no existing parent directory"]
            probe = probe.parent
        if not probe.is_dir():
            if probe == resolved:
                return [f"{where}: exists and is not a directory"]
            return [f"{where}: cannot be created, {probe} is not a directory"]
        if not os.access(probe, os.W_OK | os.X_OK):
            if probe == resolved:
                return [f"{where}: directory is not writable"]
            return [f"{where}: cannot be created, {probe} is not writable"]
    except OSError as e:
        return [f"{where}: {e.strerror or e}"]
    return []


def preflight_problems(
    cfg: GatewayConfig,
    *,
    interface: str | None = None,
    channel: str | None = None,
    record: bool = True,
) -> list[str]:
    """Every problem that would stop ``run`` from starting with ``cfg``.

    Args:
        cfg: a validated config.
        interface: the ``--interface`` override of ``run``, if any.
        channel: the ``--channel`` override of ``run``, if any.
        record: whether ``run`` records (False with ``--no-record``).
    """
    problems, _ = dbc_problems(cfg)
    unknown = interface_problems(cfg, interface)
    problems += unknown or channel_problems(cfg, interface, channel)
    if record:
        problems += recording_problems(cfg)
    return problems


__all__ = [
    "MAX_DBC_BYTES",
    "channel_problems",
    "dbc_problems",
    "interface_problems",
    "known_interfaces",
    "preflight_problems",
    "recording_problems",
]
