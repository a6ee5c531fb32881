"""Shared fixtures: small scenarios that run in well under a second."""

from __future__ import annotations

import pytest

from broker_free_sim import scenario


@pytest.fixture
def paper():
    return scenario.load(None)


@pytest.fixture
def small_paper():
    """The paper scenario, 2 s with a reduced swarm: quick closed-loop runs."""
    return scenario.load(None, {"duration": 2.0, "swarm.particles": 30, "swarm.generations": 20})
