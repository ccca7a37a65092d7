"""The one strict configuration schema of the gateway.

Every section is a frozen pydantic v2 model with ``extra="forbid"``: unknown keys are errors,
units are part of every field name and every field has a description and bounds. Cross-field
rules (soft limits inside the hard limits, the delay fitting the loop, distinct node ids) are
checked after the fields themselves.

:func:`load_config` is the only entry point that reads a file. It raises
:class:`~gateway.errors.ConfigError` whose ``problems`` are ``"yaml.path: message"`` lines, one
per problem, for a missing, unreadable, non-regular, oversized, empty or binary file, a YAML
error (with its line), duplicate keys, unknown keys, wrong types, out-of-range values and broken
cross-field rules. The file is read by :mod:`gateway.strictyaml` (YAML 1.2 core scalars, unique
string keys, bounded depth, aliases and size) and validated in pydantic's strict mode on the
JSON data model: a number is a number (an integer field takes only an integer, a float field an
integer or a float, never a bool or a string) and a boolean is ``true``/``false``.

This schema is the production one and knows nothing of the simulator: the ``sim:`` section is
composed in where the simulator runs (:mod:`gateway.sim.composed`), by passing that schema to
:func:`load_config` / :func:`parse_config`.
"""

from __future__ import annotations

import ipaddress
import json
import math
import os
import re
import stat
from enum import StrEnum
from pathlib import Path
from typing import Annotated, Any, Literal, Self, TypeVar, overload

import yaml
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    PrivateAttr,
    ValidationError,
    field_validator,
    model_validator,
)

from gateway.errors import ConfigError
from gateway.strictyaml import StrictYamlError, format_path, read_config_file

DEFAULT_CONFIG_PATH = Path(__file__).resolve().parent.parent / "config" / "reclaimer.yaml"
"""The shipped configuration: the simulated reclaimer, the default everywhere."""

#: The longest delay line the loop will allocate, in ticks (delay_s * rate_hz).
MAX_DELAY_TICKS = 20_000


class _Section(BaseModel):
    model_config = ConfigDict(
        extra="forbid", frozen=True, validate_default=True, allow_inf_nan=False
    )


NodeId = Annotated[int, Field(ge=1, le=127)]


class BusConfig(_Section):
    """The CAN bus the gateway and its devices share."""

    interface: str = Field(
        "virtual",
        min_length=1,
        max_length=32,
        pattern=r"^[a-z0-9_]+$",
        description="python-can interface name, e.g. 'socketcan' on a real machine, 'virtual' "
        "for the in-process simulated bus (one process only: separate processes need "
        "socketcan or 'udp_multicast', config/udp_multicast.yaml)",
    )
    channel: str = Field(
        "reclaimer0",
        min_length=1,
        max_length=64,
        description="python-can channel, e.g. 'can0' for socketcan",
    )
    bitrate_bit_s: int = Field(
        500_000, ge=10_000, le=1_000_000, description="nominal (arbitration) bit rate in bit/s"
    )
    fd: bool = Field(False, description="open the bus in CAN FD mode")
    data_bitrate_bit_s: int | None = Field(
        None,
        ge=1_000_000,
        le=8_000_000,
        description="CAN FD data-phase bit rate in bit/s; only with fd: true",
    )
    receive_buffer_bytes: int = Field(
        1 << 20,
        ge=4096,
        le=64 << 20,
        description="SO_RCVBUF to request on the raw socket, in bytes (socketcan only); the "
        "kernel drops frames silently when this fills",
    )
    reopen_backoff_initial_s: float = Field(
        0.1,
        ge=0.01,
        le=60.0,
        description="after a link fault (ENETDOWN, ENOBUFS, ENODEV) the bus is reopened after "
        "this wait, in s, doubled after each failed attempt (the trip stays latched)",
    )
    reopen_backoff_max_s: float = Field(
        5.0,
        ge=0.01,
        le=600.0,
        description="longest wait between two reopen attempts, in s; the doubling starts "
        "again once the link has stayed up this long",
    )

    @model_validator(mode="after")
    def _backoff_order(self) -> Self:
        if self.reopen_backoff_max_s < self.reopen_backoff_initial_s:
            raise ValueError(
                "bus.reopen_backoff_max_s: must be >= bus.reopen_backoff_initial_s "
                f"({self.reopen_backoff_initial_s:g} s)"
            )
        return self


class NodesConfig(_Section):
    """CANopen node ids; every COB-ID is the function code plus one of these."""

    gateway_id: NodeId = Field(1, description="node id of this gateway (1..127)")
    encoder_id: NodeId = Field(16, description="node id of the slew encoder (1..127)")
    loadcell_id: NodeId = Field(32, description="node id of the belt-scale transmitter (1..127)")
    valve_id: NodeId = Field(48, description="node id of the servo-valve amplifier (1..127)")
    plc_id: NodeId = Field(64, description="node id of the PLC / operator panel (1..127)")

    def by_name(self) -> dict[str, int]:
        """Node ids keyed by device name (gateway, encoder, loadcell, valve, plc)."""
        return {
            "gateway": self.gateway_id,
            "encoder": self.encoder_id,
            "loadcell": self.loadcell_id,
            "valve": self.valve_id,
            "plc": self.plc_id,
        }


class PlcAuthentication(StrEnum):
    """How the PLC's command frames are authenticated beyond E2E."""

    NONE = "none"
    """E2E Profile 2 only (CRC and alive counter): the default."""
    SECOC = "secoc"
    """Also a SecOC-style truncated CMAC-AES-128 in the PLC_AUTH frame after every command
    (:mod:`drivers.secoc`); the plant's PLC must support it."""


PLC_KEY_BYTES = 16
"""The SecOC key: AES-128, 16 bytes."""


class PlcConfig(_Section):
    """The PLC / operator panel link: command authentication (the E2E and confirmation
    thresholds are in ``safety:``)."""

    authentication: PlcAuthentication = Field(
        PlcAuthentication.NONE,
        description="'none' (E2E only) or 'secoc': every PLC_COMMAND must be followed by a "
        "PLC_AUTH frame (truncated CMAC-AES-128 over id, data and a 32-bit freshness) that "
        "verifies with plc.key_file, or it is not trusted (the PLC must support it)",
    )
    key_file: str | None = Field(
        None,
        min_length=1,
        max_length=4096,
        pattern=r"^[^\x00]+$",
        description="file holding the 16-byte AES-128 key, raw bytes (relative to the config "
        "file), mode 0600 (no group or other access); required with authentication: secoc. "
        "The key is never logged, printed or recorded",
    )
    auth_timeout_s: float = Field(
        0.1,
        gt=0.0,
        le=1.0,
        description="a PLC_COMMAND whose PLC_AUTH has not arrived this long after it is not "
        "trusted (an E2E-style error), in s; one PLC period",
    )

    @model_validator(mode="after")
    def _key_needed(self) -> Self:
        if self.authentication == PlcAuthentication.SECOC and self.key_file is None:
            raise ValueError(
                "plc.key_file: required with plc.authentication: secoc (a 16-byte key file, "
                "mode 0600: head -c16 /dev/urandom > key && chmod 600 key)"
            )
        return self


