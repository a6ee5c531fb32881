"""Generated inputs (Hypothesis): the codec, the scenario loader and its flags, the link
model, the inbox and the plant's disturbances, each against a property that a broken
implementation fails. The profile (tests/conftest.py) is derandomized and bounded, so the
suite draws the same examples every run; HYPOTHESIS_PROFILE=thorough draws many more.

Failures a property found are kept below as explicit examples."""

from __future__ import annotations

import json
import math
import re
import struct
from dataclasses import fields

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, event, example, given, settings
from hypothesis import strategies as st

import launch
from broker_free_sim import disturbances, formation, scenario
from broker_free_sim.codec import _FIELDS, DecodeError, Decoder, RejectLog, encode, wire_size
from broker_free_sim.faults import FaultConfig, FaultModel, LinkParams
from broker_free_sim.inbox import Inbox
from broker_free_sim.messages import KINDS, Best, Bool, Floats, Int, Plan, Pose, Real
from broker_free_sim.runlog import RunLog
from broker_free_sim.timing import Link, Timing
from broker_free_sim.validation import LIMITS, ScenarioError
from runtime import cli
from runtime.inprocess import central_faults, run_inprocess
from tests.support import summary

PAPER_RAW = scenario.read_tables(None)


# ---------------------------------------------------------------- the codec


@st.composite
def limits(draw):
    """A run's decoder limits and its neighbour graph (isolated robots included)."""
    robots = draw(st.integers(1, 6))
    pairs = [(i, j) for i in range(robots) for j in range(i + 1, robots)]
    edges = draw(st.lists(st.sampled_from(pairs), unique=True)) if pairs else []
    neighbours = tuple(tuple(sorted({j for a, b in edges for i_, j in ((a, b), (b, a)) if i_ == i}))
                       for i in range(robots))
    horizon = draw(st.integers(2, 12))
    return Decoder(robots, 2 * (horizon - 1), draw(st.integers(1, 20)), draw(st.integers(1, 20)),
                   draw(st.sampled_from([0.5, 1.0, 10.0])), draw(st.sampled_from([1.0, math.pi])), neighbours)


def finite(bound=1e300, nonneg=False):
    return st.floats(0.0 if nonneg else -bound, bound, allow_nan=False, allow_infinity=False)


@st.composite
def field_value(draw, dec: Decoder, name: str, s, done: dict):
    """A value of field `name` that its spec allows, given the fields drawn before it."""
    lim = dec.limits
    if type(s) is Int:
        hi = lim[s.below] - 1 if s.below else lim[s.upto] if s.upto else 2**63 - 1
        return draw(st.integers(s.lo, hi))
    if type(s) is Real:
        nan_ok = s.nan or (s.nan_at_start and done.get("generation") == 0)
        x = finite(lim[s.bound] if s.bound else 1e300, s.nonneg)
        return draw(st.one_of(x, st.just(math.nan)) if nan_ok else x)
    if type(s) is Bool:
        return draw(st.booleans())
    if type(s) is Pose:
        return np.array(draw(st.lists(finite(1e6), min_size=3, max_size=3)))
    if type(s) is Plan:
        h = lim["plan_len"] // 2
        v = draw(st.lists(finite(lim["v_max"]), min_size=h, max_size=h))
        w = draw(st.lists(finite(lim["omega_max"]), min_size=h, max_size=h))
        return np.array(v + w)
    shape = []
    for d in s.shape:
        if d is None:
            shape.append(draw(st.integers(0, 4)))
        elif type(d) is int:
            shape.append(d)
        elif d.startswith("<="):
            shape.append(draw(st.integers(0, lim[d[2:]])))
        elif d.startswith("="):
            shape.append(len(done[d[1:]]))
        elif d == "neighbours_of_robot":
            shape.append(dec.neighbour_counts[done["robot"]])
        else:
            shape.append(lim[d])
    n = int(np.prod(shape))
    if type(s) is Floats:
        x = finite(1e300, s.nonneg)
        values = draw(st.lists(st.one_of(x, st.just(math.nan)) if s.nan else x, min_size=n, max_size=n))
        return np.array(values, float).reshape(shape)
    if s.robot_ids:
        others = [i for i in range(lim["robots"]) if i != done["robot"]]
        ids = draw(st.lists(st.sampled_from(others), unique=True, max_size=shape[0])) if others else []
        return np.array(ids, np.int64)
    hi = s.hi if s.hi is not None else 2**40
    return np.array(draw(st.lists(st.integers(s.lo, hi), min_size=n, max_size=n)), np.int64).reshape(shape)


