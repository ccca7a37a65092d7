"""The production schema with the simulator composed in: ``GatewayConfig`` plus ``sim:``.

:mod:`gateway.config` is the production schema and knows nothing of the simulator. Wherever the
simulated reclaimer runs (``sim``, ``demo``, the co-simulation, tests and benchmarks) and
wherever a config file that carries a ``sim:`` section is read (``check-config`` and ``run``
validate the whole file, so that a typo in ``sim:`` never passes), the schema is
:class:`SimGatewayConfig`: every production section unchanged, the ``sim:`` section of
:class:`~gateway.sim.config.SimConfig`, and the rules that tie the two together.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Self

from pydantic import Field, model_validator

from gateway.config import GatewayConfig, load_config, parse_config
from gateway.sim.config import SimConfig


class SimGatewayConfig(GatewayConfig):
    """A whole config file with its simulated reclaimer (``sim:``)."""

    sim: SimConfig = Field(default_factory=SimConfig, description="simulated reclaimer")

    @model_validator(mode="after")
    def _sim_matches_plant(self) -> Self:
        counts, plant_counts = self.sim.encoder.counts_per_turn, self.plant.encoder_counts_per_turn
        if counts != plant_counts:
            raise ValueError(
                f"sim.encoder.counts_per_turn: {counts} differs from "
                f"plant.encoder_counts_per_turn ({plant_counts}): the simulated "
                "encoder would be decoded with the wrong resolution"
            )
        return self


def load_sim_config(path: str | Path | None = None) -> SimGatewayConfig:
    """:func:`gateway.config.load_config` with the simulator composed in."""
    return load_config(path, schema=SimGatewayConfig)


def parse_sim_config(data: Any, base_dir: Path | None = None) -> SimGatewayConfig:
    """:func:`gateway.config.parse_config` with the simulator composed in."""
    return parse_config(data, base_dir, schema=SimGatewayConfig)


__all__ = ["SimGatewayConfig", "load_sim_config", "parse_sim_config"]
