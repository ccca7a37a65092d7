"""Laguerre bases (Eq 29): the printed one and the one without its delay; the paper's g(k)."""

from __future__ import annotations

import numpy as np

from gateway.analysis import laguerre

NUM = np.array([0.0, 0.1429])
DEN = np.array([1.0, -0.2592, 0.2166])


def test_paper_g_comes_from_the_undelayed_basis() -> None:
    xi = laguerre.dominant_pole_xi(-0.2592, 0.2166)
    assert abs(xi - laguerre.PAPER_XI) < 0.001  # real part of Eq 28's pole
    g = laguerre.project(NUM, DEN, laguerre.PAPER_XI, 5, "undelayed")
    assert np.max(np.abs(g - np.array(laguerre.PAPER_G))) < 0.005
    printed = laguerre.project(NUM, DEN, laguerre.PAPER_XI, 5, "printed")
    assert abs(printed[0] - laguerre.PAPER_G[0]) > 0.1  # Eq 29 as printed does not give them


def test_printed_is_undelayed_times_z_inverse() -> None:
    w = np.linspace(0.01, 40.0, 50)
    a = laguerre.frequency_response(0.3, 4, w, 15.0, "printed")
    b = laguerre.frequency_response(0.3, 4, w, 15.0, "undelayed")
    assert np.allclose(a, b * np.exp(-1j * w / 15.0)[:, None])
    ir_p = laguerre.impulse_responses(0.3, 4, 100, "printed")
    ir_u = laguerre.impulse_responses(0.3, 4, 100, "undelayed")
    assert np.allclose(ir_p[:, 1:], ir_u[:, :-1]) and np.allclose(ir_p[:, 0], 0.0)


def test_bases_are_orthonormal_and_converge() -> None:
    for basis in laguerre.BASES:
        ir = laguerre.impulse_responses(0.5, 6, 400, basis)
        assert np.allclose(ir @ ir.T, np.eye(6), atol=1e-9)
        e5 = laguerre.truncation_error(NUM, DEN, 0.13, 5, basis)
        e10 = laguerre.truncation_error(NUM, DEN, 0.13, 10, basis)
        assert e10 < e5