@st.composite
def message(draw, dec: Decoder, kind: str | None = None):
    """A valid message of any kind (or `kind`) under the decoder's limits."""
    cls = KINDS[kind or draw(st.sampled_from(sorted(KINDS)))]
    done = {}
    for name, s in _FIELDS[cls]:
        done[name] = draw(field_value(dec, name, s, done))  # a later field may take its length from it
    return cls(**done)


def bits(x):
    if isinstance(x, np.ndarray):
        return x.dtype.str, x.shape, x.tobytes()
    if type(x) is float:
        return struct.pack("<d", x)
    return type(x), x


@settings(max_examples=150)
@given(st.data())
def test_every_valid_message_round_trips_bit_for_bit(data):
    dec = data.draw(limits())
    msg = data.draw(message(dec))
    wire = encode(msg)
    out = dec.decode(wire, msg.key())
    assert type(out) is type(msg)
    for f in fields(msg):
        assert bits(getattr(out, f.name)) == bits(getattr(msg, f.name)), f.name
    assert wire_size(msg) == len(wire)


# untrusted values: every msgpack type, the codec's corner cases, and arrays with their parts wrong
ODD = st.recursive(
    st.one_of(st.none(), st.booleans(), st.integers(-(2**63), 2**64 - 1), st.floats(), st.text(max_size=20),
              st.binary(max_size=40), st.sampled_from(["<f8", "<i8", "<f4", "|O", ">f8", "best", "state"])),
    lambda inner: st.one_of(st.lists(inner, max_size=5), st.dictionaries(st.text(max_size=8), inner, max_size=5),
                            st.tuples(st.sampled_from(["<f8", "<i8"]), st.lists(st.integers(-2, 2**62), max_size=3),
                                      st.binary(max_size=64)).map(list)),
    max_leaves=12)


@st.composite
def untrusted(draw, dec: Decoder):
    """Bytes a peer could send: random bytes, a valid message cut, spliced or with one field
    (or the header) replaced by anything, ragged or huge arrays, another schema."""
    how = draw(st.sampled_from(["bytes", "cut", "splice", "field", "header", "value"]))
    if how == "bytes":
        return draw(st.binary(max_size=300))
    if how == "value":
        return msgpack.packb(draw(ODD))
    wire = encode(draw(message(dec)))
    if how == "cut":
        return wire[:draw(st.integers(0, len(wire)))]
    if how == "splice":
        i = draw(st.integers(0, len(wire)))
        return wire[:i] + draw(st.binary(max_size=12)) + wire[i + draw(st.integers(0, 12)):]
    d = msgpack.unpackb(wire)
    keys = ["schema", "kind"] if how == "header" else [k for k in d if k not in ("schema", "kind")]
    key = draw(st.sampled_from(keys))
    if draw(st.booleans()):
        d[key] = draw(ODD)
    else:
        del d[key]
    return msgpack.packb(d)


@example(data=b"\x92\xa3<f8\x91\xcf\x80\x00\x00\x00\x00\x00\x00\x00")
@settings(max_examples=400, suppress_health_check=[HealthCheck.too_slow])
@given(st.data())
def test_any_bytes_decode_to_a_message_or_a_counted_rejection(data):
    if isinstance(data, bytes):  # the explicit example: bytes alone, under a 3-robot decoder
        dec, raw = Decoder(3, 18, 5, 5, 10.0, math.pi), data
    else:
        dec = data.draw(limits())
        raw = data.draw(untrusted(dec))
    rejects = RejectLog(clock=lambda: 0.0)
    try:
        msg = dec.decode(raw)
    except DecodeError:
        msg = None
    key = msg.key() if msg is not None else "best/0"
    again = dec.try_decode(raw, rejects, key)  # the node's path: never raises, counts what it refuses
    assert (again is None) == (msg is None) and rejects.count == (msg is None)
    if msg is not None:  # what decodes is valid through and through
        assert type(msg) in KINDS.values()
        out = dec.decode(encode(msg), msg.key())
        assert all(bits(getattr(out, f.name)) == bits(getattr(msg, f.name)) for f in fields(msg))


