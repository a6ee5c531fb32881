"""Robot agent j as its own process: subscribe to its state and its neighbours' bests,
run its controller's control step, publish its bests, its control and its telemetry.

One round of the exchange: publish this round's best, wait for what the mode says must be
in, hand the controller what has arrived. Each mode is an exchange of its own, with its
own clock and its own wait (`SyncExchange`, `RealtimeExchange`, `AsyncExchange`):
- sync: time is simulated (broker_free_sim/timing.py). The agent waits only for the
  neighbours' bests that may have arrived by its round's simulated time (`Inbox.due`):
  with a link delay of L generations it runs up to L generations ahead of them.
- realtime: the agent waits for each neighbour's particle of the same generation, until
  its compute budget for the tick is spent; delays are wall time.
- async: it never waits and takes what has arrived (wall time).
Every wait is bounded by `exchange_timeout`; a neighbour whose liveliness token is gone is
not waited for, nor, for the rest of the tick, one whose wait timed out.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

from agents.controller import answered, create, run_steps
from broker_free_sim.faults import link_model
from broker_free_sim.inbox import Inbox
from broker_free_sim.messages import Best, State, Telemetry
from broker_free_sim.timing import Timing
from runtime import liveliness
from runtime.memory import own_share_mb, peak_rss_mb
from runtime.node import MAX_WAIT_S, Liveliness, Message, Node
from runtime.link_trace import staleness_for
from runtime.trace import AgentTrace


class Exchange:
    """One mode's exchange: its clock, what a round waits for, and the tick's end. The agent
    process calls `begin_tick`, `sent_at` for each best that comes in, `take` at each
    round and `await_finals` after the control."""

    wall_clock = True  # the inbox's times are monotonic ns (a delayed best arrives on the clock)

    def __init__(self, proc: "AgentProcess"):
        self.proc = proc

    def begin_tick(self):
        """A new tick: its anytime stop (a callable), or None."""
        return None

    def sent_at(self, best: Best) -> int:
        """When a best that comes off the transport now was sent, on the inbox's clock."""
        return time.monotonic_ns()

    def take(self, best: Best) -> list[Best]:
        """The round of `best` (just published): wait as the mode says; the bests handed over."""
        raise NotImplementedError

    def await_finals(self, tick: int) -> None:
        """Let the neighbours' final bests of the tick come in before reporting it, so that
        every message is counted in the telemetry of its own tick (as in-process). They
        were sent with the neighbours' controls: a round trip at most, bounded anyway."""
        proc, alive = self.proc, self.proc.node.alive
        proc.wait(lambda: proc.inbox.finals_pending(tick, lambda i: proc.ready_token[i] in alive), tick)


class SyncExchange(Exchange):
    """Simulated time: wait for the bests that may have arrived by the round's time."""

    wall_clock = False

    def sent_at(self, best: Best) -> int:
        return self.proc.timing.round_time(best.robot, best.tick, best.generation)

    def take(self, best: Best) -> list[Best]:
        proc, tick = self.proc, best.tick
        now = proc.timing.round_time(proc.robot, tick, best.generation)
        proc.wait(lambda: proc.inbox.due(tick, now, proc.live), tick)
        return proc.inbox.take((tick, best.generation), now)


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

    def take(self, best: Best) -> list[Best]:
        proc, stamp = self.proc, (best.tick, best.generation)
        proc.wait(lambda: proc.inbox.waiting_for(stamp, proc.live), best.tick, self.deadline)
        return proc.inbox.take(stamp, time.monotonic_ns())


class AsyncExchange(Exchange):
    """Wall time, no waits: take whatever has arrived."""

    def take(self, best: Best) -> list[Best]:
        proc = self.proc
        proc.node.take_queued(proc.take_in)
        return proc.inbox.take((best.tick, best.generation), time.monotonic_ns())

    def await_finals(self, tick: int) -> None:
        """Nothing is waited for: the neighbours' finals count in whichever tick they come."""


EXCHANGES = {"sync": SyncExchange, "realtime": RealtimeExchange, "async": AsyncExchange}


