"""The byte protocol from producer lanes (control/rx threads) to the writer.

Each producer thread owns a *lane*: a bytearray batch and a non-blocking pipe. A lane's byte
stream is a sequence of records, all little-endian, each starting with a kind byte. Producers
do the least work possible (one ``struct.pack`` per frame); the writer turns records into CDR
and MCAP. Definitions (channel names, topics) are sent in-lane before their first use, so the
writer never sees a reference before its definition even with several lanes.

Records:

- ``FRAME``: kind u8, chan u8 (lane-local channel index), is_extended, is_rtr, is_error,
  is_fd, bitrate_switch, error_state_indicator, tx (7 bool), dlc u8, n u8, timestamp f64
  (s, UNIX epoch), arbitration_id u32, then ``n`` data bytes;
- ``CHANNEL``: kind, chan u8, name length u16, name (UTF-8);
- ``TOPIC``: kind, topic id u16, JSON length u32, JSON ``{topic, schema, msgdef}``;
- ``MESSAGE``: kind, topic id u16, log_time u64 (ns, UNIX epoch), payload length u32, CDR;
- ``DROPS``: kind, total records dropped so far by this lane u64, wall time u64 (ns).
"""

from __future__ import annotations

import struct
from typing import Final

FRAME: Final = 1
CHANNEL: Final = 2
TOPIC: Final = 3
MESSAGE: Final = 4
DROPS: Final = 5

FRAME_STRUCT: Final = struct.Struct("<BB???????BBdI")
CHANNEL_STRUCT: Final = struct.Struct("<BBH")
TOPIC_STRUCT: Final = struct.Struct("<BHI")
MESSAGE_STRUCT: Final = struct.Struct("<BHQI")
DROPS_STRUCT: Final = struct.Struct("<BQQ")

#: Largest classic frame record on the wire (bytes): header + 8 data bytes.
CLASSIC_FRAME_BYTES: Final = FRAME_STRUCT.size + 8
