"""The re-tune is never less robust, a refused proposal is not written (issue 17, findings 3, 4
and 5), on crafted analysis rows (no recording needed)."""

from __future__ import annotations

import copy
import dataclasses
from typing import Any

import numpy as np
import pytest

from gateway.analysis import proposal, recheck
from gateway.analysis.pipeline import AnalysisOptions
from gateway.control import design
from gateway.control.model import NominalModel
from gateway.control.pid import PidParams
from gateway.sim.composed import SimGatewayConfig, load_sim_config, parse_sim_config

OPTS = AnalysisOptions(tune_maxiter=15)


def crafted_row(
    cfg: SimGatewayConfig,
    *,
    delay_s: float,
    half_width_s: float,
    delta: float = 0.05,
    usable_s: float = 600.0,
    residuals_pass: bool = True,
) -> dict[str, Any]:
    """What the pipeline hands ``recheck``: the config's ARX, a delay interval of
    ``delay_s +- half_width_s`` (s), lags (0.5, 0.2) s, a flat additive bound ``delta``."""
    a = cfg.plant.arx
    omega = recheck.frequency_grid(cfg, a.sample_rate_hz)
    return {
        "source": "crafted",
        "status": "ok",
        "config_source": "command line",
        "duration_s": usable_s,
        "arx": {
            "a1": a.a1,
            "a0": a.a0,
            "b0": a.b0,
            "sample_rate_hz": a.sample_rate_hz,
            "usable_samples": round(usable_s * a.sample_rate_hz),
            "residual_tests": {"white": residuals_pass, "independent_of_input": residuals_pass},
        },
        "delay": {
            "delay_s": delay_s,
            "delay_interval_s": [delay_s - half_width_s, delay_s + half_width_s],
            "lag_time_constants_s": [0.5, 0.2],
            "gain_ratio": 1.0,
        },
        "gain": {"ratio_measured_to_nominal": 1.0},
        "delta_bound": {
            "omega_rad_s": [float(w) for w in omega],
            "delta_config": [delta] * omega.size,
            "delta_identified": [delta] * omega.size,
            "k_sigma": 2.0,
        },
    }


@pytest.fixture(scope="module")
def cfg() -> SimGatewayConfig:
    return load_sim_config()


@pytest.fixture(scope="module")
def collapsed(cfg: SimGatewayConfig) -> dict[str, Any]:
    """Finding 3: the data's delay interval collapsed to +-0.025 s (a half grid step)."""
    row = crafted_row(cfg, delay_s=cfg.plant.delay_s, half_width_s=0.025)
    row["recheck"] = recheck.recheck(cfg, row, OPTS)
    return row


def _proposed(cfg: SimGatewayConfig, row: dict[str, Any]) -> SimGatewayConfig:
    return parse_sim_config(recheck.proposed_config(cfg, row), base_dir=cfg.base_dir)


def test_retune_keeps_the_delay_mismatch_in_force(
    cfg: SimGatewayConfig, collapsed: dict[str, Any]
) -> None:
    new = _proposed(cfg, collapsed)
    force_dt = cfg.controller.design_delay_mismatch_s
    assert new.controller.design_delay_mismatch_s >= force_dt
    # Eq 18 over the shipped +-0.39 s, recomputed from the proposal itself (not from the row).
    old = design.robust_check_pid(
        PidParams.from_config(cfg),
        NominalModel.from_config(cfg),
        45.0,
        force_dt,
        measurement_lag_s=cfg.plant.measurement_lag_s,
    )
    fresh = design.robust_check_pid(
        PidParams.from_config(new),
        NominalModel.from_config(new),
        45.0,
        force_dt,
        measurement_lag_s=new.plant.measurement_lag_s,
    )
    assert fresh.worst <= min(old.worst, cfg.controller.design_margin)
    sbs = collapsed["recheck"]["side_by_side"]
    assert sbs["in_force"]["old"] == pytest.approx(old.worst)
    assert sbs["in_force"]["new"] == pytest.approx(fresh.worst, rel=1e-6)
    assert sbs["wider"]["new"] <= cfg.controller.design_margin
    decision = proposal.decide(collapsed, OPTS)
    assert decision["written"] and not decision["refused_because"]


