"""``report.html``: one self-contained page (PNGs inlined as base64), matplotlib's Agg backend.

Per analysed file: the time series with the segments used; the identification fit; the
residual tests; the Fig 5 analogue (impulse response of the model error with its bounds); the
Fig 6 analogue (1/|Delta| against |T_o| for the old and the new tuning); the delay estimate
(delayest loss curve); k(theta); the old and new gains' set-point steps with the controller
that runs, in closed loop on the identified plant (at the identified delay and the ends of the
delay interval); and the decision on the proposal with its figures (accepted, or REFUSED and
why).
"""

from __future__ import annotations

import base64
import html
import io
import math
from pathlib import Path
from typing import Any

import numpy as np

from gateway.analysis import arx as arxmod


def _png(fig: Any) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90, bbox_inches="tight")
    import matplotlib.pyplot as plt

    plt.close(fig)
    return base64.b64encode(buf.getvalue()).decode("ascii")


def _img(b64: str, alt: str) -> str:
    return f'<figure><img alt="{html.escape(alt)}" src="data:image/png;base64,{b64}"/>' + (
        f"<figcaption>{html.escape(alt)}</figcaption></figure>"
    )


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return "-" if not math.isfinite(v) else f"{v:.5g}"
    return html.escape(str(v))


def _table(rows: list[tuple[str, Any]]) -> str:
    body = "".join(f"<tr><th>{html.escape(k)}</th><td>{_fmt(v)}</td></tr>" for k, v in rows)
    return f"<table>{body}</table>"


