"""Scenario: frozen dataclasses, TOML loading, command-line overrides and validation.

Every field is checked once, here; a bad one raises ScenarioError naming the field,
the value and what is allowed. Unknown keys are errors.
"""

from __future__ import annotations

import copy
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from broker_free_sim import controllers as controllers_mod
from broker_free_sim import disturbances as disturbances_mod
from broker_free_sim import faults as faults_mod
from broker_free_sim import formation, reference
from broker_free_sim import safety as safety_mod
from broker_free_sim.reference import Reference
from broker_free_sim.validation import LIMITS, ScenarioError, Table, finite as _finite

SCENARIO_DIR = Path(__file__).resolve().parent / "scenarios"  # shipped as package data
DEFAULT_SCENARIO = SCENARIO_DIR / "paper_triangle.toml"
MODES = ("sync", "async", "realtime")
NEIGHBOUR_SEEDS = ("newest", "current", "none")
FIRST_STEPS = ("standstill", "random")
CONTROLLER_NAMES = tuple(controllers_mod.CONTROLLERS)  # broker_free_sim/controllers.py registers them


@dataclass(frozen=True)
class Swarm:
    particles: int = 100
    generations: int = 100
    inertia_start: float = 0.9
    inertia_end: float = 0.4
    c1: float = 2.0
    c2: float = 2.0
    velocity_limit: float = 0.2  # fraction of each dimension's range
    exchange_every: int = 1  # K: bests exchanged at generation 0 and every K-th generation (1: the paper)
    # Which neighbours' bests seed a swarm at its first generation (paper 2.1.1): "newest", each
    # neighbour's newest best, advanced to this tick (in lockstep its warm start of this tick);
    # "current", only those of this tick (none when a delay holds them back); "none".
    neighbour_seeds: str = "newest"
    # The first control step's swarm: "standstill", seeded with the warm start and the
    # neighbours' (all standstill: there is no earlier plan), or "random", every particle drawn.
    first_step: str = "standstill"


@dataclass(frozen=True)
class Mpc:
    horizon: int = 10  # N predicted states, the first the current pose
    prediction_dt: float = 0.1  # Delta T
    P: tuple[float, float, float] = (0.1, 0.1, 0.1)
    Q: tuple[float, float, float] = (0.1, 0.1, 0.1)
    v_max: float = 10.0
    omega_max: float = math.pi

    @property
    def horizon_travel(self) -> float:
        """The farthest a robot drives within the horizon, m (at v_max over N - 1 steps)."""
        return self.v_max * (self.horizon - 1) * self.prediction_dt


@dataclass(frozen=True)
class Network:
    mode: str = "sync"
    exchange_timeout: float = 0.5  # s, one generation's wait for a neighbour
    control_timeout: float = 5.0  # s, the plant's wait for a control
    faults: faults_mod.FaultConfig = field(default_factory=faults_mod.FaultConfig)
    # Simulated seconds one generation of one agent takes (sync mode; per robot if a tuple):
    # 100 generations fill half the paper's 0.1 s control period.
    generation_time: float | tuple[float, ...] = 0.0005
    # The agents' compute budget per tick, s: simulated in sync mode (None: the control
    # period dt), wall-clock in realtime mode (None: 0.8 dt / speed). A swarm stops, anytime,
    # at the budget and sends its best plan.
    compute_budget: float | None = None
    speed: float = 1.0  # realtime mode: wall-clock speed-up of the plant
    kill: tuple[tuple[int, float], ...] = ()  # (robot, sim time): SIGKILL the agent
    restart: tuple[tuple[int, float], ...] = ()  # (robot, sim time): start it again
    # A recorded run's folder: its per-link staleness is the sync exchange's receive rule
    # (broker_free_sim/staleness.py, runtime/link_trace.py); "": none.
    link_trace: str = ""
    # The distributed runtime's agent processes hold this many robots each, in blocks of
    # consecutive ids (runtime/groups.py); the run is the same for every value.
    agents_per_process: int = 1

    def tick_period(self, dt: float) -> float:
        """Wall seconds between plant ticks in realtime mode."""
        return dt / self.speed

    def budget(self, dt: float) -> float:
        """The agents' compute budget per tick: simulated seconds (sync), wall seconds (realtime)."""
        if self.compute_budget is not None:
            return self.compute_budget
        return dt if self.mode == "sync" else 0.8 * self.tick_period(dt)

    def generation_times(self, robots: int) -> tuple[float, ...]:
        """Each robot's simulated seconds per generation."""
        t = self.generation_time
        return tuple(t) if isinstance(t, tuple) else (t,) * robots


