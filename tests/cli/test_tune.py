"""``reclaimer-gateway tune``: tuned gains that meet the robust bound; exit 2 on bad input."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from gateway.cli.main import main
from gateway.config import DEFAULT_CONFIG_PATH
from gateway.control.design import robust_check_pid
from gateway.control.model import NominalModel
from gateway.control.pid import PidGains, PidParams
from gateway.sim.composed import load_sim_config


def test_prints_gains_that_meet_the_margin(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["tune", "--config", str(DEFAULT_CONFIG_PATH)]) == 0
    out = yaml.safe_load(capsys.readouterr().out)
    for key in (
        "kp_ma_per_t_h",
        "ki_ma_per_t_h_s",
        "kd_ma_s_per_t_h",
        "derivative_filter_s",
        "worst_robust_margin",
        "worst_at_rad_s",
        "worst_at_delay_mismatch_s",
        "worst_at_true_lags_s",
        "itae_t_h_s2",
    ):
        assert key in out
    assert out["worst_robust_margin"] <= 0.5
    # The printed (rounded) gains really give that margin on the config's model.
    cfg = load_sim_config(DEFAULT_CONFIG_PATH)
    params = PidParams.from_config(cfg).with_gains(
        PidGains(
            out["kp_ma_per_t_h"],
            out["ki_ma_per_t_h_s"],
            out["kd_ma_s_per_t_h"],
            out["derivative_filter_s"],
        )
    )
    model = NominalModel.from_config(cfg)
    lag = cfg.plant.measurement_lag_s
    check = robust_check_pid(params, model, 45.0, 0.05 * model.delay_s, measurement_lag_s=lag)
    assert check.worst == pytest.approx(out["worst_robust_margin"], abs=1e-4)
    assert abs(out["worst_at_delay_mismatch_s"]) <= 0.05 * model.delay_s + 1e-9
    assert check.omega_worst_rad_s == pytest.approx(out["worst_at_rad_s"], rel=1e-3)
    # The config's gains are the ones tune prints: the shipped gains meet the bound over the
    # whole interval and the lag mismatch.
    shipped = robust_check_pid(
        PidParams.from_config(cfg), model, 45.0, 0.05 * model.delay_s, measurement_lag_s=lag
    )
    assert shipped.worst <= 0.5


def test_bad_config_exits_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    f = tmp_path / "bad.yaml"
    f.write_text("loop:\n  rate_hz: -1\n")
    assert main(["tune", "--config", str(f)]) == 2
    assert "loop.rate_hz" in capsys.readouterr().err


def test_infeasible_design_exits_2(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["tune", "--config", str(DEFAULT_CONFIG_PATH), "--step-t-h", "50000"]) == 2
    assert "current limit" in capsys.readouterr().err


def test_delta_from_prints_the_true_worst_case(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Issue 17, finding 7: with --delta-from the worst case names the delay mismatch and the
    lags where it is reached (it printed 0 and [] although the bound holds a delay error)."""
    import json

    import numpy as np

    from gateway.analysis import recheck
    from gateway.control.design import CHECK_POINTS, design_frequencies, nominal_loop

    cfg = load_sim_config(DEFAULT_CONFIG_PATH)
    omega = recheck.frequency_grid(cfg, cfg.plant.arx.sample_rate_hz)
    row = {
        "status": "ok",
        "delay": {
            "delay_s": 8.3,
            "delay_interval_s": [8.2, 8.4],  # 0.4-0.6 s longer than the config's 7.8 s
            "lag_time_constants_s": [0.5, 0.2],
            "gain_ratio": 1.0,
        },
        "delta_bound": {
            "omega_rad_s": [float(w) for w in omega],
            "delta_config": [0.05] * omega.size,
            "delta_identified": [0.05] * omega.size,
        },
    }
    path = tmp_path / "result.json"
    path.write_text(json.dumps({"files": [row], "pooled": None}))
    assert main(["tune", "--config", str(DEFAULT_CONFIG_PATH), "--delta-from", str(path)]) == 0
    out = yaml.safe_load(capsys.readouterr().out)
    dt = out["worst_at_delay_mismatch_s"]
    lo, hi = -0.6, 0.6  # +-0.39 s in force, the data reach 8.4 - 7.8 s
    assert dt != 0.0 and lo - 1e-9 <= dt <= hi + 1e-9
    assert out["worst_at_true_lags_s"]
    # the printed worst case is the one of the printed gains on the wider bound
    params = PidParams.from_config(cfg).with_gains(
        PidGains(
            out["kp_ma_per_t_h"],
            out["ki_ma_per_t_h_s"],
            out["kd_ma_s_per_t_h"],
            out["derivative_filter_s"],
        )
    )
    w = design_frequencies(cfg.loop.rate_hz, CHECK_POINTS)
    bound = recheck.uncertainty_from_result(
        {"files": [row]}, cfg, cfg.controller.design_delay_mismatch_s
    )(w)
    assert bound.dt_interval_s == pytest.approx((lo, hi))
    t = np.abs(
        nominal_loop(params, NominalModel.from_config(cfg), 45.0).complementary_sensitivity(w)
    )
    i = int(np.argmax(t * bound.delta_mag))
    assert float(t[i] * bound.delta_mag[i]) == pytest.approx(out["worst_robust_margin"], abs=1e-4)
    assert bound.delay_s[i] == pytest.approx(dt, abs=1e-3)
    assert list(bound.true_lags_s[i]) == pytest.approx(out["worst_at_true_lags_s"], abs=1e-3)
    assert out["worst_robust_margin"] <= cfg.controller.design_margin * 1.01
