"""A real HTTP scrape of /metrics, parsed by prometheus_client's text parser; the face through
a silent bus and a gateway restart (values go uncertain, then bad, then good again)."""

from __future__ import annotations

import asyncio
import itertools
import urllib.request
from pathlib import Path
from typing import Any

import pytest
from asyncua import ua
from prometheus_client.parser import text_string_to_metric_families

from gateway.face.auth import UserTable
from gateway.face.opcua import _LOGIN, FaceUserManager, TrustList
from gateway.face.pki import Pki
from gateway.safety import State
from tests.face.conftest import (
    ClientCert,
    face_config,
    make_client,
    paced_plant,
    running_face,
    secure,
    trust,
    wait_for,
)

_channels = itertools.count()


def scrape(port: int) -> dict[str, dict[tuple[tuple[str, str], ...], float]]:
    """GET /metrics on loopback and parse it: sample name -> {labels: value}."""
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5) as r:
        assert r.status == 200
        text = r.read().decode("utf-8")
    out: dict[str, dict[tuple[tuple[str, str], ...], float]] = {}
    for family in text_string_to_metric_families(text):
        for s in family.samples:
            out.setdefault(s.name, {})[tuple(sorted(s.labels.items()))] = s.value
    return out


def one(metrics: dict[str, Any], metric: str, **labels: str) -> float:
    return float(metrics[metric][tuple(sorted(labels.items()))])


def test_metrics_move_and_the_face_survives_silence_and_a_gateway_restart(
    tmp_path: Path, password_hash: str, client_cert: ClientCert, address_space_cache: Path
) -> None:
    cfg = face_config(
        tmp_path,
        password_hash,
        {"stale_after_s": 0.3, "no_communication_after_s": 0.6},
        cache=address_space_cache,
    )
    chan = f"face-metrics-{next(_channels)}"

    async def scenario() -> None:
        async with running_face(cfg, chan) as (face, spy):
            port = face.ports.metrics
            assert port is not None
            trust(cfg, client_cert)
            before = scrape(port)
            assert "reclaimer_gateway_state" not in before  # nothing heard yet: absent
            assert one(before, "reclaimer_face_source_up", source="gateway_status") == 0.0
            client = make_client(face, client_cert)
            await secure(client, cfg, client_cert)
            async with client:
                idx = await client.get_namespace_index(cfg.face.opcua.application_uri)
                state = client.get_node(ua.NodeId("Gateway.State", idx))

                async def status() -> int:
                    dv = await state.read_data_value(raise_on_bad_status=False)
                    return int(dv.StatusCode.value)

                with paced_plant(cfg, chan) as plant:
                    await wait_for(lambda: _state_is(state, State.AUTO), timeout_s=8.0)
                    await wait_for(lambda: _diag_heard(port), timeout_s=8.0)
                    first = scrape(port)
                    await asyncio.sleep(1.5)
                    second = scrape(port)
                    plant.stop()
                for m in (first, second):
                    assert one(m, "reclaimer_face_source_up", source="gateway_status") == 1.0
                    assert one(m, "reclaimer_gateway_state") == float(State.AUTO)
                    assert one(m, "reclaimer_gateway_state_info", name="AUTO") == 1.0
                ticks = "reclaimer_gateway_loop_ticks_total"
                assert one(second, ticks) - one(first, ticks) >= 50  # 50 Hz for 1.5 s
                frames = "reclaimer_face_frames_total"
                assert one(second, frames) > one(first, frames)
                count = "reclaimer_gateway_loop_lateness_seconds_bucket"
                assert one(second, count, le="+Inf") > one(first, count, le="+Inf")
                buckets = sorted((float(dict(k)["le"]), v) for k, v in second[count].items())
                assert [v for _, v in buckets] == sorted(v for _, v in buckets)  # cumulative
                # Silent bus: uncertain, then bad; gauges vanish from /metrics.
                await wait_for(
                    lambda: _eq(status, ua.StatusCodes.UncertainLastUsableValue), timeout_s=3.0
                )
                await wait_for(lambda: _eq(status, ua.StatusCodes.BadNoCommunication), 3.0)
                silent = scrape(port)
                assert "reclaimer_gateway_state" not in silent
                assert "reclaimer_gateway_setpoint_tonnes_per_hour" not in silent
                assert one(silent, "reclaimer_face_source_up", source="gateway_status") == 0.0
                assert one(silent, ticks) == one(second, ticks) or one(silent, ticks) > 0
                # The gateway restarts (a new process: its counters start again at 0).
                with paced_plant(cfg, chan) as plant:
                    await wait_for(lambda: _eq(status, ua.StatusCodes.Good), timeout_s=5.0)
                    await wait_for(lambda: _state_is(state, State.AUTO), timeout_s=5.0)
                    await asyncio.sleep(1.0)
                    after = scrape(port)
                    plant.stop()
                # Counters never go backwards across the gateway's restart.
                assert one(after, ticks) > one(silent, ticks)
                assert one(after, "reclaimer_gateway_state") == float(State.AUTO)
            assert spy.calls == 0

    asyncio.run(scenario())


