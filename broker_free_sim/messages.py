"""The messages of a run, each declared once.

A message is a frozen dataclass; every field carries a `spec` in its metadata saying what
it holds on the wire: its type, its shape and its bounds. The codec (`codec.py`) derives
the wire keys (the field names), the encoding and every check of untrusted bytes from
these declarations; `key()` gives the bus key a message travels on: its TOPIC, and its
robot's id for a robot's message. Adding a field is
one line here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from typing import ClassVar

import numpy as np

SCHEMA_VERSION = 3  # 3: no run id in the body (the key carries it), so a message's size is the same in every run


# ---------------------------------------------------------------- field specs
# Shape dimensions: an int; a limit of the run ("robots", "plan_len", "horizon", "links");
# "<=limit" (any length up to it); "=field" (the length of an earlier field); "neighbours_of_robot"
# (how many neighbours the message's robot has); None (any length, capped). Limits come
# from the scenario: robots, plan_len, horizon (N), links (directed neighbour links),
# generations, particles, v_max, omega_max.


@dataclass(frozen=True)
class Int:
    """An int >= lo; `below` a limit (a robot id) or `upto` one (a generation)."""

    lo: int = 0
    below: str | None = None
    upto: str | None = None


@dataclass(frozen=True)
class Real:
    """A finite float; `bound`: |x| <= that limit; NaN allowed (for "none") if `nan`, or only
    at generation 0 if `nan_at_start`."""

    nonneg: bool = False
    bound: str | None = None
    nan_at_start: bool = False
    nan: bool = False


@dataclass(frozen=True)
class Bool:
    """A bool."""


@dataclass(frozen=True)
class Floats:
    """A float64 array of `shape`, finite (NaN allowed, for "none", if `nan`); non-negative if `nonneg`."""

    shape: tuple
    nonneg: bool = False
    nan: bool = False


@dataclass(frozen=True)
class Ints:
    """An int64 array of `shape` with values in [lo, hi]; `robot_ids`: distinct robots other than the sender."""

    shape: tuple
    lo: int = 0
    hi: int | None = None
    robot_ids: bool = False


@dataclass(frozen=True)
class Plan:
    """A plan [v(1..N-1), omega(1..N-1)] (eq. 7) within |v| <= v_max, |omega| <= omega_max."""


@dataclass(frozen=True)
class Pose:
    """A finite pose (x, y, theta)."""


def spec(s, **kw):
    """A dataclass field declared with its wire spec; `link_count=True`: a per-link counter,
    `time_split=True`: one part of a control step's time."""
    meta = {"spec": s}
    for flag in ("link_count", "time_split"):
        if kw.pop(flag, False):
            meta[flag] = True
    return field(metadata=meta, **kw)


def _ints0():
    return np.zeros(0, np.int64)


def _floats0(*shape):
    return lambda: np.zeros(shape or (0,))


ROBOT, COUNT = Int(below="robots"), Int()
PER_LINK = ("=neighbours",)


# ---------------------------------------------------------------- messages


@dataclass(frozen=True, slots=True)
class State:
    """Plant -> agent j: the pose of robot j at tick k, and what it senses of the others:
    the robots within safety.sense_radius of it, each with its pose and speed (x, y, theta,
    v: the input applied over the last tick)."""

    robot: int = spec(ROBOT)
    tick: int = spec(COUNT)
    t: float = spec(Real(nonneg=True))
    pose: np.ndarray = spec(Pose())
    sensed_ids: np.ndarray = spec(Ints((None,), robot_ids=True), default_factory=_ints0)
    sensed: np.ndarray = spec(Floats(("=sensed_ids", 4)), default_factory=_floats0(0, 4))

    TOPIC: ClassVar[str] = "state"

    def key(self) -> str:
        return f"{self.TOPIC}/{self.robot}"


