"""``reclaimer-gateway decode``: a candump-like live view of our devices' decoded signals."""

from __future__ import annotations

import argparse
import dataclasses
import functools
import sys
import time
from enum import Enum, Flag
from typing import TYPE_CHECKING, TextIO

from drivers.contracts import Device
from gateway.cli.common import (
    EXIT_BAD_INPUT,
    add_bus_arguments,
    add_config_argument,
    add_duration_argument,
    load_or_report,
)

if TYPE_CHECKING:
    import can

    from drivers.codecs import Codecs

HELP = "show decoded signals of the reclaimer's devices on a bus, one line per frame or a table"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments: config, bus overrides, output style and stop conditions."""
    add_config_argument(parser)
    add_bus_arguments(parser)
    parser.add_argument(
        "--table", action="store_true", help="refreshing table of the latest value per frame"
    )
    parser.add_argument(
        "--all", action="store_true", help="also show frames with ids we do not know"
    )
    parser.add_argument("--count", type=int, default=None, help="stop after N frames")
    add_duration_argument(parser, help="stop after this many seconds")


#: Width of the device column: the longest device name, so that no name overflows it.
NAME_WIDTH = max(len(d.value) for d in Device)
#: Width of the data column: 8 bytes in hex (classic CAN); longer (FD) payloads are cut.
DATA_WIDTH = 8 * 3 - 1


@functools.cache
def _enum_fields() -> dict[tuple[str, str], type[Enum]]:
    """(reading class name, field) -> the enum its integer stands for. The readings carry
    the DBC's raw integers for these; their names are :mod:`gateway.safety`'s (State's
    agree with the DBC's VAL_ table, TripCode and Alarm have none in the DBC)."""
    from gateway.safety import Alarm, State, TripCode

    return {
        ("GatewayStatus", "state"): State,
        ("GatewayStatus", "trip_code"): TripCode,
        ("GatewayStatus2", "alarms"): Alarm,
    }


def named(reading: object, field: str, value: object) -> object:
    """``value`` of ``reading.field`` as its enum member when the field is an enum's
    integer (an unknown integer stays a number); otherwise ``value`` unchanged."""
    enum = _enum_fields().get((type(reading).__name__, field))
    if enum is None or isinstance(value, bool) or not isinstance(value, int):
        return value
    try:
        return enum(value)
    except ValueError:
        return value


def format_value(value: object) -> str:
    """One signal value for display: floats to 4 decimals, enums by name (flags as
    ``A|B``, none set as ``0``)."""
    if isinstance(value, Flag):
        names = [m.name for m in type(value) if m in value and m.name]
        return "|".join(names) if names else "0"
    if isinstance(value, Enum):
        return value.name
    if isinstance(value, bool):
        return "1" if value else "0"
    if isinstance(value, float):
        return f"{value:.4f}".rstrip("0").rstrip(".") if value == value else "nan"
    return str(value)


def format_data(data: bytes) -> str:
    """The payload in hex, one byte per pair, padded to :data:`DATA_WIDTH`; a payload longer
    than 8 bytes (CAN FD) shows its first 7 bytes and ``..``."""
    text = data.hex(" ")
    if len(text) > DATA_WIDTH:
        text = data[:7].hex(" ") + " .."
    return f"{text:<{DATA_WIDTH}}"


def format_frame(msg: can.Message, name: str, reading: object) -> str:
    """One line of fixed-width columns: timestamp (s), id, [dlc], data bytes in hex, device,
    then its decoded signals (enums by name) or the invalid reason."""
    from drivers.common import Invalid

    fid = f"{msg.arbitration_id:08X}" if msg.is_extended_id else f"{msg.arbitration_id:03X}"
    dev = name if len(name) <= NAME_WIDTH else name[: NAME_WIDTH - 1] + "~"
    head = (
        f"{msg.timestamp:17.6f}  {fid:<8}  {'[' + str(msg.dlc) + ']':<4}  "
        f"{format_data(bytes(msg.data))}  {dev:<{NAME_WIDTH}}  "
    )
    if isinstance(reading, Invalid):
        return f"{head}INVALID: {reading.reason}"
    assert dataclasses.is_dataclass(reading)
    fields = [
        f"{f.name}={format_value(named(reading, f.name, getattr(reading, f.name)))}"
        for f in dataclasses.fields(reading)
        if f.name != "timestamp_s"
    ]
    return head + " ".join(fields)


def table_key(msg: can.Message, reading: object) -> tuple[bool, int, str]:
    """The table row of a frame: its id and, for a multiplexed frame such as GATEWAY_DIAG's
    pages, its page (the reading's kind), so that one page does not overwrite another."""
    return (msg.is_extended_id, msg.arbitration_id, type(reading).__name__)


def view(
    bus: can.BusABC,
    codecs: Codecs,
    out: TextIO,
    *,
    table: bool = False,
    show_unknown: bool = False,
    count: int | None = None,
    duration_s: float | None = None,
) -> int:
    """Decode frames from ``bus`` and print them until ``count`` frames or ``duration_s``.

    Returns the number of frames shown. Never raises on a frame.
    """
    shown = 0
    latest: dict[tuple[bool, int, str], str] = {}
    end = None if duration_s is None else time.monotonic() + duration_s
    last_draw = 0.0
    while count is None or shown < count:
        timeout = 0.5 if end is None else max(0.0, min(0.5, end - time.monotonic()))
        msg = bus.recv(timeout=timeout)
        if msg is None:
            if end is not None and time.monotonic() >= end:
                break
            continue
        name, reading = codecs.decode(msg)
        if name == Device.UNKNOWN and not show_unknown:
            continue
        line = format_frame(msg, name, reading)
        shown += 1
        if table:
            latest[table_key(msg, reading)] = line
            now = time.monotonic()
            if now - last_draw > 0.2 or (count is not None and shown >= count):
                out.write("\x1b[H\x1b[2J" + "\n".join(latest[k] for k in sorted(latest)) + "\n")
                out.flush()
                last_draw = now
        else:
            out.write(line + "\n")
            out.flush()
    return shown


def run(args: argparse.Namespace) -> int:
    """Open the bus, decode and print until stopped (Ctrl-C), --count or --duration-s."""
    cfg = load_or_report(args.config)
    if cfg is None:
        return EXIT_BAD_INPUT
    from drivers.bus import open_bus
    from drivers.codecs import build_codecs
    from gateway.errors import GatewayError

    try:
        codecs = build_codecs(cfg)
        bus = open_bus(
            cfg.bus,
            interface=args.interface,
            channel=args.channel,
            can_filters=None if args.all else codecs.filters(),
        )
    except GatewayError as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    from drivers.bus import in_process_note

    note = in_process_note(args.interface or cfg.bus.interface)
    if note is not None:
        print(f"decode: note: {note}", file=sys.stderr, flush=True)
    try:
        view(
            bus,
            codecs,
            sys.stdout,
            table=args.table,
            show_unknown=args.all,
            count=args.count,
            duration_s=args.duration_s,
        )
    except KeyboardInterrupt:
        pass
    finally:
        bus.shutdown()
    return 0
