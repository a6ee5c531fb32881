"""How much memory a process of a run has held at most (its peak resident set), so that a
user can plan a larger run: each role reports its own in summary.json (`peak_rss_mb`)."""

from __future__ import annotations

import resource


def peak_rss_mb(pid: int | None = None) -> float | None:
    """The peak resident memory, MB, of this process or of process `pid` (None once it is gone)."""
    if pid is None:
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # kB on Linux
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return None
