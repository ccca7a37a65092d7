"""``reclaimer-gateway check-config``: the effective config, or path-precise errors and exit 2."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from gateway.cli.main import main
from gateway.config import DEFAULT_CONFIG_PATH
from gateway.sim.composed import SimGatewayConfig


def test_prints_shipped_config_in_full(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["check-config", str(DEFAULT_CONFIG_PATH)]) == 0
    out = capsys.readouterr().out
    printed = yaml.safe_load(out)
    assert printed == SimGatewayConfig().model_dump(mode="json")
    # defaults the file never states are printed too, e.g. every sim parameter
    assert set(printed) == set(SimGatewayConfig.model_fields)


def test_bad_file_exit_2_with_paths(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    f = tmp_path / "bad.yaml"
    f.write_text("controller:\n  kp_ma_per_t_h: -3\n  kp: 1\nloop:\n  rate_hz: fast\n")
    assert main(["check-config", str(f)]) == 2
    err = capsys.readouterr().err.splitlines()
    assert any(e.startswith("controller.kp: unknown key") for e in err)
    assert any(e.startswith("controller.kp_ma_per_t_h: must be >= 0") for e in err)
    assert any(e.startswith("loop.rate_hz: must be a number") for e in err)


def test_console_script_has_no_traceback(tmp_path: Path) -> None:
    f = tmp_path / "broken.yaml"
    f.write_text("bus: {interface: virtual\n")
    for target in (str(f), str(tmp_path / "missing.yaml")):
        proc = subprocess.run(
            [sys.executable, "-m", "gateway", "check-config", target],
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert proc.returncode == 2
        assert "Traceback" not in proc.stderr
        assert target in proc.stderr
