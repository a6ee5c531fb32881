"""The robots one process holds, and how one control step of all of them is driven.

A process runs a team: the in-process runtime every robot, an agent process the K robots
of its group (`--agents-per-process K`, one by default). Every runtime drives its team the
same way, `Team.step(states, exchange)`: each robot's rounds, and at each exchange round
its best out through the exchange and its neighbours' bests back, until each returns its
Control. The exchange is the runtime's (in memory, or Zenoh) and puts the link model on
every message (broker_free_sim/inbox.py): `publish(best)` sends a best to the receivers
that hear it through the exchange, `take(robot, stamp)` waits as the mode says and hands
over what robot's inbox holds.

Two teams:
- `CPSOTeam` (agents/cpso_team.py), the paper's controller in a process of several robots:
  one compiled call per generation for every robot it holds, over the machine's cores, no
  Python of any robot between two generations, and the links between its robots held in
  memory where the link model is perfect.
- `StepsTeam`, a robot alone or any other distributed controller: each robot's control
  step a generator (agents/controller.py), driven round by round in time order
  (`run_steps`), every link through the exchange.

Either gives each robot the same bits: its arithmetic is its own, its draws are keyed by
what they serve (broker_free_sim/streams.py), and what it holds of its neighbours at each
round is what the link model decides. So a run is the same for any grouping of robots
into processes (tests/test_team.py, tests/test_distributed.py).
"""

from __future__ import annotations

from typing import Callable, Protocol

import numpy as np

from agents.controller import answered, create, implementation, run_steps
from broker_free_sim.messages import LINK_COUNTS, Best, Control, State
from broker_free_sim.timing import Timing


class Exchange(Protocol):
    """What a runtime gives a team: its links to every receiver the team's in-memory links do not reach."""

    def publish(self, best: Best) -> None:
        """Send a best, just made, to its receivers."""

    def take(self, robot: int, stamp: tuple[int, int]) -> list[Best]:
        """robot's round `stamp` (its best just published): wait as the mode says; the
        neighbours' bests robot's inbox hands over."""

    def record(self, best: Best) -> None:
        """A robot's warm start or final best of a tick, for whoever watches the run (the
        in-process bus, which the recorder reads). An exchange's `records` (default True)
        says whether anyone does: if not, the team makes no message for it."""


class Team:
    """The robots a process holds (see the module docstring), by robot id; `active`: which
    take part (a killed agent does not, until it is restarted)."""

    def __init__(self, scenario, robots, direct_links: bool):
        self.scenario = scenario
        self.robots = [int(j) for j in robots]
        self.index = {j: r for r, j in enumerate(self.robots)}
        self.active = np.ones(len(self.robots), np.bool_)
        self.timing = Timing(scenario)
        self.direct_links = direct_links
        self.trace = None  # a TeamTrace (runtime/trace.py), when the runtime traces the rounds

    def in_memory(self, sender: int) -> bool:
        """Whether the team's robots hear `sender` through its in-memory links, not the exchange."""
        return self.direct_links and sender in self.index

    def exchanged(self, robot: int) -> tuple[int, ...]:
        """robot's neighbours it hears through the exchange: the senders of its inbox."""
        return tuple(i for i in self.scenario.neighbours[robot] if not self.in_memory(i))

    def listeners(self, robot: int) -> tuple[int, ...]:
        """The robots that hear robot's bests through the exchange."""
        return tuple(i for i, nb in enumerate(self.scenario.neighbours)
                     if robot in nb and not (self.in_memory(robot) and i in self.index))

    def controller(self, robot: int):
        return self.controllers[self.index[robot]]

    def step(self, states: dict[int, State], exchange: Exchange, stop: Callable[[], bool] | None = None
             ) -> dict[int, Control]:
        """One control step of every active robot that has a state (by robot id); stop(): an
        anytime stop (realtime mode), asked after each round."""
        raise NotImplementedError

    def link_counts(self, robot: int) -> dict:
        """robot's in-memory links' counts since the last call, by neighbour (zeros: none)."""
        n = len(self.scenario.neighbours[robot])
        return {name: np.zeros(n, np.int64) for name in LINK_COUNTS}

    def kill(self, robot: int) -> None:
        """robot's agent stops taking part (its process is gone)."""
        self.active[self.index[robot]] = False

    def restart(self, robot: int) -> None:
        """robot comes back as a new agent: a cold swarm, nothing heard, sequence numbers from 1."""
        self.active[self.index[robot]] = True


def use_threads(n: int | None) -> int:
    """Run a team's generations on n threads of this process (numba's; None: every core
    numba sees). A process that shares the machine with other agent processes takes its
    share of the cores: threads that wait on each other's cores only slow them down. The
    threads change no result: each robot's generation is its own arithmetic."""
    import numba  # noqa: PLC0415 -- the teams of other controllers need none of it
    n = numba.config.NUMBA_NUM_THREADS if n is None else max(1, min(int(n), numba.config.NUMBA_NUM_THREADS))
    numba.set_num_threads(n)
    return n


