"""Robot agent j as its own process: subscribe to its state and its neighbours' bests,
run `Agent.control_step`, publish its bests, its control and its telemetry.

The exchange waits (sync mode) for each neighbour's particle of the generation, at most
`exchange_timeout`; a neighbour whose liveliness token is gone is not waited for, and
a particle that the link's fault model dropped counts as already timed out.
"""

from __future__ import annotations

import math
import time

from agents.agent import Agent, run_steps
from broker_free_sim.exchange import Inbox, telemetry
from broker_free_sim.faults import link_model
from broker_free_sim.messages import Best, State
from runtime.node import Node


class AgentProcess:
    def __init__(self, node: Node, robot: int):
        sc = node.scenario
        self.node, self.robot = node, robot
        self.agent = Agent(sc, robot)
        self.inbox = Inbox(robot, self.agent.neighbours, link_model(sc.network.faults, sc.seed))
        self.mode = sc.network.mode
        self.timeout = sc.network.exchange_timeout
        self.budget = sc.network.budget(sc.dt)
        self.tick_deadline = math.inf  # realtime: the end of this tick's compute budget
        self.state: State | None = None
        self.wait_s = 0.0
        self.rejected_before = 0

    def handle(self, key: str, msg) -> None:
        if isinstance(msg, Best):
            self.inbox.offer(msg, time.monotonic(), msg.tick * self.node.scenario.dt)
        elif isinstance(msg, State) and (self.state is None or msg.tick > self.state.tick):
            self.state = msg

    def live(self, i: int) -> bool:
        return str(i) in self.node.alive

    def wait(self, done, prefer=None) -> None:
        """Take messages until done() or this generation's deadline; the time counts as waiting."""
        t0 = time.monotonic()
        self.node.pump_until(self.handle, done, min(t0 + self.timeout, self.tick_deadline), self.inbox.release,
                             prefer)
        self.wait_s += time.monotonic() - t0

    def exchange(self, bests: dict) -> dict:
        """Publish this generation's best; return the neighbours' bests of the same generation."""
        best = bests[self.robot]
        self.node.publish(best)
        if best.final:
            return {self.robot: None}
        stamp = (best.tick, best.generation)
        if self.mode != "async":  # sync, and realtime within the tick's budget
            awaited = []

            def done():
                awaited[:] = self.inbox.waiting_for(stamp, self.live)
                return not awaited
            self.wait(done, lambda: f"best/{awaited[0]}")  # block on a neighbour still to come
        else:  # async: never wait, take whatever has arrived
            self.node.drain(self.handle)
            self.inbox.release(time.monotonic())
        return {self.robot: self.inbox.take(stamp)}

    def await_finals(self, tick: int) -> None:
        """Let the neighbours' final bests of the tick come in before reporting it, so that
        every message is counted in the telemetry of its own tick (as in-process). They
        were sent with the neighbours' controls: a round trip at most, bounded anyway."""
        if self.mode != "async":
            self.wait(lambda: not self.inbox.finals_pending(tick, self.live))

    def next_state(self, after_tick: int) -> State | None:
        """Wait for the state of a tick after `after_tick`; None once the plant is gone."""
        def ready():
            return (self.state is not None and self.state.tick > after_tick) or "plant" not in self.node.alive
        self.node.pump_until(self.handle, ready, prefer=lambda: f"state/{self.robot}")
        s = self.state
        return s if s is not None and s.tick > after_tick else None

    def run(self) -> None:
        node, tick = self.node, -1
        while (state := self.next_state(tick)) is not None:
            tick, self.wait_s = state.tick, 0.0
            node.take_spent()  # the tick's own time split from here
            stop = None
            if self.mode == "realtime":  # anytime CPSO: stop the generations when the budget is spent
                self.tick_deadline = time.monotonic() + self.budget
                stop = lambda: time.monotonic() >= self.tick_deadline  # noqa: E731
            control = run_steps({self.robot: self.agent.control_step(tick, state.pose, stop)}, self.exchange)
            node.publish(control[self.robot])
            self.await_finals(tick)
            rejected, self.rejected_before = node.rejects.count - self.rejected_before, node.rejects.count
            node.publish(telemetry(self.agent.report(tick), self.inbox, rejected, wait_s=self.wait_s,
                                   **node.take_spent()))


def run_agent(scenario, robot: int, run_id: str, listen, connect, ready_timeout: float, credentials=None) -> int:
    with Node(scenario, run_id, listen, connect, credentials) as node:
        proc = AgentProcess(node, robot)
        bus = node.bus
        bus.subscribe(f"state/{robot}")
        for i in proc.agent.neighbours:  # one subscriber per neighbour key, never a wildcard
            bus.subscribe(f"best/{i}")
        bus.watch_alive("alive/**")
        bus.declare_alive(str(robot))  # after the subscribers: whoever sees it can reach them
        node.wait_for_peers({"plant"} | {str(i) for i in proc.agent.neighbours}, ready_timeout, proc.handle)
        bus.declare_alive(f"{robot}/ready")
        proc.run()
    return 0
