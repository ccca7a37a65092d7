"""Physical EURanges on the face's OPC UA analog nodes: from the configuration's limits (safety
limits, the valve current limit, the slew arc, the loop rate), not the DBC signals' raw ranges;
checked on the specs and on the running server's EURange properties."""

from __future__ import annotations

import asyncio
import copy
import itertools
import math

import pytest
from asyncua import ua

from drivers.codecs import build_codecs
from gateway.face.model import Kind, VarSpec, build_specs, eu_ranges
from gateway.face.opcua import OBJECT_NAMES
from gateway.sim.composed import SimGatewayConfig, load_sim_config, parse_sim_config
from tests.face.conftest import ClientCert, make_client, running_face, secure, trust

_channels = itertools.count()

SHIPPED = load_sim_config()

SIGNALS = {
    "encoder.SlewSpeed": ("ENCODER_TPDO1", "Speed"),
    "loadcell.MassFlow": ("LOADCELL_TPDO1", "MassFlow"),
    "loadcell.BeltLoad": ("LOADCELL_TPDO1", "BeltLoad"),
    "loadcell.BeltSpeed": ("LOADCELL_TPDO1", "BeltSpeed"),
    "gateway.Setpoint": ("GATEWAY_STATUS", "Setpoint"),
    "gateway.MeasuredRate": ("GATEWAY_STATUS", "MeasuredRate"),
    "gateway.PredictedRate": ("GATEWAY_STATUS", "PredictedRate"),
    "gateway.CommandedCurrent": ("GATEWAY_STATUS2", "CommandedCurrent"),
    "valve.ActualCurrent": ("VALVE_TPDO1", "ActualCurrent"),
    "valve.CurrentSetpoint": ("VALVE_RPDO1", "CurrentSetpoint"),
    "plc.RateSetpoint": ("PLC_COMMAND", "RateSetpoint"),
    "plc.ManualCurrent": ("PLC_COMMAND", "ManualCurrent"),
    "gateway.LoopLatenessP50": ("GATEWAY_DIAG", "LatenessP50"),
    "gateway.LoopLatenessP99": ("GATEWAY_DIAG", "LatenessP99"),
    "gateway.LoopOverrunsLastSecond": ("GATEWAY_DIAG", "WindowOverruns"),
    "gateway.LoopTicksLastSecond": ("GATEWAY_DIAG", "WindowTicks"),
}
"""The DBC signal behind each ranged value (its raw range must hold the physical one)."""


def by_name(specs: list[VarSpec]) -> dict[str, VarSpec]:
    return {f"{s.device}.{s.browse}": s for s in specs}


def _cfg(**changes: dict[str, object]) -> SimGatewayConfig:
    data = copy.deepcopy(SHIPPED.model_dump(mode="json"))
    for section, values in changes.items():
        data[section].update(values)
    return parse_sim_config(data, base_dir=SHIPPED.base_dir)


def test_ranges_are_the_configured_limits() -> None:
    cfg = SHIPPED
    specs = by_name(build_specs(cfg, build_codecs(cfg)))
    s, c = cfg.safety, cfg.controller

    def rng(name: str) -> tuple[float | None, float | None]:
        return specs[name].lo, specs[name].hi

    assert rng("encoder.SlewSpeed") == (-s.overspeed_deg_s, s.overspeed_deg_s) == (-1.5, 1.5)
    assert rng("encoder.SlewAngle") == (cfg.plant.arc_min_deg, cfg.plant.arc_max_deg)
    for name in ("loadcell.MassFlow", "gateway.MeasuredRate", "gateway.PredictedRate"):
        assert rng(name) == (s.loadcell_min_t_h, s.loadcell_max_t_h) == (-200.0, 8000.0)
    for name in ("gateway.Setpoint", "plc.RateSetpoint"):
        assert rng(name) == (0.0, s.loadcell_max_t_h)
    for name in (
        "gateway.CommandedCurrent",
        "valve.ActualCurrent",
        "valve.CurrentSetpoint",
        "plc.ManualCurrent",
    ):
        assert rng(name) == (-c.current_limit_ma, c.current_limit_ma) == (-10.0, 10.0)
    assert rng("loadcell.BeltSpeed") == (0.0, 4.0 * cfg.plant.belt_speed_m_s) == (0.0, 16.0)
    lo, hi = rng("loadcell.BeltLoad")
    assert lo == 0.0 and hi == pytest.approx(8000.0 / 3.6)  # 8000 t/h on a 1 m/s belt
    assert rng("gateway.LoopLatenessP99") == (0.0, 20.0)  # one period at 50 Hz, ms
    assert rng("gateway.LoopTicksLastSecond") == (0.0, 50.0)