def read_plc_key(path: Path) -> bytes:
    """The 16 key bytes of the PLC key file ``path``, after checking that it is a regular
    file of exactly 16 bytes that neither group nor others may access (mode 0600 or 0400).

    Raises:
        ConfigError: one ``plc.key_file: ...`` line; it never contains the key's bytes.
    """
    where = f"plc.key_file: {path}"
    try:
        # O_NONBLOCK: a FIFO in its place must not hang the start (it is refused below)
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    except FileNotFoundError:
        raise ConfigError([f"{where}: no such file"]) from None
    except OSError as e:
        raise ConfigError([f"{where}: cannot open ({e.strerror})"]) from None
    except ValueError:
        raise ConfigError([f"{where}: not a valid path"]) from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise ConfigError([f"{where}: not a regular file"])
        mode = stat.S_IMODE(st.st_mode)
        if mode & 0o077:
            raise ConfigError(
                [
                    f"{where}: mode {mode:04o}, must be 0600 (no group or other access): "
                    f"chmod 600 {path}"
                ]
            )
        data = os.read(fd, PLC_KEY_BYTES + 1)
    except OSError as e:
        raise ConfigError([f"{where}: cannot read ({e.strerror})"]) from None
    finally:
        os.close(fd)
    if len(data) != PLC_KEY_BYTES or st.st_size != PLC_KEY_BYTES:
        raise ConfigError(
            [
                f"{where}: {st.st_size} bytes, must be exactly {PLC_KEY_BYTES} (AES-128): "
                "head -c16 /dev/urandom > key && chmod 600 key"
            ]
        )
    return data


class DbcConfig(_Section):
    """Where the frame layouts live."""

    path: str = Field(
        "reclaimer.dbc",
        min_length=1,
        max_length=4096,
        description="DBC file with the frame layouts, relative to the config file",
    )


class RealtimeConfig(_Section):
    """Realtime options of the control thread. Each is off by default."""

    sched_fifo_priority: int | None = Field(
        None, ge=1, le=99, description="SCHED_FIFO priority (1..99) of the loop; null = off"
    )
    cpu_affinity: tuple[Annotated[int, Field(ge=0, le=1023)], ...] | None = Field(
        None, min_length=1, max_length=64, description="CPUs the process is pinned to; null = off"
    )
    lock_memory: bool = Field(False, description="mlockall(MCL_CURRENT|MCL_FUTURE) at start")
    freeze_gc: bool = Field(False, description="gc.freeze() and gc.disable() while the loop runs")
    timer_slack_ns: int | None = Field(
        None,
        ge=1,
        le=50_000_000,
        description="PR_SET_TIMERSLACK of the loop thread, in ns (Linux default 50000); "
        "null = leave it",
    )


class LoopConfig(_Section):
    """The deterministic control loop."""

    rate_hz: float = Field(50.0, ge=1.0, le=1000.0, description="loop rate in Hz")
    switch_interval_s: float | None = Field(
        0.0005,
        gt=0.0,
        le=0.1,
        description="sys.setswitchinterval while the loop runs, in s; CPython's 5 ms default "
        "lets the receive thread hold the GIL past a deadline (bench/loop.py: p99 lateness "
        "~30x the bare loop at 5 ms, ~1x at 0.5 ms); null = leave it",
    )
    realtime: RealtimeConfig = Field(
        default_factory=RealtimeConfig, description="realtime options, each off by default"
    )

    @property
    def period_s(self) -> float:
        """Loop period in s."""
        return 1.0 / self.rate_hz


class ArxConfig(_Section):
    """Identified discrete boom model (paper Eq 6):
    omega(k) = -a1 omega(k-1) - a0 omega(k-2) + b0 i(k-1), i in mA, omega in deg/s."""

    sample_rate_hz: float = Field(
        15.0, ge=1.0, le=1000.0, description="sample rate the ARX model was identified at, Hz"
    )
    a1: float = Field(-0.2592, ge=-2.0, le=2.0, description="ARX coefficient a1' (dimensionless)")
    a0: float = Field(0.2166, ge=-1.0, le=1.0, description="ARX coefficient a0' (dimensionless)")
    b0: float = Field(
        0.1429,
        gt=0.0,
        le=100.0,
        description="ARX input coefficient b0', in deg/s per mA (per sample)",
    )

    @model_validator(mode="after")
    def _stable(self) -> ArxConfig:
        # Schur-Cohn conditions for z^2 + a1 z + a0: |a0| < 1 and |a1| < 1 + a0.
        if not (abs(self.a0) < 1.0 and abs(self.a1) < 1.0 + self.a0):
            raise ValueError(
                "plant.arx: the model 1 + a1 z^-1 + a0 z^-2 must be stable "
                "(|a0| < 1 and |a1| < 1 + a0)"
            )
        return self


class PlantConfig(_Section):
    """The nominal plant model the controller is designed on."""

    arx: ArxConfig = Field(default_factory=ArxConfig, description="identified boom ARX model")
    delay_s: float = Field(
        7.8, gt=0.0, le=60.0, description="nominal transport delay cut -> load cell, in s"
    )
    measurement_lag_s: float = Field(
        0.7,
        ge=0.0,
        le=30.0,
        description="first-order lag of the measurement after the delay (belt spreading + "
        "transmitter filter), in s",
    )
    belt_speed_m_s: float = Field(
        4.0,
        ge=0.0,
        le=20.0,
        description="belt speed at which delay_s holds, in m/s: the belt length is delay_s x "
        "this speed; 0 = the delay line is time-based only (no belt speed used)",
    )
    belt_speed_min_m_s: float = Field(
        1.0,
        gt=0.0,
        le=20.0,
        description="slowest plausible belt speed, in m/s: a reported speed below it (or above "
        "4 x belt_speed_m_s) is invalid, and the delay line holds belt_length / this",
    )
    belt_accel_max_m_s2: float = Field(
        0.5,
        ge=0.0,
        le=20.0,
        description="fastest plausible change of the belt speed (belt inertia), in m/s^2: a "
        "reported speed changing faster latches the time-based fallback (BELT_SPEED_FALLBACK); "
        "0 = range check only (no plausibility checks)",
    )
    boom_length_m: float = Field(50.0, gt=5.0, le=150.0, description="boom length L, in m")
    advance_m: float = Field(
        0.5, gt=0.0, le=5.0, description="travel advance d1 per slew reversal, in m"
    )
    bench_height_m: float = Field(
        2.5, gt=0.0, le=20.0, description="nominal bench height h' of one cut, in m"
    )
    density_t_m3: float = Field(
        2.2, gt=0.1, le=8.0, description="nominal bulk density rho of the material, in t/m^3"
    )
    arc_min_deg: float = Field(
        -60.0, ge=-170.0, le=170.0, description="hard (mechanical) slew stop, low side, in deg"
    )
    arc_max_deg: float = Field(
        60.0, ge=-170.0, le=170.0, description="hard (mechanical) slew stop, high side, in deg"
    )
    encoder_counts_per_turn: int = Field(
        1 << 18,
        ge=1 << 10,
        le=1 << 28,
        description="slew encoder resolution in counts per revolution",
    )

    @model_validator(mode="after")
    def _arc(self) -> PlantConfig:
        if self.arc_max_deg - self.arc_min_deg < 10.0:
            raise ValueError("plant.arc_max_deg: must exceed plant.arc_min_deg by >= 10 deg")
        if self.advance_m >= self.boom_length_m:
            raise ValueError("plant.advance_m: must be < plant.boom_length_m")
        return self


