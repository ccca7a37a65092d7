"""The face's OPC UA server under attack by real asyncua clients: wrong passwords, too many
sessions, security policies and modes it does not offer. Refusals are quick and clean (an
OPC UA status to the client, one WARNING line in the log, never an error or a traceback),
and the value refresh goes on."""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import logging
import time
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import can
import pytest
from asyncua import Client, ua
from asyncua.crypto.security_policies import (
    SecurityPolicyAes128Sha256RsaOaep,
    SecurityPolicyBasic256Sha256,
)

from gateway.face.service import Face
from gateway.sim.composed import SimGatewayConfig
from tests.face.conftest import (
    PASSWORD,
    ClientCert,
    face_config,
    make_client,
    secure,
    trust,
)

_channels = itertools.count()


def channel() -> str:
    return f"face-attack-{next(_channels)}"


@contextlib.asynccontextmanager
async def face_with_refreshes(cfg: SimGatewayConfig) -> AsyncIterator[tuple[Face, list[float]]]:
    """The face on a virtual bus, running its refresh loop; yields it and the monotonic times
    of its refreshes (s)."""
    bus = can.Bus(interface="virtual", channel=channel(), ignore_config=True)
    face = Face(cfg, bus)
    stamps: list[float] = []
    stop = asyncio.Event()
    try:
        await face.start()
        task = asyncio.create_task(
            face.run(stop, on_refresh=lambda: stamps.append(time.monotonic()))
        )
        try:
            yield face, stamps
        finally:
            stop.set()
            await task
    finally:
        await face.stop()
        bus.shutdown()


def attack_cfg(tmp_path: Path, password_hash: str, cache: Path, **opcua: Any) -> SimGatewayConfig:
    """The test face config with ``face.opcua`` keys overridden."""
    base = {
        "port": 0,
        "pki_directory": str(tmp_path / "pki"),
        "address_space_cache": str(cache),
        "users": [{"name": "scada", "password_hash": password_hash}],
    }
    return face_config(tmp_path, password_hash, {"opcua": {**base, **opcua}})


async def refused_code(client: Client) -> tuple[int | None, float]:
    """Connect ``client`` expecting a refusal: the status code (None if not an OPC UA status)
    and how long the refusal took, s."""
    t0 = time.monotonic()
    with pytest.raises((ua.UaError, ua.UaStatusCodeError, OSError, TimeoutError)) as exc:
        await client.connect()
    with contextlib.suppress(Exception):
        await client.disconnect()
    return getattr(exc.value, "code", None), time.monotonic() - t0


def server_problems(records: list[logging.LogRecord]) -> list[str]:
    """Server-side records above WARNING, or with a traceback (the client's own are not ours)."""
    return [
        f"{r.name}: {r.levelname}: {r.getMessage()}"
        for r in records
        if not r.name.startswith("asyncua.client")
        and (r.levelno > logging.WARNING or r.exc_info is not None)
    ]


def test_sign_only_and_unoffered_policies_are_refused_at_once_without_traceback(
    tmp_path: Path,
    password_hash: str,
    address_space_cache: Path,
    client_cert: ClientCert,
    caplog: pytest.LogCaptureFixture,
) -> None:
    """A client asking for Sign only (of an offered policy) or for a policy not offered gets
    BadSecurityModeRejected / BadSecurityPolicyRejected in well under its timeout; the log has
    one WARNING line each and no traceback."""
    caplog.set_level(logging.INFO)
    cfg = attack_cfg(tmp_path, password_hash, address_space_cache)
    server_cert = str(cfg.face_pki_dir / "own" / "cert.der")

    async def scenario() -> None:
        async with face_with_refreshes(cfg) as (face, _):
            trust(cfg, client_cert)
            sign_only = make_client(face, client_cert)
            await sign_only.set_security(
                SecurityPolicyBasic256Sha256,
                str(client_cert.cert),
                str(client_cert.key),
                server_certificate=server_cert,
                mode=ua.MessageSecurityMode.Sign,
            )
            code, took = await refused_code(sign_only)
            assert code == ua.StatusCodes.BadSecurityModeRejected
            assert took < 3.0, took  # the client's timeout is 10 s
            other = make_client(face, client_cert)
            await other.set_security(
                SecurityPolicyAes128Sha256RsaOaep,  # not in face.opcua.security_policies
                str(client_cert.cert),
                str(client_cert.key),
                server_certificate=server_cert,
                mode=ua.MessageSecurityMode.SignAndEncrypt,
            )
            code, took = await refused_code(other)
            assert code == ua.StatusCodes.BadSecurityPolicyRejected
            assert took < 3.0, took
            # The face still serves a well-behaved client.
            ok = make_client(face, client_cert)
            await secure(ok, cfg, client_cert)
            async with ok:
                await ok.nodes.server_state.read_value()

    asyncio.run(scenario())
    assert server_problems(caplog.records) == []
    refusals = [
        r.getMessage() for r in caplog.records if "refused secure channel" in r.getMessage()
    ]
    assert len(refusals) == 2, refusals
    assert (
        "security mode Sign of http://opcfoundation.org/UA/SecurityPolicy#Basic256Sha256 "
        "not offered (only SignAndEncrypt)"
    ) in refusals[0]
    assert "SecurityPolicy#Aes128_Sha256_RsaOaep not offered" in refusals[1]
    assert all(r.levelno == logging.WARNING for r in caplog.records if "refused" in r.getMessage())