def test_every_analog_value_has_a_physical_range_inside_its_dbc_signal() -> None:
    cfg = SHIPPED
    codecs = build_codecs(cfg)
    specs = by_name(build_specs(cfg, codecs))
    deg_per_count = 360.0 / cfg.plant.encoder_counts_per_turn
    for name, spec in specs.items():
        if spec.kind is Kind.DOUBLE:
            assert spec.lo is not None and spec.hi is not None, name
            assert spec.lo < spec.hi and spec.range_from, name
            assert not spec.range_from.startswith("DBC"), (name, spec.range_from)
        if name not in SIGNALS:
            continue
        message, signal = SIGNALS[name]
        sig = codecs.db.get_message_by_name(message).get_signal_by_name(signal)
        scale = deg_per_count if name == "encoder.SlewSpeed" else 1.0
        assert sig.minimum is not None and sig.maximum is not None
        raw_lo, raw_hi = float(sig.minimum) * scale, float(sig.maximum) * scale
        assert spec.lo is not None and spec.hi is not None
        # The frame can carry the whole physical range, and the range is not the raw one.
        assert raw_lo <= spec.lo < spec.hi <= raw_hi, name
        assert (spec.lo, spec.hi) != (raw_lo, raw_hi), name
    raw = codecs.db.get_message_by_name("ENCODER_TPDO1").get_signal_by_name("Speed")
    assert raw.maximum is not None
    assert float(raw.maximum) * deg_per_count == pytest.approx(23040.0)  # the raw range ...
    assert specs["encoder.SlewSpeed"].hi == 1.5  # ... is not what the node says


def test_ranges_follow_the_config() -> None:
    cfg = _cfg(
        safety={"overspeed_deg_s": 1.2, "loadcell_max_t_h": 6000.0},
        controller={"current_limit_ma": 8.0, "setpoint_t_h": 2000.0},
        loop={"rate_hz": 25.0},
        plant={"belt_speed_m_s": 0.0},
    )
    codecs = build_codecs(cfg)
    r = eu_ranges(cfg, codecs)
    assert (r["encoder.SlewSpeed"].lo, r["encoder.SlewSpeed"].hi) == (-1.2, 1.2)
    assert r["gateway.Setpoint"].hi == 6000.0 and r["loadcell.MassFlow"].hi == 6000.0
    assert (r["valve.ActualCurrent"].lo, r["valve.ActualCurrent"].hi) == (-8.0, 8.0)
    assert r["gateway.LoopLatenessP50"].hi == 40.0
    assert r["gateway.LoopTicksLastSecond"].hi == 25.0
    # The belt speed unused (time-based delay): the signal's range, and it says so.
    assert (r["loadcell.BeltSpeed"].lo, r["loadcell.BeltSpeed"].hi) == (0.0, 65.535)
    assert "DBC" in r["loadcell.BeltSpeed"].source
    assert set(r) == {
        f"{s.device}.{s.browse}" for s in build_specs(cfg, codecs) if s.lo is not None
    }


def test_the_server_publishes_the_physical_ranges(
    face_cfg: SimGatewayConfig, client_cert: ClientCert
) -> None:
    """EURange and EngineeringUnits as a client reads them from the running face."""
    specs = build_specs(face_cfg, build_codecs(face_cfg))

    async def scenario() -> None:
        async with running_face(face_cfg, f"face-eurange-{next(_channels)}") as (face, _):
            trust(face_cfg, client_cert)
            client = make_client(face, client_cert)
            await secure(client, face_cfg, client_cert)
            async with client:
                idx = await client.get_namespace_index(face_cfg.face.opcua.application_uri)
                checked = 0
                for spec in specs:
                    if spec.lo is None:
                        continue
                    node = client.get_node(
                        ua.NodeId(f"{OBJECT_NAMES[spec.device]}.{spec.browse}", idx)
                    )
                    props = {
                        (await p.read_browse_name()).Name: p for p in await node.get_properties()
                    }
                    rng = await props["EURange"].read_value()
                    eu = await props["EngineeringUnits"].read_value()
                    assert spec.unit is not None and spec.hi is not None
                    assert (rng.Low, rng.High) == (spec.lo, spec.hi), spec.browse
                    assert eu.DisplayName.Text == spec.unit.display
                    assert math.isfinite(rng.Low) and math.isfinite(rng.High)
                    checked += 1
                assert checked >= 17
                speed = client.get_node(ua.NodeId("Encoder.SlewSpeed", idx))
                props = {(await p.read_browse_name()).Name: p for p in await speed.get_properties()}
                rng = await props["EURange"].read_value()
                assert (rng.Low, rng.High) == (-1.5, 1.5)

    asyncio.run(scenario())