@dataclass(frozen=True)
class Recording:
    particles_every: int = 10  # ticks between logging the particles' predicted end points (0: never)
    trail: int = 100  # ticks of trail drawn behind each robot


@dataclass(frozen=True)
class Scenario:
    name: str
    seed: int
    duration: float
    dt: float  # control interval delta t
    initial_poses: np.ndarray  # (M, 3)
    offsets: np.ndarray  # (M, 2)
    neighbours: tuple[tuple[int, ...], ...]
    reference: Reference
    mpc: Mpc = field(default_factory=Mpc)
    swarm: Swarm = field(default_factory=Swarm)
    network: Network = field(default_factory=Network)
    recording: Recording = field(default_factory=Recording)
    safety: safety_mod.Safety = field(default_factory=safety_mod.Safety)  # bodies, obstacles, keeping clear
    plant: disturbances_mod.Disturbances = field(default_factory=disturbances_mod.Disturbances)  # noise, mismatch
    description: str = ""
    controller: str = "cpso"  # a name of broker_free_sim/controllers.py: cpso (the paper's), dmpc, central-opt, ...
    params: dict = field(default_factory=dict)  # each registered controller's parameter table, validated
    gap_every: int = 0  # K: measure CPSO's optimality and Nash gaps every K ticks (0: never)
    formation_name: str = "explicit"
    graph_name: str = "explicit"
    source: dict = field(default_factory=dict, repr=False)  # the validated raw tables

    @property
    def robots(self) -> int:
        return len(self.initial_poses)

    @property
    def ticks(self) -> int:
        return int(round(self.duration / self.dt))

    @property
    def rounds(self) -> int:
        """The controller's exchange rounds per control step, its warm start not counted
        (CPSO's generations, dmpc's iterations)."""
        where = controllers_mod.CONTROLLERS[self.controller].rounds
        if not where:
            return 1
        table, key = where.split(".")
        return getattr(self.swarm, key) if table == "swarm" else self.params[table][key]

    @property
    def distributed(self) -> bool:
        """The controller runs one instance per robot (else one for the team, in-process)."""
        return controllers_mod.CONTROLLERS[self.controller].distributed


# ---------------------------------------------------------------- loading


def load(path=None, overrides: dict | None = None) -> Scenario:
    """Read a TOML scenario (default: the paper's), apply overrides, validate.

    overrides: {dotted field: value}, e.g. {"swarm.particles": 30, "network.faults.drop": 0.1};
    None values are ignored (a flag that was not given).
    """
    return from_dict(apply_overrides(read_tables(path), overrides or {}))


def read_tables(path=None, _seen=()) -> dict:
    """The raw tables of a scenario file (default: the paper's), its `base` merged in.

    `base = "NAME"` (a file, or a name in scenarios/) starts from that scenario: the file's
    own keys replace the base's, table by table, so a variant states only what differs.
    """
    path = shipped(Path(path)) if path else DEFAULT_SCENARIO
    try:
        if path.stat().st_size > LIMITS.scenario_bytes:
            raise ScenarioError("file", str(path), f"a file of at most {LIMITS.scenario_bytes} bytes "
                                f"({LIMITS.text('scenario_bytes')})")
        raw = tomllib.loads(path.read_text())
    except (FileNotFoundError, IsADirectoryError):
        raise ScenarioError("file", str(path), "an existing TOML file or a name in scenarios/") from None
    except tomllib.TOMLDecodeError as e:
        raise ScenarioError("file", str(path), f"valid TOML ({e})") from None
    raw.setdefault("name", path.stem)
    _files_from(raw, path.parent)
    base = raw.pop("base", None)
    if base is None:
        return raw
    if not isinstance(base, str):
        raise ScenarioError("base", base, "the name or file of the scenario this one starts from")
    if path.resolve() in _seen:
        raise ScenarioError("base", base, "a scenario that does not start from itself (a cycle)")
    return _merged(read_tables(base if Path(base).exists() else SCENARIO_DIR / f"{base}.toml",
                               _seen + (path.resolve(),)), raw)


