"""End to end on the simulator: ``experiment --sim`` then ``analyze`` on its recording."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from gateway.analysis import arx, inputs
from gateway.analysis.pipeline import identification_mask
from gateway.cli.main import main
from gateway.sim.composed import load_sim_config, parse_sim_config

DURATION_S = 200.0

# The module fixture (a 200 s co-simulation, ~1-4 min of wall time depending on the machine's
# load) runs inside the first test's timeout.
pytestmark = pytest.mark.timeout(1500)


@pytest.fixture(scope="module")
def experiment(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, dict[str, Any]]:
    rec_dir = tmp_path_factory.mktemp("rec")
    out = tmp_path_factory.mktemp("out")
    code = main(
        [
            "experiment",
            "--sim",
            "--signal",
            "prbs",
            "--duration-s",
            str(DURATION_S),
            "--out",
            str(rec_dir),
        ]
    )
    assert code == 0
    (mcap,) = sorted(rec_dir.glob("*.mcap"))
    code = main(["analyze", str(rec_dir), "--out", str(out)])
    assert code == 0
    result = json.loads((out / "result.json").read_text())
    return mcap, out, result


def test_experiment_marks_its_segments(experiment: tuple[Path, Path, dict[str, Any]]) -> None:
    mcap, _, _ = experiment
    rec = inputs.read_mcap(mcap)
    assert rec.config is not None and not rec.warnings
    assert rec.segments and rec.segments[0].label == "prbs-1"
    assert sum(s.end_s - s.start_s for s in rec.segments) == pytest.approx(DURATION_S, abs=0.1)
    ident = inputs.uniform(rec, 15.0)
    inside = identification_mask(rec, ident.time_s, ident.usable)
    # the excitation is on top of the base current inside the segments only
    assert np.std(ident.current_ma[inside]) > 1.0
    assert np.std(ident.current_ma[~inside & ident.usable]) < 0.5


def test_delay_lag_and_gain_match_the_simulator(
    experiment: tuple[Path, Path, dict[str, Any]],
) -> None:
    _, _, result = experiment
    (row,) = result["files"]
    assert row["status"] == "ok"
    sim = load_sim_config().sim
    d = row["delay"]
    assert d["delay_s"] == pytest.approx(sim.belt.delay_s, abs=0.1)
    lo, hi = d["delay_interval_s"]
    assert lo <= sim.belt.delay_s <= hi or abs(d["delay_s"] - sim.belt.delay_s) < 0.05
    true_lag = sim.belt.spreading_time_constant_s + sim.loadcell.filter_time_constant_s
    assert d["lag_s"] == pytest.approx(true_lag, abs=0.15)
    g = row["gain"]
    true_product = sim.pile.density_t_m3 * sim.pile.bench_height_m * sim.geometry.boom_length_m
    assert g["rho_h_L_t_m"] == pytest.approx(true_product, rel=0.06)


def test_arx_matches_the_procedure_on_the_plant_itself(
    experiment: tuple[Path, Path, dict[str, Any]],
) -> None:
    """Replay the recorded current into the simulated plant, sample its true speed at 15 Hz
    and fit Eq 7: the recorded pipeline (CAN, encoder, recorder) gives the same static gain
    and nearly the same frequency response."""
    from gateway.analysis.recheck import arx_response
    from gateway.sim.plant import SimulatedReclaimer

    mcap, _, result = experiment
    a = result["files"][0]["arx"]
    rec = inputs.read_mcap(mcap)
    assert rec.config is not None
    ident = inputs.uniform(rec, 15.0)
    mask = identification_mask(rec, ident.time_s, ident.usable)
    # The simulator's truth is the recorded config's ``sim:`` section (the analysis strips it
    # from rec.config; the composed schema reads it back).
    assert rec.config_yaml is not None
    plant = SimulatedReclaimer(parse_sim_config(yaml.safe_load(rec.config_yaml)).sim)
    t0 = plant.t_s + 1.0
    plant.advance_to(t0)
    ct, cv = rec.current_ma.time_s, rec.current_ma.value
    h = 0.002
    grid = ident.time_s - ident.time_s[0]
    ys, us, k = [], [], 0
    t = float(ident.time_s[0])
    plant.advance_to(t0 + t)
    for i in range(round((grid[-1] + h) / h)):
        now = t + i * h
        cur = float(cv[max(int(np.searchsorted(ct, now, side="right")) - 1, 0)])
        plant.command_valve(True, False, cur)
        if k < grid.size and now >= ident.time_s[k] - 1e-9:
            ys.append(plant.state.omega_deg_s)
            us.append(cur)
            k += 1
        plant.advance_to(t0 + now + h)
    n = len(ys)
    direct = arx.arx_ls(np.array(ys), np.array(us), mask[:n], 15.0)
    assert a["dc_gain_deg_s_per_ma"] == pytest.approx(direct.dc_gain(), rel=0.03)
    w = np.logspace(-2, np.log10(5.0), 30)
    g_rec = arx_response(a["a1"], a["a0"], a["b0"], 15.0, w)
    g_dir = arx_response(direct.a1, direct.a0, direct.b0, 15.0, w)
    assert np.max(np.abs(np.abs(g_rec) / np.abs(g_dir) - 1)) < 0.15
    assert a["simulation_fit_percent"] > 70


def test_outputs_are_complete(experiment: tuple[Path, Path, dict[str, Any]]) -> None:
    _, out, result = experiment
    row = result["files"][0]
    for key in ("a1", "a0", "b0", "a1_std", "a0_std", "b0_std", "sample_rate_hz"):
        assert isinstance(row["arx"][key], float)
    assert len(row["laguerre"]["g_printed"]) == len(row["laguerre"]["g_undelayed"]) == 5
    assert {"M", "zeta", "sigma_v"} <= set(row["embedding"])
    db = row["delta_bound"]
    assert len(db["omega_rad_s"]) == len(db["delta_config"]) > 100
    rc = row["recheck"]
    assert "worst_t_delta" in rc["old"]["eq18"]
    assert rc["new"]["status"] == "ok"
    assert rc["new"]["eq18"]["worst_t_delta"] <= load_sim_config().controller.design_margin * 1.02
    for which in (rc["old"], rc["new"]):
        assert which["step_on_identified"]["bounded"]
    # proposed.yaml passes check-config and was not written over anything
    assert main(["check-config", str(out / "proposed.yaml")]) == 0
    assert (out / "proposed.diff").read_text().count("->") >= 4
    html = (out / "report.html").read_text()
    assert html.count("data:image/png;base64,") >= 7
    assert "http://" not in html and "https://" not in html
    # a second run never overwrites the proposal
    assert main(["analyze", str(out.parent / "nonexistent"), "--out", str(out)]) == 2


def test_truncated_recording_gives_a_warning(
    experiment: tuple[Path, Path, dict[str, Any]],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    mcap, _, _ = experiment
    cut = tmp_path / "cut.mcap"
    data = mcap.read_bytes()
    cut.write_bytes(data[: int(len(data) * 0.7)])
    code = main(["analyze", str(cut), "--out", str(tmp_path / "o"), "--no-retune", "--no-report"])
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert "warning:" in err and "truncated" in err
    assert code == 0
    row = json.loads((tmp_path / "o" / "result.json").read_text())["files"][0]
    assert row["status"] == "ok" and row["warnings"]


def test_tune_delta_from_result(
    experiment: tuple[Path, Path, dict[str, Any]], capsys: pytest.CaptureFixture[str]
) -> None:
    _, out, _ = experiment
    assert main(["tune", "--delta-from", str(out / "result.json")]) == 0
    text = capsys.readouterr().out
    assert "data bound" in text and "worst_robust_margin" in text
    assert main(["tune", "--delta-from", str(out / "proposed.diff")]) == 2


def test_copy_of_the_folder_pools(
    experiment: tuple[Path, Path, dict[str, Any]], tmp_path: Path
) -> None:
    mcap, _, _ = experiment
    for i in range(2):
        shutil.copy(mcap, tmp_path / f"r{i}.mcap")
    code = main(
        ["analyze", str(tmp_path), "--out", str(tmp_path / "o"), "--no-retune", "--no-report"]
    )
    assert code == 0
    doc = json.loads((tmp_path / "o" / "result.json").read_text())
    assert doc["pooled"]["files_pooled"] == 2
    assert doc["pooled"]["arx"]["a1"] == pytest.approx(doc["files"][0]["arx"]["a1"])


def test_analyze_file_is_pure_and_picklable(
    experiment: tuple[Path, Path, dict[str, Any]],
) -> None:
    """The per-file entry point a batch job (e.g. Dask) maps over files."""
    import pickle

    from gateway.analysis.pipeline import AnalysisOptions, analyze_file
    from gateway.analysis.result import json_ready

    mcap, _, result = experiment
    opts = AnalysisOptions(retune=False)
    fn, cfg, o = pickle.loads(pickle.dumps((analyze_file, load_sim_config(), opts)))
    row = pickle.loads(pickle.dumps(fn(mcap, cfg, o)))
    assert row["status"] == "ok"
    assert json_ready(row)["arx"]["a1"] == pytest.approx(result["files"][0]["arx"]["a1"])


def _static_gain(current_ma: float) -> float:
    """The simulator's steady slew speed over the current (deg/s per mA) at ``current_ma``."""
    from gateway.sim.plant import SimulatedReclaimer

    plant = SimulatedReclaimer(load_sim_config().sim)
    t0, speeds = plant.t_s, []
    for k in range(1, 801):  # 8 s at 100 Hz, commands within the amplifier's watchdog
        plant.command_valve(True, False, current_ma)
        plant.advance_to(t0 + k * 0.01)
        if k > 400:
            speeds.append(plant.state.omega_deg_s)
    return float(np.mean(speeds)) / current_ma


def test_the_boom_model_is_the_native_rate_fit_with_the_simulators_static_gain(
    experiment: tuple[Path, Path, dict[str, Any]],
) -> None:
    _, _, result = experiment
    (row,) = result["files"]
    a = row["arx"]
    assert a["chosen"] == "native"
    fits = a["validation"]["fits"]
    assert all(np.isfinite(f["validation_native_simulation_fit_percent"]) for f in fits.values())
    dc = a["b0"] / (1.0 + a["a1"] + a["a0"])
    # The experiment's base current is 2 mA (the PRBS moves it by +-1.5 mA around that).
    assert dc == pytest.approx(_static_gain(2.0), rel=0.03)
