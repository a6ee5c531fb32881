"""Robot j's inbox of neighbour best particles, between the transport and the agent.

Both runtimes put every `Best` that comes off the transport through `Inbox.offer`, with its
size on the wire and the time it was sent; there the link's model (`timing.Link` and the
seeded `faults.FaultModel`) decides whether it is lost and when it arrives. At each of its
exchange rounds the agent is handed `Inbox.take(stamp, now)`: every best that has arrived
by `now`. What the inbox knows of each neighbour's bests is one `Sender` record; the waits
of the distributed runtime read it (`due`, `waiting_for`, `finals_pending`).

Clocks. In `sync` mode a best's send time is its sender's round time and `now` the
receiver's, both in simulated ns (`timing.Timing`), so both runtimes hand the agent the
same particles; the distributed runtime learns from `due` which neighbour's next best it
must still wait for. In the wall-clock modes (async, realtime) a best is sent when it
comes off the transport and `now` is the monotonic clock, in ns.

Counts per link, since the last `take_counts` (Telemetry's): received (delivered by the
link model, arriving now or later), dropped (lost: drop, burst, partition), overflow
(dropped at a full queue), missed (rounds that went on without a newer particle from that
neighbour than the previous round had), bytes (every best offered on the link) and
bytes_received (those delivered).
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass, field

import numpy as np

from broker_free_sim.messages import LINK_COUNTS, Best
from broker_free_sim.timing import Link

NO_STAMP = (-1, -1)  # the stamp (tick, round) of no best, before every other; its tick, -1, is before every tick


@dataclass(slots=True, eq=False)
class Sender:
    """What robot j's inbox knows of one neighbour's bests: stamps are (tick, round), and
    NO_STAMP (a tick of -1) means none."""

    robot: int
    arrived: list[Best] = field(default_factory=list)  # arrived by the link model, not handed to the agent yet
    last_offered: tuple[int, int] = NO_STAMP  # the last best off the transport; none again once lost
    newest_resolved: tuple[int, int] = NO_STAMP  # the newest whose fate is known: arrived or lost (the realtime wait)
    last_final_tick: int = -1  # the last tick whose final best came off the transport
    newest_taken: tuple[int, int] = NO_STAMP  # the newest handed to the agent
    gave_up_tick: int = -1  # the tick in which a wait for it timed out: not waited for again in that tick

    def resolve(self, stamp: tuple[int, int]) -> None:
        if stamp > self.newest_resolved:
            self.newest_resolved = stamp


class Inbox:
    def __init__(self, robot: int, neighbours, timing, faults=None, staleness=None, since_tick: int = 0):
        """timing: the run's `timing.Timing`; faults: a FaultModel, or None for perfect links;
        staleness: a recorded network's receive rule (staleness.RecordedStaleness), or None;
        since_tick: the tick the agent starts at (a restarted agent hears nothing sent before
        it came back: a best of an earlier tick that comes off the transport after it is
        not offered)."""
        self.robot = robot
        self.since_tick = since_tick
        self.until_tick = None  # a killed agent's: it hears nothing sent from that tick on
        self.neighbours = tuple(neighbours)
        self.index = {i: k for k, i in enumerate(self.neighbours)}
        self.timing, self.faults, self.staleness = timing, faults, staleness
        origin = 0 if timing.sync else None  # the links' clocks: the run's time 0, else their first message
        self.links = [Link(faults.config.link(i, robot), origin) for i in self.neighbours] if faults else None
        self.senders = [Sender(i) for i in self.neighbours]  # indexed like neighbours
        self.arriving: list[tuple[int, int, int, Best]] = []  # heap of (arrival, order, k, message)
        self._order = 0
        self.reset_counts()

    # -- in from the transport --------------------------------------------------------
    def offer(self, msg: Best, size: int, sent_at: int) -> None:
        """A best comes off the transport: decide its fate and when it arrives."""
        k = self.index.get(msg.robot)
        if k is None or msg.tick < self.since_tick or (self.until_tick is not None and msg.tick >= self.until_tick):
            return
        sender = self.senders[k]
        stamp = (msg.tick, msg.generation)
        sender.last_offered = stamp
        if msg.final and msg.tick > sender.last_final_tick:
            sender.last_final_tick = msg.tick
        self.bytes[k] += size
        arrival = sent_at
        if self.faults is not None:
            # the verdict first: the fault model's draws step through every message of the link
            link = self.links[k]
            verdict = self.faults.decide(msg.robot, self.robot, msg.seq, msg.tick * self.timing.dt,
                                         link.clock(sent_at))
            end = link.transmit(sent_at, size)
            if end is None:
                self.overflow[k] += 1
                sender.resolve(stamp)
                return
            if not verdict.delivered:
                self.dropped[k] += 1
                sender.resolve(stamp)  # nobody waits for a message its own link model lost
                return
            arrival = end + round(verdict.delay_s * 1e9)
        self.received[k] += 1
        self.bytes_received[k] += size
        self._order += 1
        heapq.heappush(self.arriving, (arrival, self._order, k, msg))

    def deliver(self, now: int) -> int | None:
        """Move what has arrived by `now` to the agent's side; the time of the next arrival
        after, if any."""
        arriving = self.arriving
        while arriving and arriving[0][0] <= now:
            _, _, k, msg = heapq.heappop(arriving)
            sender = self.senders[k]
            sender.arrived.append(msg)
            sender.resolve((msg.tick, msg.generation))
        return arriving[0][0] if arriving else None

    # -- out to the agent -------------------------------------------------------------
    def take(self, stamp, now: int) -> list[Best]:
        """The bests arrived by `now`, for the agent at its round `stamp`, each newer than
        every best of its sender handed out before (one overtaken by a newer on the link,
        by jitter, is superseded: the agent keeps the newest anyway); counts a miss for each
        neighbour with nothing newer than it had."""
        self.deliver(now)
        out = []
        for k, sender in enumerate(self.senders):
            newest = sender.newest_taken
            held = []  # too young for the recorded network's age on this link: later, perhaps
            latest = None if self.staleness is None else self.staleness.latest_send(sender.robot, self.robot, now)
            for m in sender.arrived:
                if self.staleness is not None and (
                        latest is None or self.timing.round_time(m.robot, m.tick, m.generation) > latest):
                    held.append(m)
                elif (m.tick, m.generation) > newest:
                    newest = (m.tick, m.generation)
                    out.append(m)
            if newest == sender.newest_taken:
                self.missed[k] += 1
            else:
                sender.newest_taken = newest
            if sender.arrived:
                sender.arrived = [m for m in held if (m.tick, m.generation) > newest]
        return out

    # -- whom to wait for -------------------------------------------------------------
    def due(self, tick: int, now: int, alive=None) -> list[int]:
        """Sync: the neighbours whose next best may have arrived by simulated time `now` but
        has not come off the transport yet (conservative: its round time plus its link's
        least delay, which also bounds every later one). Not waited for: a dead neighbour,
        one whose wait already timed out in this tick. A neighbour not heard from (at the
        start, or lost since its last best: a new agent, whose first best is of the current
        tick or later) is waited for as if its next best were this tick's warm start."""
        out = []
        timing = self.timing
        for k, sender in enumerate(self.senders):
            i = sender.robot
            if sender.gave_up_tick == tick or (alive is not None and not alive(i)):
                continue
            last = sender.last_offered
            nxt = (tick, 0) if last == NO_STAMP else timing.next_stamp(i, *last)
            sent = timing.round_time(i, *nxt)
            earliest = sent if self.links is None else self.links[k].earliest_arrival(sent)
            if earliest <= now:
                out.append(i)
        return out

    def waiting_for(self, stamp, alive=None) -> list[int]:
        """Realtime: the neighbours whose particle of `stamp` has neither arrived nor been lost.

        Not waited for: a dead neighbour; past generation 0, one that has not shown up in
        this tick (it missed the tick, e.g. it is rejoining); one whose tick is over (an
        anytime agent that stopped early); one whose wait timed out in this tick.
        """
        tick, gen = stamp
        return [s.robot for s in self.senders
                if s.newest_resolved < stamp and s.last_final_tick < tick and s.gave_up_tick != tick
                and (gen == 0 or s.last_offered >= (tick, 0)) and (alive is None or alive(s.robot))]

    def finals_pending(self, tick: int, running) -> list[int]:
        """The neighbours running ticks (running(i): a live agent past its start-up) whose
        final best of `tick` has not come off the transport; one whose wait already timed
        out in this tick is left out. With a link delay a neighbour may not have sent
        anything of the tick before this robot finished it."""
        return [s.robot for s in self.senders
                if s.last_final_tick < tick and s.gave_up_tick != tick and running(s.robot)]

    def timed_out(self, neighbour: int, tick: int) -> None:
        """A wait for this neighbour ran out: do not wait for it again in this tick."""
        self.senders[self.index[neighbour]].gave_up_tick = tick

    def lost(self, neighbour: int) -> None:
        """The neighbour's agent is gone: a new one would start its own sequence."""
        k = self.index.get(neighbour)
        if k is not None:
            self.senders[k].last_offered = NO_STAMP

    # -- counts -----------------------------------------------------------------------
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

