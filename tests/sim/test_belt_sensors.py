"""Belt transport delay and spreading, load cell and encoder models."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from gateway.sim.belt import Belt
from gateway.sim.config import BeltConfig, EncoderConfig, LoadCellConfig, SimConfig
from gateway.sim.faults import DensityStep, FaultSchedule
from gateway.sim.hydraulics import DEG
from gateway.sim.plant import SimulatedReclaimer
from gateway.sim.sensors import Encoder, LoadCell

LC_PERIOD_S = 0.05  # load-cell TPDO at 20 Hz


def test_belt_delays_by_the_configured_delay_with_interpolation() -> None:
    h = 1e-3
    belt = Belt(BeltConfig(delay_s=2.0005, spreading_time_constant_s=0.0), h)
    out = [belt.push(100.0 if k >= 1000 else 0.0) for k in range(4000)]
    # the step entered at step 1000 leaves at step 1000 + 2000.5: half at 3000, full at 3001
    assert out[2999] == 0.0
    assert out[3000] == pytest.approx(50.0)
    assert out[3001] == 100.0
    belt.delay_s = 5.0
    assert belt.delay_s == pytest.approx(5.0)
    with pytest.raises(ValueError):
        belt.delay_s = 31.0


def test_belt_spreading_is_a_first_order_lag() -> None:
    h, tau = 1e-3, 0.5
    belt = Belt(BeltConfig(delay_s=1.0, spreading_time_constant_s=tau), h)
    out = [belt.push(100.0) for _ in range(round((1.0 + tau) / h))]
    assert out[round(1.0 / h) - 1] == 0.0
    assert out[-1] == pytest.approx(100.0 * (1.0 - math.exp(-1.0)), rel=2e-3)


def test_load_cell_quantises_saturates_and_adds_noise() -> None:
    rng = np.random.default_rng(0)
    lc = LoadCell(
        LoadCellConfig(
            filter_time_constant_s=0.0, noise_std_t_h=0.0, quantum_t_h=5.0, range_max_t_h=3000.0
        ),
        1e-3,
        belt_speed_m_s=4.0,
    )
    lc.advance(1234.0)
    s = lc.sample(1.0, rng)
    assert s.mass_flow_t_h == 1235.0 and not s.overload
    assert s.belt_load_kg_m == pytest.approx(1235.0 / 3.6 / 4.0)
    lc.advance(5000.0)
    s = lc.sample(1.0, rng)
    assert s.mass_flow_t_h == 3000.0 and s.overload
    noisy = LoadCell(
        LoadCellConfig(filter_time_constant_s=0.0, noise_std_t_h=20.0, quantum_t_h=0.0), 1e-3, 4.0
    )
    noisy.advance(2000.0)
    values = np.array([noisy.sample(0.0, rng).mass_flow_t_h for _ in range(4000)])
    assert values.mean() == pytest.approx(2000.0, abs=2.0)
    assert values.std() == pytest.approx(20.0, rel=0.05)


def test_load_cell_transmitter_filter_time_constant() -> None:
    lc = LoadCell(LoadCellConfig(filter_time_constant_s=0.2), 1e-3, 4.0)
    for _ in range(200):
        lc.advance(1000.0)
    assert lc.filtered_t_h == pytest.approx(1000.0 * (1.0 - math.exp(-1.0)), rel=1e-6)


def test_encoder_quantises_position_and_speed() -> None:
    enc = Encoder(EncoderConfig(counts_per_turn=1 << 18))
    count = 360.0 / (1 << 18)
    s = enc.sample(0.0, 45.00051 * DEG, 0.3712 * DEG)
    assert s.position_counts == round(45.00051 / count)
    assert s.angle_deg == pytest.approx(45.00051, abs=count / 2)
    assert s.speed_deg_s == pytest.approx(0.3712, abs=count / 2)
    assert s.speed_counts_s * count == s.speed_deg_s
    neg = enc.sample(0.0, -10.0 * DEG, -0.2 * DEG)
    assert neg.angle_deg == pytest.approx(-10.0, abs=count / 2) and neg.speed_counts_s < 0


def _delay_plant(delay_s: float, lags: bool) -> tuple[SimulatedReclaimer, float]:
    """A steadily slewing plant with a density step at t0 near theta = 0 (delta stationary)."""
    overrides: dict[str, Any] = {
        "geometry": {"initial_angle_deg": -9.0},
        "pile": {"density_variation_rel": 0.0, "bench_height_variation_rel": 0.0},
        "belt": {"delay_s": delay_s},
        "loadcell": {"noise_std_t_h": 0.0, "quantum_t_h": 0.0},
    }
    if not lags:
        overrides["belt"]["spreading_time_constant_s"] = 0.0
        overrides["loadcell"]["filter_time_constant_s"] = 0.0
    t0 = 25.0
    plant = SimulatedReclaimer(
        SimConfig.model_validate(overrides), FaultSchedule([DensityStep(at_s=t0, factor=1.5)])
    )
    return plant, t0


def _sample_load_cell(
    plant: SimulatedReclaimer, until_s: float, t0: float
) -> tuple[np.ndarray, np.ndarray]:
    """Load-cell samples at 20 Hz (constant 2.2 mA); asserts theta ~ 0 when the step is cut."""
    times, values = [], []
    k = 0
    while k * LC_PERIOD_S <= until_s:
        plant.command_valve(True, False, 2.2)
        plant.advance_to(k * LC_PERIOD_S)
        if abs(plant.t_s - t0) < 1e-9:
            assert abs(plant.state.theta_deg) < 3.0  # cut where delta(theta) is flat
        s = plant.read_loadcell()
        assert s is not None
        times.append(plant.t_s)
        values.append(s.mass_flow_t_h)
        k += 1
    return np.array(times), np.array(values)


@pytest.mark.parametrize("delay_s", [7.8, 5.0, 9.37])
def test_cut_rate_step_reaches_the_load_cell_after_the_delay(delay_s: float) -> None:
    plant, t0 = _delay_plant(delay_s, lags=False)
    times, values = _sample_load_cell(plant, t0 + delay_s + 3.0, t0)
    before = values[(times > t0 + delay_s - 3.0) & (times < t0 + delay_s - 0.5)].mean()
    after = values[times > t0 + delay_s + 1.0].mean()
    assert after == pytest.approx(1.5 * before, rel=0.01)
    # the density step acts from the physics step starting at t0: the first material of the
    # new density is cut at t0 + h and must show in the first load-cell sample after
    # t0 + h + delay
    t_cut = t0 + plant.step_s
    late = times > t0 + delay_s - 3.0  # (the first material reached the scale at ~delay_s)
    arrived = times[late][np.argmax(values[late] > 0.5 * (before + after))]
    assert 0.0 <= arrived - (t_cut + delay_s) <= LC_PERIOD_S


def test_delayed_step_centroid_includes_spreading_and_transmitter_lags() -> None:
    """With the lags on, the step's centroid is at delay + tau_spread + tau_filter."""
    delay_s = 7.8
    plant, t0 = _delay_plant(delay_s, lags=True)
    cfg = plant.cfg
    times, values = _sample_load_cell(plant, t0 + delay_s + 6.0, t0)
    before = values[(times > t0 + 2.0) & (times <= t0 + delay_s)].mean()
    after = values[times > t0 + delay_s + 5.0].mean()
    rel = (values - before) / (after - before)
    window = times >= t0 + delay_s - 1.0
    centroid = t0 + delay_s - 1.0 + np.trapezoid(1.0 - rel[window], times[window])
    expected = (
        t0
        + plant.step_s
        + delay_s
        + cfg.belt.spreading_time_constant_s
        + cfg.loadcell.filter_time_constant_s
    )
    assert centroid == pytest.approx(expected, abs=LC_PERIOD_S)


