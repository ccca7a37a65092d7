"""The delay and gain estimates through a slew reversal on the simulated reclaimer.

At a reversal the boom stops against the cutting force faster than the linear model decays
and the wheel leaves and re-enters the face: the prediction error there is a shape error, not
a delay or gain error, and must teach neither (``SmithInputs.free_slew``).
"""

from __future__ import annotations

import pytest

from drivers.plc import PlcMode
from gateway.cosim import cosim
from gateway.daemon import Gateway, TickReport
from gateway.demo import AUTO_AT_S, demo_config
from gateway.sim.composed import load_sim_config, parse_sim_config


@pytest.mark.parametrize("delay_factor", [1.0, 0.85])
def test_a_reversal_does_not_move_the_belt_length_of_a_right_config(delay_factor: float) -> None:
    """The config knows the plant's belt (the shipped one; and a shorter belt on both sides):
    from the start near an arc end through the first reversal and back into free slew, the
    trimmed belt length stays within 1 % of the truth (before: 22-26 % off after the reversal,
    and the hold oscillated)."""
    base = load_sim_config()
    data = base.model_dump(mode="json")
    data["sim"]["belt"]["delay_s"] *= delay_factor
    data["plant"]["delay_s"] *= delay_factor
    cfg = demo_config(parse_sim_config(data, base_dir=base.base_dir), 240.0)
    true_length_m = cfg.sim.belt.delay_s * cfg.sim.belt.belt_speed_m_s
    lengths: list[float] = []
    phases: list[str] = []
    holder: dict[str, Gateway] = {}

    def on_tick(r: TickReport) -> None:
        gw = holder.get("gw")
        if gw is not None and gw.control_state is not None and r.time_s > AUTO_AT_S:
            est = gw.control_state.smith.belt_length_estimate_m
            if est is not None:
                lengths.append(est)
                phases.append(r.phase)

    with cosim(cfg, on_tick=on_tick) as cs:
        holder["gw"] = cs.gateway
        cs.clock.at(AUTO_AT_S, lambda: cs.panel.set_mode(PlcMode.AUTO))
        cs.run_for(110.0)
        assert cs.plant.state.reversals >= 1
    assert "HOLD" in phases and phases[-1] == "SLEW"
    worst = max(abs(x - true_length_m) for x in lengths)
    assert worst <= 0.01 * true_length_m, f"belt length off by {worst:.2f} m"