def test_session_limit_refuses_extra_sessions_cleanly(
    tmp_path: Path,
    password_hash: str,
    address_space_cache: Path,
    client_cert: ClientCert,
    caplog: pytest.LogCaptureFixture,
) -> None:
    """With face.opcua.max_sessions = 2, a third session is refused with BadTooManySessions
    (before any password is checked); once one closes, a new one gets in."""
    caplog.set_level(logging.INFO)
    cfg = attack_cfg(tmp_path, password_hash, address_space_cache, max_sessions=2)

    async def scenario() -> None:
        async with face_with_refreshes(cfg) as (face, _):
            trust(cfg, client_cert)
            first, second = make_client(face, client_cert), make_client(face, client_cert)
            for c in (first, second):
                await secure(c, cfg, client_cert)
                await c.connect()
            assert face.opcua is not None and face.opcua.guard is not None
            passwords = face.opcua.guard.users.passwords
            checks = passwords.checks
            third = make_client(face, client_cert)
            await secure(third, cfg, client_cert)
            code, took = await refused_code(third)
            assert code == ua.StatusCodes.BadTooManySessions
            assert took < 3.0
            assert passwords.checks == checks  # refused before scrypt
            # The two sessions still read.
            for c in (first, second):
                await c.nodes.server_state.read_value()
            await first.disconnect()
            fourth = make_client(face, client_cert)
            await secure(fourth, cfg, client_cert)
            async with fourth:
                await fourth.nodes.server_state.read_value()
            await second.disconnect()

    asyncio.run(scenario())
    assert server_problems(caplog.records) == []
    lines = [r for r in caplog.records if "refused session" in r.getMessage()]
    assert len(lines) == 1 and lines[0].levelno == logging.WARNING
    assert "2 sessions open (face.opcua.max_sessions)" in lines[0].getMessage()


def test_wrong_passwords_are_throttled_and_the_refresh_goes_on(
    tmp_path: Path,
    password_hash: str,
    address_space_cache: Path,
    client_cert: ClientCert,
    caplog: pytest.LogCaptureFixture,
) -> None:
    """Wrong passwords in a row from one address: each refusal comes later (0.4 s, then 0.8 s
    of throttle), the value refresh keeps its interval meanwhile, a good login from the same
    address after the delay gets in, and no password reaches the log."""
    caplog.set_level(logging.INFO)
    cfg = attack_cfg(
        tmp_path,
        password_hash,
        address_space_cache,
        login_delay_initial_s=0.4,
        login_delay_max_s=0.8,
    )
    interval = cfg.face.update_interval_s

    async def scenario() -> tuple[list[float], list[float]]:
        async with face_with_refreshes(cfg) as (face, stamps):
            trust(cfg, client_cert)
            took: list[float] = []
            t_start = time.monotonic()
            for _ in range(4):
                wrong = make_client(face, client_cert, password=PASSWORD + "!")
                await secure(wrong, cfg, client_cert)
                code, t = await refused_code(wrong)
                assert code == ua.StatusCodes.BadUserAccessDenied
                took.append(t)
            good = make_client(face, client_cert)
            await secure(good, cfg, client_cert)
            async with good:
                await good.nodes.server_state.read_value()
            during = [s for s in stamps if s >= t_start]
            return took, [b - a for a, b in itertools.pairwise(during)]

    took, gaps = asyncio.run(scenario())
    # The first refusal is not delayed; the second waits 0.4 s, the third and fourth 0.8 s.
    assert took[1] >= 0.4 and took[2] >= 0.8 and took[3] >= 0.8, took
    assert took[1] >= took[0] + 0.2, took
    assert gaps and max(gaps) < interval + 0.3, (max(gaps), interval)
    lines = [
        r.getMessage() for r in caplog.records if "wrong user name or password" in r.getMessage()
    ]
    assert [line.split("(")[1].split(" in a row")[0] for line in lines] == ["1", "2", "3", "4"]
    assert all(PASSWORD not in r.getMessage() for r in caplog.records)
    assert server_problems(caplog.records) == []


