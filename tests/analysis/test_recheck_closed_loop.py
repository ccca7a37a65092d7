"""The recheck's closed loop is the controller that runs (issue 17, finding 4): the daemon's
ReclaimController with its adaptation and limits, on the identified plant."""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Any

import numpy as np
import pytest

from gateway.analysis import closedloop_check as clc
from gateway.control.model import NominalModel
from gateway.control.pid import PidParams
from gateway.sim.composed import SimGatewayConfig, load_sim_config, parse_sim_config

LAGS = (0.5, 0.2)


@pytest.fixture(scope="module")
def cfg() -> SimGatewayConfig:
    return load_sim_config()


def _spec(model: NominalModel, delay_s: float) -> clc.PlantSpec:
    return clc.PlantSpec(model, delay_s, LAGS, belt_speed_m_s=4.0, loadcell_rate_hz=20.0)


def _run(cfg: SimGatewayConfig, spec: clc.PlantSpec) -> dict[str, Any]:
    model = NominalModel.from_config(cfg)
    ctl = clc.controller_for(cfg, model, cfg.plant.measurement_lag_s, PidParams.from_config(cfg))
    return clc.run_step(cfg, ctl, spec, 45.0)


def test_identified_plant_is_its_model(cfg: SimGatewayConfig) -> None:
    model = NominalModel.from_config(cfg)
    delay = 7.3
    plant = clc.IdentifiedPlant(_spec(model, delay), 0.01, 20.0)
    plant.command_valve(True, False, -2.0)
    t, q, th, om = [], [], [], []
    for k in range(1, 4001):
        plant.advance_to(k * 0.01)
        s = plant.state
        t.append(s.t_s)
        q.append(plant.read_loadcell().mass_flow_t_h)
        th.append(s.theta_deg)
        om.append(s.omega_deg_s)
    t_a, q_a = np.array(t), np.array(q)
    assert np.all(q_a[t_a < delay - 0.011] == 0.0)  # nothing reaches the scale before the delay
    assert q_a[t_a > delay + 0.02][0] > 0.0
    assert om[-1] == pytest.approx(-2.0 * model.dc_gain_deg_s_per_ma(), rel=1e-6)
    # 40 s in: the rate cut one delay ago (the lags settled), q = k(theta) |omega|
    i = int(np.argmin(np.abs(t_a - (t_a[-1] - delay))))
    expected = model.output_gain(th[i]) * abs(om[i])
    assert q_a[-1] == pytest.approx(expected, rel=2e-3)
    assert plant.read_encoder().angle_deg < 20.0  # slewing towards the low end


def test_current_limit_is_the_controllers(cfg: SimGatewayConfig) -> None:
    data = cfg.model_dump(mode="json")
    data["controller"]["current_limit_ma"] = 2.2
    tight = parse_sim_config(data, base_dir=cfg.base_dir)
    model = NominalModel.from_config(tight)
    free = _run(cfg, _spec(model, model.delay_s))
    assert free["peak_current_ma"] > 2.2  # the step asks for more than 2.2 mA ...
    run = _run(tight, _spec(model, model.delay_s))
    assert run["peak_current_ma"] == pytest.approx(2.2, abs=1e-9)  # ... the limit holds it
    assert run["iae_t_h_s"] > free["iae_t_h_s"]


def test_adaptation_runs(cfg: SimGatewayConfig) -> None:
    model = NominalModel.from_config(cfg)
    denser = replace(model, density_t_m3=1.2 * model.density_t_m3)
    run = _run(cfg, _spec(denser, model.delay_s))
    assert run["final_gain_estimate"] == pytest.approx(1.2, rel=0.05)
    assert run["stable"] and run["settled"]
    longer = _run(cfg, _spec(model, 1.2 * model.delay_s))
    est = longer["final_delay_estimate_s"]
    assert model.delay_s < est < 1.2 * model.delay_s  # moving towards the true delay
    assert longer["final_gain_estimate"] == pytest.approx(1.0, abs=0.02)


def test_summary_figures() -> None:
    h, tau, step, r0 = 0.02, 4.0, 500.0, 2000.0
    t = np.arange(0.0, 100.0, h)
    t_step = 10.0
    y = np.where(t < t_step, r0, r0 + step * (1 - np.exp(-(t - t_step) / tau)))
    sc = clc.Scenario(40.0, -2.0, 5.0, r0, step, t_step, 100.0)
    zeros = np.zeros_like(t)
    s = clc.summarise(t, y, zeros + 2.0, zeros + 0.3, sc, 1.5, 7.8)
    assert s["settling_2pct_s"] == pytest.approx(tau * math.log(1 / 0.02), abs=h)
    assert s["overshoot_percent"] == 0.0
    assert s["iae_t_h_s"] == pytest.approx(step * tau, rel=0.01)
    assert s["stable"] and s["settled"] and not s["overspeed"]
    growing = r0 + step * (1 + 0.1 * np.exp((t - t_step) / 30.0) * np.sin(t))
    g = clc.summarise(t, np.where(t < t_step, r0, growing), zeros, zeros + 2.0, sc, 1.5, 7.8)
    assert not g["settled"] and not g["stable"] and g["overspeed"]
    assert g["settling_2pct_s"] is None