async def _diag_heard(port: int) -> bool:
    m = await asyncio.to_thread(scrape, port)
    names = ("diag_timing", "diag_histogram", "diag_counters", "gateway_status2")
    return all(one(m, "reclaimer_face_source_up", source=s) == 1.0 for s in names)


async def _eq(read: Any, code: int) -> bool:
    return bool(await read() == code)


async def _state_is(node: Any, want: State) -> bool:
    dv = await node.read_data_value(raise_on_bad_status=False)
    return bool(dv.StatusCode.is_good() and dv.Value.Value == int(want))


def test_no_certificate_means_no_user(tmp_path: Path, password_hash: str) -> None:
    """The user manager refuses a right password on a channel without a client certificate
    (SecurityPolicy#None), and any certificate outside the trust list; asyncua's synchronous
    get_user only hands out what authenticate decided, never checking a password itself."""
    pki = Pki(tmp_path)
    for d in (pki.own, pki.trusted, pki.rejected):
        d.mkdir(parents=True)
    users = FaceUserManager(UserTable({"scada": password_hash}), TrustList(pki))
    from tests.face.conftest import PASSWORD, make_client_cert

    cert = make_client_cert(tmp_path / "c", "c")

    async def scenario() -> None:
        auth = users.authenticate
        assert (await auth("10.0.0.1", "scada", PASSWORD, None)).user is None
        assert (await auth("10.0.0.1", "scada", PASSWORD, cert.der)).user is None
        (pki.trusted / "c.der").write_bytes(cert.der)
        login = await auth("10.0.0.1", "scada", PASSWORD, cert.der)
        assert login.user is not None and login.user.name == "scada"
        assert (await auth("10.0.0.1", "scada", "nope", cert.der)).user is None
        # Without a decided login (or with another user's), get_user lets nobody in.
        assert users.get_user(None, "scada", PASSWORD, certificate=cert.der) is None
        token = _LOGIN.set(login)
        try:
            assert users.get_user(None, "scada", PASSWORD, certificate=cert.der) is login.user
            assert users.get_user(None, "scada", "nope", certificate=cert.der) is None
            assert users.get_user(None, "other", PASSWORD, certificate=cert.der) is None
        finally:
            _LOGIN.reset(token)

    try:
        asyncio.run(scenario())
    finally:
        users.close()


@pytest.mark.parametrize("missing", ["users"])
def test_face_on_without_users_is_a_config_error(
    tmp_path: Path, password_hash: str, missing: str
) -> None:
    from gateway.errors import ConfigError

    with pytest.raises(ConfigError) as e:
        face_config(tmp_path, password_hash, {"opcua": {"port": 0, missing: []}})
    assert any("anonymous access is never allowed" in p for p in e.value.problems)