def shipped(path: Path) -> Path:
    """A scenario path as given, or, where no such file exists, the shipped scenario it names:
    `ring5` and `scenarios/ring5.toml` (the clone's old folder) are SCENARIO_DIR/ring5.toml,
    so names work from any folder after a non-editable install."""
    if path.exists():
        return path
    if (SCENARIO_DIR / f"{path}.toml").exists():
        return SCENARIO_DIR / f"{path}.toml"  # a bare scenario name
    if len(path.parts) > 1 and path.parts[0] == "scenarios" and (SCENARIO_DIR.joinpath(*path.parts[1:])).exists():
        return SCENARIO_DIR.joinpath(*path.parts[1:])
    return path


def _files_from(raw: dict, folder: Path) -> None:
    """Make the relative paths of the files a scenario file names (the links' bandwidth traces
    and schedule) relative to its folder, in place; a value that is no path is left to the
    validation."""
    net = raw.get("network")
    if not isinstance(net, dict):
        return
    tables = [net.get("faults")] + (net["links"] if isinstance(net.get("links"), list) else [])
    for table in tables:
        for key in ("bandwidth_trace", "link_schedule"):
            if isinstance(table, dict) and isinstance(table.get(key), str) and table[key]:
                table[key] = str(folder.absolute() / Path(table[key]).expanduser())


def _merged(base: dict, over: dict) -> dict:
    """base with over's keys replacing its own; tables merged key by key."""
    out = dict(base)
    for key, value in over.items():
        out[key] = _merged(base[key], value) if isinstance(value, dict) and isinstance(base.get(key), dict) else value
    return out


def apply_overrides(raw: dict, overrides: dict) -> dict:
    """A copy of the raw tables with each dotted field set (before validation, so a bad
    value is reported under its field).

    A new robot count drops the scenario's per-robot lists, which no longer fit: explicit
    initial poses (the robots start on their slots), explicit offsets (the named pattern,
    default polygon), explicit graph edges (a ring). A named pattern or graph kind drops
    the explicit offsets or edges it replaces; a bandwidth the bandwidth trace, and back.
    """
    raw = copy.deepcopy(raw)
    for dotted, value in overrides.items():
        if value is None:
            continue
        *tables, leaf = dotted.split(".")
        t = raw
        for name in tables:
            t = t.setdefault(name, {}) if isinstance(t, dict) else None
        if not isinstance(t, dict):
            continue  # a table that is not a table: validation reports it
        t[leaf] = list(value) if isinstance(value, tuple) else value
        if dotted == "robots.count":
            if "initial_poses" in t or t.get("initial") == "poses":
                t.pop("initial_poses", None)
                t["initial"] = "slots"
            _subtable(raw, "formation").pop("offsets", None)
            graph = _subtable(raw, "graph")
            if graph.get("kind") == "explicit":
                graph["kind"] = "ring"
                graph.pop("edges", None)
        elif dotted == "formation.pattern":
            t.pop("offsets", None)
        elif dotted == "graph.kind" and value != "explicit":
            t.pop("edges", None)
        elif dotted in _CAPACITY and _CAPACITY[dotted] not in overrides:
            t.pop(_CAPACITY[dotted].rsplit(".", 1)[1], None)  # a capacity replaces the file's other one
    return raw


# the two ways to give the links' capacity: one set by a flag drops the file's other
_CAPACITY = {"network.faults.bandwidth": "network.faults.bandwidth_trace",
             "network.faults.bandwidth_trace": "network.faults.bandwidth"}


def _subtable(raw: dict, name: str) -> dict:
    t = raw.setdefault(name, {})
    return t if isinstance(t, dict) else {}


