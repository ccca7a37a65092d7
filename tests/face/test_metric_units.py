"""Prometheus names and values in base units (or a named unit where none exists), HELP texts
stating the unit, and the lateness histogram's ``_count``: scraped through prometheus_client's
own exposition and parser, from frames encoded by the project's codecs."""

from __future__ import annotations

import re

import pytest
from prometheus_client import CollectorRegistry, generate_latest
from prometheus_client.parser import text_string_to_metric_families

from drivers.codecs import Codecs, build_codecs
from drivers.diag import DiagCounters, DiagHistogram, DiagLatenessSum, DiagTiming
from drivers.encoder import EncoderReading
from drivers.loadcell import LoadCellReading
from drivers.plc import GatewayStatus, GatewayStatus2
from drivers.valve import ValveStatus
from gateway.config import GatewayConfig
from gateway.face.metrics import FaceCollector
from gateway.face.model import MA, MS, FaceState, Kind, VarSpec, build_specs
from gateway.safety import State, TripCode

CFG = GatewayConfig()

BASE_OR_NAMED = (
    "seconds",
    "amperes",
    "meters_per_second",
    "tonnes_per_hour",
    "kilograms_per_meter",
    "degrees",
    "degrees_per_second",
)
"""The unit suffixes an analog metric may end with."""

NON_BASE = re.compile(r"_(ms|ma|t_h|deg|deg_s|kg_m|m_s|milliseconds|milliamperes)(_total)?$")


@pytest.fixture(scope="module")
def codecs() -> Codecs:
    return build_codecs(CFG)


def specs(codecs: Codecs) -> list[VarSpec]:
    return build_specs(CFG, codecs)


def test_every_analog_metric_is_named_by_its_unit(codecs: Codecs) -> None:
    for spec in specs(codecs):
        assert not NON_BASE.search(spec.metric_name), spec.metric_name
        if spec.kind is Kind.DOUBLE:
            assert spec.unit is not None
            assert spec.metric_name.endswith("_" + spec.unit.metric), spec.metric_name
            assert spec.unit.metric in BASE_OR_NAMED, spec.metric_name
            assert spec.unit.metric_words in spec.metric_help, spec.metric_help
        if spec.unit is MA:
            assert spec.metric_name.endswith("_amperes")
        if spec.unit is MS:
            assert spec.metric_name.endswith("_seconds")
    names = [s.metric_name for s in specs(codecs)]
    assert len(set(names)) == len(names)


def _scrape(state: FaceState, codecs: Codecs) -> dict[str, tuple[str, str, dict[str, float]]]:
    """name -> (type, help, {sample name + labels: value}) from one exposition."""
    registry = CollectorRegistry(auto_describe=False)
    registry.register(FaceCollector(state, specs(codecs)))
    text = generate_latest(registry).decode()
    out: dict[str, tuple[str, str, dict[str, float]]] = {}
    for fam in text_string_to_metric_families(text):
        samples = {
            s.name + "".join(f",{k}={v}" for k, v in sorted(s.labels.items())): s.value
            for s in fam.samples
        }
        out[fam.name] = (fam.type, fam.documentation, samples)
    return out


