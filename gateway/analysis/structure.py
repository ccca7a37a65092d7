"""Order and delay search over small ARX structures, like MATLAB's ``arxstruc``/``selstruc``.

Each ARX(na, nb, nk), ``A(q) y = B(q) q^-nk u + e`` with ``na`` poles, ``nb`` input taps and
``nk`` samples of input delay, is fitted by least squares on the estimation part and scored by

- ``loss``: the mean squared one-step prediction error on the *validation* part (the quantity
  ``arxstruc`` reports; (deg/s)^2),
- ``aic = N log V + 2 d`` and ``fpe = V (1 + d/N) / (1 - d/N)`` on the estimation part
  (``V`` its mean squared residual, ``d = na + nb`` parameters, ``N`` rows).

The controller's model stays the config's ARX(2,1,1) (:data:`CONFIG_STRUCTURE`): the search
informs and warns (a structure that predicts the validation data clearly better means the
config's structure undermodels the boom).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

CONFIG_STRUCTURE = (2, 1, 1)
"""(na, nb, nk) of the config's model (paper Eq 6)."""
BETTER_BY = 0.05
"""A structure "fits better" when its validation loss is this fraction below the config's."""


@dataclass(frozen=True)
class StructureScore:
    """One structure's scores (see the module doc)."""

    na: int
    nb: int
    nk: int
    loss: float
    aic: float
    fpe: float
    rows: int

    def as_dict(self) -> dict[str, Any]:
        return {
            "na": self.na,
            "nb": self.nb,
            "nk": self.nk,
            "validation_loss": self.loss,
            "aic": self.aic,
            "fpe": self.fpe,
            "rows": self.rows,
        }


def _rows(mask: BoolArray, depth: int) -> npt.NDArray[np.int64]:
    m = np.asarray(mask, dtype=bool)
    ok = m.copy()
    for d in range(1, depth + 1):
        ok[d:] &= m[:-d]
    ok[:depth] = False
    return np.asarray(np.nonzero(ok)[0], dtype=np.int64)


def _design(
    y: FloatArray, u: FloatArray, k: npt.NDArray[np.int64], na: int, nb: int, nk: int
) -> FloatArray:
    cols = [-y[k - i] for i in range(1, na + 1)] + [u[k - nk - j] for j in range(nb)]
    return np.column_stack(cols)


def score(
    y: FloatArray,
    u: FloatArray,
    est_mask: BoolArray,
    val_mask: BoolArray,
    na: int,
    nb: int,
    nk: int,
) -> StructureScore | None:
    """Scores of ARX(na, nb, nk), or None when a part has too few rows or the fit is
    singular."""
    depth = max(na, nk + nb - 1)
    ke, kv = _rows(est_mask, depth), _rows(val_mask, depth)
    d = na + nb
    if ke.size < 10 * d or kv.size < 10:
        return None
    phi = _design(y, u, ke, na, nb, nk)
    theta, _, rank, _ = np.linalg.lstsq(phi, y[ke], rcond=None)
    if rank < d:
        return None
    r = y[ke] - phi @ theta
    n = ke.size
    v = float(r @ r) / n
    rv = y[kv] - _design(y, u, kv, na, nb, nk) @ theta
    loss = float(rv @ rv) / kv.size
    aic = n * math.log(max(v, 1e-300)) + 2 * d
    fpe = v * (1 + d / n) / (1 - d / n)
    return StructureScore(na, nb, nk, loss, aic, fpe, n)


def search(
    y: FloatArray,
    u: FloatArray,
    est_mask: BoolArray,
    val_mask: BoolArray,
    na_range: range = range(1, 5),
    nb_range: range = range(1, 4),
    nk_range: range = range(1, 4),
) -> dict[str, Any]:
    """All structures of the ranges scored; the best by validation loss, by AIC and by FPE;
    and a warning when one fits clearly better than :data:`CONFIG_STRUCTURE`."""
    scores = [
        s
        for na in na_range
        for nb in nb_range
        for nk in nk_range
        if (s := score(y, u, est_mask, val_mask, na, nb, nk)) is not None
    ]
    if not scores:
        return {"status": "not_computed", "reason": "too few rows for the structure search"}
    by_loss = min(scores, key=lambda s: s.loss)
    by_aic = min(scores, key=lambda s: s.aic)
    by_fpe = min(scores, key=lambda s: s.fpe)
    cfg = next((s for s in scores if (s.na, s.nb, s.nk) == CONFIG_STRUCTURE), None)
    warning = None
    if cfg is not None and by_loss.loss < (1.0 - BETTER_BY) * cfg.loss:
        warning = (
            f"a higher order fits better: ARX({by_loss.na},{by_loss.nb},{by_loss.nk}) predicts "
            f"the validation data with {100 * (1 - by_loss.loss / cfg.loss):.0f} % less loss "
            f"than the config's ARX{CONFIG_STRUCTURE}: undermodelling (the embedding bound "
            "must cover it)"
        )
    return {
        "status": "ok",
        "structures": [s.as_dict() for s in scores],
        "best_by_validation_loss": by_loss.as_dict(),
        "best_by_aic": by_aic.as_dict(),
        "best_by_fpe": by_fpe.as_dict(),
        "config_structure": cfg.as_dict() if cfg is not None else None,
        "warning": warning,
    }


__all__ = ["CONFIG_STRUCTURE", "StructureScore", "score", "search"]
