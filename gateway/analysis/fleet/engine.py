"""Running the fleet job on Dask: discovery, the task graph, schedulers, progress.

- :func:`discover`: the candidate files under roots or globs (``*.mcap`` and ``*.csv``,
  recursively; a glob is expanded as given), as ``(path, size B, mtime ns)``, sorted;
- :func:`run_fleet`: the job. Files the index already has (same path, size, mtime) are
  skipped; the rest become one ``dask.delayed`` :func:`process_file` task each, run by

  - ``"local"`` (default): an in-process ``distributed.LocalCluster`` of ``workers``
    single-threaded worker *processes* (default: the machine's cores);
  - an address (``tcp://host:8786``, or any scheme distributed accepts): a running
    scheduler (a real cluster: every worker must see the files at the same paths);
  - ``"sync"``: dask's synchronous scheduler in this process (debugging, and the tests'
    reference: it must give the same table as a cluster).

  The graph and the task are the same for all three; only the scheduler differs. Each task
  returns one compact row; the rows are written to the store as they arrive (so an
  interrupted job keeps what it finished), then the report is written.
- progress: one line per finished task on stderr when it is a terminal (a bar), else a
  line every 10 %; the dashboard link is printed when the scheduler has one.
"""

from __future__ import annotations

import glob
import os
import sys
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from gateway.analysis.fleet.rows import FleetOptions, process_file
from gateway.analysis.fleet.store import FleetStore
from gateway.errors import GatewayError

__all__ = ["FleetRun", "discover", "run_fleet"]

SUFFIXES = (".mcap", ".csv")


class FleetError(GatewayError):
    """A fleet job could not run at all (no inputs, no scheduler)."""


def discover(roots: Iterable[str | Path]) -> list[tuple[str, int, int]]:
    """``(absolute path, size B, mtime ns)`` of every ``.mcap``/``.csv`` under ``roots``
    (directories, searched recursively; files; or glob patterns). Raises FleetError if a
    root matches nothing at all."""
    found: dict[str, tuple[str, int, int]] = {}
    for root in roots:
        r = str(root)
        paths: list[Path]
        if any(c in r for c in "*?["):
            paths = [Path(p) for p in glob.glob(r, recursive=True)]
            if not paths:
                raise FleetError(f"{r}: matches no file")
        else:
            p = Path(r)
            if not p.exists():
                raise FleetError(f"{r}: no such file or directory")
            paths = [p]
        for p in paths:
            cands = (
                [q for q in p.rglob("*") if q.is_file() and q.suffix.lower() in SUFFIXES]
                if p.is_dir()
                else [p]
            )
            for q in cands:
                if q.name.endswith((".recovering", ".tmp")):
                    continue
                st = q.stat()
                a = str(q.resolve())
                found[a] = (a, st.st_size, st.st_mtime_ns)
    return [found[k] for k in sorted(found)]


@dataclass
class FleetRun:
    """What a job did: files found, skipped (already indexed), processed, failed (paths
    with reasons), the rows processed this run, the wall time (s) and the dashboard URL."""

    found: int
    skipped: int
    processed: int
    failed: list[tuple[str, str]]
    rows: list[dict[str, Any]] = field(default_factory=list)
    wall_s: float = 0.0
    dashboard: str = ""
    workers: int = 0


class _Progress:
    def __init__(self, total: int, stream: IO[str]) -> None:
        self.total = total
        self.done = 0
        self.stream = stream
        self.tty = bool(getattr(stream, "isatty", lambda: False)())
        self.t0 = time.monotonic()
        self._last_decile = -1

    def step(self, name: str) -> None:
        self.done += 1
        el = time.monotonic() - self.t0
        if self.tty:
            w = 30
            k = round(w * self.done / max(self.total, 1))
            self.stream.write(
                f"\r[{'#' * k}{'.' * (w - k)}] {self.done}/{self.total} files {el:.0f} s  "
                f"{Path(name).name[:40]:<40}"
            )
            if self.done == self.total:
                self.stream.write("\n")
            self.stream.flush()
        else:
            decile = 10 * self.done // max(self.total, 1)
            if decile != self._last_decile:
                self._last_decile = decile
                print(f"fleet: {self.done}/{self.total} files ({el:.0f} s)", file=self.stream)


def run_fleet(
    roots: Iterable[str | Path],
    out: Path,
    *,
    scheduler: str = "local",
    workers: int | None = None,
    options: FleetOptions | None = None,
    stream: IO[str] | None = None,
    on_row: Callable[[dict[str, Any]], None] | None = None,
) -> FleetRun:
    """Run the fleet job (see the module doc) and write rows and index under ``out``."""
    import dask

    err = stream if stream is not None else sys.stderr
    opts = options or FleetOptions()
    files = discover(roots)
    store = FleetStore(out)
    todo = store.todo(files)
    run = FleetRun(len(files), len(files) - len(todo), 0, [])
    t0 = time.perf_counter()
    tasks = [dask.delayed(process_file)(p, s, m, opts) for p, s, m in todo]
    progress = _Progress(len(tasks), err)

    def take(row: dict[str, Any]) -> None:
        run.rows.append(row)
        run.processed += 1
        if row["status"] == "failed":
            run.failed.append((row["path"], row["reason"]))
        store.add([row])
        progress.step(row["path"])
        if on_row is not None:
            on_row(row)

    if not tasks:
        run.wall_s = time.perf_counter() - t0
        return run
    if scheduler == "sync":
        run.workers = 1
        for task in tasks:  # one at a time, so progress and the store follow each file
            take(task.compute(scheduler="synchronous"))
    else:
        from distributed import Client, LocalCluster, as_completed

        cluster = None
        try:
            if scheduler == "local":
                n = workers or os.cpu_count() or 1
                cluster = LocalCluster(
                    n_workers=n,
                    threads_per_worker=1,
                    processes=True,
                    dashboard_address=":0",
                    silence_logs=40,
                )
                client = Client(cluster)
            else:
                try:
                    client = Client(scheduler, timeout="10s")
                except OSError as e:
                    raise FleetError(f"cannot reach the Dask scheduler {scheduler}: {e}") from e
                except Exception as e:
                    # Something answered that does not speak Dask's protocol: its first bytes
                    # read as a frame header (an HTTP reply reads as an exabyte frame; other
                    # replies fail in struct, msgpack or an assertion).
                    raise FleetError(
                        f"{scheduler} answered, but not as a Dask scheduler "
                        f"({type(e).__name__}); is it the scheduler's address and port?"
                    ) from e
            with client:
                run.dashboard = str(client.dashboard_link or "")
                run.workers = len(client.scheduler_info().get("workers", {}))
                if run.dashboard:
                    print(f"fleet: Dask dashboard {run.dashboard}", file=err)
                futures = client.compute(tasks)
                for fut in as_completed(futures):
                    take(fut.result())
        finally:
            if cluster is not None:
                cluster.close()
    run.wall_s = time.perf_counter() - t0
    return run
