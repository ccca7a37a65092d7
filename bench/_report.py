"""Write ``docs/benchmarks.md`` from the benchmarks' JSON files, so the page cannot go stale.

``make bench`` runs it after the benchmarks; alone::

    python -m bench._report [--bench-dir logs/bench] [--out docs/benchmarks.md]

It reads every ``*.json`` in the bench directory, whatever benchmark wrote it, and lists every
target the file states, with its measured value, baseline and verdict as the JSON gives them.
The benchmarks do not share one schema, so a target is found by its shape: any JSON object
with a verdict key (``passed``, ``met``, ``verdict``, or ``met_<variant>``). Its target is its
``name``/``target`` text and its limits (``limit``, ``target_*``; an object without one takes
the nearest enclosing ``target`` text); its measured value is its ``measured`` member, or else
its other scalar members; its baseline its ``baseline*`` members, or else the nearest
enclosing ``baseline``. What each benchmark measures, and why a failed target failed, is
written by hand in ``docs/benchmarks-notes.md``.
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import sys
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_BENCH_DIR = ROOT / "logs" / "bench"
DEFAULT_OUT = ROOT / "docs" / "benchmarks.md"

#: Keys whose value is a verdict.
VERDICT_KEYS = ("verdict", "passed", "met")
#: Keys that describe the target (not measured values).
TARGET_KEYS = ("name", "target", "limit", "description")
#: Longest table cell, characters (the JSON has the rest).
MAX_CELL = 600
#: Significant digits of a float in a cell.
DIGITS = 4


@dataclass(frozen=True)
class Target:
    """One target found in a JSON file."""

    path: str
    target: str
    measured: str
    baseline: str
    verdict: str
    outcome: bool | None  # True met, False failed, None reported (no pass/fail)


def _num(v: float) -> str:
    if not math.isfinite(v):
        return str(v)
    if abs(v) >= 1e9 or (v != 0 and abs(v) < 1e-3):
        return f"{v:.{DIGITS - 1}e}"
    if abs(v) >= 1e4:
        return f"{v:.0f}"
    if abs(v) >= 1e3:
        return f"{v:.1f}"
    return f"{v:.{DIGITS}g}"


def fmt(value: object, top: bool = True) -> str:
    """A JSON value as compact text: floats to 4 significant digits, an object as
    ``k=v; k=v`` at the top and ``{k=v, k=v}`` inside."""
    if isinstance(value, bool) or value is None:
        return json.dumps(value)
    if isinstance(value, float):
        return _num(value)
    if isinstance(value, int | str):
        return str(value)
    if isinstance(value, list):
        return "[" + ", ".join(fmt(v, False) for v in value) + "]"
    if isinstance(value, dict):
        items = [f"{k}={fmt(v, False)}" for k, v in value.items()]
        return "; ".join(items) if top else "{" + ", ".join(items) + "}"
    return str(value)


def _cell(text: str) -> str:
    text = " ".join(text.split()).replace("|", "\\|")
    if len(text) > MAX_CELL:
        text = text[: MAX_CELL - 1].rstrip() + "…"
    return text or "-"


def _is_scalar(v: object) -> bool:
    return v is None or isinstance(v, bool | int | float | str)


def _is_target(d: dict[str, object]) -> bool:
    return any(k in d for k in VERDICT_KEYS) or any(k.startswith("met_") for k in d)


def _verdict(d: dict[str, object]) -> tuple[str, bool | None]:
    """The verdict text and outcome (True met, False failed, None reported only)."""
    word = {True: "met", False: "**failed**", None: "reported"}
    parts: list[str] = []
    outcomes: list[bool] = []
    text = d.get("verdict")
    if isinstance(text, str):
        parts.append(text)
        low = text.strip().lower()
        if low in ("pass", "passed", "met"):
            outcomes.append(True)
        elif low in ("fail", "failed"):
            outcomes.append(False)
    overall = [d[k] for k in ("passed", "met") if k in d]
    for val in overall:
        if isinstance(val, bool):
            outcomes.append(val)
        if not isinstance(text, str):
            parts.append(word[val] if isinstance(val, bool) or val is None else fmt(val))
    for key, val in d.items():
        if key.startswith("met_") and (isinstance(val, bool) or val is None):
            parts.append(f"{key[4:]}: {word[val]}")
            if not overall and isinstance(val, bool):
                outcomes.append(val)
    outcome = all(outcomes) if outcomes else None
    verdict = "; ".join(dict.fromkeys(parts))
    reason = d.get("reason")
    if isinstance(reason, str) and reason:
        verdict += f" ({reason})"
    if outcome is False and "**failed**" not in verdict:
        verdict = f"**failed**: {verdict}"
    return verdict, outcome


def _states_target(d: dict[str, object]) -> bool:
    return isinstance(d.get("target"), str) or isinstance(d.get("name"), str)


def _target_text(d: dict[str, object], inherited: str) -> str:
    parts: list[str] = []
    for key in ("name", "target"):
        val = d.get(key)
        if isinstance(val, str):
            parts.append(val)
        elif val is not None and _is_scalar(val):
            parts.append(f"{key}: {fmt(val)}")
    for key, val in d.items():
        if val is None:
            continue
        if key == "limit" or (key.startswith("target_") and _is_scalar(val)):
            parts.append(f"{key}: {fmt(val)}")
    if not _states_target(d) and inherited:
        parts.append(inherited)
    return "; ".join(parts)


def _measured_text(d: dict[str, object]) -> str:
    if "measured" in d:
        return fmt(d["measured"])
    skip = set(VERDICT_KEYS) | set(TARGET_KEYS) | {"reason"}
    items = {
        k: v
        for k, v in d.items()
        if k not in skip
        and not k.startswith(("met_", "target_", "baseline"))
        and (_is_scalar(v) or (isinstance(v, list) and all(_is_scalar(x) for x in v)))
    }
    return fmt(items)


def _baseline_text(d: dict[str, object], inherited: str) -> str:
    """Its own ``baseline*`` members; else, for a target that states no target text of its
    own (a variant of an enclosing one), the enclosing ``baseline``."""
    own = {k: v for k, v in d.items() if k.startswith("baseline")}
    if own:
        return fmt(own)
    return "" if _states_target(d) else inherited


def find_targets(
    node: object, path: str = "", target: str = "", baseline: str = ""
) -> Iterator[Target]:
    """Every target in a JSON document, in document order (nested ones too)."""
    if isinstance(node, list):
        for i, item in enumerate(node):
            yield from find_targets(item, f"{path}[{i}]", target, baseline)
        return
    if not isinstance(node, dict):
        return
    own_target = node.get("target")
    if isinstance(own_target, str):
        target = own_target
    own_baseline = node.get("baseline")
    if isinstance(own_baseline, str):
        baseline = own_baseline
    if _is_target(node):
        verdict, outcome = _verdict(node)
        yield Target(
            path=path or "(top level)",
            target=_target_text(node, target),
            measured=_measured_text(node),
            baseline=_baseline_text(node, baseline),
            verdict=verdict,
            outcome=outcome,
        )
    for key, value in node.items():
        if isinstance(value, dict | list):
            yield from find_targets(value, f"{path}.{key}" if path else key, target, baseline)


def _written(path: Path) -> str:
    stamp = datetime.datetime.fromtimestamp(path.stat().st_mtime, tz=datetime.UTC)
    return stamp.strftime("%Y-%m-%d %H:%M UTC")


def _header(doc: dict[str, object]) -> list[str]:
    lines: list[str] = []
    desc = doc.get("description")
    if isinstance(desc, str):
        lines.append(" ".join(desc.split()))
        lines.append("")
    facts = []
    for key in ("wall_s", "closed_loop_runs", "rate_hz"):
        if _is_scalar(doc.get(key)) and key in doc:
            facts.append(f"`{key}` {fmt(doc[key])}")
    machine = doc.get("machine")
    if isinstance(machine, dict):
        facts.append("machine: " + fmt(machine))
    elif "python" in doc:
        facts.append(f"python {fmt(doc['python'])}")
    if facts:
        lines.append(_cell(", ".join(facts)))
        lines.append("")
    return lines


def render(bench_dir: Path) -> tuple[str, list[str]]:
    """The page for every ``*.json`` in ``bench_dir``, and one warning per unreadable file."""
    files = sorted(bench_dir.glob("*.json"))
    warnings: list[str] = []
    sections: list[str] = []
    summary: list[str] = []
    for path in files:
        name = path.name
        try:
            doc = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, ValueError) as e:
            warnings.append(f"{path}: not readable JSON ({e})")
            summary.append(
                f"| [`{name}`](#{_anchor(name)}) | unreadable | | | | {_written(path)} |"
            )
            sections += [f"## {name}", "", f"Not readable JSON: {_cell(str(e))}", ""]
            continue
        targets = list(find_targets(doc))
        met = sum(t.outcome is True for t in targets)
        failed = sum(t.outcome is False for t in targets)
        reported = sum(t.outcome is None for t in targets)
        summary.append(
            f"| [`{name}`](#{_anchor(name)}) | {len(targets)} | {met} | {failed} | {reported} "
            f"| {_written(path)} |"
        )
        sections += [f"## {name}", ""]
        if isinstance(doc, dict):
            sections += _header(doc)
        if not targets:
            sections += [
                "This file states no target (no `passed`, `met` or `verdict` key); its figures "
                "are in the file itself.",
                "",
            ]
            continue
        sections += ["| where in the JSON | target | measured | baseline | verdict |"]
        sections += ["|---|---|---|---|---|"]
        for t in targets:
            cells = (f"`{t.path}`", t.target, t.measured, t.baseline, t.verdict)
            sections.append("| " + " | ".join(_cell(c) for c in cells) + " |")
        sections.append("")
    head = [
        "<!-- Generated by `python -m bench._report` from logs/bench/*.json (make bench runs it "
        "last). Do not edit: edit docs/benchmarks-notes.md or the benchmark. -->",
        "",
        "# Benchmark results",
        "",
        "Every target stated by the JSON files in `logs/bench/`, with its measured value, "
        "baseline and verdict as the file gives them (cells longer than "
        f"{MAX_CELL} characters are cut: the JSON has the rest). What each benchmark measures, "
        "against what, and why a failed target failed: [benchmarks-notes.md](benchmarks-notes.md).",
        "",
    ]
    if not files:
        head += ["No results: `logs/bench/` has no JSON file. Run `make bench`.", ""]
        return "\n".join(head), warnings
    head += [
        "| file | targets | met | failed | reported only | written |",
        "|---|---|---|---|---|---|",
        *summary,
        "",
    ]
    figures = sorted(p.name for p in bench_dir.glob("*.png"))
    if figures:
        names = ", ".join(f"`{n}`" for n in figures)
        head += [f"Figures beside them in `logs/bench/` (not in the repository): {names}.", ""]
    return "\n".join(head + sections), warnings


def _anchor(name: str) -> str:
    """The GitHub anchor of a ``## name`` heading."""
    return "".join(c for c in name.lower() if c.isalnum() or c in "-_ ").replace(" ", "-")


def main(argv: Sequence[str] | None = None) -> int:
    """Write the page; 2 with one line on stderr when the bench directory is missing."""
    parser = argparse.ArgumentParser(
        prog="python -m bench._report", description="write docs/benchmarks.md from logs/bench"
    )
    parser.add_argument("--bench-dir", type=Path, default=DEFAULT_BENCH_DIR)
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT)
    args = parser.parse_args(argv)
    if not args.bench_dir.is_dir():
        print(f"{args.bench_dir}: not a directory (run make bench first)", file=sys.stderr)
        return 2
    text, warnings = render(args.bench_dir)
    for line in warnings:
        print(f"warning: {line}", file=sys.stderr)
    try:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text, encoding="utf-8")
    except OSError as e:
        print(f"{args.out}: cannot write ({e.strerror or e})", file=sys.stderr)
        return 2
    print(f"wrote {args.out} from {len(list(args.bench_dir.glob('*.json')))} JSON file(s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
