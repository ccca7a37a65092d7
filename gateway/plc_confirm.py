"""Confirmation of the PLC's command: no single frame moves the machine out of STOP.

E2E (a CRC and an alive counter) detects a second sender on the PLC id only with the real
sender's *next* frame: a sender that knows the CRC and takes the counter one step ahead gets
one frame accepted before the real PLC's next frame betrays it. So one frame must never be
enough to change what the machine does. The receiver runs every frame on the PLC command id
through :func:`on_frame` (in kernel-stamp order, with its receive time) and safety acts on
the **confirmed** command only:

- a request that leaves STOP, changes the mode, or moves the set-point or the manual current
  beyond a small step (``safety.plc_confirm_setpoint_step_t_h``,
  ``safety.plc_confirm_current_step_ma``) from the confirmed command becomes the confirmed
  command only once ``safety.plc_confirm_frames`` consecutive frames (alive counter +1 each,
  E2E-valid) agree on it, and their receive times span at least
  ``(frames - 1) / safety.plc_max_rate_hz``. With the defaults (3 frames, 15 Hz) that is
  0.133 s, longer than the real PLC's 0.1 s period: whatever the attacker's timing, a real
  frame falls inside the window. Until then the previous confirmed command stays, with its
  set-point and manual current;
- any E2E error (wrong CRC or length, repeated or skipped counter) restarts the count;
- a counter gap within the tolerance (lost frames) restarts it too: the frames agreeing must be
  consecutive;
- a STOP (a CRC-valid frame requesting it, even one failing its counter check) is confirmed at
  once: stopping is never delayed;
- a change within the small steps is taken at once (a PLC ramping its set-point in small
  steps is followed frame by frame).
- the fault-reset bit is confirmed the same way: the confirmed command carries it only once
  ``safety.plc_confirm_frames`` consecutive in-sequence, E2E-valid frames over the same span
  carried it (a PLC holds it while the button is pressed; the simulated and command-line
  panels hold it for 0.5 s), so one forged frame cannot clear a trip either. Its release is
  taken at once.

A **counter taken over** is a second sender, reported by :func:`on_frame` as a reason: after a
frame accepted as in sequence (counter ``a``), a CRC-valid frame with the same counter ``a``
but different data, or with a counter behind ``a`` by 1..``max_delta``. A single sender never
does either (a PLC reboot, counter back to 0, could; it is a PLC loss anyway). The attacker's
frame is the accepted one, the real PLC's next frame the betraying one, one PLC period later
at most.

Pure: the state is a frozen value, the receiver keeps it under its lock.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

from drivers.plc import PlcCommand, PlcMode

if TYPE_CHECKING:
    from gateway.config import SafetyConfig

COUNTER_MODULO = 16
"""The PLC's alive counter counts 0..15 and wraps (see :mod:`drivers.e2e`)."""


@dataclass(frozen=True, slots=True)
class ConfirmPolicy:
    """How a PLC command is confirmed.

    Attributes:
        frames: consecutive agreeing frames that confirm a change (1 = one frame decides).
        min_span_s: the least time between the receive times of the first and the last of
            them, s.
        setpoint_step_t_h: a set-point change up to this from the confirmed one is taken at
            once, t/h.
        current_step_ma: a manual-current change up to this is taken at once, mA.
        max_delta: the largest accepted alive-counter increment
            (``safety.e2e_max_delta_counter``): a counter behind the accepted one by up to
            this is a counter taken over.
    """

    frames: int = 3
    min_span_s: float = 2.0 / 15.0
    setpoint_step_t_h: float = 50.0
    current_step_ma: float = 0.5
    max_delta: int = 2

    @classmethod
    def from_safety(cls, s: SafetyConfig) -> ConfirmPolicy:
        """The policy of a ``safety:`` section."""
        return cls(
            frames=s.plc_confirm_frames,
            min_span_s=(s.plc_confirm_frames - 1) / s.plc_max_rate_hz,
            setpoint_step_t_h=s.plc_confirm_setpoint_step_t_h,
            current_step_ma=s.plc_confirm_current_step_ma,
            max_delta=s.e2e_max_delta_counter,
        )


@dataclass(frozen=True, slots=True)
class ConfirmState:
    """What the confirmation remembers between frames.

    Attributes:
        confirmed: the command safety acts on, or None before the first confirmed one.
        candidate: the first frame of the request waiting for confirmation, or None.
        frames: agreeing consecutive frames of the candidate so far.
        since_rx_s: receive time of the candidate's first frame, s (loop clock).
        accepted: (counter, data) of the last frame accepted as in sequence, or None.
        restarts: candidates abandoned (an E2E error, a gap, a disagreeing frame), cumulative.
        reset_frames: consecutive in-sequence, E2E-valid frames carrying the fault-reset bit.
        reset_since_rx_s: receive time of the first of them, s (loop clock).
    """

    confirmed: PlcCommand | None = None
    candidate: PlcCommand | None = None
    frames: int = 0
    since_rx_s: float = 0.0
    accepted: tuple[int, bytes] | None = None
    restarts: int = 0
    reset_frames: int = 0
    reset_since_rx_s: float = 0.0


