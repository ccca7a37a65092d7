"""Inputs and bad inputs: each gets its clear message and exit 2, never a traceback."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import scipy.signal

from gateway.analysis import inputs
from gateway.cli.main import main
from gateway.errors import AnalysisError

HEADER = "time_s,current_ma,speed_deg_s,angle_deg,rate_tph"


def write_csv(path: Path, n: int = 3000, constant: bool = False, extra: bool = False) -> Path:
    rng = np.random.default_rng(0)
    h = 1.0 / 15.0
    u = np.full(n, 2.0) if constant else 2.0 + np.repeat(rng.choice([-1.5, 1.5], n), 3)[:n]
    w = scipy.signal.lfilter([0.0, 0.1429], [1.0, -0.2592, 0.2166], u)
    w = w + 0.01 * rng.standard_normal(n)
    theta = np.cumsum(w) * h
    q = 6000.0 * np.abs(np.concatenate([np.zeros(117), w[:-117]]))
    lines = [HEADER + (",operator" if extra else "")]
    for k in range(n):
        row = f"{k * h:.6f},{u[k]:.5f},{w[k]:.6f},{theta[k]:.5f},{q[k]:.2f}"
        lines.append(row + (",bob" if extra else ""))
    path.write_text("\n".join(lines) + "\n")
    return path


def test_csv_is_read_with_extra_columns(tmp_path: Path) -> None:
    rec = inputs.read_csv(write_csv(tmp_path / "a.csv", extra=True))
    assert len(rec.current_ma) == 3000 and rec.config is None
    u = inputs.uniform(rec, 15.0)
    assert u.usable.all()


def test_csv_is_analysed_with_the_given_config(tmp_path: Path) -> None:
    f = write_csv(tmp_path / "a.csv")
    code = main(["analyze", str(f), "--out", str(tmp_path / "o"), "--no-retune", "--no-report"])
    row = json.loads((tmp_path / "o" / "result.json").read_text())["files"][0]
    assert code == 0, row.get("reason")
    assert row["config_source"] == "command line"
    assert row["arx"]["a1"] == pytest.approx(-0.2592, abs=0.02)
    assert row["arx"]["b0"] == pytest.approx(0.1429, abs=0.01)


def _bad(tmp_path: Path, capsys: pytest.CaptureFixture[str], text: str) -> str:
    f = tmp_path / "bad.csv"
    f.write_text(text)
    code = main(["analyze", str(f), "--out", str(tmp_path / "o"), "--no-report"])
    err = capsys.readouterr().err
    assert code == 2
    assert "Traceback" not in err
    return err


def test_missing_column(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    err = _bad(tmp_path, capsys, "time_s,current_ma,speed_deg_s,angle_deg\n0,1,2,3\n")
    assert "line 1: missing column(s) rate_tph" in err


def test_unparsable_row_names_its_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    text = HEADER + "\n0,1,0,0,0\n0.1,1,0,0,0\n0.2,1,x7,0,0\n"
    err = _bad(tmp_path, capsys, text)
    assert "line 4: speed_deg_s is not a number ('x7')" in err


def test_time_must_increase(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    err = _bad(tmp_path, capsys, HEADER + "\n0,1,0,0,0\n0.1,1,0,0,0\n0.1,1,0,0,0\n")
    assert "line 4: time_s 0.1 does not increase" in err


def test_insufficient_excitation(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    f = write_csv(tmp_path / "flat.csv", constant=True)
    code = main(["analyze", str(f), "--out", str(tmp_path / "o"), "--no-report"])
    err = capsys.readouterr().err
    assert code == 2 and "Traceback" not in err
    assert "not identifiable: " in err
    row = json.loads((tmp_path / "o" / "result.json").read_text())["files"][0]
    assert row["status"] == "not_identifiable"
    assert "arx" not in row  # no fake numbers


def test_not_an_mcap(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    f = tmp_path / "x.mcap"
    f.write_bytes(b"not an mcap file at all")
    code = main(["analyze", str(f), "--out", str(tmp_path / "o"), "--no-report"])
    err = capsys.readouterr().err
    assert code == 2 and "Traceback" not in err and "x.mcap" in err


def test_missing_path_and_unknown_suffix(tmp_path: Path) -> None:
    with pytest.raises(AnalysisError, match="no such file"):
        inputs.expand_inputs([tmp_path / "nope.mcap"])
    (tmp_path / "a.txt").write_text("x")
    with pytest.raises(AnalysisError, match="unknown file type"):
        inputs.expand_inputs([tmp_path / "a.txt"])
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(AnalysisError, match=r"no \.mcap or \.csv"):
        inputs.expand_inputs([empty])
