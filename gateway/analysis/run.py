"""``analyze`` end to end: files -> rows -> pooled -> proposed.yaml + diff -> result.json
-> report.html. The CLI (:mod:`gateway.cli.analyze`) is a thin shell around :func:`run`.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, TextIO

import yaml

from gateway.analysis.inputs import expand_inputs
from gateway.analysis.pipeline import AnalysisOptions, analyze_file
from gateway.analysis.result import pool, write_result
from gateway.errors import ConfigError, ControlError

if TYPE_CHECKING:
    from gateway.config import GatewayConfig


class Progress:
    """A one-line progress bar on ``stream`` (stderr), drawn only when it is a terminal."""

    def __init__(self, total: int, stream: TextIO | None = None) -> None:
        self.total = max(total, 1)
        self.stream = stream if stream is not None else sys.stderr
        self.enabled = bool(getattr(self.stream, "isatty", lambda: False)())
        self.done = 0
        self.label = ""

    def update(self, label: str) -> None:
        """Redraw with ``label`` (file and stage)."""
        self.label = label
        if not self.enabled:
            return
        width = 30
        fill = round(width * self.done / self.total)
        self.stream.write(
            f"\r[{'#' * fill}{'.' * (width - fill)}] {self.done}/{self.total} {label[:60]:<60}"
        )
        self.stream.flush()

    def step(self) -> None:
        """One file finished."""
        self.done += 1
        self.update(self.label)

    def close(self) -> None:
        if self.enabled:
            self.stream.write("\n")
            self.stream.flush()


@dataclass
class RunOutcome:
    """Paths written, per-file rows, problems (one line each), the decision on the proposal
    and the exit code (2 when anything went wrong, a refused proposal included)."""

    rows: list[dict[str, Any]]
    result_path: Path | None = None
    proposed_path: Path | None = None
    diff_path: Path | None = None
    report_path: Path | None = None
    problems: list[str] = field(default_factory=list)
    stage_times_s: dict[str, float] = field(default_factory=dict)
    proposal: dict[str, Any] | None = None
    """The decision on the proposal (:func:`gateway.analysis.proposal.decide`), None if
    there was no re-tune."""

    @property
    def exit_code(self) -> int:
        return 2 if self.problems else 0


def _free_path(path: Path) -> Path:
    """``path`` if free, else ``stem.N.suffix`` for the first free N (never overwrite)."""
    if not path.exists():
        return path
    n = 1
    while True:
        cand = path.with_name(f"{path.stem}.{n}{path.suffix}")
        if not cand.exists():
            return cand
        n += 1


def _schema_for(cfg: GatewayConfig, data: dict[str, Any]) -> type[GatewayConfig]:
    """The schema that loads ``data``: ``cfg``'s, or the simulator's when ``data`` carries a
    ``sim:`` section that ``cfg``'s schema does not know (a recorded simulated run)."""
    schema = type(cfg)
    if "sim" in data and "sim" not in schema.model_fields:
        from gateway.sim.composed import SimGatewayConfig

        return SimGatewayConfig
    return schema


def write_proposal(
    cfg: GatewayConfig,
    row: dict[str, Any],
    out_dir: Path,
    decision: dict[str, Any] | None = None,
) -> tuple[Path | None, Path, list[str]]:
    """Write ``proposed.yaml`` (validated like ``check-config``) and ``proposed.diff``; or,
    for a refused ``decision`` (:func:`gateway.analysis.proposal.decide`), only
    ``refused.diff``, headed REFUSED with the reasons.

    The proposal keeps every section of the config in use (``sim:`` included, from the
    recorded config text when the recording's schema left it out) and loads with the schema
    that section needs. Relative paths of the config in use are made absolute so the proposal
    resolves them the same wherever it is. The proposal is checked as ``check-config`` checks
    it (the schema, then the DBC file and the recording directory against this machine), so a
    written proposal is one ``run`` starts with. Never overwrites: an existing name gets a
    ``.N`` suffix. Each diff starts with the decision and its figures (``# ...`` lines).

    Returns ``(proposed.yaml or None, the diff, the diff lines)``.

    Raises:
        ControlError: nothing to propose; ConfigError: the proposal does not validate.
    """
    from gateway.analysis.proposal import figures_lines
    from gateway.analysis.recheck import base_document, config_diff, proposed_config
    from gateway.config import load_config
    from gateway.preflight import dbc_problems, recording_problems

    old = base_document(cfg, row)
    new = proposed_config(cfg, row)
    new["dbc"]["path"] = str(cfg.dbc_path)
    new["recording"]["directory"] = str(cfg.recording_dir)
    old_cmp = dict(old)
    old_cmp["dbc"] = {**old["dbc"], "path": str(cfg.dbc_path)}
    old_cmp["recording"] = {**old["recording"], "directory": str(cfg.recording_dir)}
    diff = config_diff(old_cmp, new)
    head_lines = figures_lines(decision) if decision is not None else []
    out_dir.mkdir(parents=True, exist_ok=True)
    if decision is not None and not decision["written"]:
        diff_path = _free_path(out_dir / "refused.diff")
        diff_path.write_text(
            "\n".join(
                [
                    "# REFUSED proposal: NOT written as proposed.yaml; do not apply "
                    "(analyze --force writes it anyway)",
                    f"# against the config in use ({row.get('config_source', '?')})",
                    *head_lines,
                    *diff,
                ]
            )
            + "\n",
            encoding="utf-8",
        )
        return None, diff_path, diff
    path = _free_path(out_dir / "proposed.yaml")
    forced = decision is not None and decision["forced"]
    head = (
        "# reclaimer-gateway config proposed by `reclaimer-gateway analyze` from "
        f"{row['source']}\n"
        + (
            f"# FORCED past its refusal (analyze --force): read the reasons in {path.stem}.diff\n"
            if forced
            else ""
        )
        + f"# Review the diff ({path.stem}.diff) before use. "
        "Validate: reclaimer-gateway check-config " + path.name + "\n"
    )
    text = head + yaml.safe_dump(new, sort_keys=False, default_flow_style=False)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text, encoding="utf-8")
    try:
        checked = load_config(tmp, schema=_schema_for(cfg, new))
        problems = dbc_problems(checked)[0] + recording_problems(checked)
        if problems:
            raise ConfigError(problems)
    except ConfigError:
        tmp.unlink()
        raise
    tmp.replace(path)
    diff_path = _free_path(out_dir / f"{path.stem}.diff")
    diff_path.write_text(
        "\n".join(
            [
                f"# {path.name} against the config in use ({row.get('config_source', '?')})",
                *head_lines,
                *diff,
            ]
        )
        + "\n",
        encoding="utf-8",
    )
    return path, diff_path, diff


