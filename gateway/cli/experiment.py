"""``reclaimer-gateway experiment --config F --signal multisine|prbs --duration-s D [--sim]``.

Runs the real gateway (daemon, safety fully active) in MANUAL and adds an excitation to the
operator's manual base current; the recording marks the excitation segments on
``/gateway/experiment``. With ``--sim`` against the simulated reclaimer in simulated time
(fast, recording into ``--out``); otherwise on the configured bus (the operator holds MANUAL
and the base current on the PLC; see docs/commissioning.md).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from gateway.cli.common import (
    EXIT_BAD_INPUT,
    add_bus_arguments,
    add_config_argument,
    load_or_report,
    say_writing,
)

HELP = (
    "identification experiment: the gateway in MANUAL with a multisine or PRBS excitation "
    "on top of the manual current, recorded with segment marks (--sim: simulated plant)"
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments: --config, --signal, --duration-s, --sim, --amplitude-ma, --clock-s,
    --freqs-hz, --base-ma, --out, --seed, --interface, --channel."""
    add_config_argument(parser)
    parser.add_argument("--signal", choices=("multisine", "prbs"), required=True)
    parser.add_argument("--duration-s", type=float, required=True, help="excitation time wanted, s")
    parser.add_argument("--sim", action="store_true", help="against the simulated plant")
    parser.add_argument(
        "--amplitude-ma", type=float, default=1.5, help="excitation amplitude, mA (1.5)"
    )
    parser.add_argument("--clock-s", type=float, default=0.2, help="PRBS clock period, s (0.2)")
    parser.add_argument(
        "--freqs-hz",
        type=float,
        nargs="+",
        default=None,
        help="multisine frequencies, Hz (default: the paper's band 10^-3.25..10^-2.78)",
    )
    parser.add_argument(
        "--base-ma",
        type=float,
        default=2.0,
        help="--sim: the simulated operator's slow-slew manual current, mA (2)",
    )
    parser.add_argument(
        "--out", default=None, help="--sim: recording folder (default: the config's)"
    )
    parser.add_argument("--seed", type=int, default=None, help="--sim: simulator seed")
    add_bus_arguments(parser)


def run(args: argparse.Namespace) -> int:
    """Run the experiment; 0 when the excitation ran its duration, 1 if it stopped early,
    2 for bad arguments or config."""
    from gateway.experiment import PAPER_BAND_HZ, Excitation, run_bus, run_sim

    cfg = load_or_report(args.config)
    if cfg is None:
        return EXIT_BAD_INPUT
    if not args.duration_s > 0:
        print("experiment: --duration-s must be > 0", file=sys.stderr)
        return EXIT_BAD_INPUT
    if not 0 < args.amplitude_ma <= cfg.controller.current_limit_ma:
        print(
            f"experiment: --amplitude-ma must be in (0, {cfg.controller.current_limit_ma:g}] "
            "(controller.current_limit_ma)",
            file=sys.stderr,
        )
        return EXIT_BAD_INPUT
    try:
        exc = Excitation(
            args.signal,
            args.amplitude_ma,
            clock_s=args.clock_s,
            freqs_hz=tuple(args.freqs_hz) if args.freqs_hz else PAPER_BAND_HZ,
        )
    except ValueError as e:
        print(f"experiment: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    tty = sys.stderr.isatty()

    def progress(frac: float) -> None:
        if tty:
            fill = round(30 * frac)
            sys.stderr.write(f"\r[{'#' * fill}{'.' * (30 - fill)}] {100 * frac:5.1f} %")
            sys.stderr.flush()

    if args.sim:
        out = Path(args.out) if args.out else cfg.recording_dir
        say_writing("experiment", out)
        res = run_sim(
            cfg,
            exc,
            args.duration_s,
            out,
            base_ma=args.base_ma,
            progress=progress,
            seed=args.seed,
        )
        if tty:
            sys.stderr.write("\n")
    else:
        from gateway.errors import GatewayError

        say_writing("experiment", cfg.recording_dir)
        try:
            res = run_bus(cfg, exc, args.duration_s, interface=args.interface, channel=args.channel)
        except GatewayError as e:
            print(f"experiment: {e}", file=sys.stderr)
            return EXIT_BAD_INPUT
    for f in res.files:
        print(f"recording: {f}")
    print(
        f"excited {res.excited_s:.1f} s in {res.segments} segment(s), {res.trips} trip(s): "
        f"{res.reason}"
    )
    return 0 if res.excited_s >= args.duration_s - 1e-6 else 1
