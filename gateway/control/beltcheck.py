"""Plausibility of the reported belt speed: is the belt scale's speed the belt's speed?

The distance-based delay line (:mod:`gateway.control.smith`) trusts the speed in the load-cell
frame: a rewritten speed moves the predicted delay and scales the prediction by
``v_now / v_cut``, and the loop goes unstable while the range check (``belt_speed_min_m_s`` ..
``BELT_SPEED_MAX_FACTOR`` x nominal) sees nothing wrong. Three checks judge the speed each tick:

- **acceleration** (belt inertia): a slew-limited reference follows the reported speed at
  ``accel_max_m_s2``; the reported speed may lead it by at most ``accel_max_m_s2 x window_s +
  BELT_SPEED_NOISE_M_S`` (``window_s``: the oldest a reading may be, the load-cell stale time).
  A speed that jumps faster than a belt can accelerate is a lie or a fault.
- **frame** (the integrator's own arithmetic): a belt scale computes the rate as load x speed,
  so ``rate / (3.6 load)`` is the speed the frame's own rate and load imply; the reported speed
  must agree within ``rate_tolerance_rel`` (judged while the load is at least
  ``BELT_LOAD_MIN_KG_M``). A speed rewritten alone fails this at once, slow drifts included.
- **delay** (the data): the delay the speed implies (``belt_length_m / v`` at a steady speed;
  on the distance line, the age of the material a configured belt length back, which the
  reported speeds give) against the delay the data show, the predictor's online estimate
  (the delay it reads the line at plus the residual of its prediction-error regression).
  Outside ``1/(1 + tol) .. 1 + tol`` for ``delay_mismatch_s`` without a break, the speed is
  inconsistent. The regression learns only in rate transients, so this check catches a lie
  at the next transient (a consistent rewrite of load and speed included); at a constant
  rate a delay error does not act.

Any failure latches the fallback (``fallback``; the predictor then reads its time-based line
and raises BELT_SPEED_FALLBACK). It is released only after ``hold_s`` without a break of
plausible data: every check passing, the delay one against the fallback's own data-driven
delay estimate and within half its tolerance (hysteresis). So a lie that steps and holds
never comes back (the data keep disagreeing), and a check that fails now and then does not
flap the line.

:func:`step` is pure. Units: speeds in m/s, accelerations in m/s^2, times in s, rates in t/h,
loads in kg/m.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from enum import StrEnum

#: Speed noise of an honest belt-scale integrator, m/s (10 steps of the frame's 0.001 m/s).
BELT_SPEED_NOISE_M_S = 0.01
#: The frame check is judged only while the belt load is at least this, kg/m (its 0.1 kg/m
#: resolution is then <= 0.5 % of the load).
BELT_LOAD_MIN_KG_M = 20.0
#: t/h per (kg/m x m/s).
T_H_PER_KG_M_M_S = 3.6


class BeltSpeedFault(StrEnum):
    """Why the reported speed was judged implausible ("" = it was not)."""

    NONE = ""
    ACCELERATION = "acceleration"
    FRAME = "frame"
    DELAY = "delay"


@dataclass(frozen=True, slots=True)
class BeltCheckParams:
    """Parameters of the belt-speed checks.

    Args:
        period_s: loop period, s.
        belt_length_m: the configured belt length from the wheel to the scale, m.
        accel_max_m_s2: the fastest the belt's speed can change, m/s^2 (0 = all checks off).
        window_s: the oldest a reading may be, s (the reported speed may lag the belt by
            this times the acceleration).
        delay_tolerance_rel: the implied / data delay ratio may be within ``1/(1 + tol) ..
            1 + tol`` (dimensionless).
        delay_mismatch_s: the delay ratio must be outside that band this long, s.
        rate_tolerance_rel: reported speed against ``rate / (3.6 load)``, relative.
        hold_s: plausible data needed without a break to leave the fallback, s.
    """

    period_s: float
    belt_length_m: float
    accel_max_m_s2: float = 0.0
    window_s: float = 0.5
    delay_tolerance_rel: float = 0.3
    delay_mismatch_s: float = 2.0
    rate_tolerance_rel: float = 0.02
    hold_s: float = 10.0

    @property
    def enabled(self) -> bool:
        """The checks run (an acceleration limit and a belt length are set)."""
        return self.accel_max_m_s2 > 0.0 and self.belt_length_m > 0.0

    @property
    def lead_m_s(self) -> float:
        """How far the reported speed may lead the slew-limited reference, m/s."""
        return self.accel_max_m_s2 * self.window_s + BELT_SPEED_NOISE_M_S


@dataclass(frozen=True, slots=True)
class BeltCheckState:
    """What the checks remember.

    Attributes:
        reference_m_s: the slew-limited reference of the reported speed (None: none yet).
        mismatch_s: how long the delay ratio has been out of band, s (0 = in band).
        fallback: the fallback is latched.
        plausible_s: plausible data seen without a break while latched, s.
        fault: the check that latched the fallback.
    """

    reference_m_s: float | None = None
    mismatch_s: float = 0.0
    fallback: bool = False
    plausible_s: float = 0.0
    fault: BeltSpeedFault = BeltSpeedFault.NONE


@dataclass(frozen=True, slots=True)
class BeltCheckInputs:
    """One tick.

    Attributes:
        speed_m_s: the reported speed, m/s (None: missing or flagged, nothing to judge).
        rate_t_h: the frame's mass flow, t/h.
        load_kg_m: the frame's belt load, kg/m (None: not reported).
        data_delay_s: the delay the data show, s (None: no estimate).
        implied_delay_s: the delay the reported speed implies, s (None: ``belt_length_m /
            speed_m_s``, right at a steady speed; while the speed changes, the caller passes
            the belt age its distance line computes from the reported speeds).
    """

    speed_m_s: float | None
    rate_t_h: float = 0.0
    load_kg_m: float | None = None
    data_delay_s: float | None = None
    implied_delay_s: float | None = None


@dataclass(frozen=True, slots=True)
class BeltCheckOutputs:
    """One tick's verdict.

    Attributes:
        use_speed: the speed may be used (plausible now and no fallback latched).
        fallback: the fallback is latched (BELT_SPEED_FALLBACK).
        fault: this tick's failing check (NONE if all pass).
        latched_fault: the check that latched the fallback.
        delay_ratio: implied / data delay (NaN when not judged).
    """

    use_speed: bool
    fallback: bool
    fault: BeltSpeedFault
    latched_fault: BeltSpeedFault
    delay_ratio: float = math.nan


def _delay_ratio(p: BeltCheckParams, inp: BeltCheckInputs, speed: float) -> float:
    data = inp.data_delay_s
    implied = inp.implied_delay_s
    if implied is None:
        implied = p.belt_length_m / speed if speed > 0.0 else math.nan
    if data is None or not data > 0.0 or not implied > 0.0:
        return math.nan
    return implied / data


def step(
    st: BeltCheckState, inp: BeltCheckInputs, p: BeltCheckParams
) -> tuple[BeltCheckState, BeltCheckOutputs]:
    """Judge one tick's reported speed (see the module docstring)."""
    v = inp.speed_m_s
    if not p.enabled or v is None or not math.isfinite(v):
        # Nothing to judge: a missing speed is the predictor's own fallback (not latched).
        return st, BeltCheckOutputs(
            v is not None and not st.fallback, st.fallback, BeltSpeedFault.NONE, st.fault
        )
    h = p.period_s
    fault = BeltSpeedFault.NONE
    # Acceleration: the reference slews at the belt's limit; the speed may not outrun it.
    ref = v if st.reference_m_s is None else st.reference_m_s
    dv = p.accel_max_m_s2 * h
    ref = ref + min(dv, max(-dv, v - ref))
    if abs(v - ref) > p.lead_m_s:
        fault = BeltSpeedFault.ACCELERATION
    # Frame: the integrator's rate is load x speed.
    load = inp.load_kg_m
    if (
        fault is BeltSpeedFault.NONE
        and load is not None
        and load >= BELT_LOAD_MIN_KG_M
        and inp.rate_t_h > 0.0
    ):
        frame_speed = inp.rate_t_h / (T_H_PER_KG_M_M_S * load)
        if abs(v - frame_speed) > p.rate_tolerance_rel * frame_speed:
            fault = BeltSpeedFault.FRAME
    # Delay: implied by the speed against shown by the data, out of band for a while. While
    # latched the band is half as wide (hysteresis): a release needs clear agreement.
    ratio = _delay_ratio(p, inp, v)
    hi = 1.0 + (p.delay_tolerance_rel / 2.0 if st.fallback else p.delay_tolerance_rel)
    mismatch = st.mismatch_s
    inside = not math.isfinite(ratio) or 1.0 / hi <= ratio <= hi
    if not inside:
        mismatch += h
        if (st.fallback or mismatch >= p.delay_mismatch_s - 1e-9) and fault is BeltSpeedFault.NONE:
            fault = BeltSpeedFault.DELAY
    else:
        mismatch = 0.0
    fallback, plausible, latched = st.fallback, st.plausible_s, st.fault
    if fault is not BeltSpeedFault.NONE:
        if not fallback:
            latched = fault
        fallback, plausible = True, 0.0
    elif fallback:
        plausible += h
        if plausible >= p.hold_s - 1e-9:
            fallback, plausible, latched = False, 0.0, BeltSpeedFault.NONE
    new = replace(
        st,
        reference_m_s=ref,
        mismatch_s=mismatch,
        fallback=fallback,
        plausible_s=plausible,
        fault=latched,
    )
    return new, BeltCheckOutputs(not fallback, fallback, fault, latched, ratio)


__all__ = [
    "BELT_LOAD_MIN_KG_M",
    "BELT_SPEED_NOISE_M_S",
    "BeltCheckInputs",
    "BeltCheckOutputs",
    "BeltCheckParams",
    "BeltCheckState",
    "BeltSpeedFault",
    "step",
]