class PredictorKind(StrEnum):
    """Dead-time compensator structure."""

    SMITH = "smith"
    FILTERED_SMITH = "filtered_smith"


class SequencerConfig(_Section):
    """Slew direction sequencing: decelerate, reverse, hold while the travel drive advances."""

    decel_zone_deg: float = Field(
        3.0, gt=0.0, le=30.0, description="start decelerating this far before a soft limit, deg"
    )
    reversal_speed_deg_s: float = Field(
        0.05,
        ge=0.0,
        le=2.0,
        description="reverse once the slew speed magnitude is below this, in deg/s",
    )
    advance_pause_s: float = Field(
        5.0,
        ge=0.0,
        le=120.0,
        description="hold at each reversal while the travel drive advances, s",
    )


class ControllerConfig(_Section):
    """Robust Smith predictor with a PID primary controller (paper Eqs 14, 31).

    Gains act on the reclaiming-rate error in t/h and give valve current in mA. The defaults
    are ``reclaimer-gateway tune``'s result for the shipped nominal model."""

    kp_ma_per_t_h: float = Field(0.0, ge=0.0, le=1.0, description="proportional gain, mA per t/h")
    ki_ma_per_t_h_s: float = Field(
        0.001102, gt=0.0, le=1.0, description="integral gain, mA per (t/h * s)"
    )
    kd_ma_s_per_t_h: float = Field(
        0.0001082, ge=0.0, le=1.0, description="derivative gain, mA * s per t/h"
    )
    derivative_filter_s: float = Field(
        0.5846, gt=0.0, le=10.0, description="time constant of the derivative filter, in s"
    )
    setpoint_weight: float = Field(
        1.0, ge=0.0, le=1.0, description="set-point weight b on the proportional term (0..1)"
    )
    antiwindup_tracking_s: float = Field(
        0.2478, gt=0.0, le=100.0, description="back-calculation tracking time constant, in s"
    )
    setpoint_ramp_t_h_s: float = Field(
        50.0, gt=0.0, le=10_000.0, description="maximum set-point rate of change, in t/h per s"
    )
    current_limit_ma: float = Field(
        10.0, gt=0.0, le=32.0, description="magnitude limit of the valve current command, mA"
    )
    current_slew_ma_s: float = Field(
        20.0, gt=0.0, le=10_000.0, description="maximum rate of change of the command, mA/s"
    )
    gain_adaptation_s: float = Field(
        10.0,
        ge=0.0,
        le=3600.0,
        description="time constant of the Smith predictor's model-gain estimate (measured / "
        "predicted, learnt only while the delayed prediction is still), in s; 0 = fixed "
        "nominal gain",
    )
    delay_adaptation_range_s: float = Field(
        2.0,
        ge=0.0,
        le=30.0,
        description="how far the Smith predictor's online delay estimate may move from "
        "plant.delay_s, in s; 0 = fixed nominal delay",
    )
    predictor: PredictorKind = Field(
        PredictorKind.SMITH, description="'smith' or 'filtered_smith' (Normey-Rico)"
    )
    setpoint_feedforward: bool = Field(
        False,
        description="feed the set-point forward through the boom model (two degrees of "
        "freedom): the primary sees the error to a reference that the model can follow, so a "
        "ramp is tracked without the integral's lag; the feedback loop, and so Eq 18, is "
        "unchanged",
    )
    prediction_filter_s: float = Field(
        2.0,
        gt=0.0,
        le=60.0,
        description="time constant of the prediction-error filter (filtered_smith only), s",
    )
    setpoint_t_h: float = Field(
        2000.0, ge=0.0, le=13_000.0, description="reclaim-rate set-point at start, in t/h"
    )
    design_margin: float = Field(
        0.5,
        gt=0.0,
        lt=1.0,
        description="robust design bound on max|T_o Delta| (paper Eq 18 needs < 1)",
    )
    design_delay_mismatch_s: float = Field(
        0.39,
        ge=0.0,
        le=30.0,
        description="delay error dT the robust design allows for, in s (0.39 = 5 % of 7.8 s)",
    )
    belt_delay_tolerance_rel: float = Field(
        0.3,
        gt=0.0,
        le=10.0,
        description="the delay the belt speed implies (belt length / speed) over the delay "
        "the data show (online estimate) may be within 1/(1 + this) .. 1 + this "
        "(dimensionless); outside it the time-based fallback latches",
    )
    belt_delay_mismatch_s: float = Field(
        2.0,
        gt=0.0,
        le=60.0,
        description="the delay ratio must be outside its tolerance this long to latch, in s",
    )
    belt_rate_tolerance_rel: float = Field(
        0.02,
        gt=0.0,
        le=1.0,
        description="the reported belt speed against the frame's rate / (3.6 x belt load), "
        "relative; beyond it the time-based fallback latches",
    )
    belt_speed_hold_s: float = Field(
        10.0,
        ge=0.0,
        le=600.0,
        description="plausible belt-speed data needed without a break to leave the latched "
        "fallback, in s",
    )
    sequencer: SequencerConfig = Field(
        default_factory=SequencerConfig, description="slew direction sequencing"
    )


class PlcLossAction(StrEnum):
    """What the gateway does when the PLC heartbeat is lost."""

    TRIP = "trip"
    STANDBY = "standby"
    CONTINUE = "continue"


