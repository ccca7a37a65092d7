"""Fault injection on the plant's read-outs and physics, and fault validation."""

from __future__ import annotations

import numpy as np
import pytest

from gateway.sim.config import SimConfig
from gateway.sim.faults import (
    Bias,
    BusFlood,
    CommandInjection,
    DelayChange,
    DensityStep,
    FaultSchedule,
    HeartbeatLoss,
    NoiseBurst,
    OutOfRange,
    SensorDropout,
    StuckValue,
    ValveAmpFault,
)
from gateway.sim.plant import SimulatedReclaimer


def slewing_plant(faults: FaultSchedule, seconds: float = 0.0) -> SimulatedReclaimer:
    plant = SimulatedReclaimer(SimConfig(), faults)
    drive(plant, seconds)
    return plant


def drive(plant: SimulatedReclaimer, until_s: float, current_ma: float = 2.2) -> None:
    k = round(plant.t_s / 0.02)
    while (k + 1) * 0.02 <= until_s + 1e-9:
        plant.command_valve(True, False, current_ma)
        k += 1
        plant.advance_to(k * 0.02)


def test_dropout_and_stuck_and_bias_on_the_encoder() -> None:
    faults = FaultSchedule(
        [
            SensorDropout("encoder", start_s=2.0, end_s=2.5),
            StuckValue("encoder", start_s=4.0, end_s=5.0),
            Bias("encoder", offset=-1.5, start_s=6.0),
        ]
    )
    plant = slewing_plant(faults, 2.2)
    assert plant.read_encoder() is None
    drive(plant, 4.0)
    frozen = plant.read_encoder()
    drive(plant, 4.9)
    later = plant.read_encoder()
    assert frozen is not None and later is not None
    assert later.angle_deg == frozen.angle_deg and later.timestamp_s == pytest.approx(4.9)
    assert plant.state.theta_deg > frozen.angle_deg + 0.2
    drive(plant, 6.5)
    biased = plant.read_encoder()
    assert biased is not None
    assert biased.angle_deg == pytest.approx(plant.state.theta_deg - 1.5, abs=0.002)


def test_noise_burst_and_out_of_range_on_the_load_cell() -> None:
    faults = FaultSchedule(
        [
            NoiseBurst("loadcell", std=200.0, start_s=20.0, end_s=30.0),
            OutOfRange("loadcell", value=-900.0, start_s=31.0, end_s=32.0),
        ]
    )
    plant = slewing_plant(faults, 14.0)

    def record(until: float) -> np.ndarray:
        values = []
        while plant.t_s < until - 1e-9:
            drive(plant, plant.t_s + 0.05)
            s = plant.read_loadcell()
            assert s is not None
            values.append(s.mass_flow_t_h)
        return np.array(values)

    quiet = record(20.0)
    noisy = record(30.0)
    assert np.std(np.diff(noisy)) > 5.0 * np.std(np.diff(quiet))
    drive(plant, 31.2)
    s = plant.read_loadcell()
    assert s is not None and s.mass_flow_t_h == -900.0 and s.belt_load_kg_m == 0.0


def test_valve_amp_fault_nulls_the_current_until_reset() -> None:
    plant = slewing_plant(FaultSchedule([ValveAmpFault(at_s=3.0, reason="overtemperature")]), 3.0)
    st = plant.read_valve_status()
    assert st is not None and st.fault and not st.ready
    drive(plant, 8.0)
    assert abs(plant.state.coil_current_ma) < 1e-9 and abs(plant.state.omega_deg_s) < 0.01
    plant.command_valve(True, True, 2.2)  # reset
    drive(plant, 15.0)
    assert plant.state.amp_state == "enabled" and plant.state.omega_deg_s > 0.3


def test_density_step_scales_the_cut_rate() -> None:
    faults = FaultSchedule([DensityStep(at_s=10.0, factor=1.25)])
    plant = slewing_plant(faults, 10.0 - 0.02)
    q0, rho0 = plant.state.cut_rate_t_h, plant.state.density_t_m3
    drive(plant, 10.02)
    assert plant.state.density_t_m3 == pytest.approx(1.25 * rho0, rel=1e-3)
    assert plant.state.cut_rate_t_h == pytest.approx(1.25 * q0, rel=5e-3)


def test_faults_added_while_running_take_effect() -> None:
    faults = FaultSchedule()
    plant = slewing_plant(faults, 1.0)
    faults.add(DelayChange(at_s=1.5, delay_s=6.0))
    faults.add(SensorDropout("valve", start_s=1.0))
    assert plant.read_valve_status() is None
    drive(plant, 1.6)
    assert plant.state.delay_s == pytest.approx(6.0)


@pytest.mark.parametrize(
    "make",
    [
        lambda: SensorDropout("gps", start_s=1.0),  # type: ignore[arg-type]
        lambda: StuckValue("encoder", start_s=-1.0),
        lambda: Bias("encoder", offset=1.0, start_s=2.0, end_s=1.0),
        lambda: NoiseBurst("loadcell", std=-1.0, start_s=0.0),
        lambda: HeartbeatLoss("gateway", start_s=0.0),  # type: ignore[arg-type]
        lambda: BusFlood(start_s=0.0, rate_hz=0.0),
        lambda: BusFlood(start_s=0.0, arbitration_id=0x800),
        lambda: CommandInjection(start_s=0.0, kind="evil"),  # type: ignore[arg-type]
        lambda: DelayChange(at_s=1.0, delay_s=-2.0),
        lambda: DensityStep(at_s=1.0, factor=0.0),
        lambda: OutOfRange("valve", value=1.0, start_s=float("nan")),
    ],
)
def test_invalid_faults_are_rejected(make: object) -> None:
    with pytest.raises(ValueError):
        make()  # type: ignore[operator]
