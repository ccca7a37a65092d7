"""A real CAN controller's faults -> the ``can_faults`` section of logs/bench/reliability.json.

Issue 18, part 3. The real gateway against the simulated reclaimer on a virtual bus in
simulated time (:mod:`gateway.cosim`), reclaiming in AUTO when the fault comes:

- ``bus_off``: a CAN_ERR_BUSOFF error frame; bound one tick (the trip takes effect in the
  tick that reads it). CAN_ERR_RESTARTED follows 1 s later: the gateway must still be tripped
  until the reset 2 s after that (``latched_after_restart``), then AUTO again.
- ``bus_errors``: protocol-violation error frames at 2x the trip rate
  (``safety.bus_errors_trip`` per ``safety.bus_error_window_s``); bound: the time the limit
  takes to fill at that rate + one tick. The same frames at 0.4x the rate for 10 s: counted,
  no trip (``below_rate_trips`` 0).
- ``link_down``: every send and receive fails with ENETDOWN for 2 s (``ip link set can0
  down``); ``enobufs``: every send fails with ENOBUFS for 0.5 s (a full TX queue). Bound one
  tick to the safe state; the reopen after the link is back within the backoff in force
  then + one tick (bound: ``bus.reopen_backoff_max_s`` + one tick); no non-safe command
  after the trip; still tripped 1 s after the reopen (a reopen never re-enables the valve).

Run: ``python -m bench.can_faults`` (this section only) or ``python -m bench.reliability``.
"""

from __future__ import annotations

import errno
import json
from collections.abc import Callable
from typing import Any

import can

from bench.reliability import OUT, SAFE, SHIPPED, T_ATTACK, T_AUTO, T_STOP, make_cfg, write_sections
from drivers.plc import PlcMode
from gateway import can_errors as ce
from gateway.cosim import CoSim, cosim, spy_valve_commands
from gateway.daemon import TickReport
from gateway.safety import SafetyEvent, State

TICK = SHIPPED.loop.period_s


def _run(
    end_s: float,
    schedule: Callable[[CoSim, Callable[[float, Callable[[], None]], None]], None],
    *,
    reset_s: float | None = None,
) -> tuple[list[TickReport], list[SafetyEvent], list[tuple[float, Any]], CoSim]:
    reports: list[TickReport] = []
    events: list[SafetyEvent] = []
    cfg = make_cfg()
    with cosim(cfg, on_tick=reports.append, on_event=events.append) as cs:
        sent = spy_valve_commands(cs.gateway)
        injector = can.Bus(
            interface="virtual", channel=cs.channel, ignore_config=True, preserve_timestamps=True
        )
        try:
            cs.clock.at(T_STOP, lambda: cs.panel.set_mode(PlcMode.STOP))
            cs.clock.at(T_AUTO, lambda: cs.panel.set_mode(PlcMode.AUTO))
            if reset_s is not None:
                cs.clock.at(reset_s - 1.0, lambda: cs.panel.set_mode(PlcMode.STOP))
                cs.clock.at(reset_s, cs.panel.request_fault_reset)
                cs.clock.at(reset_s + 1.0, lambda: cs.panel.set_mode(PlcMode.AUTO))

            def at(t: float, act: Callable[[], None]) -> None:
                cs.clock.at(t, act)

            cs.injector = injector  # type: ignore[attr-defined]
            schedule(cs, at)
            cs.run_for(end_s)
        finally:
            injector.shutdown()
    return reports, events, sent, cs


def _error(cs: CoSim, classes: int, data: bytes = bytes(8)) -> None:
    t = cs.clock.now_ns() * 1e-9
    cs.injector.send(ce.error_frame(classes, data, timestamp=t))  # type: ignore[attr-defined]


def _first(reports: list[TickReport], after_s: float, states: set[State]) -> TickReport | None:
    return next((r for r in reports if r.time_s >= after_s and r.state in states), None)


def _unsafe_after(sent: list[tuple[float, Any]], t0: float, t1: float) -> int:
    return max(0, sum(1 for t, c in sent if t0 <= t < t1 and (c.enable or c.current_ma != 0.0)) - 1)


def _row(what: str, t_fault: float, safe: TickReport | None, bound_s: float) -> dict[str, Any]:
    t = None if safe is None else round(safe.time_s - t_fault, 4)
    return {
        "scenario": what,
        "time_to_safe_s": t,
        "bound_s": round(bound_s, 4),
        "ratio_to_bound": None if t is None else round(t / bound_s, 3),
        "trip_code": None if safe is None else safe.trip_code,
        "passed": t is not None and t <= bound_s + 1e-6,
    }


def bus_off() -> dict[str, Any]:
    t_restart, t_reset = T_ATTACK + 1.0, T_ATTACK + 3.0

    def schedule(cs: CoSim, at: Callable[[float, Callable[[], None]], None]) -> None:
        at(T_ATTACK, lambda: _error(cs, ce.CAN_ERR_BUSOFF))
        at(t_restart, lambda: _error(cs, ce.CAN_ERR_RESTARTED))

    reports, _, sent, _ = _run(t_reset + 4.0, schedule, reset_s=t_reset)
    safe = _first(reports, T_ATTACK, SAFE)
    row = _row("CAN_ERR_BUSOFF in AUTO", T_ATTACK, safe, TICK)
    latched = [r for r in reports if t_restart + TICK < r.time_s < t_reset]
    row["latched_after_restart"] = bool(latched) and all(r.state in SAFE for r in latched)
    row["auto_after_reset"] = _first(reports, t_reset, {State.AUTO}) is not None
    row["nonsafe_commands_after_safe"] = (
        None if safe is None else _unsafe_after(sent, safe.time_s, t_reset)
    )
    row["passed"] = bool(
        row["passed"]
        and row["latched_after_restart"]
        and row["auto_after_reset"]
        and row["nonsafe_commands_after_safe"] == 0
    )
    return row


