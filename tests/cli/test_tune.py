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
