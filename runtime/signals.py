"""Signals and parent death, for every process the project starts (no Zenoh here).

SIGTERM and SIGINT raise `Shutdown` on the main thread, so that a process writes what
it has done and closes its session on the way out. A child started by the launcher also
gets SIGTERM when its parent dies (Linux parent-death signal), so none is orphaned.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import signal


class Shutdown(BaseException):
    """SIGTERM or SIGINT: stop, clean up, write what was done."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def install_signal_handlers() -> None:
    """The first SIGTERM/SIGINT raises Shutdown; later ones are ignored, so that the
    clean-up they started (writing the outputs, closing the session) is not cut short.
    A process stuck in its clean-up still ends: its parent follows up with SIGKILL."""
    state = {"stopping": False}

    def handler(signum, frame):
        if not state["stopping"]:
            state["stopping"] = True
            raise Shutdown(signum)
    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)


@contextlib.contextmanager
def shutdown_on_signals():
    """install_signal_handlers() for a block; the previous handlers afterwards."""
    previous = {s: signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGINT)}
    install_signal_handlers()
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)


def die_with_parent(parent_pid: int | None) -> None:
    """Ask the kernel for SIGTERM when the launcher dies (no orphans, even after SIGKILL)."""
    if parent_pid is None:
        return
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except OSError:
        pass
    if os.getppid() != parent_pid:  # the parent died before prctl took effect
        raise Shutdown(signal.SIGTERM)
