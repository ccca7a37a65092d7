"""Tests of ``bench._equal_ms`` (PID vs Smith predictor at equal Ms).

Units: time in s, rate in t/h (or the test plant's output unit), frequency in rad/s.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from bench import _equal_ms as eq
from gateway.control.model import NominalModel
from gateway.control.pid import PidGains, PidParams

RATE_HZ = 50.0
LAG_S = 0.7


def fopdt(gain: float = 2.0, tau_s: float = 1.0, delay_s: float = 2.0, h: float = 0.01) -> eq.Plant:
    """``gain/(tau s + 1) e^{-delay s}`` (ZOH at period ``h``, s) as a :class:`eq.Plant`."""
    a = math.exp(-h / tau_s)
    return eq.Plant(
        boom_num=np.array([0.0, gain * (1.0 - a)]),
        boom_den=np.array([1.0, -a]),
        lag_num=np.array([1.0]),
        lag_den=np.array([1.0]),
        lag_s=0.0,
        delay_s=delay_s,
        period_s=h,
    )


@pytest.fixture(scope="module")
def plant() -> eq.Plant:
    """The default nominal model with the shipped lag at the shipped loop rate."""
    return eq.plant_from_model(NominalModel(), RATE_HZ, LAG_S)


@pytest.fixture(scope="module")
def template() -> PidParams:
    """A PID template at the loop period (gains replaced by the tuner)."""
    return PidParams(gains=PidGains(0.0, 1e-4, 0.0, 0.0), period_s=1.0 / RATE_HZ)


def _grows(e: np.ndarray, n_tail: int) -> bool:
    """True if the last ``n_tail`` samples' peak exceeds the previous ``n_tail``'s."""
    return float(np.max(np.abs(e[-n_tail:]))) > float(np.max(np.abs(e[-2 * n_tail : -n_tail])))


@pytest.mark.parametrize(
    ("structure", "gains"),
    [("sp", PidGains(1.0, 2.0, 0.0, 0.0)), ("pid", PidGains(0.2, 0.15, 0.0, 0.0))],
)
def test_delay_margin_matches_closed_loop_simulation(
    structure: eq.Structure, gains: PidGains
) -> None:
    """On a first-order-plus-delay plant the loop is stable 10 % inside the delay margins
    (from ``L = C_eq P`` / ``K P``) and unstable 10 % outside, in a direct simulation."""
    p = fopdt()
    c = eq.Controller(structure, PidParams(gains=gains, period_s=p.period_s))
    dm = eq.delay_margins(c, p)
    assert 0.1 < dm.increase_s < 10.0
    checks = [dm.increase_s]
    if structure == "sp":  # the SP with a fast primary also loses stability for shorter delays
        assert dm.decrease_s is not None and 0.1 < dm.decrease_s < p.delay_s
        checks.append(-dm.decrease_s)
    else:
        assert dm.decrease_s is None
    n_tail = round(20.0 / p.period_s)
    for margin in checks:
        inside = eq.simulate(c, p, true_delay_s=p.delay_s + 0.9 * margin, horizon_s=150.0)
        outside = eq.simulate(c, p, true_delay_s=p.delay_s + 1.1 * margin, horizon_s=150.0)
        assert not _grows(inside.setpoint, n_tail)
        assert _grows(outside.setpoint, n_tail)


def test_sp_equivalent_controller_sensitivity() -> None:
    """For the SP with an exact model, ``1/(1 + C_eq P) = 1 - T0 e^{-j omega theta}`` (T0 the
    delay-free primary loop), and the set-point response is the delay-free loop's, delayed."""
    import scipy.signal

    p = fopdt()
    params = PidParams(gains=PidGains(1.0, 2.0, 0.0, 0.0), period_s=p.period_s)
    c = eq.Controller("sp", params)
    w = np.linspace(0.01, 20.0, 2000)
    s = 1.0 / (1.0 + eq.loop_gain(c, p, w))
    no_delay = eq.Plant(p.boom_num, p.boom_den, p.lag_num, p.lag_den, 0.0, 0.0, p.period_s)
    l0 = eq.loop_gain(eq.Controller("pid", params), no_delay, w)
    t0 = l0 / (1.0 + l0)
    expected = 1.0 - t0 * np.exp(-1j * w * p.delay_s)
    assert np.max(np.abs(s - expected)) < 1e-9
    ms, _ = eq.peak_sensitivity(c, p)
    assert ms == pytest.approx(float(np.max(np.abs(expected))), rel=2e-3)
    # set-point response: the delay-free loop's, shifted by the delay
    e = eq.simulate(c, p, horizon_s=30.0, density=False)
    nr, ny, dd = eq.controller_polynomials(eq.Controller("pid", params), no_delay)
    chi = np.polynomial.polynomial.polyadd(
        np.convolve(no_delay.den, dd), np.convolve(no_delay.num, ny)
    )
    y0 = scipy.signal.lfilter(np.convolve(no_delay.num, nr), chi, np.full(e.setpoint.size, 500.0))
    k = round(p.delay_s / p.period_s)
    y = 500.0 - e.setpoint
    assert np.max(np.abs(y[:k])) < 1e-6
    assert np.max(np.abs(y[k:] - y0[:-k])) < 1e-6 * 500.0


@pytest.mark.parametrize("lag_s", [0.7, 2.0])
def test_density_floor_is_delta_theta(lag_s: float) -> None:
    """The perfect correction's density IAE, computed through a unit-gain lag, is
    ``Delta theta``; the part no controller can touch is smaller."""
    p = eq.plant_from_model(NominalModel(), RATE_HZ, lag_s)
    floor = eq.density_floor(p, 300.0)
    assert floor["perfect"] == pytest.approx(300.0 * p.delay_s, rel=1e-3)
    assert floor["delta_theta"] == pytest.approx(300.0 * 7.8)
    assert floor["untouchable"] < floor["perfect"]


@pytest.mark.parametrize("kind", ["pi", "sp_pi"])
def test_tuned_design_meets_its_ms(plant: eq.Plant, template: PidParams, kind: eq.Kind) -> None:
    """A tuned design's Ms is its target within 1 % (constraint active), a looser target
    costs less, and the design beats the reference (J < 1 at Ms 1.6)."""
    ref = eq.reference(plant, template)
    d16 = eq.tune_equal_ms(kind, plant, template, 1.6, ref)
    assert d16.constraint_active
    assert d16.ms == pytest.approx(1.6, rel=0.01)
    assert eq.peak_sensitivity(d16.controller, plant)[0] == pytest.approx(d16.ms, rel=1e-6)
    d14 = eq.tune_equal_ms(kind, plant, template, 1.4, ref, d16.x)
    assert d14.ms == pytest.approx(1.4, rel=0.01)
    assert d16.j < d14.j
    assert d16.j < 1.0
    e = eq.simulate(d16.controller, plant, density=False)
    assert eq.settled(e.setpoint, e.period_s) and eq.settled(e.input, e.period_s)
    j, _ = eq.cost(d16.controller, plant, ref)
    assert j == pytest.approx(d16.j)


def test_nominal_sp_setpoint_iae_is_above_the_delay_floor(
    plant: eq.Plant, template: PidParams
) -> None:
    """No controller answers a set-point step before one delay: IAE >= step x delay."""
    for structure in ("pid", "sp"):
        c = eq.Controller(structure, template.with_gains(PidGains(0.0, 3e-4, 0.0, 0.0)))
        e = eq.simulate(c, plant, density=False)
        assert e.iae(e.setpoint) >= eq.STEP_T_H * plant.delay_s * (1.0 - 1e-9)
