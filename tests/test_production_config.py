"""config/production.yaml: the shipped config with the loop's realtime options on, its CPU
placement matching the systemd units, and how bench.loop --deployed reads both."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest
import yaml

import bench.loop
from bench._face_helper import place
from bench.loop import (
    FACE_UNIT,
    GATEWAY_UNIT,
    PRODUCTION_CONFIG,
    Grid,
    Placement,
    deployed_configs,
    load_deployment,
    observe_placement,
    parse_cpu_list,
    placement_matches,
    run_segment,
    unit_placement,
)
from gateway.config import DEFAULT_CONFIG_PATH, load_config
from gateway.realtime import RealtimeOptions, options_from_config
from gateway.sim.composed import load_sim_config

# What production.yaml may change against reclaimer.yaml (besides dropping sim:).
CHANGED = {
    ("bus", "interface"): "socketcan",
    ("bus", "channel"): "can0",
    ("recording", "directory"): "/var/log/reclaimer-gateway",
    ("loop", "realtime", "sched_fifo_priority"): 60,
    ("loop", "realtime", "cpu_affinity"): [1],
    ("loop", "realtime", "lock_memory"): True,
}


def leaves(node: Any, prefix: tuple[str, ...] = ()) -> dict[tuple[str, ...], Any]:
    if isinstance(node, dict):
        out: dict[tuple[str, ...], Any] = {}
        for k, v in node.items():
            out.update(leaves(v, (*prefix, k)))
        return out
    return {prefix: node}


def test_production_config_passes_the_strict_schema_with_realtime_on() -> None:
    cfg = load_config(PRODUCTION_CONFIG)  # the production schema: no sim:, unknown keys fail
    rt = cfg.loop.realtime
    assert rt.sched_fifo_priority == 60
    assert rt.cpu_affinity == (1,)
    assert rt.lock_memory is True
    assert rt.freeze_gc is False
    assert cfg.loop.switch_interval_s == 0.0005
    assert cfg.dbc_path.is_file()
    assert options_from_config(rt, cfg.loop.switch_interval_s) == RealtimeOptions(
        sched_fifo_priority=60, cpu_affinity=(1,), lock_memory=True, switch_interval_s=0.0005
    )
    # `reclaimer-gateway run` loads through the sim-aware loader: the same file loads there too
    assert load_sim_config(PRODUCTION_CONFIG).loop.realtime == rt


def test_production_config_is_the_shipped_one_but_for_the_listed_keys() -> None:
    shipped = yaml.safe_load(DEFAULT_CONFIG_PATH.read_text(encoding="utf-8"))
    production = yaml.safe_load(PRODUCTION_CONFIG.read_text(encoding="utf-8"))
    assert "sim" in shipped and "sim" not in production
    del shipped["sim"]
    a, b = leaves(shipped), leaves(production)
    assert a.keys() == b.keys()
    differ = {k for k in a if a[k] != b[k]}
    assert differ == set(CHANGED)
    assert {k: b[k] for k in differ} == CHANGED


def test_units_place_the_gateway_on_the_loops_cpu_and_the_face_on_the_others() -> None:
    cfg = load_config(PRODUCTION_CONFIG)
    gateway, face = unit_placement(GATEWAY_UNIT), unit_placement(FACE_UNIT)
    assert gateway.cpus == cfg.loop.realtime.cpu_affinity == (1,)
    assert face.cpus == (0,)
    assert face.nice == 10 and face.policy == "batch"
    # together they cover a 2-CPU machine, without sharing a CPU
    assert gateway.cpus is not None and face.cpus is not None
    assert set(gateway.cpus).isdisjoint(face.cpus)
    assert set(gateway.cpus) | set(face.cpus) == {0, 1}
    # the loop's priority is within what the unit allows
    limit = int(
        next(
            line.split("=", 1)[1]
            for line in GATEWAY_UNIT.read_text(encoding="utf-8").splitlines()
            if line.startswith("LimitRTPRIO=")
        )
    )
    assert cfg.loop.realtime.sched_fifo_priority is not None
    assert 1 <= cfg.loop.realtime.sched_fifo_priority <= limit


def test_bench_deployment_reads_the_production_config_and_the_face_unit() -> None:
    d = load_deployment()
    assert d.options.sched_fifo_priority == 60 and d.options.cpu_affinity == (1,)
    assert d.options.lock_memory and d.options.switch_interval_s == 0.0005
    assert d.face == Placement((0,), 10, "batch")
    assert d.gateway == Placement((1,), 0, "other")
    assert d.feeder_cpus == (1,)  # a thread of the gateway's process in the benchmark
    assert d.face.helper_args() == ["--cpus", "0", "--nice", "10", "--policy", "batch"]


@pytest.mark.parametrize(
    ("text", "cpus"),
    [("1", (1,)), ("0-2", (0, 1, 2)), ("3,1 0", (0, 1, 3)), (" 0-1,4 ", (0, 1, 4))],
)
def test_parse_cpu_list(text: str, cpus: tuple[int, ...]) -> None:
    assert parse_cpu_list(text) == cpus


@pytest.mark.parametrize("text", ["", "a", "2-1", "1-", "-1"])
def test_parse_cpu_list_rejects(text: str) -> None:
    with pytest.raises(ValueError):
        parse_cpu_list(text)


def test_unit_placement_defaults(tmp_path: Path) -> None:
    unit = tmp_path / "x.service"
    unit.write_text("[Unit]\nDescription=x\n[Service]\nExecStart=/bin/true\n", encoding="utf-8")
    assert unit_placement(unit) == Placement(None, 0, "other")


def test_place_sets_affinity_policy_and_nice_of_the_calling_thread() -> None:
    cpu = min(os.sched_getaffinity(0))
    seen: dict[str, object] = {}

    def worker() -> None:
        place({cpu}, 10, "batch")
        seen["cpus"] = os.sched_getaffinity(0)
        seen["policy"] = os.sched_getscheduler(0)
        seen["nice"] = os.getpriority(os.PRIO_PROCESS, 0)

    t = threading.Thread(target=worker)
    t.start()
    t.join()
    assert seen == {"cpus": {cpu}, "policy": os.SCHED_BATCH, "nice": 10}
    assert os.sched_getscheduler(0) == os.SCHED_OTHER  # this thread untouched


def test_observed_placement_of_a_placed_process() -> None:
    cpu = min(os.sched_getaffinity(0))
    code = (
        "import os, sys, time\n"
        "from bench._face_helper import place\n"
        f"place({{{cpu}}}, 10, 'batch')\n"
        "print('up', flush=True)\n"
        "time.sleep(30)\n"
    )
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    proc = subprocess.Popen(
        [sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, env=env
    )
    try:
        assert proc.stdout is not None and proc.stdout.readline().strip() == "up"
        seen = observe_placement(proc.pid)
        assert placement_matches(Placement((cpu,), 10, "batch"), seen) is None
        assert placement_matches(Placement(None, 10, "batch"), seen) is None
        wrong = placement_matches(Placement((cpu,), 0, "other"), seen)
        assert wrong is not None and "nice 10 policy batch" in wrong
    finally:
        proc.kill()
        proc.wait(timeout=10)
    assert "error" in observe_placement(proc.pid)  # gone: no threads to read
    assert placement_matches(Placement(None, 0, "other"), {"threads": {}}) == "no threads observed"


def test_an_option_the_os_refuses_is_recorded_and_withholds_the_deployed_verdict(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A deployed segment whose realtime option fails (CPU 1023 does not exist here) still
    runs, records why, and the deployed report claims nothing."""
    deployment = replace(
        load_deployment(), options=RealtimeOptions(cpu_affinity=(1023,), switch_interval_s=0.0005)
    )
    monkeypatch.setattr(bench.loop, "_DEPLOYMENT", deployment)
    configs = deployed_configs(deployment)[:2]  # the bare loop and the gateway, deployed
    base, gateway = configs
    grid = Grid(time.monotonic_ns(), 20_000_000)
    before = os.sched_getaffinity(0)
    run_segment(base, bench.loop.build_can_load, grid, ticks=3)
    assert os.sched_getaffinity(0) == before  # restored after the segment
    assert base.samples and base.segment_starts == [0]
    assert "cpu_affinity" in base.realtime_failed
    assert base.realtime_applied == {"switch_interval_s": 1}
    gateway.realtime_applied = {"switch_interval_s": 1}

    def paired(a: str, b: str, target: float) -> dict[str, object]:
        return {"a": a, "b": b, "median": 1.0, "met": True, "pairs": 5}

    report = bench.loop._deployed_report(
        deployment, configs, {}, paired, "baseline_time_sleep", {}, None, None, {}
    )
    assert report["claimable"] is False
    assert "cpu_affinity not applied" in str(report["reason"])
    pair = report["gateway_vs_bare"]
    assert isinstance(pair, dict) and pair["met"] is False and pair["median"] == 1.0
    assert "cpu_affinity" in str(pair["reason"])


