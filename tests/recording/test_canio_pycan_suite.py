"""python-can's own generic reader/writer test suite run against the ``.mcap`` plugin.

``ReaderWriterTest`` (python-can 4.6.1 ``test/logformats_test.py``, vendored verbatim under
``tests/recording/pycan_suite/``) writes python-can's example messages (standard, remote,
error and CAN FD frames; timestamps from 0.1 ms to 2017; channels None, 0, 42, "vcan0",
"awesome_channel") with the writer, reads them back with the reader and compares each
message in order with :meth:`can.Message.equals`, through a path and through a file object,
with explicit ``stop()`` and as a context manager.

Capability flags: every frame kind is checked, timestamps must come back exactly
(``allowed_timestamp_delta=0.0``), channels must come back equal, type included
(``preserves_channel=True``: None stays None, the int 42 stays an int), and the writer and
reader must close their files. Two checks are off, for reasons outside what MCAP can store:

* ``check_comments``: the suite looks for each comment as a ``str`` inside the file read in
  binary mode (``assertIn(str, bytes)``, a TypeError for any binary format, which is why
  python-can's BLF and MF4 tests turn it off too), and a zstd-compressed chunk would not hold
  the text literally anyway; the writer has no ``log_event``.
* ``test_append``: appending to an MCAP file is refused (ValueError); the suite would then
  re-create the file without ``append`` and lose the first half.
"""

from __future__ import annotations

from gateway.recording.canio import McapReader, McapWriter
from tests.recording.pycan_suite import logformats


class TestMcapFileFormat(logformats.ReaderWriterTest):
    """McapWriter / McapReader through python-can's ReaderWriterTest."""

    def _setup_instance(self) -> None:
        super()._setup_instance_helper(
            McapWriter,
            McapReader,
            binary_file=True,
            check_remote_frames=True,
            check_error_frames=True,
            check_fd=True,
            check_comments=False,
            test_append=False,
            allowed_timestamp_delta=0.0,
            preserves_channel=True,
            adds_default_channel=None,
            assert_file_closed=True,
        )
