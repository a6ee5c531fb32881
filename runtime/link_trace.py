"""`--link-trace RUN_DIR`: the staleness a recorded run's network had, per link, as the sync
exchange's receive rule (broker_free_sim/staleness.py), so that any seed or controller
meets that same network, equal in both runtimes.

Times: the recorded run's rounds (its stamps: tick k, round r of R a tick) are placed on
the new run's simulated schedule, r spread over the span robot j's own rounds take in
the new run: k dt + r (R' T_j) / R, with R' its rounds a tick and T_j its time a round
(timing.Timing). With the same controller and settings that is the new run's own round
(k, r); another controller's rounds meet the recorded ones at the same point of the
tick. The age of the plan robot j held from i at its round is the time between that
round and i's round that sent it, both placed so.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import numpy as np

from broker_free_sim.staleness import NEVER, RecordedStaleness
from broker_free_sim.timing import Timing
from runtime.replay import load_run
from runtime.trace import TraceError
from runtime.trace_stats import link_series


@lru_cache(maxsize=4)
def load(run_dir: str):
    """The recorded run's scenario and, per link, the stamps of its receiver's rounds and of
    the plan it held then (tick, round arrays; held -1: none); TraceError if unreadable."""
    recorded, trace = load_run(Path(run_dir))
    per_round = recorded.rounds + 1
    links = {}
    for link, s in link_series(trace, recorded.rounds).items():
        newest = s["at"] - s["age_rounds"]  # the held plan's stamp, where one was held
        links[link] = (s["at"] // per_round, s["at"] % per_round, newest // per_round, newest % per_round, s["held"])
    return recorded, links


def staleness_for(scenario) -> RecordedStaleness | None:
    """The scenario's recorded network (network.link_trace) on its own schedule, checked
    against its links; None without one."""
    run_dir = scenario.network.link_trace
    if not run_dir:
        return None
    recorded, stamps = load(str(run_dir))
    timing = Timing(scenario)
    rounds_recorded = recorded.rounds

    def place(robot, tick, rnd):  # ns on the new run's schedule
        per = timing.rounds[robot] * timing.round_ns[robot] / rounds_recorded
        return tick * timing.tick_ns + np.round(rnd * per).astype(np.int64)

    links = {}
    for j, nb in enumerate(scenario.neighbours):
        for i in nb:
            if (i, j) not in stamps:
                raise TraceError(f"--link-trace {run_dir}: link {i}->{j} of this run is not in the recorded run "
                                 f"({recorded.robots} robots, graph {recorded.graph_name}), which has "
                                 f"{', '.join(f'{a}->{b}' for a, b in sorted(stamps)) or 'no links'}")
            tick, rnd, held_tick, held_round, held = stamps[(i, j)]
            at = place(j, tick, rnd)
            age = np.full(at.shape, NEVER, np.int64)
            age[held] = at[held] - place(i, held_tick[held], held_round[held])
            links[(i, j)] = (at, age)
    return RecordedStaleness(links, str(run_dir))
