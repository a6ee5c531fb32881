"""The names of a run's liveliness tokens (Zenoh keys `alive/<name>` under the run's
prefix): who is up, and who is ready.

A role declares its name once its subscribers are up (whoever sees the token can reach
them), then `<name>/ready` once it has found the peers it needs: agent j as "j" and
"j/ready", the plant as "plant", the logger as "logger" and "logger/ready". A process of
several agents declares its role ("agents:0-3", "agents:0-3/ready") and each of its
robots' tokens. The plant waits
for every agent's and (when told) the logger's ready token; an agent waits for the plant
and its neighbours; a token that goes away is a process gone (or a link cut).
"""

from __future__ import annotations

PREFIX = "alive/"  # the key of name n is PREFIX + n
EVERY = PREFIX + "**"  # the pattern that watches them all
PLANT, LOGGER = "plant", "logger"


def agent(robot: int) -> str:
    return str(robot)


def process(role: str) -> str:
    """The token of an agent process of several robots (its role, agents:<a>-<b>): up as long
    as the process is, whichever of its robots run (each robot's own token goes and comes
    with its kills and restarts)."""
    return role


def ready(name: str) -> str:
    """The token a role declares once it has found its peers."""
    return f"{name}/ready"


def agent_ready(robot: int) -> str:
    return ready(agent(robot))


def robot_of(name: str) -> int | None:
    """The robot of an agent's up token ("j"); None for any other token."""
    return int(name) if name.isdigit() else None


def people_order(name: str) -> tuple:
    """A sort key: the agents by robot, then the other roles by name."""
    robot = robot_of(name.partition("/")[0])
    return (robot is None, robot or 0, name)


def describe(name: str) -> str:
    """A token for people: "agent 3 ready", "plant"."""
    role, _, is_ready = name.partition("/")
    return (f"agent {role}" if role.isdigit() else role) + (" ready" if is_ready else "")


def key(name: str) -> str:
    return PREFIX + name