# ---------------------------------------------------------------- the scenario and its flags


def toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):  # JSON's escapes are TOML's, but for a surrogate pair and DEL
        return json.dumps(v, ensure_ascii=False).replace("\x7f", "\\u007f")
    if isinstance(v, float):
        return "nan" if v != v else ("inf" if v > 0 else "-inf") if math.isinf(v) else repr(v)
    if isinstance(v, int):
        return str(v)
    if isinstance(v, dict):
        return "{" + ", ".join(f"{toml_value(k)} = {toml_value(x)}" for k, x in v.items()) + "}"
    return "[" + ", ".join(toml_value(x) for x in v) + "]"


def toml_text(raw: dict) -> str:
    """TOML for a table of scalars, lists and tables (tables inline)."""
    return "".join(f"{toml_value(k)} = {toml_value(v)}\n" for k, v in raw.items())


# the keys a scenario file may set, each as a dotted path; and values of every TOML type
KEYS = ["name", "description", "seed", "duration", "dt", "controller", "gap_every", "robots.count", "robots.initial",
        "robots.initial_poses", "robots.initial_jitter", "robots.radius", "formation.pattern", "formation.offsets",
        "formation.spacing", "graph.kind", "graph.edges", "reference.kind", "reference.speed", "reference.amplitude",
        "mpc.horizon", "mpc.prediction_dt", "mpc.P", "mpc.v_max", "mpc.omega_max", "swarm.particles",
        "swarm.generations", "swarm.inertia", "swarm.c1", "swarm.velocity_limit", "swarm.exchange_every",
        "swarm.neighbour_seeds", "swarm.first_step", "network.mode", "network.exchange_timeout",
        "network.control_timeout", "network.generation_time", "network.compute_budget", "network.speed",
        "network.kill", "network.restart", "network.faults.drop", "network.faults.delay", "network.faults.burst",
        "network.faults.bandwidth", "network.faults.queue", "network.faults.partitions", "network.links",
        "recording.particles_every", "recording.trail", "safety.avoid", "safety.sense_radius", "obstacles",
        "plant.process_noise", "plant.measurement_noise", "plant.mismatch", "plant.rate_limit", "plant.input_delay",
        "dmpc.iterations", "dmpc.relaxation", "gradient.steps", "base", "colour", "mpc.colour", "network.faults.x"]
SCALAR = st.one_of(st.booleans(), st.integers(-3, 300), st.integers(-(2**63), 2**63 - 1),
                   st.floats(-1e3, 1e3), st.sampled_from([0.0, -0.0, 1e-9, 0.5, math.nan, math.inf, -math.inf, 1e300]),
                   st.text(max_size=12), st.sampled_from(["ring", "sync", "async", "complete", "cpso", "dmpc", "line",
                                                          "slots", "poses", "1@0.1", "0|1@0-1", "paper_tuned"]))
VALUE = st.recursive(SCALAR, lambda inner: st.one_of(st.lists(inner, max_size=4),
                                                     st.dictionaries(st.sampled_from(["from", "to", "drop", "x",
                                                                                      "center", "radius"]), inner,
                                                                     max_size=3)), max_leaves=8)
# values that fit their key (so that a fair share of the files load and run)
FITTING = {"seed": st.integers(0, 2**63 - 1), "duration": st.sampled_from([0.2, 1.0, 60.0]),
           "robots.count": st.integers(1, 5), "robots.initial": st.just("slots"),
           "formation.pattern": st.sampled_from(formation.PATTERNS), "graph.kind": st.sampled_from(formation.GRAPHS),
           "swarm.particles": st.integers(1, 8), "swarm.generations": st.integers(1, 4),
           "swarm.exchange_every": st.integers(1, 3), "controller": st.sampled_from(["cpso", "dmpc", "central-pso"]),
           "network.faults.drop": st.sampled_from([0.0, 0.5, 1.0]), "network.faults.delay": st.sampled_from([0.0, 1e-3]),
           "network.faults.queue": st.integers(0, 3), "network.faults.bandwidth": st.sampled_from([50.0, 1e4]),
           "mpc.horizon": st.integers(2, 12), "plant.measurement_noise": st.just([0.01, 0.01]),
           "plant.input_delay": st.integers(0, 3), "swarm.first_step": st.sampled_from(["standstill", "random"]),
           "reference.kind": st.sampled_from(["circle", "line", "lemniscate", "fixed"]),
           "network.kill": st.just(["0@0.1"]), "robots.radius": st.sampled_from([0.0, 0.01])}