def from_dict(raw: dict) -> Scenario:
    """Validate raw tables (as parsed from TOML) into a Scenario; ScenarioError names a bad field."""
    top = Table(raw, "")
    name = top.string("name", "scenario")
    description = top.string("description", "")
    seed = top.number("seed", 0, lo=0, hi=2**63 - 1, integer=True)
    duration = top.number("duration", 60.0, lo=0.0, lo_open=True)
    dt = top.number("dt", 0.1, lo=0.0, lo_open=True)
    controller = top.choice("controller", Scenario.controller, CONTROLLER_NAMES)
    gap_every = top.number("gap_every", Scenario.gap_every, lo=0, hi=1_000_000, integer=True)
    rt = top.table("robots")
    count = rt.number("count", 3, lo=1, integer=True, limit="robots")
    safety = safety_mod.parse(rt, top.get("obstacles", None), top.table("safety"))
    offsets, formation_name = _formation(top.table("formation"), count)
    ref = _reference(top.table("reference"))
    poses = _initial_poses(rt, count, offsets, ref, seed)
    neighbours, graph_name = _graph(top.table("graph"), count, offsets)
    mpc = _mpc(top.table("mpc"))
    swarm = _swarm(top.table("swarm"))
    network = _network(top.table("network"), count, dt)
    recording = _recording(top.table("recording"))
    plant = disturbances_mod.parse(top.table("plant"))
    params = {name: _controller_params(top.table(name), reg.params)
              for name, reg in controllers_mod.CONTROLLERS.items() if reg.params}
    top.close()
    for arr in (poses, offsets):
        arr.setflags(write=False)
    sc = Scenario(name=name, seed=seed, duration=duration, dt=dt, initial_poses=poses,
                  offsets=offsets, neighbours=neighbours, reference=ref, mpc=mpc, swarm=swarm,
                  network=network, recording=recording, safety=safety, plant=plant, description=description,
                  controller=controller,
                  params=params,
                  gap_every=gap_every, formation_name=formation_name,
                  graph_name=graph_name, source=raw)
    _check_message_sizes(sc)
    return sc


# the scenario field that sizes each kind's largest message
_SIZED_BY = {"state": "robots.count", "best": "mpc.horizon", "control": "mpc.horizon", "tickrecord": "robots.count"}


def _check_message_sizes(sc: Scenario) -> None:
    """Every message the scenario's run sends must fit LIMITS.message_bytes (the decoder
    refuses a longer one): a ScenarioError naming the field that sizes the one that does not."""
    from broker_free_sim.codec import Decoder  # noqa: PLC0415 (the codec reads the scenario's limits)
    sizes = Decoder.for_scenario(sc).largest()
    for kind, size in sizes.items():
        if size > LIMITS.message_bytes:
            if kind == "telemetry":
                rounds = controllers_mod.CONTROLLERS[sc.controller].rounds or "swarm.generations"
                field = rounds if sc.rounds >= sc.swarm.particles else "swarm.particles"
            else:
                field = _SIZED_BY[kind]
            value = {"swarm.particles": sc.swarm.particles, "mpc.horizon": sc.mpc.horizon,
                     "robots.count": sc.robots}.get(field, sc.rounds)
            raise ScenarioError(field, value, f"a value whose largest {kind} message ({size} bytes) fits "
                                f"{LIMITS.text('message_bytes')}")


def _formation(t: Table, count: int) -> tuple[np.ndarray, str]:
    if "offsets" in t.raw:
        if "pattern" in t.raw:
            raise ScenarioError("formation.pattern", t.raw["pattern"], "either offsets or a pattern, not both")
        offsets, name = t.matrix("offsets", count, 2), "explicit"
        t.get("spacing", None)
    else:
        name = t.choice("pattern", "polygon", formation.PATTERNS)
        offsets = formation.pattern_offsets(name, count, t.number("spacing", 0.1, lo=0.0, lo_open=True))
    t.close()
    return offsets, name


