"""An agent process: the agents of one robot (the default) or of a group of them
(`--agents-per-process K`, runtime/groups.py) as one OS process. It subscribes to its
robots' states and to the bests of their neighbours held by other processes, runs one
control step of all its robots (agents/team.py), and publishes their bests (to the
neighbours outside the process), controls and telemetry.

One round of the exchange: publish the round's bests, wait for what the mode says must be
in, hand each robot what has arrived. Each mode is an exchange of its own, with its own
clock and its own wait (`SyncExchange`, `RealtimeExchange`, `AsyncExchange`):
- sync: time is simulated (broker_free_sim/timing.py). A robot's take waits only for the
  neighbours' bests that may have arrived by its round's simulated time (`Inbox.due`):
  with a link delay of L generations it runs up to L generations ahead of them.
- realtime: a take waits for each neighbour's particle of the same generation, until the
  tick's compute budget is spent; delays are wall time.
- async: it never waits and takes what has arrived (wall time).
Every wait is bounded by `exchange_timeout`; a neighbour that is gone is not waited for,
nor, for the rest of the tick, one whose wait timed out.

A process of several robots holds the links between them in memory when the links are
perfect (agents/team.py DirectLinks); otherwise their bests go from one robot's inbox to
the other's here, under the same link model as the bests that come over Zenoh. Its
robots' scheduled kills and restarts it carries out itself, between two ticks (the
others go on): a killed robot's tokens go, a restarted one comes back as a new agent at
the tick the schedule says, as in-process. A neighbour held by such a process is up or
down by the schedule (broker_free_sim/faults.py FailureSchedule.down_at) while its
process is up, so every process waits for it alike and the run is the same as in-process.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

from agents.team import link_counts, make_team
from broker_free_sim.codec import wire_size
from broker_free_sim.faults import FailureSchedule, link_model
from broker_free_sim.inbox import Inbox
from broker_free_sim.messages import Best, State, Telemetry
from broker_free_sim.timing import Timing
from runtime import liveliness
from runtime.groups import groups_of, role_of
from runtime.memory import own_share_mb, peak_rss_mb
from runtime.node import MAX_WAIT_S, Liveliness, Message, Node
from runtime.link_trace import staleness_for
from runtime.trace import TeamTrace


class Exchange:
    """One mode's exchange: its clock, what a round waits for, and the tick's end. The agent
    process calls `begin_tick`, `sent_at` for each best that comes in, `take` at each of
    a robot's rounds and `await_finals` after the controls."""

    wall_clock = True  # the inbox's times are monotonic ns (a delayed best arrives on the clock)

    def __init__(self, proc: "AgentProcess"):
        self.proc = proc

    def begin_tick(self):
        """A new tick: its anytime stop (a callable), or None."""
        return None

    def sent_at(self, best: Best) -> int:
        """When a best that comes off the transport now was sent, on the inbox's clock."""
        return time.monotonic_ns()

    def take(self, robot: int, stamp) -> list[Best]:
        """robot's round `stamp` (its best just published): wait as the mode says; the bests handed over."""
        raise NotImplementedError

    def await_finals(self, tick: int, robots) -> None:
        """Let the neighbours' final bests of the tick come in before reporting it for
        `robots` (those that ran it), so that every message is counted in the telemetry of
        its own tick (as in-process). They were sent with the neighbours' controls: a round
        trip at most, bounded anyway."""
        proc, ran = self.proc, set(robots)

        def ran_it(i: int) -> bool:  # a neighbour here ran the tick if it has a control of it
            return i in ran if i in proc.here else proc.running(i)
        for j in robots:
            proc.wait(lambda: proc.inbox[j].finals_pending(tick, ran_it), tick, j)


class SyncExchange(Exchange):
    """Simulated time: wait for the bests that may have arrived by the round's time."""

    wall_clock = False

    def sent_at(self, best: Best) -> int:
        return self.proc.timing.round_time(best.robot, best.tick, best.generation)

    def take(self, robot, stamp) -> list[Best]:
        proc, (tick, rnd) = self.proc, stamp
        now = proc.timing.round_time(robot, tick, rnd)
        inbox = proc.inbox[robot]
        proc.wait(lambda: inbox.due(tick, now, proc.live), tick, robot)
        return inbox.take(stamp, now)


