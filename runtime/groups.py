"""Which robots each agent process holds: `--agents-per-process K` (network.agents_per_process).

The robots go to the agent processes in blocks of K consecutive ids: robots 0..K-1 to the
first, K..2K-1 to the second, and so on (the last may hold fewer). A process of one robot
is the role `agent:<j>`, one of several `agents:<first>-<last>`. K = 1, the default, is
one process per robot, the shape the distributed runtime was made for; a larger K runs
a group's robots in one process, their generations in one compiled call (agents/team.py),
and their links to each other in memory, under the same link model as any other link. A
run is the same for every K, bit for bit (tests/test_distributed.py).
"""

from __future__ import annotations

import re

_GROUP = re.compile(r"agents:(\d+)-(\d+)")


def agent_groups(robots: int, per_process: int = 1) -> list[tuple[int, ...]]:
    """The robots of each agent process, in order."""
    k = max(1, int(per_process))
    return [tuple(range(a, min(a + k, robots))) for a in range(0, robots, k)]


def groups_of(scenario) -> list[tuple[int, ...]]:
    """The scenario's agent processes (network.agents_per_process)."""
    return agent_groups(scenario.robots, scenario.network.agents_per_process)


def role_of(group) -> str:
    """The role name of the process that holds `group` (robot ids, consecutive)."""
    group = tuple(group)
    return f"agent:{group[0]}" if len(group) == 1 else f"agents:{group[0]}-{group[-1]}"


def agent_roles(groups) -> list[str]:
    return [role_of(g) for g in groups]


def robots_of(role: str) -> tuple[int, ...] | None:
    """The robots an agent role holds (by its name alone); None for the plant, the logger
    or a name that is no agent role."""
    if role.startswith("agent:") and role[6:].isdigit():
        return (int(role[6:]),)
    m = _GROUP.fullmatch(role)
    if m and int(m[1]) < int(m[2]):
        return tuple(range(int(m[1]), int(m[2]) + 1))
    return None


def role_of_robot(groups, robot: int) -> str:
    """The role of the process that holds `robot`."""
    for g in groups:
        if robot in g:
            return role_of(g)
    raise ValueError(f"robot {robot} is in no agent process")
