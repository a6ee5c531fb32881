"""Bodies, obstacles and keeping clear: the scenario's `robots.radius`, `[[obstacles]]` and
`[safety]`, what each robot senses of the others, and the plant's safety metrics.

Robots are discs of `robots.radius` (0: points, the paper's). An obstacle is a capsule:
the points within its `radius` of a segment `from`-`to`; a circle is the capsule of one
point (`center`, `radius`); a wall is a segment with a small radius. Keeping clear is
two smooth penalties in each robot's cost J_j (broker_free_sim/cost.py), squared hinges
that are zero outside their reach:

  separation  w_s max(0, d_min - |p_j(k) - p_i(k)|)^2   per other robot i j keeps clear of
  clearance   w_c max(0, r_o + r + c - dist(p_j(k), obstacle))^2   per obstacle

over the predicted positions k = 1..N-1. d_min is `safety.min_separation`, the centre
distance to keep (default 2.5 r: the bodies' 2 r and a margin of half a radius); c is
`safety.clearance`, the gap a body keeps from an obstacle's edge (default r / 2).

Whom j keeps clear of: its graph neighbours, predicted from the plans they share; and,
within `safety.sense_radius` of it, every robot it senses, predicted at constant velocity
(used for a neighbour only while no usable plan of it is held): by default the velocity
its sensed positions show over the last half second (`safety.sensed_track = "observed"`,
broker_free_sim/sensing.py), or its heading and speed as the plant reports them
("heading"). A robot that is neither a neighbour nor within the sensing radius is
invisible to j. With `safety.passing = "right"` (the default) j also keeps clear of a
ghost beside each robot near it, so that robots pass each other on the right
(broker_free_sim/passing.py); "none" leaves the hinges symmetric.

TickRecord, on the true poses (`SafetyMeter`): the smallest centre distance over all pairs
of robots, the smallest distance from a body to an obstacle's edge, and collisions: a
pair of bodies, or a body and an obstacle, overlapping, each counted once at its onset.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from broker_free_sim.validation import ScenarioError, Table

NO_OBSTACLES = np.zeros((0, 5))
POINT_TOLERANCE = 0.01  # m: complete_within's default for point robots (bodies: their radius)
PASSING = ("right", "none")  # safety.passing: pass the others on the right, or by no convention
SENSED_TRACKS = ("observed", "heading")  # safety.sensed_track: the velocity a sensed robot is predicted at


@dataclass(frozen=True)
class Safety:
    radius: float = 0.0  # robots' body radius, m (robots.radius)
    obstacles: np.ndarray = field(default_factory=lambda: NO_OBSTACLES)  # (n, 5): ax, ay, bx, by, radius
    avoid: bool = True  # the keep-clear terms in the cost (false: the control experiment)
    min_separation: float = 0.0  # centre distance to keep, m
    clearance: float = 0.0  # gap to keep between a body and an obstacle's edge, m
    separation_weight: float = 1000.0
    clearance_weight: float = 1000.0
    sense_radius: float = 0.0  # robots within this centre distance are sensed, m
    complete_within: float = POINT_TOLERANCE  # a robot this near its slot has arrived, m (broker_free_sim/completion.py)
    passing: str = "right"  # the convention robots that keep clear of each other pass by (broker_free_sim/passing.py)
    sensed_track: str = "observed"  # a sensed robot's velocity: observed (its positions) or heading (its pose, speed)

    @property
    def separating(self) -> bool:
        """The cost keeps robots apart."""
        return self.avoid and self.min_separation > 0

    @property
    def clearing(self) -> bool:
        """The cost keeps robots off obstacles."""
        return self.avoid and len(self.obstacles) > 0

    @property
    def active(self) -> bool:
        return self.separating or self.clearing

    @property
    def measured(self) -> bool:
        """The run has bodies or obstacles: safety metrics mean something."""
        return self.radius > 0 or len(self.obstacles) > 0 or self.min_separation > 0

    def kernel_obstacles(self) -> np.ndarray:
        """(n, 6) for the cost kernels: ax, ay, ex, ey, 1/|e|^2 (0 for a circle), reach (the
        distance from the segment inside which the penalty acts: r_o + r + clearance)."""
        o = np.asarray(self.obstacles, float).reshape(-1, 5)
        e = o[:, 2:4] - o[:, 0:2]
        n2 = (e ** 2).sum(axis=1)
        inv = np.divide(1.0, n2, out=np.zeros_like(n2), where=n2 > 0)
        return np.ascontiguousarray(np.column_stack([o[:, 0:2], e, inv, o[:, 4] + self.radius + self.clearance]))

    def kernel_weights(self) -> np.ndarray:
        """(3,) for the cost kernels: separation reach and weight, clearance weight (a reach
        or clearance weight of 0: the kernels skip that term)."""
        return np.array([self.min_separation if self.separating else 0.0, self.separation_weight,
                         self.clearance_weight if self.clearing else 0.0])

    def to_dict(self) -> dict:
        return {"radius": self.radius, "obstacles": len(self.obstacles), "avoid": self.avoid,
                "min_separation": self.min_separation, "clearance": self.clearance,
                "separation_weight": self.separation_weight, "clearance_weight": self.clearance_weight,
                "sense_radius": self.sense_radius, "complete_within": self.complete_within, "passing": self.passing,
                "sensed_track": self.sensed_track}


def parse(robots: Table, obstacles, safety: Table) -> Safety:
    """`robots.radius` (read from its table), [[obstacles]] (raw TOML) and [safety]."""
    radius = robots.number("radius", 0.0, lo=0.0)
    obs = _obstacles(obstacles)
    d = Safety()
    s = Safety(
        radius=radius, obstacles=obs,
        avoid=safety.flag("avoid", d.avoid),
        min_separation=safety.number("min_separation", 2.5 * radius, lo=0.0),
        clearance=safety.number("clearance", 0.5 * radius, lo=0.0),
        separation_weight=safety.number("separation_weight", d.separation_weight, lo=0.0),
        clearance_weight=safety.number("clearance_weight", d.clearance_weight, lo=0.0),
        sense_radius=safety.number("sense_radius", d.sense_radius, lo=0.0),
        complete_within=safety.number("complete_within", radius if radius > 0 else POINT_TOLERANCE, lo=0.0,
                                      lo_open=True, why=" (m from its slot: a robot that near has arrived)"),
        passing=safety.choice("passing", d.passing, PASSING),
        sensed_track=safety.choice("sensed_track", d.sensed_track, SENSED_TRACKS),
    )
    safety.close()
    return s


def _obstacles(raw) -> np.ndarray:
    if raw is None:
        return NO_OBSTACLES.copy()
    if not isinstance(raw, list):
        raise ScenarioError("obstacles", raw, "a list of tables ([[obstacles]])")
    rows = []
    for i, item in enumerate(raw):
        t = Table(item, f"obstacles[{i}]")
        if "center" in t.raw:
            if "from" in t.raw or "to" in t.raw:
                raise ScenarioError(t.name("center"), t.raw["center"], "either center (a circle) or from and to "
                                    "(a segment), not both")
            a = b = t.vector("center", None, 2)
            r = t.number("radius", None, lo=0.0, lo_open=True)
        else:
            a, b = t.vector("from", None, 2), t.vector("to", None, 2)
            r = t.number("radius", 0.0, lo=0.0)
        t.close()
        rows.append([*a, *b, r])
    out = np.array(rows, float).reshape(-1, 5)
    out.setflags(write=False)
    return out


# ---------------------------------------------------------------- geometry


def segment_distances(points: np.ndarray, obstacles: np.ndarray) -> np.ndarray:
    """Distance (P, n) from each point (P, 2) to each obstacle's segment (n, 5)."""
    p = np.asarray(points, float).reshape(-1, 1, 2)
    a = obstacles[None, :, 0:2]
    e = obstacles[None, :, 2:4] - a
    n2 = (e ** 2).sum(-1)
    dot = ((p - a) * e).sum(-1)
    t = np.clip(np.divide(dot, n2, out=np.zeros_like(dot), where=n2 > 0), 0.0, 1.0)
    return np.hypot(*(p - a - t[..., None] * e).transpose(2, 0, 1))


