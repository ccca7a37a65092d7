"""Identify the simulator the way the paper did (Eq 7 at 15 Hz) and compare with Eq 28."""

from __future__ import annotations

import numpy as np
import pytest

from gateway.config import GatewayConfig
from gateway.sim.config import SimConfig
from gateway.sim.plant import SimulatedReclaimer
from tests.sim.ident import arx2, d2c_arx2, prbs

FS_HZ = 15.0
I0_MA = 2.2  # operating point: ~0.37 deg/s, ~2000 t/h near 45 deg
AMPLITUDE_MA = 0.5


def identification_experiment(samples: int, hold: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """PRBS current around I0 on the simulator, encoder speed sampled at 15 Hz.

    The boom starts at 25 deg, is brought to speed for 5 s, and the PRBS record (60 s) carries
    it through 45 deg without reaching the stop. Returns (current mA, speed deg/s).
    """
    cfg = SimConfig.model_validate({"seed": seed, "geometry": {"initial_angle_deg": 25.0}})
    plant = SimulatedReclaimer(cfg)
    u = I0_MA + AMPLITUDE_MA * prbs(9, samples, hold)
    k = 0
    for k in range(int(5 * FS_HZ)):
        plant.command_valve(True, False, I0_MA * min(1.0, k / (2.0 * FS_HZ)))
        plant.advance_to((k + 1) / FS_HZ)
    start = k + 1
    y = np.empty(samples)
    for n in range(samples):
        enc = plant.read_encoder()
        assert enc is not None
        y[n] = enc.speed_deg_s
        plant.command_valve(True, False, float(u[n]))  # held until the next sample (ZOH)
        plant.advance_to((start + n + 1) / FS_HZ)
    state = plant.state
    assert state.stop_hits == 0 and state.clip_count == 0
    assert 40.0 < state.theta_deg < 60.0  # the record passed through 45 deg
    return u, y


@pytest.mark.parametrize("hold", [3, 4])
def test_prbs_arx_identification_matches_eq28(hold: int) -> None:
    arx = GatewayConfig().plant.arx
    period = 1.0 / arx.sample_rate_hz
    assert arx.sample_rate_hz == FS_HZ
    dc_t, wn_t, zeta_t = d2c_arx2(arx.a1, arx.a0, arx.b0, period)

    u, y = identification_experiment(samples=900, hold=hold, seed=3)
    a1, a0, b0 = arx2(u, y)
    dc, wn, zeta = d2c_arx2(a1, a0, b0, period)

    assert dc == pytest.approx(dc_t, rel=0.10)
    assert wn == pytest.approx(wn_t, rel=0.10)
    # not required by the brief, but the damping comes out close as well
    assert zeta == pytest.approx(zeta_t, rel=0.25)
