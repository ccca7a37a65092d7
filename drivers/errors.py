"""The root of the project's one exception tree, and the errors the drivers raise.

The tree is rooted here, in ``drivers/``, because ``drivers/`` imports nothing of ``gateway/``:
:mod:`gateway.errors` re-exports these classes (the very same objects) and adds its own
subclasses of :class:`GatewayError`, so ``except GatewayError`` catches a codec's or a bus's
failure and ``GatewayError -> DriverError, BusError, ConfigError, ...`` is one tree.
"""

from __future__ import annotations


class GatewayError(Exception):
    """Root of every error the gateway (drivers included) raises on purpose."""


class DriverError(GatewayError):
    """A codec cannot be built (bad DBC, missing message or signal) or cannot encode a value."""


class BusError(GatewayError):
    """A CAN bus cannot be opened or has failed."""


__all__ = ["BusError", "DriverError", "GatewayError"]