class SafetyConfig(_Section):
    """Interlock thresholds. Each trip has its own code (see gateway.safety)."""

    soft_limit_min_deg: float = Field(
        -55.0, ge=-170.0, le=170.0, description="slew soft limit, low side, in deg"
    )
    soft_limit_max_deg: float = Field(
        55.0, ge=-170.0, le=170.0, description="slew soft limit, high side, in deg"
    )
    overspeed_deg_s: float = Field(
        1.5, gt=0.0, le=20.0, description="slew speed magnitude that trips, in deg/s"
    )
    encoder_stale_s: float = Field(
        0.1, gt=0.0, le=10.0, description="encoder frame age that trips, in s"
    )
    loadcell_stale_s: float = Field(
        0.5, gt=0.0, le=10.0, description="load-cell frame age that trips, in s"
    )
    valve_stale_s: float = Field(
        0.2, gt=0.0, le=10.0, description="valve-status frame age that trips, in s"
    )
    plc_stale_s: float = Field(
        1.0, gt=0.0, le=30.0, description="PLC command frame age treated as lost, in s"
    )
    heartbeat_timeout_s: float = Field(
        1.0, gt=0.0, le=30.0, description="heartbeat age that counts as lost, per node, in s"
    )
    plc_loss_action: PlcLossAction = Field(
        PlcLossAction.TRIP, description="on PLC heartbeat loss: 'trip', 'standby' or 'continue'"
    )
    encoder_frozen_s: float = Field(
        1.0, gt=0.0, le=30.0, description="encoder unchanged this long while moving trips, s"
    )
    encoder_frozen_current_ma: float = Field(
        1.0,
        gt=0.0,
        le=32.0,
        description="commanded current magnitude above which the encoder must move, mA",
    )
    valve_following_error_ma: float = Field(
        1.0, gt=0.0, le=32.0, description="|set-point - actual| current that counts as error, mA"
    )
    valve_following_s: float = Field(
        0.5, gt=0.0, le=10.0, description="following error this long trips, in s"
    )
    loadcell_max_t_h: float = Field(
        8000.0, gt=0.0, le=80_000.0, description="measured rate above this is out of range, t/h"
    )
    loadcell_min_t_h: float = Field(
        -200.0, ge=-80_000.0, le=0.0, description="measured rate below this is out of range, t/h"
    )
    overrun_streak_ticks: int = Field(
        5, ge=1, le=10_000, description="consecutive loop overruns that trip"
    )
    invalid_frames_trip: int = Field(
        3,
        ge=1,
        le=1000,
        description="consecutive invalid encoder or load-cell frames that trip",
    )
    send_failure_streak_ticks: int = Field(
        5, ge=1, le=10_000, description="consecutive ticks without a sent valve command that trip"
    )
    bus_errors_trip: int = Field(
        50,
        ge=1,
        le=1_000_000,
        description="CAN bus-error frames (protocol violation, no ACK, transceiver, TX "
        "timeout) within bus_error_window_s that trip (BUS_ERROR); fewer are counted only",
    )
    bus_error_window_s: float = Field(
        1.0, gt=0.0, le=60.0, description="window of the bus-error rate, in s"
    )
    e2e_max_delta_counter: int = Field(
        2,
        ge=1,
        le=7,
        description="largest accepted PLC alive-counter increment (1 = no lost frame allowed); "
        "a repeat or a larger jump is an E2E error",
    )
    e2e_errors_trip: int = Field(
        3,
        ge=1,
        le=1000,
        description="E2E errors on the PLC command (CRC, repeated or skipped counter) within "
        "e2e_error_window_s that trip FOREIGN_PLC",
    )
    e2e_error_window_s: float = Field(
        1.0, gt=0.0, le=60.0, description="window over which E2E errors are counted, in s"
    )
    plc_max_rate_hz: float = Field(
        15.0,
        gt=0.0,
        le=1000.0,
        description="PLC command frames per second above this (over plc_rate_window_s) trip "
        "FOREIGN_PLC: a second sender; the PLC sends 10 Hz",
    )
    plc_rate_window_s: float = Field(
        1.0, gt=0.0, le=60.0, description="window of the PLC frame-rate check, in s"
    )
    estop_release_s: float = Field(
        0.3,
        gt=0.0,
        le=10.0,
        description="an e-stop bit seen within this long keeps the e-stop cause present (a reset "
        "cannot clear it while the panel still sends e-stop), in s",
    )
    plc_confirm_frames: int = Field(
        3,
        ge=1,
        le=20,
        description="consecutive in-sequence, E2E-valid PLC frames that must agree before a "
        "request to leave STOP, or to change mode, set-point or manual current beyond the "
        "steps below, takes effect (their receive times spanning at least (frames - 1) / "
        "plc_max_rate_hz); an E2E error restarts the count; 3 = 0.3 s at the PLC's 10 Hz, "
        "1 = one frame decides (no protection against a forged frame)",
    )
    plc_confirm_setpoint_step_t_h: float = Field(
        50.0,
        ge=0.0,
        le=1000.0,
        description="a PLC set-point change up to this from the confirmed one takes effect at "
        "once (larger ones need plc_confirm_frames), t/h",
    )
    plc_confirm_current_step_ma: float = Field(
        0.5,
        ge=0.0,
        le=5.0,
        description="a PLC manual-current change up to this from the confirmed one takes effect "
        "at once (larger ones need plc_confirm_frames), mA",
    )
    stop_hold_s: float = Field(
        0.3,
        ge=0.0,
        le=10.0,
        description="a STOP or e-stop seen in any PLC frame within this long holds the gateway "
        "out of AUTO and MANUAL (0 = only the tick that saw it), s",
    )
    encoder_frozen_deadband_deg: float = Field(
        0.01,
        ge=0.0,
        le=1.0,
        description="angle change at most this large does not count as motion (a frozen "
        "encoder dithering +-1 count), in deg",
    )
    encoder_plausibility_window_s: float = Field(
        0.5,
        gt=0.0,
        le=10.0,
        description="window over which the angle change must agree with the reported speed, s",
    )
    encoder_plausibility_deg: float = Field(
        0.05,
        gt=0.0,
        le=10.0,
        description="|angle change - integral of reported speed| over the window that trips "
        "ENCODER_IMPLAUSIBLE (replayed or inconsistent frames), in deg",
    )
    motion_following_deg_s: float = Field(
        0.08,
        gt=0.0,
        le=20.0,
        description="|measured - model-predicted slew speed| beyond this is a motion-following "
        "error (the commanded current through the nominal boom model), in deg/s",
    )
    motion_following_rel: float = Field(
        0.3,
        ge=0.0,
        le=10.0,
        description="part of |predicted speed| added to motion_following_deg_s (model error)",
    )
    motion_following_s: float = Field(
        2.0, gt=0.0, le=60.0, description="motion-following error this long trips, in s"
    )

    @model_validator(mode="after")
    def _order(self) -> SafetyConfig:
        if self.soft_limit_min_deg >= self.soft_limit_max_deg:
            raise ValueError("safety.soft_limit_max_deg: must be > safety.soft_limit_min_deg")
        return self


class SupervisorAction(StrEnum):
    """What the control-performance supervisor does beyond raising its alarm bits."""

    ALARM = "alarm"
    FALLBACK = "fallback"
    TRIP = "trip"