def _figures(row: dict[str, Any]) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    arrays = row.get("_arrays", {})
    out: list[str] = []
    fine = arrays.get("fine")
    rec = arrays.get("recording")
    if fine is not None:
        fig, ax = plt.subplots(3, 1, figsize=(10, 6), sharex=True)
        stride = max(1, len(fine) // 4000)
        t = fine.time_s[::stride]
        ax[0].plot(t, fine.current_ma[::stride], lw=0.6)
        ax[0].set_ylabel("current mA")
        ax[1].plot(t, fine.speed_deg_s[::stride], lw=0.6)
        ax[1].set_ylabel("speed deg/s")
        ax[2].plot(t, fine.rate_t_h[::stride], lw=0.6)
        ax[2].set_ylabel("rate t/h")
        ax[2].set_xlabel("time s")
        for a in ax:
            if rec is not None:
                for s in rec.segments:
                    a.axvspan(s.start_s, s.end_s, color="tab:green", alpha=0.12)
            unusable = ~fine.usable[::stride]
            if unusable.any():
                a.fill_between(
                    t,
                    0,
                    1,
                    where=unusable,
                    color="grey",
                    alpha=0.2,
                    transform=a.get_xaxis_transform(),
                )
        fig.suptitle("Recording (green: experiment segments, grey: not used)")
        out.append(_img(_png(fig), "time series and the segments used"))
    a = arrays.get("arx")
    ident = arrays.get("ident")
    if a is not None and ident is not None:
        mask = arrays["ident_mask"]
        est = a["chosen"]
        sim = arxmod.simulate(est.theta, a["y"], a["u"], mask)
        fig, ax = plt.subplots(figsize=(10, 3.2))
        n = min(len(ident), round(120 * ident.rate_hz))
        idx = np.nonzero(mask)[0][:n]
        ax.plot(ident.time_s[idx], a["y"][idx], lw=0.8, label="measured")
        ax.plot(ident.time_s[idx], sim[idx], lw=0.8, label=f"simulated ({est.method.upper()})")
        ax.set_xlabel("time s")
        ax.set_ylabel("speed deg/s")
        ax.legend()
        ax.set_title("Identification fit (first 120 s of the data used)")
        out.append(_img(_png(fig), "identification fit"))
    fr = row.get("arx", {}).get("frequency_response", {})
    if fr.get("status") == "ok" and "model_magnitude" in fr:
        f = np.asarray(fr["freq_hz"], dtype=float)
        fig, ax = plt.subplots(2, 1, figsize=(10, 5), sharex=True)
        ax[0].fill_between(
            f,
            fr["magnitude_lo"],
            fr["magnitude_hi"],
            color="tab:blue",
            alpha=0.2,
            label="Welch estimate, 95 % band",
        )
        ax[0].loglog(f, fr["magnitude"], lw=0.8, color="tab:blue")
        ax[0].loglog(f, fr["model_magnitude"], lw=1.2, color="tab:red", label="chosen model")
        ax[0].set_ylabel("|G| deg/s per mA")
        ax[0].legend()
        ax[1].fill_between(f, fr["phase_lo_deg"], fr["phase_hi_deg"], color="tab:blue", alpha=0.2)
        ax[1].semilogx(f, fr["phase_deg"], lw=0.8, color="tab:blue")
        ax[1].semilogx(f, fr["model_phase_deg"], lw=1.2, color="tab:red")
        ax[1].set_ylabel("phase deg")
        ax[1].set_xlabel("frequency Hz")
        outside = fr.get("model_outside_band_fraction")
        ax[0].set_title(
            "Boom model against the non-parametric estimate"
            + (
                f" (model outside the band at {100 * outside:.0f} % of frequencies)"
                if outside is not None
                else ""
            )
        )
        out.append(_img(_png(fig), "frequency response: model and non-parametric estimate"))
        r = a["resid"]
        fig, ax = plt.subplots(1, 2, figsize=(10, 3))
        ax[0].stem(r.auto_lags, r.auto)
        ax[0].axhspan(-r.bound, r.bound, color="tab:blue", alpha=0.15)
        ax[0].set_title("residual auto-correlation (99 %)")
        ax[1].stem(r.cross_lags, r.cross)
        ax[1].axhspan(-r.bound, r.bound, color="tab:blue", alpha=0.15)
        ax[1].set_title("residual-input cross-correlation (99 %)")
        for x in ax:
            x.set_xlabel("lag (samples)")
        out.append(_img(_png(fig), "residual tests"))
    emb = row.get("embedding")
    if emb is not None and "impulse_bound" in emb:
        fit = arrays.get("embedding")
        fig, ax = plt.subplots(figsize=(7, 3.2))
        lags = np.asarray(emb["impulse_bound_lags"])
        b = np.asarray(emb["impulse_bound"])
        ax.plot(lags, b, "k--", label=f"+-{emb['k_sigma']:g} sigma bound")
        ax.plot(lags, -b, "k--")
        if fit is not None:
            env = np.sqrt(fit.c_eta)
            ax.plot(lags, env, ":", color="grey", label="sqrt(M zeta^k)")
            ax.plot(lags, -env, ":", color="grey")
        ax.set_xlabel("lag k (samples)")
        ax.set_ylabel("deg/s per mA")
        ax.set_title("Fig 5 analogue: impulse-response error bound")
        ax.legend()
        out.append(_img(_png(fig), "Fig 5 analogue"))
    rc = row.get("recheck")
    if rc is not None and "old" not in rc:
        rc = None
    if rc is not None:
        fig, ax = plt.subplots(figsize=(8, 3.6))
        old = rc["old"]["eq18"]
        w = np.asarray(old["omega_rad_s"])
        inv = np.array([np.nan if v is None else v for v in old["one_over_delta"]], dtype=float)
        ax.loglog(w, inv, "k", label="1/|Delta| (data, config nominal)")
        ax.loglog(w, old["t_mag"], label="|T_o| old gains")
        new = rc.get("new", {})
        if new.get("status") == "ok":
            e = new["eq18"]
            invn = np.array([np.nan if v is None else v for v in e["one_over_delta"]], dtype=float)
            ax.loglog(w, invn, "k:", label="1/|Delta| (data, identified nominal)")
            ax.loglog(w, e["t_mag"], label="|T_o| new gains")
        ax.set_xlabel("omega rad/s")
        ax.set_title("Fig 6 analogue: Eq 18 needs |T_o| < 1/|Delta|")
        ax.legend(fontsize=8)
        out.append(_img(_png(fig), "Fig 6 analogue"))
    d = row.get("delay")
    if d is not None and "arx_delay_grid_s" in d:
        fig, ax = plt.subplots(figsize=(7, 3))
        ax.plot(d["arx_delay_grid_s"], d["arx_loss"], ".-")
        ax.axvline(d["delay_s"], color="k", label=f"estimate {d['delay_s']:.3f} s")
        ax.axvspan(*d["delay_interval_s"], color="tab:orange", alpha=0.3, label="interval")
        ax.axvline(d["nominal_delay_s"], color="r", ls="--", label="config")
        ax.set_xlabel("delay s")
        ax.set_ylabel("ARX loss")
        ax.set_title("Delay estimate (delayest-like loss over integer delays)")
        ax.legend(fontsize=8)
        out.append(_img(_png(fig), "delay estimate"))
    g = row.get("gain")
    if g is not None and "angle_bins_deg" in g:
        fig, ax = plt.subplots(figsize=(7, 3))
        km = np.array([np.nan if v is None else v for v in g["k_measured_t_h_per_deg_s"]])
        ax.plot(g["angle_bins_deg"], km, "o", label="measured")
        ax.plot(g["angle_bins_deg"], g["k_eq10_t_h_per_deg_s"], "-", label="Eq 10 (config)")
        ax.set_xlabel("slew angle deg")
        ax.set_ylabel("k t/h per deg/s")
        ax.set_title("Output gain k(theta)")
        ax.legend()
        out.append(_img(_png(fig), "k(theta)"))
    if rc is not None:
        fig, ax = plt.subplots(figsize=(8, 3.2))
        styles = {"identified_delay": "-", "delay_interval_low": ":", "delay_interval_high": "--"}
        step = None
        for which, colour in (("old", "tab:blue"), ("new", "tab:orange")):
            part = rc.get(which, {})
            for name, run in part.get("closed_loop", {}).items():
                if run.get("status") != "ok":
                    continue
                step = run
                ax.plot(
                    run["time_s"],
                    run["rate_t_h"],
                    styles.get(name, "-"),
                    color=colour,
                    lw=1.0,
                    label=f"{which} gains, delay {run['plant_delay_s']:.2f} s",
                )
        if step is not None:
            ax.axhline(step["setpoint_before_t_h"] + step["step_t_h"], color="k", lw=0.5)
        ax.set_xlabel("time from the step s")
        ax.set_ylabel("delivered rate t/h")
        ax.set_title(
            "Set-point step: the controller that runs, closed loop on the identified plant"
        )
        ax.legend(fontsize=7)
        out.append(_img(_png(fig), "old and new closed-loop steps"))
    return out


def _summary(row: dict[str, Any]) -> str:
    items: list[tuple[str, Any]] = [("status", row.get("status"))]
    if row.get("reason"):
        items.append(("reason", row["reason"]))
    d = row.get("delay", {})
    if "delay_s" in d:
        lo, hi = d["delay_interval_s"]
        items += [
            (
                "delay s (config)",
                f"{d['delay_s']:.3f} [{lo:.3f}, {hi:.3f}] ({d['nominal_delay_s']})",
            ),
            ("lag s (config)", f"{d['lag_s']:.3f} ({d['nominal_lag_s']})"),
        ]
    g = row.get("gain", {})
    if "rho_h_L_t_m" in g:
        items.append(
            ("rho h' L t/m (config)", f"{g['rho_h_L_t_m']:.4g} ({g['rho_h_L_nominal_t_m']:.4g})")
        )
    a = row.get("arx", {})
    if "a1" in a:
        items += [
            (
                f"ARX {a['chosen'].upper()} at {a['sample_rate_hz']:g} Hz",
                f"a1 {a['a1']:.4f}+-{a['a1_std']:.4f}, a0 {a['a0']:.4f}+-{a['a0_std']:.4f}, "
                f"b0 {a['b0']:.4f}+-{a['b0_std']:.4f}",
            ),
            (
                "fit % one-step / simulation",
                f"{a['one_step_fit_percent']:.1f} / {a['simulation_fit_percent']:.1f}",
            ),
            ("output-error check", a["output_error_check"]["reason"]),
            (
                "residuals white / independent",
                f"{a['residual_tests']['white']} / {a['residual_tests']['independent_of_input']}",
            ),
        ]
    e = row.get("embedding", {})
    if "M" in e:
        items.append(("M, zeta, sigma_v", f"{e['M']:.4g}, {e['zeta']:.4g}, {e['sigma_v']:.4g}"))
    rc = row.get("recheck", {})
    if rc and "old" not in rc:
        items.append(("re-check", f"{rc.get('status', '?')}: {rc.get('reason', '')}"))
    elif rc:
        o = rc["old"]
        n = rc.get("new", {})
        items.append(
            (
                "eq18_fixed_linear_part old over the data bound: max |T_o Delta|",
                f"{o['eq18']['worst_t_delta']:.3f} "
                f"({'holds' if o['eq18']['satisfied'] else 'VIOLATED'})",
            )
        )
        for k, v in (rc.get("side_by_side") or {}).items():
            items.append(
                (
                    f"eq18_fixed_linear_part over the uncertainty {k}: old / new",
                    f"{v['old']:.4f} / {v['new']:.4f}",
                )
            )
        for which, part in (("old", o), ("new", n)):
            for name, run in part.get("closed_loop", {}).items():
                if run.get("status") != "ok":
                    items.append((f"{which} closed loop {name}", run.get("reason")))
                    continue
                items.append(
                    (
                        f"{which} closed loop, delay {run['plant_delay_s']:.3f} s: "
                        "settling s / overshoot % / IAE t/h s / peak mA / stable",
                        f"{_fmt(run['settling_2pct_s'])} / {_fmt(run['overshoot_percent'])} / "
                        f"{_fmt(run['iae_t_h_s'])} / {_fmt(run['peak_current_ma'])} / "
                        f"{run['stable']}" + (" OVERSPEED" if run["overspeed"] else ""),
                    )
                )
        if n and n.get("status") != "ok":
            items.append(("re-tune", n.get("reason")))
    for w in row.get("warnings", []):
        items.append(("warning", w))
    return _table(items)


def _proposal(decision: dict[str, Any]) -> str:
    refused = decision.get("refused_because") or []
    if not refused:
        head = "Proposal ACCEPTED: every check holds; proposed.yaml written"
    elif decision.get("forced"):
        head = "Proposal REFUSED but FORCED (analyze --force): proposed.yaml written anyway"
    else:
        head = "Proposal REFUSED: no proposed.yaml (see refused.diff)"
    parts = [f"<h2>{html.escape(head)}</h2>"]
    if refused:
        parts.append("<ul>" + "".join(f"<li>{html.escape(r)}</li>" for r in refused) + "</ul>")
    rows: list[tuple[str, Any]] = []
    for name, c in decision.get("checks", {}).items():
        figs = ", ".join(f"{k}={_fmt(v)}" for k, v in c.items() if k not in ("ok", "reason"))
        rows.append((name, ("ok" if c["ok"] else "FAILED") + (f" ({figs})" if figs else "")))
    parts.append(_table(rows))
    return "\n".join(parts)


def write_report(
    rows: list[dict[str, Any]], out_dir: Path, proposal: dict[str, Any] | None = None
) -> Path:
    """Write ``report.html`` into ``out_dir`` (``proposal``: the decision on the proposal,
    :func:`gateway.analysis.proposal.decide`); returns its path."""
    parts = [
        "<!doctype html><html><head><meta charset='utf-8'><title>reclaimer-gateway analysis"
        "</title><style>body{font-family:sans-serif;max-width:1000px;margin:auto}"
        "table{border-collapse:collapse}th,td{border:1px solid #ccc;padding:3px 8px;"
        "text-align:left}figure{margin:1em 0}img{max-width:100%}</style></head><body>",
        "<h1>Re-identification report</h1>",
        "<p>Paper Sections 2 and 4 on this machine's data. Numbers: result.json "
        "(keys in docs/reference/result-json.md). "
        "Bounds are 2-sigma stochastic-embedding bounds.</p>",
    ]
    if proposal is not None:
        parts.append(_proposal(proposal))
    for row in rows:
        parts.append(f"<h2>{html.escape(str(row.get('source')))}</h2>")
        parts.append(_summary(row))
        if row.get("status") == "ok":
            parts.extend(_figures(row))
    parts.append("</body></html>")
    path = out_dir / "report.html"
    path.write_text("\n".join(parts), encoding="utf-8")
    return path


__all__ = ["write_report"]
