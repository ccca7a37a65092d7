"""The ``sim:`` configuration section (gateway.sim.config.SimConfig)."""

from __future__ import annotations

import annotated_types
import pytest
from pydantic import BaseModel, ValidationError

from gateway.errors import ConfigError
from gateway.sim.composed import SimGatewayConfig, parse_sim_config
from gateway.sim.config import SimConfig


def sections(model: type[BaseModel]) -> list[type[BaseModel]]:
    out = [model]
    for f in model.model_fields.values():
        ann = f.annotation
        if isinstance(ann, type) and issubclass(ann, BaseModel):
            out.extend(sections(ann))
    return out


def test_every_field_has_a_description_and_numeric_bounds() -> None:
    for section in sections(SimConfig):
        assert section.model_config.get("extra") == "forbid", section.__name__
        assert section.model_config.get("frozen") is True, section.__name__
        for name, f in section.model_fields.items():
            assert f.description, f"{section.__name__}.{name} has no description"
            if f.annotation in (int, float):
                lower = any(
                    isinstance(m, annotated_types.Ge | annotated_types.Gt) for m in f.metadata
                )
                upper = any(
                    isinstance(m, annotated_types.Le | annotated_types.Lt) for m in f.metadata
                )
                assert lower and upper, f"{section.__name__}.{name} lacks bounds"


def test_defaults_are_the_simulated_reclaimer_and_mounted_in_the_gateway_config() -> None:
    cfg = SimGatewayConfig()
    assert isinstance(cfg.sim, SimConfig)
    assert cfg.sim == SimConfig()
    # the true plant defaults to the nominal one
    assert cfg.sim.belt.delay_s == cfg.plant.delay_s
    assert cfg.sim.geometry.boom_length_m == cfg.plant.boom_length_m
    assert cfg.sim.geometry.advance_m == cfg.plant.advance_m
    assert cfg.sim.geometry.arc_min_deg == cfg.plant.arc_min_deg
    assert cfg.sim.geometry.arc_max_deg == cfg.plant.arc_max_deg
    assert cfg.sim.pile.density_t_m3 == cfg.plant.density_t_m3
    assert cfg.sim.pile.bench_height_m == cfg.plant.bench_height_m
    assert cfg.sim.encoder.counts_per_turn == cfg.plant.encoder_counts_per_turn
    assert cfg.sim.physics_step_s <= 0.1 / cfg.sim.devices.encoder_rate_hz


def test_yaml_section_parses_and_rejects_problems() -> None:
    cfg = parse_sim_config({"sim": {"seed": 7, "belt": {"delay_s": 9.0}}})
    assert cfg.sim.seed == 7 and cfg.sim.belt.delay_s == 9.0
    with pytest.raises(ConfigError) as e:
        parse_sim_config({"sim": {"belt": {"delay_s": 40.0, "max_delay_s": 30.0}, "whatever": 1}})
    text = "\n".join(e.value.problems)
    assert "sim.whatever: unknown key" in text
    assert "sim.belt.delay_s" in text


@pytest.mark.parametrize(
    "bad",
    [
        {"physics_step_s": 0.002},
        {"devices": {"encoder_rate_hz": 200.0}},  # 1 ms is then not 10x faster
        {"geometry": {"arc_min_deg": 10.0, "arc_max_deg": 15.0}},
        {"geometry": {"initial_angle_deg": 70.0}},
        {"pile": {"density_profile": [[10.0, 1.0], [5.0, 1.1]]}},
        {"panel": {"setpoint_schedule": [[10.0, 100.0], [5.0, 200.0]]}},
        {"hydraulics": {"supply_pressure_pa": 1.0e9}},
        {"valve_amp": {"current_limit_ma": 0.0}},
    ],
)
def test_bad_values_are_rejected(bad: dict[str, object]) -> None:
    with pytest.raises(ValidationError):
        SimConfig.model_validate(bad)