def agrees(a: PlcCommand, b: PlcCommand, policy: ConfirmPolicy) -> bool:
    """``a`` asks the same as ``b``: the same mode, the set-point and the manual current
    within the small steps."""
    return (
        a.mode == b.mode
        and abs(a.setpoint_t_h - b.setpoint_t_h) <= policy.setpoint_step_t_h + 1e-9
        and abs(a.manual_current_ma - b.manual_current_ma) <= policy.current_step_ma + 1e-9
    )


def takeover(
    accepted: tuple[int, bytes] | None,
    counter: int,
    data: bytes,
    max_delta: int,
    *,
    reordered: bool = False,
) -> str | None:
    """Why a CRC-valid frame that failed its counter check (or was read out of stamp order,
    ``reordered``) shows a second sender, or None. ``accepted`` is (counter, data) of the
    last frame accepted as in sequence."""
    if accepted is None:
        return None
    last, last_data = accepted
    back = (last - counter) % COUNTER_MODULO
    if back == 0 and data != last_data:
        return (
            f"PLC command counter {counter} repeated with different data: a second sender "
            "took the counter over"
        )
    if not reordered and 1 <= back <= max_delta:
        return (
            f"PLC command counter went back from {last} to {counter}: a second sender took "
            "the counter over"
        )
    return None


def _follows(accepted: tuple[int, bytes] | None, counter: int) -> bool:
    """``counter`` is the one after the last frame accepted as in sequence."""
    return accepted is not None and (counter - accepted[0]) % COUNTER_MODULO == 1


def _spans(frames: int, since_rx_s: float, rx_s: float, policy: ConfirmPolicy) -> bool:
    """``frames`` agreeing frames from ``since_rx_s`` to ``rx_s`` (s) confirm a request."""
    return frames >= policy.frames and rx_s - since_rx_s >= policy.min_span_s - 1e-9


def _restart(st: ConfirmState) -> ConfirmState:
    if st.candidate is None:
        return st
    return replace(st, candidate=None, frames=0, restarts=st.restarts + 1)


def _mode_step(
    st: ConfirmState,
    policy: ConfirmPolicy,
    command: PlcCommand | None,
    data: bytes,
    rx_s: float,
    *,
    e2e_error: bool,
    reordered: bool = False,
) -> tuple[ConfirmState, str | None]:
    """:func:`on_frame` for the mode, set-point and manual current (the reset bit aside)."""
    if command is None:
        return _restart(st), None
    stop = command.mode == PlcMode.STOP
    if reordered or e2e_error:
        reason = takeover(st.accepted, command.counter, data, policy.max_delta, reordered=reordered)
        if e2e_error:
            st = _restart(st)
        if stop:  # fail-safe: a STOP is obeyed from any CRC-valid frame
            base = st.confirmed if st.confirmed is not None else command
            st = _restart(replace(st, confirmed=replace(base, mode=PlcMode.STOP)))
        return st, reason
    consecutive = _follows(st.accepted, command.counter)
    st = replace(st, accepted=(command.counter, data))
    if stop or (st.confirmed is not None and agrees(command, st.confirmed, policy)):
        return replace(_restart(st), confirmed=command), None
    if st.candidate is not None and consecutive and agrees(command, st.candidate, policy):
        st = replace(st, frames=st.frames + 1)
    else:
        st = replace(_restart(st), candidate=command, frames=1, since_rx_s=rx_s)
    if _spans(st.frames, st.since_rx_s, rx_s, policy):
        st = replace(st, confirmed=command, candidate=None, frames=0)
    return st, None


def on_frame(
    st: ConfirmState,
    policy: ConfirmPolicy,
    command: PlcCommand | None,
    data: bytes,
    rx_s: float,
    *,
    e2e_error: bool,
    reordered: bool = False,
) -> tuple[ConfirmState, str | None]:
    """One frame on the PLC command id; returns the new state and, if the frame shows that
    a second sender took the counter over, why. Pure.

    Args:
        st: the state before the frame.
        policy: how to confirm.
        command: the decoded command, or None for a frame that failed its CRC or length.
        data: the frame's data bytes.
        rx_s: its receive time (kernel stamp on the loop clock), s.
        e2e_error: the frame failed the E2E check (CRC, length, repeated or skipped counter).
        reordered: the frame was stamped before the one last accepted (read out of order;
            the receiver does not check its counter): it confirms nothing.
    """
    new, reason = _mode_step(
        st, policy, command, data, rx_s, e2e_error=e2e_error, reordered=reordered
    )
    frames, since = st.reset_frames, st.reset_since_rx_s
    if command is None or e2e_error:
        frames = 0
    elif not reordered:  # a frame read out of order confirms nothing and breaks nothing
        if not command.fault_reset:
            frames = 0
        elif frames > 0 and _follows(st.accepted, command.counter):
            frames += 1
        else:
            frames, since = 1, rx_s
    held = _spans(frames, since, rx_s, policy)
    confirmed = new.confirmed
    if confirmed is not None and confirmed.fault_reset != held:
        confirmed = replace(confirmed, fault_reset=held)
    return replace(new, confirmed=confirmed, reset_frames=frames, reset_since_rx_s=since), reason
