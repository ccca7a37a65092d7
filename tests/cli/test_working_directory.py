"""The working directory (issue 20): the default config and relative paths resolve against
the current directory, never the install tree; a command that writes files says where."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from gateway.cli.common import load_or_report
from gateway.cli.main import main
from gateway.config import DEFAULT_CONFIG_PATH

REPO_LOGS = DEFAULT_CONFIG_PATH.parent.parent / "logs"


def _recordings(d: Path) -> set[Path]:
    return set(d.glob("*.mcap")) if d.is_dir() else set()


def _local_config(root: Path) -> Path:
    """``root/config/reclaimer.yaml``: the shipped config and its DBC, copied."""
    (root / "config").mkdir()
    shutil.copy(DEFAULT_CONFIG_PATH, root / "config" / "reclaimer.yaml")
    shutil.copy(DEFAULT_CONFIG_PATH.parent / "reclaimer.dbc", root / "config" / "reclaimer.dbc")
    return root / "config" / "reclaimer.yaml"


def test_no_local_config_falls_back_to_the_shipped_one_with_outputs_here(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.chdir(tmp_path)
    cfg = load_or_report(None)
    assert cfg is not None
    (line,) = capsys.readouterr().err.splitlines()
    assert f"no config/reclaimer.yaml in {tmp_path}" in line
    assert str(DEFAULT_CONFIG_PATH) in line and str(tmp_path / "logs") in line
    assert cfg.recording_dir == tmp_path / "logs"  # not the install tree's logs/
    assert cfg.dbc_path == DEFAULT_CONFIG_PATH.parent / "reclaimer.dbc"  # inputs ship there
    assert not cfg.face_pki_dir.is_relative_to(DEFAULT_CONFIG_PATH.parent.parent)


def test_local_config_is_the_default(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    local = _local_config(tmp_path)
    monkeypatch.chdir(tmp_path)
    cfg = load_or_report(None)
    assert cfg is not None and capsys.readouterr().err == ""
    assert cfg.base_dir == local.parent
    assert cfg.recording_dir == tmp_path / "logs" and cfg.dbc_path == local.with_suffix(".dbc")


def test_relative_config_path_is_against_the_cwd(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    site = tmp_path / "site"
    site.mkdir()
    _local_config(site)
    monkeypatch.chdir(tmp_path)
    assert main(["check-config", "site/config/reclaimer.yaml"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("# effective config of site/config/reclaimer.yaml\n")
    assert "  directory: ../logs\n" in out  # as written, relative to the file
    cfg = load_or_report("site/config/reclaimer.yaml")
    assert cfg is not None and cfg.recording_dir == site / "logs"


def test_check_config_names_the_shipped_fallback(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.chdir(tmp_path)
    assert main(["check-config"]) == 0
    captured = capsys.readouterr()
    assert captured.out.startswith(f"# effective config of the shipped {DEFAULT_CONFIG_PATH}")
    assert f"directory: {tmp_path / 'logs'}" in captured.out
    assert len(captured.err.splitlines()) == 1


def test_run_outside_the_repo_records_here_and_says_so(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """Issue 20: a run outside the repo wrote into the repo's logs/."""
    before = _recordings(REPO_LOGS)
    monkeypatch.chdir(tmp_path)
    argv = ["run", "-i", "virtual", "-c", "wd-run", "--duration-s", "0.2", "--log-level", "ERROR"]
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert f"run: writing into {tmp_path / 'logs'}" in out
    assert len(_recordings(tmp_path / "logs")) == 1
    assert _recordings(REPO_LOGS) == before


def test_demo_says_where_it_records(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    _local_config(tmp_path)
    monkeypatch.chdir(tmp_path)
    assert main(["demo", "--fast", "--duration-s", "2"]) == 0
    captured = capsys.readouterr()
    assert captured.out.splitlines()[0] == f"demo: writing into {tmp_path / 'logs'}"
    (rec,) = _recordings(tmp_path / "logs")
    assert f"recording: {rec}" in captured.out
    # log export and log recover say where too, relative paths against the cwd
    assert main(["log", "export", str(rec.relative_to(tmp_path)), "-f", "blf", "-o", "x"]) == 0
    assert capsys.readouterr().out.startswith("log export: writing into x\n")
    assert (tmp_path / "x" / f"{rec.stem}.blf").is_file()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(rec.read_bytes()[: rec.stat().st_size // 2])
    assert main(["log", "recover", "cut.mcap"]) == 0
    assert capsys.readouterr().out.startswith("log recover: writing cut.recovered.mcap\n")
    assert (tmp_path / "cut.recovered.mcap").is_file()
