"""Which roles of a run link to which: the links follow the graph, not every pair.

Zenoh peers do not forward for each other (peer-to-peer routing), so every flow of data
needs a direct link between its publisher and its subscriber:
- agent j and the plant: j's state out, j's control and telemetry in;
- agent j and its graph neighbours: the bests, both ways along an edge (an edge inside
  one agent process, `--agents-per-process`, needs no link);
- the logger and every other role: it records the states, the controls, the telemetry
  and the plant's tick records.
That is all a run needs. Gossip scouting is off (runtime/transport.py), so no peer links
to a peer it was told of: a run of N robots on a ring has 3N + 1 links (a plant and a
logger), where a full mesh of its N + 2 roles has (N + 2)(N + 1)/2, 1,225 at N = 48.

Each link is made once, by the role later in the order the roles start (`connects`: on one
machine `roles()`, plant, agents in order, logger; across machines the hosts file's order):
it connects to the earlier end's endpoint, retrying until that end is up. A role that
comes back (a restarted agent) connects to all the roles it links to, whatever their order.
"""

from __future__ import annotations

import shutil
import subprocess

from runtime.credentials import roles as roles_of_run
from runtime.groups import agent_groups, role_of


def peers(neighbours, logger: bool = True, groups=None) -> dict[str, list[str]]:
    """Every role of a run (graph `neighbours`, robot j's list at index j; `groups`: the
    robots of each agent process, runtime/groups.py, default one per robot) and the roles
    it links to, in roles() order. Two robots in one process need no link."""
    n = len(neighbours)
    groups = agent_groups(n) if groups is None else groups
    linked = {role: set() for role in roles_of_run(n, logger, groups)}
    holder = {j: role_of(g) for g in groups for j in g}

    def link(a: str, b: str) -> None:
        if a != b:
            linked[a].add(b)
            linked[b].add(a)

    for j in range(n):
        link(holder[j], "plant")
        for i in neighbours[j]:  # the bests of i go to j: one link per edge, whichever way it runs
            link(holder[j], holder[i])
    if logger:
        for role in linked:
            if role != "logger":
                link("logger", role)
    order = {role: k for k, role in enumerate(linked)}
    return {role: sorted(others, key=order.__getitem__) for role, others in linked.items()}


def connects(neighbours, logger: bool = True, order=None, groups=None) -> dict[str, list[str]]:
    """Every role and the roles it connects to: the ones it links to that come before it
    in `order` (each link made once, by its later end), in roles() order. `order`: the
    order the roles start in, every role of the run once (default roles(); across hosts
    the hosts file's, runtime/hosts.py)."""
    linked = peers(neighbours, logger, groups)
    order = list(linked) if order is None else list(order)
    if sorted(order) != sorted(linked):
        raise ValueError(f"connects: the order {order} is not the run's roles {list(linked)}")
    rank = {role: k for k, role in enumerate(order)}
    return {role: [r for r in linked[role] if rank[r] < rank[role]] for role in order}


def full_mesh(roles) -> dict[str, list[str]]:
    """Every role and the roles it connects to in a full mesh (every pair linked, whatever
    the graph; the comparison of bench/scale.py): all the roles before it in `roles`."""
    roles = list(roles)
    return {role: roles[:k] for k, role in enumerate(roles)}


def link_count(neighbours, logger: bool = True, groups=None) -> int:
    return sum(len(c) for c in connects(neighbours, logger, groups=groups).values())


def established_links(endpoints: dict[str, str], pids: dict[str, int]) -> int | None:
    """A diagnostic for tests and benchmarks on one machine. Pairs of the run's roles joined by an established loopback TCP connection (ss), or
    None where ss is missing: each connection counted at its connecting end, a socket of
    one role whose peer is another role's listening endpoint (a connecting socket's own
    port may be one that free_ports handed to a role not yet listening: not its owner)."""
    if shutil.which("ss") is None:
        return None
    listening = {ep.split("/", 1)[1]: role for role, ep in endpoints.items()}
    role_of = {pid: role for role, pid in pids.items()}
    out = subprocess.run(["ss", "-Htnp", "state", "established"], capture_output=True, text=True).stdout
    pairs = set()
    for line in out.splitlines():
        words = line.split()
        if len(words) >= 5 and "pid=" in words[4]:
            role = role_of.get(int(words[4].split("pid=")[1].split(",")[0]))
            local, peer = words[2], words[3]
            if role is not None and peer in listening and listening.get(local) != role and listening[peer] != role:
                pairs.add(frozenset((role, listening[peer])))
    return len(pairs)
