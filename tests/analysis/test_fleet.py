"""``reclaimer-gateway fleet``: a simulated fleet through Dask, Parquet, trends and flags.

The fleet (3 machines x 8 days of short ``experiment --sim`` recordings: one clean, one whose
slew damping drifts, one whose belt delay drifts) is generated once and cached under
``logs/test-cache`` keyed by the code that shapes it (:func:`gateway.sim.fleet.cached_fleet`).
"""

from __future__ import annotations

import io
import math
import os
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pyarrow.parquet as pq
import pytest

from gateway.analysis.fleet import FleetJob, FleetOptions, FleetStore, compute_trends, fleet_job
from gateway.analysis.fleet.engine import FleetError, discover, run_fleet
from gateway.cli.main import main
from gateway.sim.composed import load_sim_config
from gateway.sim.fleet import FleetRecording, cached_fleet
from tests.analysis.fleet_spec import CACHE_ROOT, FLEET_DAYS, FLEET_EXCITATION_S, FLEET_MACHINES

CLEAN, HYDRAULIC, BELT = (m.name for m in FLEET_MACHINES)
# the first use generates the fleet (24 short co-simulations, a few minutes on an idle
# 2-core machine; cached after) and analyses it: more than the suite's default 300 s
# timeout allows on a loaded machine
pytestmark = pytest.mark.timeout(2400)


@pytest.fixture(scope="session")
def fleet() -> tuple[Path, list[FleetRecording]]:
    """The simulated fleet's recordings (generated on first use, then cached)."""
    return cached_fleet(
        load_sim_config(), FLEET_MACHINES, FLEET_DAYS, CACHE_ROOT, excitation_s=FLEET_EXCITATION_S
    )


@pytest.fixture(scope="session")
def job(
    fleet: tuple[Path, list[FleetRecording]], tmp_path_factory: pytest.TempPathFactory
) -> FleetJob:
    """The whole fleet on a 2-worker LocalCluster."""
    out = tmp_path_factory.mktemp("fleet-out")
    return fleet_job(
        [str(fleet[0])],
        out,
        scheduler="local",
        workers=2,
        options=FleetOptions(config=load_sim_config()),
        stream=io.StringIO(),
    )


def _flags(job: FleetJob) -> dict[str, set[str]]:
    return {mt.machine: {f.estimate for f in mt.flags} for mt in job.trends}


def test_fleet_table_is_partitioned_by_machine_and_day(
    job: FleetJob, fleet: tuple[Path, list[FleetRecording]]
) -> None:
    _root, recs = fleet
    assert job.run.found == len(recs) == len(FLEET_MACHINES) * FLEET_DAYS
    assert job.run.processed == len(recs) and not job.run.failed
    assert job.run.workers == 2
    out = job.report.parent
    parts = sorted(p.relative_to(out / "rows").parts[:2] for p in (out / "rows").rglob("*.parquet"))
    want = sorted(
        (f"machine={r.machine}", f"day={time_day(r)}") for r in recs
    )  # one recording per machine and day
    assert parts == want
    rows = {r["path"]: r for r in job.rows}
    for r in recs:
        row = rows[str(r.path.resolve())]
        assert row["machine"] == r.machine and row["status"] == "ok", row["reason"]
        # the estimates follow the simulator's truth
        assert abs(row["delay_s"] - r.true_delay_s) < 0.3, (r, row["delay_s"])
        assert 60.0 < row["span_s"] < 200.0 and row["frames"] > 10_000 and row["drops"] == 0


def time_day(r: FleetRecording) -> str:
    """The UTC day a generated recording was dated on (from its name)."""
    stamp = r.path.stem.rsplit("-", 1)[1]
    return f"{stamp[:4]}-{stamp[4:6]}-{stamp[6:8]}"


def test_report_flags_exactly_the_two_drifting_machines(job: FleetJob) -> None:
    flags = _flags(job)
    assert flags[CLEAN] == set(), [f.message for mt in job.trends for f in mt.flags]
    assert "boom_dc_gain_deg_s_per_ma" in flags[HYDRAULIC]
    assert not flags[HYDRAULIC] & {"delay_s", "lag_s"}
    assert "delay_s" in flags[BELT]
    assert not flags[BELT] & {"boom_dc_gain_deg_s_per_ma", "b0"}
    by = {(f.machine, f.estimate): f for mt in job.trends for f in mt.flags}
    assert by[(HYDRAULIC, "boom_dc_gain_deg_s_per_ma")].direction == "below"  # more damping
    assert by[(BELT, "delay_s")].direction == "above" and by[(BELT, "delay_s")].slope_per_day > 0
    html = job.report.read_text()
    assert "data:image/png;base64," in html and "<script" not in html  # self-contained
    assert f"data-machine='{HYDRAULIC}' data-estimate='boom_dc_gain_deg_s_per_ma'" in html
    assert f"data-machine='{BELT}' data-estimate='delay_s'" in html
    assert f"data-machine='{CLEAN}'" not in html


