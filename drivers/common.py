"""What every codec shares: the invalid-frame value and one DBC message re-based on a node id.

A codec never raises while decoding: a frame with the wrong id, length or flags, or a signal
outside its DBC range, decodes to :class:`Invalid` with the reason. Encoding a value outside a
signal's range raises :class:`~drivers.errors.DriverError`; it is never silently clamped.
"""

from __future__ import annotations

from dataclasses import dataclass

import can
import cantools.database
from cantools.database.can import Message as DbcMessage

from drivers import e2e
from drivers.errors import DriverError

#: CANopen: the function code occupies the upper four bits of the 11-bit COB-ID.
FUNCTION_CODE_MASK = 0x780
NODE_ID_MASK = 0x07F


@dataclass(frozen=True, slots=True)
class Invalid:
    """A frame that could not be decoded into a reading.

    Attributes:
        timestamp_s: the frame's timestamp, in s (receive clock).
        arbitration_id: the frame's CAN id.
        reason: why it is invalid, in words (e.g. "DLC 3, expected 8").
    """

    timestamp_s: float
    arbitration_id: int
    reason: str


def cob_id(dbc_frame_id: int, node_id: int) -> int:
    """COB-ID of a DBC message re-based on ``node_id`` (function code + node id)."""
    if not 1 <= node_id <= 127:
        raise DriverError(f"node id {node_id} outside 1..127")
    return (dbc_frame_id & FUNCTION_CODE_MASK) | node_id


