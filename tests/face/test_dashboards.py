"""The monitoring files under config/grafana and config/prometheus: the alert rules have the
Prometheus rule-file structure and parse as PromQL (promql-parser), the dashboard's and the
provisioning's shape, and every metric they name is in a live /metrics scrape of the face
while the gateway and the simulated plant run."""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import json
import re
import shutil
import subprocess
from pathlib import Path
from typing import Any

import can
import promql_parser
import pytest
import yaml

from gateway.can_errors import CAN_ERR_CNT, ErrorState, error_frame
from gateway.face.model import SOURCE_MESSAGES
from gateway.safety import State, TripCode
from gateway.sim.composed import SimGatewayConfig, load_sim_config
from tests.face.conftest import paced_plant, running_face, wait_for
from tests.face.test_metrics_restart import scrape

ROOT = Path(__file__).resolve().parents[2]
PROMETHEUS = ROOT / "config" / "prometheus"
GRAFANA = ROOT / "config" / "grafana"
RULES = PROMETHEUS / "reclaimer-alerts.yml"
DASHBOARD = GRAFANA / "dashboards" / "reclaimer-gateway.json"

RULE_KEYS = {"alert", "expr", "for", "keep_firing_for", "labels", "annotations"}
"""The keys of an alerting rule in a Prometheus rule file."""

GRAFANA_INTERVALS = {"$__rate_interval": "5m", "$__interval": "1m", "$__range": "1h"}
"""Grafana's built-in range variables, replaced by a duration before the PromQL is parsed."""

_channels = itertools.count()


def alert_rules() -> list[dict[str, Any]]:
    data = yaml.safe_load(RULES.read_text(encoding="utf-8"))
    return [rule for group in data["groups"] for rule in group["rules"]]


def dashboard() -> dict[str, Any]:
    data: dict[str, Any] = json.loads(DASHBOARD.read_text(encoding="utf-8"))
    return data


def metric_names(expr: str) -> set[str]:
    """The metric names of every vector selector in a PromQL expression (promql-parser)."""
    names: set[str] = set()

    def visit(node: Any) -> bool:
        if isinstance(node, promql_parser.VectorSelector):
            assert node.name, f"a selector without a metric name in {expr!r}"
            names.add(node.name)
        return True

    promql_parser.walk(promql_parser.parse(expr), visit)
    return names


def grafana_exprs(dash: dict[str, Any]) -> list[str]:
    """Every PromQL expression of the dashboard (panel targets, rows' panels, and the
    selector inside a ``label_values(selector, label)`` variable query), as Prometheus
    gets it."""
    exprs: list[str] = []

    def panels(items: list[dict[str, Any]]) -> None:
        for p in items:
            panels(p.get("panels", []))
            exprs.extend(t["expr"] for t in p.get("targets", []))

    panels(dash["panels"])
    for var in dash["templating"]["list"]:
        if var["type"] == "query":
            query = var["query"]["query"] if isinstance(var["query"], dict) else var["query"]
            m = re.fullmatch(r"label_values\((.+),\s*(\w+)\)", query)
            assert m, f"variable {var['name']}: not a label_values() query"
            exprs.append(m.group(1))
    out = []
    for e in exprs:
        for var, duration in GRAFANA_INTERVALS.items():
            e = e.replace(var, duration)
        out.append(e)
    return out


def referenced_metrics() -> set[str]:
    names: set[str] = set()
    for rule in alert_rules():
        names |= metric_names(rule["expr"])
    for expr in grafana_exprs(dashboard()):
        names |= metric_names(expr)
    return names


# -- the files on their own -------------------------------------------------------------------


def test_alert_rules_have_the_rule_file_structure() -> None:
    data = yaml.safe_load(RULES.read_text(encoding="utf-8"))
    assert set(data) == {"groups"}
    assert data["groups"] and len({g["name"] for g in data["groups"]}) == len(data["groups"])
    names: list[str] = []
    for group in data["groups"]:
        assert set(group) <= {"name", "interval", "rules", "limit"}, group["name"]
        assert group["rules"]
        for rule in group["rules"]:
            assert set(rule) <= RULE_KEYS and {"alert", "expr", "for"} <= set(rule), rule
            assert re.fullmatch(r"[A-Z][A-Za-z0-9]+", rule["alert"]), rule["alert"]
            names.append(rule["alert"])
            assert isinstance(rule["expr"], str)
            promql_parser.parse(rule["expr"])  # raises on invalid PromQL
            if rule["for"] != "0s":  # 0s (fire at once) is valid; parse_duration wants > 0
                promql_parser.parse_duration(rule["for"])  # raises on an invalid duration
            assert rule["labels"]["severity"] in ("critical", "warning"), rule["alert"]
            assert all(isinstance(v, str) for v in rule["labels"].values())
            assert rule["annotations"]["summary"] and rule["annotations"]["description"]
    assert len(set(names)) == len(names), "alert names repeat"
    by_metric = {rule["alert"]: metric_names(rule["expr"]) for rule in alert_rules()}

    def alerted(metric: str) -> bool:
        return any(metric in m for m in by_metric.values())

    # The alerts the face must raise: a trip, a stale device, kernel drops, bus-off, and a
    # recording failure.
    assert alerted("reclaimer_gateway_state_info") and alerted("reclaimer_gateway_trips_total")
    assert alerted("reclaimer_face_source_up")
    assert alerted("reclaimer_gateway_rx_drops_total")
    assert alerted("reclaimer_bus_controller_state")
    assert alerted("reclaimer_gateway_recorder_degraded")
    assert alerted("reclaimer_gateway_recorder_drops_total")
    # The state names the trip alert matches are the gateway's own.
    trip = next(r for r in alert_rules() if r["alert"] == "ReclaimerGatewayTripped")
    m = re.search(r'name=~"([A-Z_|]+)"', trip["expr"])
    assert m and set(m.group(1).split("|")) == {State.TRIPPED.name, State.ESTOP.name}
    bus_off = next(r for r in alert_rules() if r["alert"] == "ReclaimerCanBusOff")
    assert f">= {int(ErrorState.BUS_OFF)}" in bus_off["expr"]


