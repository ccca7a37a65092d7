"""The PLC command confirmation and counter-takeover check, frame by frame.

Unit level on :func:`gateway.plc_confirm.on_frame`, then through the real receiver (codecs,
E2E check) and safety's step, and the issue's attack end to end (tests/test_reliability.py
has it in co-simulation).
"""

from __future__ import annotations

from dataclasses import replace

import can
import pytest

from drivers.codecs import Codecs
from drivers.plc import PlcCommand, PlcMode
from gateway.config import GatewayConfig
from gateway.plc_confirm import ConfirmPolicy, ConfirmState, on_frame, takeover
from gateway.receiver import Receiver
from tests.drivers.conftest import codecs  # noqa: F401  (fixture)

POLICY = ConfirmPolicy()  # 3 frames over >= 2/15 s, 50 t/h, 0.5 mA, max delta 2
PERIOD = 0.1  # the PLC's frame period, s


def cmd(mode: PlcMode, counter: int, setpoint: float = 2000.0, current: float = 0.0) -> PlcCommand:
    return PlcCommand(0.0, mode, setpoint, current, False, False, counter % 16)


def feed(
    st: ConfirmState,
    frames: list[tuple[PlcCommand | None, float, bool]],
    policy: ConfirmPolicy = POLICY,
) -> tuple[ConfirmState, list[str]]:
    """(command or None for a bad CRC, rx s, e2e error) in order; the takeovers reported."""
    taken: list[str] = []
    for c, rx, err in frames:
        data = b"" if c is None else bytes([c.mode, c.counter, int(c.setpoint_t_h) & 0xFF])
        st, why = on_frame(st, policy, c, data, rx, e2e_error=err)
        if why is not None:
            taken.append(why)
    return st, taken


def test_policy_from_config_derives_the_span_from_the_max_rate() -> None:
    p = ConfirmPolicy.from_safety(GatewayConfig().safety)
    assert (p.frames, p.max_delta) == (3, 2)
    assert p.min_span_s == pytest.approx(2 / 15)  # > one PLC period: a real frame falls inside
    assert p.min_span_s > PERIOD
    one = ConfirmPolicy.from_safety(
        GatewayConfig.model_validate({"safety": {"plc_confirm_frames": 1}}).safety
    )
    assert (one.frames, one.min_span_s) == (1, 0.0)


def test_stop_is_confirmed_by_one_frame_a_mode_change_by_three() -> None:
    st, _ = feed(ConfirmState(), [(cmd(PlcMode.STOP, 0), 0.0, False)])
    assert st.confirmed is not None and st.confirmed.mode == PlcMode.STOP
    st, _ = feed(st, [(cmd(PlcMode.MANUAL, 1, current=10.0), 0.1, False)])
    assert st.confirmed.mode == PlcMode.STOP and st.frames == 1
    st, _ = feed(st, [(cmd(PlcMode.MANUAL, 2, current=10.0), 0.2, False)])
    assert st.confirmed.mode == PlcMode.STOP and st.frames == 2
    st, _ = feed(st, [(cmd(PlcMode.MANUAL, 3, current=10.0), 0.3, False)])
    assert st.confirmed.mode == PlcMode.MANUAL and st.confirmed.manual_current_ma == 10.0
    assert st.candidate is None
    # and a STOP acts on its one frame
    st, _ = feed(st, [(cmd(PlcMode.STOP, 4), 0.4, False)])
    assert st.confirmed.mode == PlcMode.STOP


def test_an_e2e_error_restarts_the_count() -> None:
    st, _ = feed(ConfirmState(), [(cmd(PlcMode.STOP, 0), 0.0, False)])
    st, _ = feed(
        st,
        [
            (cmd(PlcMode.AUTO, 1), 0.1, False),
            (cmd(PlcMode.AUTO, 2), 0.2, False),
            (None, 0.25, True),  # a bad CRC between them
            (cmd(PlcMode.AUTO, 3), 0.3, False),
            (cmd(PlcMode.AUTO, 4), 0.4, False),
        ],
    )
    assert st.confirmed.mode == PlcMode.STOP and st.frames == 2 and st.restarts == 1
    st, _ = feed(st, [(cmd(PlcMode.AUTO, 5), 0.5, False)])
    assert st.confirmed.mode == PlcMode.AUTO


def test_a_counter_gap_or_a_disagreeing_frame_restarts_the_count() -> None:
    st, _ = feed(ConfirmState(), [(cmd(PlcMode.STOP, 0), 0.0, False)])
    st, _ = feed(
        st,
        [
            (cmd(PlcMode.AUTO, 1), 0.1, False),
            (cmd(PlcMode.AUTO, 2), 0.2, False),
            (cmd(PlcMode.AUTO, 4), 0.4, False),  # one lost: accepted, but not consecutive
            (cmd(PlcMode.AUTO, 5), 0.5, False),
        ],
    )
    assert st.confirmed.mode == PlcMode.STOP and st.frames == 2
    st, _ = feed(
        st,
        [
            (cmd(PlcMode.AUTO, 6, setpoint=3000.0), 0.6, False),  # beyond the step: a new one
            (cmd(PlcMode.AUTO, 7, setpoint=3000.0), 0.7, False),
        ],
    )
    assert st.confirmed.mode == PlcMode.STOP and st.frames == 2
    st, _ = feed(st, [(cmd(PlcMode.AUTO, 8, setpoint=3010.0), 0.8, False)])  # within the step
    assert st.confirmed.mode == PlcMode.AUTO and st.confirmed.setpoint_t_h == 3010.0


