"""CANopen heartbeat codec (COB-ID 0x700 + node id, one byte NMT state)."""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import can
import cantools.database

from drivers.common import FrameCodec, Invalid


class NmtState(IntEnum):
    """CANopen NMT states carried by the heartbeat."""

    BOOTUP = 0
    STOPPED = 4
    OPERATIONAL = 5
    PRE_OPERATIONAL = 127


@dataclass(frozen=True, slots=True)
class Heartbeat:
    """One heartbeat.

    Attributes:
        timestamp_s: frame timestamp, in s.
        node_id: the producing node.
        state: its NMT state.
    """

    timestamp_s: float
    node_id: int
    state: NmtState


class HeartbeatCodec:
    """Pure codec of one node's heartbeat.

    Args:
        db: the DBC database.
        node_name: device name; the DBC message is ``<NAME>_HEARTBEAT``.
        node_id: the node's CANopen id.
    """

    def __init__(self, db: cantools.database.can.Database, node_name: str, node_id: int) -> None:
        self._frame = FrameCodec(db, f"{node_name.upper()}_HEARTBEAT", node_id)
        self._frame.require_signals("NmtState")
        self.frame_id = self._frame.frame_id
        self.node_id = node_id
        self.node_name = node_name

    def decode(self, msg: can.Message) -> Heartbeat | Invalid:
        """Decode a heartbeat; never raises."""
        v = self._frame.decode_values(msg)
        if isinstance(v, Invalid):
            return v
        raw = int(v["NmtState"])
        try:
            state = NmtState(raw)
        except ValueError:
            return Invalid(
                float(msg.timestamp), msg.arbitration_id, f"{self._frame.name}: NMT state {raw}"
            )
        return Heartbeat(timestamp_s=float(msg.timestamp), node_id=self.node_id, state=state)

    def encode(self, heartbeat: Heartbeat) -> can.Message:
        """Encode a heartbeat."""
        return self._frame.encode_values({"NmtState": int(heartbeat.state)}, heartbeat.timestamp_s)
