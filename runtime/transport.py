"""The Zenoh transport of the distributed runtime: a loopback-safe peer configuration and
ZenohBus, one process's publish/subscribe view of a run.

Keys are relative to the run (`best/2`, `control/*`); the bus prefixes `cpso/<run_id>/`,
so two runs on one machine never mix.

Receiving is on the process's main thread, without Python callbacks on the hot path:
every subscriber has a Zenoh FIFO channel, filled by Zenoh's own receive thread without
the GIL, and `ZenohBus.get` takes samples from them. A Python callback instead runs on a
thread of its own that must take the GIL, and a queue to the main thread adds a second
wake-up. Measured on a 2-core machine (ping-pong of 220-byte messages between two
processes, median round trip): callback and queue 157-225 us, channels 105-150 us; the
paper scenario's distributed control step went from 63 to 47 ms.

A channel has no timeout, so a wait blocks on one channel (the one the caller expects
next) and two things wake it early: an alarm thread at the wait's deadline, and a change
of liveliness. Each wakes the blocked channel with a local sample (never sent off the
process) carrying this bus's random nonce, which `get` recognises and discards.
"""

from __future__ import annotations

import collections
import json
import math
import os
import secrets
import threading
import time

import zenoh

from broker_free_sim.validation import LIMITS
from runtime import liveliness

ALIVE = "alive"  # an inbound event: ("alive", name, is_alive)
MESSAGE = "msg"  # an inbound event: ("msg", relative key, payload bytes)
CHANNEL_SIZE = 4096  # samples a subscriber's channel holds; a full one holds Zenoh's receive thread back
POLL_S = 0.005  # the longest block on one of several channels when the caller expects none in particular

# Zenoh's async pools with one worker each (unless the user set ZENOH_RUNTIME): a run puts
# 4-25 peers on a 2-core machine, and their default thread pools only fight over the cores.
# Measured on the paper scenario: 56-63 ms per control step against 61-63 ms by default;
# handing the receive tasks over to the app thread as well: 52.8-62.6 ms against
# 60.6-71.4 ms without (3 runs each, alternated). Across machines the hand-over stalled
# the whole session through a cut link, so the scripts of runtime/hosts.py leave it out.
ZENOH_RUNTIME = ("(rx: (handover: app), net: (handover: app), acc: (handover: app), "
                 "app: (worker_threads: 1), tx: (worker_threads: 1))")


def configure_zenoh_runtime() -> None:
    """Call before the first session opens (and before spawning peers, which inherit it)."""
    os.environ.setdefault("ZENOH_RUNTIME", ZENOH_RUNTIME)


def zenoh_config(listen: str | None, connect=(), lease_ms: int = 1000, credentials=None,
                 access: dict | None = None) -> zenoh.Config:
    """A peer config from explicit keys: no multicast scouting (the default would announce
    the peer on the external interface), no scouting delay (it stalls open() by 500 ms).

    listen/connect are Zenoh endpoints such as tcp/127.0.0.1:7447 (the launcher hands out
    127.0.0.1 ones; other hosts only when a user passes them). The lease bounds how long a
    frozen peer stays alive: a killed peer's link closes and it is gone in milliseconds, a
    frozen one (SIGSTOP) only when its lease runs out. Gossip scouting is off: a peer
    links only to the endpoints it is given and to those that connect to it, so a run's
    links follow its graph (runtime/topology.py); with gossip on, every peer would link to
    every peer it hears of, a full mesh that did not come up at 48 robots. With `credentials`
    (runtime.credentials) the peer speaks mutual TLS only (tls/ endpoints) and applies
    the run's `access` control rules; without, plain TCP and no rules (--insecure).

    No shared memory: a run's messages (at most a few kB) gain nothing from it, and each
    restarted agent left its segments mapped in the plant (about 20 MB a restart in a soak)
    and files in /dev/shm after the run.

    Not used: Zenoh's low-latency transport (transport/unicast/lowlatency). It shortened
    the paper scenario's step by about 10 % here, but with it 25 peers started together
    (a ring of 24 robots) formed an incomplete mesh, 10-15 peers missing links after
    15 s in two tries of two, against a full mesh every time without it (Zenoh 1.10.2).
    """
    conf = {
        "mode": "peer",
        "listen": {"endpoints": [listen] if listen else []},
        "connect": {"endpoints": list(connect),
                    "retry": {"period_init_ms": 50, "period_max_ms": 500, "period_increase_factor": 1.5}},
        "scouting": {"multicast": {"enabled": False}, "delay": 0, "gossip": {"enabled": False}},
        "transport": {"link": {"tx": {"lease": lease_ms}, "rx": {"max_message_size": LIMITS.message_bytes}},
                      "shared_memory": {"enabled": False}},
    }
    if credentials is not None:
        conf["transport"]["link"].update(protocols=["tls"], tls=credentials.tls())
        conf["access_control"] = access
    return zenoh.Config.from_json5(json.dumps(conf))


