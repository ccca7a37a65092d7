"""Nominal plant model P_o of the reclaimer: boom dynamics, scheduled output gain, delay line.

Units: valve current ``i`` in mA, slew speed ``omega`` in deg/s, slew angle ``theta`` in deg,
reclaiming rate ``q`` in t/h, time in s, lengths in m, density in t/m^3.

Boom dynamics G_o
    The identified ARX model (paper Eq 6/28), sampled at ``sample_rate_hz``,
    ``G(z) = b0 z^-1 / (1 + a1 z^-1 + a0 z^-2)``, is converted to continuous time by the exact
    inverse of the zero-order hold: with the discrete realisation (A_d, B_d, C, D) and
    ``h = 1/sample_rate_hz``, ``expm([[A, B], [0, 0]] h) = [[A_d, B_d], [0, I]]``, so
    ``[[A, B], [0, 0]] = logm([[A_d, B_d], [0, I]]) / h`` (python-control 0.10.2 has no d2c).
    For the shipped model this gives ``(2.274 s + 75.41)/(s^2 + 22.95 s + 505.2)``. The
    continuous model is then re-discretised with ZOH (as ``control.c2d(..., "zoh")``)
    for any loop rate.

Output gain k(theta)
    Eq 10 corrected with the boom length L the paper drops:
    ``q = rho h' L |omega_rad| delta(theta) * 3600`` [t/h], with Eq 8
    ``delta(theta) = (L + d1 cos theta) - sqrt(L^2 - d1^2 sin^2 theta)`` [m]. The static gain
    ``k(theta) = dq/d|omega| = rho h' L delta(theta) (pi/180) 3600`` [t/h per deg/s] is
    about 6.1e3 at 45 deg. It is scheduled on the *measured* angle every tick.

Why the paper's theta term of C_o(s) is not in the primary loop
    Eq 12 uses ``C_o(s) = dq/domega + (1/s) dq/dtheta`` (theta is the integral of omega).
    Written over one denominator, ``C_o(s) = (k_w s + k_th)/s`` with ``k_w = dq/domega`` and
    ``k_th = dq/dtheta``. At the paper's operating point (45 deg, 0.4 deg/s) ``delta`` shrinks
    as |theta| grows, so ``k_th < 0`` (about -42 t/h per deg) while ``k_w > 0`` (about 6.1e3
    t/h per deg/s): the zero ``s = -k_th/k_w ~ +6.9e-3 1/s`` lies in the right half plane, and
    the ``1/s`` is an integrator on an angle the controller does not regulate (the sequencer
    reverses it every pass). A loop closed through that zero is limited to a bandwidth well
    below 6.9e-3 rad/s, i.e. settling in many minutes, slower than one slew pass; the zero also
    changes sign with the side of the arc and the slew direction, so no fixed linear design
    covers the pass. The theta dependence is, however, a slowly varying, *measured* static
    map: scheduling ``k(theta_measured)`` (the exact derivative dq/d|omega| at the present angle)
    captures it without any dynamics, which is what the predictor does. Worse, with the integral
    action any offset-free K_o needs, ``K_o C_o G_o ~ ki k_th G_o(0) / s^2`` at low frequency has
    a *negative* gain, so the loop through Eq 12's C_o is unstable outright.
    :meth:`NominalModel.paper_output_filter` gives k_w, k_th and the zero;
    ``tests/control/test_model.py`` asserts the RHP zero and that instability.

Delay line
    The nominal delay ``delay_s`` at the loop period ``h`` is ``n + f`` ticks with integer ``n``
    and fraction ``0 <= f < 1``; the delayed value is ``(1 - f) x[k-n] + f x[k-n-1]``
    (linear interpolation). The line is a ring buffer written in place (O(1) per tick; a
    copied buffer costs O(delay ticks), 140-190 us per tick at 1 kHz with a long delay).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from gateway.errors import ControlError

if TYPE_CHECKING:
    import control

    from gateway.config import GatewayConfig

FloatArray = npt.NDArray[np.float64]

#: seconds per hour: converts t/s to t/h.
S_PER_H = 3600.0
#: rad per deg.
RAD_PER_DEG = math.pi / 180.0


@dataclass(frozen=True, eq=False)
class DiscreteBoomModel:
    """Boom dynamics G_o discretised (ZOH) at one loop rate: current mA -> slew speed deg/s.

    ``x[k+1] = A x[k] + B u[k]``, ``omega[k] = C x[k] + D u[k]`` with ``u`` in mA and ``omega``
    in deg/s; ``period_s`` is the sample period in s. ``D`` is 0 for the ARX model (strictly
    proper), so ``omega[k]`` depends on currents up to ``k-1`` only.
    """

    period_s: float
    A: tuple[tuple[float, ...], ...]
    B: tuple[float, ...]
    C: tuple[float, ...]
    D: float

    @property
    def order(self) -> int:
        """Number of states."""
        return len(self.B)

    @property
    def rate_hz(self) -> float:
        """Sample rate in Hz."""
        return 1.0 / self.period_s

    def output(self, x: Sequence[float], u_ma: float = 0.0) -> float:
        """Model slew speed in deg/s for state ``x`` and current ``u_ma`` in mA."""
        return sum(c * xi for c, xi in zip(self.C, x, strict=True)) + self.D * u_ma

    def advance(self, x: Sequence[float], u_ma: float) -> tuple[float, ...]:
        """Next state for current ``u_ma`` (mA) applied over one period."""
        return tuple(
            sum(a * xi for a, xi in zip(row, x, strict=True)) + b * u_ma
            for row, b in zip(self.A, self.B, strict=True)
        )

    def steady_state(self, u_ma: float) -> tuple[float, ...]:
        """State at rest under a constant current ``u_ma`` (mA): ``(I - A)^-1 B u``."""
        a = np.array(self.A, dtype=float)
        b = np.array(self.B, dtype=float)
        x = np.linalg.solve(np.eye(self.order) - a, b * u_ma)
        return tuple(float(v) for v in x)

    def dc_gain(self) -> float:
        """Static gain in deg/s per mA."""
        return self.output(self.steady_state(1.0), 1.0)

    def transfer_function(self) -> tuple[FloatArray, FloatArray]:
        """``(num, den)`` of G_o(z) in descending powers of z (deg/s per mA)."""
        import scipy.signal

        num, den = scipy.signal.ss2tf(
            np.array(self.A),
            np.array(self.B).reshape(-1, 1),
            np.array(self.C).reshape(1, -1),
            np.array([[self.D]]),
        )
        return np.asarray(num[0], dtype=float), np.asarray(den, dtype=float)


@dataclass(frozen=True)
class DelaySpec:
    """A transport delay at one loop period: ``ticks + fraction`` periods.

    ``ticks`` is an int >= 0, ``fraction`` in [0, 1); the delay in s is
    ``(ticks + fraction) * period_s``.
    """

    ticks: int
    fraction: float
    period_s: float

    @staticmethod
    def from_seconds(delay_s: float, period_s: float) -> DelaySpec:
        """Split ``delay_s`` (s) into whole ticks and a fraction of the period ``period_s``."""
        if not (delay_s >= 0.0 and math.isfinite(delay_s)):
            raise ControlError(f"delay must be a finite number >= 0 s (got {delay_s!r})")
        if not (period_s > 0.0 and math.isfinite(period_s)):
            raise ControlError(f"period must be > 0 s (got {period_s!r})")
        d = delay_s / period_s
        n = math.floor(d + 1e-9)  # 7.8 s * 50 Hz is 390 ticks, not 389.99999
        f = max(0.0, d - n)
        if f < 1e-9:
            f = 0.0
        return DelaySpec(ticks=int(n), fraction=f, period_s=period_s)

    @property
    def delay_s(self) -> float:
        """The delay in s."""
        return (self.ticks + self.fraction) * self.period_s

    @property
    def buffer_length(self) -> int:
        """Number of samples the line keeps (present one included)."""
        return self.ticks + 2


class DelayRing:
    """Fixed-size ring of past samples, mutated in place (O(1) per push).

    ``data[head]`` is the newest sample, ``data[(head - k) % size]`` the one ``k`` pushes
    older. ``version`` counts pushes; a :class:`DelayLineState` remembers the version it was
    made at, so a state that has already been advanced cannot silently be advanced again.
    """

    __slots__ = ("data", "head", "version")

    def __init__(self, size: int, fill: float) -> None:
        if size < 1:
            raise ControlError(f"delay ring needs at least 1 sample (got {size})")
        self.data = [float(fill)] * size
        self.head = 0
        self.version = 0

    @property
    def size(self) -> int:
        """Number of samples kept."""
        return len(self.data)

    def push(self, x: float) -> None:
        """Enter the newest sample, dropping the oldest."""
        self.head = (self.head + 1) % len(self.data)
        self.data[self.head] = x
        self.version += 1

    def ago(self, k: int) -> float:
        """The sample ``k`` pushes older than the newest (``0 <= k < size``)."""
        return self.data[(self.head - k) % len(self.data)]

    def oldest_first(self) -> tuple[float, ...]:
        """All samples, oldest first (O(size): for inspection, not for the loop)."""
        n = len(self.data)
        return tuple(self.data[(self.head + 1 + i) % n] for i in range(n))

    def copy(self) -> DelayRing:
        """An independent copy (same contents and version)."""
        other = DelayRing(1, 0.0)
        other.data = list(self.data)
        other.head = self.head
        other.version = self.version
        return other


class BeltTrack:
    """Belt positions (m) and speeds (m/s) of the samples of a :class:`DelayRing`.

    Pushed in lockstep with the ring (the sample of push count ``c`` sits at ``c % size`` in
    both), so a delay line can be read by *distance*: the sample whose belt position is the
    present one minus the belt length is the material now arriving at the scale. Positions
    only increase (speeds are >= 0); a read pointer follows the target position, so a read
    costs O(1) amortised (a change of the length moves it by the change).
    ``last_invalid_m`` is the position of the newest sample whose speed was not measured.
    """

    __slots__ = ("last_invalid_m", "pos", "read", "speed")

    def __init__(self, size: int, speed_m_s: float, period_s: float) -> None:
        if not speed_m_s > 0.0:
            raise ControlError(f"belt speed must be > 0 m/s (got {speed_m_s!r})")
        # Push count 0 is the newest of the initial fill; count -k sits at (-k) % size.
        self.pos = [0.0] * size
        for k in range(size):
            self.pos[(-k) % size] = -k * speed_m_s * period_s
        self.speed = [float(speed_m_s)] * size
        self.read = -(size - 1)
        self.last_invalid_m = -math.inf

    def push(self, count: int, step_m: float, speed_m_s: float, measured: bool) -> None:
        """Record sample ``count`` (the ring's new version): the belt moved ``step_m`` (m)
        since the previous one at ``speed_m_s`` (m/s); ``measured`` False marks it as
        assumed."""
        size = len(self.pos)
        now = self.pos[(count - 1) % size] + step_m
        self.pos[count % size] = now
        self.speed[count % size] = speed_m_s
        if not measured:
            self.last_invalid_m = now

    def position_m(self, count: int) -> float:
        """Belt position of sample ``count``, m."""
        return self.pos[count % len(self.pos)]

    def locate(self, count: int, length_m: float) -> tuple[int, float] | None:
        """``(j, frac)``: the material a belt length behind the newest sample ``count`` lies
        at ``pos[j] + frac (pos[j+1] - pos[j])``; None if older than the ring holds or if a
        sample since it had no measured speed."""
        size = len(self.pos)
        pos = self.pos
        target = pos[count % size] - length_m
        oldest = count - size + 1
        if target < pos[oldest % size] or target <= self.last_invalid_m:
            return None
        j = min(max(self.read, oldest), count)
        while j < count and pos[(j + 1) % size] <= target:
            j += 1
        while j > oldest and pos[j % size] > target:
            j -= 1
        self.read = j
        if j >= count:
            return count, 0.0
        a, b = pos[j % size], pos[(j + 1) % size]
        return j, ((target - a) / (b - a) if b > a else 0.0)

    def copy(self) -> BeltTrack:
        """An independent copy."""
        other = BeltTrack.__new__(BeltTrack)
        other.pos = list(self.pos)
        other.speed = list(self.speed)
        other.read = self.read
        other.last_invalid_m = self.last_invalid_m
        return other


@dataclass(frozen=True, eq=False)
class DelayLineState:
    """Past inputs of a delay line: a :class:`DelayRing` and the push count it was made at.

    Stepping is O(1): :func:`delay_line_step` writes into the ring in place and returns a new
    state; the state it was given is then *spent* and stepping it again raises (use
    :meth:`fork` first to branch a simulation). Units: those of the input.
    """

    ring: DelayRing
    version: int = 0
    track: BeltTrack | None = None

    @property
    def buffer(self) -> tuple[float, ...]:
        """Past inputs, oldest first, newest last (O(n), for inspection)."""
        return self.ring.oldest_first()

    @property
    def current(self) -> bool:
        """True while this state is the ring's latest (it may be stepped)."""
        return self.version == self.ring.version

    def fork(self) -> DelayLineState:
        """An independent copy of a current state (O(n)); both may then be stepped."""
        self._require_current()
        ring = self.ring.copy()
        track = None if self.track is None else self.track.copy()
        return DelayLineState(ring=ring, version=ring.version, track=track)

    def _require_current(self) -> None:
        if not self.current:
            raise ControlError(
                "delay-line state already advanced (its ring has moved on); fork() a state "
                "before stepping it twice"
            )


def delay_line_init(spec: DelaySpec, fill: float = 0.0) -> DelayLineState:
    """A delay line whose past is the constant ``fill``."""
    return DelayLineState(ring=DelayRing(spec.buffer_length, fill))


def _delayed(spec: DelaySpec, ring: DelayRing, x: float | None) -> float:
    """``(1 - f) x[k-n] + f x[k-n-1]`` where ``x[k]`` is ``x`` (not yet pushed) or the newest."""
    n, f = spec.ticks, spec.fraction
    if n + (1 if f else 0) >= ring.size:
        raise ControlError(
            f"delay of {spec.delay_s:g} s needs {n + 2} samples, the line keeps {ring.size}"
        )

    def sample(k: int) -> float:
        if x is not None:
            return x if k == 0 else ring.ago(k - 1)
        return ring.ago(k)

    newer = sample(n)
    return newer if f == 0.0 else (1.0 - f) * newer + f * sample(n + 1)


def delay_line_step(
    spec: DelaySpec, state: DelayLineState, x: float
) -> tuple[DelayLineState, float]:
    """Push ``x`` (present sample) and return the sample delayed by ``spec.delay_s``; O(1).

    The output is ``(1 - f) x[k-n] + f x[k-n-1]``; with ``n = 0, f = 0`` it is ``x`` itself.
    ``spec`` may be shorter than the line was made for (a variable delay read from one line).

    Raises:
        ControlError: ``state`` was already stepped, or ``spec`` is longer than the line.
    """
    state._require_current()
    ring = state.ring
    ring.push(x)
    y = _delayed(spec, ring, None)
    return DelayLineState(ring=ring, version=ring.version, track=state.track), y


def delay_line_peek(spec: DelaySpec, state: DelayLineState, x: float) -> float:
    """What :func:`delay_line_step` would return for ``x``, without changing ``state``."""
    state._require_current()
    return _delayed(spec, state.ring, x)


@dataclass(frozen=True)
class PaperOutputFilter:
    """The paper's linearised output map C_o(s) = k_w + k_th/s (Eq 11-12) at one point.

    ``k_w`` = dq/domega in t/h per deg/s, ``k_th`` = dq/dtheta in t/h per deg; ``zero_1_s`` is
    the zero ``-k_th/k_w`` of ``(k_w s + k_th)/s`` in 1/s (> 0: right half plane); ``pole_1_s``
    is its pole (0: the integrator).
    """

    k_w: float
    k_th: float

    @property
    def zero_1_s(self) -> float:
        """Zero of C_o(s) in 1/s."""
        return -self.k_th / self.k_w

    @property
    def pole_1_s(self) -> float:
        """Pole of C_o(s) in 1/s (always 0: theta is the integral of omega)."""
        return 0.0


@dataclass(frozen=True)
class NominalModel:
    """Nominal plant from plain numbers (all in the units of the config).

    Args:
        a1, a0: ARX denominator coefficients (dimensionless), ``1 + a1 z^-1 + a0 z^-2``.
        b0: ARX numerator coefficient, deg/s per mA per sample.
        sample_rate_hz: rate the ARX model was identified at, Hz.
        boom_length_m: boom length L, m.
        advance_m: travel advance d1 between slew passes, m.
        bench_height_m: bench height h', m.
        density_t_m3: bulk density rho, t/m^3.
        delay_s: nominal transport delay cut -> load cell, s.
    """

    a1: float = -0.2592
    a0: float = 0.2166
    b0: float = 0.1429
    sample_rate_hz: float = 15.0
    boom_length_m: float = 50.0
    advance_m: float = 0.5
    bench_height_m: float = 2.5
    density_t_m3: float = 2.2
    delay_s: float = 7.8

    def __post_init__(self) -> None:
        problems = []
        if not (self.sample_rate_hz > 0 and math.isfinite(self.sample_rate_hz)):
            problems.append("sample_rate_hz must be > 0")
        if not (abs(self.a0) < 1.0 and abs(self.a1) < 1.0 + self.a0):
            problems.append("ARX denominator 1 + a1 z^-1 + a0 z^-2 is not stable")
        if self.b0 == 0.0:
            problems.append("b0 must be non-zero")
        if not (0.0 < self.advance_m < self.boom_length_m):
            problems.append("need 0 < advance_m < boom_length_m")
        if self.bench_height_m <= 0 or self.density_t_m3 <= 0:
            problems.append("bench_height_m and density_t_m3 must be > 0")
        if self.delay_s < 0:
            problems.append("delay_s must be >= 0")
        if problems:
            raise ControlError("; ".join(problems))

    # ------------------------------------------------------------------ construction

    @staticmethod
    def from_config(cfg: GatewayConfig) -> NominalModel:
        """The nominal model of ``cfg.plant`` (``cfg.plant.arx.a1`` ... ``cfg.plant.delay_s``)."""
        p = cfg.plant
        return NominalModel(
            a1=float(p.arx.a1),
            a0=float(p.arx.a0),
            b0=float(p.arx.b0),
            sample_rate_hz=float(p.arx.sample_rate_hz),
            boom_length_m=float(p.boom_length_m),
            advance_m=float(p.advance_m),
            bench_height_m=float(p.bench_height_m),
            density_t_m3=float(p.density_t_m3),
            delay_s=float(p.delay_s),
        )

    # ------------------------------------------------------------------ boom dynamics

    @property
    def identification_period_s(self) -> float:
        """Sample period of the ARX model, s."""
        return 1.0 / self.sample_rate_hz

    def arx_polynomials(self) -> tuple[FloatArray, FloatArray]:
        """``(num, den)`` of the ARX G(z) in descending powers of z: ``b0 z / (z^2+a1 z+a0)``."""
        return np.array([self.b0, 0.0]), np.array([1.0, self.a1, self.a0])

    def arx_discrete(self) -> control.StateSpace:
        """The ARX model as a python-control discrete state space (dt = 1/sample_rate_hz)."""
        import control

        num, den = self.arx_polynomials()
        return control.ss(control.tf(num, den, self.identification_period_s))

    def _arx_matrices(self) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """The ARX model's discrete ``(A, B, C, D)`` in controller canonical form (the
        realisation ``control.ss(control.tf(...))`` gives without slycot)."""
        return (
            np.array([[-self.a1, -self.a0], [1.0, 0.0]]),
            np.array([[1.0], [0.0]]),
            np.array([[self.b0, 0.0]]),
            np.zeros((1, 1)),
        )

    def _zoh_log(self) -> tuple[FloatArray, int]:
        """``logm([[A_d, B_d], [0, I]]) / h`` (the continuous ``[[A, B], [0, 0]]``) and ``n``.

        By eigendecomposition in numpy when the augmented matrix is diagonalisable and well
        conditioned (the ARX model's distinct poles and 1): the ``run`` path discretises with
        this and must not import python-control (matplotlib, scipy.signal) or scipy.linalg
        (~1 s here together, ~80 s in a slow guest). Otherwise scipy.linalg.logm.

        Raises:
            ControlError: a pole on the non-positive real axis (no real continuous ZOH
                equivalent), or logm fails.
        """
        ad, bd, _, _ = self._arx_matrices()
        poles = np.linalg.eigvals(ad)
        if any(abs(p.imag) < 1e-12 and p.real <= 0.0 for p in poles):
            raise ControlError(
                f"ARX poles {poles} include one on the non-positive real axis: the model has no "
                "real continuous-time ZOH equivalent"
            )
        n, m = ad.shape[0], bd.shape[1]
        aug = np.zeros((n + m, n + m))
        aug[:n, :n] = ad
        aug[:n, n:] = bd
        aug[n:, n:] = np.eye(m)
        h = self.identification_period_s
        lam, vec = np.linalg.eig(aug)
        gaps = np.abs(lam[:, None] - lam[None, :]) + np.eye(len(lam))
        log: npt.NDArray[Any]
        if np.min(gaps) > 1e-6 and np.linalg.cond(vec) < 1e6:
            log = vec @ np.diag(np.log(lam.astype(complex))) @ np.linalg.inv(vec) / h
        else:  # repeated or nearly repeated eigenvalues: the general algorithm
            import scipy.linalg

            try:
                log = scipy.linalg.logm(aug) / h
            except (ValueError, np.linalg.LinAlgError) as e:
                raise ControlError(f"logm of the ZOH augmented matrix failed: {e}") from e
        if np.max(np.abs(np.imag(log))) > 1e-8 * max(1.0, float(np.max(np.abs(log)))):
            raise ControlError("logm of the ZOH augmented matrix is not real")
        return np.real(log), n

    def _continuous_matrices(self) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """``(A, B, C, D)`` of the exact ZOH continuous equivalent G_o(s), via logm."""
        log, n = self._zoh_log()
        _, _, cd, dd = self._arx_matrices()
        return log[:n, :n], log[:n, n:], cd, dd

    def continuous(self) -> control.StateSpace:
        """Exact ZOH continuous equivalent G_o(s) (deg/s per mA), via logm.

        Raises:
            ControlError: the ARX model has a pole on the negative real axis (no real
                continuous ZOH equivalent) or logm fails.
        """
        import control

        return control.ss(*self._continuous_matrices())

    def continuous_tf(self) -> control.TransferFunction:
        """G_o(s) as a transfer function (deg/s per mA)."""
        import control

        return control.tf(self.continuous())

    def discretise(self, rate_hz: float) -> DiscreteBoomModel:
        """G_o re-discretised with ZOH at ``rate_hz`` (Hz): ``expm([[A, B], [0, 0]] h)``, as
        ``control.c2d(..., "zoh")`` does, without python-control or scipy (the ``run`` path):
        numpy's eigendecomposition, or scipy.linalg.expm for a defective matrix."""
        if not (rate_hz > 0 and math.isfinite(rate_hz)):
            raise ControlError(f"rate must be > 0 Hz (got {rate_hz!r})")
        log, n = self._zoh_log()
        _, _, c, dm = self._arx_matrices()
        aug = np.zeros_like(log)
        aug[:n, :] = log[:n, :]
        lam, vec = np.linalg.eig(aug / rate_hz)
        gaps = np.abs(lam[:, None] - lam[None, :]) + np.eye(len(lam))
        if np.min(gaps) > 1e-9 and np.linalg.cond(vec) < 1e6:
            phi = np.real(vec @ np.diag(np.exp(lam)) @ np.linalg.inv(vec))
        else:
            import scipy.linalg

            phi = scipy.linalg.expm(aug / rate_hz)
        a = phi[:n, :n]
        b = phi[:n, n:].reshape(-1)
        d = float(dm.reshape(-1)[0])
        return DiscreteBoomModel(
            period_s=1.0 / rate_hz,
            A=tuple(tuple(float(v) for v in row) for row in a),
            B=tuple(float(v) for v in b),
            C=tuple(float(v) for v in c.reshape(-1)),
            D=d,
        )

    def dc_gain_deg_s_per_ma(self) -> float:
        """Static gain of G_o in deg/s per mA: ``b0 / (1 + a1 + a0)``."""
        return self.b0 / (1.0 + self.a1 + self.a0)

    # ------------------------------------------------------------------ output map

    def cut_width_m(self, theta_deg: float) -> float:
        """delta(theta) of Eq 8 in m: width of the slice cut at slew angle ``theta_deg``."""
        th = theta_deg * RAD_PER_DEG
        length, d1 = self.boom_length_m, self.advance_m
        return (length + d1 * math.cos(th)) - math.sqrt(length**2 - (d1 * math.sin(th)) ** 2)

    def cut_width_slope_m_per_rad(self, theta_deg: float) -> float:
        """d delta / d theta in m per rad at ``theta_deg``."""
        th = theta_deg * RAD_PER_DEG
        length, d1 = self.boom_length_m, self.advance_m
        s, c = math.sin(th), math.cos(th)
        return -d1 * s + d1**2 * s * c / math.sqrt(length**2 - (d1 * s) ** 2)

    def output_gain(self, theta_deg: float) -> float:
        """k(theta) = dq/d|omega| in t/h per deg/s at slew angle ``theta_deg`` (deg)."""
        return (
            self.density_t_m3
            * self.bench_height_m
            * self.boom_length_m
            * self.cut_width_m(theta_deg)
            * RAD_PER_DEG
            * S_PER_H
        )

    def rate_t_h(self, theta_deg: float, omega_deg_s: float) -> float:
        """Reclaiming rate q in t/h at angle ``theta_deg`` (deg) and speed ``omega_deg_s``."""
        return self.output_gain(theta_deg) * abs(omega_deg_s)

    def angle_sensitivity(self, theta_deg: float, omega_deg_s: float) -> float:
        """dq/dtheta in t/h per deg at ``theta_deg`` (deg) and ``omega_deg_s`` (deg/s)."""
        return (
            self.density_t_m3
            * self.bench_height_m
            * self.boom_length_m
            * abs(omega_deg_s)
            * RAD_PER_DEG  # |omega| in rad/s
            * self.cut_width_slope_m_per_rad(theta_deg)
            * RAD_PER_DEG  # per deg of theta
            * S_PER_H
        )

    def paper_output_filter(self, theta_deg: float, omega_deg_s: float) -> PaperOutputFilter:
        """The paper's C_o(s) = dq/domega + (1/s) dq/dtheta linearised at (theta, omega)."""
        return PaperOutputFilter(
            k_w=self.output_gain(theta_deg), k_th=self.angle_sensitivity(theta_deg, omega_deg_s)
        )

    # ------------------------------------------------------------------ delay

    def delay(self, rate_hz: float, delay_s: float | None = None) -> DelaySpec:
        """The delay line for ``delay_s`` (default: the nominal delay) at ``rate_hz`` (Hz)."""
        return DelaySpec.from_seconds(self.delay_s if delay_s is None else delay_s, 1.0 / rate_hz)


def from_config(cfg: Any) -> NominalModel:
    """The nominal model of a :class:`gateway.config.GatewayConfig` (or any object with the
    same attribute paths ``cfg.plant.arx.a1`` etc.)."""
    return NominalModel.from_config(cfg)


__all__ = [
    "BeltTrack",
    "DelayLineState",
    "DelayRing",
    "DelaySpec",
    "DiscreteBoomModel",
    "NominalModel",
    "PaperOutputFilter",
    "delay_line_init",
    "delay_line_peek",
    "delay_line_step",
    "from_config",
]