class SupervisorConfig(_Section):
    """Control-performance supervisor (gateway.supervisor): alarms, plus ``action``."""

    tracking_error_t_h: float = Field(
        400.0,
        gt=0.0,
        le=20_000.0,
        description="|ramped set-point - measured rate| above this counts as tracking error, t/h",
    )
    tracking_error_s: float = Field(
        60.0, gt=0.0, le=3600.0, description="tracking error this long raises TRACKING_ERROR, s"
    )
    oscillation_amplitude_t_h: float = Field(
        250.0,
        gt=0.0,
        le=20_000.0,
        description="a half-cycle of the tracking error counts when its peak exceeds this, t/h",
    )
    oscillation_half_cycles: int = Field(
        6, ge=2, le=1000, description="half-cycles within the window that raise OSCILLATION"
    )
    oscillation_window_s: float = Field(
        150.0, gt=0.0, le=3600.0, description="window of the half-cycle count, s"
    )
    pinned_s: float = Field(
        30.0,
        gt=0.0,
        le=3600.0,
        description="an adaptation estimate at its range limit this long raises "
        "ADAPTATION_PINNED, s",
    )
    pinned_fraction: float = Field(
        0.02,
        ge=0.0,
        le=0.5,
        description="within this part of its range from a limit counts as at the limit",
    )
    action: SupervisorAction = Field(
        SupervisorAction.FALLBACK,
        description="what OSCILLATION and ADAPTATION_PINNED do beyond their alarm: 'alarm' "
        "(nothing), 'fallback' (time-based delay line and conservative gains, latched until "
        "AUTO is left) or 'trip' (any supervisor alarm trips CONTROL_PERFORMANCE)",
    )
    trip: bool = Field(
        False,
        description="deprecated, kept for old files: true = action 'trip' (whatever action "
        "says); false = as action says",
    )

    @property
    def effective_action(self) -> SupervisorAction:
        """The action in force: ``trip: true`` (the old switch) wins."""
        return SupervisorAction.TRIP if self.trip else self.action


class WriteErrorAction(StrEnum):
    """What the gateway does when the recording cannot be written."""

    KEEP_CONTROLLING = "keep_controlling"
    TRIP = "trip"


class RecordingConfig(_Section):
    """The MCAP flight recorder."""

    enabled: bool = Field(True, description="record every frame and tick to MCAP")
    directory: str = Field(
        "../logs",
        min_length=1,
        max_length=4096,
        description="directory of the recordings, relative to the config file",
    )
    rotate_size_mb: float = Field(
        256.0, gt=0.01, le=100_000.0, description="start a new file beyond this size, in MB"
    )
    rotate_duration_s: float = Field(
        3600.0, ge=1.0, le=7 * 86400.0, description="start a new file after this long, in s"
    )
    retention_total_mb: float = Field(
        10_000.0, gt=0.1, le=10_000_000.0, description="delete oldest files beyond this total, MB"
    )
    flush_interval_s: float = Field(
        1.0, gt=0.0, le=1.0, description="close a chunk at least this often, in s (crash loss)"
    )
    queue_depth: int = Field(
        65536, ge=64, le=10_000_000, description="bounded queue between loop and writer, records"
    )
    on_write_error: WriteErrorAction = Field(
        WriteErrorAction.KEEP_CONTROLLING,
        description="on disk-full or write error: 'keep_controlling' or 'trip'",
    )
    writer_start_timeout_s: float = Field(
        30.0,
        gt=0.0,
        le=600.0,
        description="how long start-up waits for the writer process to open its file, in s",
    )


PASSWORD_HASH_PATTERN = (
    r"^\$scrypt\$ln=[0-9]{1,2},r=[0-9]{1,3},p=[0-9]{1,3}"
    r"\$[A-Za-z0-9+/=]{16,128}\$[A-Za-z0-9+/=]{32,256}$"
)
"""A password hash as ``reclaimer-gateway face --hash-password`` prints it (scrypt, PHC style)."""

USER_NAME_PATTERN = r"^[A-Za-z0-9_.@-]{1,64}$"

SecurityPolicyName = Literal["Basic256Sha256", "Aes128Sha256RsaOaep", "Aes256Sha256RsaPss"]
"""OPC UA security policies the face may offer; each only in SignAndEncrypt mode."""

DEFAULT_SECURITY_POLICIES: tuple[SecurityPolicyName, ...] = ("Aes256Sha256RsaPss", "Basic256Sha256")


class FaceUserConfig(_Section):
    """One OPC UA user: a name and a password hash (never the password)."""

    name: str = Field(
        ..., pattern=USER_NAME_PATTERN, description="user name (letters, digits, _ . @ -)"
    )
    password_hash: str = Field(
        ...,
        min_length=40,
        max_length=512,
        description="scrypt hash from `reclaimer-gateway face --hash-password` "
        "($scrypt$ln=..,r=..,p=..$salt$hash)",
    )

    @field_validator("password_hash", mode="before")
    @classmethod
    def _hash(cls, v: Any) -> Any:
        # Never echo the value: it may be a password pasted in by mistake.
        if not isinstance(v, str) or re.match(PASSWORD_HASH_PATTERN, v) is None:
            raise ValueError(
                "not a password hash (make one with `reclaimer-gateway face --hash-password`; "
                "the value is not shown)"
            )
        return v


class FaceOpcUaConfig(_Section):
    """The OPC UA server of the face: signed-and-encrypted endpoints and user logins only."""

    enabled: bool = Field(True, description="serve OPC UA (when face.enabled)")
    port: int = Field(
        4840, ge=0, le=65535, description="TCP port of the endpoint; 0 = any free port (tests)"
    )
    endpoint_path: str = Field(
        "/reclaimer-gateway",
        min_length=1,
        max_length=128,
        pattern=r"^/[A-Za-z0-9_./-]*$",
        description="path of the endpoint URL opc.tcp://address:port<path>",
    )
    application_uri: str = Field(
        "urn:reclaimer-gateway:face",
        min_length=5,
        max_length=256,
        pattern=r"^urn:[A-Za-z0-9:._-]+$",
        description="ApplicationUri of the server; also in its certificate",
    )
    security_policies: list[SecurityPolicyName] = Field(
        default_factory=lambda: list(DEFAULT_SECURITY_POLICIES),
        min_length=1,
        max_length=3,
        description="security policies offered, each SignAndEncrypt only: 'Basic256Sha256', "
        "'Aes128Sha256RsaOaep', 'Aes256Sha256RsaPss'",
    )
    pki_directory: str = Field(
        "/var/lib/reclaimer-gateway-face/pki",
        min_length=1,
        max_length=4096,
        description="PKI directory (relative to the config file): own/ holds the server "
        "certificate and key, generated on first start (0700 dirs, 0600 key); trusted/ the "
        "client certificates allowed in; rejected/ those refused, for an engineer to review",
    )
    address_space_cache: str | None = Field(
        "/var/lib/reclaimer-gateway-face/cache",
        min_length=1,
        max_length=4096,
        description="directory (relative to the config file, made 0700) caching the OPC UA "
        "standard address space, made on first start: later starts take about 1 s instead of "
        "about 10 s; it holds a pickle, so it must stay private; null = rebuild every start",
    )
    certificate_validity_days: int = Field(
        3650, ge=1, le=36500, description="validity of the generated server certificate, days"
    )
    certificate_key_bits: int = Field(
        2048, ge=2048, le=4096, multiple_of=1024, description="RSA key size of the server, bits"
    )
    users: list[FaceUserConfig] = Field(
        default_factory=list, max_length=256, description="users allowed to log in"
    )
    users_file: str | None = Field(
        None,
        min_length=1,
        max_length=4096,
        description="file of more users, one 'name:password_hash' a line (relative to the "
        "config file); null = none",
    )
    max_sessions: int = Field(
        20,
        ge=1,
        le=1000,
        description="OPC UA sessions open at once (logged in or not); more are refused "
        "with BadTooManySessions",
    )
    login_delay_initial_s: float = Field(
        0.5,
        gt=0.0,
        le=60.0,
        description="after a failed login, the next login from the same address waits this "
        "long, doubling with each further failure in a row, in s",
    )
    login_delay_max_s: float = Field(
        30.0,
        gt=0.0,
        le=3600.0,
        description="the cap on that delay, in s (a good login or a quiet spell of "
        "max(2 x this, 60 s) clears it)",
    )

    @field_validator("security_policies")
    @classmethod
    def _distinct(cls, v: list[str]) -> list[str]:
        if len(set(v)) != len(v):
            raise ValueError("face.opcua.security_policies: a policy is listed twice")
        return v

    @model_validator(mode="after")
    def _login_delays(self) -> FaceOpcUaConfig:
        if self.login_delay_max_s < self.login_delay_initial_s:
            raise ValueError(
                "face.opcua.login_delay_max_s: must be >= face.opcua.login_delay_initial_s"
            )
        return self


