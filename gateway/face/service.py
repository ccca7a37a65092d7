"""The face process: a bus listener thread, the OPC UA server and the metrics endpoint.

:class:`Face` owns no bus: the caller opens one (read-only use: the face never calls
``send``) and shuts it down. A bus error (interface down, a restarting controller) is logged
and retried; the face outlives the gateway's restarts and a silent bus, and its values go
uncertain, then bad, while no frames come.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import can
from prometheus_client import CollectorRegistry, start_http_server

from drivers.codecs import Codecs, build_codecs
from gateway.config import GatewayConfig
from gateway.errors import ConfigError
from gateway.face.auth import load_users
from gateway.face.metrics import FaceCollector
from gateway.face.model import FaceState, build_specs
from gateway.face.opcua import OpcUaFace
from gateway.face.pki import ensure_pki

log = logging.getLogger(__name__)


class BusListener(threading.Thread):
    """Receives frames into a :class:`FaceState` until stopped; never sends, never dies on a
    bus error (it waits ``retry_s`` and tries again)."""

    def __init__(self, bus: can.BusABC, state: FaceState, retry_s: float = 0.5) -> None:
        super().__init__(name="face-bus-listener", daemon=True)
        self.bus = bus
        self.state = state
        self.retry_s = retry_s
        self.errors = 0
        self._stop_event = threading.Event()

    def stop(self) -> None:
        """Ask the thread to end (within about 0.2 s)."""
        self._stop_event.set()

    def run(self) -> None:
        """Receive until stopped."""
        while not self._stop_event.is_set():
            try:
                msg = self.bus.recv(timeout=0.2)
            except (can.CanError, OSError, ValueError) as e:
                self.errors += 1
                if self.errors in (1, 10, 100) or self.errors % 1000 == 0:
                    log.warning("CAN receive failed (%d so far): %s", self.errors, e)
                self._stop_event.wait(self.retry_s)
                continue
            if msg is not None:
                try:
                    self.state.ingest(msg)
                except Exception:  # a frame never takes the face down
                    log.exception("frame not handled: %s", msg)


def free_port(address: str) -> int:
    """A TCP port free on ``address`` now (for port 0 in the config: tests)."""
    family = socket.AF_INET6 if ":" in address else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        s.bind((address, 0))
        return int(s.getsockname()[1])


def _url_host(address: str) -> str:
    return f"[{address}]" if ":" in address else address


@dataclass
class FacePorts:
    """The ports the face listens on (None: that listener is off)."""

    opcua: int | None
    metrics: int | None


class Face:
    """The plant-floor face over one open bus.

    Args:
        cfg: the validated configuration (``face.enabled`` is the caller's business).
        bus: an open python-can bus; the face only receives on it.
        codecs: prebuilt codecs (default: from the config's DBC).
        clock: monotonic clock, s (injectable).
    """

    def __init__(
        self,
        cfg: GatewayConfig,
        bus: can.BusABC,
        *,
        codecs: Codecs | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.cfg = cfg
        self.bus = bus
        self.codecs = codecs if codecs is not None else build_codecs(cfg)
        self.state = FaceState(cfg, self.codecs, clock=clock)
        self.specs = build_specs(cfg, self.codecs)
        self.listener = BusListener(bus, self.state)
        self.opcua: OpcUaFace | None = None
        self.registry = CollectorRegistry(auto_describe=False)
        self.registry.register(FaceCollector(self.state, self.specs))
        self._httpd: object | None = None
        self._http_thread: threading.Thread | None = None
        self.ports = FacePorts(None, None)
        self.endpoint_url: str | None = None

    async def start(self) -> None:
        """Start the listener, then OPC UA and the metrics endpoint.

        Raises:
            ConfigError: users cannot be loaded.
            PkiError: the PKI directory is unsafe or unusable.
            OSError: a port cannot be bound.
        """
        face = self.cfg.face
        addr = face.bind_address
        self.listener.start()
        if face.opcua.enabled:
            o = face.opcua
            users = load_users(
                ((u.name, u.password_hash) for u in o.users), self.cfg.face_users_file
            )
            if not users.hashes:
                raise ConfigError(["face.opcua.users: no users; anonymous access is never allowed"])
            pki, created = ensure_pki(
                self.cfg.face_pki_dir,
                o.application_uri,
                addr,
                days=o.certificate_validity_days,
                key_bits=o.certificate_key_bits,
            )
            if created:
                log.info("made the server certificate %s (key %s, 0600)", pki.cert, pki.key)
            port = o.port or free_port(addr)
            self.endpoint_url = f"opc.tcp://{_url_host(addr)}:{port}{o.endpoint_path}"
            self.opcua = OpcUaFace(
                self.state,
                self.specs,
                endpoint=self.endpoint_url,
                application_uri=o.application_uri,
                policies=o.security_policies,
                pki=pki,
                users=users,
                address_space_cache=self.cfg.face_address_space_cache,
                max_sessions=o.max_sessions,
                login_delay_initial_s=o.login_delay_initial_s,
                login_delay_max_s=o.login_delay_max_s,
            )
            await self.opcua.start()
            self.ports.opcua = port
        if face.prometheus.enabled:
            httpd, thread = start_http_server(
                face.prometheus.port, addr=addr, registry=self.registry
            )
            self._httpd, self._http_thread = httpd, thread
            self.ports.metrics = int(httpd.server_port)
            log.info("metrics on http://%s:%d/metrics", _url_host(addr), self.ports.metrics)

    async def refresh(self) -> None:
        """Push current values and qualities to OPC UA and emit new events."""
        if self.opcua is not None:
            await self.opcua.refresh()

    async def run(self, stop: asyncio.Event, on_refresh: Callable[[], None] | None = None) -> None:
        """Refresh every ``face.update_interval_s`` until ``stop`` is set."""
        interval = self.cfg.face.update_interval_s
        while not stop.is_set():
            try:
                await self.refresh()
            except Exception:  # one failed refresh is logged, never the end of the face
                log.exception("refresh failed")
            if on_refresh is not None:
                on_refresh()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(stop.wait(), timeout=interval)

    async def stop(self) -> None:
        """Stop the servers and the listener (the bus stays open: the caller owns it)."""
        if self.opcua is not None:
            await self.opcua.stop()
            self.opcua = None
        httpd = self._httpd
        if httpd is not None:
            httpd.shutdown()  # type: ignore[attr-defined]
            httpd.server_close()  # type: ignore[attr-defined]
            self._httpd = None
        self.listener.stop()
        if self.listener.is_alive():
            self.listener.join(timeout=2.0)
