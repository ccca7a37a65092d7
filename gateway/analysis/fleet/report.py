"""``fleet-report.html``: one self-contained page (PNG plots inlined) for the whole fleet.

Sections: the flags (what left its band, where, since when); the fleet table of each
machine's latest state; per machine, one plot per trended estimate (values over time with the
analysis's error bars where it reports a standard error, the band shaded, values outside it
in red); the files that failed (with the reason) or that were read with a problem (truncated,
recovered, drops, gaps). See :mod:`gateway.analysis.fleet.trends` for what the bands and flags
mean.
"""

from __future__ import annotations

import base64
import html
import io
import math
import time
from pathlib import Path
from typing import Any

import numpy as np

from gateway.analysis.fleet.trends import TRENDED, MachineTrends

__all__ = ["write_report"]

_DAY_NS = 86_400 * 1_000_000_000


def _png(fig: Any) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=80, bbox_inches="tight")
    return base64.b64encode(buf.getvalue()).decode()


def _plot_machine(mt: MachineTrends) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(TRENDED)
    cols = 3
    rows = math.ceil(n / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 2.6 * rows), squeeze=False)
    flagged = {f.estimate for f in mt.flags}
    for ax, est in zip(axes.flat, TRENDED, strict=False):
        t = mt.t_ns.get(est.column, np.zeros(0))
        v = mt.values.get(est.column, np.zeros(0))
        s = mt.stds.get(est.column, np.zeros(0))
        ax.set_title(est.label + ("  FLAG" if est.column in flagged else ""), fontsize=9,
                     color="crimson" if est.column in flagged else "black")  # fmt: skip
        if v.size == 0:
            ax.text(0.5, 0.5, "no estimates", ha="center", va="center", transform=ax.transAxes)
            continue
        d = (t - t[0]) / _DAY_NS
        band = mt.bands.get(est.column)
        if band is not None:
            ax.axhspan(band.lo, band.hi, color="tab:green", alpha=0.15, lw=0)
            ax.axhline(band.centre, color="tab:green", lw=0.8)
            out = (v < band.lo) | (v > band.hi)
        else:
            out = np.zeros(v.shape, dtype=bool)
        err = np.where(np.isfinite(s), 2.0 * s, 0.0) if s.size else None
        ax.errorbar(d, v, yerr=err, fmt="o-", ms=3, lw=0.8, color="tab:blue", ecolor="0.6")
        if out.any():
            ax.plot(d[out], v[out], "o", color="crimson", ms=5)
        ax.set_xlabel(f"days since {time.strftime('%Y-%m-%d', time.gmtime(t[0] // 10**9))}",
                      fontsize=8)  # fmt: skip
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[n:]:
        ax.axis("off")
    fig.tight_layout()
    out_png = _png(fig)
    plt.close(fig)
    return out_png


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return "-" if not math.isfinite(v) else f"{v:.4g}"
    return html.escape(str(v))


def write_report(
    path: Path,
    table_rows: list[dict[str, Any]],
    trends: list[MachineTrends],
    failures: list[dict[str, Any]],
    *,
    title: str = "Reclaimer fleet re-identification",
) -> Path:
    """Write the report to ``path`` (returned)."""
    flags = [f for mt in trends for f in mt.flags]
    parts = [
        "<!doctype html><html><head><meta charset='utf-8'>",
        f"<title>{html.escape(title)}</title><style>",
        "body{font-family:sans-serif;margin:1.5em;max-width:1300px}"
        "table{border-collapse:collapse;font-size:12px}td,th{border:1px solid #ccc;"
        "padding:2px 6px;text-align:right}th{background:#eee}td.l{text-align:left}"
        ".flag{color:crimson}.ok{color:green}",
        "</style></head><body>",
        f"<h1>{html.escape(title)}</h1>",
        f"<p>{len(table_rows)} recordings of {len(trends)} machines; generated "
        f"{time.strftime('%Y-%m-%d %H:%M:%SZ', time.gmtime())}. A flag means an estimate "
        "left its band (the machine's first days, widened to what matters for the "
        "controller) for consecutive recordings, or a recording failed the robust criterion "
        "(Eq 18).</p>",
        "<h2>Flags</h2>",
    ]
    if flags:
        parts.append("<ul>")
        for f in flags:
            parts.append(
                f"<li class='flag' data-machine='{html.escape(f.machine)}' "
                f"data-estimate='{html.escape(f.estimate)}'><b>{html.escape(f.machine)}</b>: "
                f"{html.escape(f.message)}</li>"
            )
        parts.append("</ul>")
    else:
        parts.append("<p class='ok'>No flags: every estimate of every machine is in its band.</p>")
    # fleet table: latest usable row per machine
    cols = ["day", "status", "delay_s", "lag_s", "gain_ratio", "boom_dc_gain_deg_s_per_ma",
            "a1", "a0", "b0", "eq18_worst_t_delta", "eq18_satisfied"]  # fmt: skip
    parts.append("<h2>Fleet: latest state</h2><table><tr><th>machine</th><th>flags</th>")
    parts += [f"<th>{c}</th>" for c in cols]
    parts.append("</tr>")
    for mt in trends:
        mine = [r for r in table_rows if r["machine"] == mt.machine]
        latest = max(mine, key=lambda r: (r["status"] == "ok", r["start_ns"]), default=None)
        if latest is None:
            continue
        nflag = ", ".join(sorted({f.estimate for f in mt.flags})) or "-"
        parts.append(
            f"<tr><td class='l'>{html.escape(mt.machine)}</td>"
            f"<td class='l{' flag' if mt.flags else ''}'>{html.escape(nflag)}</td>"
        )
        parts += [f"<td>{_fmt(latest.get(c))}</td>" for c in cols]
        parts.append("</tr>")
    parts.append("</table>")
    for mt in trends:
        parts.append(f"<h2>{html.escape(mt.machine)}</h2>")
        parts.append(
            f"<img alt='trends of {html.escape(mt.machine)}' "
            f"src='data:image/png;base64,{_plot_machine(mt)}'>"
        )
    problems = [
        r for r in table_rows
        if r["status"] != "ok" or r["problem"] or r["drops"] or r["gaps"] or r["recovered"]
    ]  # fmt: skip
    parts.append("<h2>Files that failed</h2>")
    if failures:
        parts.append("<table><tr><th>file</th><th>reason</th></tr>")
        for e in failures:
            parts.append(
                f"<tr><td class='l'>{html.escape(e['path'])}</td>"
                f"<td class='l'>{html.escape(e['reason'])}</td></tr>"
            )
        parts.append("</table>")
    else:
        parts.append("<p>None.</p>")
    parts.append("<h2>Recordings with data-quality notes</h2>")
    if problems:
        parts.append(
            "<table><tr><th>file</th><th>machine</th><th>day</th><th>status</th>"
            "<th>gaps</th><th>drops</th><th>recovered</th><th>note</th></tr>"
        )
        for r in problems:
            note = r["problem"] or r["reason"] or r["warnings"]
            parts.append(
                f"<tr><td class='l'>{html.escape(r['path'])}</td><td>{_fmt(r['machine'])}</td>"
                f"<td>{_fmt(r['day'])}</td><td>{_fmt(r['status'])}</td><td>{r['gaps']}</td>"
                f"<td>{r['drops']}</td><td>{r['recovered']}</td>"
                f"<td class='l'>{html.escape(note)}</td></tr>"
            )
        parts.append("</table>")
    else:
        parts.append("<p>None.</p>")
    parts.append("</body></html>")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(parts), encoding="utf-8")
    return path
