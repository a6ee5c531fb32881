"""What every distributed process shares: its Zenoh session, the inbound events (messages,
decoded from untrusted bytes, and peers coming and going), and the wait for them.

A process opens its session with `with Node(...) as node:` so the session is closed on
every path: a subscriber still declared at interpreter exit hangs the process forever.
Each process reads its events in its own loop, `node.receive(timeout, block_on)` or
`node.take_until(handle, done, deadline, block_on)`: nothing arrives behind its back.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass
from typing import Callable

import zenoh

from broker_free_sim import codec
from runtime import liveliness
from runtime.credentials import access_control
from runtime.groups import groups_of
from runtime.transport import ALIVE, ZenohBus, zenoh_config

log = logging.getLogger("formation-mpc")
MAX_WAIT_S = 1.0  # the longest single wait for an event: a stop is always noticed within it


class PeersMissing(RuntimeError):
    """The peers a process needs did not show up in time."""


@dataclass(frozen=True, slots=True)
class Message:
    """A valid message off the transport: its run-relative key, the message, its payload size."""

    key: str
    msg: object
    size: int


@dataclass(frozen=True, slots=True)
class Liveliness:
    """A peer's liveliness token appeared (alive) or went (not alive): `name` under alive/."""

    name: str
    alive: bool


class Node:
    """A Zenoh peer in run `run_id`: decodes inbound messages and tracks who is alive."""

    def __init__(self, scenario, run_id: str, listen: str | None, connect, credentials=None, lease_ms: int = 1000):
        """credentials: this role's (runtime.credentials); None: an unauthenticated peer (--insecure)."""
        self.scenario, self.run_id = scenario, run_id
        self.authenticated = credentials is not None
        access = None if credentials is None else access_control(run_id, scenario.neighbours, groups_of(scenario))
        self.connect = list(connect)
        self.config = zenoh_config(listen, connect, lease_ms, credentials, access)
        self.decoder = codec.Decoder.for_scenario(scenario)
        self.rejects = codec.RejectLog()
        self.alive: set[str] = set()
        self.spent = {"publish_s": 0.0, "decode_s": 0.0}  # time in publish() and in decoding, since reset
        self.session = None
        self.bus: ZenohBus | None = None

    def __enter__(self) -> "Node":
        self.session = zenoh.open(self.config)
        self.bus = ZenohBus(self.session, self.run_id)
        return self

    def __exit__(self, *exc) -> None:
        self.rejects.flush()  # report rejections not yet logged
        if self.bus is not None:
            self.bus.close()
        if self.session is not None:
            self.session.close()

    def publish(self, msg) -> None:
        t0 = time.perf_counter()
        self.bus.publish(msg.key(), codec.encode(msg))
        self.spent["publish_s"] += time.perf_counter() - t0

    def receive(self, timeout: float, block_on: str | None = None) -> Message | Liveliness | None:
        """The next inbound event, waiting up to `timeout` s (0: only one already queued);
        None if none came (or the wait was woken). `block_on`: the subscribed key the wait
        blocks on, the one expected next. A malformed message is counted, logged
        (rate-limited) and skipped; a liveliness change is noted in `alive` first."""
        deadline = time.monotonic() + timeout
        while True:
            ev = self.bus.get(max(0.0, deadline - time.monotonic()), block_on)
            if ev is None:
                return None
            kind, key, payload = ev
            if kind == ALIVE:
                (self.alive.add if payload else self.alive.discard)(key)
                return Liveliness(key, payload)
            t0 = time.perf_counter()
            msg = self.decoder.try_decode(payload, self.rejects, key)
            self.spent["decode_s"] += time.perf_counter() - t0
            if msg is not None:
                return Message(key, msg, len(payload))

    def take_until(self, handle: Callable, done: Callable[[], bool] | None = None, deadline: float = math.inf,
                   block_on: str | None = None) -> bool:
        """Hand every inbound event to handle(event) until done() or the deadline
        (time.monotonic() s); whether done."""
        while True:
            if done is not None and done():
                return True
            left = deadline - time.monotonic()
            if left <= 0:
                return False
            ev = self.receive(min(left, MAX_WAIT_S), block_on)
            if ev is not None:
                handle(ev)

    def take_queued(self, handle: Callable) -> None:
        """Hand every event already queued to handle(event), without waiting."""
        while (ev := self.receive(0)) is not None:
            handle(ev)

    def take_spent(self) -> dict:
        """The time in publish() and in decoding since the last call, and reset it."""
        spent, self.spent = self.spent, dict.fromkeys(self.spent, 0.0)
        return spent

    def wait_for_return(self, name: str, who: str, tick: int, timeout: float, handle: Callable,
                        done: Callable[[], bool] | None = None, block_on: str | None = None) -> bool:
        """Peer `name` went before the run's last tick (`who` last heard of tick `tick`):
        most often a cut link (across machines the lease runs out on both sides), and the
        peer comes back with the link. Say so, then hand the events to handle(event) until
        done() (default: its token is back), at most `timeout` s; whether it came back."""
        log.warning("%s: the %s is gone after tick %d of %d; waiting up to %g s for it to come back",
                    who, name, tick, self.scenario.ticks, timeout)
        return self.take_until(handle, done or (lambda: name in self.alive), time.monotonic() + timeout, block_on)

    def wait_for_peers(self, names, timeout: float, handle: Callable | None = None) -> None:
        """Block until every name in `names` has a liveliness token, or raise PeersMissing
        naming who is awaited, since when, and what was seen; the events meanwhile go to
        handle(event)."""
        names, since = set(names), time.strftime("%H:%M:%S")
        if not self.take_until(handle or (lambda ev: None), lambda: names <= self.alive, time.monotonic() + timeout):
            raise PeersMissing(self.missing_peers(names, timeout, since))

    def missing_peers(self, names: set[str], timeout: float, since: str) -> str:
        """What a wait for `names` that timed out saw: who is still missing, who came, the
        links open, the endpoints this peer connects to."""
        def listing(found) -> str:
            found = sorted(found, key=liveliness.people_order)
            more = f" and {len(found) - 12} more" if len(found) > 12 else ""
            return ", ".join(map(liveliness.describe, found[:12])) + more

        missing, seen = names - self.alive, names & self.alive
        links = len(list(self.session.info.peers_zid())) if self.session is not None else 0
        connect = self.connect or ["none (the others connect to this peer)"]
        return (f"waited {timeout:g} s, since {since}, for {listing(missing)}: no liveliness token of "
                f"{'it' if len(missing) == 1 else 'them'} came; seen {len(seen)} of {len(names)} awaited"
                f"{' (' + listing(seen) + ')' if seen else ''}; {links} Zenoh link(s) open; connecting to "
                f"{', '.join(connect)}. A peer that never shows is not running, or no link reaches it "
                f"(its endpoint, or credentials of another run)")