def test_the_deployed_verdict_stands_when_everything_was_applied() -> None:
    deployment = load_deployment()
    configs = deployed_configs(deployment)[:2]
    for c in configs:
        c.realtime_applied = {"sched_fifo_priority": 5}
        c.extras["feeder_outside_gateway_realtime"] = [1.0] * 5

    def paired(a: str, b: str, target: float) -> dict[str, object]:
        return {"a": a, "b": b, "median": 1.5, "met": True, "pairs": 5}

    fifo = {"fifo_cpu0": {"pid": 7, "threads": {"7": {"policy": "fifo"}}}}
    report = bench.loop._deployed_report(
        deployment, configs, {}, paired, "baseline_time_sleep", {}, None, None, fifo
    )
    assert report["claimable"] is True and "reason" not in report
    assert report["gateway_vs_bare"] == paired("", "", 0) | {
        "a": "baseline_time_sleep_deployed",
        "b": "sut_can_rx_switch_0.5ms_deployed",
    }
    # a SCHED_OTHER witness for the deployed ticks, or a feeder left realtime: no verdict
    other = {"fifo_cpu0": {"pid": 7, "threads": {"7": {"policy": "other"}}}}
    report = bench.loop._deployed_report(
        deployment, configs, {}, paired, "baseline_time_sleep", {}, None, None, other
    )
    assert report["claimable"] is False and "SCHED_FIFO" in str(report["reason"])
    configs[1].extras["feeder_outside_gateway_realtime"] = [1.0, 0.0]
    report = bench.loop._deployed_report(
        deployment, configs, {}, paired, "baseline_time_sleep", {}, None, None, fifo
    )
    assert report["claimable"] is False and "feeder" in str(report["reason"])
