"""Validation as MATLAB users expect, estimator failures, honest standard errors (issue 17,
findings 2 and 5).

- The paper's undermodelling (Eq 28 plus Eq 32 read as z^+k, the stable reading) under a PRBS
  with output noise 0.12: a nominal model and a bound on Delta, not "not identifiable".
- An estimator that fails or is unstable is reported and the others go on.
- HAC standard errors: 95 % intervals cover the truth at >= 90 % with coloured residuals.
- Residual tests over lags past the delay and the excitation period, the verdict in the row.
- Estimation/validation split, choice by validation fit, order search, spectral estimate.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
import scipy.signal

from gateway.analysis import arx, pipeline, spectral, structure
from gateway.analysis.pipeline import AnalysisOptions, analyze_file
from gateway.errors import NotIdentifiableError
from gateway.sim.composed import load_sim_config

EQ28 = np.array([-0.2592, 0.2166, 0.1429])
A28 = [1.0, EQ28[0], EQ28[1]]
B32 = [0.0, -0.0334, -0.1726, 0.2284, -0.0224]  # Eq 32 read as z^+k (the printed z^-k is
A32 = [1.0, -0.6567, 0.4550, -0.1212, 0.0293]  # unstable: poles 2.1-2.7 in magnitude)
RATE = 15.0
H = 1.0 / RATE
HEADER = "time_s,current_ma,speed_deg_s,angle_deg,rate_tph"


def prbs(n: int, rng: np.random.Generator, hold: int = 3) -> np.ndarray:
    return np.asarray(2.0 + 1.5 * np.repeat(rng.choice([-1.0, 1.0], n // hold + 1), hold)[:n])


def write_csv(path: Path, u: np.ndarray, w: np.ndarray) -> Path:
    rng = np.random.default_rng(9)
    t = np.arange(u.size) * H
    delayed = np.concatenate([np.zeros(117), w[:-117]])
    rate = 60.0 * np.abs(delayed) + 5.0 * rng.standard_normal(u.size)
    angle = np.cumsum(w) * H
    lines = [HEADER] + [
        f"{a:.4f},{b:.5f},{c:.6f},{d:.5f},{e:.2f}"
        for a, b, c, d, e in zip(t, u, w, angle, rate, strict=True)
    ]
    path.write_text("\n".join(lines) + "\n")
    return path


def eq28_eq32(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    u = prbs(n, rng)
    w = scipy.signal.lfilter([0.0, EQ28[2]], A28, u) + scipy.signal.lfilter(B32, A32, u)
    w += 0.12 * rng.standard_normal(n)
    return u, w


@pytest.fixture(scope="module")
def undermodelled(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    u, w = eq28_eq32(9000, 0)
    f = write_csv(tmp_path_factory.mktemp("u") / "eq32.csv", u, w)
    return analyze_file(f, load_sim_config(), AnalysisOptions(retune=False))


def test_undermodelling_gives_a_nominal_model_and_a_bound(undermodelled: dict[str, Any]) -> None:
    assert np.all(np.abs(np.roots(A32)) < 1.0)  # the z^+k reading is the stable one
    row = undermodelled
    assert row["status"] == "ok", row.get("reason")
    a = row["arx"]
    assert a["chosen"] in ("ls", "iv", "oe") and a["stable"]
    # whatever failed is reported with its reason, and did not stop the others
    for name, why in a["estimator_failures"].items():
        assert name in ("ls", "iv", "oe") or name.endswith("_all_data")
        assert why
    db = row["delta_bound"]
    bound = np.asarray(db["delta_identified"], dtype=float)
    assert bound.size > 100 and np.all(np.isfinite(bound)) and np.all(bound > 0)
    assert np.isfinite(row["embedding"]["M"]) and row["embedding"]["M"] > 0
    # The bound covers the model error it exists for: |G_* - G_o| <= additive bound at the
    # frequencies the data excite well (below the PRBS clock's first null, 5 Hz).
    w = np.asarray(db["omega_rad_s"])
    q = np.exp(-1j * w / RATE)
    g_true = (EQ28[2] * q) / (1 + EQ28[0] * q + EQ28[1] * q * q) + np.polyval(
        B32[::-1], q
    ) / np.polyval(A32[::-1], q)
    g_o = a["b0"] * q / (1 + a["a1"] * q + a["a0"] * q * q)
    low = w < 2 * np.pi * 2.0
    err = np.abs(g_true - g_o)[low]
    assert np.mean(err <= np.asarray(db["additive_bound_identified"])[low]) >= 0.9
    # and the row says the structure undermodels and the residuals are not white
    assert "undermodelling" in (a["structure"]["warning"] or "")
    assert not a["residual_tests"]["passed"]
    assert any("residual tests fail" in x for x in row["warnings"])


def test_a_failing_estimator_does_not_abort(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    rng = np.random.default_rng(4)
    u = prbs(6000, rng)
    w = scipy.signal.lfilter([0.0, EQ28[2]], A28, u)
    w += scipy.signal.lfilter([1.0], A28, 0.05 * rng.standard_normal(u.size))
    f = write_csv(tmp_path / "a.csv", u, w)

    def broken(*_a: Any, **_k: Any) -> arx.ArxEstimate:
        raise np.linalg.LinAlgError("Singular matrix")

    monkeypatch.setattr(arx, "arx_oe", broken)
    row = analyze_file(f, load_sim_config(), AnalysisOptions(retune=False))
    assert row["status"] == "ok", row.get("reason")
    a = row["arx"]
    assert a["estimator_failures"]["oe"] == "Singular matrix"
    assert "oe" not in a["estimates"] and a["chosen"] in ("ls", "iv")
    assert np.all(
        np.abs(np.array([a["a1"], a["a0"], a["b0"]]) - EQ28)
        < 4 * np.array([a["a1_std"], a["a0_std"], a["b0_std"]])
    )


def test_every_estimator_unstable_is_said_and_still_bounded(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    rng = np.random.default_rng(5)
    u = prbs(4000, rng)
    w = scipy.signal.lfilter([0.0, EQ28[2]], A28, u) + 0.02 * rng.standard_normal(u.size)
    f = write_csv(tmp_path / "u.csv", u, w)
    monkeypatch.setattr(arx.ArxEstimate, "stable", property(lambda self: False))
    row = analyze_file(f, load_sim_config(), AnalysisOptions(retune=False))
    assert row["status"] == "no_stable_model"
    assert "every estimator failed or is unstable" in row["reason"]
    assert {"ls", "iv", "oe"} <= set(row["arx"]["estimator_failures"])
    assert row["arx"]["chosen"] is None and "a1" not in row["arx"]  # no fake numbers
    assert len(row["delta_bound"]["delta_config"]) > 100  # the bound around the config's model
    assert "delta_identified" not in row["delta_bound"]


def test_not_identifiable_means_no_excitation() -> None:
    n = 600
    u = np.full(n, 2.0)
    y = scipy.signal.lfilter([0.0, EQ28[2]], A28, u)
    with pytest.raises(NotIdentifiableError, match="constant"):
        arx.arx_ls(y, u, np.ones(n, dtype=bool), RATE)
    with pytest.raises(NotIdentifiableError, match="usable samples"):
        arx.arx_ls(y[:20], prbs(20, np.random.default_rng(0)), np.ones(20, dtype=bool), RATE)


def test_hac_intervals_cover_the_truth_with_coloured_residuals() -> None:
    """Output noise AR(1) with pole 0.95 (the IV estimate is consistent, its residuals are
    coloured): the stated 95 % intervals hold the truth in >= 90 % of 150 data sets, where
    the white-residual formula's do not."""
    hac, iid = [], []
    for seed in range(150):
        rng = np.random.default_rng(1000 + seed)
        n = 3000
        u = prbs(n, rng)
        v = scipy.signal.lfilter([1.0], [1.0, -0.95], 0.1 * rng.standard_normal(n))
        y = scipy.signal.lfilter([0.0, EQ28[2]], A28, u) + v
        est = arx.arx_iv(y, u, np.ones(n, dtype=bool), RATE)
        assert est.cov_iid is not None
        hac.append(np.abs(est.theta - EQ28) <= 1.96 * est.std_errors)
        iid.append(np.abs(est.theta - EQ28) <= 1.96 * np.sqrt(np.diag(est.cov_iid)))
    cover, cover_iid = np.mean(hac, axis=0), np.mean(iid, axis=0)
    assert np.all(cover >= 0.90), cover
    assert np.min(cover_iid) < 0.88, cover_iid  # the old standard errors were too small


