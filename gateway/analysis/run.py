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
    """Paths written, per-file rows, problems (one line each) and the exit code."""

    rows: list[dict[str, Any]]
    result_path: Path | None = None
    proposed_path: Path | None = None
    diff_path: Path | None = None
    report_path: Path | None = None
    problems: list[str] = field(default_factory=list)
    stage_times_s: dict[str, float] = field(default_factory=dict)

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


def write_proposal(
    cfg: GatewayConfig, row: dict[str, Any], out_dir: Path
) -> tuple[Path, Path, list[str]]:
    """Write ``proposed.yaml`` (validated like ``check-config``) and ``proposed.diff``.

    Relative paths of the config in use are made absolute so the proposal resolves them the
    same wherever it is. The proposal is checked as ``check-config`` checks it (the schema,
    then the DBC file and the recording directory against this machine), so a written
    proposal is one ``run`` starts with. Never overwrites: an existing name gets a ``.N``
    suffix.

    Raises:
        ControlError: nothing to propose; ConfigError: the proposal does not validate.
    """
    from gateway.analysis.recheck import config_diff, proposed_config
    from gateway.config import load_config
    from gateway.preflight import dbc_problems, recording_problems

    old = cfg.model_dump(mode="json")
    new = proposed_config(cfg, row)
    new["dbc"]["path"] = str(cfg.dbc_path)
    new["recording"]["directory"] = str(cfg.recording_dir)
    old_cmp = dict(old)
    old_cmp["dbc"] = {**old["dbc"], "path": str(cfg.dbc_path)}
    old_cmp["recording"] = {**old["recording"], "directory": str(cfg.recording_dir)}
    diff = config_diff(old_cmp, new)
    out_dir.mkdir(parents=True, exist_ok=True)
    path = _free_path(out_dir / "proposed.yaml")
    head = (
        "# reclaimer-gateway config proposed by `reclaimer-gateway analyze` from "
        f"{row['source']}\n# Review the diff ({path.stem}.diff) before use. "
        "Validate: reclaimer-gateway check-config " + path.name + "\n"
    )
    text = head + yaml.safe_dump(new, sort_keys=False, default_flow_style=False)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text, encoding="utf-8")
    try:
        checked = load_config(tmp, schema=type(cfg))
        problems = dbc_problems(checked)[0] + recording_problems(checked)
        if problems:
            raise ConfigError(problems)
    except ConfigError:
        tmp.unlink()
        raise
    tmp.replace(path)
    diff_path = _free_path(out_dir / f"{path.stem}.diff")
    diff_path.write_text(
        f"# {path.name} against the config in use ({row.get('config_source', '?')})\n"
        + "".join(f"{line}\n" for line in diff),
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
) -> RunOutcome:
    """Analyse every input, pool, propose, write result.json (and report.html)."""
    files = expand_inputs(inputs)
    bar = Progress(len(files), stream)
    rows: list[dict[str, Any]] = []
    outcome = RunOutcome(rows)
    for f in files:

        def stage(s: str, _f: Path = f) -> None:
            bar.update(f"{_f.name}: {s}")

        bar.update(f"{f.name}: read")
        row = analyze_file(f, config, options, progress=stage)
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
    if ok and (options is None or options.retune):
        row = ok[0]
        cfg = row.get("_arrays", {}).get("config")
        if cfg is not None and config is not None and row.get("config_source") == "recording":
            # A recording carries its config's text, not the folder it was in: its relative
            # paths (the DBC, the recording directory) resolve against the folder of the config
            # given to the analysis (--config, else the shipped one), not the recording's.
            cfg = cfg.with_base_dir(config.base_dir)
        if cfg is not None:
            try:
                p, dp, diff = write_proposal(cfg, row, out_dir)
                outcome.proposed_path, outcome.diff_path = p, dp
                proposed_name = p.name
            except (ControlError, ConfigError) as e:
                outcome.problems.append(f"no proposed config: {e}")
    outcome.result_path = write_result(
        rows, out_dir, pooled=pooled, proposed=proposed_name, diff=diff
    )
    outcome.stage_times_s["write"] = time.perf_counter() - t0
    if report and ok:
        t0 = time.perf_counter()
        try:
            from gateway.analysis.report import write_report

            outcome.report_path = write_report(rows, out_dir)
        except ImportError as e:
            outcome.problems.append(f"no report.html: {e} (install the 'analysis' extra)")
        outcome.stage_times_s["report"] = time.perf_counter() - t0
    return outcome


__all__ = ["Progress", "RunOutcome", "run", "write_proposal"]
