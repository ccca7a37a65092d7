"""Pile geometry (Eq 8), reclaiming rate (Eq 10 with L), profiles and the travel drive."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gateway.sim.config import GeometryConfig, PileConfig
from gateway.sim.hydraulics import DEG
from gateway.sim.pile import (
    Pile,
    RandomField,
    TravelDrive,
    delta_m,
    profile_factor,
    reclaim_rate_t_h,
)


def test_delta_matches_eq8_limits() -> None:
    L, d1 = 50.0, 0.5
    assert delta_m(0.0, L, d1) == pytest.approx(d1)  # boom on the pile axis: the full advance
    assert delta_m(math.pi / 2, L, d1) == pytest.approx(L - math.sqrt(L * L - d1 * d1))
    # small-advance expansion d1 cos(theta) + d1^2 sin^2(theta) / (2 L)
    th = 45.0 * DEG
    approx = d1 * math.cos(th) + d1 * d1 * math.sin(th) ** 2 / (2 * L)
    assert delta_m(th, L, d1) == pytest.approx(approx, rel=1e-5)
    assert delta_m(-th, L, d1) == delta_m(th, L, d1)


def test_reclaim_rate_has_the_boom_length_factor() -> None:
    """q = rho h' L |omega| delta; at 45 deg with the nominal pile ~6.1e3 t/h per deg/s."""
    L, d1 = 50.0, 0.5
    slope = reclaim_rate_t_h(2.2, 2.5, L, 1.0 * DEG, delta_m(45.0 * DEG, L, d1))
    assert slope == pytest.approx(6.1e3, rel=0.01)
    # linear in |omega|, symmetric in its sign, and ~2000 t/h at ~0.33 deg/s
    assert reclaim_rate_t_h(2.2, 2.5, L, -0.33 * DEG, delta_m(45 * DEG, L, d1)) == pytest.approx(
        0.33 * slope
    )
    assert 0.33 * slope == pytest.approx(2000.0, rel=0.02)


def test_profile_interpolates_and_holds() -> None:
    pts = ((10.0, 1.0), (20.0, 1.2), (40.0, 0.8))
    assert profile_factor((), 5.0) == 1.0
    assert profile_factor(pts, 0.0) == 1.0
    assert profile_factor(pts, 15.0) == pytest.approx(1.1)
    assert profile_factor(pts, 30.0) == pytest.approx(1.0)
    assert profile_factor(pts, 99.0) == pytest.approx(0.8)


def test_random_field_is_seeded_smooth_and_unit_variance() -> None:
    values = []
    for seed in range(200):
        f = RandomField(np.random.default_rng(seed), 16, 5.0, 15.0)
        g = RandomField(np.random.default_rng(seed), 16, 5.0, 15.0)
        assert f(3.0, 7.0) == g(3.0, 7.0)  # deterministic per seed
        values.append((f(0.0, 0.0), f(0.5, 0.0), f(50.0, 0.0)))
    v = np.array(values)
    assert np.var(v[:, 0]) == pytest.approx(1.0, abs=0.25)
    # correlation exp(-dx^2 / (2 l^2)): 0.995 at 0.5 m, ~0 at 50 m (10 correlation lengths)
    assert np.corrcoef(v[:, 0], v[:, 1])[0, 1] > 0.95
    assert abs(np.corrcoef(v[:, 0], v[:, 2])[0, 1]) < 0.25


def test_pile_density_and_height_vary_with_the_configured_spread() -> None:
    cfg = PileConfig(
        density_variation_rel=0.05,
        bench_height_variation_rel=0.0,
        density_profile=((0.0, 1.0), (100.0, 1.5)),
    )
    pile = Pile(cfg, GeometryConfig(), np.random.default_rng(7))
    assert pile.bench_height_m(30.0, 0.2) == cfg.bench_height_m
    rel = np.array(
        [
            pile.density_t_m3(x, th) / (cfg.density_t_m3 * profile_factor(cfg.density_profile, x))
            for x in np.linspace(0.0, 100.0, 41)
            for th in np.linspace(-1.0, 1.0, 21)
        ]
    )
    assert 0.02 < rel.std() < 0.08
    assert rel.mean() == pytest.approx(1.0, abs=0.03)
    before = pile.density_t_m3(10.0, 0.0)
    pile.density_factor = 1.3
    assert pile.density_t_m3(10.0, 0.0) == pytest.approx(1.3 * before)


def test_travel_advances_d1_at_each_reversal() -> None:
    geo = GeometryConfig(advance_m=0.5, reversal_speed_deg_s=0.02, initial_travel_m=3.0)
    td = TravelDrive(geo)
    assert td.direction == 0
    assert not td.update(0.01 * DEG)  # below the threshold: nothing
    assert td.direction == 0
    assert not td.update(0.3 * DEG)  # first motion sets the pass direction, no advance
    assert td.direction == 1 and td.travel_m == 3.0
    assert td.cutting_speed_rad_s(0.3 * DEG) == pytest.approx(0.3 * DEG)
    assert td.cutting_speed_rad_s(-0.01 * DEG) == 0.0  # backing off cuts nothing
    assert not td.update(-0.01 * DEG)  # slowing through zero is not yet a reversal
    assert td.update(-0.03 * DEG)
    assert td.direction == -1 and td.travel_m == 3.5 and td.reversals == 1
    assert not td.update(-0.3 * DEG)
    assert td.update(0.3 * DEG)
    assert td.travel_m == 4.0 and td.reversals == 2
