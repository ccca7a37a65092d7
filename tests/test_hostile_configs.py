"""Hostile config files (issue 9 section 5): each gives exit 2 and one ``path: message`` line per
problem from both ``check-config`` and ``run``, never a traceback or a hang.

The corpus is :mod:`tests.hostile_configs`; its controls (odd but valid files) must be accepted,
so refusing everything cannot pass.
"""

from __future__ import annotations

import errno
import os
import subprocess
import sys
from pathlib import Path

import pytest

from gateway.cli.main import main
from gateway.config import load_config
from gateway.errors import ConfigError
from gateway.sim.composed import load_sim_config
from gateway.strictyaml import HAVE_LIBYAML, StrictYamlError, parse_yaml
from tests.hostile_configs import SHIPPED_YAML, Case, cases, controls

ROOT = Path(__file__).resolve().parent.parent
IS_ROOT = hasattr(os, "geteuid") and os.geteuid() == 0
CASES = cases()
CONTROLS = controls()


def _skip_if_meaningless(case: Case) -> None:
    if case.needs_non_root and IS_ROOT:
        pytest.skip("root reads a mode-000 file; see test_permission_denied_is_one_line")


def assert_refused(code: int | str, stderr: str, case: Case) -> None:
    lines = stderr.splitlines()
    assert code == 2, f"{case.name}: exit {code}, stderr {stderr[:500]!r}"
    assert "Traceback" not in stderr
    assert lines, f"{case.name}: no problem printed"
    for line in lines:
        assert ": " in line, f"{case.name}: not a 'path: message' line: {line[:200]!r}"
        assert len(line) < 2000, f"{case.name}: a {len(line)}-character line"
    assert any(case.expect in line for line in lines), (
        f"{case.name}: no line names {case.expect!r}: {lines[:5]}"
    )


def test_the_corpus_is_large_and_covers_every_class() -> None:
    assert len(CASES) >= 70
    kinds = {c.kind for c in CASES}
    assert kinds >= {
        "yaml",
        "coercion",
        "types",
        "keys",
        "range",
        "dbc",
        "bus",
        "recording",
        "file",
        "encoding",
    }
    names = {c.name for c in CASES}
    for required in (
        "deep_flow_value",
        "recording_dir_is_file",
        "alias_bomb_value",
        "path_fifo",
        "duplicate_section",
        "yaml11_yes_rate",
        "yaml11_on_gain",
        "string_50_rate",
        "string_exp_delay",
        "string_yes_fd",
        "dbc_missing",
        "dbc_is_directory",
        "dbc_garbage_text",
        "dbc_empty",
        "dbc_lacks_message",
        "dbc_lacks_signal",
        "interface_unknown",
        "empty_file",
        "nul_byte",
        "path_symlink_loop",
        "path_permission_denied",
        "not_utf8_latin1",
        "file_huge_sparse",
        "binary_garbage",
    ):
        assert required in names