def _same(a: list[dict[str, Any]], b: list[dict[str, Any]]) -> bool:
    def norm(v: Any) -> Any:
        return "nan" if isinstance(v, float) and math.isnan(v) else v

    return [{k: norm(v) for k, v in r.items()} for r in a] == [
        {k: norm(v) for k, v in r.items()} for r in b
    ]


def test_local_cluster_and_synchronous_scheduler_give_identical_tables(
    job: FleetJob, fleet: tuple[Path, list[FleetRecording]], tmp_path: Path
) -> None:
    _root, recs = fleet
    subset = [r for r in recs if r.machine == BELT][:3]
    for r in subset:
        os.link(r.path, tmp_path / r.path.name)
    out = tmp_path / "out"
    run = run_fleet(
        [tmp_path], out, scheduler="sync", options=FleetOptions(config=load_sim_config())
    )
    assert run.processed == 3 and run.workers == 1
    sync_rows = FleetStore(out).table().to_pylist()
    names = {r.path.name for r in subset}
    cluster_rows = [r for r in job.rows if Path(r["path"]).name in names]
    for rows in (sync_rows, cluster_rows):
        for r in rows:
            r["path"] = Path(r["path"]).name
    assert len(sync_rows) == 3 and _same(sync_rows, cluster_rows)


@pytest.fixture
def small_fleet(fleet: tuple[Path, list[FleetRecording]], tmp_path: Path) -> Iterator[Path]:
    """Two recordings of the clean machine in a fresh folder."""
    d = tmp_path / "in" / CLEAN
    d.mkdir(parents=True)
    for r in [r for r in fleet[1] if r.machine == CLEAN][:2]:
        shutil.copy2(r.path, d / r.path.name)
    yield d