def _initial_poses(t: Table, count: int, offsets, ref: Reference, seed: int) -> np.ndarray:
    initial = t.choice("initial", "poses" if "initial_poses" in t.raw else "slots", ("poses", "slots"))
    if initial == "poses":
        poses = t.matrix("initial_poses", count, 3)
    else:
        jitter = t.number("initial_jitter", 0.0, lo=0.0)
        start = ref.poses(0.0)
        poses = np.column_stack([start[:2] + offsets, np.full(count, start[2])])
        rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(2**31,)))
        poses[:, :2] += rng.uniform(-jitter, jitter, size=(count, 2))
    t.close()
    return poses


def _graph(t: Table, count: int, offsets):
    kind = t.choice("kind", "complete", formation.GRAPHS + ("explicit",))
    k = t.number("k", 4, lo=1, integer=True) if kind == "nearest" else None  # nearest: slots per robot
    edges = None
    if kind == "explicit":
        edges = t.get("edges", None)
        if (not isinstance(edges, list) or not edges or not all(
                isinstance(e, list) and len(e) == 2 and all(isinstance(i, int) and not isinstance(i, bool)
                                                            and 0 <= i < count for i in e) for e in edges)):
            raise ScenarioError("graph.edges", edges, f"a non-empty list of [i, j] pairs of robot indices 0..{count - 1}")
    t.close()
    return formation.graph_neighbours(kind, count, edges, offsets, k), kind


def _mpc(t: Table) -> Mpc:
    d = Mpc()
    mpc = Mpc(
        horizon=t.number("horizon", d.horizon, lo=2, integer=True, limit="horizon"),
        prediction_dt=t.number("prediction_dt", d.prediction_dt, lo=0.0, lo_open=True),
        P=t.vector("P", d.P, 3, lo=0.0),
        Q=t.vector("Q", d.Q, 3, lo=0.0),
        v_max=t.number("v_max", d.v_max, lo=0.0, lo_open=True),
        omega_max=t.number("omega_max", d.omega_max, lo=0.0, lo_open=True),
    )
    if mpc.prediction_dt * mpc.omega_max > math.pi:
        raise ScenarioError("mpc.omega_max", mpc.omega_max,
                            f"at most pi / prediction_dt = {math.pi / mpc.prediction_dt:g} "
                            "(a heading change of more than half a turn per prediction step)")
    t.close()
    return mpc


def _swarm(t: Table) -> Swarm:
    d = Swarm()
    inertia = t.vector("inertia", (d.inertia_start, d.inertia_end), 2, lo=0.0)
    swarm = Swarm(
        particles=t.number("particles", d.particles, lo=1, integer=True, limit="particles"),
        generations=t.number("generations", d.generations, lo=1, integer=True, limit="generations"),
        inertia_start=inertia[0], inertia_end=inertia[1],
        c1=t.number("c1", d.c1, lo=0.0), c2=t.number("c2", d.c2, lo=0.0),
        velocity_limit=t.number("velocity_limit", d.velocity_limit, lo=0.0, hi=1.0, lo_open=True),
        exchange_every=t.number("exchange_every", d.exchange_every, lo=1, integer=True, limit="generations"),
        neighbour_seeds=t.choice("neighbour_seeds", d.neighbour_seeds, NEIGHBOUR_SEEDS),
        first_step=t.choice("first_step", d.first_step, FIRST_STEPS),
    )
    t.close()
    return swarm