def clearances(points: np.ndarray, obstacles: np.ndarray, radius: float) -> np.ndarray:
    """(P, n): the gap between each body (centre `points`, `radius`) and each obstacle's edge."""
    return segment_distances(points, obstacles) - obstacles[None, :, 4] - radius


def pair_distances(points: np.ndarray) -> np.ndarray:
    """(M, M) centre distances, inf on the diagonal."""
    p = np.asarray(points, float)
    d = np.hypot(*(p[:, None, :2] - p[None, :, :2]).transpose(2, 0, 1))
    np.fill_diagonal(d, math.inf)
    return d


def sensed(poses: np.ndarray, radius: float, distances=None) -> list[np.ndarray]:
    """Per robot, the ids of the others within `radius` of it (centre distance; `distances`:
    pair_distances(poses) where the caller has them)."""
    if radius <= 0:
        return [np.zeros(0, np.int64) for _ in range(len(poses))]
    d = pair_distances(poses) if distances is None else distances
    return [np.flatnonzero(row <= radius) for row in d]


def constant_velocity(sensed_states: np.ndarray, horizon: int, dt: float) -> np.ndarray:
    """(n, N, 2): each sensed robot's positions over the horizon, from its (x, y, theta, v),
    moving straight on at its speed."""
    s = np.asarray(sensed_states, float).reshape(-1, 4)
    k = np.arange(horizon) * dt
    heading = np.column_stack([np.cos(s[:, 2]), np.sin(s[:, 2])]) * s[:, 3:4]
    return np.ascontiguousarray(s[:, None, 0:2] + k[None, :, None] * heading[:, None, :])