def test_concurrent_logins_do_not_stall_the_refresh(
    tmp_path: Path,
    password_hash: str,
    address_space_cache: Path,
    client_cert: ClientCert,
) -> None:
    """Eight clients logging in at once (eight scrypt checks): the refresh loop's gaps stay near
    its interval, where checks on the event loop stalled it for all of them in a row."""
    cfg = attack_cfg(tmp_path, password_hash, address_space_cache, max_sessions=8)
    interval = cfg.face.update_interval_s

    async def scenario() -> tuple[list[float], int]:
        async with face_with_refreshes(cfg) as (face, stamps):
            trust(cfg, client_cert)
            clients = [make_client(face, client_cert) for _ in range(8)]
            for c in clients:
                await secure(c, cfg, client_cert)
            t_start = time.monotonic()
            await asyncio.gather(*(c.connect() for c in clients))
            t_end = time.monotonic()
            for c in clients:
                await c.nodes.server_state.read_value()
            await asyncio.gather(*(c.disconnect() for c in clients))
            assert face.opcua is not None and face.opcua.guard is not None
            during = [s for s in stamps if t_start <= s <= t_end + interval]
            checks = face.opcua.guard.users.passwords.checks
            return [b - a for a, b in itertools.pairwise(during)], checks

    gaps, checks = asyncio.run(scenario())
    assert checks == 8
    assert gaps and max(gaps) < interval + 0.3, (max(gaps), interval)


def test_handshakes_take_turns_so_the_loop_goes_round(tmp_path: Path) -> None:
    """Ten handshakes arriving together, each holding the loop 20 ms (the RSA work inside
    asyncua): taken one per loop iteration, a timer due meanwhile waits for one of them, not
    for all ten in a row."""
    from gateway.face.auth import UserTable
    from gateway.face.opcua import FaceUserManager, SessionGuard, TrustList
    from gateway.face.pki import Pki

    manager = FaceUserManager(UserTable({}), TrustList(Pki(tmp_path)))
    guard = SessionGuard(manager, max_sessions=20)

    async def handshake() -> None:
        async with guard.handshake_turn():
            time.sleep(0.02)  # blocking, like asyncua's RSA calls

    async def scenario() -> float:
        ticks: list[float] = []

        async def ticker() -> None:
            while True:
                ticks.append(time.monotonic())
                await asyncio.sleep(0.005)

        t = asyncio.create_task(ticker())
        await asyncio.sleep(0.02)
        await asyncio.gather(*(handshake() for _ in range(10)))
        await asyncio.sleep(0.02)  # a tick after the handshakes closes the last gap
        t.cancel()
        return max(b - a for a, b in itertools.pairwise(ticks))

    try:
        worst = asyncio.run(scenario())
    finally:
        manager.close()
    assert worst < 0.1, worst  # all ten in a row: >= 0.2 s


def test_sessions_opened_at_once_respect_the_limit(
    tmp_path: Path,
    password_hash: str,
    address_space_cache: Path,
    client_cert: ClientCert,
) -> None:
    """Six clients opening sessions at the same moment against max_sessions = 3: exactly
    three get in, three get BadTooManySessions (the count and the new session are one step)."""
    cfg = attack_cfg(tmp_path, password_hash, address_space_cache, max_sessions=3)

    async def scenario() -> list[int | None]:
        async with face_with_refreshes(cfg) as (face, _):
            trust(cfg, client_cert)
            clients = [make_client(face, client_cert) for _ in range(6)]
            for c in clients:
                await secure(c, cfg, client_cert)

            async def attempt(c: Client) -> int | None:
                try:
                    await c.connect()
                except ua.UaStatusCodeError as e:
                    return int(e.code)
                return int(ua.StatusCodes.Good)

            codes = await asyncio.gather(*(attempt(c) for c in clients))
            for c, code in zip(clients, codes, strict=True):
                if code == ua.StatusCodes.Good:
                    await c.disconnect()
            return list(codes)

    codes = asyncio.run(scenario())
    assert sorted(codes, key=lambda c: c or 0) == sorted(
        [ua.StatusCodes.Good] * 3 + [ua.StatusCodes.BadTooManySessions] * 3
    ), codes


