"""LocalBus: publish/subscribe in memory, in one process (the in-process runtime).

Keys are relative to the run (`best/2`, `control/*`), as on the Zenoh bus of the
distributed runtime (runtime/transport.py). A subscriber's callback gets the message
object; `*` matches one key segment and `**` any number of them.
"""

from __future__ import annotations

from collections import defaultdict
from typing import Callable


def key_matches(pattern: str, key: str) -> bool:
    p, k = pattern.split("/"), key.split("/")
    if "**" in p:
        i = p.index("**")
        return len(k) >= i and _segments_match(p[:i], k[:i])
    return len(p) == len(k) and _segments_match(p, k)


def _segments_match(p, k):
    return all(a == "*" or a == b for a, b in zip(p, k))


class LocalBus:
    """Synchronous in-memory bus: publish calls every matching subscriber at once.

    Its interface differs from ZenohBus's (runtime/transport.py) on purpose. Here delivery
    is pushed: `publish(message)` hands the message object itself to every callback before
    it returns, with no encoding (nothing untrusted crosses one process), so an in-process
    run is deterministic by construction. ZenohBus is pulled: `publish(key, bytes)`, and
    each process takes its inbound bytes as events from its own loop and decodes them
    (runtime/node.py). What both runtimes share is above the buses: the inbox
    (broker_free_sim/inbox.py) decides, in simulated time, which message a robot holds.
    """

    def __init__(self):
        self._subs: list[tuple[str, Callable]] = []
        self._by_key: dict[str, list[Callable]] = defaultdict(list)
        self._resolved: set[str] = set()

    def subscribe(self, pattern: str, callback: Callable) -> None:
        self._subs.append((pattern, callback))
        self._by_key.clear()
        self._resolved.clear()

    def publish(self, message) -> None:
        """Hand `message` to every subscriber of its key (message.key())."""
        for cb in self._subscribers(message.key()):
            cb(message)

    def heard(self, key: str) -> bool:
        """Whether anyone subscribes to `key` (a publisher may skip making a message no one reads)."""
        return bool(self._subscribers(key))

    def _subscribers(self, key: str) -> list[Callable]:
        if key not in self._resolved:
            self._by_key[key] = [cb for p, cb in self._subs if key_matches(p, key)]
            self._resolved.add(key)
        return self._by_key[key]
