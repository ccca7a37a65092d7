"""Fixtures for the simulator tests: codecs from the shipped config, a pair of virtual buses."""

from __future__ import annotations

import uuid
from collections.abc import Iterator

import can
import pytest

from drivers.codecs import Codecs, build_codecs
from gateway.config import GatewayConfig


@pytest.fixture(scope="session")
def gateway_config() -> GatewayConfig:
    """The default configuration (the shipped DBC, default node ids)."""
    return GatewayConfig()


@pytest.fixture(scope="session")
def codecs(gateway_config: GatewayConfig) -> Codecs:
    """Codecs of the default configuration, as the gateway builds them."""
    return build_codecs(gateway_config)


@pytest.fixture
def bus_pair() -> Iterator[tuple[can.BusABC, can.BusABC]]:
    """(sim side, gateway side) virtual buses on a fresh channel; shut down afterwards.

    The sim side keeps the simulated timestamps it sets on its frames.
    """
    channel = f"sim-test-{uuid.uuid4().hex}"
    sim = can.Bus(
        interface="virtual",
        channel=channel,
        receive_own_messages=False,
        preserve_timestamps=True,
        ignore_config=True,
    )
    try:
        gw = can.Bus(
            interface="virtual",
            channel=channel,
            receive_own_messages=False,
            ignore_config=True,
            preserve_timestamps=True,
        )
        try:
            yield sim, gw
        finally:
            gw.shutdown()
    finally:
        sim.shutdown()