def run(
    inputs: Sequence[str | Path],
    config: GatewayConfig | None,
    out_dir: Path,
    options: AnalysisOptions | None = None,
    *,
    report: bool = True,
    stream: TextIO | None = None,
    force: bool = False,
) -> RunOutcome:
    """Analyse every input, pool, decide on the proposal (:mod:`gateway.analysis.proposal`),
    write result.json (and report.html), and ``proposed.yaml`` when the proposal holds or
    ``force``; a refused proposal counts as a problem (exit 2) unless ``force``."""
    from gateway.analysis.proposal import decide

    files = expand_inputs(inputs)
    bar = Progress(len(files), stream)
    rows: list[dict[str, Any]] = []
    outcome = RunOutcome(rows)
    opts = options or AnalysisOptions()
    for f in files:

        def stage(s: str, _f: Path = f) -> None:
            bar.update(f"{_f.name}: {s}")

        bar.update(f"{f.name}: read")
        row = analyze_file(f, config, opts, progress=stage)
        rows.append(row)
        for k, v in row.get("stage_times_s", {}).items():
            outcome.stage_times_s[k] = outcome.stage_times_s.get(k, 0.0) + v
        if row["status"] != "ok":
            outcome.problems.append(str(row.get("reason")))
        bar.step()
    bar.close()
    t0 = time.perf_counter()
    pooled = pool(rows)
    proposed_name, diff = None, None
    ok = [r for r in rows if r.get("status") == "ok"]
    if ok and opts.retune:
        row = ok[0]
        cfg = row.get("_arrays", {}).get("config")
        if cfg is not None and config is not None and row.get("config_source") == "recording":
            # A recording carries its config's text, not the folder it was in: its relative
            # paths (the DBC, the recording directory) resolve against the folder of the config
            # given to the analysis (--config, else the shipped one), not the recording's.
            cfg = cfg.with_base_dir(config.base_dir)
        decision = decide(row, opts, force=force)
        decision["source"] = row["source"]
        outcome.proposal = decision
        if cfg is not None:
            try:
                p, dp, diff = write_proposal(cfg, row, out_dir, decision)
                outcome.proposed_path, outcome.diff_path = p, dp
                proposed_name = p.name if p is not None else None
                decision["diff"] = dp.name
            except (ControlError, ConfigError) as e:
                outcome.problems.append(f"no proposed config: {e}")
                decision["written"] = False
        decision["proposed_config"] = proposed_name
        if decision["refused_because"] and not force:
            outcome.problems.append(
                "proposal refused (no proposed.yaml; --force writes it): "
                + "; ".join(decision["refused_because"])
            )
        elif decision["refused_because"]:
            row["warnings"].append(
                "proposal FORCED past its refusal (--force): "
                + "; ".join(decision["refused_because"])
            )
    outcome.result_path = write_result(
        rows,
        out_dir,
        pooled=pooled,
        proposed=proposed_name,
        diff=diff,
        proposal=outcome.proposal,
    )
    outcome.stage_times_s["write"] = time.perf_counter() - t0
    if report and ok:
        t0 = time.perf_counter()
        try:
            from gateway.analysis.report import write_report

            outcome.report_path = write_report(rows, out_dir, proposal=outcome.proposal)
        except ImportError as e:
            outcome.problems.append(f"no report.html: {e} (install the 'analysis' extra)")
        outcome.stage_times_s["report"] = time.perf_counter() - t0
    return outcome


__all__ = ["Progress", "RunOutcome", "run", "write_proposal"]
