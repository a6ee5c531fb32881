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
        self.generation_ns = tuple(to_ns(t) for t in net.generation_times(scenario.robots))
        self.every = sw.exchange_every
        if net.mode == "sync":
            budget_ns = to_ns(net.budget(scenario.dt))
            self.rounds = tuple(min(scenario.rounds, budget_ns // t) for t in self.generation_ns)
        else:
            self.rounds = (scenario.rounds,) * scenario.robots

    @property
    def lockstep(self) -> bool:
        """Every robot runs at one pace: their rounds fall at the same times."""
        return len(set(self.generation_ns)) == 1 and len(set(self.rounds)) == 1

    def round_time(self, robot: int, tick: int, generation: int) -> int:
        """ns: when robot's round (tick, generation) happens."""
        return tick * self.tick_ns + generation * self.generation_ns[robot]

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
    """

    def __init__(self, params):
        self.ns_per_byte = 0.0 if math.isinf(params.bandwidth) else 8e6 / params.bandwidth  # kbit/s
        self.queue = params.queue
        self.least_delay = to_ns(params.delay)  # jitter only adds to it
        self.free_at = 0  # the link is busy sending until then
        self.waiting: deque[int] = deque()  # start times of the transmissions not begun, in order

    def transmit(self, sent_at: int, size: int) -> int | None:
        """The end of the transmission of `size` bytes handed to the link at `sent_at`, or
        None if the queue was full (the message is dropped, the link untouched)."""
        if not self.ns_per_byte:
            return sent_at
        waiting = self.waiting
        while waiting and waiting[0] <= sent_at:
            waiting.popleft()
        start = max(sent_at, self.free_at)
        if start > sent_at:
            if self.queue is not None and len(waiting) >= self.queue:
                return None
            waiting.append(start)
        self.free_at = start + math.ceil(size * self.ns_per_byte)
        return self.free_at

    def earliest_arrival(self, sent_at: int) -> int:
        """A lower bound of the arrival of a message handed to the link at `sent_at` or later."""
        return max(sent_at, self.free_at) + self.least_delay