def test_hac_equals_the_classical_errors_when_residuals_are_white() -> None:
    rng = np.random.default_rng(2)
    n = 6000
    u = prbs(n, rng)
    y = scipy.signal.lfilter([0.0, EQ28[2]], A28, u)
    y += scipy.signal.lfilter([1.0], A28, 0.05 * rng.standard_normal(n))
    est = arx.arx_ls(y, u, np.ones(n, dtype=bool), RATE)
    assert est.cov_iid is not None
    ratio = est.std_errors / np.sqrt(np.diag(est.cov_iid))
    assert np.all((ratio > 0.85) & (ratio < 1.15)), ratio
    d = est.as_dict()
    assert np.allclose(np.asarray(d["covariance"]), est.cov)  # the full covariance in the row


def test_residual_tests_reach_past_the_delay() -> None:
    """A residual correlation at 5 s (75 samples, like a valve cut every 5 s) passes the old
    fixed 25 lags and fails over lags past the 7.8 s delay."""
    rng = np.random.default_rng(6)
    n = 9000
    u = prbs(n, rng)
    w = 0.05 * rng.standard_normal(n + 75)
    e = w[75:] + 0.6 * w[:-75]
    y = scipy.signal.lfilter([0.0, EQ28[2]], A28, u) + scipy.signal.lfilter([1.0], A28, e)
    ok = np.ones(n, dtype=bool)
    est = arx.arx_ls(y, u, ok, RATE)
    assert arx.residual_tests(est, y, u, ok, 25).white
    lags, why = arx.residual_lags(RATE, n, delay_s=7.8, period_s=0.0)
    assert lags >= 1.25 * 7.8 * RATE and "delay" in why
    r = arx.residual_tests(est, y, u, ok, lags, lag_reason=why)
    assert not r.white
    d = r.as_dict()
    assert d["max_lag_s"] >= 7.8 and d["passed"] is False and d["lag_reason"] == why
    # the excitation's period is found from the input and sets the lags when longer
    t = np.arange(n) * H
    ms = 2.0 + np.sin(2 * np.pi * t / 30.0)
    assert arx.excitation_period_s(ms, ok, RATE) == pytest.approx(30.0, rel=0.02)
    assert arx.residual_lags(RATE, n, delay_s=7.8, period_s=30.0)[0] >= 1.25 * 30 * RATE