def test_a_second_create_session_on_a_channel_holds_no_extra_slot(
    tmp_path: Path,
    password_hash: str,
    address_space_cache: Path,
    client_cert: ClientCert,
) -> None:
    """asyncua keeps one session per channel: a client creating a second one before logging
    in replaces the first, which is closed, so one channel never holds two slots."""
    cfg = attack_cfg(tmp_path, password_hash, address_space_cache, max_sessions=1)

    async def scenario() -> None:
        async with face_with_refreshes(cfg) as (face, _):
            trust(cfg, client_cert)
            assert face.opcua is not None and face.opcua.guard is not None
            guard = face.opcua.guard
            c = make_client(face, client_cert)
            await secure(c, cfg, client_cert)
            await c.connect_socket()
            try:
                await c.send_hello()
                await c.open_secure_channel()
                await c.create_session()
                assert guard.live_sessions() == 1
                await c.create_session()  # refused if the first still held the only slot
                assert guard.live_sessions() == 1
                await c.activate_session(username="scada", password=PASSWORD)
                await c.nodes.server_state.read_value()
                await c.close_session()
            finally:
                c.disconnect_socket()

    asyncio.run(scenario())


async def _raw_exchange(face: Face, messages: list[bytes]) -> tuple[bytes, bool]:
    """Send raw bytes to the face's endpoint; return all it answers until it closes (or 5 s)
    and whether it closed the connection."""
    assert face.ports.opcua is not None
    reader, writer = await asyncio.open_connection("127.0.0.1", face.ports.opcua)
    try:
        for m in messages:
            writer.write(m)
        await writer.drain()
        data = b""
        closed = False
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(5.0):
                while chunk := await reader.read(65536):
                    data += chunk
                closed = True
        return data, closed
    finally:
        writer.close()


def _hello(url: str) -> bytes:
    from asyncua.ua.ua_binary import uatcp_to_binary

    hello = ua.Hello()
    hello.EndpointUrl = url
    return bytes(uatcp_to_binary(ua.MessageType.Hello, hello))


def _errors(data: bytes) -> list[int]:
    """The status codes of the OPC UA Error messages in ``data`` (after the Acknowledge)."""
    from asyncua.common.utils import Buffer
    from asyncua.ua.ua_binary import header_from_binary, struct_from_binary

    buf = Buffer(data)
    codes: list[int] = []
    while len(buf) >= 8:
        header = header_from_binary(buf)
        body = buf.copy(header.body_size)
        buf.skip(header.body_size)
        if header.MessageType == ua.MessageType.Error:
            codes.append(int(struct_from_binary(ua.ErrorMessage, body).Error.value))
    return codes


