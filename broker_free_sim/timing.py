"""Simulated time of the exchange: when each robot's rounds happen, and when a best sent
on a link arrives.

A run has two clocks. Simulated time is the scenario's: tick k starts at k dt, and within
it each generation of robot j takes `network.generation_time` simulated seconds of its
compute. Wall time is how long the machine takes. In `sync` mode every effect of the
network is decided in simulated time, so a delay changes what the robots know, not how
long the run takes, and both runtimes give the same run.

Robot j's round (k, g) is the moment it publishes the best of generation g (g = 0: the
warm start) and takes the neighbours' bests that have arrived, at k dt + g T_j. Within
its compute budget it runs min(G, floor(budget / T_j)) generations a tick; it exchanges at
generation 0, every K-th generation and its last. A best arrives when its link says
(`Link`): with zero delay and unlimited bandwidth it arrives as it is sent, so round
(k, g) takes the neighbours' bests of the same round, the paper's lockstep.

Times are integer nanoseconds, so that a delay of exactly two generations is two
generations (sums of floats are not associative).
"""

from __future__ import annotations

import math
from collections import deque

from broker_free_sim.capacity_trace import MTU

NS_PER_S = 1_000_000_000


def to_ns(seconds: float) -> int:
    return round(seconds * NS_PER_S)


class Timing:
    """The simulated schedule of every robot's exchange rounds (see the module docstring).

    `rounds[j]`: the rounds (CPSO's generations, dmpc's iterations) robot j runs a tick
    after its warm start, those of the controller that fit its compute budget. In the
    wall-clock modes (async, realtime) the budget is not simulated: every robot plans for
    all its rounds and the wall clock stops it.
    """

    def __init__(self, scenario):
        net, sw = scenario.network, scenario.swarm  # rounds: generations (CPSO), iterations (dmpc)
        self.dt, self.tick_ns = scenario.dt, to_ns(scenario.dt)
        self.round_ns = tuple(to_ns(t) for t in net.generation_times(scenario.robots))  # a round's time, per robot
        self.every = sw.exchange_every
        self.sync = net.mode == "sync"  # simulated time: the links' clocks start at the run's time 0
        if net.mode == "sync":
            budget_ns = to_ns(net.budget(scenario.dt))
            self.rounds = tuple(min(scenario.rounds, budget_ns // t) for t in self.round_ns)
        else:
            self.rounds = (scenario.rounds,) * scenario.robots

    @property
    def lockstep(self) -> bool:
        """Every robot runs at one pace: their rounds fall at the same times."""
        return len(set(self.round_ns)) == 1 and len(set(self.rounds)) == 1

    def round_time(self, robot: int, tick: int, generation: int) -> int:
        """ns: when robot's round (tick, generation) happens."""
        return tick * self.tick_ns + generation * self.round_ns[robot]

    def exchanges_at(self, robot: int, generation: int) -> bool:
        """Whether robot publishes a best after this generation."""
        return generation % self.every == 0 or generation == self.rounds[robot]

    def next_stamp(self, robot: int, tick: int, generation: int) -> tuple[int, int]:
        """The (tick, generation) of the best robot sends after the one of (tick, generation)."""
        last = self.rounds[robot]
        if generation >= last:
            return tick + 1, 0
        return tick, min((generation // self.every + 1) * self.every, last)


class Link:
    """One directed link's transmitter and its delays.

    A message handed to the link at time s waits, first in first out, while the link sends
    the ones before it; its transmission then takes its bytes x 8 / bandwidth. One that finds
    `queue` messages already waiting is dropped (overflow). It arrives at the end of its
    transmission plus the delay its verdict gives (the fixed delay and the jitter). Every
    transmitted message occupies the link, whether the fault model loses it or not. Times in
    ns, on whatever clock the caller uses (simulated in sync mode, monotonic wall time else).

    With a capacity trace (`params.bandwidth_trace`) the transmission ends instead at the
    delivery opportunity that carries its last byte (capacity_trace.py); a message begins,
    for the queue, once no earlier one has bytes left on the link. The trace (and the link
    schedule, which the verdict applies) reads the link's own clock: ns since `origin`, the
    run's time 0 in sync mode; None: the link's first message (the wall-clock modes, whose
    agents share no time 0).
    """

    def __init__(self, params, origin: int | None = 0):
        self.ns_per_byte = 0.0 if math.isinf(params.bandwidth) else 8e6 / params.bandwidth  # kbit/s
        self.queue = params.queue
        self.least_delay = to_ns(params.delay)  # jitter only adds to it
        self.free_at = 0  # the link is busy sending until then
        self.waiting: deque[int] = deque()  # start times of the transmissions not begun, in order
        self.trace = params.bandwidth_trace
        self.timeline = params.schedule  # only its least delay ahead: earliest_arrival's bound
        self.origin = origin
        self.last_opportunity = -1  # trace: the opportunity that carried the last byte sent so far
        self.spare = 0  # trace: bytes that opportunity had left over

    def clock(self, t: int) -> int:
        """ns on the link's clock (since its origin) of the caller's time t."""
        if self.origin is None:
            self.origin = t
        return t - self.origin

    def transmit(self, sent_at: int, size: int) -> int | None:
        """The end of the transmission of `size` bytes handed to the link at `sent_at`, or
        None if the queue was full (the message is dropped, the link untouched)."""
        if not self.ns_per_byte and self.trace is None:
            return sent_at
        waiting = self.waiting
        while waiting and waiting[0] <= sent_at:
            waiting.popleft()
        start = max(sent_at, self.free_at)
        if start > sent_at:
            if self.queue is not None and len(waiting) >= self.queue:
                return None
            waiting.append(start)
        if self.trace is None:
            self.free_at = start + math.ceil(size * self.ns_per_byte)
        else:
            self.free_at = self._delivered(sent_at, size)
        return self.free_at

    def _delivered(self, sent_at: int, size: int) -> int:
        """Trace: when the opportunity that carries the message's last byte falls. A message
        handed over while the link still has bytes to send follows them, in the spare bytes of
        their last opportunity first; one handed to an idle link takes the opportunities after
        sent_at (those before are lost, as in Mahimahi)."""
        trace = self.trace
        t = self.clock(sent_at)
        if sent_at < self.free_at:
            if size <= self.spare:
                self.spare -= size
                return self.free_at
            need, first = size - self.spare, self.last_opportunity + 1
        else:
            need, first = max(size, 1), trace.opportunities_by(t)
        used = -(-need // MTU)
        self.last_opportunity = first + used - 1
        self.spare = used * MTU - need
        return self.origin + trace.time_of(self.last_opportunity)

    def earliest_arrival(self, sent_at: int) -> int:
        """A lower bound of the arrival of a message handed to the link at `sent_at` or later."""
        leaves = max(sent_at, self.free_at)
        if self.origin is not None:
            t = sent_at - self.origin
            if self.trace is not None and sent_at >= self.free_at:  # an idle link: the next opportunity
                leaves = max(leaves, self.origin + self.trace.time_of(self.trace.opportunities_by(t)))
            if self.timeline is not None:  # less 1 ns: the verdict rounds the sum of its delays once
                return leaves + self.least_delay + to_ns(self.timeline.least_delay_from(t)) - 1
        return leaves + self.least_delay
