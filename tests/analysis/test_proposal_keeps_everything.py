"""End to end on a short simulated experiment (issue 17, findings 5 and 7): through the
command line a refused proposal writes no ``proposed.yaml`` and exits 2; forced
(:func:`gateway.analysis.run.run` with ``force``) it writes one that keeps every section of the
recorded config, ``sim:`` included."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
import yaml

from gateway.analysis.pipeline import AnalysisOptions
from gateway.analysis.run import run
from gateway.cli.main import main
from gateway.experiment import Excitation, run_sim
from gateway.sim.composed import SimGatewayConfig, load_sim_config, parse_sim_config

# A true plant whose delay differs from the config's (plant.delay_s stays 7.8 s).
SIM_DELAY_S = 8.6
DURATION_S = 70.0  # enough for the delay estimate (60 s), below the data-length rule's 120 s

pytestmark = pytest.mark.timeout(600)


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, SimGatewayConfig]:
    base = load_sim_config()
    data = base.model_dump(mode="json")
    data["sim"]["belt"]["delay_s"] = SIM_DELAY_S
    cfg = parse_sim_config(data, base_dir=base.base_dir)
    rec_dir = tmp_path_factory.mktemp("rec")
    res = run_sim(cfg, Excitation("prbs", 1.5, clock_s=0.2), DURATION_S, rec_dir)
    (mcap,) = sorted(rec_dir.glob("*.mcap"))
    assert res is not None
    return mcap, cfg


def _leaves(d: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(d, dict):
        out: dict[str, Any] = {}
        for k, v in d.items():
            out.update(_leaves(v, f"{prefix}{k}."))
        return out
    return {prefix.rstrip("."): d}


def test_refused_proposal_is_not_written(
    recording: tuple[Path, SimGatewayConfig], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    mcap, _ = recording
    out = tmp_path / "out"
    assert main(["analyze", str(mcap), "--out", str(out)]) == 2
    text = capsys.readouterr()
    assert "REFUSED" in text.out and "proposal refused" in text.err
    assert not (out / "proposed.yaml").exists()
    refused = (out / "refused.diff").read_text()
    assert refused.startswith("# REFUSED")
    assert "plant.arx.a1:" in refused and "in_force" in refused  # the diff and the figures
    doc = json.loads((out / "result.json").read_text())
    assert doc["proposed_config"] is None
    p = doc["proposal"]
    assert p["written"] is False and p["diff"] == "refused.diff"
    assert not p["checks"]["data_length"]["ok"]
    assert p["checks"]["data_length"]["usable_s"] <= DURATION_S + 1.0
    assert any("too little data" in r for r in p["refused_because"])
    assert "Proposal REFUSED" in (out / "report.html").read_text()


def test_forced_proposal_keeps_every_section(
    recording: tuple[Path, SimGatewayConfig], tmp_path: Path
) -> None:
    mcap, cfg = recording
    out = tmp_path / "out"
    outcome = run([mcap], load_sim_config(), out, AnalysisOptions(tune_maxiter=10), force=True)
    assert outcome.exit_code == 0 and not outcome.problems
    proposed = out / "proposed.yaml"
    assert outcome.proposed_path == proposed
    assert "FORCED" in proposed.read_text().splitlines()[1]
    assert (out / "proposed.diff").read_text().count("FORCED") >= 1
    doc = json.loads((out / "result.json").read_text())
    assert doc["proposal"]["written"] and doc["proposal"]["forced"]
    assert any("FORCED" in w for w in doc["files"][0]["warnings"])  # never "warnings: []"
    # demo --config / run --config load it with the simulator composed in: the same plant
    new = load_sim_config(proposed)
    assert new.sim == cfg.sim.model_copy(update={"panel": new.sim.panel})
    assert new.sim.belt.delay_s == SIM_DELAY_S
    # every value of the recorded config is kept, except the ones the diff names
    recorded = _leaves(cfg.model_dump(mode="json"))
    kept = _leaves(new.model_dump(mode="json"))
    assert set(kept) == set(recorded)
    # (the experiment itself sets the simulated panel: sim.panel is what it recorded)
    changed = {k for k in recorded if recorded[k] != kept[k] and not k.startswith("sim.panel.")}
    named = {line.split(":")[0] for line in doc["config_diff"]}
    assert changed <= named | {"dbc.path", "recording.directory"}
    assert changed & {"plant.arx.a1", "plant.delay_s"}
    assert new.controller.design_delay_mismatch_s >= cfg.controller.design_delay_mismatch_s
    # and it is the proposal check-config accepts
    assert main(["check-config", str(proposed)]) == 0
    assert yaml.safe_load(proposed.read_text())["sim"]["belt"]["delay_s"] == SIM_DELAY_S