def test_wider_interval_holds_both() -> None:
    assert recheck.wider_interval(0.39, 7.8, (7.775, 7.825)) == pytest.approx((-0.39, 0.39))
    assert recheck.wider_interval(0.39, 7.8, (7.0, 8.0)) == pytest.approx((-0.8, 0.8))
    assert recheck.wider_interval(0.39, 7.8, (8.2, 8.4)) == pytest.approx((-0.6, 0.6))
    assert recheck.wider_interval(0.39, 7.8, None) == pytest.approx((-0.39, 0.39))


def test_sup_and_its_argument_over_an_asymmetric_interval() -> None:
    w = np.logspace(-2, 1.5, 300)
    r = 1.1 * np.exp(-0.2j * w) / (0.3j * w + 1)
    lo, hi = -0.8, 0.3
    grid = np.linspace(lo, hi, 20001)
    sweep = np.array([np.abs(r * np.exp(-1j * w * dt) - 1) for dt in grid])
    value, at = recheck.sup_delay_term_arg(r, w, lo, hi)
    assert np.allclose(value, recheck.sup_delay_term(r, w, lo, hi))
    assert np.all(value >= sweep.max(axis=0) - 1e-9)
    assert np.all((at >= lo - 1e-12) & (at <= hi + 1e-12))
    # the argument reaches the value it names
    assert np.allclose(np.abs(r * np.exp(-1j * w * at) - 1), value, atol=1e-9)


@pytest.fixture(scope="module")
def long_delay(cfg: SimGatewayConfig) -> dict[str, Any]:
    """Finding 4: the shipped config on a plant whose delay is 20 % longer."""
    row = crafted_row(cfg, delay_s=1.2 * cfg.plant.delay_s, half_width_s=0.025)
    row["recheck"] = recheck.recheck(cfg, row, OPTS)
    return row


def test_recheck_runs_the_controller_that_runs(
    cfg: SimGatewayConfig, long_delay: dict[str, Any]
) -> None:
    old = long_delay["recheck"]["old"]
    # The linear Smith predictor with a fixed delay says Eq 18 is violated ...
    assert not old["eq18"]["satisfied"]
    assert "eq18_fixed_linear_part" in old
    # ... the controller that runs (adaptation, distance-based line, limits) settles.
    runs = old["closed_loop"]
    assert set(runs) == {"identified_delay", "delay_interval_low", "delay_interval_high"}
    ident = runs["identified_delay"]
    assert ident["plant_delay_s"] == pytest.approx(1.2 * cfg.plant.delay_s)
    assert ident["stable"] and ident["settled"] and not ident["overspeed"]
    assert 0.0 < ident["settling_2pct_s"] < ident["time_s"][-1]
    assert ident["peak_current_ma"] <= cfg.controller.current_limit_ma
    assert old["step_on_identified"] == ident
    lo, hi = (runs[k]["plant_delay_s"] for k in ("delay_interval_low", "delay_interval_high"))
    dt = long_delay["recheck"]["uncertainty"]["wider"]["delay_mismatch_interval_s"]
    assert lo == pytest.approx(ident["plant_delay_s"] + dt[0])
    assert hi == pytest.approx(ident["plant_delay_s"] + dt[1])
    # the new gains run in the same three closed loops
    assert set(long_delay["recheck"]["new"]["closed_loop"]) == set(runs)


def test_residual_failure_refuses(cfg: SimGatewayConfig, collapsed: dict[str, Any]) -> None:
    row = copy.deepcopy(collapsed)
    row["arx"]["residual_tests"] = {"white": False, "independent_of_input": False}
    d = proposal.decide(row, OPTS)
    assert not d["written"] and not d["forced"]
    assert not d["checks"]["residual_tests"]["ok"]
    assert any("residual tests fail" in r for r in d["refused_because"])
    # a pipeline that states the verdict itself is believed
    row["arx"]["residual_tests"]["passed"] = True
    assert proposal.decide(row, OPTS)["written"]
    row["arx"]["residual_tests"] = {"passed": False}
    forced = proposal.decide(row, OPTS, force=True)
    assert forced["written"] and forced["forced"] and forced["refused_because"]


