"""Fixtures for the face: a PKI with a trusted client certificate, a config with the face on
(loopback, ephemeral ports), the gateway + simulated plant paced in real time on a virtual bus,
and a real asyncua client."""

from __future__ import annotations

import asyncio
import copy
import threading
import time
from collections.abc import AsyncIterator, Iterator
from contextlib import asynccontextmanager, contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can
import pytest
from asyncua import Client, ua
from asyncua.crypto.security_policies import SecurityPolicyAes256Sha256RsaPss

from gateway.cosim import CoSim, cosim
from gateway.face.auth import hash_password
from gateway.face.pki import make_certificate, write_private
from gateway.face.service import Face
from gateway.sim.composed import SimGatewayConfig, load_sim_config, parse_sim_config
from gateway.sim.faults import FaultSchedule

USER = "scada"
PASSWORD = "correct horse battery"
CLIENT_URI = "urn:reclaimer-test:scada-client"


@dataclass(frozen=True)
class ClientCert:
    """A client application certificate and key on disk."""

    cert: Path
    key: Path
    der: bytes


def make_client_cert(directory: Path, name: str) -> ClientCert:
    """A self-signed OPC UA client certificate (ApplicationUri CLIENT_URI)."""
    der, key = make_certificate(name, CLIENT_URI, server=False, days=30)
    directory.mkdir(parents=True, exist_ok=True)
    cert_path, key_path = directory / f"{name}.der", directory / f"{name}.pem"
    cert_path.write_bytes(der)
    write_private(key_path, key)
    return ClientCert(cert_path, key_path, der)


@pytest.fixture(scope="session")
def password_hash() -> str:
    """The test user's hash (made once: scrypt is slow on purpose)."""
    return hash_password(PASSWORD)


@pytest.fixture(scope="session")
def address_space_cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One OPC UA address-space cache for the session (as in production: made once)."""
    return tmp_path_factory.mktemp("face-cache")


@pytest.fixture
def face_cfg(tmp_path: Path, password_hash: str, address_space_cache: Path) -> SimGatewayConfig:
    """The shipped config with the face on: loopback, ephemeral ports, a PKI under tmp_path,
    the panel starting in STOP."""
    return face_config(tmp_path, password_hash, cache=address_space_cache)


def face_config(
    tmp_path: Path,
    password_hash: str,
    face: dict[str, Any] | None = None,
    cache: Path | None = None,
) -> SimGatewayConfig:
    """The face config of :func:`face_cfg` with ``face`` keys overridden."""
    shipped = load_sim_config()
    data = copy.deepcopy(shipped.model_dump(mode="json"))
    data["sim"]["panel"]["mode"] = "stop"
    data["recording"]["enabled"] = False
    data["controller"]["setpoint_ramp_t_h_s"] = 200.0
    data["sim"]["geometry"]["initial_angle_deg"] = 0.0
    data["face"] = {
        "enabled": True,
        "bind_address": "127.0.0.1",
        "opcua": {
            "port": 0,
            "pki_directory": str(tmp_path / "pki"),
            "address_space_cache": None if cache is None else str(cache),
            "users": [{"name": USER, "password_hash": password_hash}],
        },
        "prometheus": {"port": 0},
        **(face or {}),
    }
    return parse_sim_config(data, base_dir=shipped.base_dir)


@pytest.fixture
def client_cert(tmp_path: Path) -> ClientCert:
    """A client certificate (not yet trusted)."""
    return make_client_cert(tmp_path / "client", "scada-client")


def trust(cfg: SimGatewayConfig, cert: ClientCert) -> None:
    """Put a client certificate in the face's trust list, as an engineer would."""
    (cfg.face_pki_dir / "trusted" / cert.cert.name).write_bytes(cert.der)