CHANGE = st.one_of(st.sampled_from(sorted(FITTING)).flatmap(lambda k: st.tuples(st.just(k), FITTING[k])),
                   st.tuples(st.sampled_from(KEYS), VALUE))
# the fields a check of one key may name instead: those it is checked against
NAMED_WITH = {"dt": ("network.compute_budget", "network.generation_time"),
              "mpc.prediction_dt": ("mpc.omega_max",), "network.mode": ("network.compute_budget",
                                                                       "network.generation_time"),
              "network.compute_budget": ("network.generation_time",), "formation.offsets": ("formation.pattern",),
              "robots.initial": ("robots.initial_poses",), "graph.kind": ("graph.edges",),
              "reference.kind": ("reference.",), "formation.pattern": ("formation.offsets",),
              # the per-robot lists of the file no longer fit another count
              "robots.count": ("formation.offsets", "robots.initial_poses", "graph.edges", "network.kill",
                               "network.restart", "network.faults.partitions", "network.links",
                               "network.generation_time")}


def set_key(raw: dict, dotted: str, value) -> None:
    *tables, leaf = dotted.split(".")
    t = raw
    for name in tables:
        if not isinstance(t.get(name), dict):
            t[name] = {}
        t = t[name]
    t[leaf] = value


def tiny(sc) -> scenario.Scenario:
    """The scenario cut to a few ticks of small swarms: a run of a second at most."""
    return scenario.from_dict(scenario.apply_overrides(sc.source, {
        "duration": 3 * sc.dt, "swarm.particles": min(sc.swarm.particles, 6),
        "swarm.generations": min(sc.swarm.generations, 3), "dmpc.iterations": 2, "gradient.steps": 2,
        "gap_every": 0}))


def runs_inprocess(sc) -> bool:
    return sc.network.mode == "sync" and central_faults(sc) is None and sc.robots <= 6 and sc.mpc.horizon <= 20


def check_tiny_run(sc, out) -> None:
    sc = tiny(sc)
    result = run_inprocess(sc, out, quiet=True, plots=False)
    rows = (out / "metrics.csv").read_text().splitlines()
    assert len(rows) - 1 == result["ticks"] == sc.ticks
    assert summary(out)["robots"] == sc.robots
    again = scenario.from_dict(json.loads((out / "scenario.json").read_text()))  # the run's tables rebuild it
    assert again.robots == sc.robots and again.ticks == sc.ticks


@example(changes=[("robots.count", 1), ("robots.initial_poses", [[0.0, 0.0, 1.5]]),  # a team of one: crashed in
                  ("formation.offsets", [[0.0, 0.0]])])                            # link_prediction_errors