def test_frames_in_a_burst_do_not_confirm_before_the_span() -> None:
    """Three forged frames within 2 ms, in sequence: the span rule waits for the real PLC's
    next frame, which breaks the sequence."""
    st, _ = feed(ConfirmState(), [(cmd(PlcMode.STOP, 0), 0.0, False)])
    st, _ = feed(st, [(cmd(PlcMode.MANUAL, k, current=10.0), 0.001 * k, False) for k in (1, 2, 3)])
    assert st.confirmed.mode == PlcMode.STOP and st.frames == 3
    st, taken = feed(st, [(cmd(PlcMode.STOP, 1), PERIOD, True)])  # the real PLC, counter 1
    assert st.confirmed.mode == PlcMode.STOP and st.candidate is None
    assert taken and "went back from 3 to 1" in taken[0]


def test_set_point_and_current_changes_beyond_the_step_wait_small_ones_do_not() -> None:
    st, _ = feed(ConfirmState(), [(cmd(PlcMode.STOP, 0), 0.0, False)])
    st, _ = feed(st, [(cmd(PlcMode.MANUAL, k, current=2.0), 0.1 * k, False) for k in (1, 2, 3)])
    assert st.confirmed.mode == PlcMode.MANUAL
    st, _ = feed(st, [(cmd(PlcMode.MANUAL, 4, current=2.4), 0.4, False)])
    assert st.confirmed.manual_current_ma == 2.4  # 0.4 mA <= 0.5 mA: at once
    st, _ = feed(st, [(cmd(PlcMode.MANUAL, 5, current=-2.4), 0.5, False)])
    assert st.confirmed.manual_current_ma == 2.4  # a reversal waits ...
    st, _ = feed(st, [(cmd(PlcMode.MANUAL, k, current=-2.4), 0.1 * k, False) for k in (6, 7)])
    assert st.confirmed.manual_current_ma == -2.4  # ... for three frames
    st, _ = feed(st, [(cmd(PlcMode.AUTO, 8, current=-2.4), 0.8, False)])
    assert st.confirmed.mode == PlcMode.MANUAL  # a mode change waits too


def test_one_frame_decides_with_n_1() -> None:
    one = replace(POLICY, frames=1, min_span_s=0.0)
    st, _ = feed(ConfirmState(), [(cmd(PlcMode.STOP, 0), 0.0, False)], one)
    st, _ = feed(st, [(cmd(PlcMode.MANUAL, 1, current=10.0), 0.001, False)], one)
    assert st.confirmed.mode == PlcMode.MANUAL


@pytest.mark.parametrize(
    ("forged_counter", "expected"),
    [(1, "repeated with different data"), (2, "went back from 2 to 1")],
)
def test_counter_taken_over_is_reported(forged_counter: int, expected: str) -> None:
    """The real PLC sends 0 then 1; a forged frame with counter 1 (or 2, within the
    tolerance) comes between them: the real PLC's next frame betrays it."""
    st, _ = feed(ConfirmState(), [(cmd(PlcMode.STOP, 0), 0.0, False)])
    st, taken = feed(
        st,
        [
            (cmd(PlcMode.MANUAL, forged_counter, current=10.0), 0.001, False),
            (cmd(PlcMode.STOP, 1), 0.1, True),
        ],
    )
    assert len(taken) == 1 and expected in taken[0]
    assert st.confirmed.mode == PlcMode.STOP


def test_a_plain_replay_or_a_far_jump_is_no_takeover() -> None:
    assert takeover((5, b"abc"), 5, b"abc", 2) is None  # the same frame again: a replay
    assert takeover((5, b"abc"), 12, b"xyz", 2) is None  # a far jump: an E2E error only
    assert takeover((5, b"abc"), 5, b"abd", 2) is not None
    assert takeover((5, b"abc"), 4, b"abd", 2) is not None
    assert takeover((5, b"abc"), 3, b"abd", 2) is not None
    assert takeover((5, b"abc"), 2, b"abd", 2) is None
    # read out of stamp order, an older counter is normal; the same one with new data is not
    assert takeover((5, b"abc"), 4, b"abd", 2, reordered=True) is None
    assert takeover((5, b"abc"), 5, b"abd", 2, reordered=True) is not None
    assert takeover(None, 5, b"abd", 2) is None


def test_a_stop_failing_its_counter_check_still_stops() -> None:
    st, _ = feed(ConfirmState(), [(cmd(PlcMode.STOP, 0), 0.0, False)])
    st, _ = feed(st, [(cmd(PlcMode.AUTO, k), 0.1 * k, False) for k in (1, 2, 3)])
    assert st.confirmed.mode == PlcMode.AUTO
    st, _ = feed(st, [(cmd(PlcMode.STOP, 9), 0.4, True)])
    assert st.confirmed.mode == PlcMode.STOP
    assert st.confirmed.setpoint_t_h == 2000.0  # the confirmed values, not the bad frame's


