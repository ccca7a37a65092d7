"""``python -m gateway`` is the ``reclaimer-gateway`` command."""

import sys

from gateway.cli.main import main

sys.exit(main())