@settings(max_examples=150, suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(st.lists(CHANGE, min_size=1, max_size=3))
def test_a_scenario_file_loads_or_exits_2_naming_the_key(tmp_path_factory, changes):
    raw = json.loads(json.dumps(PAPER_RAW))
    for key, value in changes:
        set_key(raw, key, value)
    path = tmp_path_factory.mktemp("sc") / "s.toml"
    try:
        path.write_text(toml_text(raw))
    except UnicodeEncodeError:  # a lone surrogate: no file holds it
        return
    try:
        sc = scenario.load(path)
    except ScenarioError as e:
        named = e.field.split("[")[0]
        allowed = {k for k, _ in changes} | {x for k, _ in changes for x in NAMED_WITH.get(k, ())}
        assert any(named == a or named.startswith(a + ".") or a.startswith(named + ".") or
                   (a.endswith(".") and named.startswith(a)) or (named == "file" and a == "base")
                   for a in allowed), (e.field, changes)
        assert f"scenario field '{e.field}'" in str(e) and "expected" in str(e)
        event("exit 2")
        return
    event("loads")
    if runs_inprocess(sc):
        event("ran")
        check_tiny_run(sc, tmp_path_factory.mktemp("run"))


# flags a user might get wrong, with good and bad values; the run is kept tiny by the first flags
FLAG_VALUES = {
    "robots": st.sampled_from(["1", "2", "4", "0", "-1", "257", "x", "2.5"]),
    "graph": st.sampled_from(["ring", "chain", "star", "complete", "mesh"]),
    "formation": st.sampled_from(["line", "grid", "wedge", "blob"]),
    "drop": st.sampled_from(["0", "0.3", "1", "1.5", "-0.1", "nan", "x"]),
    "delay": st.sampled_from(["0", "5", "-1", "inf"]),
    "jitter": st.sampled_from(["0", "2", "-2"]),
    "bandwidth": st.sampled_from(["100", "0", "-5", "inf"]),
    "queue": st.sampled_from(["0", "2", "-1", "x"]),
    "burst": st.sampled_from([["0.1", "0.5"], ["2", "0.5"], ["0.1"]]),
    "seed": st.sampled_from(["0", "7", "-1", "1.5"]),
    "kill": st.sampled_from(["0@0.1", "1@0", "9@0", "1", "1@-1", "x@y"]),
    "restart": st.sampled_from(["0@0.2", "1@x"]),
    "partition": st.sampled_from(["0|1@0-1", "0,1@0-1", "0|1@2-1", "0|9@0-1"]),
    "exchange-every": st.sampled_from(["1", "2", "0"]),
    "generation-time": st.sampled_from(["0.5", "0", "500", "-1"]),
    "budget": st.sampled_from(["50", "0", "1000"]),
    "mode": st.sampled_from(["sync", "async"]),
    "controller": st.sampled_from(["cpso", "dmpc", "gradient", "central-pso"]),
    "measurement-noise": st.sampled_from([["0.01", "0.01"], ["-1", "0"]]),
    "process-noise": st.sampled_from([["0.001", "0.0"], ["nan", "0"]]),
    "mismatch": st.sampled_from(["0.1", "1", "-0.1"]),
    "input-delay": st.sampled_from(["1", "-1", "2000"]),
    "radius": st.sampled_from(["0.01", "-1"]),
}


@example(flags=[("robots", "1")])
@settings(max_examples=40, suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(st.lists(st.sampled_from(sorted(FLAG_VALUES)).flatmap(lambda n: st.tuples(st.just(n), FLAG_VALUES[n])),
                min_size=1, max_size=4, unique_by=lambda f: f[0]))
def test_flags_exit_2_naming_field_and_flag_or_run(tmp_path_factory, capsys, flags):
    out = tmp_path_factory.mktemp("flags") / "out"
    argv = ["--inprocess", "--quiet", "--no-record", "--duration", "0.3", "--particles", "5", "--generations", "3",
            "--out", str(out)]
    for name, value in flags:
        argv += [f"--{name}", *([value] if isinstance(value, str) else value)]
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr("viz.plots.make_plots_or_warn", lambda out_dir: None)  # figures are not what is tested
        try:
            code = launch.main(argv)
        except SystemExit as e:  # argparse and parser.error: a bad value or a combination refused
            code = e.code
    err = capsys.readouterr().err
    assert code in (0, 2), err
    event(f"exit {code}")
    if code == 2:
        assert not out.exists() or not (out / "summary.json").exists()
        m = re.search(r"scenario field '([^']+)'", err)
        if m:  # a scenario field: named, with the flag that set it
            flag = cli.flag_of(m[1])
            assert flag is not None and flag.name in {n for n, _ in flags} | {"duration", "particles", "generations"}
            assert f"(set by --{flag.name})" in err, err
        else:
            assert "error:" in err and "Traceback" not in err
    else:
        ticks = len((out / "metrics.csv").read_text().splitlines()) - 1
        assert ticks == summary(out)["ticks"] == 3


@st.composite
def team(draw):
    """A small team: one robot, two on a ring, a graph with an isolated robot, or any."""
    robots = draw(st.integers(1, 4))
    ov = {"robots.count": robots, "duration": 0.3, "swarm.particles": 5, "swarm.generations": 3,
          "seed": draw(st.integers(0, 2**32)),
          "formation.pattern": draw(st.sampled_from(formation.PATTERNS)),
          "controller": draw(st.sampled_from(["cpso", "cpso", "dmpc", "gradient", "central-pso"])),
          "dmpc.iterations": 2, "gradient.steps": 2}
    pairs = [[i, j] for i in range(robots) for j in range(i + 1, robots)]
    kind = draw(st.sampled_from(formation.GRAPHS + (("explicit",) if pairs else ())))
    ov["graph.kind"] = kind
    if kind == "explicit":  # a non-empty edge list that may leave a robot out
        ov["graph.edges"] = draw(st.lists(st.sampled_from(pairs), min_size=1, unique=True))
    if ov["controller"] != "central-pso" and draw(st.booleans()):
        ov["network.faults.drop"] = draw(st.sampled_from([0.3, 1.0]))
    return scenario.load(None, ov)


@example(sc=scenario.load(None, {"robots.count": 1, "duration": 0.3, "swarm.particles": 5, "swarm.generations": 3}))
@example(sc=scenario.load(None, {"robots.count": 3, "graph.kind": "explicit", "graph.edges": [[0, 1]],
                                 "duration": 0.3, "swarm.particles": 5, "swarm.generations": 3}))
@settings(max_examples=12, suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(team())
def test_degenerate_teams_run_and_write_their_outputs(tmp_path_factory, sc):
    check_tiny_run(sc, tmp_path_factory.mktemp("team"))


def test_a_team_of_one_has_no_links_and_tracks_alone(tmp_path):
    """--robots 1: plain MPC tracking. The summary has no link and no prediction error,
    and the robot follows the reference (the crash in link_prediction_errors, kept)."""
    sc = scenario.load(None, {"robots.count": 1, "duration": 1.0, "swarm.particles": 20, "swarm.generations": 10})
    assert sc.neighbours == ((),)
    result = run_inprocess(sc, tmp_path, quiet=True, plots=False)
    assert result["ticks"] == 10 and result["prediction_error"]["links"] == {}
    assert result["messages"]["sent"] == 10 * 11 and result["messages"]["links"] == {}
    assert result["formation_error"]["max"] == 0.0  # one robot is always in its own formation
    assert result["tracking_error"]["final"] < 0.1


def test_link_prediction_errors_of_no_links_and_no_ticks():
    one = RunLog(scenario.load(None, {"robots.count": 1}))
    assert one.link_prediction_errors() == {}
    three = RunLog(scenario.load(None))
    assert three.link_prediction_errors() == dict.fromkeys(["0->1", "0->2", "1->0", "1->2", "2->0", "2->1"])


# ---------------------------------------------------------------- the link model


LINK_PARAMS = st.builds(
    LinkParams, delay=st.sampled_from([0.0, 1e-4, 2e-3]), jitter=st.sampled_from([0.0, 5e-4, 6e-3]),
    jitter_distribution=st.sampled_from(["uniform", "normal", "exponential"]),
    drop=st.sampled_from([0.0, 0.3, 1.0]), burst=st.sampled_from([None, (0.1, 0.5)]),
    bandwidth=st.sampled_from([math.inf, 50.0, 400.0, 5000.0]), queue=st.sampled_from([None, 0, 1, 3]))
SENDS = st.lists(st.tuples(st.integers(0, 2_000_000), st.integers(1, 600)), min_size=1, max_size=60)


@settings(max_examples=150)
@given(LINK_PARAMS, SENDS)
def test_a_link_is_fifo_bounded_and_never_early(params, sends):
    """Sends at non-decreasing times (gaps in ns, sizes in bytes): each transmission ends
    no earlier than its send plus its bytes' time, after the one before it; no message
    finds more than `queue` waiting; what is sent occupies the link for exactly its bytes."""
    link = Link(params)
    t, accepted, busy = 0, [], 0
    for gap, size in sends:
        t += gap
        bound = link.earliest_arrival(t)
        end = link.transmit(t, size)
        if end is None:
            assert params.queue is not None and not math.isinf(params.bandwidth)
            continue
        duration = 0 if math.isinf(params.bandwidth) else math.ceil(size * link.ns_per_byte)
        assert end >= t + duration and end + link.least_delay >= bound
        if accepted:
            assert end >= accepted[-1][1]  # first in, first out
            assert end - duration >= accepted[-1][1]  # it starts once the link is free
        accepted.append((t, end, duration))
        busy += duration
        if params.queue is not None:  # the messages handed over and not begun, this one included
            assert sum(1 for _, e, d in accepted if e - d > t) <= params.queue
    if not math.isinf(params.bandwidth):
        assert sum(d for *_, d in accepted) == busy and accepted[-1][1] >= accepted[0][0] + busy


@st.composite
def traffic(draw):
    """Bests of two neighbours to robot 0 over a few ticks, in send order, some senders
    restarting (their seq goes back), with the receiver taking at random times."""
    sc = scenario.load(None, {"duration": 1.0, "swarm.generations": 4, "network.generation_time": 0.002})
    timing = Timing(sc)
    events, seq = [], {1: 0, 2: 0}
    for tick in range(draw(st.integers(1, 4))):
        for gen in range(5):
            for sender in (1, 2):
                if draw(st.integers(0, 9)) == 0:
                    seq[sender] = 0  # a restarted agent
                events.append(("offer", Best(sender, tick, gen, np.zeros(3), np.zeros(18), 0.5, gen == 4,
                                             seq[sender]), timing.round_time(sender, tick, gen)))
                seq[sender] += 1
            if draw(st.booleans()):
                events.append(("take", (tick, gen), timing.round_time(0, tick, gen) + draw(st.integers(0, 10**7))))
    return timing, events


@settings(max_examples=120)
@given(LINK_PARAMS, traffic(), st.integers(0, 2**32))
def test_the_inbox_hands_out_nothing_older_and_its_accounts_close(params, traffic, seed):
    timing, events = traffic
    faults = FaultModel(FaultConfig(default=params), seed)
    inbox = Inbox(0, (1, 2), timing, faults)
    offered = {1: [0, 0], 2: [0, 0]}  # messages, bytes
    counts = {name: [0, 0] for name in ("received", "dropped", "overflow", "bytes", "bytes_received")}
    handed_newest = {1: (-1, -1), 2: (-1, -1)}
    handed = {1: 0, 2: 0}

    def add_counts():
        c = inbox.take_counts()
        for name in counts:
            counts[name] = [a + b for a, b in zip(counts[name], c[name].tolist())]

    def take(stamp, now):
        for m in inbox.take(stamp, now):
            assert (m.tick, m.generation) > handed_newest[m.robot], "an older best handed out after a newer one"
            handed_newest[m.robot] = (m.tick, m.generation)
            handed[m.robot] += 1

    for what, x, t in events:
        if what == "offer":
            size = wire_size(x)
            offered[x.robot][0] += 1
            offered[x.robot][1] += size
            inbox.offer(x, size, t)
        else:
            take(x, t)
            if t % 3 == 0:
                add_counts()
    in_flight = [sum(1 for e in inbox.arriving if e[2] == k) + len(inbox.senders[k].arrived) for k in (0, 1)]
    add_counts()
    for k, i in enumerate((1, 2)):
        sent, size = offered[i]
        # every best offered is delivered (now or later), lost or overflowed: once
        assert sent == counts["received"][k] + counts["dropped"][k] + counts["overflow"][k]
        assert counts["bytes"][k] == size and counts["bytes_received"][k] <= size  # bytes conserved
        assert handed[i] + in_flight[k] <= counts["received"][k]  # nothing handed twice, nothing made up
    take((99, 0), 2**62)  # everything arrives: what was delivered is handed out or superseded
    assert not inbox.arriving and all(not s.arrived for s in inbox.senders)
    if params.drop == 0 and params.burst is None and params.queue is None and params.jitter == 0:
        assert handed == {i: offered[i][0] for i in (1, 2)}  # a perfect link in order: every best handed out


def test_a_best_overtaken_by_jitter_is_not_handed_out_after_the_newer_one():
    """Found by the property above: with 6 ms of jitter on a 2 ms pace, robot 1's best of
    generation 0 arrived after its generation 2 and was handed out after it."""
    sc = scenario.load(None, {"robots.count": 2, "swarm.generations": 4, "network.generation_time": 0.002})
    timing = Timing(sc)
    inbox = Inbox(0, (1,), timing, FaultModel(FaultConfig(default=LinkParams(jitter=0.006)), 0))
    for g in range(5):
        inbox.offer(Best(1, 0, g, np.zeros(3), np.zeros(18), 0.5, g == 4, g), 270, timing.round_time(1, 0, g))
    arrivals = sorted((a, m.generation) for a, _, _, m in inbox.arriving)
    assert [g for _, g in arrivals] != sorted(g for _, g in arrivals)  # the link reordered them
    handed = [m.generation for a, _ in arrivals for m in inbox.take((0, 4), a)]
    assert handed == sorted(set(handed)) and handed[-1] == 4 and len(handed) < 5


# ---------------------------------------------------------------- the plant's disturbances


@settings(max_examples=60)
@given(st.integers(0, 2**63 - 1), st.permutations([(p, j, k) for p in (disturbances.PROCESS, disturbances.MEASUREMENT)
                                                   for j in range(3) for k in range(3)]))
def test_a_disturbance_is_the_same_draw_in_any_order_of_calls(seed, order):
    """Noise is keyed by (seed, purpose, robot, tick): any order of calls, and a plant of
    another size, give the same draw; another seed another one."""
    reference = {key: disturbances.draw(seed, *key, 3) for key in sorted(order)}
    for key in order:
        assert np.array_equal(disturbances.draw(seed, *key, 3), reference[key])
    noise = [disturbances.Noise((0.1, 0.2), seed, disturbances.MEASUREMENT, robots) for robots in (3, 8)]
    for p, j, k in order:
        if p == disturbances.MEASUREMENT:
            a, b = noise[0].of(j, k), noise[1].of(j, k)
            assert np.array_equal(a, b) and np.array_equal(a, np.array([0.1, 0.1, 0.2]) * reference[p, j, k])
    other = disturbances.draw(seed ^ 1, *order[0], 3)
    assert not np.array_equal(other, reference[order[0]])
    gains = [disturbances.Actuators(disturbances.Disturbances(mismatch=0.3), robots, seed).gains for robots in (3, 5)]
    assert np.array_equal(gains[0], gains[1][:3]) and np.all(np.abs(gains[1] - 1) <= 0.3)


# ---------------------------------------------------------------- the limits


def test_every_limit_is_declared_once_and_named_where_it_is_hit(tmp_path):
    assert LIMITS.robots >= 2 and LIMITS.horizon >= 2
    for field_name, value, limit in [("robots.count", LIMITS.robots + 1, "robots"),
                                     ("mpc.horizon", LIMITS.horizon + 1, "horizon"),
                                     ("swarm.particles", LIMITS.particles + 1, "particles"),
                                     ("swarm.generations", LIMITS.generations + 1, "generations"),
                                     ("name", "n" * (LIMITS.string + 1), "string"),
                                     ("description", "d" * (LIMITS.string + 1), "string")]:
        raw = json.loads(json.dumps(PAPER_RAW))
        set_key(raw, field_name, value)
        with pytest.raises(ScenarioError, match=re.escape(f"the limit {limit} = ")) as e:
            scenario.from_dict(raw)
        assert e.value.field == field_name
    big = tmp_path / "big.toml"
    big.write_text("# " + "x" * LIMITS.scenario_bytes + "\n")
    with pytest.raises(ScenarioError, match="the limit scenario_bytes = "):
        scenario.load(big)
    dec = Decoder(3, 18, 5, 5, 10.0, math.pi)
    with pytest.raises(DecodeError, match="the limit message_bytes = "):
        dec.decode(b"\x00" * (LIMITS.message_bytes + 1))
    with pytest.raises(DecodeError, match="the limit string = "):
        dec.decode(msgpack.packb({"schema": 3, "kind": "k" * (LIMITS.string + 1)}))
    with pytest.raises(ValueError, match="the limit robots = "):
        Decoder(LIMITS.robots + 1, 18, 5, 5, 10.0, math.pi)
    with pytest.raises(ValueError, match="the limit horizon = "):
        Decoder(3, 2 * LIMITS.horizon, 5, 5, 10.0, math.pi)


def test_the_largest_messages_a_scenario_allows_fit_the_message_limit():
    """A scenario at every limit at once loads only if its largest message (a telemetry of
    G generations and P particles, a control of every neighbour's horizon, a record of
    every link) fits message_bytes, and the error names the field that does not."""
    with pytest.raises(ScenarioError, match="message_bytes") as e:
        scenario.load(None, {"swarm.generations": LIMITS.generations, "network.mode": "async"})
    assert e.value.field == "swarm.generations"
    sc = scenario.load(None, {"robots.count": 64, "graph.kind": "complete", "mpc.horizon": 50})
    dec = Decoder.for_scenario(sc)
    assert max(dec.largest().values()) <= LIMITS.message_bytes
