"""Control-performance supervisor: tells the operator that control is poor, before the plant does.

Three conditions, each a named alarm bit (:class:`~gateway.safety.Alarm`) and an event when
raised and when cleared, judged in AUTO only:

- ``TRACKING_ERROR``: |ramped set-point - measured rate| above ``tracking_error_t_h`` for
  ``tracking_error_s`` without a break;
- ``OSCILLATION``: the tracking error changed sign ``oscillation_half_cycles`` times within
  ``oscillation_window_s``, each half-cycle peaking above ``oscillation_amplitude_t_h`` (a
  sustained limit cycle, e.g. a belt delay far from the model's);
- ``ADAPTATION_PINNED``: the Smith predictor's delay or gain estimate has sat at its range
  limit for ``pinned_s`` (the plant is outside what the adaptation can follow).

Beyond the alarm bits, ``supervisor.action`` (:attr:`SupervisorConfig.effective_action`):

- ``alarm``: nothing more;
- ``fallback`` (the default): OSCILLATION or ADAPTATION_PINNED latches ``fallback``: the
  controller reads the time-based delay line (with its data-driven delay estimate) whatever the
  belt speed says, with the primary's gains scaled by the conservative factor (see
  :meth:`gateway.control.smith.SmithParams.from_config`). It is latched until the gateway
  leaves AUTO (the operator's STOP, or any trip): then the state restarts and the next AUTO
  starts with the distance-based line and the nominal gains. TRACKING_ERROR stays an alarm.
- ``trip`` (or the old ``supervisor.trip: true``): any of the three trips
  ``CONTROL_PERFORMANCE``.

:func:`step` is pure.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

from gateway.config import SupervisorAction
from gateway.safety import NO_ALARM, Alarm

if TYPE_CHECKING:
    from gateway.config import SupervisorConfig

#: The alarms that latch the ``fallback`` action.
FALLBACK_ALARMS = Alarm.OSCILLATION | Alarm.ADAPTATION_PINNED


@dataclass(frozen=True, slots=True)
class SupervisorInputs:
    """One tick.

    Attributes:
        time_s: loop clock, s.
        auto: the gateway is in AUTO (nothing is judged otherwise, and the timers restart).
        setpoint_t_h: the ramped set-point the controller tracks, t/h.
        measured_t_h: the measured (delayed) rate, t/h.
        delay_estimate_s: the predictor's delay estimate, s (None: not adapting).
        delay_range_s: (low, high) limits of that estimate, s.
        gain_estimate: the predictor's model-gain estimate (dimensionless).
        gain_range: (low, high) limits of that estimate (None: not adapting).
    """

    time_s: float
    auto: bool
    setpoint_t_h: float
    measured_t_h: float
    delay_estimate_s: float | None = None
    delay_range_s: tuple[float, float] = (0.0, 0.0)
    gain_estimate: float = 1.0
    gain_range: tuple[float, float] | None = None


@dataclass(frozen=True, slots=True)
class SupervisorState:
    """What the supervisor remembers.

    Attributes:
        error_since_s: since when the tracking error has been too large, or None.
        sign: sign of the tracking error in the current half-cycle (0 before the first).
        peak_t_h: largest |error| of the current half-cycle, t/h.
        crossings: times (s) of sign changes that ended a half-cycle above the amplitude.
        pinned_since_s: since when an estimate has sat at its limit, or None.
        alarms: the alarm bits raised.
        fallback: the ``fallback`` action is latched (time-based line, conservative gains).
    """

    error_since_s: float | None = None
    sign: int = 0
    peak_t_h: float = 0.0
    crossings: tuple[float, ...] = ()
    pinned_since_s: float | None = None
    alarms: Alarm = NO_ALARM
    fallback: bool = False


@dataclass(frozen=True, slots=True)
class SupervisorChange:
    """An alarm raised (``raised``) or cleared, with its cause in words."""

    alarm: Alarm
    raised: bool
    detail: str


def _at_limit(value: float, lo: float, hi: float, fraction: float) -> bool:
    span = max(hi - lo, 1e-12)
    return value <= lo + fraction * span or value >= hi - fraction * span


def step(
    st: SupervisorState, inp: SupervisorInputs, cfg: SupervisorConfig
) -> tuple[SupervisorState, Alarm, tuple[SupervisorChange, ...]]:
    """Advance one tick: ``(state, alarm bits, changes)``; ``state.fallback`` is the latched
    fallback action (cleared only by leaving AUTO)."""
    now = inp.time_s
    if not inp.auto:
        st = SupervisorState(alarms=st.alarms)
        active = NO_ALARM
        details: dict[Alarm, str] = {}
    else:
        active = NO_ALARM
        details = {}
        error = inp.setpoint_t_h - inp.measured_t_h
        # Sustained tracking error.
        since = st.error_since_s
        if abs(error) > cfg.tracking_error_t_h:
            since = now if since is None else since
            if now - since >= cfg.tracking_error_s:
                active |= Alarm.TRACKING_ERROR
                details[Alarm.TRACKING_ERROR] = (
                    f"tracking error {error:+.0f} t/h beyond {cfg.tracking_error_t_h:g} t/h for "
                    f"{now - since:.0f} s"
                )
        else:
            since = None
        # Oscillation: half-cycles of the error, each peaking above the amplitude.
        sign = 1 if error > 0.0 else (-1 if error < 0.0 else st.sign)
        peak, crossings = st.peak_t_h, st.crossings
        if st.sign != 0 and sign != st.sign:
            if peak > cfg.oscillation_amplitude_t_h:
                crossings = (*crossings, now)
            peak = 0.0
        peak = max(peak, abs(error))
        crossings = tuple(t for t in crossings if t >= now - cfg.oscillation_window_s)
        if len(crossings) >= cfg.oscillation_half_cycles:
            active |= Alarm.OSCILLATION
            details[Alarm.OSCILLATION] = (
                f"{len(crossings)} half-cycles above {cfg.oscillation_amplitude_t_h:g} t/h "
                f"within {cfg.oscillation_window_s:g} s (peak {peak:.0f} t/h)"
            )
        # An adaptation estimate pinned at its limit.
        pinned = []
        if inp.delay_estimate_s is not None and _at_limit(
            inp.delay_estimate_s, *inp.delay_range_s, cfg.pinned_fraction
        ):
            pinned.append(
                f"delay estimate {inp.delay_estimate_s:.2f} s at its range "
                f"[{inp.delay_range_s[0]:g}, {inp.delay_range_s[1]:g}] s"
            )
        if inp.gain_range is not None and _at_limit(
            inp.gain_estimate, *inp.gain_range, cfg.pinned_fraction
        ):
            pinned.append(
                f"gain estimate {inp.gain_estimate:.3f} at its range "
                f"[{inp.gain_range[0]:g}, {inp.gain_range[1]:g}]"
            )
        pinned_since = st.pinned_since_s
        if pinned:
            pinned_since = now if pinned_since is None else pinned_since
            if now - pinned_since >= cfg.pinned_s:
                active |= Alarm.ADAPTATION_PINNED
                details[Alarm.ADAPTATION_PINNED] = (
                    "; ".join(pinned) + f" for {now - pinned_since:.0f} s"
                )
        else:
            pinned_since = None
        st = replace(
            st,
            error_since_s=since,
            sign=sign,
            peak_t_h=peak,
            crossings=crossings,
            pinned_since_s=pinned_since,
        )
    engage = (
        inp.auto
        and not st.fallback
        and cfg.effective_action is SupervisorAction.FALLBACK
        and bool(active & FALLBACK_ALARMS)
    )
    changes: list[SupervisorChange] = []
    for bit in (Alarm.TRACKING_ERROR, Alarm.OSCILLATION, Alarm.ADAPTATION_PINNED):
        if bit & active and not bit & st.alarms:
            detail = details[bit]
            if engage and bit & FALLBACK_ALARMS:
                detail += (
                    "; action: time-based delay line and conservative gains, latched until "
                    "AUTO is left"
                )
                engage = False
                st = replace(st, fallback=True)
            changes.append(SupervisorChange(bit, True, detail))
        elif bit & st.alarms and not bit & active:
            changes.append(SupervisorChange(bit, False, f"{bit.name} cleared"))
    if engage:  # raised before the action was in force: latch it now, with its own event
        bit = next(b for b in (Alarm.OSCILLATION, Alarm.ADAPTATION_PINNED) if b & active)
        st = replace(st, fallback=True)
        changes.append(
            SupervisorChange(
                bit, True, f"{bit.name}: action: time-based delay line and conservative gains"
            )
        )
    return replace(st, alarms=active), active, tuple(changes)
