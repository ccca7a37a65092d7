"""``reclaimer-gateway log info|export|recover FILE``: inspect, export and repair recordings."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from gateway.cli.common import EXIT_BAD_INPUT, say_writing

#: ``log export --format`` choices (gateway.recording.export.FORMATS, without its import).
FORMATS = ("csv", "analyze-csv", "blf", "asc", "trc", "candump", "mf4")

HELP = (
    "inspect (info), export (export --format csv|analyze-csv|blf|asc|trc|candump|mf4) or "
    "repair (recover) an MCAP recording"
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Sub-subcommands info, export, recover, each taking the recording FILE."""
    sub = parser.add_subparsers(dest="log_command", metavar="ACTION", required=True)
    p = sub.add_parser("info", help="topics, counts, time range, gaps, drop counters")
    p.add_argument("file", help="the .mcap recording")
    p.add_argument("--gap-s", type=float, default=1.0, help="report gaps longer than this, s")
    p.add_argument("--json", action="store_true", help="print JSON instead of text")
    p = sub.add_parser(
        "export",
        help="export to CSV (one file per topic), the analysis's CSV form or a CAN frame log",
    )
    p.add_argument("file", help="the .mcap recording")
    how = p.add_mutually_exclusive_group(required=True)
    how.add_argument(
        "--format",
        "-f",
        choices=FORMATS,
        metavar="FORMAT",
        default=None,
        help="one of "
        + ", ".join(FORMATS)
        + ". csv: one CSV per topic; analyze-csv: one CSV in analyze's form "
        "(time_s,current_ma,speed_deg_s,angle_deg,rate_tph); blf, asc, trc, candump (.log), "
        "mf4 (needs the mf4 extra): the CAN frames through python-can's writers",
    )
    how.add_argument(
        "--csv", dest="format", action="store_const", const="csv", help="same as --format csv"
    )
    p.add_argument("--out", "-o", default=None, help="output directory (default: beside FILE)")
    p.add_argument(
        "--topic", "-t", action="append", default=None, help="only this topic (csv only)"
    )
    p = sub.add_parser(
        "recover",
        help="write a copy of an unfinished recording with summary and index "
        "(FILE is left as it is unless --in-place)",
    )
    p.add_argument("file", help="the .mcap recording")
    where = p.add_mutually_exclusive_group()
    where.add_argument(
        "--output",
        "-o",
        default=None,
        help="the recovered file (default: <stem>.recovered.mcap beside FILE; never overwritten)",
    )
    where.add_argument(
        "--in-place", action="store_true", help="rewrite FILE itself instead of writing a copy"
    )
    p.add_argument(
        "--force", action="store_true", help="recover even a finished file (drop a corrupt tail)"
    )


def _check_file(path: Path) -> bool:
    if not path.is_file():
        print(f"{path}: no such file", file=sys.stderr)
        return False
    return True


def run(args: argparse.Namespace) -> int:
    """0 on success (damage is reported, not an error), 2 for a missing or non-MCAP file."""
    from gateway.errors import RecordingError

    path = Path(args.file)
    if not _check_file(path):
        return EXIT_BAD_INPUT
    try:
        if args.log_command == "info":
            return _info(path, args.gap_s, args.json)
        if args.log_command == "export":
            return _export(path, args.format, args.out, args.topic)
        return _recover(path, args.output, args.force, in_place=args.in_place)
    except RecordingError as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT


def _info(path: Path, gap_s: float, as_json: bool) -> int:
    import dataclasses

    from gateway.recording.info import format_info, inspect_recording

    info = inspect_recording(path, gap_s=gap_s)
    if as_json:
        d = dataclasses.asdict(info)
        d["path"] = str(info.path)
        print(json.dumps(d, indent=2, default=str))
    else:
        print(format_info(info))
    return 0


def _export(path: Path, fmt: str, out: str | None, topics: list[str] | None) -> int:
    from gateway.errors import AnalysisError
    from gateway.recording.export import (
        MissingExtraError,
        check_format_available,
        export_analyze_csv,
        export_csv,
        export_frames,
    )

    out_dir = Path(out) if out else None
    if fmt != "csv" and topics:
        print(f"--topic: only with --format csv (not {fmt})", file=sys.stderr)
        return EXIT_BAD_INPUT
    try:
        check_format_available(fmt)
    except MissingExtraError as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    say_writing("log export", out_dir or path.parent)
    if fmt == "csv":
        result = export_csv(path, out_dir, topics)
        for topic, (p, rows) in result.files.items():
            print(f"{topic}: {rows} rows -> {p}")
        if not result.files:
            print("no messages to export", file=sys.stderr)
        problem = result.problem
    else:
        try:
            done = export_analyze_csv(path, out_dir) if fmt == "analyze-csv" else None
        except AnalysisError as e:
            print(f"error: {e}", file=sys.stderr)
            return EXIT_BAD_INPUT
        if done is None:
            done = export_frames(path, fmt, out_dir)
        unit = "rows" if fmt == "analyze-csv" else "frames"
        print(f"{fmt}: {done.count} {unit} -> {done.path}")
        if done.skipped:
            print(
                f"warning: {done.skipped} frames not written: {fmt} holds classic data frames "
                "only (FD, remote and error frames left out)",
                file=sys.stderr,
            )
        problem = done.problem
    if problem:
        print(f"warning: {problem}", file=sys.stderr)
    return 0


def recovered_path(path: Path) -> Path:
    """Where ``log recover`` writes by default: ``<stem>.recovered.mcap`` beside ``path``."""
    return path.with_name(f"{path.stem}.recovered{path.suffix or '.mcap'}")


def _recover(path: Path, output: str | None, force: bool, *, in_place: bool = False) -> int:
    from gateway.recording.reader import is_finished
    from gateway.recording.recover import recover

    dst = path if in_place else Path(output) if output else recovered_path(path)
    same = dst.resolve() == path.resolve()
    if force or not is_finished(path):  # else recover() writes nothing and says so
        if not same and dst.exists():
            print(
                f"{dst}: exists, not overwritten (remove it, or give another --output)",
                file=sys.stderr,
            )
            return EXIT_BAD_INPUT
        say_writing("log recover", dst, file=True)
    report = recover(path, None if same else dst, force=force)
    print(report.summary())
    return 0
