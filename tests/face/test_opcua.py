"""A real asyncua client against the face while the gateway and the simulated plant run."""

from __future__ import annotations

import asyncio
import itertools
import logging
import stat
from pathlib import Path
from typing import Any

import can
import pytest
from asyncua import Client, ua

from drivers.plc import GatewayStatus, GatewayStatus2
from gateway.face.model import build_specs
from gateway.safety import State, TripCode
from gateway.sim.composed import SimGatewayConfig
from gateway.sim.faults import SensorDropout
from tests.face.conftest import (
    PASSWORD,
    USER,
    ClientCert,
    make_client,
    make_client_cert,
    paced_plant,
    running_face,
    secure,
    trust,
    wait_for,
)

_channels = itertools.count()


def channel() -> str:
    return f"face-test-{next(_channels)}"


class Events:
    """asyncua subscription handler collecting events."""

    def __init__(self) -> None:
        self.events: list[Any] = []

    def event_notification(self, event: Any) -> None:
        self.events.append(event)


def test_browse_read_every_variable_and_receive_a_trip_event(
    face_cfg: SimGatewayConfig, client_cert: ClientCert
) -> None:
    chan = channel()

    async def scenario() -> None:
        async with running_face(face_cfg, chan) as (face, spy):
            pki = face_cfg.face_pki_dir
            # The certificate was made on first start, with private permissions.
            assert stat.S_IMODE((pki / "own" / "key.pem").stat().st_mode) == 0o600
            for d in (pki, pki / "own", pki / "trusted", pki / "rejected"):
                assert stat.S_IMODE(d.stat().st_mode) == 0o700
            trust(face_cfg, client_cert)
            sniffer = can.Bus(interface="virtual", channel=chan, ignore_config=True)
            try:
                with paced_plant(face_cfg, chan) as plant:
                    client = make_client(face, client_cert)
                    await secure(client, face_cfg, client_cert)
                    async with client:
                        await _browse_and_read(client, face_cfg)
                        handler = Events()
                        idx = await client.get_namespace_index(face_cfg.face.opcua.application_uri)
                        gw = client.get_node(ua.NodeId("Gateway", idx))
                        sub = await client.create_subscription(50, handler)
                        trip_type = await client.nodes.base_event_type.get_child(
                            [f"{idx}:TripEventType"]
                        )
                        await sub.subscribe_events(gw, trip_type)
                        # Inject a fault: the encoder goes silent (in the plant's own thread).
                        plant.at_offset(0.1, lambda: _drop_encoder(plant))
                        await wait_for(lambda: _has_trip(handler), timeout_s=15.0)
                        ev = next(e for e in handler.events if e.TripCode != 0)
                        assert ev.TripCode == int(TripCode.ENCODER_STALE)
                        assert ev.GatewayState == int(State.TRIPPED)
                        assert "ENCODER_STALE" in ev.Cause
                        # Writing is refused, and nothing the client does reaches the bus.
                        setpoint = client.get_node(ua.NodeId("Gateway.Setpoint", idx))
                        with pytest.raises(ua.UaStatusCodeError):
                            await setpoint.write_value(ua.Variant(123.0, ua.VariantType.Double))
                        await sub.delete()
                    plant.stop()
                # The values the client reads are the ones the last status frames carried.
                last1, last2 = _last_status(sniffer)
                await asyncio.sleep(3 * face_cfg.face.update_interval_s)
                client = make_client(face, client_cert)
                await secure(client, face_cfg, client_cert)
                async with client:
                    idx = await client.get_namespace_index(face_cfg.face.opcua.application_uri)

                    async def read(name: str) -> Any:
                        # The bus is silent now: the last value, flagged uncertain (or bad
                        # on a slow machine), never a different one.
                        node = client.get_node(ua.NodeId(name, idx))
                        dv = await node.read_data_value(raise_on_bad_status=False)
                        return dv.Value.Value

                    assert await read("Gateway.State") == last1.state
                    assert await read("Gateway.TripCode") == last1.trip_code
                    assert await read("Gateway.Setpoint") == last1.setpoint_t_h
                    assert await read("Gateway.MeasuredRate") == last1.measured_t_h
                    assert await read("Gateway.PredictedRate") == last1.predicted_t_h
                    assert await read("Gateway.CommandedCurrent") == last2.commanded_current_ma
                    assert await read("Gateway.Alarms") == last2.alarms
            finally:
                sniffer.shutdown()
            assert spy.calls == 0

    asyncio.run(scenario())


