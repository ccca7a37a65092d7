"""The belt scale's belt speed and speed-fault flag on both sides of the face: OPC UA nodes
(LoadCell.BeltSpeed in m/s with EngineeringUnits, LoadCell.SpeedFault) and /metrics
(``reclaimer_loadcell_belt_speed_meters_per_second``, ``reclaimer_loadcell_speed_fault``),
from load-cell frames put on the face's bus."""

from __future__ import annotations

import asyncio
import itertools
from typing import Any

import can
import pytest
from asyncua import ua

from drivers.codecs import build_codecs
from drivers.loadcell import LoadCellReading
from gateway.sim.composed import SimGatewayConfig
from tests.face.conftest import (
    ClientCert,
    make_client,
    running_face,
    secure,
    trust,
    wait_for,
)
from tests.face.test_metrics_restart import scrape

_channels = itertools.count()

SPEED = "reclaimer_loadcell_belt_speed_meters_per_second"
FAULT = "reclaimer_loadcell_speed_fault"


def test_belt_speed_and_speed_fault_on_opcua_and_metrics(
    face_cfg: SimGatewayConfig, client_cert: ClientCert
) -> None:
    chan = f"face-belt-{next(_channels)}"
    codecs = build_codecs(face_cfg)

    async def scenario() -> None:
        async with running_face(face_cfg, chan) as (face, spy):
            port = face.ports.metrics
            assert port is not None
            trust(face_cfg, client_cert)
            sender = can.Bus(interface="virtual", channel=chan, ignore_config=True)
            try:
                client = make_client(face, client_cert)
                await secure(client, face_cfg, client_cert)
                async with client:
                    idx = await client.get_namespace_index(face_cfg.face.opcua.application_uri)
                    speed = client.get_node(ua.NodeId("LoadCell.BeltSpeed", idx))
                    fault = client.get_node(ua.NodeId("LoadCell.SpeedFault", idx))
                    props = {
                        (await p.read_browse_name()).Name: p for p in await speed.get_properties()
                    }
                    eu = await props["EngineeringUnits"].read_value()
                    assert eu.DisplayName.Text == "m/s"
                    assert eu.UnitId == int.from_bytes(b"MTS", "big")  # UNECE: metre per second
                    assert "belt speed" in (await speed.read_description()).Text
                    for v, flag in ((3.25, False), (0.0, True), (4.5, False)):
                        reading = LoadCellReading(
                            0.0, 1500.0, 100.0, belt_speed_m_s=v, speed_fault=flag
                        )
                        sender.send(codecs.loadcell.encode(reading))

                        async def shown(v: float = v, flag: bool = flag) -> bool:
                            s_dv = await speed.read_data_value(raise_on_bad_status=False)
                            f_dv = await fault.read_data_value(raise_on_bad_status=False)
                            return bool(
                                s_dv.StatusCode.is_good()
                                and s_dv.Value.Value == pytest.approx(v)
                                and f_dv.Value.Value is flag
                            )

                        await wait_for(shown, timeout_s=5.0)
                        sender.send(codecs.loadcell.encode(reading))  # fresh for the scrape
                        await asyncio.sleep(0.05)
                        m: dict[str, Any] = await asyncio.to_thread(scrape, port)
                        assert m[SPEED][()] == pytest.approx(v)
                        assert m[FAULT][()] == (1.0 if flag else 0.0)
            finally:
                sender.shutdown()
            assert spy.calls == 0

    asyncio.run(scenario())
