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


def own_share_mb(pid: int | None = None) -> dict[str, float] | None:
    """The memory that is this process's own (`uss`: its private pages) and its fair share
    (`pss`: private pages plus each shared page divided by the processes sharing it), MB,
    of this process or of `pid` (None once it is gone). Roles forked from one fork server
    share its modules and kernels, so their resident sets (RSS) count those pages once per
    role: the sum of PSS over a run's processes is the memory the run holds, and USS is
    what one more robot adds. Reading /proc/PID/smaps_rollup walks every page (about 7 ms
    for a 200 MB process here): measure it once, not every tick."""
    try:
        with open(f"/proc/{'self' if pid is None else pid}/smaps_rollup") as f:
            kb = {name: int(value.split()[0]) for name, _, value in map(lambda line: line.partition(":"), f)
                  if value.strip().endswith(" kB")}  # the first line is the address range
    except (OSError, ValueError):
        return None
    return {"uss": round((kb.get("Private_Clean", 0) + kb.get("Private_Dirty", 0)) / 1024, 1),
            "pss": round(kb.get("Pss", 0) / 1024, 1)}