def bus_errors() -> dict[str, Any]:
    s = SHIPPED.safety
    limit_rate = s.bus_errors_trip / s.bus_error_window_s
    frame = bytes([0, 0, 0x04, 0x0A, 0, 0, 0, 0])  # stuff error in the data field

    def at_rate(rate: float, start: float, stop: float) -> Callable[..., None]:
        def schedule(cs: CoSim, at: Callable[[float, Callable[[], None]], None]) -> None:
            n = int((stop - start) * rate)
            for k in range(n):
                at(
                    start + k / rate,
                    lambda: _error(cs, ce.CAN_ERR_PROT | ce.CAN_ERR_BUSERROR, frame),
                )

        return schedule

    rate = 2.0 * limit_rate
    reports, _, _, _ = _run(T_ATTACK + 3.0, at_rate(rate, T_ATTACK, T_ATTACK + 3.0))
    safe = _first(reports, T_ATTACK, SAFE)
    bound = (s.bus_errors_trip - 1) / rate + TICK
    row = _row(f"protocol errors at {rate:g}/s", T_ATTACK, safe, bound)
    low = 0.4 * limit_rate
    reports, events, _, cs = _run(T_ATTACK + 10.0, at_rate(low, T_ATTACK, T_ATTACK + 10.0))
    row["below_rate"] = f"{low:g}/s for 10 s"
    row["below_rate_trips"] = sum(1 for e in events if e.kind == "trip" and e.time_s >= T_ATTACK)
    row["below_rate_counted"] = cs.gateway.snapshot.health.can_errors.protocol
    row["passed"] = bool(row["passed"] and row["below_rate_trips"] == 0)
    return row


def _link(code: int, duration_s: float, recv_too: bool) -> dict[str, Any]:
    t_back = T_ATTACK + duration_s
    reopen: list[float] = []

    def schedule(cs: CoSim, at: Callable[[float, Callable[[], None]], None]) -> None:
        gw = cs.gateway
        send, recv = gw.bus.send, gw.bus.recv

        def down() -> bool:
            return T_ATTACK <= cs.clock.now_ns() * 1e-9 < t_back

        def failing_send(msg: can.Message, timeout: float | None = None) -> None:
            if down():
                raise can.CanOperationError("Failed to transmit", code)
            send(msg, timeout)

        def failing_recv(timeout: float | None = None) -> can.Message | None:
            if recv_too and down():
                raise can.CanOperationError("Error receiving", code)
            return recv(timeout)

        gw.bus.send = failing_send  # type: ignore[method-assign]
        gw.bus.recv = failing_recv  # type: ignore[method-assign]
        poll = gw.link.poll

        def timed_poll() -> bool:
            done = poll()
            if done and cs.clock.now_ns() * 1e-9 >= t_back and not reopen:
                reopen.append(cs.clock.now_ns() * 1e-9)
            return done

        gw.link.poll = timed_poll  # type: ignore[method-assign]

    t_end = t_back + SHIPPED.bus.reopen_backoff_max_s + 2.0
    reports, _, sent, cs = _run(t_end, schedule)
    safe = _first(reports, T_ATTACK, SAFE)
    name = errno.errorcode[code]
    row = _row(
        f"{name} on send{' and receive' if recv_too else ''} for {duration_s:g} s",
        T_ATTACK,
        safe,
        TICK,
    )
    reopen_s = None if not reopen else round(reopen[0] - t_back, 4)
    bound = SHIPPED.bus.reopen_backoff_max_s + TICK
    after = [r for r in reports if reopen and reopen[0] + TICK < r.time_s <= reopen[0] + 1.0]
    h = cs.gateway.snapshot.health
    row.update(
        reopen_after_link_back_s=reopen_s,
        reopen_bound_s=round(bound, 4),
        link_faults=h.link_faults,
        reopens=h.reopens,
        tripped_after_reopen=bool(after) and all(r.state in SAFE for r in after),
        nonsafe_commands_after_safe=None
        if safe is None
        else _unsafe_after(sent, safe.time_s, t_end + 1.0),
    )
    row["passed"] = bool(
        row["passed"]
        and reopen_s is not None
        and reopen_s <= bound + 1e-6
        and row["tripped_after_reopen"]
        and row["nonsafe_commands_after_safe"] == 0
    )
    return row


def can_faults() -> dict[str, Any]:
    """The section."""
    rows = [
        bus_off(),
        bus_errors(),
        _link(errno.ENETDOWN, 2.0, recv_too=True),
        _link(errno.ENOBUFS, 0.5, recv_too=False),
    ]
    return {
        "rows": rows,
        "passed": all(r["passed"] for r in rows),
        "tick_s": TICK,
        "note": "simulated time on a virtual bus; the same faults on a real kernel are "
        "tests/hil/test_can_faults.py",
    }


def main() -> None:
    section = can_faults()
    write_sections({"can_faults": section}, OUT)
    print(json.dumps(section, indent=2))


if __name__ == "__main__":
    main()