def test_too_little_data_refuses(collapsed: dict[str, Any]) -> None:
    need, lag = proposal.required_length_s(collapsed, OPTS)
    assert lag == pytest.approx(OPTS.delay_max_s)  # the longest lag correlated: the search range
    assert need == pytest.approx(proposal.RECORD_PER_LAG * lag)
    row = copy.deepcopy(collapsed)
    row["arx"]["usable_samples"] = round(0.9 * need * row["arx"]["sample_rate_hz"])
    d = proposal.decide(row, OPTS)
    assert not d["written"] and not d["checks"]["data_length"]["ok"]
    assert d["checks"]["data_length"]["usable_s"] < d["checks"]["data_length"]["required_s"]


def test_less_robust_refuses(collapsed: dict[str, Any]) -> None:
    row = copy.deepcopy(collapsed)
    part = row["recheck"]["new"]["eq18_fixed_linear_part"]["in_force"]
    old = row["recheck"]["old"]["eq18_fixed_linear_part"]["in_force"]["worst_t_delta"]
    part["worst_t_delta"] = old * 1.01
    d = proposal.decide(row, OPTS)
    assert not d["written"] and not d["checks"]["robust_in_force"]["ok"]
    assert "less robust" in d["checks"]["robust_in_force"]["reason"]
    lines = proposal.figures_lines(d)
    assert lines[0] == "# REFUSED:" and any("in_force" in line for line in lines)


def test_slower_for_no_robustness_refuses(collapsed: dict[str, Any]) -> None:
    """New gains slower on the identified plant than robust gains in force: refused; the same
    slowdown where the gains in force violate Eq 18 over the wider uncertainty is the price
    of robustness and is proposed, with the figures."""
    row = copy.deepcopy(collapsed)
    rc = row["recheck"]
    old_run = rc["old"]["closed_loop"]["identified_delay"]
    new_run = rc["new"]["closed_loop"]["identified_delay"]
    assert proposal.decide(row, OPTS)["checks"]["closed_loop_performance"]["ok"]
    new_run["iae_t_h_s"] = 1.2 * old_run["iae_t_h_s"]
    margin = float(rc.get("design_margin", rc["new"].get("design_margin")))
    rc["old"]["eq18_fixed_linear_part"]["wider"]["worst_t_delta"] = 0.9 * margin
    d = proposal.decide(row, OPTS)
    c = d["checks"]["closed_loop_performance"]
    assert not d["written"] and not c["ok"]
    assert c["iae_ratio"] == pytest.approx(1.2)
    assert "slower than the config in force" in c["reason"]
    rc["old"]["eq18_fixed_linear_part"]["wider"]["worst_t_delta"] = 1.3 * margin
    d = proposal.decide(row, OPTS)
    c = d["checks"]["closed_loop_performance"]
    assert c["ok"] and c["price_of_robustness"]
    assert "closed_loop_performance" not in " ".join(d["refused_because"])


def test_without_the_closed_loop_recheck_nothing_is_proposed(
    cfg: SimGatewayConfig, collapsed: dict[str, Any]
) -> None:
    row = copy.deepcopy(collapsed)
    opts = dataclasses.replace(OPTS, closed_loop=False)
    row["recheck"] = recheck.recheck(cfg, row, opts)
    assert row["recheck"]["closed_loop_skipped"]
    assert "closed_loop" not in row["recheck"]["old"]
    assert "closed_loop" not in row["recheck"]["new"]
    d = proposal.decide(row, opts)
    assert not d["written"] and not d["checks"]["closed_loop"]["ok"]
    assert "not run" in d["checks"]["closed_loop"]["reason"]
    # The checks that do not need it are still made.
    assert d["checks"]["robust_in_force"]["ok"]