class FacePrometheusConfig(_Section):
    """The Prometheus metrics endpoint of the face (plain HTTP, read-only)."""

    enabled: bool = Field(True, description="serve /metrics (when face.enabled)")
    port: int = Field(
        9464, ge=0, le=65535, description="TCP port of /metrics; 0 = any free port (tests)"
    )


class FaceConfig(_Section):
    """The plant-floor face: a separate read-only process serving OPC UA and Prometheus.

    Off unless enabled; it listens on the CAN bus and never sends on it."""

    enabled: bool = Field(False, description="run the face (`reclaimer-gateway face`)")
    bind_address: str = Field(
        "127.0.0.1",
        min_length=2,
        max_length=64,
        description="IP address both listeners bind to; localhost by default, a plant-network "
        "address to serve SCADA",
    )
    stale_after_s: float = Field(
        1.0,
        gt=0.0,
        le=60.0,
        description="a value whose frame is older than this (or than three of its DBC cycle "
        "times, if longer) is UncertainLastUsableValue in OPC UA and absent from /metrics, in s",
    )
    no_communication_after_s: float = Field(
        5.0,
        gt=0.0,
        le=600.0,
        description="older than this (or than five of its DBC cycle times, if longer) or never "
        "received, a value is BadNoCommunication in OPC UA, in s",
    )
    update_interval_s: float = Field(
        0.1,
        ge=0.01,
        le=10.0,
        description="how often the face refreshes OPC UA values and status codes, in s",
    )
    opcua: FaceOpcUaConfig = Field(default_factory=FaceOpcUaConfig, description="OPC UA server")
    prometheus: FacePrometheusConfig = Field(
        default_factory=FacePrometheusConfig, description="Prometheus metrics endpoint"
    )

    @field_validator("bind_address")
    @classmethod
    def _address(cls, v: str) -> str:
        try:
            ipaddress.ip_address(v)
        except ValueError as e:
            raise ValueError(f"face.bind_address: not an IP address: {v!r}") from e
        return v

    @model_validator(mode="after")
    def _face(self) -> FaceConfig:
        problems: list[str] = []
        if self.no_communication_after_s <= self.stale_after_s:
            problems.append("face.no_communication_after_s: must be > face.stale_after_s")
        o, p = self.opcua, self.prometheus
        if o.enabled and p.enabled and o.port == p.port and o.port != 0:
            problems.append(f"face.prometheus.port: {p.port} is already face.opcua.port")
        if self.enabled and not (o.enabled or p.enabled):
            problems.append("face.enabled: neither face.opcua nor face.prometheus is enabled")
        names = [u.name for u in o.users]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            problems.append(f"face.opcua.users: user(s) listed twice: {', '.join(dup)}")
        if self.enabled and o.enabled and not o.users and o.users_file is None:
            problems.append(
                "face.opcua.users: OPC UA needs at least one user (or face.opcua.users_file); "
                "anonymous access is never allowed"
            )
        if problems:
            raise ValueError("\n".join(problems))
        return self


