"""Shared fixtures of the control tests: the nominal model and its tuned PID (tuned once)."""

from __future__ import annotations

import pytest

from gateway.control.design import TuneResult, tune
from gateway.control.model import NominalModel
from gateway.control.pid import PidGains, PidParams

#: Loop rate of the shipped configuration, Hz.
RATE_HZ = 50.0


def template_params(rate_hz: float = RATE_HZ) -> PidParams:
    """Limits of the shipped configuration with placeholder gains (replaced by the tuner)."""
    return PidParams(
        gains=PidGains(0.0, 1e-3, 0.0, 0.1),
        period_s=1.0 / rate_hz,
        setpoint_weight=1.0,
        antiwindup_tracking_s=1.0,
        setpoint_ramp_t_h_s=50.0,
        current_limit_ma=10.0,
        current_slew_ma_s=20.0,
    )


@pytest.fixture(scope="session")
def model() -> NominalModel:
    """The paper's nominal model with the brief's default geometry and delay."""
    return NominalModel()


@pytest.fixture(scope="session")
def tuned(model: NominalModel) -> TuneResult:
    """The tuner's result for the nominal model at 50 Hz, theta_op 45 deg, margin 0.5."""
    return tune(model, template_params(), theta_op_deg=45.0, margin=0.5)