class RealtimeExchange(Exchange):
    """Wall time, lockstep: wait for each neighbour's best of the same round, within the
    tick's compute budget; the rounds stop when the budget is spent (anytime)."""

    def __init__(self, proc: "AgentProcess"):
        super().__init__(proc)
        self.budget = proc.node.scenario.network.budget(proc.node.scenario.dt)
        self.deadline = math.inf  # the end of this tick's compute budget

    def begin_tick(self):
        self.deadline = time.monotonic() + self.budget
        return lambda: time.monotonic() >= self.deadline

    def take(self, robot, stamp) -> list[Best]:
        proc, inbox = self.proc, self.proc.inbox[robot]
        proc.wait(lambda: inbox.waiting_for(stamp, proc.live), stamp[0], robot, self.deadline)
        return inbox.take(stamp, time.monotonic_ns())


class AsyncExchange(Exchange):
    """Wall time, no waits: take whatever has arrived."""

    def take(self, robot, stamp) -> list[Best]:
        proc = self.proc
        proc.node.take_queued(proc.take_in)
        return proc.inbox[robot].take(stamp, time.monotonic_ns())

    def await_finals(self, tick: int, robots) -> None:
        """Nothing is waited for: the neighbours' finals count in whichever tick they come."""


EXCHANGES = {"sync": SyncExchange, "realtime": RealtimeExchange, "async": AsyncExchange}