@pytest.mark.timeout(60)
@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_check_config_refuses(
    case: Case, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    _skip_if_meaningless(case)
    path = case.build(tmp_path)
    code = main(["check-config", str(path)])
    captured = capsys.readouterr()
    assert_refused(code, captured.err, case)
    assert captured.out == ""


@pytest.mark.timeout(60)
@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_run_refuses(case: Case, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    _skip_if_meaningless(case)
    path = case.build(tmp_path)
    code = main(["run", "--config", str(path), "--duration", "0.1", "--log-level", "ERROR"])
    assert_refused(code, capsys.readouterr().err, case)


@pytest.mark.parametrize("case", CONTROLS, ids=[c.name for c in CONTROLS])
def test_odd_but_valid_files_are_accepted(
    case: Case, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = case.build(tmp_path)
    code = main(["check-config", str(path)])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    assert captured.err == ""


def test_check_config_zero_means_run_starts(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (base,) = [c for c in CONTROLS if c.name == "shipped_base"]
    path = base.build(tmp_path)
    assert main(["check-config", str(path)]) == 0
    code = main(["run", "--config", str(path), "--duration", "0.2", "--log-level", "ERROR"])
    assert code == 0, capsys.readouterr().err
    assert any((tmp_path / "recordings").glob("*.mcap"))


def test_run_checks_its_interface_override(capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["run", "--interface", "no_such_iface", "--no-record", "--duration", "0.1"])
    assert code == 2
    (line,) = capsys.readouterr().err.splitlines()
    assert line.startswith("--interface: 'no_such_iface' is not a python-can interface")


def test_no_record_skips_only_the_recording_check(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (case,) = [c for c in CASES if c.name == "recording_dir_is_file"]
    path = case.build(tmp_path)
    assert main(["check-config", str(path)]) == 2
    assert "recording.directory" in capsys.readouterr().err
    code = main(["run", "--config", str(path), "--no-record", "--duration", "0.1"])
    assert code == 0, capsys.readouterr().err


# --- end to end: separate processes, so a hang is a timeout and a traceback is visible


SUBPROCESS_CASES = ["path_fifo", "alias_bomb_value", "deep_flow_value", "nul_byte", "dbc_fifo"]


@pytest.mark.timeout(240)
@pytest.mark.parametrize("name", SUBPROCESS_CASES)
def test_processes_exit_2_without_traceback(name: str, tmp_path: Path) -> None:
    (case,) = [c for c in CASES if c.name == name]
    path = case.build(tmp_path)
    for argv in (["check-config", str(path)], ["run", "--config", str(path), "--duration", "1"]):
        proc = subprocess.run(
            [sys.executable, "-m", "gateway", *argv],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=90,
            check=False,
        )
        assert_refused(proc.returncode, proc.stderr, case)


# --- the loader's pieces


def test_permission_denied_is_one_line(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """As root a mode-000 file is readable, so the refusal of open() is simulated."""
    path = tmp_path / "config.yaml"
    path.write_text(SHIPPED_YAML.read_text(encoding="utf-8"), encoding="utf-8")
    real_open = os.open

    def refusing_open(file: object, flags: int, *args: object, **kwargs: object) -> int:
        if Path(str(file)) == path:
            raise PermissionError(errno.EACCES, "Permission denied", str(file))
        return real_open(file, flags, *args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(os, "open", refusing_open)
    with pytest.raises(ConfigError) as info:
        load_sim_config(path)
    assert info.value.problems == [f"{path}: permission denied"]


def test_production_schema_refuses_the_sim_section_the_composed_one_takes() -> None:
    with pytest.raises(ConfigError) as info:
        load_config(SHIPPED_YAML)
    (problem,) = info.value.problems
    assert problem.startswith("sim: unknown key in the production schema")
    assert load_sim_config(SHIPPED_YAML).sim.seed == 1


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("a: yes\nb: on\nc: y\nd: off\n", {"a": "yes", "b": "on", "c": "y", "d": "off"}),
        ("a: true\nb: False\nc: TRUE\n", {"a": True, "b": False, "c": True}),
        (
            "a: 1.5e1\nb: 1e-6\nc: '1.5e1'\nd: \"50\"\n",
            {"a": 15.0, "b": 1e-6, "c": "1.5e1", "d": "50"},
        ),
        ("a: 0x1F\nb: 0o17\nc: 017\nd: -3\n", {"a": 31, "b": 15, "c": 17, "d": -3}),
        ("a: 1:30\nb: 2024-01-01\nc: 1_000\n", {"a": "1:30", "b": "2024-01-01", "c": "1_000"}),
        ("a: ~\nb:\nc: null\nd: !!str 5\n", {"a": None, "b": None, "c": None, "d": "5"}),
        ("x: &v [1, 2]\ny: *v\n", {"x": [1, 2], "y": [1, 2]}),
    ],
)
@pytest.mark.parametrize("libyaml", [False, True] if HAVE_LIBYAML else [False])
def test_scalars_follow_the_yaml_1_2_core_schema(
    text: str, expected: dict[str, object], libyaml: bool
) -> None:
    assert parse_yaml(text, "t", libyaml=libyaml) == expected


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("a: 1\na: 2\n", "a: duplicate key (line 2; first at line 1)"),
        ("a: &a [*a]\n", "a[0]: a recursive alias"),
        ("a: !!binary aGk=\n", "a: tag !!binary is not allowed"),
        ("1: x\n", "(top level): keys must be strings"),
        ("a:\n  b:\n    c: 1\n    c: 2\n", "a.b.c: duplicate key"),
        ("a: " + "[" * 40 + "]" * 40 + "\n", "nested deeper than 32 levels"),
        ("a: 1\n\x00\n", "t: NUL byte at line 2, column 1"),
    ],
)
@pytest.mark.parametrize("libyaml", [False, True] if HAVE_LIBYAML else [False])
def test_structural_problems_are_one_line_with_a_path(
    text: str, expected: str, libyaml: bool
) -> None:
    with pytest.raises(StrictYamlError) as info:
        parse_yaml(text, "t", libyaml=libyaml)
    assert expected in info.value.line
    assert "\n" not in info.value.line


def test_both_parsers_read_the_shipped_file_alike() -> None:
    text = SHIPPED_YAML.read_text(encoding="utf-8")
    pure = parse_yaml(text, "shipped", libyaml=False)
    assert pure["loop"]["rate_hz"] == 50.0 and pure["bus"]["fd"] is False
    if HAVE_LIBYAML:
        assert parse_yaml(text, "shipped", libyaml=True) == pure
