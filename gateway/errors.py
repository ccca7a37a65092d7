"""The one exception tree raised outside the control loop.

Inside the loop errors are values (see :mod:`drivers.common`); outside it every failure is a
:class:`GatewayError` subclass, raised ``from`` its cause.
"""

from __future__ import annotations


class GatewayError(Exception):
    """Root of every error the gateway raises on purpose."""


class ConfigError(GatewayError):
    """The configuration file is missing, unreadable, malformed or violates the schema.

    ``problems`` holds one ``"yaml.path: message"`` line per problem.
    """

    def __init__(self, problems: list[str]) -> None:
        self.problems = list(problems)
        super().__init__("\n".join(self.problems))


class DriverError(GatewayError):
    """A codec cannot be built (bad DBC, missing message or signal)."""


class BusError(GatewayError):
    """A CAN bus cannot be opened or has failed."""


class ControlError(GatewayError):
    """A controller cannot be designed or discretised from the given model."""


class RecordingError(GatewayError):
    """A recording cannot be written, read or recovered."""


class SafetyError(GatewayError):
    """The safety layer cannot put the valve into its safe state."""


class AnalysisError(GatewayError):
    """A recording or CSV file cannot be analysed (bad column, unparsable row, no data)."""


class NotIdentifiableError(AnalysisError):
    """The data do not determine the model (too little excitation, too few samples).

    The message is ``"not identifiable: <reason>"``.
    """

    def __init__(self, reason: str) -> None:
        self.reason = reason
        super().__init__(f"not identifiable: {reason}")
