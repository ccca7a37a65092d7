"""Hostile config files against ``check-config`` and ``run``: tried and mishandled (issue 9 §5).

Every case of :mod:`tests.hostile_configs` is written into its own directory and given, each in
a separate process with a timeout, to ``reclaimer-gateway check-config FILE`` and to
``reclaimer-gateway run --config FILE --duration 1``. A case is *handled* by a command when it
exits 2 within the timeout, prints no traceback, prints only ``path: message`` lines, and one
line names the case's expected YAML path or file problem (for the baseline, whose wording
differs, exit 2 with ``path: message`` lines and no traceback or hang is enough). Anything
else (exit 0, another code, a traceback, a hang, no path) is *mishandled*, with the reason
kept. The controls (odd but valid
files) must give ``check-config`` exit 0; a refused control counts as mishandled too.

Baseline, measured in the same run on the same files: the config loader this change replaced
(``gateway/config.py`` from just before the strict loader's commit, loaded from git: PyYAML
``safe_load`` and lax pydantic validation, no DBC/interface/recording checks), which is what
``check-config`` ran. A case counts as mishandled by the baseline when it is accepted, raises
anything but its ConfigError, or takes longer than the timeout.

Writes ``logs/bench/reliability_configs.json`` (every case) and its summary as the ``configs``
section of ``logs/bench/reliability.json`` (beside the attack scenarios of
:mod:`bench.reliability`). Target: 0 mishandled of >= 70 tried.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from bench.reliability import write_sections
from tests.hostile_configs import Case, cases, controls

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "logs" / "bench" / "reliability_configs.json"
RELIABILITY_OUT = ROOT / "logs" / "bench" / "reliability.json"
TARGET_MIN_TRIED = 70
#: Address-space limit of a baseline process, in bytes: the old loader's repr() of an alias bomb
#: grows by gigabytes; on a shared machine it stops at a MemoryError (counted as mishandled).
BASELINE_MEMORY_BYTES = 2 << 30

_BASELINE_RUNNER = """
import importlib.util, sys
spec = importlib.util.spec_from_file_location("baseline_config", sys.argv[1])
mod = importlib.util.module_from_spec(spec)
sys.modules["baseline_config"] = mod  # pydantic resolves the annotations through it
spec.loader.exec_module(mod)
from gateway.errors import ConfigError
try:
    mod.load_config(sys.argv[2])
except ConfigError as e:
    for line in e.problems:
        print(line, file=sys.stderr)
    sys.exit(2)