class PacedCoSim:
    """The gateway and the simulated reclaimer on a virtual bus, in simulated time paced to
    the wall clock (one simulated second per second) on a background thread."""

    def __init__(self, cs: CoSim) -> None:
        self.cs = cs
        self._orig = cs.clock.sleep_until_ns
        self._t0_wall = time.monotonic()
        self._t0_sim = cs.clock.now_ns()
        cs.clock.sleep_until_ns = self._paced  # type: ignore[method-assign]
        self.thread = threading.Thread(target=cs.gateway.run, name="paced-cosim", daemon=True)

    def _paced(self, deadline_ns: int) -> None:
        self._orig(deadline_ns)
        ahead = self._t0_wall + (deadline_ns - self._t0_sim) * 1e-9 - time.monotonic()
        if ahead > 0:
            time.sleep(ahead)

    def sim_time_s(self) -> float:
        """The simulated time now, s."""
        return self.cs.clock.now_ns() * 1e-9

    def at_offset(self, seconds: float, action: Any) -> None:
        """Run ``action`` ``seconds`` of simulated time from now."""
        self.cs.clock.at(self.sim_time_s() + seconds, action)

    def stop(self) -> None:
        """Stop the gateway (valve safe, final status) and wait for it."""
        self.cs.gateway.request_stop()
        self.thread.join(timeout=10.0)
        assert not self.thread.is_alive(), "the paced co-simulation did not stop"


@contextmanager
def paced_plant(
    cfg: SimGatewayConfig, channel: str, faults: FaultSchedule | None = None
) -> Iterator[PacedCoSim]:
    """A running paced co-simulation on ``channel``; stopped and its buses closed on exit."""
    with cosim(cfg, channel=channel, faults=faults) as cs:
        paced = PacedCoSim(cs)
        # STOP then AUTO once the gateway is out of INIT (it needs every device first).
        cs.clock.at(paced.sim_time_s() + 1.0, lambda: cs.panel.set_mode(_stop()))
        cs.clock.at(paced.sim_time_s() + 1.5, lambda: cs.panel.set_mode(_auto()))
        paced.thread.start()
        try:
            yield paced
        finally:
            if paced.thread.is_alive():
                paced.stop()


def _stop() -> Any:
    from drivers.plc import PlcMode

    return PlcMode.STOP


def _auto() -> Any:
    from drivers.plc import PlcMode

    return PlcMode.AUTO


class SendSpy:
    """Wraps a bus's send to prove the face never sends."""

    def __init__(self, bus: can.BusABC) -> None:
        self.calls = 0
        self._bus = bus
        self._send = bus.send
        bus.send = self._spy  # type: ignore[method-assign]

    def _spy(self, msg: can.Message, timeout: float | None = None) -> None:
        self.calls += 1
        self._send(msg, timeout)


@asynccontextmanager
async def running_face(cfg: SimGatewayConfig, channel: str) -> AsyncIterator[tuple[Face, SendSpy]]:
    """The face on its own virtual bus on ``channel``, refreshing until the block ends."""
    bus = can.Bus(interface="virtual", channel=channel, ignore_config=True)
    spy = SendSpy(bus)
    face = Face(cfg, bus)
    stop = asyncio.Event()
    try:
        await face.start()
        task = asyncio.create_task(face.run(stop))
        try:
            yield face, spy
        finally:
            stop.set()
            await task
    finally:
        await face.stop()
        bus.shutdown()


def make_client(
    face: Face, cert: ClientCert | None, user: str | None = USER, password: str | None = PASSWORD
) -> Client:
    """An asyncua client for the face (not connected yet)."""
    assert face.endpoint_url is not None
    client = Client(face.endpoint_url, timeout=10)
    client.application_uri = CLIENT_URI
    if user is not None:
        client.set_user(user)
    if password is not None:
        client.set_password(password)
    client.session_timeout = 30_000
    return client


async def secure(client: Client, cfg: SimGatewayConfig, cert: ClientCert) -> None:
    """Sign-and-encrypt with the client certificate, pinning the face's server certificate."""
    await client.set_security(
        SecurityPolicyAes256Sha256RsaPss,
        str(cert.cert),
        str(cert.key),
        server_certificate=str(cfg.face_pki_dir / "own" / "cert.der"),
        mode=ua.MessageSecurityMode.SignAndEncrypt,
    )


async def wait_for(predicate: Any, timeout_s: float = 10.0, step_s: float = 0.05) -> None:
    """Poll an async predicate until true; fail after ``timeout_s``."""
    end = time.monotonic() + timeout_s
    while True:
        if await predicate():
            return
        if time.monotonic() > end:
            raise AssertionError(f"condition not met within {timeout_s} s")
        await asyncio.sleep(step_s)