def test_garbage_secure_channel_requests_get_an_error_and_no_traceback(
    tmp_path: Path,
    password_hash: str,
    address_space_cache: Path,
    client_cert: ClientCert,
    caplog: pytest.LogCaptureFixture,
) -> None:
    """An OpenSecureChannel naming an offered policy but carrying garbage, one that cannot be
    decoded, and a garbage message after an accepted Hello: each answered with an OPC UA Error
    and the connection closed; one WARNING line each, no traceback."""
    import os
    import struct

    from asyncua.ua.ua_binary import struct_to_binary

    caplog.set_level(logging.INFO)
    cfg = attack_cfg(tmp_path, password_hash, address_space_cache)

    def opn(payload: bytes) -> bytes:
        return b"OPNF" + struct.pack("<II", 12 + len(payload), 0) + payload

    algo = ua.AsymmetricAlgorithmHeader()
    algo.SecurityPolicyURI = SecurityPolicyBasic256Sha256.URI
    algo.SenderCertificate = client_cert.der
    algo.ReceiverCertificateThumbPrint = b"\x00" * 20
    forged = opn(bytes(struct_to_binary(algo)) + os.urandom(256))
    undecodable = opn(b"\xff\xff\xff\x7f" + os.urandom(16))  # a 2 GiB policy URI
    stray = b"MSGF" + struct.pack("<II", 12 + 64, 7) + os.urandom(64)

    async def scenario() -> list[tuple[list[int], bool]]:
        async with face_with_refreshes(cfg) as (face, _):
            trust(cfg, client_cert)
            assert face.endpoint_url is not None
            out = []
            for m in (forged, undecodable, stray):
                data, closed = await _raw_exchange(face, [_hello(face.endpoint_url), m])
                out.append((_errors(data), closed))
            return out

    results = asyncio.run(scenario())
    for codes, closed in results:
        assert len(codes) == 1 and closed, results
        assert ua.StatusCode(codes[0]).is_bad()
    assert server_problems(caplog.records) == []
    lines = [r for r in caplog.records if "refused secure channel" in r.getMessage()]
    assert len(lines) == 3 and all(r.levelno == logging.WARNING for r in lines), [
        r.getMessage() for r in lines
    ]


def test_a_pasted_trusted_certificate_gets_no_session_slot(
    tmp_path: Path,
    password_hash: str,
    address_space_cache: Path,
    client_cert: ClientCert,
) -> None:
    """A client whose channel carries an untrusted certificate, claiming a trusted client's
    (public) certificate in CreateSession, is refused there; it holds no slot: with
    face.opcua.max_sessions = 1 the trusted client still gets in."""
    import os

    from tests.face.conftest import make_client_cert

    cfg = attack_cfg(tmp_path, password_hash, address_space_cache, max_sessions=1)
    stranger = make_client_cert(tmp_path / "stranger", "stranger")

    async def scenario() -> int:
        async with face_with_refreshes(cfg) as (face, _):
            trust(cfg, client_cert)
            intruder = make_client(face, stranger)
            await secure(intruder, cfg, stranger)
            await intruder.connect_socket()
            try:
                await intruder.send_hello()
                await intruder.open_secure_channel()
                params = ua.CreateSessionParameters()
                params.ClientDescription = ua.ApplicationDescription()
                params.ClientDescription.ApplicationUri = intruder.application_uri
                params.ClientDescription.ApplicationType = ua.ApplicationType.Client
                params.EndpointUrl = face.endpoint_url
                params.SessionName = "intruder"
                params.RequestedSessionTimeout = 30_000
                params.MaxResponseMessageSize = 0
                params.ClientNonce = os.urandom(32)
                params.ClientCertificate = client_cert.der  # the trusted client's, pasted
                with pytest.raises(ua.UaStatusCodeError) as exc:
                    await intruder.uaclient.create_session(params)
                code = int(exc.value.code)
            finally:
                intruder.disconnect_socket()
            ok = make_client(face, client_cert)
            await secure(ok, cfg, client_cert)
            async with ok:
                await ok.nodes.server_state.read_value()
            return code

    assert asyncio.run(scenario()) == ua.StatusCodes.BadCertificateInvalid


def test_refused_certificates_do_not_fill_the_disk(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Each refused certificate is saved for review once, up to MAX_REJECTED files; beyond,
    the refusal says it was not saved (an attacker's self-signed certificates are free)."""
    from cryptography import x509

    import gateway.face.opcua as opcua
    from gateway.face.pki import Pki, make_certificate

    monkeypatch.setattr(opcua, "MAX_REJECTED", 3)
    pki = Pki(tmp_path / "pki")
    for d in (pki.trusted, pki.rejected):
        d.mkdir(parents=True)
    trust_list = opcua.TrustList(pki)
    certs = [
        x509.load_der_x509_certificate(make_certificate(f"c{i}", "urn:x", server=False, days=1)[0])
        for i in range(5)
    ]
    reasons = [trust_list.refusal(c, None) for c in certs]
    assert all(r is not None for r in reasons)
    assert len(list(pki.rejected.glob("*.der"))) == 3
    assert all("saved as" in str(r) for r in reasons[:3])
    assert all("not saved" in str(r) for r in reasons[3:])
    assert trust_list.refusal(certs[0], None) is not None  # a saved one again: still one file
    assert len(list(pki.rejected.glob("*.der"))) == 3
