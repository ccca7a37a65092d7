"""Fault injection, scheduled in simulated time.

A :class:`FaultSchedule` holds frozen fault descriptions. The plant applies the physical ones
(valve-amplifier fault, transport-delay change, density step) when its clock passes their
time, its sensor read-outs apply the sensor ones (stuck value, bias, noise burst, out-of-range
value, dropout), and the CAN device layer applies the bus ones (dropout of a device's frames,
heartbeat loss, bus flood, duplicate or foreign frames on the gateway's valve-command id).

Windowed faults are active for ``start_s <= t < end_s`` (``end_s=None``: for ever). Times are
simulated seconds.

Example::

    faults = FaultSchedule([
        SensorDropout("encoder", start_s=30.0, end_s=30.5),
        HeartbeatLoss("valve", start_s=60.0),
        DelayChange(at_s=100.0, delay_s=9.0),
    ])
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from typing import Literal, TypeVar

Device = Literal["encoder", "loadcell", "valve"]
"""A simulated device whose TPDO a sensor fault acts on ("valve" = the amplifier's status)."""

Node = Literal["encoder", "loadcell", "valve", "plc"]
"""A simulated node that sends a heartbeat."""

DEVICES: tuple[Device, ...] = ("encoder", "loadcell", "valve")
NODES: tuple[Node, ...] = ("encoder", "loadcell", "valve", "plc")


def _check_window(start_s: float, end_s: float | None) -> None:
    if not (math.isfinite(start_s) and start_s >= 0.0):
        raise ValueError(f"fault start_s must be finite and >= 0 (got {start_s})")
    if end_s is not None and not end_s > start_s:
        raise ValueError(f"fault end_s ({end_s}) must be > start_s ({start_s})")


def _check_device(device: str) -> None:
    if device not in DEVICES:
        raise ValueError(f"unknown device {device!r}; one of {', '.join(DEVICES)}")


class _Windowed:
    """Mixin of the faults active over a window [start_s, end_s)."""

    __slots__ = ()
    start_s: float
    end_s: float | None

    def active(self, t_s: float) -> bool:
        """The fault is active at simulated time ``t_s`` (s)."""
        return self.start_s <= t_s and (self.end_s is None or t_s < self.end_s)


@dataclass(frozen=True, slots=True)
class SensorDropout(_Windowed):
    """The device sends no TPDO frames (its heartbeat continues).

    Attributes:
        device: "encoder", "loadcell" or "valve".
    """

    device: Device
    start_s: float
    end_s: float | None = None

    def __post_init__(self) -> None:
        _check_device(self.device)
        _check_window(self.start_s, self.end_s)


@dataclass(frozen=True, slots=True)
class StuckValue(_Windowed):
    """The device keeps sending the value it measured when the fault began.

    Attributes:
        device: "encoder", "loadcell" or "valve".
    """

    device: Device
    start_s: float
    end_s: float | None = None

    def __post_init__(self) -> None:
        _check_device(self.device)
        _check_window(self.start_s, self.end_s)


@dataclass(frozen=True, slots=True)
class Bias(_Windowed):
    """An offset on the device's primary value.

    Attributes:
        device: "encoder" (angle, deg), "loadcell" (mass flow, t/h) or "valve" (current, mA).
        offset: the offset in the primary value's unit.
    """

    device: Device
    offset: float
    start_s: float
    end_s: float | None = None

    def __post_init__(self) -> None:
        _check_device(self.device)
        _check_window(self.start_s, self.end_s)


@dataclass(frozen=True, slots=True)
class NoiseBurst(_Windowed):
    """Extra white noise on the device's primary value.

    Attributes:
        device: "encoder" (deg), "loadcell" (t/h) or "valve" (mA).
        std: standard deviation in the primary value's unit.
    """

    device: Device
    std: float
    start_s: float
    end_s: float | None = None

    def __post_init__(self) -> None:
        _check_device(self.device)
        _check_window(self.start_s, self.end_s)
        if not self.std >= 0.0:
            raise ValueError(f"noise std must be >= 0 (got {self.std})")


@dataclass(frozen=True, slots=True)
class OutOfRange(_Windowed):
    """The device's primary value is replaced by an implausible one.

    The value must still fit the DBC signal (e.g. a load cell at 25000 t/h, an encoder at
    400 deg); a value the codec cannot encode is counted as an encode error and not sent.

    Attributes:
        device: "encoder" (deg), "loadcell" (t/h) or "valve" (mA).
        value: the reported value in the primary value's unit.
    """

    device: Device
    value: float
    start_s: float
    end_s: float | None = None

    def __post_init__(self) -> None:
        _check_device(self.device)
        _check_window(self.start_s, self.end_s)


@dataclass(frozen=True, slots=True)
class HeartbeatLoss(_Windowed):
    """The node sends no heartbeat (its TPDOs continue).

    Attributes:
        node: "encoder", "loadcell", "valve" or "plc".
    """

    node: Node
    start_s: float
    end_s: float | None = None

    def __post_init__(self) -> None:
        if self.node not in NODES:
            raise ValueError(f"unknown node {self.node!r}; one of {', '.join(NODES)}")
        _check_window(self.start_s, self.end_s)


@dataclass(frozen=True, slots=True)
class ValveAmpFault:
    """The amplifier latches a fault at ``at_s`` (null current until a FaultReset).

    Attributes:
        at_s: simulated time, s.
        reason: free text (recorded in the amplifier).
    """

    at_s: float
    reason: str = "injected"

    def __post_init__(self) -> None:
        _check_window(self.at_s, None)


@dataclass(frozen=True, slots=True)
class BusFlood(_Windowed):
    """Frames of a (high-priority) id sent at ``rate_hz`` while active.

    Attributes:
        rate_hz: frames per second.
        arbitration_id: their 11-bit id (default 0x001: wins every arbitration).
        dlc: their length, bytes.
    """

    start_s: float
    end_s: float | None = None
    rate_hz: float = 2000.0
    arbitration_id: int = 0x001
    dlc: int = 8

    def __post_init__(self) -> None:
        _check_window(self.start_s, self.end_s)
        if not 0.0 < self.rate_hz <= 100_000.0:
            raise ValueError(f"flood rate_hz must be in (0, 100000] (got {self.rate_hz})")
        if not 0 <= self.arbitration_id <= 0x7FF:
            raise ValueError(f"flood arbitration_id must be 11-bit (got {self.arbitration_id})")
        if not 0 <= self.dlc <= 8:
            raise ValueError(f"flood dlc must be 0..8 (got {self.dlc})")


@dataclass(frozen=True, slots=True)
class CommandInjection(_Windowed):
    """Extra frames on the gateway's valve-command id (0x200 + valve id) while active.

    ``kind="duplicate"`` repeats the last command frame the gateway sent; ``kind="foreign"``
    sends a command of its own (a second master): ``enable`` and ``current_ma``. The valve
    amplifier receives them too, as it would on a real bus.

    Attributes:
        kind: "duplicate" or "foreign".
        rate_hz: frames per second.
        enable: Enable bit of foreign frames.
        current_ma: set-point of foreign frames, mA.
    """

    start_s: float
    end_s: float | None = None
    kind: Literal["duplicate", "foreign"] = "foreign"
    rate_hz: float = 50.0
    enable: bool = True
    current_ma: float = 5.0

    def __post_init__(self) -> None:
        _check_window(self.start_s, self.end_s)
        if self.kind not in ("duplicate", "foreign"):
            raise ValueError(f"command injection kind must be duplicate or foreign ({self.kind})")
        if not 0.0 < self.rate_hz <= 10_000.0:
            raise ValueError(f"injection rate_hz must be in (0, 10000] (got {self.rate_hz})")


@dataclass(frozen=True, slots=True)
class DelayChange:
    """The true transport delay becomes ``delay_s`` at ``at_s`` (the belt changed speed).

    Attributes:
        at_s: simulated time, s.
        delay_s: the new delay, s (at most the belt's ``max_delay_s``).
    """

    at_s: float
    delay_s: float

    def __post_init__(self) -> None:
        _check_window(self.at_s, None)
        if not self.delay_s >= 0.0:
            raise ValueError(f"delay_s must be >= 0 (got {self.delay_s})")


@dataclass(frozen=True, slots=True)
class DensityStep:
    """The material density is multiplied by ``factor`` from ``at_s`` on (a new material).

    Attributes:
        at_s: simulated time, s.
        factor: multiplicative density factor (cumulative with earlier steps).
    """

    at_s: float
    factor: float

    def __post_init__(self) -> None:
        _check_window(self.at_s, None)
        if not 0.0 < self.factor <= 10.0:
            raise ValueError(f"density factor must be in (0, 10] (got {self.factor})")


Fault = (
    SensorDropout
    | StuckValue
    | Bias
    | NoiseBurst
    | OutOfRange
    | HeartbeatLoss
    | ValveAmpFault
    | BusFlood
    | CommandInjection
    | DelayChange
    | DensityStep
)
"""Any fault description."""

PlantEvent = ValveAmpFault | DelayChange | DensityStep
"""Faults the plant applies once, at their time."""

F = TypeVar("F")


def event_time(fault: PlantEvent) -> float:
    """Simulated time at which a one-shot plant fault happens, s."""
    return fault.at_s


class FaultSchedule:
    """An ordered collection of faults; add more at any time (also while running).

    Args:
        faults: initial faults.
    """

    def __init__(self, faults: Iterable[Fault] = ()) -> None:
        self._faults: list[Fault] = []
        self.version = 0
        """Incremented on every change (caches key on it)."""
        for f in faults:
            self.add(f)

    def add(self, fault: Fault) -> None:
        """Schedule another fault."""
        self._faults.append(fault)
        self.version += 1

    def __iter__(self) -> Iterator[Fault]:
        return iter(self._faults)

    def __len__(self) -> int:
        return len(self._faults)

    def of_type(self, kind: type[F]) -> list[F]:
        """All faults of one type, in the order added."""
        return [f for f in self._faults if isinstance(f, kind)]

    def plant_events(self) -> list[PlantEvent]:
        """The one-shot plant faults, ordered by time (stable)."""
        events: list[PlantEvent] = [
            f for f in self._faults if isinstance(f, ValveAmpFault | DelayChange | DensityStep)
        ]
        return sorted(events, key=event_time)

    def device_active(self, kind: type[F], device: str, t_s: float) -> list[F]:
        """Active windowed faults of ``kind`` on ``device`` (or node) at time ``t_s``."""
        out: list[F] = []
        for f in self._faults:
            if isinstance(f, kind) and isinstance(f, _Windowed) and f.active(t_s):
                target = getattr(f, "device", None) or getattr(f, "node", None)
                if target == device:
                    out.append(f)
        return out

    def active(self, kind: type[F], t_s: float) -> list[F]:
        """Active windowed faults of ``kind`` at time ``t_s`` (bus-wide ones)."""
        return [
            f
            for f in self._faults
            if isinstance(f, kind) and isinstance(f, _Windowed) and f.active(t_s)
        ]