def test_choice_by_validation_fit_under_output_error_noise(tmp_path: Path) -> None:
    rng = np.random.default_rng(7)
    n = 9000
    u = prbs(n, rng)
    w = scipy.signal.lfilter([0.0, EQ28[2]], A28, u) + 0.1 * rng.standard_normal(n)
    row = analyze_file(
        write_csv(tmp_path / "oe.csv", u, w), load_sim_config(), AnalysisOptions(retune=False)
    )
    a = row["arx"]
    v = a["validation"]
    assert v["estimation_samples"] + v["validation_samples"] == a["usable_samples"]
    assert v["validation_samples"] == pytest.approx(a["usable_samples"] / 3, abs=2)
    fits = {k: f["validation_simulation_fit_percent"] for k, f in v["fits"].items()}
    assert a["chosen"] == max(fits, key=lambda k: fits[k])
    assert a["chosen"] in ("iv", "oe")  # LS is biased by output-error noise
    assert abs(a["a1"] - EQ28[0]) < 4 * a["a1_std"]
    est, val = pipeline.split_estimation_validation(np.ones(90, dtype=bool))
    assert est.sum() == 60 and val.sum() == 30 and not np.any(est & val)


def test_structure_search_finds_the_order() -> None:
    rng = np.random.default_rng(8)
    n = 6000
    u = prbs(n, rng)
    ok = np.ones(n, dtype=bool)
    est, val = pipeline.split_estimation_validation(ok)
    y28 = scipy.signal.lfilter([0.0, EQ28[2]], A28, u)
    y28 += scipy.signal.lfilter([1.0], A28, 0.05 * rng.standard_normal(n))
    s = structure.search(y28, u, est, val)
    assert s["warning"] is None
    cfg, best = s["config_structure"], s["best_by_validation_loss"]
    assert cfg["validation_loss"] <= 1.01 * best["validation_loss"]
    # a structure without the second pole or with the wrong delay is clearly worse
    worse = {(x["na"], x["nk"]): x["validation_loss"] for x in s["structures"] if x["nb"] == 1}
    assert worse[(1, 1)] > 1.2 * cfg["validation_loss"]
    assert worse[(2, 2)] > 1.2 * cfg["validation_loss"]
    u2, w2 = eq28_eq32(n, 1)
    s2 = structure.search(w2, u2, est, val)
    assert s2["warning"] is not None and "undermodelling" in s2["warning"]
    assert s2["best_by_validation_loss"]["na"] > 2


def test_spectral_estimate_holds_the_true_response() -> None:
    rng = np.random.default_rng(10)
    n = 20000
    u = prbs(n, rng, hold=1)
    y = scipy.signal.lfilter([0.0, EQ28[2]], A28, u) + 0.05 * rng.standard_normal(n)
    ok = np.ones(n, dtype=bool)
    ok[7000:7010] = False  # a gap: two runs, averaged
    fr = spectral.etfe(y, u, ok, RATE)
    truth = spectral.arx_frequency_response(EQ28, RATE, fr.freq_hz)
    lo, hi = fr.band
    good = fr.coherence > 0.5
    inside = (np.abs(truth) >= lo) & (np.abs(truth) <= hi)
    assert good.sum() > 50 and np.mean(inside[good]) >= 0.9
    assert fr.outside(truth) <= 0.1
    wrong = spectral.arx_frequency_response(EQ28 * [1.0, 1.0, 1.3], RATE, fr.freq_hz)
    assert fr.outside(wrong) > 0.5
    d = fr.as_dict(truth)
    assert len(d["freq_hz"]) == len(d["magnitude_lo"]) == len(d["model_magnitude"])