def test_belt_speed_step_moves_the_delay_and_scales_the_rate_at_the_scale() -> None:
    """A belt slowed to 0.8x at t = 1 s: material cut after it arrives length / (0.8 v)
    later; material already on the belt arrives later too, and passes the scale at 0.8 of
    the speed it was loaded at (same load per metre, so 0.8x the rate)."""
    h, delay = 1e-3, 4.0
    cfg = BeltConfig(
        delay_s=delay,
        spreading_time_constant_s=0.0,
        speed_profile=((1.0, 1.0), (1.0, 0.8)),
    )
    belt = Belt(cfg, h)
    assert belt.length_m == pytest.approx(delay * cfg.belt_speed_m_s)
    # Cut 100 t/h from 0.5 s on (before the step) and 200 t/h from 2 s on (after it).
    out = []
    for k in range(1, 12001):
        t = k * h
        out.append(belt.push(200.0 if t >= 2.0 else 100.0 if t >= 0.5 else 0.0))
    assert belt.speed_m_s == pytest.approx(0.8 * cfg.belt_speed_m_s)
    t_out = np.arange(1, 12001) * h
    # The first material (cut at 0.5 s) has travelled 0.5 s at v and then 0.8 v: it arrives
    # when 0.5 v + 0.8 v (t - 1) = 4 v, t = 1 + 3.5/0.8 = 5.375 s, at 0.8 x 100 t/h.
    first = t_out[np.argmax(np.asarray(out) > 1.0)]
    assert first == pytest.approx(1.0 + 3.5 / 0.8, abs=2 * h)
    assert out[round(6.0 / h) - 1] == pytest.approx(80.0)
    # Material cut at 2 s (after the step, at 0.8 v) arrives length / (0.8 v) = 5 s later,
    # loaded and unloaded at the same speed: the cut rate itself.
    second = t_out[np.argmax(np.asarray(out) > 150.0)]
    assert second == pytest.approx(2.0 + delay / 0.8, abs=2 * h)
    assert out[-1] == pytest.approx(200.0)


