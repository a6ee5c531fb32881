"""The Zenoh transport of the distributed runtime: a loopback-safe peer configuration and
ZenohBus, one process's publish/subscribe view of a run.

Keys are relative to the run (`best/2`, `control/*`); the bus prefixes `cpso/<run_id>/`,
so two runs on one machine never mix.
"""

from __future__ import annotations

import json
import os
import queue

import zenoh

ALIVE = "alive"  # an inbound event: ("alive", name, is_alive)
MESSAGE = "msg"  # an inbound event: ("msg", relative key, payload bytes)

# Zenoh's async pools with one worker each (unless the user set ZENOH_RUNTIME): a run puts
# 4-25 peers on a 2-core machine, and their default thread pools only fight over the cores.
# Measured on the paper scenario: 56-63 ms per control step against 61-63 ms by default.
ZENOH_RUNTIME = ("(rx: (handover: app), net: (handover: app), acc: (handover: app), "
                 "app: (worker_threads: 1), tx: (worker_threads: 1))")


def configure_zenoh_runtime() -> None:
    """Call before the first session opens (and before spawning peers, which inherit it)."""
    os.environ.setdefault("ZENOH_RUNTIME", ZENOH_RUNTIME)


def zenoh_config(listen: str | None, connect=(), lease_ms: int = 1000) -> zenoh.Config:
    """A peer config from explicit keys: no multicast scouting (the default would announce
    the peer on the external interface), no scouting delay (it stalls open() by 500 ms).

    listen/connect are Zenoh endpoints such as tcp/127.0.0.1:7447 (the launcher hands out
    127.0.0.1 ones; other hosts only when a user passes them). The lease bounds how long a
    frozen peer stays alive: a killed peer's link closes and it is gone in milliseconds, a
    frozen one (SIGSTOP) only when its lease runs out.
    """
    conf = {
        "mode": "peer",
        "listen": {"endpoints": [listen] if listen else []},
        "connect": {"endpoints": list(connect),
                    "retry": {"period_init_ms": 50, "period_max_ms": 500, "period_increase_factor": 1.5}},
        "scouting": {"multicast": {"enabled": False}, "delay": 0, "gossip": {"enabled": True}},
        "transport": {"link": {"tx": {"lease": lease_ms}, "rx": {"max_message_size": 1 << 20}}},
    }
    return zenoh.Config.from_json5(json.dumps(conf))


class ZenohBus:
    """One process's view of a run over a Zenoh session.

    Zenoh callbacks only enqueue raw events on one SimpleQueue; the process's main thread
    takes them with `get(timeout)`, decodes and acts, so the PSO loop never runs on
    Zenoh's receive thread. Every put uses congestion control BLOCK: the transport never
    drops silently; losses come from the fault model only.
    """

    def __init__(self, session, run_id: str):
        self.session, self.run_id = session, run_id
        self.prefix = f"cpso/{run_id}/"
        self.inbound: queue.SimpleQueue = queue.SimpleQueue()
        self._publishers: dict[str, object] = {}
        self._keep: list = []  # declared subscribers and tokens, alive as long as the bus

    def subscribe(self, key: str) -> None:
        put, cut = self.inbound.put, len(self.prefix)
        if "*" in key:
            def on_sample(s):
                put((MESSAGE, str(s.key_expr)[cut:], s.payload.to_bytes()))
        else:  # an exact key: no need to build the key's string for every sample
            def on_sample(s):
                put((MESSAGE, key, s.payload.to_bytes()))
        self._keep.append(self.session.declare_subscriber(self.prefix + key, on_sample))

    def watch_alive(self, pattern: str = "alive/**") -> None:
        """Enqueue (ALIVE, name, True/False) as liveliness tokens under `pattern` come and go."""
        put, cut, kinds = self.inbound.put, len(self.prefix) + len("alive/"), zenoh.SampleKind
        sub = self.session.liveliness().declare_subscriber(
            self.prefix + pattern,
            lambda s: put((ALIVE, str(s.key_expr)[cut:], s.kind == kinds.PUT)), history=True)
        self._keep.append(sub)

    def declare_alive(self, name: str) -> None:
        self._keep.append(self.session.liveliness().declare_token(f"{self.prefix}alive/{name}"))

    def publish(self, key: str, payload: bytes) -> None:
        pub = self._publishers.get(key)
        if pub is None:
            pub = self._publishers[key] = self.session.declare_publisher(
                self.prefix + key, congestion_control=zenoh.CongestionControl.BLOCK)
        pub.put(payload)

    def get(self, timeout: float | None):
        """The next inbound event, or None after `timeout` seconds (0: only one already queued)."""
        try:
            return self.inbound.get(timeout=timeout) if timeout is None or timeout > 0 \
                else self.inbound.get_nowait()
        except queue.Empty:
            return None
