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


def die_with_parent(launcher_pid: int | None) -> None:
    """Ask the kernel for SIGTERM when this process's parent dies (no orphans, even after
    SIGKILL). The parent is the launcher itself, or the launcher's fork server
    (runtime/launcher.py), which ends as soon as the launcher does."""
    if launcher_pid is None:
        return
    term_with_parent()
    parent = os.getppid()
    if launcher_pid not in (parent, parent_of(parent)):  # the parent died before prctl took effect
        raise Shutdown(signal.SIGTERM)


def term_with_parent() -> None:
    """SIGTERM for this process when its parent (thread) ends: Linux's parent-death signal."""
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except OSError:
        pass


def parent_of(pid: int) -> int | None:
    """The parent of process `pid` (None once it is gone)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return int(f.read().rsplit(")", 1)[1].split()[1])  # after the name, which may hold spaces
    except (OSError, ValueError, IndexError):
        return None
