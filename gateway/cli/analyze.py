"""``reclaimer-gateway analyze FILE_OR_DIR... --config F --out DIR``: re-identify from recordings.

Estimates the delay, lag, output gain, boom ARX model, Laguerre form and the stochastic-
embedding bound on |Delta|; re-checks Eq 18 for the controller in use and re-tunes; writes
``result.json``, ``proposed.yaml`` (+ ``proposed.diff``) and ``report.html`` into DIR.

A proposal that would be less robust than the config in force, whose model fails the residual
tests, that comes from too little data, or whose gains are unstable in closed loop where the
old ones are not is refused (:mod:`gateway.analysis.proposal`): no ``proposed.yaml``, its diff
in ``refused.diff`` headed REFUSED, the figures printed either way; ``--force`` writes it.

Exit 0 when every file was analysed and the proposal (if any) holds or is forced; 2 for a bad
input, a file that is not identifiable (the others are still analysed and written) or a
refused proposal.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from gateway.cli.common import EXIT_BAD_INPUT

HELP = (
    "identify the plant from recordings or CSV exports (paper Sections 2 and 4): delay, lag, "
    "gain, ARX, Laguerre, stochastic-embedding bound; Eq 18 re-check, re-tune, proposed.yaml"
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments: inputs, --config, --out, --no-retune, --no-report, -p, -m, --seed, --force."""
    parser.add_argument(
        "inputs",
        nargs="+",
        help="recordings (.mcap), CSV exports, frame logs (.blf .asc .trc .log .mf4) or folders",
    )
    parser.add_argument(
        "--config",
        default=None,
        help=(
            "config for files that carry none (CSV, log exports, frame logs: its DBC, node "
            "ids and encoder counts per turn decode them); a recording's own config wins"
        ),
    )
    parser.add_argument("--out", required=True, help="output folder (created if missing)")
    parser.add_argument("--no-retune", action="store_true", help="skip the re-tune")
    parser.add_argument("--no-report", action="store_true", help="skip report.html")
    parser.add_argument("-p", type=int, default=5, help="Laguerre order p (5)")
    parser.add_argument("-m", type=int, default=30, help="embedding length m (30)")
    parser.add_argument("--seed", type=int, default=0, help="optimiser seed (0)")
    parser.add_argument(
        "--force",
        action="store_true",
        help="write proposed.yaml even when the proposal is refused (less robust, failed "
        "residual tests, too little data); the refusal is still reported",
    )


def run(args: argparse.Namespace) -> int:
    """Analyse; 0 if every file was analysed and no proposal was refused (or --force), 2
    otherwise."""
    from gateway.analysis.pipeline import AnalysisOptions
    from gateway.analysis.run import run as run_analysis
    from gateway.cli.common import load_or_report, say_writing
    from gateway.errors import AnalysisError

    cfg = load_or_report(args.config)
    if cfg is None:
        return EXIT_BAD_INPUT
    if not (1 <= args.p <= 20 and 2 <= args.m <= 500):
        print("analyze: need 1 <= p <= 20 and 2 <= m <= 500", file=sys.stderr)
        return EXIT_BAD_INPUT
    say_writing("analyze", Path(args.out))
    opts = AnalysisOptions(p=args.p, m=args.m, retune=not args.no_retune, seed=args.seed)
    try:
        outcome = run_analysis(
            args.inputs, cfg, Path(args.out), opts, report=not args.no_report, force=args.force
        )
    except AnalysisError as e:
        print(f"analyze: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    for row in outcome.rows:
        for w in row.get("warnings", []):
            print(f"warning: {w}", file=sys.stderr)
    if outcome.proposal is not None:
        from gateway.analysis.proposal import figures_lines

        for line in figures_lines(outcome.proposal):
            print(line.removeprefix("# "))
    for p in outcome.problems:
        print(f"analyze: {p}", file=sys.stderr)
    for label, path in (
        ("result", outcome.result_path),
        ("proposed config", outcome.proposed_path),
        (
            "diff (REFUSED)"
            if outcome.proposal is not None and outcome.proposed_path is None
            else "diff",
            outcome.diff_path,
        ),
        ("report", outcome.report_path),
    ):
        if path is not None:
            print(f"{label}: {path}")
    return outcome.exit_code