# -- through the real receiver ------------------------------------------------------------


class Clock:
    def __init__(self) -> None:
        self.t = 10.0

    def __call__(self) -> float:
        return self.t


def _frame(codecs: Codecs, c: PlcCommand) -> can.Message:  # noqa: F811
    return codecs.plc_command.encode(c)


def test_receiver_confirms_and_reports_a_takeover(codecs: Codecs) -> None:  # noqa: F811
    clock = Clock()
    rx = Receiver(codecs, clock)
    rx.ingest(_frame(codecs, cmd(PlcMode.STOP, 0)))
    t = rx.snapshot().plc_traffic
    assert t.confirmed is not None and t.confirmed.mode == PlcMode.STOP
    assert t.last_stop_rx_s == 10.0
    clock.t += 0.001
    rx.ingest(_frame(codecs, cmd(PlcMode.MANUAL, 1, current=10.0)))  # the forgery
    snap = rx.snapshot()
    assert snap.plc.value is not None and snap.plc.value.mode == PlcMode.MANUAL  # latest frame
    t = snap.plc_traffic
    assert t.confirmed is not None and t.confirmed.mode == PlcMode.STOP  # not confirmed
    assert t.pending is not None and t.pending_frames == 1 and t.takeovers == 0
    clock.t += PERIOD
    rx.ingest(_frame(codecs, cmd(PlcMode.STOP, 1)))  # the real PLC's next frame
    t = rx.snapshot().plc_traffic
    assert t.takeovers == 1 and t.last_takeover is not None and "repeated" in t.last_takeover
    assert t.e2e_errors == 1 and t.pending is None
    assert t.confirmed is not None and t.confirmed.mode == PlcMode.STOP


def test_receiver_confirms_a_real_mode_change_in_three_frames(codecs: Codecs) -> None:  # noqa: F811
    clock = Clock()
    rx = Receiver(codecs, clock)
    rx.ingest(_frame(codecs, cmd(PlcMode.STOP, 0)))
    for k in (1, 2, 3):
        clock.t += PERIOD
        rx.ingest(_frame(codecs, cmd(PlcMode.AUTO, k, setpoint=2500.0)))
        t = rx.snapshot().plc_traffic
        assert t.confirmed is not None
        assert t.confirmed.mode == (PlcMode.AUTO if k == 3 else PlcMode.STOP)
    assert t.confirmed.setpoint_t_h == pytest.approx(2500.0, abs=1.0)
    assert t.takeovers == 0 and t.e2e_errors == 0


def reset_cmd(counter: int, reset: bool = True) -> PlcCommand:
    return PlcCommand(0.0, PlcMode.STOP, 2000.0, 0.0, reset, False, counter % 16)


def test_the_fault_reset_bit_needs_the_same_confirmation() -> None:
    st, _ = feed(ConfirmState(), [(reset_cmd(0, False), 0.0, False)])
    # one frame with the bit (a forged one, in sequence and E2E-valid) resets nothing
    st, _ = feed(st, [(reset_cmd(1), 0.1, False)])
    assert st.confirmed is not None and not st.confirmed.fault_reset
    st, _ = feed(st, [(reset_cmd(2, False), 0.2, False)])
    assert not st.confirmed.fault_reset and st.reset_frames == 0
    # three consecutive frames over >= 2/15 s confirm it; its release is taken at once
    st, _ = feed(st, [(reset_cmd(3), 0.3, False), (reset_cmd(4), 0.4, False)])
    assert not st.confirmed.fault_reset
    st, _ = feed(st, [(reset_cmd(5), 0.5, False)])
    assert st.confirmed.fault_reset
    st, _ = feed(st, [(reset_cmd(6, False), 0.6, False)])
    assert not st.confirmed.fault_reset


def test_a_burst_or_an_e2e_error_does_not_confirm_a_reset() -> None:
    st, _ = feed(ConfirmState(), [(reset_cmd(0, False), 0.0, False)])
    # three frames within 20 ms: shorter than the span, a real frame would fall inside
    st, _ = feed(st, [(reset_cmd(k), 0.1 + 0.01 * k, False) for k in (1, 2, 3)])
    assert not st.confirmed.fault_reset
    st, _ = feed(st, [(reset_cmd(4, False), 0.3, False)])
    st, _ = feed(
        st,
        [(reset_cmd(5), 0.4, False), (None, 0.45, True), (reset_cmd(6), 0.5, False)],
    )
    assert not st.confirmed.fault_reset and st.reset_frames == 1
    # one frame decides with plc_confirm_frames 1 (the old behaviour)
    one = ConfirmPolicy(frames=1, min_span_s=0.0)
    st1, _ = feed(
        ConfirmState(), [(reset_cmd(0, False), 0.0, False), (reset_cmd(1), 0.1, False)], one
    )
    assert st1.confirmed is not None and st1.confirmed.fault_reset
