"""``reclaimer-gateway face --config F``: the plant-floor face (what its systemd unit starts).

A separate process from the gateway: it listens on the CAN bus (never sends), and serves OPC UA
and Prometheus metrics on ``face.bind_address``. It does nothing unless ``face.enabled``.
``--hash-password`` turns a password (read from stdin, never echoed or logged) into the hash
that goes into ``face.opcua.users`` or the users file.
"""

from __future__ import annotations

import argparse
import asyncio
import getpass
import logging
import signal
import sys
from typing import TYPE_CHECKING

from gateway.cli.common import (
    EXIT_BAD_INPUT,
    add_bus_arguments,
    add_config_argument,
    add_duration_argument,
    load_or_report,
    say_writing,
)

if TYPE_CHECKING:
    import can

    from drivers.codecs import Codecs
    from gateway.config import GatewayConfig

HELP = "run the plant-floor face: read-only OPC UA server and Prometheus metrics from the bus"

log = logging.getLogger("gateway.face")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments: config, bus overrides, --hash-password."""
    add_config_argument(parser)
    add_bus_arguments(parser)
    parser.add_argument(
        "--hash-password",
        action="store_true",
        help="read a password from stdin (prompted on a terminal), print its hash, exit",
    )
    add_duration_argument(parser, help="stop after this many seconds")
    parser.add_argument(
        "--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"]
    )


def _hash_password() -> int:
    from gateway.face.auth import hash_password

    if sys.stdin.isatty():
        password = getpass.getpass("password: ")
        if getpass.getpass("again: ") != password:
            print("error: the passwords differ", file=sys.stderr)
            return EXIT_BAD_INPUT
    else:
        password = sys.stdin.readline().rstrip("\r\n")
    if len(password) < 8:
        print("error: use at least 8 characters", file=sys.stderr)
        return EXIT_BAD_INPUT
    print(hash_password(password))
    return 0


def run(args: argparse.Namespace) -> int:
    """Run until SIGTERM/SIGINT; 0 on a clean stop or a disabled face, 2 on bad input."""
    if args.hash_password:
        return _hash_password()
    logging.basicConfig(
        level=args.log_level, format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    logging.getLogger("asyncua").setLevel(logging.WARNING)
    cfg = load_or_report(args.config)
    if cfg is None:
        return EXIT_BAD_INPUT
    if not cfg.face.enabled:
        print("the face is disabled (face.enabled: false in the config); nothing to do")
        return 0
    try:
        from drivers.bus import open_bus
        from drivers.codecs import build_codecs
        from gateway.errors import GatewayError
        from gateway.face import service as _service  # noqa: F401 - needs the face extra
    except ImportError as e:  # the face extra is not installed
        print(f"error: {e}; install with: pip install 'reclaimer-gateway[face]'", file=sys.stderr)
        return EXIT_BAD_INPUT
    try:
        codecs = build_codecs(cfg)
        bus = open_bus(cfg.bus, interface=args.interface, channel=args.channel)
    except GatewayError as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    if cfg.face.opcua.enabled:  # the server certificate is made on first start
        say_writing("face", cfg.face_pki_dir)
        if cfg.face_address_space_cache is not None:
            say_writing("face", cfg.face_address_space_cache)
    try:
        return asyncio.run(_serve(cfg, bus, codecs, args.duration_s))
    except GatewayError as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except OSError as e:
        print(f"error: cannot listen on {cfg.face.bind_address}: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    finally:
        bus.shutdown()


async def _serve(
    cfg: GatewayConfig, bus: can.BusABC, codecs: Codecs, duration: float | None
) -> int:
    from gateway.face.service import Face
    from gateway.systemd import Notifier, watchdog_interval_ns

    face = Face(cfg, bus, codecs=codecs)
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    if duration is not None:
        loop.call_later(duration, stop.set)
    notifier = Notifier()
    interval = watchdog_interval_ns()
    last_ping = [0.0]

    def on_refresh() -> None:
        now = loop.time()
        if interval is not None and now - last_ping[0] >= interval / 1e9:
            notifier.watchdog()
            last_ping[0] = now

    try:
        await face.start()
        where = ", ".join(
            w
            for w in (
                face.endpoint_url,
                None
                if face.ports.metrics is None
                else f"http://{cfg.face.bind_address}:{face.ports.metrics}/metrics",
            )
            if w
        )
        notifier.ready(status=f"serving {where}")
        log.info("face serving %s", where)
        await face.run(stop, on_refresh)
        notifier.stopping(status="stopping")
    finally:
        await face.stop()
        notifier.close()
    return 0