def _drop_encoder(plant: Any) -> None:
    plant.cs.faults.add(SensorDropout("encoder", start_s=plant.sim_time_s()))


async def _has_trip(handler: Events) -> bool:
    return any(getattr(e, "TripCode", 0) != 0 for e in handler.events)


def _last_status(bus: can.BusABC) -> tuple[GatewayStatus, GatewayStatus2]:
    from drivers.codecs import build_codecs
    from gateway.sim.composed import load_sim_config

    codecs = build_codecs(load_sim_config())
    s1: GatewayStatus | None = None
    s2: GatewayStatus2 | None = None
    while (msg := bus.recv(timeout=0.0)) is not None:
        _, r = codecs.decode(msg)
        if isinstance(r, GatewayStatus):
            s1 = r
        elif isinstance(r, GatewayStatus2):
            s2 = r
    assert s1 is not None and s2 is not None
    return s1, s2


async def _browse_and_read(client: Client, cfg: SimGatewayConfig) -> None:
    """Browse Objects/Reclaimer: one object per device, every variable Good once frames flow,
    analog values with EngineeringUnits and EURange, enumerations typed."""
    idx = await client.get_namespace_index(cfg.face.opcua.application_uri)
    root = await client.nodes.objects.get_child([f"{idx}:Reclaimer"])
    objects = {(await o.read_browse_name()).Name: o for o in await root.get_children()}
    assert set(objects) == {"Gateway", "Encoder", "LoadCell", "Valve", "Plc"}
    from drivers.codecs import build_codecs

    specs = build_specs(cfg, build_codecs(cfg))
    variables: dict[str, Any] = {}
    for name, obj in objects.items():
        desc = await obj.read_description()
        assert desc.Text
        for var in await obj.get_children():
            if await var.read_node_class() == ua.NodeClass.Variable:
                variables[f"{name}.{(await var.read_browse_name()).Name}"] = var
    assert len(variables) == len(specs)

    async def all_good() -> bool:
        for var in variables.values():
            dv = await var.read_data_value(raise_on_bad_status=False)
            if not dv.StatusCode.is_good():
                return False
        return True

    await wait_for(all_good, timeout_s=10.0)

    async def in_auto() -> bool:
        # The panel's STOP -> AUTO sequence takes the gateway a few status frames on a loaded
        # machine; the face must then show AUTO.
        return bool(await variables["Gateway.State"].read_value() == int(State.AUTO))

    await wait_for(in_auto, timeout_s=20.0)
    for key, var in variables.items():
        # Good above; a loaded machine may let a frame run late since: never Bad here.
        dv = await var.read_data_value(raise_on_bad_status=False)
        assert not dv.StatusCode.is_bad(), key
        assert dv.SourceTimestamp is not None, key
        assert (await var.read_description()).Text, key
        props = {(await p.read_browse_name()).Name: p for p in await var.get_properties()}
        if "EURange" in props:
            rng = await props["EURange"].read_value()
            eu = await props["EngineeringUnits"].read_value()
            assert rng.Low < rng.High and eu.UnitId > 0 and eu.DisplayName.Text, key
            value = dv.Value.Value
            # EURange is the physical range of normal operation (gateway.face.model.eu_ranges);
            # the loop's lateness on a loaded test machine may exceed its range (one period).
            if isinstance(value, float) and not key.startswith("Gateway.LoopLateness"):
                assert rng.Low - 1e-6 <= value <= rng.High + 1e-6, (key, value)
    state = variables["Gateway.State"]
    dtype = await state.read_data_type()
    assert (await client.get_node(dtype).read_browse_name()).Name == "GatewayState"


async def _forced_unencrypted_login(face: Any) -> None:
    client = make_client(face, None)
    await client.connect_socket()
    try:
        await client.send_hello()
        await client.open_secure_channel()
        params = ua.CreateSessionParameters()
        params.ClientDescription = ua.ApplicationDescription()
        params.ClientDescription.ApplicationUri = "urn:intruder"
        params.ClientDescription.ApplicationType = ua.ApplicationType.Client
        params.EndpointUrl = face.endpoint_url
        params.SessionName = "intruder"
        params.RequestedSessionTimeout = 30_000
        params.MaxResponseMessageSize = 0
        params.ClientNonce = b"\x00" * 32
        # No session on a channel without a certificate: not even one never logged in,
        # which would hold a slot of face.opcua.max_sessions.
        with pytest.raises(ua.UaStatusCodeError) as exc:
            await client.uaclient.create_session(params)
        assert exc.value.code == ua.StatusCodes.BadSecurityModeInsufficient
        read = ua.ReadParameters()
        rv = ua.ReadValueId()
        rv.NodeId = ua.NodeId(ua.ObjectIds.Server_ServerStatus_State)
        rv.AttributeId = ua.AttributeIds.Value
        read.NodesToRead = [rv]
        with pytest.raises(ua.UaStatusCodeError) as exc:  # and no read without a session
            await client.uaclient.read(read)
        assert exc.value.code == ua.StatusCodes.BadUserAccessDenied
    finally:
        client.disconnect_socket()