class GatewayConfig(_Section):
    """The whole configuration file."""

    bus: BusConfig = Field(default_factory=BusConfig, description="the CAN bus")
    nodes: NodesConfig = Field(default_factory=NodesConfig, description="CANopen node ids")
    dbc: DbcConfig = Field(default_factory=DbcConfig, description="frame layouts")
    loop: LoopConfig = Field(default_factory=LoopConfig, description="control loop")
    plant: PlantConfig = Field(default_factory=PlantConfig, description="nominal plant model")
    controller: ControllerConfig = Field(
        default_factory=ControllerConfig, description="Smith predictor and PID primary"
    )
    safety: SafetyConfig = Field(default_factory=SafetyConfig, description="interlocks")
    supervisor: SupervisorConfig = Field(
        default_factory=SupervisorConfig, description="control-performance supervisor"
    )
    recording: RecordingConfig = Field(default_factory=RecordingConfig, description="MCAP recorder")
    face: FaceConfig = Field(
        default_factory=FaceConfig, description="plant-floor face: OPC UA and Prometheus"
    )
    plc: PlcConfig = Field(
        default_factory=PlcConfig, description="PLC link: command authentication (SecOC)"
    )

    _base_dir: Path = PrivateAttr(default_factory=lambda: DEFAULT_CONFIG_PATH.parent)

    @model_validator(mode="after")
    def _cross_field(self) -> Self:
        problems: list[str] = []
        p, s = self.plant, self.safety
        if s.soft_limit_min_deg <= p.arc_min_deg:
            problems.append(
                f"safety.soft_limit_min_deg: must lie inside the hard limits "
                f"(> plant.arc_min_deg = {p.arc_min_deg:g})"
            )
        if s.soft_limit_max_deg >= p.arc_max_deg:
            problems.append(
                f"safety.soft_limit_max_deg: must lie inside the hard limits "
                f"(< plant.arc_max_deg = {p.arc_max_deg:g})"
            )
        ticks = p.delay_s * self.loop.rate_hz
        if ticks < 1.0:
            problems.append(
                f"plant.delay_s: must be at least one loop period "
                f"({self.loop.period_s:g} s at loop.rate_hz = {self.loop.rate_hz:g})"
            )
        if ticks > MAX_DELAY_TICKS:
            problems.append(
                f"plant.delay_s: {p.delay_s:g} s at loop.rate_hz = {self.loop.rate_hz:g} needs "
                f"{math.ceil(ticks)} ticks of delay line, more than {MAX_DELAY_TICKS}"
            )
        if self.loop.rate_hz > 0 and p.arx.sample_rate_hz > 20.0 * self.loop.rate_hz:
            problems.append(
                "plant.arx.sample_rate_hz: more than 20x loop.rate_hz cannot be resampled"
            )
        ids = self.nodes.by_name()
        seen: dict[int, str] = {}
        for name, node in ids.items():
            if node in seen:
                problems.append(f"nodes.{name}_id: {node} is already used by nodes.{seen[node]}_id")
            seen.setdefault(node, name)
        if self.bus.data_bitrate_bit_s is not None and not self.bus.fd:
            problems.append("bus.data_bitrate_bit_s: only allowed with bus.fd: true")
        c = self.controller
        if c.setpoint_t_h > s.loadcell_max_t_h:
            problems.append(
                f"controller.setpoint_t_h: must be <= safety.loadcell_max_t_h "
                f"({s.loadcell_max_t_h:g})"
            )
        if s.encoder_frozen_current_ma >= c.current_limit_ma:
            problems.append(
                "safety.encoder_frozen_current_ma: must be < controller.current_limit_ma"
            )
        if c.sequencer.decel_zone_deg >= (s.soft_limit_max_deg - s.soft_limit_min_deg) / 2:
            problems.append(
                "controller.sequencer.decel_zone_deg: must be < half the soft-limit arc"
            )
        if problems:
            raise ValueError("\n".join(problems))
        return self

    @property
    def base_dir(self) -> Path:
        """Directory of the config file; relative paths in the config resolve against it."""
        return self._base_dir

    @property
    def dbc_path(self) -> Path:
        """Absolute path of the DBC file."""
        return (self._base_dir / self.dbc.path).resolve()

    @property
    def plc_key_path(self) -> Path | None:
        """Absolute path of the PLC key file (``plc.key_file``), or None."""
        f = self.plc.key_file
        return None if f is None else (self._base_dir / f).resolve()

    @property
    def recording_dir(self) -> Path:
        """Absolute path of the recording directory."""
        return (self._base_dir / self.recording.directory).resolve()

    @property
    def face_pki_dir(self) -> Path:
        """Absolute path of the face's PKI directory."""
        return (self._base_dir / self.face.opcua.pki_directory).resolve()

    @property
    def face_address_space_cache(self) -> Path | None:
        """Absolute path of the face's address-space cache directory, or None."""
        d = self.face.opcua.address_space_cache
        return None if d is None else (self._base_dir / d).resolve()

    @property
    def face_users_file(self) -> Path | None:
        """Absolute path of the face's users file, or None."""
        f = self.face.opcua.users_file
        return None if f is None else (self._base_dir / f).resolve()

    def with_base_dir(self, base_dir: Path) -> Self:
        """The same config with relative paths resolving against ``base_dir``."""
        copy = self.model_copy()
        copy._base_dir = Path(base_dir).resolve()
        return copy

    def to_yaml(self) -> str:
        """The effective config, defaults included, as YAML."""
        return yaml.safe_dump(
            self.model_dump(mode="json"), sort_keys=False, default_flow_style=False
        )


# ---------------------------------------------------------------------------------------------
# Loading and error formatting


#: Most problem lines reported for one file; the rest are counted in one last line.
MAX_PROBLEMS = 100

ConfigT = TypeVar("ConfigT", bound=GatewayConfig)


def _format_loc(loc: tuple[int | str, ...]) -> str:
    return format_path([p if isinstance(p, int) else str(p)[:60] for p in loc])


def _shown(value: Any) -> str:
    """A short description of a bad input value; never ``repr()`` of a whole structure."""
    if isinstance(value, str):
        text = repr(value[:40])
        return text[:-1] + "...'" if len(value) > 40 else text
    if isinstance(value, bool) or value is None:
        return "true" if value is True else "false" if value is False else "null"
    if isinstance(value, int):
        if value.bit_length() < 128:
            return str(value)
        return f"an integer of about {int(value.bit_length() * 0.30103) + 1} digits"
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, dict):
        return f"a mapping of {len(value)} key(s)"
    if isinstance(value, list | tuple):
        return f"a list of {len(value)} item(s)"
    return f"a {type(value).__name__}"


_SIM_SECTION_HINT = (
    "sim: unknown key in the production schema: it is the simulated reclaimer's section "
    "(load the file with gateway.sim.composed.load_sim_config, as the command line does, or "
    "leave the section out)"
)


def _model_at(schema: type[BaseModel], loc: tuple[Any, ...]) -> type[BaseModel] | None:
    """The section model that ``loc`` (a pydantic error location, keys and list indices)
    points into, or None when it leads elsewhere."""
    import typing

    model: Any = schema
    for part in loc:
        if isinstance(part, int):
            continue  # a list item: the annotation was unwrapped to the item's type
        if not (isinstance(model, type) and issubclass(model, BaseModel)):
            return None
        field = model.model_fields.get(str(part))
        if field is None:
            return None
        todo, model = [field.annotation], None
        while todo:  # unwrap Optional, Annotated, list/tuple/dict to the first model
            t = todo.pop(0)
            if isinstance(t, type) and issubclass(t, BaseModel):
                model = t
                break
            todo.extend(a for a in typing.get_args(t) if a is not type(None))
        if model is None:
            return None
    return model if isinstance(model, type) and issubclass(model, BaseModel) else None


def _did_you_mean(schema: type[BaseModel] | None, loc: tuple[Any, ...]) -> str:
    """`` (did you mean x?)`` for an unknown key close to one the section has, else ''."""
    import difflib

    if schema is None or not loc:
        return ""
    model = _model_at(schema, loc[:-1])
    if model is None:
        return ""
    key, known = str(loc[-1]), list(model.model_fields)
    with_unit = [k for k in known if k.startswith(key + "_")]
    if len(with_unit) == 1:
        return f" (did you mean {with_unit[0]}? keys carry their unit)"
    close = difflib.get_close_matches(key, known, n=1, cutoff=0.75)
    return f" (did you mean {close[0]}?)" if close else ""