def sensed_states(poses: np.ndarray, speeds, safety: Safety, distances=None) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per robot, what it senses: the ids of the robots within sense_radius and their
    (x, y, theta, v) (n, 4), v their speed over the last tick (the State's fields)."""
    poses = np.asarray(poses, float)
    if safety.sense_radius <= 0:  # no robot senses another: one empty answer for all (none is written to)
        none = (np.zeros(0, np.int64), np.zeros((0, 4)))
        return [none] * len(poses)
    v = np.zeros(len(poses)) if speeds is None else np.asarray(speeds, float)
    return [(ids, np.column_stack([poses[ids], v[ids]]).reshape(-1, 4))
            for ids in sensed(poses, safety.sense_radius, distances)]


def sensing_tracks(poses, speeds, neighbours, safety: Safety, horizon: int, dt: float, distances=None):
    """The constant-velocity tracks (T, N, 2) of the robots each robot senses and shares no
    plan with (not a neighbour), and the robot that keeps clear of each, track_owner (T,)."""
    rows, owner = [], []
    if safety.separating and safety.sense_radius > 0:
        for j, (ids, states) in enumerate(sensed_states(poses, speeds, safety, distances)):
            for i, row in zip(ids.tolist(), states):
                if i not in neighbours[j]:
                    rows.append(row)
                    owner.append(j)
    return constant_velocity(np.array(rows).reshape(-1, 4), horizon, dt), np.array(owner, np.int64)


# ---------------------------------------------------------------- metrics


class SafetyMeter:
    """The safety metrics of a run, tick by tick, from the true poses."""

    def __init__(self, safety: Safety, robots: int):
        self.safety, self.robots = safety, robots
        self.touching: set[tuple] = set()  # contacts going on: ("robots", i, j) or ("obstacle", j, o)
        self.collisions: list[dict] = []
        self.onsets_now = np.zeros((0, 3), np.int64)  # of the last tick measured: robot, robot, obstacle
        self.ticks_below = 0
        self.min_separation = math.inf
        self.min_clearance = math.inf

    def measure(self, tick: int, t: float, poses, distances=None) -> tuple[float, float]:
        """(smallest centre distance over all pairs, smallest body-to-obstacle gap) at this
        tick (NaN where there is no pair, no obstacle); notes collisions that begin now.
        `distances`: pair_distances(poses) where the caller has them."""
        s = self.safety
        p = np.asarray(poses, float)[:, :2]
        now = set()
        sep = clr = math.nan
        if self.robots > 1:
            d = pair_distances(p) if distances is None else distances
            sep = float(d.min())
            if s.radius > 0:
                i, j = np.nonzero(np.triu(d < 2 * s.radius))
                now |= {("robots", int(a), int(b)) for a, b in zip(i, j)}
            if sep < s.min_separation:
                self.ticks_below += 1
            self.min_separation = min(self.min_separation, sep)
        if len(s.obstacles):
            c = clearances(p, s.obstacles, s.radius)
            clr = float(c.min())
            j, o = np.nonzero(c < 0)
            now |= {("obstacle", int(a), int(b)) for a, b in zip(j, o)}
            self.min_clearance = min(self.min_clearance, clr)
        onsets = sorted(now - self.touching)
        for kind, a, b in onsets:
            self.collisions.append({"tick": tick, "t": round(t, 9), "robots": [a, b]} if kind == "robots"
                                   else {"tick": tick, "t": round(t, 9), "robots": [a], "obstacle": b})
        self.onsets_now = np.array([[a, b, -1] if kind == "robots" else [a, -1, b] for kind, a, b in onsets],
                                   np.int64).reshape(-1, 3)
        self.touching = now
        return sep, clr

    def summary(self, dt: float) -> dict:
        return {"min_separation": None if math.isinf(self.min_separation) else self.min_separation,
                "min_clearance": None if math.isinf(self.min_clearance) else self.min_clearance,
                "safety_distance": self.safety.min_separation,
                "time_below_s": round(self.ticks_below * dt, 9), "ticks_below": self.ticks_below,
                "collisions": len(self.collisions), "contacts": self.collisions}