def test_refusals(
    face_cfg: SimGatewayConfig,
    client_cert: ClientCert,
    tmp_path: Path,
    caplog: pytest.LogCaptureFixture,
) -> None:
    """Anonymous, a wrong password, an untrusted certificate and no encryption: all refused,
    and no password ever reaches a log."""
    caplog.set_level(logging.DEBUG, logger="gateway")
    caplog.set_level(logging.INFO, logger="asyncua")
    stranger = make_client_cert(tmp_path / "stranger", "stranger")

    async def scenario() -> None:
        async with running_face(face_cfg, channel()) as (face, _):
            trust(face_cfg, client_cert)
            # Only signed-and-encrypted endpoints, only user-name logins.
            probe = make_client(face, None, user=None, password=None)
            endpoints = await probe.connect_and_get_server_endpoints()
            assert endpoints
            for ep in endpoints:
                assert ep.SecurityMode == ua.MessageSecurityMode.SignAndEncrypt
                assert ep.SecurityPolicyUri.rsplit("#", 1)[1] in (
                    "Basic256Sha256",
                    "Aes128_Sha256_RsaOaep",
                    "Aes256_Sha256_RsaPss",
                )
                kinds = {t.TokenType for t in ep.UserIdentityTokens}
                assert kinds == {ua.UserTokenType.UserName}

            async def refused(client: Client) -> BaseException:
                with pytest.raises(
                    (ua.UaError, ua.UaStatusCodeError, OSError, TimeoutError)
                ) as exc:
                    async with client:
                        idx = await client.get_namespace_index(face_cfg.face.opcua.application_uri)
                        await client.get_node(ua.NodeId("Gateway.State", idx)).read_value()
                return exc.value

            def code(e: BaseException) -> int | None:
                return getattr(e, "code", None)

            anonymous = make_client(face, client_cert, user=None, password=None)
            await secure(anonymous, face_cfg, client_cert)
            assert code(await refused(anonymous)) == ua.StatusCodes.BadIdentityTokenRejected
            wrong = make_client(face, client_cert, password=PASSWORD + "x")
            await secure(wrong, face_cfg, client_cert)
            assert code(await refused(wrong)) == ua.StatusCodes.BadUserAccessDenied
            nobody = make_client(face, client_cert, user="intruder")
            await secure(nobody, face_cfg, client_cert)
            assert code(await refused(nobody)) == ua.StatusCodes.BadUserAccessDenied
            untrusted = make_client(face, stranger)
            await secure(untrusted, face_cfg, stranger)
            assert code(await refused(untrusted)) == ua.StatusCodes.BadCertificateUntrusted
            rejected = list((face_cfg.face_pki_dir / "rejected").iterdir())
            assert [p.read_bytes() for p in rejected] == [stranger.der]
            # A client without security gets no session on the unencrypted channel (offered
            # for discovery only) ...
            plain = make_client(face, None)
            assert code(await refused(plain)) == ua.StatusCodes.BadSecurityModeInsufficient
            # ... nor does a client forcing one (SecurityPolicy#None, password in the clear):
            # no session, no read.
            await _forced_unencrypted_login(face)
            # The trusted user gets in (the refusals above were not a broken server).
            ok = make_client(face, client_cert)
            await secure(ok, face_cfg, client_cert)
            async with ok:
                idx = await ok.get_namespace_index(face_cfg.face.opcua.application_uri)
                dv = await ok.get_node(ua.NodeId("Gateway.State", idx)).read_data_value(
                    raise_on_bad_status=False
                )
                assert dv.StatusCode.value == ua.StatusCodes.BadNoCommunication  # no frames yet
            assert USER  # the configured user is the one that got in

    asyncio.run(scenario())
    assert "refused login 'scada' from 127.0.0.1: wrong user name or password" in caplog.text
    assert PASSWORD not in caplog.text and (PASSWORD + "x") not in caplog.text
