"""Eq 18 re-check: the delay interval is swept whole; the old/new Smith-predictor steps."""

from __future__ import annotations

import numpy as np

from gateway.analysis import recheck
from gateway.control.model import NominalModel
from gateway.control.pid import PidParams
from gateway.sim.composed import load_sim_config


def test_sup_over_the_whole_delay_interval() -> None:
    w = np.logspace(-2, 1.6, 200)
    r = 1.05 * np.exp(-0.3j * w) / (0.2j * w + 1)
    lo, hi = -0.4, 0.6
    sweep = np.max(
        [np.abs(r * np.exp(-1j * w * dt) - 1) for dt in np.linspace(lo, hi, 20001)], axis=0
    )
    exact = recheck.sup_delay_term(r, w, lo, hi)
    assert np.all(exact >= sweep - 1e-9)
    assert np.allclose(exact, sweep, atol=2e-3)
    ends = np.maximum(np.abs(r * np.exp(-1j * w * lo) - 1), np.abs(r * np.exp(-1j * w * hi) - 1))
    assert np.any(exact > ends + 0.1)  # the ends alone would miss the worst case


def test_smith_step_matches_delayed_nominal_loop() -> None:
    """With a perfect model the Smith predictor's response is the delay-free loop's, delayed."""
    from gateway.control import design

    cfg = load_sim_config()
    params = PidParams.from_config(cfg)
    model = NominalModel.from_config(cfg)
    s = recheck.smith_step(params, model, model.output_gain(45.0), (), model.delay_s, model, 0.0)
    ref = design.step_metrics(design.nominal_loop(params, model, 45.0), 500.0, 120.0)
    d = round(model.delay_s / params.period_s)
    n = 2000
    assert np.allclose(s["rate_t_h"][d : d + n], ref.rate_t_h[:n], atol=1e-6 * 500)
    assert abs(s["settling_2pct_s"] - (ref.settling_s + model.delay_s)) < 0.05
