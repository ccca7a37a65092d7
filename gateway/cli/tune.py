"""``reclaimer-gateway tune --config F``: tune the PID primary for the config's nominal model.

Prints the gains (rounded down to 4 significant digits, as they would go into the YAML), the worst
robust value max|T_o Delta| of the rounded gains over the whole delay-mismatch interval and the
lag mismatch around ``plant.measurement_lag_s``, with the frequency, delay mismatch and true lag
structure where it occurs, the ITAE of
the nominal step response and its step metrics, and a ``controller:`` snippet for the config.
With ``--delta-from result.json`` the design is against the wider of the data's bound (its
delay interval and lags) and the uncertainty in force, and the worst case printed is that of
the data: the true delay mismatch and lag structure where max|T_o Delta| is reached.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from typing import TYPE_CHECKING

from gateway.cli.common import EXIT_BAD_INPUT, add_config_argument, load_or_report

if TYPE_CHECKING:
    from gateway.analysis.recheck import FloatArray, Uncertainty

HELP = (
    "tune the Smith predictor's PID (K_o) for the config's nominal model: min ITAE subject "
    "to max|T_o Delta| <= margin (paper Eq 18) and the current limit"
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments: --config, --theta-op-deg, --margin, --delay-mismatch-s, --step-t-h, --seed."""
    add_config_argument(parser)
    parser.add_argument(
        "--theta-op-deg", type=float, default=45.0, help="linearisation angle, deg (45)"
    )
    parser.add_argument(
        "--margin",
        type=float,
        default=None,
        help="bound on max|T_o Delta|, < 1 (default: controller.design_margin)",
    )
    parser.add_argument(
        "--delay-mismatch-s",
        type=float,
        default=None,
        help="design delay mismatch dT in s (default: controller.design_delay_mismatch_s)",
    )
    parser.add_argument(
        "--step-t-h", type=float, default=500.0, help="set-point step of the design, t/h (500)"
    )
    parser.add_argument("--seed", type=int, default=0, help="optimiser seed (0)")
    parser.add_argument(
        "--delta-from",
        default=None,
        metavar="RESULT_JSON",
        help="design against the wider of the |Delta| bound found from data (analyze's "
        "result.json: its delay interval and lags) and Eq 32 with --delay-mismatch-s",
    )


def _sig(x: float, digits: int = 4) -> float:
    """``x`` rounded to ``digits`` significant digits."""
    return float(f"{x:.{digits}g}")


def _sig_down(x: float, digits: int = 4) -> float:
    """``x >= 0`` rounded *down* to ``digits`` significant digits (gains: never hotter)."""
    import math

    if x <= 0.0:
        return 0.0
    scale = 10.0 ** (math.floor(math.log10(x)) - digits + 1)
    return float(f"{math.floor(x / scale * (1 + 1e-12)) * scale:.{digits}g}")


def _magnitude(f: Callable[[FloatArray], Uncertainty]) -> Callable[[FloatArray], FloatArray]:
    """|Delta| per frequency of the uncertainty ``f`` gives on a grid (rad/s)."""

    def g(w: FloatArray) -> FloatArray:
        return f(w).delta_mag

    return g