class AgentProcess:
    def __init__(self, node: Node, robots, plant_timeout: float = 30.0, trace_to: Path | None = None):
        """robots: the robots this process holds; plant_timeout: how long a plant lost
        mid-run is waited for before the process ends; trace_to: the run's folder, where
        the rounds' decisions go (runtime/trace.py; None: no trace)."""
        sc = self.scenario = node.scenario
        self.node, self.robots = node, tuple(robots)
        self.plant_timeout = plant_timeout
        self.team = make_team(sc, self.robots)
        self.timing = Timing(sc)
        self.failures = FailureSchedule(sc.network)
        groups = groups_of(sc)
        self.holder = {j: g for g in groups for j in g}  # every robot's process's robots
        self.grouped = len(self.robots) > 1  # carries out its robots' failures itself
        self.here = set(self.robots)
        self.inbox = {j: self.new_inbox(j, 0) for j in self.robots}
        self.hear = {}  # sender -> the robots here that hear it through their inboxes
        for j in self.robots:
            for i in self.team.exchanged(j):
                self.hear.setdefault(i, []).append(j)
        self.out = {j: any(i not in self.here for i in self.team.listeners(j)) for j in self.robots}
        # each neighbour held elsewhere: how to tell it is up (its process's token, or its own)
        self.up_token, self.ready_token = {}, {}
        for i in {i for j in self.robots for i in sc.neighbours[j]} - self.here:
            g = self.holder[i]
            self.up_token[i] = liveliness.agent(i) if len(g) == 1 else liveliness.process(role_of(g))
            self.ready_token[i] = liveliness.agent_ready(i) if len(g) == 1 else liveliness.ready(role_of(g))
        self.mode_exchange = EXCHANGES[sc.network.mode](self)
        self.timeout = sc.network.exchange_timeout
        self.states: dict[int, State] = {}
        self.tick = -1  # the tick being run
        self.wait_s = dict.fromkeys(self.robots, 0.0)
        self.rejected_before = 0
        self.trace_to = trace_to
        if trace_to is not None:
            self.team.trace = TeamTrace(self.team, trace_to, sc, node.run_id)

    def new_inbox(self, robot: int, since_tick: int) -> Inbox:
        sc = self.scenario
        return Inbox(robot, self.team.exchanged(robot), self.timing, link_model(sc.network.faults, sc.seed),
                     staleness_for(sc), since_tick)

    def live_robots(self) -> list[int]:
        return [j for j in self.robots if self.team.active[self.team.index[j]]]

    # -- what comes in ------------------------------------------------------------------
    def take_in(self, ev) -> None:
        """An inbound event: a neighbour's best goes to the inboxes of the robots here that
        hear it (sent at its round's simulated time in sync mode, now otherwise), the newest
        state of each robot is kept, a neighbour that is gone will start afresh if it comes
        back."""
        if isinstance(ev, Message):
            msg = ev.msg
            if isinstance(msg, Best):
                self.offer(msg, ev.size)
            elif isinstance(msg, State) and msg.robot in self.here:
                held = self.states.get(msg.robot)
                if held is None or msg.tick > held.tick:
                    self.states[msg.robot] = msg
        elif isinstance(ev, Liveliness) and not ev.alive and (robot := liveliness.robot_of(ev.name)) is not None:
            for j in self.hear.get(robot, ()):
                self.inbox[j].lost(robot)

    def offer(self, best: Best, size: int) -> None:
        """A best to the inboxes of the robots here that hear it (a killed agent's inbox takes
        nothing sent from its death on: Inbox.until_tick)."""
        sent = self.mode_exchange.sent_at(best)
        for j in self.hear.get(best.robot, ()):
            self.inbox[j].offer(best, size, sent)

    def live(self, i: int) -> bool:
        """Whether neighbour i is up: here, whether it takes part; held elsewhere, its
        process's token, and for a robot in a process of several, the schedule (its process
        carries out its failures)."""
        if i in self.here:
            return bool(self.team.active[self.team.index[i]])
        if self.up_token[i] not in self.node.alive:
            return False
        return len(self.holder[i]) == 1 or not self.failures.down_at(i, max(self.tick, 0) * self.scenario.dt)

    def running(self, i: int) -> bool:
        """Whether neighbour i runs ticks: a live agent past its start-up."""
        return self.live(i) and (i in self.here or self.ready_token[i] in self.node.alive)

    def wait(self, missing, tick: int, robot: int, until: float = math.inf) -> None:
        """Take events while missing() names neighbours whose particles are still to come,
        blocking on the first one's channel; at most exchange_timeout (and until `until`),
        after which those still missing are not waited for again in this tick by `robot`.
        On a wall clock a delayed particle arrives on the clock: the wait wakes for it."""
        t0 = time.monotonic()
        deadline = min(t0 + self.timeout, until)
        wall_clock = self.mode_exchange.wall_clock
        inbox = self.inbox[robot]
        while True:
            wake = deadline
            if wall_clock:
                arrival = inbox.deliver(time.monotonic_ns())
                if arrival is not None:
                    wake = min(wake, arrival * 1e-9)  # monotonic_ns and monotonic read one clock
            awaited = missing()
            if not awaited:
                break
            now = time.monotonic()
            if now >= deadline:
                for i in awaited:
                    inbox.timed_out(i, tick)
                break
            ev = self.node.receive(min(max(wake - now, 0.0), MAX_WAIT_S), block_on=f"best/{awaited[0]}")
            if ev is not None:
                self.take_in(ev)
        self.wait_s[robot] += time.monotonic() - t0

    # -- the team's exchange (agents/team.py Exchange) --------------------------------------
    def publish(self, best: Best) -> None:
        """A best to its receivers: over Zenoh to those elsewhere, to the inboxes of those here."""
        if self.out[best.robot]:
            self.node.publish(best)
        if self.hear.get(best.robot):
            self.offer(best, wire_size(best))

    def take(self, robot: int, stamp) -> list[Best]:
        return self.mode_exchange.take(robot, stamp)

    def record(self, best: Best) -> None:
        """Nothing: the logger does not record bests, and the trace is the team's."""

    records = False  # so the team makes no message to record

    # -- the robots' lives ----------------------------------------------------------------
    def next_states(self, after_tick: int) -> dict[int, State] | None:
        """Wait for the states of a tick after `after_tick` of every robot here; None once
        the run is over: the plant is gone after the last tick, or gone mid-run and not back
        within plant_timeout. A plant lost mid-run is most often a cut link (across
        machines: the lease runs out on both sides), and the plant comes back when the link
        does; the process then takes the newest states and rejoins, as a restarted one would.
        The plant publishes a tick's states together: once one robot's newest tick is in,
        the others' are waited for (at most exchange_timeout); a robot whose state of that
        tick does not come sits the tick out."""
        def newer():
            return any(s.tick > after_tick for s in self.states.values())

        block_on = f"state/{self.robots[-1]}"
        self.node.take_until(self.take_in, lambda: newer() or liveliness.PLANT not in self.node.alive,
                             block_on=block_on)
        if not newer() and after_tick < self.scenario.ticks - 1:
            self.node.wait_for_return(liveliness.PLANT, f"agents {list(self.robots)}", after_tick,
                                      self.plant_timeout, self.take_in, newer, block_on=block_on)
        if not newer():
            return None
        newest = max(s.tick for s in self.states.values())
        self.node.take_until(self.take_in, lambda: all(j in self.states and self.states[j].tick >= newest
                                                       for j in self.robots),
                             time.monotonic() + self.timeout, block_on=block_on)
        newest = max(s.tick for s in self.states.values())
        return {j: s for j, s in self.states.items() if s.tick == newest}

    def carry_out_failures(self, tick: int) -> None:
        """A process of several robots: its robots' kills and restarts due at `tick` (by the
        schedule), before anything of that tick comes in. A killed robot's tokens go; a
        restarted one is a new agent, its tokens back, hearing only what is sent from `tick` on."""
        if not self.grouped:
            return
        team, bus, t = self.team, self.node.bus, tick * self.scenario.dt
        for j in self.robots:
            down, active = self.failures.down_at(j, t), bool(team.active[team.index[j]])
            if down and active:
                team.kill(j)
                self.inbox[j].until_tick = tick  # the finals of the tick before still count there
                bus.retract_alive(liveliness.agent_ready(j))
                bus.retract_alive(liveliness.agent(j))
                if team.trace is not None:
                    team.trace.end(j)
            elif not down and not active:
                team.restart(j)
                self.inbox[j] = self.new_inbox(j, tick)
                if team.trace is not None:
                    team.trace.restart(j)
                bus.declare_alive(liveliness.agent(j))
                bus.declare_alive(liveliness.agent_ready(j))

    def run(self) -> None:
        node, team, tick = self.node, self.team, -1
        self.carry_out_failures(0)
        while (states := self.next_states(tick)) is not None:
            tick = self.tick = next(iter(states.values())).tick
            self.wait_s = dict.fromkeys(self.robots, 0.0)
            node.take_spent()  # the tick's own time split from here
            stop = self.mode_exchange.begin_tick()  # realtime: the anytime stop at the budget
            t0 = time.monotonic()
            controls = team.step(states, self, stop)
            if team.trace is not None:
                team.trace.tick_done(tick)  # on disk before the controls are out: a kill after keeps the tick
            for j in sorted(controls):
                node.publish(controls[j])
            step_s = time.monotonic() - t0
            self.carry_out_failures(tick + 1)  # before anything of the next tick can come in
            self.mode_exchange.await_finals(tick, sorted(controls))
            self.report(tick, sorted(controls), step_s)

    def report(self, tick: int, robots: list[int], step_s: float) -> None:
        """Each robot's Telemetry of the tick. What the process measures once (its memory, its
        rejected messages) goes with its first robot's; its publish and decode time is
        shared out among its robots."""
        node = self.node
        if not robots:
            return
        rejected, self.rejected_before = node.rejects.count - self.rejected_before, node.rejects.count
        share = own_share_mb() if tick == self.scenario.ticks - 1 else None  # once: it costs ~7 ms
        spent = {name: s / len(robots) for name, s in node.take_spent().items()}
        for n, j in enumerate(robots):
            first = n == 0
            memory = {} if share is None or not first else {"uss_mb": share["uss"], "pss_mb": share["pss"]}
            node.publish(Telemetry(**self.team.controller(j).report(tick),
                                   **link_counts(self.team, j, self.inbox[j].take_counts()),
                                   rejected=rejected if first else 0, wait_s=self.wait_s[j], agent_step_s=step_s,
                                   peak_rss_mb=peak_rss_mb() if first else 0.0, **memory, **spent))