sys.exit(0)
"""


@dataclass
class Outcome:
    """One command on one case."""

    case: str
    kind: str
    command: str
    exit_code: int | None
    seconds: float
    handled: bool
    reason: str
    first_line: str


def _judge(
    case: Case, code: int | None, stderr: str, control: bool, wording: bool = True
) -> tuple[bool, str]:
    """(handled, reason). ``wording=False`` (the baseline) does not ask for the expected text,
    only for exit 2 with ``path: message`` lines and no traceback or hang: the old loader's
    messages are worded differently, and that alone is not mishandling."""
    if code is None:
        return False, "timeout (hang)"
    if "Traceback" in stderr:
        return False, "traceback"
    lines = stderr.splitlines()
    if control:
        return (code == 0, "" if code == 0 else f"valid file refused (exit {code})")
    if code == 0:
        return False, "accepted"
    if code != 2:
        return False, f"exit {code}"
    if not lines:
        return False, "no problem printed"
    bad = [line for line in lines if ": " not in line]
    if bad:
        return False, f"not a 'path: message' line: {bad[0][:80]!r}"
    if wording and not any(case.expect in line for line in lines):
        return False, f"no line names {case.expect!r}"
    return True, ""


def _limit_memory() -> None:
    resource.setrlimit(resource.RLIMIT_AS, (BASELINE_MEMORY_BYTES, BASELINE_MEMORY_BYTES))


def _run(case: Case, command: str, argv: list[str], timeout_s: float, control: bool) -> Outcome:
    with tempfile.TemporaryDirectory(prefix="bench-configs-") as tmp:
        path = case.build(Path(tmp))
        full = [a.replace("{config}", str(path)) for a in argv]
        t0 = time.monotonic()
        try:
            proc = subprocess.run(
                full,
                cwd=ROOT,
                capture_output=True,
                text=True,
                errors="replace",
                timeout=timeout_s,
                check=False,
                preexec_fn=_limit_memory if command == "baseline" else None,
            )
            code: int | None = proc.returncode
            stderr = proc.stderr
        except subprocess.TimeoutExpired as e:
            code = None
            raw = e.stderr or b""
            stderr = raw.decode(errors="replace") if isinstance(raw, bytes) else raw
        seconds = time.monotonic() - t0
    handled, reason = _judge(case, code, stderr, control, wording=command != "baseline")
    lines = stderr.splitlines()
    return Outcome(
        case.name,
        case.kind,
        command,
        code,
        round(seconds, 3),
        handled,
        reason,
        lines[0][:300] if lines else "",
    )


def _git(*args: str) -> str:
    return subprocess.run(
        ["git", *args], cwd=ROOT, capture_output=True, text=True, check=True
    ).stdout


def _baseline_source() -> tuple[Path | None, str]:
    """The gateway/config.py from just before the strict loader, written to a temp file, and
    its commit: the first parent of the oldest commit (in HEAD's history) whose config.py no
    longer loads with plain ``yaml.safe_load``. ``(None, "")`` without git or such a commit."""
    try:
        commits = _git("rev-list", "--reverse", "--topo-order", "HEAD", "--", "gateway/config.py")
        base, text = "", ""
        for commit in commits.split():
            if "yaml.safe_load" not in _git("show", f"{commit}:gateway/config.py"):
                base = _git("rev-parse", f"{commit}^").strip()
                text = _git("show", f"{base}:gateway/config.py")
                break
    except (OSError, subprocess.CalledProcessError):
        return None, ""
    if "yaml.safe_load" not in text:
        return None, base  # no pre-change loader in this history
    fd, name = tempfile.mkstemp(prefix="baseline_config_", suffix=".py")
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        f.write(text)
    return Path(name), base


def _summary(outcomes: list[Outcome]) -> dict[str, Any]:
    bad = [o for o in outcomes if not o.handled]
    reasons: dict[str, int] = {}
    for o in bad:
        key = o.reason.split(":")[0]
        reasons[key] = reasons.get(key, 0) + 1
    return {
        "tried": len({o.case for o in outcomes}),
        "runs": len(outcomes),
        "mishandled": len({o.case for o in bad}),
        "mishandled_runs": len(bad),
        "reasons": reasons,
        "max_seconds": max((o.seconds for o in outcomes), default=0.0),
    }


def main(argv: list[str] | None = None) -> int:
    """Run the corpus; write the JSON; exit 0 (a failed target is recorded, not raised)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--jobs", type=int, default=2, help="processes at once")
    parser.add_argument("--timeout-s", type=float, default=30.0, help="per process, in s")
    parser.add_argument("--only", nargs="*", default=None, help="case names (default: all)")
    parser.add_argument("--out", type=Path, default=OUT)
    parser.add_argument(
        "--reliability-out",
        type=Path,
        default=RELIABILITY_OUT,
        help="also write the summary as the 'configs' section of this file",
    )
    args = parser.parse_args(argv)

    is_root = hasattr(os, "geteuid") and os.geteuid() == 0
    all_cases = [c for c in cases() if args.only is None or c.name in args.only]
    not_applicable = [c.name for c in all_cases if c.needs_non_root and is_root]
    tried = [c for c in all_cases if c.name not in not_applicable]
    ctrl = [c for c in controls() if args.only is None or c.name in args.only]

    gw = [sys.executable, "-m", "gateway"]
    jobs: list[tuple[Case, str, list[str], bool]] = []
    for case in tried:
        jobs.append((case, "check-config", [*gw, "check-config", "{config}"], False))
        jobs.append(
            (
                case,
                "run",
                [*gw, "run", "--config", "{config}", "--duration", "1", "--log-level", "ERROR"],
                False,
            )
        )
    for case in ctrl:
        jobs.append((case, "check-config", [*gw, "check-config", "{config}"], True))

    baseline_path, base_commit = _baseline_source()
    if baseline_path is not None:
        for case in tried:
            runner = [sys.executable, "-c", _BASELINE_RUNNER, str(baseline_path), "{config}"]
            jobs.append((case, "baseline", runner, False))

    t0 = time.monotonic()
    with ThreadPoolExecutor(max_workers=max(1, args.jobs)) as pool:
        outcomes = list(pool.map(lambda j: _run(j[0], j[1], j[2], args.timeout_s, j[3]), jobs))
    wall_s = time.monotonic() - t0
    if baseline_path is not None:
        baseline_path.unlink(missing_ok=True)

    ours = [o for o in outcomes if o.command in ("check-config", "run") and o.kind != "control"]
    base = [o for o in outcomes if o.command == "baseline"]
    ctrl_out = [o for o in outcomes if o.kind == "control"]
    summary = _summary(ours)
    passed = summary["tried"] >= TARGET_MIN_TRIED and summary["mishandled"] == 0
    controls_ok = all(o.handled for o in ctrl_out)
    result: dict[str, Any] = {
        "benchmark": "hostile config files: check-config and run",
        "target": f"0 mishandled of >= {TARGET_MIN_TRIED} tried (each: exit 2, path line, "
        "no traceback, no hang, from both commands)",
        "passed": passed and controls_ok,
        "tried": summary["tried"],
        "mishandled": summary["mishandled"],
        "gateway": {
            "check-config": _summary([o for o in ours if o.command == "check-config"]),
            "run": _summary([o for o in ours if o.command == "run"]),
        },
        "controls": {
            "tried": len(ctrl_out),
            "wrongly_refused": [o.case for o in ctrl_out if not o.handled],
        },
        "not_applicable": {
            "cases": not_applicable,
            "why": "running as root: a mode-000 file is readable (tested in-process instead)",
        }
        if not_applicable
        else {},
        "baseline": (
            {
                "loader": f"gateway/config.py at {base_commit} (safe_load + lax pydantic, no "
                "DBC/interface/recording checks), as check-config ran it",
                **_summary(base),
            }
            if base
            else {"loader": "unavailable (no pre-change loader in git)", "tried": 0}
        ),
        "mishandled_ratio_vs_baseline": (
            round(summary["mishandled"] / max(1, _summary(base)["mishandled"]), 4) if base else None
        ),
        "timeout_s": args.timeout_s,
        "wall_s": round(wall_s, 1),
        "machine": {"python": platform.python_version(), "cpus": os.cpu_count()},
        "cases": [asdict(o) for o in outcomes],
    }
    if not passed:
        result["failure_reason"] = (
            f"{summary['mishandled']} mishandled of {summary['tried']} tried: {summary['reasons']}"
        )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n", encoding="utf-8")
    if args.reliability_out is not None:
        # the count of issue 9's done-when, beside the attack scenarios (per-case detail stays
        # in args.out)
        write_sections(
            {
                "configs": {
                    **{k: v for k, v in result.items() if k != "cases"},
                    "detail": str(args.out.relative_to(ROOT))
                    if args.out.is_relative_to(ROOT)
                    else str(args.out),
                }
            },
            args.reliability_out,
        )
    b = result["baseline"]
    print(
        f"hostile configs: {summary['tried']} tried, {summary['mishandled']} mishandled "
        f"(check-config and run); controls refused: {len(result['controls']['wrongly_refused'])}; "
        f"baseline loader: {b.get('mishandled', '-')} of {b.get('tried', 0)} mishandled; "
        f"{wall_s:.0f} s -> {args.out}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