@dataclass(frozen=True, slots=True)
class Best:
    """Agent j -> neighbours: its plan after round l of tick k (l = 0: the warm start).

    `generation` is the round: a PSO generation for CPSO, a best response for dmpc, a
    gradient step for gradient. It keeps the paper's name because it is a key on the wire
    (a field name in every encoded best: renaming it changes each message's size, which
    the bandwidth model charges) and in the scenario (`network.generation_time`, the time
    of one round).
    """

    robot: int = spec(ROBOT)
    tick: int = spec(COUNT)
    generation: int = spec(Int(upto="generations"))
    pose: np.ndarray = spec(Pose())  # robot j's pose at tick k, the plan's starting point
    plan: np.ndarray = spec(Plan())
    cost: float = spec(Real(nonneg=True, nan_at_start=True))
    final: bool = spec(Bool(), default=False)  # the last round of the tick: answered with nothing
    seq: int = spec(COUNT, default=0)  # the sender's message number: the fault model's draws key on it

    TOPIC: ClassVar[str] = "best"

    def key(self) -> str:
        return f"{self.TOPIC}/{self.robot}"


@dataclass(frozen=True, slots=True)
class Control:
    """Agent j -> plant: the first input of the best plan, the whole plan, and the
    predicted positions of each neighbour (in the order of its neighbours) that the plan
    was optimised against in the last generation (NaN rows: a neighbour it no longer
    predicts). The plant compares those with the neighbours' own plans."""

    robot: int = spec(ROBOT)
    tick: int = spec(COUNT)
    v: float = spec(Real(bound="v_max"))
    omega: float = spec(Real(bound="omega_max"))
    plan: np.ndarray = spec(Plan())
    cost: float = spec(Real(nonneg=True))
    predictions: np.ndarray = spec(Floats(("neighbours_of_robot", "horizon", 2), nan=True))

    TOPIC: ClassVar[str] = "control"

    def key(self) -> str:
        return f"{self.TOPIC}/{self.robot}"


@dataclass(frozen=True, slots=True)
class Telemetry:
    """Agent j, per tick: convergence of its swarm, its time split and its links' counts.

    The per-link arrays are indexed like `neighbours` (the senders, robot ids) and count
    this tick only (broker_free_sim/inbox.py): received (delivered by the link model),
    dropped (lost by it), overflow (dropped at the link's full queue), missed (exchange
    rounds that went on without a newer particle from that neighbour), bytes (payload
    offered on the link) and bytes_received (delivered); age is how old, in ticks, the
    neighbour's plan used at the end of the tick was (-1: none ever received).
    iterations: the generations the swarm ran this tick (fewer than the scenario's when its
    compute budget stopped it), or a gradient solver's iterations.

    The time split of the step (s): compute (the swarm), wait (for neighbours' particles,
    decoding them included), publish (encoding and handing this agent's messages to the
    transport), decode (of what came in), and agent_step, the whole of it from the state's
    arrival to the control's publication. In-process only compute counts.
    """

    robot: int = spec(ROBOT)
    tick: int = spec(COUNT)
    best_cost: np.ndarray = spec(Floats(("<=generations",), nonneg=True))  # global best after each generation
    spread: np.ndarray = spec(Floats(("=best_cost",), nonneg=True, nan=True))  # RMS distance from the mean; NaN: no swarm
    compute_s: float = spec(Real(nonneg=True), time_split=True)
    wait_s: float = spec(Real(nonneg=True), default=0.0, time_split=True)
    publish_s: float = spec(Real(nonneg=True), default=0.0, time_split=True)
    decode_s: float = spec(Real(nonneg=True), default=0.0, time_split=True)
    agent_step_s: float = spec(Real(nonneg=True), default=0.0, time_split=True)  # the whole step: state to control
    peak_rss_mb: float = spec(Real(nonneg=True), default=0.0)  # the agent process's peak resident memory so far
    uss_mb: float = spec(Real(nonneg=True, nan=True), default=math.nan)  # its own memory (private pages): last tick only
    pss_mb: float = spec(Real(nonneg=True, nan=True), default=math.nan)  # its share of memory (PSS): last tick only
    iterations: int = spec(COUNT, default=0)  # the solver's: generations run (PSO) or L-BFGS-B iterations
    grad_norm: float = spec(Real(nonneg=True, nan=True), default=math.nan)  # projected gradient at the solution
    sent: int = spec(COUNT, default=0)
    rejected: int = spec(COUNT, default=0)
    neighbours: np.ndarray = spec(Ints((None,), robot_ids=True), default_factory=_ints0)
    received: np.ndarray = spec(Ints(PER_LINK), default_factory=_ints0, link_count=True)
    dropped: np.ndarray = spec(Ints(PER_LINK), default_factory=_ints0, link_count=True)
    overflow: np.ndarray = spec(Ints(PER_LINK), default_factory=_ints0, link_count=True)
    missed: np.ndarray = spec(Ints(PER_LINK), default_factory=_ints0, link_count=True)
    bytes: np.ndarray = spec(Ints(PER_LINK), default_factory=_ints0, link_count=True)
    bytes_received: np.ndarray = spec(Ints(PER_LINK), default_factory=_ints0, link_count=True)
    age: np.ndarray = spec(Ints(PER_LINK, lo=-1), default_factory=_ints0)
    endpoints: np.ndarray = spec(Floats(("<=particles", 2)), default_factory=_floats0(0, 2))  # particles' end points

    TOPIC: ClassVar[str] = "telemetry"

    def key(self) -> str:
        return f"{self.TOPIC}/{self.robot}"


