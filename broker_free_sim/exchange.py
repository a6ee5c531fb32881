"""Robot j's inbox of neighbour best particles, between the transport and the agent.

Both runtimes put every `Best` that comes off the transport through `Inbox.offer`, where
the link's fault model (if any) drops or delays it, and hand the agent `Inbox.take(stamp)`
at each generation. `take` returns only messages up to the generation being served
(a neighbour may already be a generation ahead in the distributed runtime), so both
runtimes feed the agent exactly the same particles in `sync` mode.

Stamps are (tick, generation) pairs. Times (`now`, release times) are in whatever unit
the runtime's clock uses: wall seconds (distributed) or generations (in-process).
"""

from __future__ import annotations

import numpy as np

from broker_free_sim.messages import LINK_COUNTS, Best, Telemetry


class Inbox:
    def __init__(self, robot: int, neighbours, faults=None, delay_to_clock=None):
        """faults: a FaultModel or None; delay_to_clock turns a delay in seconds into the
        runtime's clock units (default: the clock is in seconds)."""
        self.robot = robot
        self.neighbours = tuple(neighbours)
        self.index = {i: k for k, i in enumerate(self.neighbours)}
        self.faults = faults
        self.delay_to_clock = delay_to_clock or (lambda d: d)
        n = len(self.neighbours)
        self.pending: list[list[Best]] = [[] for _ in range(n)]
        self.held: list[tuple[float, Best]] = []  # delayed messages: (release time, message)
        self.settled = [(-1, -1)] * n  # newest stamp delivered or dropped, per neighbour
        self.finished = [-1] * n  # last tick whose final best was delivered or dropped
        self.reset_counts()

    def offer(self, msg: Best, now: float = 0.0, t_sim: float = 0.0) -> None:
        """A message comes off the transport: apply the link model, deliver or hold it."""
        k = self.index.get(msg.robot)
        if k is None:
            return
        if self.faults is not None:
            verdict = self.faults.decide(msg.robot, self.robot, msg.seq, t_sim)
            if not verdict.delivered:
                self.dropped[k] += 1
                self._settle(k, msg)  # nobody waits for a message its own link model dropped
                return
            if verdict.delay_s > 0:
                self.held.append((now + self.delay_to_clock(verdict.delay_s), msg))
                return
        self._deliver(k, msg)

    def release(self, now: float) -> float | None:
        """Deliver the held messages due by `now`; returns the next release time, if any."""
        if not self.held:
            return None
        due = [m for t, m in self.held if t <= now]
        if due:
            self.held = [(t, m) for t, m in self.held if t > now]
            for m in due:
                self._deliver(self.index[m.robot], m)
        return min((t for t, _ in self.held), default=None)

    def _deliver(self, k: int, msg: Best) -> None:
        self.received[k] += 1
        self.pending[k].append(msg)
        self._settle(k, msg)

    def _settle(self, k: int, msg: Best) -> None:
        stamp = (msg.tick, msg.generation)
        if stamp > self.settled[k]:
            self.settled[k] = stamp
        if msg.final and msg.tick > self.finished[k]:
            self.finished[k] = msg.tick

    def waiting_for(self, stamp, alive=None) -> list[int]:
        """Neighbours whose particle of `stamp` is still to come.

        Not waited for: a dead neighbour; past generation 0, one that has not shown up
        in this tick (it missed the tick, e.g. it is rejoining); one whose tick is over
        (an anytime agent that stopped early).
        """
        tick, gen = stamp
        return [i for k, i in enumerate(self.neighbours)
                if self.settled[k] < stamp and self.finished[k] < tick
                and (gen == 0 or self.settled[k][0] == tick) and (alive is None or alive(i))]

    def finals_pending(self, tick: int, alive=None) -> bool:
        """Whether a live neighbour that took part in `tick` has not yet sent its final best."""
        return any(self.finished[k] < tick and self.settled[k][0] == tick and (alive is None or alive(i))
                   for k, i in enumerate(self.neighbours))

    def take(self, stamp) -> list[Best]:
        """Messages up to `stamp` for the agent; newer ones stay for a later generation.

        Counts, per neighbour, a miss when nothing of `stamp` came, and late messages
        (meant for an earlier generation than `stamp`, other than a tick's final best).
        """
        stamp = tuple(stamp)
        out = []
        for k, queue in enumerate(self.pending):
            if not queue or (queue[-1].tick, queue[-1].generation) <= stamp:  # the usual case: all of it
                ready, self.pending[k] = queue, []
            else:
                ready = [m for m in queue if (m.tick, m.generation) <= stamp]
                self.pending[k] = [m for m in queue if (m.tick, m.generation) > stamp]
            on_time = False
            for m in ready:
                if (m.tick, m.generation) == stamp:
                    on_time = True
                elif not m.final:  # a tick's final best is waited for by nobody
                    self.late[k] += 1
            if not on_time:
                self.missed[k] += 1
            out.extend(ready)
        return out

    def take_counts(self) -> dict:
        """The per-link counters since the last call (Telemetry's fields), indexed like
        `neighbours`, and zero them."""
        counts = {"neighbours": np.asarray(self.neighbours, np.int64),
                  **{name: np.asarray(getattr(self, name), np.int64) for name in LINK_COUNTS}}
        self.reset_counts()
        return counts

    def reset_counts(self) -> None:
        """Zero the per-link counters (plain lists: they are incremented on the hot path)."""
        for name in LINK_COUNTS:
            setattr(self, name, [0] * len(self.neighbours))


def telemetry(report: dict, inbox: Inbox, rejected: int = 0, **times) -> Telemetry:
    """A tick's Telemetry: what the agent reports of its step (Agent.report), its inbox's
    per-link counts, which this takes, and the transport's part of the time split."""
    return Telemetry(**report, rejected=rejected, **times, **inbox.take_counts())