def _network(t: Table, count: int, dt: float) -> Network:
    d = Network()
    mode = t.choice("mode", d.mode, MODES)
    budget = t.get("compute_budget", d.compute_budget)
    if budget is not None:
        budget = t.number("compute_budget", budget, lo=0.0, lo_open=True, hi=dt if mode == "sync" else math.inf)
    gen = t.get("generation_time", d.generation_time)
    if isinstance(gen, list):
        gen = t.vector("generation_time", gen, count, lo=0.0, lo_open=True)
    else:
        gen = t.number("generation_time", gen, lo=0.0, lo_open=True)
    network = Network(
        mode=mode,
        exchange_timeout=t.number("exchange_timeout", d.exchange_timeout, lo=0.0, lo_open=True),
        control_timeout=t.number("control_timeout", d.control_timeout, lo=0.0, lo_open=True),
        faults=faults_mod.parse_faults(t.get("faults", None), t.get("links", None), count),
        generation_time=gen, compute_budget=budget,
        speed=t.number("speed", d.speed, lo=0.0, lo_open=True),
        kill=_agent_events(t, "kill", count),
        restart=_agent_events(t, "restart", count),
        link_trace=t.string("link_trace", d.link_trace),
        agents_per_process=t.number("agents_per_process", d.agents_per_process, lo=1, integer=True),
    )
    if network.link_trace:
        if mode != "sync":
            raise ScenarioError("network.link_trace", network.link_trace,
                                f"a recorded network replays in sync mode (simulated time), not in {mode}")
        if not (Path(network.link_trace) / "trace" / "plant.arrows").is_file():
            raise ScenarioError("network.link_trace", network.link_trace,
                                "a distributed run's folder, holding its trace (trace/plant.arrows)")
    if mode == "sync" and max(network.generation_times(count)) > network.budget(dt):
        raise ScenarioError("network.generation_time", t.raw.get("generation_time", d.generation_time),
                            f"at most the compute budget per tick ({network.budget(dt):g} s): at least one "
                            "generation must fit")
    t.close()
    return network


def _controller_params(t: Table, params: dict) -> dict:
    """A controller's parameter table ([dmpc], ...): each key of its registration, typed by its default."""
    out = {name: t.number(name, p.default, lo=p.lo, hi=p.hi, lo_open=p.lo_open, integer=isinstance(p.default, int))
           for name, p in params.items()}
    t.close()
    return out


def _recording(t: Table) -> Recording:
    d = Recording()
    recording = Recording(particles_every=t.number("particles_every", d.particles_every, lo=0, integer=True),
                          trail=t.number("trail", d.trail, lo=0, integer=True))
    t.close()
    return recording


def parse_agent_event(text, count: int, field_name: str) -> tuple[int, float]:
    """'ROBOT@T' (e.g. '1@10.5') -> (robot, sim time)."""
    allowed = f"'ROBOT@T' with ROBOT in 0..{count - 1} and T >= 0 seconds, e.g. '1@10'"
    if not isinstance(text, str) or text.count("@") != 1:
        raise ScenarioError(field_name, text, allowed)
    robot, t = text.split("@")
    try:
        robot, t = int(robot), float(t)
    except ValueError:
        raise ScenarioError(field_name, text, allowed) from None
    if not (0 <= robot < count and math.isfinite(t) and t >= 0):
        raise ScenarioError(field_name, text, allowed)
    return robot, t


def _agent_events(t: Table, key: str, count: int):
    items = t.get(key, [])
    if not isinstance(items, list):
        raise ScenarioError(t.name(key), items, "a list of 'ROBOT@T' strings")
    return tuple(sorted((parse_agent_event(x, count, f"{t.name(key)}[{i}]") for i, x in enumerate(items)),
                        key=lambda e: e[1]))


def _reference(t: Table) -> Reference:
    kind = t.choice("kind", "sinusoid", tuple(reference.KINDS))
    params = {}
    for key, default in reference.KINDS[kind].items():
        if isinstance(default, tuple):
            params[key] = t.vector(key, default, 2)
        elif isinstance(default, list):
            pts = t.get(key, default)
            if (not isinstance(pts, list) or len(pts) < 2 or not all(
                    isinstance(p, list) and len(p) == 2 and all(map(_finite, p)) for p in pts)):
                raise ScenarioError(t.name(key), pts, "a list of at least 2 [x, y] points")
            if any(np.hypot(*np.subtract(b, a)) == 0 for a, b in zip(pts, pts[1:])):
                raise ScenarioError(t.name(key), pts, "consecutive points that differ")
            params[key] = tuple(tuple(float(x) for x in p) for p in pts)
        else:
            positive = key in ("radius", "scale") or (kind in ("line", "waypoints") and key == "speed")
            params[key] = t.number(key, default, lo=0.0 if positive else -math.inf, lo_open=positive)
    t.close()
    return Reference(kind, params)
