"""Flight recorder: every CAN frame and controller tick to crash-safe MCAP files.

Public API: :class:`Recorder` (producer side, used by the daemon), :class:`RecordingSettings`,
:class:`Direction`, the schema helpers (:class:`MessageSchema`, :class:`Field`,
:func:`schema_from_dataclass`), the standard gateway schemas (:mod:`.schemas`), reading
(:class:`RecordingReader`) and :func:`recover`.
"""

from gateway.recording.canframe import FRAMES_TOPIC, Direction
from gateway.recording.reader import RecordingReader
from gateway.recording.recorder import Recorder, RecorderEvent, RecorderStats, open_recorder
from gateway.recording.recover import RecoveryReport, recover, recover_directory
from gateway.recording.schema import Field, MessageSchema, schema_from_dataclass
from gateway.recording.settings import RecordingSettings

__all__ = [
    "FRAMES_TOPIC",
    "Direction",
    "Field",
    "MessageSchema",
    "Recorder",
    "RecorderEvent",
    "RecorderStats",
    "RecordingReader",
    "RecordingSettings",
    "RecoveryReport",
    "open_recorder",
    "recover",
    "recover_directory",
    "schema_from_dataclass",
]