def test_prometheus_config_scrapes_the_face_and_loads_the_rules() -> None:
    data = yaml.safe_load((PROMETHEUS / "prometheus.yml").read_text(encoding="utf-8"))
    for rule_file in data["rule_files"]:
        assert (PROMETHEUS / rule_file).is_file(), rule_file
    jobs = {j["job_name"]: j for j in data["scrape_configs"]}
    face = jobs["reclaimer-face"]
    assert face.get("metrics_path", "/metrics") == "/metrics"
    shipped = load_sim_config().face
    targets = [t for sc in face["static_configs"] for t in sc["targets"]]
    assert f"{shipped.bind_address}:{shipped.prometheus.port}" in targets
    promql_parser.parse_duration(data["global"]["scrape_interval"])


def test_grafana_provisioning_and_dashboard() -> None:
    ds = yaml.safe_load(
        (GRAFANA / "provisioning" / "datasources" / "reclaimer.yaml").read_text(encoding="utf-8")
    )
    assert ds["apiVersion"] == 1
    assert [d["type"] for d in ds["datasources"]] == ["prometheus"]
    prov = yaml.safe_load(
        (GRAFANA / "provisioning" / "dashboards" / "reclaimer.yaml").read_text(encoding="utf-8")
    )
    assert prov["apiVersion"] == 1
    (provider,) = prov["providers"]
    assert provider["type"] == "file"
    # The provider's path is the installed tree's copy of this repository's dashboards folder.
    path = Path(provider["options"]["path"])
    assert path.parts[-3:] == DASHBOARD.parent.relative_to(ROOT).parts
    dash = dashboard()
    assert dash["uid"] and dash["title"] and dash["schemaVersion"] >= 36
    ids = []

    def walk(items: list[dict[str, Any]]) -> None:
        for p in items:
            ids.append(p["id"])
            walk(p.get("panels", []))
            for t in p.get("targets", []):
                assert t["refId"] and t["expr"], p["title"]
            assert {"x", "y", "w", "h"} <= set(p["gridPos"]), p["title"]

    walk(dash["panels"])
    assert len(set(ids)) == len(ids), "panel ids repeat"
    for expr in grafana_exprs(dash):
        promql_parser.parse(expr)  # raises on invalid PromQL
    # Enumerations are shown by their names, the gateway's own.
    panels = {p["title"]: p for p in dash["panels"]}
    for title, enum in (
        ("Gateway state", State),
        ("Trip code", TripCode),
        ("Controller state", ErrorState),
    ):
        (mapping,) = panels[title]["fieldConfig"]["defaults"]["mappings"]
        assert {k: v["text"] for k, v in mapping["options"].items()} == {
            str(int(m)): m.name for m in enum
        }


@pytest.mark.skipif(shutil.which("promtool") is None, reason="promtool (Prometheus) not installed")
def test_promtool_accepts_the_rules_and_the_config_and_the_alerts_fire() -> None:
    """promtool's own checks, and its unit tests of the alerts (reclaimer-alerts.test.yml:
    each alert fires on its cause after its ``for``, none on a healthy gateway)."""
    for args in (
        ["check", "rules", str(RULES)],
        ["check", "config", "prometheus.yml"],
        ["test", "rules", "reclaimer-alerts.test.yml"],
    ):
        out = subprocess.run(
            ["promtool", *args],
            cwd=PROMETHEUS,
            capture_output=True,
            text=True,
            timeout=60,
            check=False,
        )
        assert out.returncode == 0, out.stdout + out.stderr


# -- against the running face -----------------------------------------------------------------


def test_every_metric_the_dashboard_and_the_alerts_use_is_served(
    face_cfg: SimGatewayConfig,
) -> None:
    wanted = referenced_metrics()
    assert len(wanted) > 30
    chan = f"face-dash-{next(_channels)}"
    sources = set(SOURCE_MESSAGES)

    async def scenario() -> set[str]:
        async with running_face(face_cfg, chan) as (face, spy):
            port = face.ports.metrics
            assert port is not None
            sender = can.Bus(interface="virtual", channel=chan, ignore_config=True)
            try:
                with paced_plant(face_cfg, chan) as plant:

                    async def all_up() -> bool:
                        m = await asyncio.to_thread(scrape, port)
                        up = m.get("reclaimer_face_source_up", {})
                        return {dict(k)["source"] for k, v in up.items() if v == 1.0} >= sources

                    await wait_for(all_up, timeout_s=20.0)
                    # An error frame carrying the error counters (TEC 10, REC 3: still
                    # error-active), as the controller reports one; the face shows TEC/REC.
                    sender.send(error_frame(CAN_ERR_CNT, bytes([0, 0, 0, 0, 0, 0, 10, 3])))
                    served: set[str] = set()

                    async def all_served() -> bool:
                        m = await asyncio.to_thread(scrape, port)
                        served.clear()
                        served.update(name for name, samples in m.items() if samples)
                        return wanted <= served

                    with contextlib.suppress(AssertionError):  # reported below, by name
                        await wait_for(all_served, timeout_s=10.0, step_s=0.5)
                    plant.stop()
            finally:
                sender.shutdown()
            assert spy.calls == 0
            return served

    served = asyncio.run(scenario())
    missing = wanted - served
    assert not missing, f"named in the dashboard or the alerts, not served: {missing}"