class FrameCodec:
    """One DBC message at one node id: the shared decode/encode machinery.

    Args:
        db: the loaded DBC database.
        message_name: the DBC message this codec speaks.
        node_id: the CANopen node id the COB-ID is re-based on.
    """

    def __init__(
        self,
        db: cantools.database.can.Database,
        message_name: str,
        node_id: int,
        *,
        e2e_protected: bool = False,
    ) -> None:
        try:
            self.message: DbcMessage = db.get_message_by_name(message_name)
        except KeyError as e:
            raise DriverError(f"DBC has no message {message_name!r}") from e
        self.name = message_name
        self.frame_id = cob_id(self.message.frame_id, node_id)
        self.length = self.message.length
        # (name, minimum, maximum, half a bit) per signal, for the range check.
        self._ranges: list[tuple[str, float, float, float]] = [
            (
                s.name,
                float(s.minimum) if s.minimum is not None else float("-inf"),
                float(s.maximum) if s.maximum is not None else float("inf"),
                abs(float(s.scale)) / 2.0,
            )
            for s in self.message.signals
        ]
        # E2E (AUTOSAR Profile 2, drivers.e2e): the DataIDList, None for unprotected frames.
        self.data_id_list: bytes | None = None
        if e2e_protected:
            self.data_id_list = self._profile2_layout()

    def _profile2_layout(self) -> bytes:
        """The message's DataIDList, after checking it has the Profile 2 layout: Crc at bits
        0..7, AliveCounter at bits 8..11, nothing else in bits 0..11. Raises DriverError."""
        where = f"DBC message {self.name} (E2E Profile 2)"
        sig = {s.name: s for s in self.message.signals}
        for name, start, length in ((e2e.CRC_SIGNAL, 0, 8), (e2e.COUNTER_SIGNAL, 8, 4)):
            s = sig.get(name)
            if (
                s is None
                or s.start != start
                or s.length != length
                or s.byte_order != "little_endian"
            ):
                raise DriverError(
                    f"{where} needs signal {name} at bits {start}|{length}, little endian"
                )
        for s in self.message.signals:
            if s.name not in (e2e.CRC_SIGNAL, e2e.COUNTER_SIGNAL) and s.start < 12:
                raise DriverError(f"{where}: signal {s.name} overlaps the E2E header (bits 0..11)")
        if self.length < e2e.MIN_LENGTH:
            raise DriverError(f"{where} is {self.length} bytes, needs at least 2")
        try:
            ids = e2e.data_id_list(self.message)
        except ValueError as e:
            raise DriverError(f"{where}: {e}") from e
        if ids is None:
            raise DriverError(f"{where} has no {e2e.DATA_ID_LIST_ATTRIBUTE} attribute")
        weak = e2e.undetected_counter_changes(ids, self.length)
        if weak:
            raise DriverError(
                f"{where}: its {e2e.DATA_ID_LIST_ATTRIBUTE} lets the CRC miss {len(weak)} "
                f"counter change(s), e.g. {weak[0][0]} -> {weak[0][1]}; choose another list"
            )
        return ids

    def require_signals(self, *names: str) -> None:
        """Raise DriverError unless the message carries every named signal."""
        have = {s.name for s in self.message.signals}
        missing = [n for n in names if n not in have]
        if missing:
            raise DriverError(f"DBC message {self.name} lacks signal(s) {', '.join(missing)}")

    def decode_values(self, msg: can.Message) -> dict[str, float] | Invalid:
        """Decoded physical signal values of ``msg``, or Invalid with the reason."""
        ts = float(msg.timestamp)
        if msg.arbitration_id != self.frame_id or msg.is_extended_id:
            kind = "extended" if msg.is_extended_id else "standard"
            return Invalid(
                ts,
                msg.arbitration_id,
                f"{self.name}: id 0x{msg.arbitration_id:X} ({kind}), expected 0x{self.frame_id:X}",
            )
        if msg.is_error_frame:
            return Invalid(ts, msg.arbitration_id, f"{self.name}: error frame")
        if msg.is_remote_frame:
            return Invalid(ts, msg.arbitration_id, f"{self.name}: remote frame")
        if msg.is_fd:
            return Invalid(ts, msg.arbitration_id, f"{self.name}: CAN FD frame, expected classic")
        if len(msg.data) != self.length or msg.dlc != self.length:
            return Invalid(
                ts,
                msg.arbitration_id,
                f"{self.name}: DLC {msg.dlc} with {len(msg.data)} data bytes, "
                f"expected {self.length}",
            )
        if self.data_id_list is not None and not e2e.crc_ok(bytes(msg.data), self.data_id_list):
            want = e2e.protect(bytes(msg.data), self.data_id_list)[0]
            return Invalid(
                ts,
                msg.arbitration_id,
                f"{self.name}: E2E CRC 0x{msg.data[0]:02X}, expected 0x{want:02X} "
                f"(Profile 2, counter {e2e.frame_counter(bytes(msg.data))})",
            )
        try:
            raw = self.message.decode(bytes(msg.data), decode_choices=False, scaling=True)
        except Exception as e:  # cantools raises several types; a codec never raises
            return Invalid(ts, msg.arbitration_id, f"{self.name}: undecodable ({e})")
        values: dict[str, float] = {}
        if not isinstance(raw, dict):
            return Invalid(ts, msg.arbitration_id, f"{self.name}: not a plain message")
        for name, lo, hi, half_bit in self._ranges:
            v = float(raw[name])  # type: ignore[arg-type]
            if not (lo - half_bit <= v <= hi + half_bit):
                return Invalid(
                    ts,
                    msg.arbitration_id,
                    f"{self.name}.{name} = {v:g} outside its range [{lo:g}, {hi:g}]",
                )
            values[name] = v
        return values

    def encode_values(
        self, values: dict[str, float | int | bool], timestamp_s: float
    ) -> can.Message:
        """A frame carrying ``values`` (physical units). Raises DriverError if out of range."""
        for name, lo, hi, half_bit in self._ranges:
            v = float(values[name])
            if not (lo - half_bit <= v <= hi + half_bit) or v != v:
                raise DriverError(f"{self.name}.{name} = {v:g} outside its range [{lo:g}, {hi:g}]")
        try:
            data = self.message.encode(
                {k: (int(v) if isinstance(v, bool) else v) for k, v in values.items()},
                scaling=True,
                strict=True,
            )
        except Exception as e:
            raise DriverError(f"{self.name}: cannot encode {values!r}: {e}") from e
        if self.data_id_list is not None:
            data = e2e.protect(bytes(data), self.data_id_list)
        return can.Message(
            timestamp=timestamp_s,
            arbitration_id=self.frame_id,
            is_extended_id=False,
            dlc=self.length,
            data=data,
        )


def load_dbc(path: str) -> cantools.database.can.Database:
    """Load a DBC file. Raises DriverError naming the file on any failure."""
    try:
        db = cantools.database.load_file(path, database_format="dbc", strict=True)
    except FileNotFoundError as e:
        raise DriverError(f"{path}: no such DBC file") from e
    except OSError as e:
        raise DriverError(f"{path}: cannot read DBC ({e.strerror})") from e
    except Exception as e:
        raise DriverError(f"{path}: invalid DBC: {e}") from e
    if not isinstance(db, cantools.database.can.Database):
        raise DriverError(f"{path}: not a CAN database")
    return db
