"""``experiment --sim`` is one continuous gateway loop (issue 17, finding 6).

It used to run the loop in 5 s chunks, and each chunk's end safe-stopped the gateway: the valve
was disabled every 5 s (MANUAL -> STANDBY -> MANUAL) while the excitation went on. Pinned here
through :func:`gateway.experiment.run_sim` and the recording it writes: from the entry into
MANUAL to the end of the run the valve reports enabled, the gateway stays in MANUAL, and its
one safe stop comes after the last tick.
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from gateway.experiment import (
    EXPERIMENT_TOPIC,
    OPERATOR_CHECK_S,
    Excitation,
    ExperimentResult,
    run_sim,
)
from gateway.recording.reader import RecordingReader
from gateway.sim.composed import SimGatewayConfig, load_sim_config, parse_sim_config

DURATION_S = 60.0
"""Excitation wanted, s: twelve of the old 5 s chunks."""

TOPICS = ("/gateway/events", "/gateway/control", "/devices/valve", EXPERIMENT_TOPIC)


@dataclass
class Run:
    cfg: SimGatewayConfig
    result: ExperimentResult
    progress: list[float]
    records: dict[str, list[dict[str, Any]]]

    def transitions(self) -> list[dict[str, Any]]:
        return [e for e in self.records["/gateway/events"] if e["kind"] == "transition"]

    def manual_since_s(self) -> float:
        """The first entry into MANUAL, s."""
        return min(float(e["time_s"]) for e in self.transitions() if e["to_state"] == "MANUAL")

    def end_s(self) -> float:
        """The last transition out of MANUAL (the run's safe stop), s."""
        return max(float(e["time_s"]) for e in self.transitions() if e["from_state"] == "MANUAL")


def _read(path: Path) -> dict[str, list[dict[str, Any]]]:
    out: dict[str, list[dict[str, Any]]] = {t: [] for t in TOPICS}
    for ch, _m, value in RecordingReader(path).decoded(TOPICS):
        out[ch.topic].append(value)
    out["/devices/valve"].sort(key=lambda r: r["timestamp_s"])
    for topic in ("/gateway/events", "/gateway/control", EXPERIMENT_TOPIC):
        out[topic].sort(key=lambda r: r["time_s"])
    return out


def _experiment(cfg: SimGatewayConfig, out: Path, excitation: Excitation) -> Run:
    progress: list[float] = []
    res = run_sim(cfg, excitation, DURATION_S, out, progress=progress.append, seed=3)
    assert len(res.files) == 1
    return Run(cfg, res, progress, _read(res.files[0]))


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> Run:
    return _experiment(
        load_sim_config(), tmp_path_factory.mktemp("rec"), Excitation("prbs", 1.5, clock_s=0.4)
    )


def test_the_result_reports_the_whole_excitation(run: Run) -> None:
    res = run.result
    assert res.reason == "duration reached"
    assert res.excited_s == pytest.approx(DURATION_S, abs=0.05)
    assert res.segments == 1 and res.trips == 0
    # the progress checks ran inside the one loop, on the simulated clock
    assert len(run.progress) >= DURATION_S / OPERATOR_CHECK_S
    assert run.progress == sorted(run.progress) and run.progress[-1] == 1.0
    (start, end) = run.records[EXPERIMENT_TOPIC]
    assert start["active"] and not end["active"] and end["reason"] == "duration reached"
    assert end["time_s"] - start["time_s"] == pytest.approx(DURATION_S, abs=0.05)


def test_one_entry_into_manual_and_one_safe_stop_after_the_last_tick(run: Run) -> None:
    transitions = run.transitions()
    into_manual = [e for e in transitions if e["to_state"] == "MANUAL"]
    out_of_manual = [e for e in transitions if e["from_state"] == "MANUAL"]
    assert len(into_manual) == 1
    (stop,) = out_of_manual
    assert stop["to_state"] == "STANDBY" and "gateway stopping" in stop["detail"]
    # the safe stop is the end of the run: after the last tick and the excitation's end
    assert stop["time_s"] >= run.records["/gateway/control"][-1]["time_s"]
    assert stop["time_s"] >= run.records[EXPERIMENT_TOPIC][-1]["time_s"]
    assert stop is transitions[-1]
    assert not [e for e in run.records["/gateway/events"] if e["kind"] == "trip"]


def test_the_control_state_stays_manual_and_the_valve_applies_its_command(run: Run) -> None:
    since = run.manual_since_s()
    after = [r for r in run.records["/gateway/control"] if r["time_s"] >= since]
    # the excitation ran inside this stretch
    assert after[-1]["time_s"] >= run.records[EXPERIMENT_TOPIC][-1]["time_s"]
    assert {r["state"] for r in after} == {"MANUAL"}
    assert all(r["enable"] for r in after)
    # each tick's command is what the valve reports applied at its next status (the old
    # chunked run: disabled at 0 mA there while /gateway/control showed 3.5 mA)
    valve = run.records["/devices/valve"]
    valve_t = [v["timestamp_s"] for v in valve]
    tolerance_ma = 0.01 * run.cfg.controller.current_limit_ma
    mismatched = []
    for r in after[:-1]:
        v = valve[bisect.bisect_right(valve_t, r["time_s"] + 1e-6)]
        if not v["enabled"] or abs(v["current_ma"] - r["command_ma"]) > tolerance_ma:
            mismatched.append((r["time_s"], r["command_ma"], v["enabled"], v["current_ma"]))
    assert mismatched == []


def test_the_valve_reports_enabled_from_manual_to_the_end(run: Run) -> None:
    since, end = run.manual_since_s(), run.end_s()
    period_s = 1.0 / run.cfg.sim.devices.valve_status_rate_hz
    inside = [v for v in run.records["/devices/valve"] if since < v["timestamp_s"] <= end]
    assert inside[-1]["timestamp_s"] > end - 2 * period_s
    first = next(i for i, v in enumerate(inside) if v["enabled"])
    # enabled within two status periods of the entry into MANUAL, and never disabled after
    assert inside[first]["timestamp_s"] <= since + 2 * period_s
    disabled = [v["timestamp_s"] for v in inside[first:] if not v["enabled"]]
    assert disabled == []
    # the applied current follows the excitation (the valve was not held at null)
    seg_start, seg_end = (m["time_s"] for m in run.records[EXPERIMENT_TOPIC])
    applied = [v["current_ma"] for v in inside if seg_start <= v["timestamp_s"] <= seg_end]
    assert max(applied) - min(applied) > 2.0


def test_a_trip_ends_the_run_within_one_check(tmp_path: Path) -> None:
    """A trip inside the run stops the loop at the next check on the simulated clock."""
    base = load_sim_config()
    data = base.model_dump(mode="json")
    # a following tolerance no real slew meets: MOTION_FOLLOWING trips soon after MANUAL
    data["safety"]["motion_following_deg_s"] = 0.001
    data["safety"]["motion_following_rel"] = 0.0
    cfg = parse_sim_config(data, base_dir=base.base_dir)
    run = _experiment(cfg, tmp_path, Excitation("prbs", 1.5))
    assert run.result.reason == "gateway TRIPPED" and run.result.trips == 1
    assert run.result.excited_s < DURATION_S
    (trip,) = [e for e in run.records["/gateway/events"] if e["kind"] == "trip"]
    last_tick_s = run.records["/gateway/control"][-1]["time_s"]
    assert trip["time_s"] <= last_tick_s <= trip["time_s"] + OPERATOR_CHECK_S
    # tripped is not a commanding state: the safe stop adds no transition
    assert [e["to_state"] for e in run.transitions()] == ["STANDBY", "MANUAL"]