def link_counts(team: Team, robot: int, inbox_counts: dict) -> dict:
    """Telemetry's per-link counts of robot's tick, by neighbour in the scenario's order: its
    in-memory links' (the team's) and its inbox's (inbox.take_counts, by its own senders)."""
    neighbours = team.scenario.neighbours[robot]
    out = team.link_counts(robot)
    if not len(inbox_counts["neighbours"]):  # every link in memory
        return {"neighbours": np.asarray(neighbours, np.int64), **out}
    at = [neighbours.index(int(i)) for i in inbox_counts["neighbours"]]
    for name, counts in out.items():
        counts[at] += inbox_counts[name]
    return {"neighbours": np.asarray(neighbours, np.int64), **out}


def perfect_links(scenario) -> bool:
    """No fault on any link and no recorded network: a best arrives as it is sent, so a
    team may hold the links between its robots in memory."""
    net = scenario.network
    return net.faults.is_null and not net.link_trace


def make_team(scenario, robots, direct_links: bool | None = None) -> Team:
    """The team of `robots` for the scenario's controller: CPSOTeam for CPSO robots of a
    process that holds several, StepsTeam for one alone or any other controller (the two
    give the same bits: tests/test_team.py). direct_links: hold the links between them in
    memory (default: where the links are perfect)."""
    from agents.cpso_agent import CPSOAgent  # noqa: PLC0415 -- the registry names controllers by string
    from agents.cpso_team import CPSOTeam  # noqa: PLC0415 -- it builds on this module's Team
    if direct_links is None:
        direct_links = perfect_links(scenario)
    robots = list(robots)
    if issubclass(implementation(scenario.controller), CPSOAgent) and len(robots) > 1:
        return CPSOTeam(scenario, robots, direct_links)
    return StepsTeam(scenario, robots)  # a robot alone: its generator's rounds cost the least Python


class _Unheard:
    """An exchange that carries nothing: a warm-up's (load_team_kernels)."""

    records = False

    def publish(self, best: Best) -> None:
        pass

    def take(self, robot: int, stamp) -> list:
        return []

    def record(self, best: Best) -> None:
        pass


def load_team_kernels(scenario) -> None:
    """Load (or compile) the batched kernels of a CPSO team (agents/cpso_team.py) before a
    process of several robots joins a run: its first step would otherwise compile them for
    seconds, past the plant's control timeout (a fallback, where the in-process run has
    none). A two-robot team of a tiny swarm, its links in memory and through the exchange,
    on one thread and on every core. It runs parallel kernels, so never in the launcher's
    fork server (OpenMP does not survive a fork); a kernel's machine code depends on its
    arguments' types, not on the scenario's sizes."""
    import numba  # noqa: PLC0415

    from agents.cpso_agent import CPSOAgent  # noqa: PLC0415
    from broker_free_sim import scenario as scenario_module  # noqa: PLC0415
    if not issubclass(implementation(scenario.controller), CPSOAgent):
        return  # its team runs each robot's own steps: the lone controller's kernels
    tiny = scenario_module.load(None, {"robots.count": 2, "controller": scenario.controller, "swarm.particles": 4,
                                       "swarm.generations": 2})
    before = numba.get_num_threads()
    try:
        for threads in sorted({1, numba.config.NUMBA_NUM_THREADS}):
            use_threads(threads)
            for direct in (True, False):
                team = make_team(tiny, [0, 1], direct_links=direct)
                team.step({j: State(j, 0, 0.0, np.asarray(tiny.initial_poses[j], float)) for j in (0, 1)}, _Unheard())
    finally:
        numba.set_num_threads(before)


def exchange_rounds(exchange: Exchange) -> Callable[[dict[int, Best]], dict]:
    """run_steps' exchange over an Exchange: publish every best of the round time, then take
    for each one answered."""
    def rounds(bests: dict[int, Best]) -> dict:
        records = getattr(exchange, "records", True)
        for best in bests.values():
            exchange.publish(best)
            if records and (best.generation == 0 or best.final):
                exchange.record(best)
        return {j: exchange.take(j, (best.tick, best.generation)) if answered(best) else None
                for j, best in bests.items()}
    return rounds


# ---------------------------------------------------------------- any controller


class StepsTeam(Team):
    """Any distributed controller: its robots' control steps as generators, driven in time
    order by run_steps; every link through the exchange."""

    def __init__(self, scenario, robots):
        super().__init__(scenario, robots, direct_links=False)
        self.controllers = [create(scenario, j) for j in self.robots]

    def step(self, states, exchange, stop=None):
        steps = {j: c.control_step(states[j], stop) for j, c in zip(self.robots, self.controllers)
                 if self.active[self.index[j]] and j in states}
        when = None if self.timing.lockstep else (lambda b: self.timing.round_time(b.robot, b.tick, b.generation))
        rounds = exchange_rounds(exchange)
        if self.trace is not None:
            rounds = self.trace.traced(rounds)
        return run_steps(steps, rounds, when)

    def restart(self, robot: int) -> None:
        super().restart(robot)
        self.controllers[self.index[robot]] = create(self.scenario, robot)