def _describe(err: Any, schema: type[BaseModel] | None = None) -> list[str]:
    """Turn one pydantic error into ``path: message`` lines (``schema``: the model validated,
    to suggest the key an unknown one is close to)."""
    kind: str = err["type"]
    ctx: dict[str, Any] = err.get("ctx") or {}
    path = _format_loc(tuple(err["loc"]))
    value = err.get("input")
    if kind == "extra_forbidden" and tuple(err["loc"]) == ("sim",):
        return [_SIM_SECTION_HINT]  # only a schema without the simulator refuses it
    if kind == "value_error":
        text = str(ctx.get("error", err["msg"]))
        lines = text.splitlines()
        if all(": " in line and not line.startswith(" ") for line in lines):
            return lines  # cross-field messages carry their own YAML paths
        return [f"{path}: {' '.join(text.split())}"]
    messages = {
        "extra_forbidden": "unknown key",
        "missing": "required key is missing",
        "greater_than": "must be > {gt}",
        "greater_than_equal": "must be >= {ge}",
        "less_than": "must be < {lt}",
        "less_than_equal": "must be <= {le}",
        "int_type": "must be an integer",
        "int_parsing": "must be an integer",
        "int_from_float": "must be an integer",
        "float_type": "must be a number",
        "float_parsing": "must be a number",
        "finite_number": "must be a finite number",
        "bool_type": "must be true or false",
        "bool_parsing": "must be true or false",
        "string_type": "must be a string",
        "string_too_short": "must have at least {min_length} character(s)",
        "string_too_long": "must have at most {max_length} characters",
        "string_pattern_mismatch": "must match {pattern}",
        "enum": "must be one of {expected}",
        "literal_error": "must be one of {expected}",
        "model_type": "must be a mapping of keys",
        "model_attributes_type": "must be a mapping of keys",
        "dict_type": "must be a mapping of keys",
        "tuple_type": "must be a list",
        "list_type": "must be a list",
        "too_short": "must have at least {min_length} item(s)",
        "too_long": "must have at most {max_length} items",
    }
    template = messages.get(kind)
    if template is None:
        message = " ".join(str(err["msg"]).split())[:200]
    else:
        try:
            message = template.format(**ctx)
        except (KeyError, IndexError):
            message = " ".join(str(err["msg"]).split())[:200]
    if kind == "extra_forbidden":
        message += _did_you_mean(schema, tuple(err["loc"]))
    elif kind != "missing":
        message += f" (got {_shown(value)})"
    return [f"{path}: {message}"]


def validation_problems(exc: ValidationError, schema: type[BaseModel] | None = None) -> list[str]:
    """One ``yaml.path: message`` line per problem in a pydantic ValidationError (at most
    :data:`MAX_PROBLEMS`, then one line counting the rest); with the ``schema`` validated, an
    unknown key close to a known one says which."""
    lines: list[str] = []
    errors = exc.errors(include_url=False, include_context=True, include_input=True)
    for err in errors:
        lines.extend(_describe(err, schema))
    if len(lines) > MAX_PROBLEMS:
        rest = len(lines) - MAX_PROBLEMS
        lines = [*lines[:MAX_PROBLEMS], f"(top level): {rest} more problem(s) not shown"]
    return lines


@overload
def parse_config(data: Any, base_dir: Path | None = None) -> GatewayConfig: ...
@overload
def parse_config(data: Any, base_dir: Path | None, schema: type[ConfigT]) -> ConfigT: ...
@overload
def parse_config(data: Any, base_dir: Path | None = None, *, schema: type[ConfigT]) -> ConfigT: ...


def parse_config(
    data: Any, base_dir: Path | None = None, schema: type[GatewayConfig] = GatewayConfig
) -> GatewayConfig:
    """Validate an already-parsed YAML document, strictly.

    The document is validated as its JSON data model in pydantic's strict mode, so a value
    written in Python (a tuple, an enum member) means what it would in the file, and a string is
    never taken as a number or a boolean.

    Args:
        data: the document: a mapping of sections (None, an empty document, is an error).
        base_dir: directory that relative paths resolve against (the config file's folder).
        schema: the model to validate against: :class:`GatewayConfig` (production), or a
            subclass that composes more sections in (``gateway.sim.composed.SimGatewayConfig``).

    Raises:
        ConfigError: with one line per problem.
    """
    if data is None:
        raise ConfigError(
            [
                "(top level): the config is empty; a config file must hold its sections (bus, "
                "nodes, ...): an empty file never means 'all defaults'"
            ]
        )
    if not isinstance(data, dict):
        raise ConfigError(
            [f"(top level): must be a mapping of sections (got {type(data).__name__})"]
        )
    for key in data:
        if not isinstance(key, str):
            raise ConfigError([f"(top level): keys must be strings (got {_shown(key)})"])
    try:
        document = json.dumps(data, allow_nan=True)
    except (TypeError, ValueError, RecursionError) as e:
        raise ConfigError(
            [f"(top level): not plain YAML data ({' '.join(str(e).split())[:120]})"]
        ) from e
    try:
        cfg = schema.model_validate_json(document, strict=True)
    except ValidationError as e:
        raise ConfigError(validation_problems(e, schema)) from e
    cfg = cfg.with_base_dir(base_dir if base_dir is not None else DEFAULT_CONFIG_PATH.parent)
    if cfg.plc.authentication == PlcAuthentication.SECOC:
        try:
            key_path = cfg.plc_key_path
        except (OSError, ValueError, RuntimeError) as e:
            raise ConfigError([f"plc.key_file: cannot resolve the path ({e})"]) from None
        if key_path is not None:
            read_plc_key(key_path)  # refused with one line; the bytes are not kept
    return cfg


@overload
def load_config(path: str | Path | None = None) -> GatewayConfig: ...
@overload
def load_config(path: str | Path | None, schema: type[ConfigT]) -> ConfigT: ...
@overload
def load_config(path: str | Path | None = None, *, schema: type[ConfigT]) -> ConfigT: ...


def load_config(
    path: str | Path | None = None, schema: type[GatewayConfig] = GatewayConfig
) -> GatewayConfig:
    """Read and validate a YAML config file (default: the shipped ``config/reclaimer.yaml``).

    The shipped file also carries the simulated reclaimer (``sim:``), which the production
    schema refuses: read it with ``gateway.sim.composed.load_sim_config`` (the command line's
    loader), or pass ``schema=SimGatewayConfig``.

    Args:
        path: the file; None for the shipped config.
        schema: the model to validate against (see :func:`parse_config`).

    Raises:
        ConfigError: the file is missing, not a regular file, unreadable, too large, empty, not
            UTF-8, binary, not strict YAML, or violates the schema.
    """
    file = Path(path) if path is not None else DEFAULT_CONFIG_PATH
    try:
        data = read_config_file(file)
    except StrictYamlError as e:
        raise ConfigError([e.line]) from e
    if data is None:
        raise ConfigError(
            [
                f"{file}: the file is empty (no YAML document, or only comments); a config "
                "file must hold its sections: an empty file never means 'all defaults'"
            ]
        )
    if data == {}:
        raise ConfigError(
            [f"{file}: the file is an empty mapping ({{}}); a config file must set its sections"]
        )
    try:
        base_dir = file.resolve().parent
    except (OSError, RuntimeError) as e:
        raise ConfigError([f"{file}: cannot resolve its directory ({e})"]) from e
    return parse_config(data, base_dir, schema)


__all__ = [
    "DEFAULT_CONFIG_PATH",
    "MAX_PROBLEMS",
    "ArxConfig",
    "BusConfig",
    "ConfigT",
    "ControllerConfig",
    "DbcConfig",
    "FaceConfig",
    "FaceOpcUaConfig",
    "FacePrometheusConfig",
    "FaceUserConfig",
    "GatewayConfig",
    "LoopConfig",
    "NodesConfig",
    "PlantConfig",
    "PlcAuthentication",
    "PlcConfig",
    "PlcLossAction",
    "PredictorKind",
    "RealtimeConfig",
    "RecordingConfig",
    "SafetyConfig",
    "SequencerConfig",
    "WriteErrorAction",
    "load_config",
    "parse_config",
    "read_plc_key",
    "validation_problems",
]
