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
- `CPSOTeam`, the paper's controller: one compiled call per generation for every robot
  the team holds (agents/cpso.py team_generation, over the machine's cores), and no Python
  of any robot between two generations. Links between two robots of the team are held
  in the team's arrays when the link model is perfect (no fault, no recorded network:
  `DirectLinks`): a best published is in the receiver's table of plans at its next take,
  as the inbox would hand it over and counted as the inbox counts it. Every other link
  goes through the exchange, one message at a time.
- `StepsTeam`, any other distributed controller: each robot's control step a generator
  (agents/controller.py), driven round by round in time order (`run_steps`).

Either gives each robot the same bits: its arithmetic is its own, its draws are keyed by
what they serve (broker_free_sim/streams.py), and what it holds of its neighbours at each
round is what the link model decides. So a run is the same for any grouping of robots
into processes (tests/test_team.py, tests/test_distributed.py).
"""

from __future__ import annotations

import time
from typing import Callable, Protocol

import numba
import numpy as np
from numba import njit

from agents import cpso
from agents.controller import answered, create, implementation, run_steps
from broker_free_sim.codec import best_size_base, uint_size
from broker_free_sim.messages import LINK_COUNTS, Best, Control, State
from broker_free_sim.timing import Timing

NONE = -1  # no stamp, no sequence number: nothing newer handed over


class Exchange(Protocol):
    """What a runtime gives a team: its links to every receiver the team's in-memory links do not reach."""

    def publish(self, best: Best) -> None:
        """Send a best, just made, to its receivers."""

    def take(self, robot: int, stamp: tuple[int, int]) -> list[Best]:
        """robot's round `stamp` (its best just published): wait as the mode says; the
        neighbours' bests robot's inbox hands over."""

    def record(self, best: Best) -> None:
        """A robot's warm start or final best of a tick, for whoever watches the run (the
        in-process bus, which the recorder reads; the trace)."""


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
    import numba  # noqa: PLC0415
    n = numba.config.NUMBA_NUM_THREADS if n is None else max(1, min(int(n), numba.config.NUMBA_NUM_THREADS))
    numba.set_num_threads(n)
    return n


def link_counts(team: Team, robot: int, inbox_counts: dict) -> dict:
    """Telemetry's per-link counts of robot's tick, by neighbour in the scenario's order: its
    in-memory links' (the team's) and its inbox's (inbox.take_counts, by its own senders)."""
    neighbours = team.scenario.neighbours[robot]
    out = team.link_counts(robot)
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
    """The team of `robots` for the scenario's controller: CPSOTeam for CPSO, StepsTeam for
    any other. direct_links: hold the links between them in memory (default: where the
    links are perfect)."""
    from agents.cpso_agent import CPSOAgent  # noqa: PLC0415 -- the registry names controllers by string
    if direct_links is None:
        direct_links = perfect_links(scenario)
    if issubclass(implementation(scenario.controller), CPSOAgent):
        return CPSOTeam(scenario, robots, direct_links)
    return StepsTeam(scenario, robots)


def exchange_rounds(exchange: Exchange) -> Callable[[dict[int, Best]], dict]:
    """run_steps' exchange over an Exchange: publish every best of the round time, then take
    for each one answered."""
    def rounds(bests: dict[int, Best]) -> dict:
        for best in bests.values():
            exchange.publish(best)
            if best.generation == 0 or best.final:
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


# ---------------------------------------------------------------- CPSO, batched


@njit(cache=True)
def _offer(publishing, tick, rounds, robots, active, seq, sent, size_base, slot_sender, slot_receiver, offered,
           received, sent_bytes, received_bytes, pub_stamp, pub_seq):
    """The robots in `publishing` (a mask by team index) publish their round rounds[r] of
    `tick`: sequence numbers and counts advance, and each live receiver on an in-memory
    link is offered the best, counted as the inbox counts a delivered one (received,
    bytes on the wire as codec.wire_size, every one of them delivered)."""
    for r in range(publishing.shape[0]):
        if publishing[r]:
            seq[r] += 1
            sent[r] += 1
            pub_stamp[r, 0], pub_stamp[r, 1] = tick, rounds[r]
            pub_seq[r] = seq[r]
    for e in range(slot_sender.shape[0]):
        s = slot_sender[e]
        if s >= 0 and publishing[s] and active[slot_receiver[e]]:
            offered[e] = True
            received[e] += 1
            size = size_base + uint_size(robots[s]) + uint_size(tick) + uint_size(rounds[s]) + uint_size(seq[s])
            sent_bytes[e] += size
            received_bytes[e] += size


