"""``python -m gateway.recording.writer_main``: the recorder's writer process entry point."""

import sys

from gateway.recording.writer_process import main

if __name__ == "__main__":
    sys.exit(main())
