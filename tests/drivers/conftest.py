"""Codecs built from the shipped DBC with the default node ids."""

from __future__ import annotations

from pathlib import Path

import pytest

from drivers.codecs import Codecs, build_codecs_from_db
from drivers.common import load_dbc

DBC = Path(__file__).resolve().parents[2] / "config" / "reclaimer.dbc"
NODES = {"gateway": 1, "encoder": 16, "loadcell": 32, "valve": 48, "plc": 64}


@pytest.fixture(scope="session")
def codecs() -> Codecs:
    """Default codecs (encoder at 2^18 counts per turn)."""
    return build_codecs_from_db(load_dbc(str(DBC)), NODES, 1 << 18)
