"""Recorder settings: the ``recording`` config section plus tuning knobs with defaults.

The first eight fields mirror ``GatewayConfig.recording`` one for one, so the daemon can build
``RecordingSettings(**cfg.recording.model_dump())`` (or pass the few it wants). Units are in
the names: MB = 10**6 bytes, s = seconds.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from gateway.errors import RecordingError

__all__ = ["RecordingSettings", "WriteErrorAction"]

WriteErrorAction = Literal["keep_controlling", "trip"]


@dataclass(frozen=True)
class RecordingSettings:
    """What and how to record.

    - ``enabled``: record at all (False makes every Recorder call a no-op);
    - ``directory``: where ``<host>-<UTC start>.mcap`` files go;
    - ``rotate_size_mb`` / ``rotate_duration_s``: start a new file past this size (MB) or age
      (s), whichever first;
    - ``retention_total_mb``: delete the oldest recordings to keep the directory under this;
    - ``flush_interval_s``: a chunk is written at most this long after its first message
      reached the writer, bounding what a crash loses (the producer batch age is included);
    - ``queue_depth``: per producer thread, the bounded queue in records (enforced in bytes as
      ``queue_depth * 32`` B, a classic frame being 31 B on the wire) on top of the pipe's
      kernel buffer (``pipe_bytes``);
    - ``on_write_error``: what the daemon should do when the disk fails: ``keep_controlling``
      or ``trip`` (read :attr:`Recorder.trip_requested`).

    Tuning: ``chunk_size_bytes`` (uncompressed chunk size limit), ``compression_level``
    (zstd), ``fsync`` (fsync each chunk: survives power loss too), ``host`` (default
    ``socket.gethostname()``), ``retry_interval_s`` (reopen after a write error),
    ``batch_bytes`` / ``batch_age_s`` (producer batching), ``lanes`` (max producer threads),
    ``recover_on_start`` (recover unfinished files in ``directory`` at start), ``writer``
    (``process``: separate process, the default; ``thread``: same process, for tests and
    for measuring the GIL cost), ``status_interval_s`` (writer status cadence),
    ``term_drain_s`` (after SIGTERM the writer process keeps draining this long, then
    finishes its file), ``writer_nice`` (the writer process runs SCHED_BATCH at this nice
    level so its bursts never delay the control loop's wake-up; 0 leaves it as is),
    ``frames_per_message`` / ``frame_message_span_s`` (``/can/frames`` batches: a message
    holds one bus's frames, at most this many, spanning at most this long (s); a chunk
    write always closes the open batches, so they never add to what a crash loses).
    """

    enabled: bool = True
    directory: Path = Path("logs")
    rotate_size_mb: float = 512.0
    rotate_duration_s: float = 3600.0
    retention_total_mb: float = 20_000.0
    flush_interval_s: float = 1.0
    queue_depth: int = 65_536
    on_write_error: WriteErrorAction = "keep_controlling"
    chunk_size_bytes: int = 4 * 1024 * 1024
    compression_level: int = 3
    fsync: bool = True
    host: str = ""
    retry_interval_s: float = 5.0
    batch_bytes: int = 32 * 1024
    batch_age_s: float = 0.02
    lanes: int = 8
    pipe_bytes: int = 1024 * 1024
    recover_on_start: bool = True
    writer: Literal["process", "thread"] = "process"
    status_interval_s: float = 0.25
    term_drain_s: float = 3.0
    writer_nice: int = 10
    frames_per_message: int = 256
    frame_message_span_s: float = 0.25

    def __post_init__(self) -> None:
        object.__setattr__(self, "directory", Path(self.directory))
        problems: list[str] = []
        for name in (
            "rotate_size_mb",
            "rotate_duration_s",
            "retention_total_mb",
            "flush_interval_s",
            "retry_interval_s",
            "batch_age_s",
            "status_interval_s",
        ):
            if not getattr(self, name) > 0:
                problems.append(f"recording.{name}: must be > 0")
        for name in ("queue_depth", "chunk_size_bytes", "batch_bytes", "lanes", "pipe_bytes"):
            if getattr(self, name) < 1:
                problems.append(f"recording.{name}: must be >= 1")
        if self.on_write_error not in ("keep_controlling", "trip"):
            problems.append("recording.on_write_error: must be keep_controlling or trip")
        if self.writer not in ("process", "thread"):
            problems.append("recording.writer: must be process or thread")
        if self.batch_age_s >= self.flush_interval_s:
            problems.append("recording.batch_age_s: must be < flush_interval_s")
        if not 0 <= self.compression_level <= 22:
            problems.append("recording.compression_level: must be 0..22")
        if not 0 <= self.writer_nice <= 19:
            problems.append("recording.writer_nice: must be 0..19")
        if not 1 <= self.frames_per_message <= 65_536:
            problems.append("recording.frames_per_message: must be 1..65536")
        if not 0 < self.frame_message_span_s <= 2.0:
            problems.append("recording.frame_message_span_s: must be > 0 and <= 2.0")
        if self.lanes > 255:
            problems.append("recording.lanes: must be <= 255")
        if problems:
            raise RecordingError("; ".join(problems))

    @property
    def queue_bytes(self) -> int:
        """Per-lane bound on buffered bytes in the producer (B)."""
        return self.queue_depth * 32

    def to_json(self) -> dict[str, Any]:
        """JSON-able dict (to hand the settings to the writer process)."""
        d = dataclasses.asdict(self)
        d["directory"] = str(self.directory)
        return d

    @classmethod
    def from_mapping(cls, m: Mapping[str, Any]) -> RecordingSettings:
        """Build from a mapping of field names (unknown keys are an error)."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(m) - names
        if unknown:
            raise RecordingError(f"unknown recording settings: {sorted(unknown)}")
        return cls(**dict(m))