class Alarm:
    """A thread that calls `fire()` once the earliest armed time has passed."""

    def __init__(self, fire):
        self.fire, self.at, self.closed = fire, math.inf, False
        self.cond = threading.Condition()
        self.thread = threading.Thread(target=self._run, name="zenoh-bus-alarm", daemon=True)
        self.thread.start()

    def arm(self, at: float) -> None:
        with self.cond:
            if at < self.at:
                self.at = at
                self.cond.notify()

    def close(self) -> None:
        with self.cond:
            self.closed = True
            self.cond.notify()
        self.thread.join(1.0)

    def _run(self) -> None:
        with self.cond:
            while not self.closed:
                left = self.at - time.monotonic()
                if left > 0:
                    self.cond.wait(None if math.isinf(left) else left)
                    continue
                self.at = math.inf
                self.cond.release()
                try:
                    self.fire()
                finally:
                    self.cond.acquire()


class ZenohBus:
    """One process's view of a run over a Zenoh session (see the module docstring).

    Every put uses congestion control BLOCK: the transport never drops silently; losses
    come from the fault model only. `close()` before the session closes.

    Unlike the in-process LocalBus (broker_free_sim/bus.py), which pushes message objects
    to callbacks inside publish, this bus carries bytes and is pulled: the owner's loop
    calls `get` and decodes what it takes (runtime/node.py), so nothing runs behind its back.
    """

    def __init__(self, session, run_id: str):
        self.session, self.run_id = session, run_id
        self.prefix = f"cpso/{run_id}/"
        self._channels: list[tuple[str, str, object]] = []  # (relative key, key of its wake-ups, subscriber)
        self._next = 0  # the channel to look at first: taken in turn, none starves
        self._publishers: dict[str, object] = {}
        self._alive = collections.deque()  # liveliness changes (name, is_alive), from Zenoh's thread
        self._keep: list = []  # the liveliness subscriber, alive as long as the bus
        self._tokens: dict[str, object] = {}  # the liveliness tokens declared, by name
        self._wake = b"\xc1wake" + secrets.token_bytes(8)  # 0xc1: never the start of a msgpack message
        self._blocked: str | None = None  # the full key of the channel the main thread waits on
        self._alarm = Alarm(self._wake_up)

    def subscribe(self, key: str) -> None:
        sub = self.session.declare_subscriber(self.prefix + key, zenoh.handlers.FifoChannel(CHANNEL_SIZE))
        self._channels.append((key, self.prefix + key.replace("*", "wake"), sub))  # a key the subscriber matches

    def watch_alive(self, pattern: str = liveliness.EVERY) -> None:
        """Note ALIVE events as liveliness tokens under `pattern` come and go (history included)."""
        cut, put_kind = len(self.prefix) + len(liveliness.PREFIX), zenoh.SampleKind.PUT

        def changed(s):  # on Zenoh's thread: note it and wake the main thread, nothing more
            self._alive.append((str(s.key_expr)[cut:], s.kind == put_kind))
            self._wake_up()
        self._keep.append(self.session.liveliness().declare_subscriber(self.prefix + pattern, changed, history=True))

    def declare_alive(self, name: str) -> None:
        if name not in self._tokens:
            self._tokens[name] = self.session.liveliness().declare_token(self.prefix + liveliness.key(name))

    def retract_alive(self, name: str) -> None:
        """Undeclare a token declared here (a robot of a process of several that stops)."""
        token = self._tokens.pop(name, None)
        if token is not None:
            token.undeclare()

    def publish(self, key: str, payload: bytes) -> None:
        pub = self._publishers.get(key)
        if pub is None:
            pub = self._publishers[key] = self.session.declare_publisher(
                self.prefix + key, congestion_control=zenoh.CongestionControl.BLOCK)
        pub.put(payload)

    def get(self, timeout: float, block_on: str | None = None):
        """The next inbound event, or None after `timeout` s (0: only one already queued) or
        a wake-up. A wait blocks on the channel of `block_on` (a subscribed key), else the first."""
        ev = self._take()
        if ev is not None or timeout <= 0 or not self._channels:
            return ev
        if block_on is None and len(self._channels) > 1:
            timeout = min(timeout, POLL_S)  # a sample may come on a channel other than the one blocked on
        key, wake_key, sub = next((c for c in self._channels if c[0] == block_on), self._channels[0])
        self._blocked = wake_key
        try:
            ev = self._take()  # a change noted before _blocked was set woke nobody: look once more
            if ev is not None:
                return ev
            self._alarm.arm(time.monotonic() + timeout)
            return self._event(key, sub.recv())
        finally:
            self._blocked = None

    def close(self) -> None:
        self._alarm.close()

    def _take(self):
        """An event already queued: a liveliness change, else a sample, channels in turn."""
        if self._alive:
            return (ALIVE, *self._alive.popleft())
        n = len(self._channels)
        for i in range(n):
            key, _, sub = self._channels[(self._next + i) % n]
            sample = sub.try_recv()
            while sample is not None:
                ev = self._event(key, sample)
                if ev is not None:
                    self._next = (self._next + i + 1) % n
                    return ev
                sample = sub.try_recv()
        return None

    def _event(self, key: str, sample):
        payload = sample.payload.to_bytes()
        if payload == self._wake:
            return None
        return (MESSAGE, str(sample.key_expr)[len(self.prefix):] if "*" in key else key, payload)

    def _wake_up(self) -> None:
        """Wake the main thread if it waits on a channel (from the alarm or Zenoh's thread)."""
        blocked = self._blocked
        if blocked is not None:
            self.session.put(blocked, self._wake, allowed_destination=zenoh.Locality.SESSION_LOCAL)