@dataclass(frozen=True, slots=True)
class TickRecord:
    """Plant, per tick k: the record of the tick. The errors and poses at k, the inputs
    applied over [k, k+1), and which of them were the plant's fallback.

    closed_loop_cost: sum over robots of J_j (eq. 8) of the plan each follows from tick k
    (its control's, or the fallback's), against its neighbours' plans of the same tick:
    what the team achieved. prediction_error, per directed link i -> j (j's neighbours in
    order, j in order): the mean distance over the horizon between the positions of i
    that j's plan was optimised against and those of i's own plan; NaN where j sent no
    control or no longer predicted i. Both are the same in either runtime. The gaps (every
    scenario gap_every ticks, NaN at the others): how far the plans followed are from the
    joint optimum of the team cost and of the game's potential, and the Nash gap (see
    agents/gaps.py GapMeter). The safety metrics (broker_free_sim/safety.py) are those of
    the true poses at k. `inputs` are what the plant applies (after an input delay and a
    rate limit, broker_free_sim/disturbances.py), `commanded` what the controls asked for.
    """

    tick: int = spec(COUNT)
    t: float = spec(Real(nonneg=True))
    e_T: float = spec(Real(nonneg=True))
    e_F: float = spec(Real(nonneg=True))
    closed_loop_cost: float = spec(Real(nonneg=True))
    prediction_error: np.ndarray = spec(Floats(("links",), nonneg=True, nan=True))
    optimality_gap: float = spec(Real(nonneg=True, nan=True))  # NaN: not measured at this tick
    potential_gap: float = spec(Real(nonneg=True, nan=True))
    nash_gap: float = spec(Real(nonneg=True, nan=True))
    min_separation: float = spec(Real(nonneg=True, nan=True))  # smallest centre distance of two robots (NaN: one robot)
    min_clearance: float = spec(Real(nan=True))  # smallest gap from a body to an obstacle (NaN: none; < 0: inside)
    collisions: np.ndarray = spec(Ints((None, 3), lo=-1))  # contacts that begin at k: robot, other robot, obstacle (-1: none)
    slot_error: np.ndarray = spec(Floats(("robots",), nonneg=True))  # distance of each robot from its slot
    reference: np.ndarray = spec(Pose())  # X_r at t
    poses: np.ndarray = spec(Floats(("robots", 3)))
    inputs: np.ndarray = spec(Floats(("robots", 2)))  # (v, omega) applied until tick k + 1
    commanded: np.ndarray = spec(Floats(("robots", 2)))  # (v, omega) the controls asked for at k (or the fallback)
    fallback: np.ndarray = spec(Ints(("robots",), hi=1))  # 1: the input was the fallback

    TOPIC: ClassVar[str] = "record"

    def key(self) -> str:
        return self.TOPIC


KINDS = {cls.__name__.lower(): cls for cls in (State, Best, Control, Telemetry, TickRecord)}
LINK_COUNTS = tuple(f.name for f in fields(Telemetry) if f.metadata.get("link_count"))
TIME_SPLIT = tuple(f.name for f in fields(Telemetry) if f.metadata.get("time_split"))