def test_incremental_rerun_processes_only_added_files_and_reports_bad_ones(
    small_fleet: Path, fleet: tuple[Path, list[FleetRecording]], tmp_path: Path
) -> None:
    out = tmp_path / "out"
    opts = FleetOptions(config=load_sim_config(), identify=False)
    first = run_fleet([small_fleet.parent], out, scheduler="sync", options=opts)
    assert (first.found, first.processed, first.skipped) == (2, 2, 0)
    # add a new recording, a truncated one, a file that is not a recording, and a bad CSV
    new = next(r for r in fleet[1] if r.machine == CLEAN and r.day == 2)
    shutil.copy2(new.path, small_fleet / new.path.name)
    data = new.path.read_bytes()
    (small_fleet / "cut.mcap").write_bytes(data[: len(data) * 2 // 3])
    (small_fleet / "notes.mcap").write_bytes(b"not a recording at all\n")
    (small_fleet / "export.csv").write_text("a,b\n1,2\n")
    second = run_fleet([small_fleet.parent], out, scheduler="sync", options=opts)
    assert (second.found, second.processed, second.skipped) == (6, 4, 2)
    failed = dict(second.failed)
    assert set(map(lambda p: Path(p).name, failed)) == {"notes.mcap", "export.csv"}
    assert any("not an MCAP file" in why for why in failed.values())
    assert any("time_s" in why for why in failed.values())
    table = {Path(r["path"]).name: r for r in FleetStore(out).table().to_pylist()}
    assert set(table) == {*(p.name for p in small_fleet.glob("*-*.mcap")), "cut.mcap"}
    cut = table["cut.mcap"]
    assert not cut["finished"] and "data ends early" in cut["problem"]
    assert 0 < cut["frames"] < table[new.path.name]["frames"]
    index = pq.read_table(out / "files.parquet").to_pylist()
    assert len(index) == 6 and {e["status"] for e in index} == {"ok", "failed"}
    # nothing new: nothing processed; a touched file is processed again, and only it
    assert run_fleet([small_fleet.parent], out, scheduler="sync", options=opts).processed == 0
    st = (small_fleet / "cut.mcap").stat()
    os.utime(small_fleet / "cut.mcap", ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000_000))
    again = run_fleet([small_fleet.parent], out, scheduler="sync", options=opts)
    assert again.processed == 1 and again.rows[0]["path"].endswith("cut.mcap")
    assert len(FleetStore(out).table()) == 4  # replaced, not duplicated


def test_truncated_recording_is_analysed_with_its_problem_reported(
    fleet: tuple[Path, list[FleetRecording]], tmp_path: Path
) -> None:
    src = next(r for r in fleet[1] if r.machine == CLEAN and r.day == 3).path
    data = src.read_bytes()
    (tmp_path / "in").mkdir()
    (tmp_path / "in" / "cut.mcap").write_bytes(data[: len(data) * 9 // 10])
    out = tmp_path / "out"
    job = fleet_job(
        [str(tmp_path / "in")],
        out,
        scheduler="sync",
        options=FleetOptions(config=load_sim_config()),
        stream=io.StringIO(),
    )
    (row,) = job.rows
    assert row["status"] in ("ok", "not_identifiable", "error") and not job.run.failed
    assert "data ends early" in row["problem"]
    assert "data ends early" in job.report.read_text()


def test_cli_fleet_lists_failures_and_bad_arguments(
    small_fleet: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (small_fleet / "junk.mcap").write_bytes(b"junk")
    out = tmp_path / "out"
    args = ["fleet", str(small_fleet.parent), "--out", str(out), "--scheduler", "sync"]
    assert main([*args, "--no-identify"]) == 0
    text = capsys.readouterr().out
    assert "3 files, 0 already done, 3 processed (1 failed)" in text
    assert "junk.mcap" in text and (out / "fleet-report.html").exists()
    assert main([*args, "--no-identify"]) == 0
    assert "3 files, 3 already done, 0 processed" in capsys.readouterr().out
    assert main(["fleet", str(tmp_path / "nothing-here"), "--out", str(out)]) == 2
    assert "no such file" in capsys.readouterr().err
    assert main([*args, "--workers", "0"]) == 2
    with pytest.raises(FleetError, match="matches no file"):
        discover([str(tmp_path / "*.nothing")])


@pytest.fixture
def not_a_scheduler() -> Iterator[str]:
    """A server of our own on 127.0.0.1 that answers every connection with an HTTP error
    (nothing here ever sends traffic to any other address)."""
    import socket
    import threading

    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(8)
    srv.settimeout(0.2)
    stop = threading.Event()

    def serve() -> None:
        while not stop.is_set():
            try:
                conn, _ = srv.accept()
            except OSError:
                continue
            with conn:
                conn.settimeout(1.0)
                try:
                    conn.recv(65536)
                    conn.sendall(b"HTTP/1.1 400 Bad Request\r\nContent-Length: 0\r\n\r\n")
                except OSError:
                    pass

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    try:
        yield f"tcp://127.0.0.1:{srv.getsockname()[1]}"
    finally:
        stop.set()
        thread.join(timeout=2.0)
        srv.close()


def test_an_address_that_is_not_a_dask_scheduler_is_one_clean_line(
    small_fleet: Path, tmp_path: Path, not_a_scheduler: str, capsys: pytest.CaptureFixture[str]
) -> None:
    """Issue 20: an HTTP server at the address used to end in a 46-line traceback (its reply
    read as a 3 EiB frame); now it is one line and exit 2, and no table is written."""
    out = tmp_path / "out"
    with pytest.raises(FleetError, match="answered, but not as a Dask scheduler"):
        run_fleet([small_fleet.parent], out, scheduler=not_a_scheduler)
    args = ["fleet", str(small_fleet.parent), "--out", str(out), "--scheduler", not_a_scheduler]
    assert main([*args, "--no-identify"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not as a Dask scheduler" in err[0] and "Traceback" not in err[0]
    assert not list(out.glob("*.parquet"))


# ------------------------------------------------------------------ bands and flags (pure)


def _rows(values: list[float], column: str = "delay_s", machine: str = "m") -> list[dict[str, Any]]:
    day = 86_400 * 10**9
    return [
        {"machine": machine, "status": "ok", "start_ns": 1_764_547_200 * 10**9 + i * day,
         "path": f"f{i}", "day": f"2025-12-{i + 1:02d}", column: v, "eq18_satisfied": True}
        for i, v in enumerate(values)
    ]  # fmt: skip


def test_band_flags_a_persistent_departure_not_an_outlier() -> None:
    steady = [7.80, 7.82, 7.79, 7.81, 7.80, 7.78, 7.81, 7.80]
    assert compute_trends(_rows(steady))[0].flags == []
    outlier = [*steady[:5], 9.5, *steady[6:]]
    assert compute_trends(_rows(outlier))[0].flags == []  # one value out is not a trend
    drift = [7.8 + 0.25 * i for i in range(8)]
    (flag,) = compute_trends(_rows(drift))[0].flags
    assert flag.estimate == "delay_s" and flag.direction == "above" and flag.day == "2025-12-04"
    assert flag.slope_per_day == pytest.approx(0.25)
    # the design's delay allowance widens the band: 0.39 s hides nothing of a 1.75 s drift,
    # but a 2 s allowance does
    assert compute_trends(_rows(drift), delay_floor_s={"m": 0.39})[0].flags
    assert not compute_trends(_rows(drift), delay_floor_s={"m": 2.0})[0].flags


def test_eq18_violation_flags_its_day() -> None:
    rows = _rows([0.3, 0.31, 0.3, 0.32, 1.2], column="eq18_worst_t_delta")
    rows[-1]["eq18_satisfied"] = False
    flags = compute_trends(rows)[0].flags
    assert [(f.estimate, f.day) for f in flags] == [("eq18", "2025-12-05")]
