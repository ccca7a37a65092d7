"""The boom model from a recording: sampling that does not move the answer.

:func:`identify_boom` resamples a recording at the identification rate and fits the config's
ARX(2,1) structure (paper Eq 7) by least squares so that the result does not depend on where
the grid falls:

- a file already on the grid (rows uniform up to rounding, e.g. a 15 Hz historian export) is
  used row for row (``input_source`` ``rows``): the current of row ``k`` held until row
  ``k+1``, the speed of row ``k`` at its time;
- otherwise the output is the mean speed over each interval (every encoder sample used,
  anti-aliased) and the input is the exact contribution of the current, as it ran inside the
  intervals, to those means (:func:`gateway.analysis.intersample.effective_input`). That input
  depends on the model, so the fit is iterated to its fixed point starting from the config's
  model (a few iterations: the correction is small against the interval mean);
- the current is the one the valve applied (``/devices/valve``) where it is recorded, else
  the command; samples where the valve was disabled are not used (:func:`inputs.uniform`).

The estimators of :mod:`gateway.analysis.arx` then run on the same ``(y, u, mask)``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from gateway.analysis import arx as arxmod
from gateway.analysis import intersample
from gateway.analysis.inputs import Recording, Uniform, uniform
from gateway.errors import ControlError, NotIdentifiableError

if TYPE_CHECKING:
    from gateway.config import GatewayConfig

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

MAX_ITERATIONS = 12
"""Fixed-point iterations of the intersample input at most."""
CONVERGED_SE = 0.01
"""The iteration stops when no coefficient moves by more than this many standard errors."""


@dataclass(frozen=True, eq=False)
class BoomData:
    """The identification data on the grid: output ``y`` (deg/s), input ``u`` (mA), ``mask``
    (usable samples, inside the experiment's segments when the file marks any), the
    :class:`~gateway.analysis.inputs.Uniform` they came from, how they were made
    (``sampling``: ``rows`` or ``intersample``), the fixed-point iterations and notes."""

    y: FloatArray
    u: FloatArray
    mask: BoolArray
    grid: Uniform
    sampling: str
    iterations: int = 0
    converged: bool = True
    notes: tuple[str, ...] = field(default=())

    @property
    def input_source(self) -> str:
        """``applied``, ``commanded`` or ``rows`` (see :class:`Uniform`)."""
        return self.grid.input_source

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready summary of how the data were sampled."""
        g = self.grid
        return {
            "input_source": self.input_source,
            "sampling": self.sampling,
            "grid_start_s": float(g.time_s[0]),
            "rate_hz": g.rate_hz,
            "fixed_point_iterations": self.iterations,
            "converged": self.converged,
            "valve_disabled_samples": g.valve_disabled_samples,
            "usable_samples": int(self.mask.sum()),
            "notes": list(self.notes),
        }


def segment_mask(rec: Recording, t: FloatArray, usable: BoolArray) -> BoolArray:
    """Usable samples, restricted to the experiment's segments when the file marks any."""
    if not rec.segments:
        return np.asarray(usable, dtype=bool)
    inside = np.zeros(t.shape, dtype=bool)
    for s in rec.segments:
        inside |= (t >= s.start_s) & (t <= s.end_s)
    return np.asarray(usable & inside, dtype=bool)


def _history(mask: BoolArray, n: int) -> BoolArray:
    """``mask`` with sample ``i`` kept only when ``i-1 .. i-n`` are in it too."""
    out = np.asarray(mask, dtype=bool).copy()
    for d in range(1, n + 1):
        out[d:] &= mask[:-d]
        out[:d] = False
    return out


def boom_data(
    rec: Recording,
    cfg: GatewayConfig,
    rate_hz: float,
    offset_s: float = 0.0,
    *,
    input_current: str = "auto",
) -> BoomData:
    """Resample ``rec`` at ``rate_hz`` (Hz, grid shifted by ``offset_s`` s) and make the
    identification data (see the module doc), iterating the intersample input from the
    config's model.

    Raises:
        NotIdentifiableError: too few samples, or no excitation (:func:`arx.arx_ls`).
    """
    grid = uniform(rec, rate_hz, offset_s=offset_s, input_current=input_current)
    mask = segment_mask(rec, grid.time_s, grid.usable)
    if grid.on_rows or grid.input_channel is None or grid.speed_mean_deg_s is None:
        return BoomData(grid.speed_deg_s, grid.current_ma, mask, grid, "rows")
    y = np.nan_to_num(grid.speed_mean_deg_s)
    mask = _history(mask & np.isfinite(grid.speed_mean_deg_s), 2)
    a = cfg.plant.arx
    theta = np.array([a.a1, a.a0, a.b0], dtype=float)
    h = 1.0 / rate_hz
    notes: list[str] = []
    u = grid.current_ma
    est: arxmod.ArxEstimate | None = None
    converged = False
    it = 0
    for it in range(1, MAX_ITERATIONS + 1):
        try:
            u_new = intersample.effective_input(
                grid.input_channel, grid.time_s, h, theta, held=grid.input_held
            )
        except ControlError as e:
            notes.append(
                f"intersample input stopped at iteration {it}: {e}; the last input is used"
            )
            it -= 1
            break
        new = arxmod.arx_ls(y, u_new, mask, rate_hz)
        u = u_new
        if est is not None:
            step = np.abs(new.theta - est.theta) / np.maximum(new.std_errors, 1e-300)
            if float(np.max(step)) < CONVERGED_SE:
                est, theta, converged = new, new.theta, True
                break
        est, theta = new, new.theta
    if est is None:
        # Not even the config's model gives an input: the interval means of the current.
        notes.append("no intersample input: the interval means of the current are used")
        u = grid.current_ma
    elif not converged:
        notes.append(f"the intersample input did not settle in {MAX_ITERATIONS} iterations")
    return BoomData(y, u, mask, grid, "intersample", it, converged, tuple(notes))


def identify_boom(
    rec: Recording,
    cfg: GatewayConfig,
    rate_hz: float,
    offset_s: float = 0.0,
    *,
    input_current: str = "auto",
) -> tuple[arxmod.ArxEstimate, BoomData]:
    """The LS estimate of the config's ARX(2,1) structure at ``rate_hz`` (Hz) from ``rec`` with
    the grid shifted by ``offset_s`` (s, ``[0, 1/rate_hz)``), and the data it came from. The
    benchmark calls it over offsets to measure the grid-shift sensitivity.

    Raises:
        NotIdentifiableError: too few samples, constant input, collinear regressors.
    """
    data = boom_data(rec, cfg, rate_hz, offset_s, input_current=input_current)
    if not data.mask.any():
        raise NotIdentifiableError("no usable samples for the boom model")
    return arxmod.arx_ls(data.y, data.u, data.mask, rate_hz), data


__all__ = ["BoomData", "boom_data", "identify_boom", "segment_mask"]