def test_belt_mass_is_conserved_through_a_speed_drift() -> None:
    """Whatever the speed does, every tonne cut reaches the scale once."""
    h = 1e-3
    cfg = BeltConfig(
        delay_s=3.0, spreading_time_constant_s=0.0, speed_drift_rel=0.25, speed_drift_period_s=7.0
    )
    belt = Belt(cfg, h)
    n_cut, n = round(5.0 / h), round(20.0 / h)
    delivered = sum(belt.push(360.0 if k < n_cut else 0.0) for k in range(n)) * h
    assert delivered == pytest.approx(360.0 * 5.0, rel=2e-3)


def test_belt_speed_schedule_is_validated() -> None:
    with pytest.raises(ValueError, match="slowest belt"):
        BeltConfig(delay_s=10.0, max_delay_s=12.0, speed_profile=((0.0, 0.5),))
    with pytest.raises(ValueError, match="must not decrease"):
        BeltConfig(speed_profile=((5.0, 1.0), (4.0, 1.0)))


def test_load_cell_reports_the_belt_speed_it_integrates_with() -> None:
    cfg = SimConfig.model_validate(
        {"belt": {"speed_profile": [[0.0, 1.0], [0.5, 1.0], [0.5, 0.75]]}}
    )
    plant = SimulatedReclaimer(cfg)
    plant.advance_to(0.4)
    s0 = plant.read_loadcell()
    plant.advance_to(0.6)
    s1 = plant.read_loadcell()
    assert s0 is not None and s1 is not None
    assert s0.belt_speed_m_s == pytest.approx(cfg.belt.belt_speed_m_s)
    assert s1.belt_speed_m_s == pytest.approx(0.75 * cfg.belt.belt_speed_m_s)
    assert plant.state.belt_speed_m_s == pytest.approx(0.75 * cfg.belt.belt_speed_m_s)