def run(args: argparse.Namespace) -> int:
    """Tune and print; 0 on success, 2 for a bad config or infeasible constraints."""
    from dataclasses import replace

    import numpy as np

    from gateway.control.design import (
        CHECK_POINTS,
        design_frequencies,
        nominal_loop,
        robust_check,
        robust_check_pid,
        step_metrics,
        tune,
    )
    from gateway.control.model import NominalModel
    from gateway.control.pid import PidGains, PidParams
    from gateway.errors import ControlError

    cfg = load_or_report(args.config)
    if cfg is None:
        return EXIT_BAD_INPUT
    if args.margin is None:
        args.margin = cfg.controller.design_margin
    if args.delay_mismatch_s is None:
        args.delay_mismatch_s = cfg.controller.design_delay_mismatch_s
    if not 0 < args.margin < 1:
        print(f"--margin: must be in (0, 1) (got {args.margin:g})", file=sys.stderr)
        return EXIT_BAD_INPUT
    if args.delay_mismatch_s is not None and args.delay_mismatch_s < 0:
        print("--delay-mismatch-s: must be >= 0", file=sys.stderr)
        return EXIT_BAD_INPUT
    uncertainty = None
    if args.delta_from is not None:
        import json

        from gateway.analysis.recheck import uncertainty_from_result

        try:
            with open(args.delta_from, encoding="utf-8") as fh:
                doc = json.load(fh)
            wider = uncertainty_from_result(doc, cfg, args.delay_mismatch_s)
            uncertainty = _magnitude(wider)
        except (OSError, ValueError, ControlError, KeyError, TypeError) as e:
            print(f"--delta-from: {args.delta_from}: {e}", file=sys.stderr)
            return EXIT_BAD_INPUT
    try:
        model = NominalModel.from_config(cfg)
        template = PidParams.from_config(cfg)
        result = tune(
            model,
            template,
            theta_op_deg=args.theta_op_deg,
            margin=args.margin,
            delay_mismatch_s=args.delay_mismatch_s,
            step_t_h=args.step_t_h,
            seed=args.seed,
            measurement_lag_s=float(cfg.plant.measurement_lag_s),
            uncertainty=uncertainty,
        )
        g = result.gains
        rounded = replace(
            result.params,
            gains=PidGains(
                kp_ma_per_t_h=_sig_down(g.kp_ma_per_t_h),
                ki_ma_per_t_h_s=_sig_down(g.ki_ma_per_t_h_s),
                kd_ma_s_per_t_h=_sig_down(g.kd_ma_s_per_t_h),
                derivative_filter_s=_sig(g.derivative_filter_s),
            ),
            antiwindup_tracking_s=_sig(result.recommended_tracking_s),
        )
        if uncertainty is None:
            check = robust_check_pid(
                rounded,
                model,
                result.theta_op_deg,
                result.delay_mismatch_s,
                measurement_lag_s=result.measurement_lag_s,
            )
        else:
            w = design_frequencies(1.0 / rounded.period_s, CHECK_POINTS)
            loop = nominal_loop(rounded, model, result.theta_op_deg)
            bound = wider(w)
            check = robust_check(loop.complementary_sensitivity(w), bound.delta_mag, w)
            i = int(np.argmax(check.t_delta))
            lo, hi = bound.dt_interval_s
            check = replace(
                check,
                delay_worst_s=float(bound.delay_s[i]),
                true_lags_worst_s=bound.true_lags_s[i],
                delay_mismatch_s=max(abs(lo), abs(hi)),
            )
    except ControlError as e:
        print(f"tune: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT

    step = step_metrics(nominal_loop(rounded, model, result.theta_op_deg), args.step_t_h)
    wider_interval = (
        wider(design_frequencies(1.0 / rounded.period_s, 2)).dt_interval_s
        if uncertainty is not None
        else (-result.delay_mismatch_s, result.delay_mismatch_s)
    )
    rg = rounded.gains
    out = sys.stdout
    out.write(
        f"# nominal model: loop {1 / rounded.period_s:g} Hz, delay {model.delay_s:g} s, "
        f"theta_op {result.theta_op_deg:g} deg, "
        f"P_o static gain {result.plant_gain_t_h_per_ma:.4g} t/h per mA\n"
    )
    out.write(
        f"# design: max|T_o Delta| <= {result.margin:g}, Delta = "
        + (
            f"Eq 32 (z^+k) with a delay mismatch anywhere in +-{result.delay_mismatch_s:.4g} s, "
            f"modelled lag {result.measurement_lag_s:g} s against its split into two lags"
            if uncertainty is None
            else f"the wider of the data bound of {args.delta_from} (its delay interval and "
            f"lags) and Eq 32 with +-{args.delay_mismatch_s:g} s and the lag splits: every "
            f"delay mismatch in [{wider_interval[0]:.4g}, {wider_interval[1]:.4g}] s"
        )
        + "; current limit "
        f"{rounded.current_limit_ma:g} mA for a {args.step_t_h:g} t/h step\n"
    )
    out.write(f"kp_ma_per_t_h: {rg.kp_ma_per_t_h:.4g}\n")
    out.write(f"ki_ma_per_t_h_s: {rg.ki_ma_per_t_h_s:.4g}\n")
    out.write(f"kd_ma_s_per_t_h: {rg.kd_ma_s_per_t_h:.4g}\n")
    out.write(f"derivative_filter_s: {rg.derivative_filter_s:.4g}\n")
    out.write(f"antiwindup_tracking_s: {rounded.antiwindup_tracking_s:.4g}\n")
    out.write(f"worst_robust_margin: {check.worst:.4f}  # max|T_o Delta| (< 1 required)\n")
    out.write(f"worst_at_rad_s: {check.omega_worst_rad_s:.4g}\n")
    out.write(f"worst_at_delay_mismatch_s: {check.delay_worst_s:.4g}  # true minus nominal delay\n")
    lags = ", ".join(f"{t:.4g}" for t in check.true_lags_worst_s)
    out.write(f"worst_at_true_lags_s: [{lags}]  # vs modelled {result.measurement_lag_s:g} s\n")
    out.write(
        f"itae_t_h_s2: {step.itae_t_h_s2:.4g}  # nominal delay-free step "
        f"({step.itae_norm_s2:.4g} s^2 per unit step)\n"
    )
    out.write(f"rise_10_90_s: {step.rise_s:.3g}\n")
    out.write(f"settling_2pct_s: {step.settling_s:.3g}\n")
    out.write(f"overshoot_pct: {100 * step.overshoot:.3g}\n")
    out.write(f"peak_current_ma: {step.peak_current_ma:.4g}\n")
    if not check.worst <= result.margin * 1.01:
        print(
            f"tune: rounded gains give max|T_o Delta| = {check.worst:.4f} > {result.margin:g}",
            file=sys.stderr,
        )
    return 0
