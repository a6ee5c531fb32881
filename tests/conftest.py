"""Shared fixtures: small scenarios that run in well under a second."""

from __future__ import annotations

import os

import pytest
from hypothesis import Phase, settings

from broker_free_sim import scenario
from tests.support import SMALL, overrides

# Hypothesis (tests/test_properties.py): the same examples every run, bounded, no deadline on
# a loaded machine; HYPOTHESIS_PROFILE=thorough draws ten times as many, at random.
settings.register_profile("ci", derandomize=True, deadline=None, database=None, print_blob=True,
                          phases=(Phase.explicit, Phase.generate, Phase.shrink))  # no explain: minutes on a failure
settings.register_profile("thorough", deadline=None, max_examples=1000)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))


def pytest_configure(config):
    """An xdist worker's in-process runs take its share of the cores, as a sweep's runs do
    (experiments/dispatch.py threads_per_run): workers x threads beyond the cores spin at
    OpenMP's barriers. Tests of the threads set their own."""
    workers = os.environ.get("PYTEST_XDIST_WORKER_COUNT")
    if workers:
        from agents.team import use_threads
        from experiments.dispatch import threads_per_run
        use_threads(threads_per_run(int(workers)))


@pytest.fixture
def paper():
    return scenario.load(None)


@pytest.fixture
def small_paper():
    """The paper scenario, 2 s with a reduced swarm: quick closed-loop runs."""
    return scenario.load(None, overrides("--duration", "2", *SMALL))