class AgentProcess:
    def __init__(self, node: Node, robot: int, plant_timeout: float = 30.0, trace: AgentTrace | None = None):
        """plant_timeout: how long a plant lost mid-run is waited for before the agent ends;
        trace: where the rounds' decisions go (runtime/trace.py)."""
        sc = node.scenario
        self.node, self.robot = node, robot
        self.plant_timeout = plant_timeout
        self.agent = create(sc, robot)
        self.timing = Timing(sc)
        self.inbox = Inbox(robot, self.agent.neighbours, self.timing, link_model(sc.network.faults, sc.seed),
                           staleness_for(sc))
        # the neighbours' liveliness tokens, read at every wake of a wait
        self.up_token = {i: liveliness.agent(i) for i in self.agent.neighbours}
        self.ready_token = {i: liveliness.agent_ready(i) for i in self.agent.neighbours}
        self.mode_exchange = EXCHANGES[sc.network.mode](self)
        self.timeout = sc.network.exchange_timeout
        self.state: State | None = None
        self.wait_s = 0.0
        self.rejected_before = 0
        self.trace = trace

    # -- what comes in ------------------------------------------------------------------
    def take_in(self, ev) -> None:
        """An inbound event: a neighbour's best goes to the inbox (sent at its round's
        simulated time in sync mode, now otherwise), the newest state is kept, a neighbour
        that is gone will start afresh if it comes back."""
        if isinstance(ev, Message):
            msg = ev.msg
            if isinstance(msg, Best):
                self.inbox.offer(msg, ev.size, self.mode_exchange.sent_at(msg))
            elif isinstance(msg, State) and (self.state is None or msg.tick > self.state.tick):
                self.state = msg
        elif isinstance(ev, Liveliness) and not ev.alive and (robot := liveliness.robot_of(ev.name)) is not None:
            self.inbox.lost(robot)

    def live(self, i: int) -> bool:
        return self.up_token[i] in self.node.alive

    def wait(self, missing, tick: int, until: float = math.inf) -> None:
        """Take events while missing() names neighbours whose particles are still to come,
        blocking on the first one's channel; at most exchange_timeout (and until `until`),
        after which those still missing are not waited for again in this tick. On a wall
        clock a delayed particle arrives on the clock: the wait wakes for it."""
        t0 = time.monotonic()
        deadline = min(t0 + self.timeout, until)
        wall_clock = self.mode_exchange.wall_clock
        while True:
            wake = deadline
            if wall_clock:
                arrival = self.inbox.deliver(time.monotonic_ns())
                if arrival is not None:
                    wake = min(wake, arrival * 1e-9)  # monotonic_ns and monotonic read one clock
            awaited = missing()
            if not awaited:
                break
            now = time.monotonic()
            if now >= deadline:
                for i in awaited:
                    self.inbox.timed_out(i, tick)
                break
            ev = self.node.receive(min(max(wake - now, 0.0), MAX_WAIT_S), block_on=f"best/{awaited[0]}")
            if ev is not None:
                self.take_in(ev)
        self.wait_s += time.monotonic() - t0

    # -- one round of the exchange ---------------------------------------------------------
    def exchange(self, bests: dict) -> dict:
        """Publish this round's best; return the neighbours' bests the controller may use now."""
        best = bests[self.robot]
        self.node.publish(best)
        taken = self.mode_exchange.take(best) if answered(best) else None
        if self.trace is not None:
            self.trace.round_done(best, taken)
        return {self.robot: taken}

    def next_state(self, after_tick: int) -> State | None:
        """Wait for the state of a tick after `after_tick`; None once the run is over: the
        plant is gone after the last tick, or gone mid-run and not back within
        plant_timeout. A plant lost mid-run is most often a cut link (across machines: the
        lease runs out on both sides), and the plant comes back when the link does; the
        agent then takes the newest state and rejoins, as a restarted one would."""
        def newer():
            return self.state is not None and self.state.tick > after_tick

        self.node.take_until(self.take_in, lambda: newer() or liveliness.PLANT not in self.node.alive,
                             block_on=f"state/{self.robot}")
        if not newer() and after_tick < self.node.scenario.ticks - 1:
            self.node.wait_for_return(liveliness.PLANT, f"agent {self.robot}", after_tick, self.plant_timeout,
                                      self.take_in, newer, block_on=f"state/{self.robot}")
        return self.state if newer() else None

    # -- the agent's life -----------------------------------------------------------------
    def run(self) -> None:
        node, tick = self.node, -1
        while (state := self.next_state(tick)) is not None:
            tick, self.wait_s = state.tick, 0.0
            node.take_spent()  # the tick's own time split from here
            stop = self.mode_exchange.begin_tick()  # realtime: the anytime stop at the budget
            t0 = time.monotonic()
            control = run_steps({self.robot: self.agent.control_step(state, stop)}, self.exchange)
            if self.trace is not None:
                self.trace.tick_done()  # on disk before the control is out: a kill after keeps the tick
            node.publish(control[self.robot])
            step_s = time.monotonic() - t0
            self.mode_exchange.await_finals(tick)
            rejected, self.rejected_before = node.rejects.count - self.rejected_before, node.rejects.count
            share = own_share_mb() if tick == node.scenario.ticks - 1 else None  # once: it costs ~7 ms
            memory = {} if share is None else {"uss_mb": share["uss"], "pss_mb": share["pss"]}
            node.publish(Telemetry(**self.agent.report(tick), **self.inbox.take_counts(), rejected=rejected,
                                   wait_s=self.wait_s, agent_step_s=step_s, peak_rss_mb=peak_rss_mb(), **memory,
                                   **node.take_spent()))


def run_agent(scenario, robot: int, run_id: str, listen, connect, ready_timeout: float, credentials=None,
              out_dir: Path | None = None) -> int:
    """out_dir: the run's folder, where the agent's trace goes (None: no trace)."""
    with Node(scenario, run_id, listen, connect, credentials) as node:
        trace = None if out_dir is None else AgentTrace(out_dir, scenario, robot, scenario.neighbours[robot], run_id)
        proc = AgentProcess(node, robot, ready_timeout, trace)
        bus = node.bus
        bus.subscribe(f"state/{robot}")
        for i in proc.agent.neighbours:  # one subscriber per neighbour key, never a wildcard
            bus.subscribe(f"best/{i}")
        bus.watch_alive(liveliness.EVERY)
        bus.declare_alive(liveliness.agent(robot))  # after the subscribers: whoever sees it can reach them
        node.wait_for_peers({liveliness.PLANT} | {liveliness.agent(i) for i in proc.agent.neighbours}, ready_timeout,
                            proc.take_in)
        bus.declare_alive(liveliness.agent_ready(robot))
        try:
            proc.run()
        finally:
            if trace is not None:
                trace.close()
    return 0