def test_values_are_converted_and_help_states_the_unit(codecs: Codecs) -> None:
    now = [10.0]
    state = FaceState(CFG, codecs, clock=lambda: now[0])
    for msg in (
        codecs.gateway_status.encode(
            GatewayStatus(0.0, int(State.AUTO), int(TripCode.NONE), 2000.0, 1990.5, 2001.0)
        ),
        codecs.gateway_status.encode(GatewayStatus2(0.0, 5.25, 0, 3, 700)),
        codecs.gateway_diag.encode(DiagTiming(0.0, 0.12, 2.5, 0, 50)),
        codecs.gateway_diag.encode(DiagHistogram(0.0, (10, 40, 48, 49), 50)),
        codecs.gateway_diag.encode(DiagCounters(0.0, 2, 0, 1, 0, False, False)),
        codecs.encoder.encode(EncoderReading(0.0, 12.5, -0.25)),
        codecs.loadcell.encode(
            LoadCellReading(0.0, 1800.0, 125.0, belt_speed_m_s=4.0, speed_fault=False)
        ),
        codecs.valve_status.encode(ValveStatus(0.0, True, True, False, -3.5)),
    ):
        state.ingest(msg)
    m = _scrape(state, codecs)

    def value(name: str, sample: str | None = None) -> float:
        return m[name][2][sample or name]

    assert value("reclaimer_gateway_commanded_current_amperes") == pytest.approx(5.25e-3)
    assert value("reclaimer_valve_actual_current_amperes") == pytest.approx(-3.5e-3)
    assert value("reclaimer_gateway_loop_lateness_p99_seconds") == pytest.approx(2.5e-3)
    assert value("reclaimer_gateway_loop_lateness_p50_seconds") == pytest.approx(0.12e-3)
    assert value("reclaimer_gateway_setpoint_tonnes_per_hour") == pytest.approx(2000.0)
    assert value("reclaimer_gateway_measured_rate_tonnes_per_hour") == pytest.approx(1990.5)
    assert value("reclaimer_loadcell_mass_flow_tonnes_per_hour") == pytest.approx(1800.0)
    assert value("reclaimer_loadcell_belt_load_kilograms_per_meter") == pytest.approx(125.0)
    assert value("reclaimer_loadcell_belt_speed_meters_per_second") == pytest.approx(4.0)
    assert value("reclaimer_loadcell_speed_fault") == 0.0
    assert "in meters per second" in m["reclaimer_loadcell_belt_speed_meters_per_second"][1]
    angle = value("reclaimer_encoder_angle_degrees")
    assert angle == pytest.approx(12.5, abs=360.0 / CFG.plant.encoder_counts_per_turn)
    speed = value("reclaimer_encoder_speed_degrees_per_second")
    assert speed == pytest.approx(-0.25, abs=360.0 / CFG.plant.encoder_counts_per_turn)
    assert "in amperes" in m["reclaimer_gateway_commanded_current_amperes"][1]
    assert "in seconds" in m["reclaimer_gateway_loop_lateness_p99_seconds"][1]
    assert "in tonnes per hour" in m["reclaimer_gateway_setpoint_tonnes_per_hour"][1]
    assert "in seconds" in m["reclaimer_face_source_age_seconds"][1]
    assert "ratio" in m["reclaimer_bus_load_ratio"][1]
    # Counters are counters, named ..._total.
    assert m["reclaimer_gateway_rx_drops"][0] == "counter"
    assert value("reclaimer_gateway_rx_drops", "reclaimer_gateway_rx_drops_total") == 2.0
    assert value("reclaimer_gateway_trips", "reclaimer_gateway_trips_total") == 1.0
    # No name anywhere in the scrape carries a non-base unit.
    for name in m:
        assert not NON_BASE.search(name), name


def test_the_lateness_histogram_has_its_count(codecs: Codecs) -> None:
    """Buckets cumulative, and ``_count`` = the +Inf bucket = LatenessCount, unwrapped past
    the bus's modulus (4096) like the buckets."""
    now = [10.0]
    state = FaceState(CFG, codecs, clock=lambda: now[0])
    for second in range(101):  # one page-1 frame a second, 50 ticks each (50 Hz)
        n = 50 * second
        buckets = (n // 2, n - 10, n - 2, n - 1) if n else (0, 0, 0, 0)
        state.ingest(codecs.gateway_diag.encode(DiagHistogram(0.0, buckets, n)))
        now[0] += 1.0
    _, text, samples = _scrape(state, codecs)["reclaimer_gateway_loop_lateness_seconds"]
    name = "reclaimer_gateway_loop_lateness_seconds"
    assert samples[f"{name}_count"] == 5000.0  # past 4096: unwrapped
    assert samples[f"{name}_bucket,le=+Inf"] == 5000.0
    assert samples[f"{name}_bucket,le=0.005"] == 4999.0
    assert samples[f"{name}_bucket,le=0.0001"] == 2500.0
    assert "in seconds" in text


def test_the_lateness_histogram_has_its_sum(codecs: Codecs) -> None:
    """``_sum`` from GATEWAY_DIAG page 3, in seconds, unwrapped past the bus's 2^32 us, and
    still growing across a gateway restart (its sum starts again at 0)."""
    now = [10.0]
    state = FaceState(CFG, codecs, clock=lambda: now[0])
    name = "reclaimer_gateway_loop_lateness_seconds"
    state.ingest(codecs.gateway_diag.encode(DiagHistogram(0.0, (0, 0, 0, 0), 0)))
    for second in range(5001):  # 1 s of lateness a second: past 2^32 us after 4295 s
        state.ingest(codecs.gateway_diag.encode(DiagLatenessSum(0.0, second * 1_000_000)))
        now[0] += 1.0
    samples = _scrape(state, codecs)[name][2]
    assert samples[f"{name}_sum"] == pytest.approx(5000.0)
    assert samples[f"{name}_count"] == 0.0
    state.ingest(codecs.gateway_diag.encode(DiagLatenessSum(0.0, 250_000)))  # restarted
    samples = _scrape(state, codecs)[name][2]
    assert samples[f"{name}_sum"] == pytest.approx(5000.25)
