"""Recording file names (``<host>-<UTC start>.mcap``) and size-bounded retention.

Names are ``<host>-YYYYMMDDTHHMMSSZ.mcap``; a second file started in the same UTC second gets
``_01``, ``_02``... before the suffix, which keeps name order == start order. Retention only
ever touches files whose names match this pattern, oldest start first, never the active one.
Sizes are bytes.
"""

from __future__ import annotations

import contextlib
import os
import re
import socket
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Final

__all__ = [
    "RecordingFile",
    "enforce_retention",
    "list_recordings",
    "new_recording_path",
    "sanitize_host",
]

_NAME_RE: Final = re.compile(
    r"^(?P<host>[A-Za-z0-9._-]+)-(?P<ts>\d{8}T\d{6}Z)(?:_(?P<seq>\d{2,}))?\.mcap$"
)


def sanitize_host(host: str | None = None) -> str:
    """The host name made safe for a file name (``socket.gethostname()`` by default)."""
    raw = host if host else socket.gethostname()
    return re.sub(r"[^A-Za-z0-9._-]", "_", raw) or "gateway"


def utc_stamp(wall_ns: int) -> str:
    """UNIX time in ns -> ``YYYYMMDDTHHMMSSZ``."""
    return time.strftime("%Y%m%dT%H%M%SZ", time.gmtime(wall_ns // 1_000_000_000))


def new_recording_path(directory: Path, host: str, wall_ns: int) -> Path:
    """A path that does not exist yet for a file started at ``wall_ns`` (ns since the epoch)."""
    stamp = utc_stamp(wall_ns)
    path = directory / f"{host}-{stamp}.mcap"
    seq = 1
    while path.exists():
        path = directory / f"{host}-{stamp}_{seq:02d}.mcap"
        seq += 1
    return path


@dataclass(frozen=True)
class RecordingFile:
    """A recording found on disk: path, size in bytes, sort key (UTC start, sequence)."""

    path: Path
    size_bytes: int
    key: tuple[str, int, str]


def list_recordings(directory: Path) -> list[RecordingFile]:
    """Recordings in ``directory`` whose names match the pattern, oldest start first."""
    found: list[RecordingFile] = []
    try:
        entries = list(os.scandir(directory))
    except FileNotFoundError:
        return []
    for entry in entries:
        m = _NAME_RE.match(entry.name)
        if not m or not entry.is_file(follow_symlinks=False):
            continue
        try:
            size = entry.stat(follow_symlinks=False).st_size
        except FileNotFoundError:
            continue
        key = (m.group("ts"), int(m.group("seq") or 0), m.group("host"))
        found.append(RecordingFile(Path(entry.path), size, key))
    found.sort(key=lambda f: f.key)
    return found


def enforce_retention(directory: Path, limit_bytes: int, active: Path | None = None) -> list[Path]:
    """Delete the oldest recordings until the total size is <= ``limit_bytes``.

    The active file counts towards the total but is never deleted. Returns deleted paths.
    """
    files = list_recordings(directory)
    total = sum(f.size_bytes for f in files)
    deleted: list[Path] = []
    active_resolved = active.resolve() if active is not None else None
    for f in files:
        if total <= limit_bytes:
            break
        if active_resolved is not None and f.path.resolve() == active_resolved:
            continue
        with contextlib.suppress(FileNotFoundError):
            f.path.unlink()
        total -= f.size_bytes
        deleted.append(f.path)
    return deleted