def run_agent(scenario, robots, run_id: str, listen, connect, ready_timeout: float, credentials=None,
              out_dir: Path | None = None) -> int:
    """The agent process of `robots` (a robot id, or the ids of a group). out_dir: the run's
    folder, where the agents' traces go (None: no trace)."""
    robots = (robots,) if isinstance(robots, int) else tuple(robots)
    with Node(scenario, run_id, listen, connect, credentials) as node:
        proc = AgentProcess(node, robots, ready_timeout, out_dir)
        bus = node.bus
        try:
            for j in robots:
                bus.subscribe(f"state/{j}")
            for i in sorted(set(proc.up_token)):  # one subscriber per neighbour key, never a wildcard
                bus.subscribe(f"best/{i}")
            bus.watch_alive(liveliness.EVERY)
            if proc.grouped:
                bus.declare_alive(liveliness.process(role_of(robots)))
            for j in robots:  # after the subscribers: whoever sees them can reach them
                bus.declare_alive(liveliness.agent(j))
            node.wait_for_peers({liveliness.PLANT} | set(proc.up_token.values()), ready_timeout, proc.take_in)
            if proc.grouped:
                bus.declare_alive(liveliness.ready(liveliness.process(role_of(robots))))
            for j in robots:
                bus.declare_alive(liveliness.agent_ready(j))
            proc.run()
        finally:
            if proc.team.trace is not None:
                proc.team.trace.close()
    return 0
