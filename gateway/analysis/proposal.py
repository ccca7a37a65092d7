"""Whether a re-tune may be proposed: the checks, the refusal reasons and the figures.

A proposal (``proposed.yaml``) is written only when every check below holds, unless
``analyze --force``; the figures are reported either way (``result.json`` ``proposal``,
``report.html``, the diff).

``retune``
    The re-tune found gains (``recheck.new.status == "ok"``).
``robust_in_force``
    Never less robust: over the uncertainty in force (Eq 32, every delay mismatch in
    ``+-controller.design_delay_mismatch_s``, the lag splits), max|T_o Delta| of the new gains
    is at most that of the gains in force and at most ``controller.design_margin``.
``robust_wider``
    Over the wider of the uncertainty in force and the data's (see
    :func:`gateway.analysis.recheck.recheck`), max|T_o Delta| of the new gains is at most
    ``controller.design_margin``.
``residual_tests``
    The chosen ARX model's residuals pass the whiteness and the input-independence tests
    (``arx.residual_tests.passed``), or else the residuals of that model plus the embedding's
    undermodelling FIR are independent of the input (``embedding.residual_tests``): see
    :func:`residuals_passed`.
``data_length``
    Enough usable identification data. Sample correlations are trustworthy up to lags of a
    quarter of the record (Box and Jenkins, *Time Series Analysis*, Sec 2.1.6), and the
    analysis correlates over lags up to the longest of: the delay search range
    (``AnalysisOptions.delay_max_s``), the upper end of the delay interval plus
    ``LAG_SETTLED`` lag time constants (the output's whole response to an input), and the
    embedding length ``m`` at the identification rate. So the usable data must last at least
    ``RECORD_PER_LAG`` = 4 times that longest lag (120 s with the defaults).
``closed_loop``
    The controller that runs, with the new gains, is stable (and does not reach the overspeed
    trip) in closed loop on the identified plant at every delay where the gains in force are.
``closed_loop_performance``
    Not slower for nothing: on the identified plant at the identified delay, the new gains'
    IAE of the set-point step is at most ``IAE_TOLERANCE`` times that of the gains in force;
    or else the gains in force are not robust there (max|T_o Delta| over the wider
    uncertainty above ``controller.design_margin``), and the slower response is the price of
    robustness, said in the figures (``price_of_robustness``).

Units: s, dimensionless ratios.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from gateway.analysis.closedloop_check import LAG_SETTLED

if TYPE_CHECKING:
    from gateway.analysis.pipeline import AnalysisOptions

RECORD_PER_LAG = 4.0
"""Record length per longest correlation lag (Box and Jenkins: lags up to N/4)."""
IAE_TOLERANCE = 1.10
"""The new gains' step IAE on the identified plant may exceed the old's by 10 % (the
closed-loop runs are noise free; this is the slack for a re-tune that trades a little speed
for robustness where the gains in force are robust too)."""


def _check(ok: bool, reason: str, **figures: Any) -> dict[str, Any]:
    return {"ok": bool(ok), **figures, **({} if ok else {"reason": reason})}


def required_length_s(row: dict[str, Any], options: AnalysisOptions) -> tuple[float, float]:
    """``(required usable data s, longest correlation lag s)`` of the ``data_length`` rule."""
    d = row.get("delay", {})
    a = row.get("arx", {})
    rate = float(a.get("sample_rate_hz") or 0.0)
    lag = float(options.delay_max_s)
    if "delay_interval_s" in d:
        lags = [float(v) for v in d.get("lag_time_constants_s", [])]
        lag = max(lag, float(d["delay_interval_s"][1]) + LAG_SETTLED * sum(lags))
    if rate > 0:
        lag = max(lag, options.m / rate)
    return RECORD_PER_LAG * lag, lag


def usable_length_s(row: dict[str, Any]) -> float | None:
    """Usable identification data of ``row`` (s), None if unknown."""
    a = row.get("arx", {})
    n, rate = a.get("usable_samples"), a.get("sample_rate_hz")
    if n is None or not rate:
        return None
    return float(n) / float(rate)


def residuals_passed(row: dict[str, Any]) -> tuple[bool, dict[str, Any]]:
    """Whether the residual tests that decide passed, and their booleans.

    The robust design relies on the nominal model *plus* the bound on Delta, not on the
    nominal ARX(2,1) alone: a plant the ARX(2,1) undermodels (the paper's premise) fails the
    nominal model's tests, and that is what the embedding's bound is for. So the check passes
    when the nominal model's residuals pass both tests, or else when the residuals of the
    nominal model plus the embedding's undermodelling FIR are independent of the input
    (``embedding.residual_tests``, Bartlett band): then the bound describes how the current
    moves the boom. Coloured noise alone (their whiteness failing) does not refuse: the
    standard errors and the bound's noise term are the HAC ones.
    """
    rt = row.get("arx", {}).get("residual_tests", {})
    white = rt.get("white")
    indep = rt.get("independent_of_input")
    nominal = rt.get("passed")
    if nominal is None:
        nominal = bool(white) and bool(indep)
    ut = row.get("embedding", {}).get("residual_tests", {})
    unc_indep = ut.get("independent_of_input")
    passed = bool(nominal) or bool(unc_indep)
    return passed, {
        "white": white,
        "independent_of_input": indep,
        "nominal_passed": bool(nominal),
        "with_delta_independent_of_input": unc_indep,
        "with_delta_white": ut.get("white"),
        "passed": passed,
    }


def decide(row: dict[str, Any], options: AnalysisOptions, *, force: bool = False) -> dict[str, Any]:
    """The checks of the module doc for one analysed ``row`` (with its ``recheck``).

    Returns ``{"written": bool, "forced": bool, "refused_because": [one line each],
    "checks": {name: {"ok": bool, figures..., "reason"?}}}``; ``written`` is whether a
    ``proposed.yaml`` is to be written (every check holds, or ``force``).
    """
    rc = row.get("recheck", {})
    new = rc.get("new", {})
    old = rc.get("old", {})
    checks: dict[str, dict[str, Any]] = {}
    ok_new = new.get("status") == "ok"
    checks["retune"] = _check(
        ok_new, f"the re-tune failed: {new.get('reason', 'no re-tune')}", status=new.get("status")
    )
    margin = float(rc.get("design_margin", new.get("design_margin", 0.0)) or 0.0)
    if ok_new:
        of = old["eq18_fixed_linear_part"]["in_force"]["worst_t_delta"]
        nf = new["eq18_fixed_linear_part"]["in_force"]["worst_t_delta"]
        limit = min(of, margin)
        checks["robust_in_force"] = _check(
            nf <= limit,
            f"less robust than the config in force: max|T_o Delta| over the uncertainty in "
            f"force {nf:.4f} > {limit:.4f} (old gains {of:.4f}, design_margin {margin:g})",
            old=of,
            new=nf,
            design_margin=margin,
        )
        ow = old["eq18_fixed_linear_part"]["wider"]["worst_t_delta"]
        nw = new["eq18_fixed_linear_part"]["wider"]["worst_t_delta"]
        checks["robust_wider"] = _check(
            nw <= margin,
            f"max|T_o Delta| over the wider uncertainty {nw:.4f} > design_margin {margin:g}",
            old=ow,
            new=nw,
            design_margin=margin,
        )
        worse = []
        for name, o in old.get("closed_loop", {}).items():
            n = new.get("closed_loop", {}).get(name, {})
            if o.get("stable") and (not n.get("stable") or n.get("overspeed")):
                worse.append(f"{name} ({n.get('plant_delay_s', o.get('plant_delay_s')):.3f} s)")
        skipped = bool(rc.get("closed_loop_skipped"))
        checks["closed_loop"] = _check(
            not worse and not skipped,
            "the closed-loop recheck was not run (AnalysisOptions.closed_loop is off)"
            if skipped
            else "in closed loop on the identified plant the new gains are unstable or trip "
            "where the old ones are not: " + ", ".join(worse),
            worse_at=worse,
            run=not skipped,
        )
        checks["closed_loop_performance"] = _performance_check(old, new, skipped, margin)
    passed, tests = residuals_passed(row)
    checks["residual_tests"] = _check(
        passed,
        "the residual tests fail (nominal model: white {white}, independent of the input "
        "{independent_of_input}; with the undermodelling FIR: independent of the input "
        "{with_delta_independent_of_input}): the model and its bound do not explain how the "
        "current moves the boom".format(**tests),
        **tests,
    )
    usable = usable_length_s(row)
    need, lag = required_length_s(row, options)
    checks["data_length"] = _check(
        usable is not None and usable >= need,
        f"too little data: {usable if usable is not None else 0.0:.1f} s usable, need "
        f"{need:.1f} s ({RECORD_PER_LAG:g} x the longest correlation lag {lag:.1f} s)",
        usable_s=usable,
        required_s=need,
        longest_lag_s=lag,
    )
    refused = [c["reason"] for c in checks.values() if not c["ok"]]
    return {
        "written": ok_new and (not refused or force),
        "forced": bool(force and refused and ok_new),
        "refused_because": refused,
        "checks": checks,
        "side_by_side": rc.get("side_by_side"),
    }


def _performance_check(
    old: dict[str, Any], new: dict[str, Any], skipped: bool, margin: float
) -> dict[str, Any]:
    """The ``closed_loop_performance`` check (see the module doc)."""
    o = old.get("closed_loop", {}).get("identified_delay", {})
    n = new.get("closed_loop", {}).get("identified_delay", {})
    if skipped or not o or not n:
        # Nothing to compare: the ``closed_loop`` check refuses for it.
        return _check(True, "", run=False)
    figures = {
        f"{who}_{key}": float(run[key])
        for who, run in (("old", o), ("new", n))
        for key in ("iae_t_h_s", "settling_2pct_s", "overshoot_percent")
        if run.get(key) is not None
    }
    old_iae, new_iae = o.get("iae_t_h_s"), n.get("iae_t_h_s")
    if not o.get("stable") or old_iae is None or new_iae is None:
        return _check(bool(n.get("stable")), "the new gains are not stable", **figures)
    ratio = float(new_iae) / max(float(old_iae), 1e-9)
    old_wider = old.get("eq18_fixed_linear_part", {}).get("wider", {}).get("worst_t_delta")
    price = old_wider is not None and float(old_wider) > margin
    return _check(
        ratio <= IAE_TOLERANCE or price,
        f"slower than the config in force for no robustness gained: on the identified plant "
        f"the set-point step's IAE is {ratio:.2f} x that of the gains in force (tolerance "
        f"{IAE_TOLERANCE:g}), and the gains in force are robust there too",
        iae_ratio=ratio,
        price_of_robustness=bool(price and ratio > IAE_TOLERANCE),
        **figures,
    )


def figures_lines(decision: dict[str, Any]) -> list[str]:
    """The decision as ``# ...`` comment lines (head of the diff files)."""
    lines = []
    if decision["refused_because"]:
        head = "FORCED past its refusal (analyze --force)" if decision["forced"] else "REFUSED"
        lines.append(f"# {head}:")
        lines += [f"#   - {r}" for r in decision["refused_because"]]
    else:
        lines.append("# ACCEPTED: every check holds")
    sbs = decision.get("side_by_side") or {}
    if sbs:
        lines.append("# max|T_o Delta| (Eq 18, fixed linear part)  old     new")
        for k, v in sbs.items():
            lines.append(f"#   over the uncertainty {k:<10}         {v['old']:.4f}  {v['new']:.4f}")
    for name, c in decision["checks"].items():
        figs = ", ".join(
            f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}"
            for k, v in c.items()
            if k not in ("ok", "reason")
        )
        lines.append(f"# check {name}: {'ok' if c['ok'] else 'FAILED'} ({figs})")
    return lines


__all__ = [
    "IAE_TOLERANCE",
    "RECORD_PER_LAG",
    "decide",
    "figures_lines",
    "required_length_s",
    "residuals_passed",
    "usable_length_s",
]
