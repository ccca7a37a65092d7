"""The fleet's output directory: a Parquet dataset of rows and the index of processed files.

Layout under ``OUT``:

- ``rows/machine=<m>/day=<YYYY-MM-DD>/part-0.parquet``: the rows of :data:`ROW_SCHEMA` with
  a machine and a day (hive partitioning, the machine name URI-encoded); each partition file
  is rewritten whole when one of its files is added or replaced, its rows sorted by
  (start_ns, path), so a re-run gives byte-for-byte the same table;
- ``files.parquet``: every file ever processed (``path``, ``size_bytes``, ``mtime_ns``,
  ``status``, ``reason``, ``machine``, ``day``, ``task_s``: the task's time in s), the
  incremental index: a file whose path,
  size and modification time match an entry is skipped; failures stay listed with their reason.
"""

from __future__ import annotations

import os
import shutil
import urllib.parse
from collections.abc import Iterable
from pathlib import Path
from typing import Any, Final

import pyarrow as pa
import pyarrow.dataset as ds
import pyarrow.parquet as pq

from gateway.analysis.fleet.rows import ROW_SCHEMA

__all__ = ["INDEX_SCHEMA", "FleetStore"]

INDEX_SCHEMA: Final = pa.schema(
    [
        ("path", pa.string()),
        ("size_bytes", pa.int64()),
        ("mtime_ns", pa.int64()),
        ("status", pa.string()),
        ("reason", pa.string()),
        ("machine", pa.string()),
        ("day", pa.string()),
        ("task_s", pa.float64()),
    ]
)
_DATA_SCHEMA: Final = pa.schema([f for f in ROW_SCHEMA if f.name not in ("machine", "day")])


def _sorted(t: pa.Table) -> pa.Table:
    return t.sort_by([("start_ns", "ascending"), ("path", "ascending")])


class FleetStore:
    """Reads and writes one fleet output directory (see the module doc)."""

    def __init__(self, out: Path) -> None:
        self.out = Path(out)
        self.rows_dir = self.out / "rows"
        self.index_path = self.out / "files.parquet"

    # ------------------------------------------------------------------ index
    def index(self) -> dict[str, dict[str, Any]]:
        """path -> its index entry (empty when nothing was processed yet)."""
        if not self.index_path.exists():
            return {}
        return {r["path"]: r for r in pq.read_table(self.index_path).to_pylist()}

    def todo(self, files: Iterable[tuple[str, int, int]]) -> list[tuple[str, int, int]]:
        """The (path, size B, mtime ns) not in the index with that same size and mtime."""
        idx = self.index()
        out = []
        for path, size, mtime in files:
            e = idx.get(path)
            if e is None or e["size_bytes"] != size or e["mtime_ns"] != mtime:
                out.append((path, size, mtime))
        return out

    # ------------------------------------------------------------------ write
    def _partition_dir(self, machine: str, day: str) -> Path:
        m = urllib.parse.quote(machine, safe="")
        return self.rows_dir / f"machine={m}" / f"day={day}"

    def add(self, rows: list[dict[str, Any]]) -> None:
        """Add or replace ``rows`` (by path) in the dataset and the index."""
        if not rows:
            return
        idx = self.index()
        replaced = {r["path"] for r in rows}
        # a replaced file may move partition (e.g. rewritten with another host): drop it
        # from wherever it was
        touched: set[tuple[str, str]] = set()
        for p in replaced:
            old = idx.get(p)
            if old is not None and old["machine"] and old["day"]:
                touched.add((old["machine"], old["day"]))
        new_by_part: dict[tuple[str, str], list[dict[str, Any]]] = {}
        for r in rows:
            if r["machine"] and r["day"]:
                new_by_part.setdefault((r["machine"], r["day"]), []).append(r)
        touched |= set(new_by_part)
        for machine, day in sorted(touched):
            d = self._partition_dir(machine, day)
            f = d / "part-0.parquet"
            keep: list[pa.Table] = []
            if f.exists():
                old_t = pq.read_table(f, schema=_DATA_SCHEMA)
                mask = [p not in replaced for p in old_t.column("path").to_pylist()]
                keep.append(old_t.filter(pa.array(mask, type=pa.bool_())))
            new = new_by_part.get((machine, day), [])
            if new:
                keep.append(
                    pa.Table.from_pylist(
                        [{k: v for k, v in r.items() if k in _DATA_SCHEMA.names} for r in new],
                        schema=_DATA_SCHEMA,
                    )
                )
            t = _sorted(pa.concat_tables(keep)) if keep else None
            if t is None or t.num_rows == 0:
                shutil.rmtree(d, ignore_errors=True)
                continue
            d.mkdir(parents=True, exist_ok=True)
            tmp = d / "part-0.parquet.tmp"
            pq.write_table(t, tmp)
            os.replace(tmp, f)
        for r in rows:
            idx[r["path"]] = {k: r.get(k, "" if k != "task_s" else 0.0) for k in INDEX_SCHEMA.names}
        self.out.mkdir(parents=True, exist_ok=True)
        entries = [idx[p] for p in sorted(idx)]
        tmp = self.index_path.with_suffix(".parquet.tmp")
        pq.write_table(pa.Table.from_pylist(entries, schema=INDEX_SCHEMA), tmp)
        os.replace(tmp, self.index_path)

    # ------------------------------------------------------------------ read
    def table(self) -> pa.Table:
        """Every row (columns of :data:`ROW_SCHEMA`), sorted by (machine, start_ns, path)."""
        if not self.rows_dir.exists() or not any(self.rows_dir.rglob("*.parquet")):
            return ROW_SCHEMA.empty_table()
        part = ds.partitioning(
            pa.schema([("machine", pa.string()), ("day", pa.string())]), flavor="hive"
        )
        t = ds.dataset(self.rows_dir, format="parquet", partitioning=part).to_table()
        t = t.select(ROW_SCHEMA.names).cast(ROW_SCHEMA)
        return t.sort_by(
            [("machine", "ascending"), ("start_ns", "ascending"), ("path", "ascending")]
        )

    def failures(self) -> list[dict[str, Any]]:
        """Index entries of files that are not recordings or could not be read."""
        return [e for e in self.index().values() if e["status"] == "failed"]