@njit(cache=True)
def _deliver(taking, tick, slot_sender, slot_receiver, offered, taken, pub_pose, pub_plan, pub_stamp, pub_seq,
             nb_poses, nb_plans, nb_shifts, nb_stamp, shift_of_age, missed, handed):
    """The takes on the in-memory links of the receivers in `taking` (a mask), at their
    round of `tick`: a slot whose sender has been offered something newer than the slot
    last took hands it over, into the receiver's table of plans, aged to the tick; any
    other counts a miss. handed (E, 3): the (tick, round, seq) handed over per slot, NONE
    for nothing."""
    for e in range(slot_sender.shape[0]):
        s, r = slot_sender[e], slot_receiver[e]
        if s < 0 or not taking[r]:
            continue
        st, sr = pub_stamp[s, 0], pub_stamp[s, 1]
        if offered[e] and (st > taken[e, 0] or (st == taken[e, 0] and sr > taken[e, 1])):
            taken[e, 0], taken[e, 1] = st, sr
            offered[e] = False
            nb_stamp[e, 0], nb_stamp[e, 1] = st, sr
            nb_poses[e] = pub_pose[s]
            nb_plans[e] = pub_plan[s]
            age = tick - st
            nb_shifts[e] = shift_of_age[age] if age < shift_of_age.shape[0] else -1
            handed[e, 0], handed[e, 1], handed[e, 2] = st, sr, pub_seq[s]
        else:
            missed[e] += 1
            handed[e, 0], handed[e, 1], handed[e, 2] = NONE, NONE, NONE


@njit(cache=True)
def _gbests_into(publishing, pbest, best, pbest_cost, pub_plan, pub_cost):
    """Each publishing swarm's global best, plan and cost, as its published best."""
    for r in range(publishing.shape[0]):
        if publishing[r]:
            for i in range(pbest.shape[1]):
                pub_plan[r, i] = pbest[r, i, best[r]]
            pub_cost[r] = pbest_cost[r, best[r]]


class DirectLinks:
    """The team's in-memory links (see the module docstring). Per slot of its table of
    plans held (StepArrays) whose sender is in the team (sender: its team index, -1 for
    a slot heard through the exchange): whether something was offered since the last
    take, the stamp last taken, the inbox's counts and what the last take handed over.
    Per robot: its newest published best."""

    def __init__(self, arrays, team_index: dict[int, int], enabled: bool):
        m, e, d = len(arrays.robots), len(arrays.senders), arrays.nb_plans.shape[1]
        self.sender = np.array([team_index.get(int(i), -1) if enabled else -1 for i in arrays.senders], np.int64)
        self.receiver = np.repeat(np.arange(m, dtype=np.int64), np.diff(arrays.nb_ptr))
        self.offered = np.zeros(e, np.bool_)
        self.taken = np.full((e, 2), NONE, np.int64)
        self.counts = {name: np.zeros(e, np.int64) for name in LINK_COUNTS}
        self.handed = np.full((e, 3), NONE, np.int64)
        self.pub_pose, self.pub_plan, self.pub_cost = np.zeros((m, 3)), np.zeros((m, d)), np.zeros(m)
        self.pub_stamp = np.full((m, 2), NONE, np.int64)
        self.pub_seq = np.zeros(m, np.int64)

    def forget(self, slots: slice) -> None:
        """The receiver of these slots is a new agent: it heard nothing before."""
        self.offered[slots] = False
        self.taken[slots] = NONE

    def take_counts(self, slots: slice) -> dict:
        """The counts of these slots since the last call, and zero them."""
        out = {name: c[slots].copy() for name, c in self.counts.items()}
        for c in self.counts.values():
            c[slots] = 0
        return out


