"""Fixtures: a started SITL on a free loopback port, and a pymavlink client connected to it."""

from __future__ import annotations

from collections.abc import Callable, Iterator

import pytest

from sitl import Sitl, SitlConfig
from tests.sitl.client import Client

FAST = {"speedup": 50.0, "gps_fix_delay_s": 0.5}
"""Test defaults: a high speed-up, a quick position fix."""


@pytest.fixture
def make_sitl() -> Iterator[Callable[..., tuple[Sitl, Client]]]:
    """``make_sitl(flavour=..., **config)`` → (running SITL on its own port, connected client); both closed after."""
    made: list[tuple[Sitl, Client]] = []

    def make(**overrides: object) -> tuple[Sitl, Client]:
        config = SitlConfig(**{**FAST, **overrides})  # type: ignore[arg-type]
        sim = Sitl(config)
        client = Client(sim.start())
        made.append((sim, client))
        return sim, client

    yield make
    for sim, client in made:
        client.close()
        sim.stop()
