"""What every distributed process shares: its Zenoh session, the wait for messages and
peers, and decoding of untrusted messages.

A process opens its session with `with Node(...) as node:` so the session is closed on
every path: a subscriber still declared at interpreter exit hangs the process forever.
"""

from __future__ import annotations

import logging
import math
import time
from typing import Callable

import zenoh

from broker_free_sim import codec
from runtime.credentials import access_control
from runtime.transport import ALIVE, ZenohBus, zenoh_config

log = logging.getLogger("formation-mpc")
MAX_WAIT_S = 1.0  # the longest single wait for an event: a stop is always noticed within it


class PeersMissing(RuntimeError):
    """The peers a process needs did not show up in time."""


class Node:
    """A Zenoh peer in run `run_id`: decodes inbound messages and tracks who is alive.

    `on_alive(name, alive)`, when set, is called as liveliness tokens come and go.
    """

    def __init__(self, scenario, run_id: str, listen: str | None, connect, credentials=None, lease_ms: int = 1000):
        """credentials: this role's (runtime.credentials); None: an unauthenticated peer (--insecure)."""
        self.scenario, self.run_id = scenario, run_id
        self.authenticated = credentials is not None
        access = None if credentials is None else access_control(run_id, scenario.neighbours)
        self.config = zenoh_config(listen, connect, lease_ms, credentials, access)
        self.decoder = codec.Decoder.for_scenario(scenario, run_id)
        self.rejects = codec.RejectLog()
        self.alive: set[str] = set()
        self.on_alive: Callable[[str, bool], None] | None = None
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
        self.bus.publish(msg.key(), codec.encode(msg, self.run_id))
        self.spent["publish_s"] += time.perf_counter() - t0

    def pump(self, handle, timeout: float, prefer: str | None = None) -> bool:
        """Wait up to `timeout` s (0: no wait) for the next event: hand a valid message to
        handle(key, msg), note a liveliness change; a malformed message is counted, logged
        (rate-limited) and dropped. `prefer`: the subscribed key a wait blocks on (the one
        expected next). Whether there was an event."""
        ev = self.bus.get(timeout, prefer)
        if ev is None:
            return False
        kind, key, payload = ev
        if kind == ALIVE:
            (self.alive.add if payload else self.alive.discard)(key)
            if self.on_alive is not None:
                self.on_alive(key, payload)
            return True
        t0 = time.perf_counter()
        msg = self.decoder.try_decode(payload, self.rejects, key)
        self.spent["decode_s"] += time.perf_counter() - t0
        if msg is not None:
            handle(key, msg)
        return True

    def take_spent(self) -> dict:
        """The time in publish() and in decoding since the last call, and reset it."""
        spent, self.spent = self.spent, dict.fromkeys(self.spent, 0.0)
        return spent

    def pump_until(self, handle, done: Callable[[], bool] | None = None, deadline: float = math.inf,
                   wake: Callable[[float], float | None] | None = None,
                   prefer: Callable[[], str | None] | None = None) -> bool:
        """Take events (see `pump`) until done() or the deadline (time.monotonic() s); whether done.

        wake(now), if given, runs before every check and returns the next time it must run
        again (the release of a delayed message), or None. prefer(), if given, names the
        key expected next.
        """
        while True:
            now = time.monotonic()
            due = wake(now) if wake is not None else None
            if done is not None and done():
                return True
            if now >= deadline:
                return False
            until = deadline if due is None else min(deadline, due)
            self.pump(handle, min(until - now, MAX_WAIT_S), prefer() if prefer is not None else None)

    def drain(self, handle) -> None:
        """Take every event already queued, without waiting."""
        while self.pump(handle, 0):
            pass

    def wait_for_peers(self, names, timeout: float, handle=None) -> None:
        """Block until every name in `names` has a liveliness token, or raise PeersMissing."""
        names = set(names)
        if not self.pump_until(handle or (lambda key, msg: None), lambda: names <= self.alive,
                               time.monotonic() + timeout):
            missing = ", ".join(sorted(names - self.alive))
            raise PeersMissing(f"peers not seen within {timeout:g} s: {missing}")