class CPSOTeam(Team):
    """CPSO's robots of a process, one compiled call per generation for all of them (see
    the module docstring). Each robot's work before and after its rounds (its state, its
    sensing, its warm start and swarm, its Control) is its CPSOAgent's
    (agents/cpso_agent.py), on its rows of the team's arrays."""

    def __init__(self, scenario, robots, direct_links: bool):
        super().__init__(scenario, robots, direct_links)
        from agents.cpso_agent import CPSOAgent  # noqa: PLC0415
        self.cls = CPSOAgent
        self.arrays = CPSOAgent.Arrays(scenario, self.robots)
        self.controllers = [CPSOAgent(scenario, j, self.arrays, r) for r, j in enumerate(self.robots)]
        self.links = DirectLinks(self.arrays, self.index, direct_links)
        self.any_direct = bool((self.links.sender >= 0).any())
        of_age = self.controllers[0].shift_of_age if self.controllers else (lambda age: -1)
        self.shift_of_age = np.array([of_age(a) for a in range(scenario.ticks + 1) if of_age(a) >= 0], np.int64)
        self.size_base = best_size_base(self.arrays.nb_plans.shape[1])
        self.heard_outside = np.array([bool(self.listeners(j)) for j in self.robots], np.bool_)
        self.hears_outside = np.array([bool(self.exchanged(j)) for j in self.robots], np.bool_)
        self.last_of = np.array([c.rounds for c in self.controllers], np.int64)
        self.exchanged_slot = self.links.sender < 0  # the slots heard through the exchange

    def restart(self, robot: int) -> None:
        super().restart(robot)
        r = self.index[robot]
        self.controllers[r] = self.cls(self.scenario, robot, self.arrays, r)
        self.links.forget(self.arrays.slots(r))

    def link_counts(self, robot: int) -> dict:
        return self.links.take_counts(self.arrays.slots(self.index[robot]))

    # -- one control step of every active robot ---------------------------------------
    def step(self, states, exchange, stop=None):
        a, links = self.arrays, self.links
        live = np.array([r for r in np.flatnonzero(self.active) if self.robots[r] in states], np.int64)
        if not len(live):
            return {}
        ctrls = self.controllers
        tick = states[self.robots[live[0]]].tick
        for r in live:
            c = ctrls[r]
            c.open_step(states[self.robots[r]])
            links.pub_pose[r], links.pub_plan[r], links.pub_cost[r] = c._sent_pose, c._warm, np.nan
        a.gather_sensed(ctrls)
        inputs = a.inputs(ctrls[live[0]], tick)
        self._exchange(tick, live, np.zeros(len(live), np.int64), np.zeros(len(live), np.bool_), exchange,
                       from_swarms=False)
        for r in live:  # each swarm seeded from its warm start and the neighbours' warm starts just in
            c = ctrls[r]
            t0 = time.perf_counter()
            c.begin(tick, c._warm)
            c.compute_s += time.perf_counter() - t0
        last = self.last_of[live]
        if self.timing.lockstep and (last == last[0]).all():
            finals = self._lockstep_rounds(tick, live, int(last[0]), inputs, exchange, stop)
        else:
            finals = self._timed_rounds(tick, live, inputs, exchange)
        controls = {}
        for r, g in finals.items():
            c = ctrls[r]
            t0 = time.perf_counter()
            controls[self.robots[r]] = c.close_step(a.gbest(r), a.gbest_cost(r), a.costs[r, :g].copy(),
                                                    a.spreads[r, :g].copy())
            c.compute_s += time.perf_counter() - t0
        return controls

    def _generation(self, which: np.ndarray, g: int, inputs) -> None:
        """One compiled call: generation g of each robot in `which` (team indices), moving
        those for which it is not their last. Each robot is charged its share of the call's time."""
        t0 = time.perf_counter()
        n = len(which)
        kernel = cpso.team_generation if n > 1 and numba.get_num_threads() > 1 else cpso.robot_generations
        kernel(which, np.full(n, g, np.int64), np.full(n, self.arrays.inertia[g - 1]), g < self.last_of[which],
               *inputs)
        share = (time.perf_counter() - t0) / n
        for r in which:
            self.controllers[r].compute_s += share

    def _lockstep_rounds(self, tick: int, live, last: int, inputs, exchange, stop) -> dict[int, int]:
        """Every live robot at one pace: each generation one call, every K-th and the last
        exchanged (or the one after which an anytime stop falls: the last for all)."""
        every = self.scenario.swarm.exchange_every
        g = 0
        while True:
            nxt = min((g // every + 1) * every, last)
            stopped = False
            for gg in range(g + 1, nxt + 1):
                self._generation(live, gg, inputs)
                if gg < last and stop is not None and stop():
                    nxt, stopped = gg, True
                    break
            g = nxt
            final = g == last or stopped
            self._exchange(tick, live, np.full(len(live), g, np.int64), np.full(len(live), final), exchange)
            if final:
                return {int(r): g for r in live}

    def _timed_rounds(self, tick: int, live, inputs, exchange) -> dict[int, int]:
        """Robots at their own paces (sync mode): the exchange rounds that fall at one
        simulated time exchanged together; before it, each of those robots' generations,
        each generation one call for the robots that run it."""
        timing, every = self.timing, self.scenario.swarm.exchange_every
        done = {int(r): 0 for r in live}
        finals: dict[int, int] = {}
        while done:
            nxt = {r: min((g // every + 1) * every, int(self.last_of[r])) for r, g in done.items()}
            at = {r: timing.round_time(self.robots[r], tick, n) for r, n in nxt.items()}
            now = min(at.values())
            due = np.array(sorted(r for r in done if at[r] == now), np.int64)
            for g in range(min(done[r] for r in due) + 1, max(nxt[r] for r in due) + 1):
                which = np.array([r for r in due if done[r] < g <= nxt[r]], np.int64)
                if len(which):
                    self._generation(which, g, inputs)
            rounds = np.array([nxt[r] for r in due], np.int64)
            last = rounds == self.last_of[due]
            self._exchange(tick, due, rounds, last, exchange)
            for r, g, final in zip(due.tolist(), rounds.tolist(), last.tolist()):
                if final:
                    finals[r] = g
                    del done[r]
                else:
                    done[r] = g
        return finals

    def _exchange(self, tick: int, due: np.ndarray, rounds: np.ndarray, finals: np.ndarray, exchange,
                  from_swarms: bool = True) -> None:
        """One round time: robot due[t] publishes its best of round rounds[t] (its swarm's
        global best; round 0's warm start is set already), final if finals[t]; then every one
        whose best is answered (not final) takes its neighbours' bests."""
        a, links, m = self.arrays, self.links, len(self.robots)
        publishing = np.zeros(m, np.bool_)
        publishing[due] = True
        round_of = np.zeros(m, np.int64)
        round_of[due] = rounds
        if from_swarms:
            _gbests_into(publishing, a.pbest, a.best, a.pbest_cost, links.pub_plan, links.pub_cost)
        c = links.counts
        _offer(publishing, tick, round_of, a.robots, self.active, a.seq, a.sent, self.size_base, links.sender,
               links.receiver, links.offered, c["received"], c["bytes"], c["bytes_received"], links.pub_stamp,
               links.pub_seq)
        for t, r in enumerate(due.tolist()):
            g, final = int(rounds[t]), bool(finals[t])
            if not (g == 0 or final or self.heard_outside[r]):
                continue
            best = Best(self.robots[r], tick, g, links.pub_pose[r].copy(), links.pub_plan[r].copy(),
                        float(links.pub_cost[r]), final, int(a.seq[r]))
            if self.heard_outside[r]:
                exchange.publish(best)
            if g == 0 or final:
                exchange.record(best)
        taking = publishing.copy()
        taking[due[finals]] = False
        if self.any_direct:
            _deliver(taking, tick, links.sender, links.receiver, links.offered, links.taken, links.pub_pose,
                     links.pub_plan, links.pub_stamp, links.pub_seq, a.nb_poses, a.nb_plans, a.nb_shifts, a.nb_stamp,
                     self.shift_of_age, c["missed"], links.handed)
        handed = links.handed
        for r in np.flatnonzero(taking & self.hears_outside).tolist():
            ctrl = self.controllers[r]
            got = exchange.take(self.robots[r], (tick, int(round_of[r])))
            ctrl.receive(got)
            if self.trace is not None:
                s = a.slots(r)
                handed[s][self.exchanged_slot[s]] = NONE
                for msg in got:
                    k = s.start + ctrl.nb_index[msg.robot]
                    if (msg.tick, msg.generation) > (handed[k, 0], handed[k, 1]):
                        handed[k] = msg.tick, msg.generation, msg.seq
        if self.trace is not None:
            self.trace.rounds(due, rounds, finals, links.pub_pose, links.pub_plan, links.pub_cost, handed, taking)
