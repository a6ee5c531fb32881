"""A distributed run's trace: every decision the clock rather than the seed made, so that
`launch.py --replay RUN_DIR` can rerun it in-process bit for bit (runtime/replay.py).

Given the scenario and its seed, a run is decided by what its processes happened to see:
- each agent, at each exchange round: which best of each neighbour was the newest it was
  handed (stamp and sequence number), or none; the rounds it ran in a tick (realtime's
  anytime stop) and the ticks whose state it acted on;
- the plant, at each tick: which robots' controls it applied, and which fell back;
- kills and restarts: an agent's life runs from its first tick to its last; a restarted
  agent is a new life.

Format: Arrow IPC streams (https://arrow.apache.org/docs/format/Columnar.html#ipc-streaming-format),
one per role and agent process life, in RUN_DIR/trace/: `plant.arrows`, and
`agent-<j>-<n>.arrows` for a process of robot j alone (n: the process's life) or
`agents-<first>-<last>-<n>.arrows` for a process of several (`--agents-per-process`),
zstd-compressed, one record batch per tick, written before the process publishes its
controls (the plant: after it advanced the tick), so a killed process or run leaves a
readable prefix of complete ticks. Any Arrow reader opens them, e.g.
`pyarrow.ipc.open_stream(open(path, "rb")).read_all()`. Each stream's schema metadata
says what wrote it: the format and its version, the role, the scenario's digest and the
code's (the controllers and the plant), its robots and their neighbours.

Columns, agents (a row per robot and exchange round): robot, life (the robot's life in
this stream: a robot restarted inside its process of several starts a new one), tick,
round, final (its last round of the tick), wall_ns (the process's monotonic clock when
the round's take returned), best (a digest of the best it published at the round), and
per neighbour of the robot, in the scenario's order: from_tick, from_round, from_seq (the
newest best of that neighbour handed over at the round; -1: nothing newer than before).
A reader splits a stream into one per robot and life (`read`). The plant (a row per tick): tick, wall_ns
(after the tick's advance), applied (per robot: the tick of the control applied, -1:
the fallback), control (per robot: a digest of the control applied; 0 for a
fallback), events (the agent events noted during the tick, as JSON).
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import struct
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.ipc as ipc

import agents
from broker_free_sim import kernel_cache

FORMAT = "formation-mpc trace"
VERSION = 2  # 2: an agent stream per process (its robots' rows, robot and life columns); 1: one per robot
TRACE_DIR = "trace"
NONE = -1
_OPTIONS = ipc.IpcWriteOptions(compression="zstd")


class TraceError(ValueError):
    """A trace that does not fit its scenario or this version, or cannot be read: says which record."""


# ---------------------------------------------------------------- digests
def _digest(*parts: bytes) -> int:
    return int.from_bytes(hashlib.blake2b(b"".join(parts), digest_size=8).digest(), "little", signed=True)


_WEIGHTS = (np.arange(1, 129, dtype=np.uint64) * np.uint64(0x9E3779B97F4A7C15)) | np.uint64(1)  # odd: no bit lost


def best_digests(poses, plans, costs) -> np.ndarray:
    """64 bits of each best's content, its pose, plan and cost (what a neighbour acts on),
    for a tick's bests at once: a sum of their float64 words (as integers) with odd
    weights, mod 2**64, so that any change of one word changes it. Not a cryptographic
    hash: it tells a replay that diverged from the run it replays."""
    words = np.column_stack([np.asarray(poses, float), np.asarray(plans, float), np.asarray(costs, float)])
    with np.errstate(over="ignore"):
        return (words.view(np.uint64) * _WEIGHTS[:words.shape[1]]).sum(axis=1, dtype=np.uint64).view(np.int64)


def best_digest(best) -> int:
    """best_digests of one best."""
    return int(best_digests(best.pose[None], best.plan[None], [best.cost])[0])


def control_digest(control) -> int:
    """64 bits of a control's content: the input applied and the plan the plant falls back on."""
    return _digest(np.asarray(control.plan, float).tobytes(), struct.pack("<ddd", control.v, control.omega,
                                                                          control.cost))


def scenario_digest(scenario) -> str:
    """The validated tables, overrides applied (what scenario.json holds), as a digest."""
    return hashlib.sha256(json.dumps(scenario.source, sort_keys=True).encode()).hexdigest()[:16]


@functools.cache
def code_digest() -> str:
    """The sources a replay depends on: the controllers (agents/) and the core (broker_free_sim/),
    read once per process."""
    return kernel_cache.source_digest(Path(kernel_cache.__file__).parent, Path(agents.__file__).parent)


# ---------------------------------------------------------------- writing
def clear(out_dir: Path) -> None:
    """Remove an earlier run's trace from a reused folder (before any role of this run starts)."""
    for old in (Path(out_dir) / TRACE_DIR).glob("*.arrows"):
        old.unlink()


HANDED = (("from_tick", pa.int32(), np.int32), ("from_round", pa.int32(), np.int32), ("from_seq", pa.int64(), np.int64))


def agent_schema() -> pa.Schema:
    """Per-neighbour columns are lists, as long as the row's robot has neighbours
    (variable-size lists: robots differ, and Arrow has no fixed-size list of 0)."""
    return pa.schema([("robot", pa.int32()), ("life", pa.int32()), ("tick", pa.int32()), ("round", pa.int32()),
                      ("final", pa.bool_()), ("wall_ns", pa.int64()), ("best", pa.int64()),
                      *[(name, pa.list_(kind)) for name, kind, _ in HANDED]])


def plant_schema(m: int) -> pa.Schema:
    return pa.schema([("tick", pa.int32()), ("wall_ns", pa.int64()), ("applied", pa.list_(pa.int32(), m)),
                      ("control", pa.list_(pa.int64(), m)), ("events", pa.string())])


def _metadata(scenario, role: str, run_id: str, **extra) -> dict:
    return {"format": FORMAT, "version": str(VERSION), "role": role, "run": run_id, "scenario": scenario_digest(scenario),
            "code": code_digest(), "mode": scenario.network.mode, **{k: json.dumps(v) for k, v in extra.items()}}


class _Stream:
    """One Arrow IPC stream, a record batch at a time, each on disk when written."""

    def __init__(self, path: Path, schema: pa.Schema):
        self.schema = schema
        self.file = open(path, "wb")
        self.writer = ipc.new_stream(self.file, schema, options=_OPTIONS)
        self.file.flush()

    def write(self, columns: list) -> None:
        self.writer.write_batch(pa.record_batch(columns, schema=self.schema))
        self.file.flush()  # to the kernel: a SIGKILL after this keeps the batch

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.file.close()
            self.writer = None


def _new_life(folder: Path, stem: str) -> tuple[int, Path]:
    """The next free life number of an agent process's stream (a restarted process is a new
    life) and its file."""
    life = 0
    while True:
        path = folder / f"{stem}-{life}.arrows"
        try:
            os.close(os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644))
            return life, path
        except FileExistsError:
            life += 1


class AgentTrace:
    """One agent process's stream: a row per robot and exchange round, a batch per tick (see
    the module docstring). `robots`: the robots it holds (one, or a group)."""

    def __init__(self, out_dir: Path, scenario, robots, run_id: str = ""):
        folder = Path(out_dir) / TRACE_DIR
        folder.mkdir(parents=True, exist_ok=True)
        robots = [int(robots)] if isinstance(robots, (int, np.integer)) else [int(j) for j in robots]
        self.neighbours = {j: tuple(scenario.neighbours[j]) for j in robots}
        self.index = {j: {i: k for k, i in enumerate(nb)} for j, nb in self.neighbours.items()}
        stem = f"agent-{robots[0]}" if len(robots) == 1 else f"agents-{robots[0]}-{robots[-1]}"
        role = f"agent:{robots[0]}" if len(robots) == 1 else f"agents:{robots[0]}-{robots[-1]}"
        self.process_life, path = _new_life(folder, stem)
        schema = agent_schema().with_metadata(
            _metadata(scenario, role, run_id, robots=robots, life=self.process_life,
                      neighbours={str(j): list(nb) for j, nb in self.neighbours.items()}))
        self.stream = _Stream(path, schema)
        self.life = dict.fromkeys(robots, 0)  # each robot's life in this stream
        self.blocks: list[tuple] = []  # the tick's rows so far, in blocks of arrays
        self.pending: dict[int, list] = {}  # and as rows of Python values (round_done), by robot

    def restart(self, robot: int) -> None:
        """robot, held by this process with others, is a new agent: its rows a new life."""
        self.life[robot] += 1

    def round_done(self, best, taken) -> None:
        """The round of `best` (published) and the neighbours' bests handed over (None: its
        last round): a row kept as Python values until the tick is done (a round's cost here
        is on an agent's critical path)."""
        j = best.robot
        index = self.index[j]
        handed = [[NONE, NONE, NONE] for _ in index]
        for m in taken or ():
            h = handed[index[m.robot]]
            if (m.tick, m.generation) > (h[0], h[1]):
                h[0], h[1], h[2] = m.tick, m.generation, m.seq
        # a copy of the plan: a controller may reuse its array, and the digest is of what it sent
        self.pending.setdefault(j, []).append((best.tick, best.generation, best.final, time.monotonic_ns(), best.pose,
                                               best.plan.copy(), best.cost, handed))

    def rows(self, robot, ticks, rounds, finals, walls, poses, plans, costs, handed) -> None:
        """Rounds of robot's tick, as arrays, a row each: handed (rows, neighbours, 3) the
        newest (tick, round, seq) of each neighbour handed over, NONE for nothing."""
        n = len(rounds)
        self.blocks.append((np.full(n, robot, np.int32), np.full(n, self.life[robot], np.int32),
                            np.asarray(ticks, np.int32), np.asarray(rounds, np.int32), np.asarray(finals, np.bool_),
                            np.asarray(walls, np.int64), np.asarray(poses, float), np.asarray(plans, float),
                            np.asarray(costs, float), np.asarray(handed, np.int64).reshape(n, -1, 3)))

    def tick_done(self) -> None:
        """The tick's rows to disk (before its controls are published)."""
        for j, rows in self.pending.items():
            ticks, rounds, finals, walls, poses, plans, costs, handed = zip(*rows)
            self.rows(j, ticks, rounds, finals, walls, np.array(poses), np.array(plans), costs,
                      np.array(handed, np.int64).reshape(len(rows), -1, 3))
        self.pending = {}
        if not self.blocks:
            return
        blocks, self.blocks = self.blocks, []
        robots, lives, ticks, rounds, finals, walls, poses, plans, costs = (
            np.concatenate([b[i] for b in blocks]) for i in range(9))
        widths = np.repeat([b[9].shape[1] for b in blocks], [len(b[0]) for b in blocks])
        offsets = pa.array(np.concatenate([[0], np.cumsum(widths)]).astype(np.int32))
        flat = np.concatenate([b[9].reshape(-1, 3) for b in blocks])
        handed = [pa.ListArray.from_arrays(offsets, pa.array(flat[:, c].astype(dtype), kind))
                  for c, (_, kind, dtype) in enumerate(HANDED)]
        digests = best_digests(poses, plans, costs)
        self.stream.write([pa.array(robots, pa.int32()), pa.array(lives, pa.int32()), pa.array(ticks, pa.int32()),
                           pa.array(rounds, pa.int32()), pa.array(finals), pa.array(walls, pa.int64()),
                           pa.array(digests), *handed])

    def close(self) -> None:
        self.tick_done()
        self.stream.close()


class TeamTrace:
    """The rounds of a team's robots (agents/team.py), gathered a round at a time for all of
    them and written a tick at a time: into one stream of the process (an agent process,
    `AgentTrace(out_dir, scenario, robots)`: a restart is a new life in it), or one per
    robot (the in-process runtime's model trace: a restart is a new file)."""

    def __init__(self, team, out_dir: Path, scenario, run_id: str, per_robot: bool = False):
        self.team = team
        self.per_robot = per_robot
        if per_robot:
            self.open = lambda j: AgentTrace(out_dir, scenario, [j], run_id)
            self.traces = {j: self.open(j) for j in team.robots}
        else:
            shared = AgentTrace(out_dir, scenario, team.robots, run_id)
            self.traces = dict.fromkeys(team.robots, shared)
        self.chunks: list[tuple] = []

    def streams(self) -> list[AgentTrace]:
        return list({id(t): t for t in self.traces.values()}.values())

    def end(self, robot: int) -> None:
        """robot's agent stopped (killed): its life's rows end here."""
        if self.per_robot:
            self.traces[robot].close()

    def restart(self, robot: int) -> None:
        """robot's agent is a new life."""
        if self.per_robot:
            self.traces[robot].close()
            self.traces[robot] = self.open(robot)
        else:
            self.traces[robot].restart(robot)

    def traced(self, rounds):
        """run_steps' exchange `rounds`, each round's bests and what they were handed traced (StepsTeam)."""
        def traced_rounds(bests):
            taken = rounds(bests)
            for j, best in bests.items():
                self.traces[j].round_done(best, taken[j])
            return taken
        return traced_rounds

    def rounds(self, due, rounds, finals, poses, plans, costs, handed, taking) -> None:
        """Rounds of a CPSOTeam done: robot due[t] (a team index) published round rounds[t]
        (final: finals[t]) with the best poses[t], plans[t], costs[t], and took its round
        (taking, a mask by team index: a final round takes nothing); handed (slots, 3) what
        each slot of a taking robot was handed over."""
        self.chunks.append((due.copy(), rounds.copy(), finals.copy(), time.monotonic_ns(), np.array(poses),
                            np.array(plans), np.array(costs), np.where(taking[self.team.links.receiver, None],
                                                                       handed, NONE)))

    def tick_done(self, tick: int) -> None:
        """The tick's rows to disk (before the controls go out): each robot's rows, the
        rounds' chunks gathered by robot in one sort (robots publish and take at their own
        moments in a dataflow schedule)."""
        chunks, self.chunks = self.chunks, []
        team = self.team
        if chunks:
            a = team.arrays
            sizes = [len(c[0]) for c in chunks]
            due = np.concatenate([c[0] for c in chunks])
            at_chunk = np.repeat(np.arange(len(chunks)), sizes)
            rounds, finals, poses, plans, costs = (np.concatenate([c[i] for c in chunks]) for i in (1, 2, 4, 5, 6))
            walls = np.repeat(np.array([c[3] for c in chunks], np.int64), sizes)
            handed = np.stack([c[7] for c in chunks])  # (chunks, slots, 3)
            order = np.argsort(due, kind="stable")  # by robot, each robot's rows in the order they came
            bounds = np.flatnonzero(np.diff(due[order])) + 1
            for rows in np.split(order, bounds):
                r = int(due[rows[0]])
                j = team.robots[r]
                s = a.slots(r)
                self.traces[j].rows(j, np.full(len(rows), tick), rounds[rows], finals[rows], walls[rows], poses[rows],
                                    plans[rows], costs[rows], handed[np.ix_(at_chunk[rows], np.arange(s.start, s.stop))])
        for trace in self.streams():
            trace.tick_done()

    def close(self) -> None:
        for trace in self.streams():
            trace.close()


class PlantTrace:
    """The plant: a row per tick (see the module docstring)."""

    def __init__(self, out_dir: Path, scenario, run_id: str = ""):
        folder = Path(out_dir) / TRACE_DIR
        folder.mkdir(parents=True, exist_ok=True)
        self.m = scenario.robots
        schema = plant_schema(self.m).with_metadata(_metadata(scenario, "plant", run_id, robots=self.m))
        self.stream = _Stream(folder / "plant.arrows", schema)
        self.events_seen = 0

    def tick_done(self, record, controls, events: list) -> None:
        """Tick k advanced with `controls`: which were applied (TickRecord.fallback says), their digests."""
        m = self.m
        applied = [NONE if record.fallback[j] else record.tick for j in range(m)]
        digests = [0 if record.fallback[j] else control_digest(controls[j]) for j in range(m)]
        new, self.events_seen = events[self.events_seen:], len(events)
        self.stream.write([pa.array([record.tick], pa.int32()), pa.array([time.monotonic_ns()], pa.int64()),
                           pa.FixedSizeListArray.from_arrays(pa.array(applied, pa.int32()), m),
                           pa.FixedSizeListArray.from_arrays(pa.array(digests, pa.int64()), m),
                           pa.array([json.dumps(new) if new else ""])])

    def close(self) -> None:
        self.stream.close()


# ---------------------------------------------------------------- reading
@dataclass
class Stream:
    """One stream read back (or one robot's life in an agent process's stream): its
    metadata, its columns as numpy arrays, and whether it ended cleanly."""

    path: Path
    meta: dict
    columns: dict = field(default_factory=dict)
    complete: bool = True  # False: cut short (a killed process), the complete batches kept
    label: str = ""  # how messages name it (default: the file's name)

    def __post_init__(self):
        self.label = self.label or self.path.name

    @property
    def rows(self) -> int:
        return len(self.columns["tick"])


def _read_table(path: Path) -> tuple[dict, pa.Table, bool]:
    """A stream's metadata, its complete batches (a torn last batch, from a killed writer,
    is left out) and whether it ended cleanly."""
    try:
        f = open(path, "rb")
    except OSError as e:
        raise TraceError(f"{path}: cannot read: {e.strerror}") from e
    with f:
        try:
            reader = ipc.open_stream(f)
        except (pa.ArrowInvalid, OSError) as e:
            raise TraceError(f"{path}: not an Arrow IPC stream ({e})") from e
        schema = reader.schema
        meta = {k.decode(): v.decode() for k, v in (schema.metadata or {}).items()}
        batches, complete = [], True
        while True:
            try:
                batches.append(reader.read_next_batch())
            except StopIteration:
                break
            except (pa.ArrowInvalid, OSError):  # torn: the writer was killed mid-batch, or no end marker
                complete = False
                break
        # an IPC stream ends with an end-of-stream marker: a stream a killed process left has none
        if complete and f.tell() < os.path.getsize(path):
            complete = False
    if meta.get("format") != FORMAT:
        raise TraceError(f"{path}: not a {FORMAT} (schema metadata format={meta.get('format')!r})")
    return meta, pa.Table.from_batches(batches, schema=schema), complete


def _columns(path: Path, table: pa.Table, width: int | None) -> dict:
    """A table's columns as numpy arrays, its list columns (n, width) (a fixed-size list's own
    width when `width` is None)."""
    columns = {}
    for name in table.schema.names:
        col = table.column(name)
        if pa.types.is_fixed_size_list(col.type) or pa.types.is_list(col.type):
            w = col.type.list_size if pa.types.is_fixed_size_list(col.type) else width
            flat = col.combine_chunks().flatten().to_numpy(zero_copy_only=False) if len(col) else np.zeros(0, np.int64)
            if flat.size != len(col) * w:
                raise TraceError(f"{path}: column {name} does not hold {w} values a row")
            columns[name] = np.asarray(flat).reshape(len(col), w)
        elif pa.types.is_string(col.type):
            columns[name] = col.to_pylist()
        else:
            columns[name] = col.to_numpy()
    return columns


def read_stream(path: Path) -> Stream:
    """A stream read back whole: the plant's, or an agent process's of one robot."""
    meta, table, complete = _read_table(path)
    width = None
    if "neighbours" in meta:
        neighbours = json.loads(meta["neighbours"])
        if len(neighbours) != 1:
            raise TraceError(f"{path}: a stream of {len(neighbours)} robots: read it by robot (read)")
        width = len(next(iter(neighbours.values())))
    return Stream(path, meta, _columns(path, table, width), complete)


def agent_lives(path: Path) -> list[Stream]:
    """An agent process's stream split into each robot's lives (in the order of its rows),
    each a Stream of its own with the metadata of one robot: robot, neighbours and life."""
    meta, table, complete = _read_table(path)
    try:
        neighbours = {int(j): list(nb) for j, nb in json.loads(meta["neighbours"]).items()}
    except (KeyError, ValueError, TypeError, AttributeError) as e:
        raise TraceError(f"{path}: its metadata has no neighbours of its robots ({e})") from None
    if "robot" not in table.schema.names or "life" not in table.schema.names:
        raise TraceError(f"{path}: no robot and life columns: written by another version of the trace format")
    robots = table.column("robot").to_numpy()
    lives = table.column("life").to_numpy()
    out = []
    for j in neighbours:
        for life in np.unique(lives[robots == j]).tolist() or ([0] if len(neighbours) == 1 else []):
            rows = np.flatnonzero((robots == j) & (lives == life))
            sub = {**meta, "robot": str(j), "neighbours": json.dumps(neighbours[j]), "life": str(life)}
            label = path.name if len(neighbours) == 1 else f"{path.name} (robot {j}, life {life})"
            out.append(Stream(path, sub, _columns(path, table.take(rows), len(neighbours[j])), complete, label))
    return out


@dataclass
class Trace:
    """A run's trace: the plant's stream and every agent life's, by robot, in life order."""

    folder: Path
    plant: Stream
    lives: dict[int, list[Stream]]
    ignored: list[str] = field(default_factory=list)  # streams of another run in the folder (a reused one)

    @property
    def complete(self) -> bool:
        return self.plant.complete and all(s.complete for lives in self.lives.values() for s in lives)


def _stream_order(path: Path) -> tuple | None:
    """agent-<j>-<n> or agents-<a>-<b>-<n>: (first robot, n) to sort by; None for another name."""
    parts = path.stem.split("-")
    if not all(x.isdigit() for x in parts[1:]):
        return None
    if parts[0] == "agent" and len(parts) == 3:
        return int(parts[1]), int(parts[2])
    if parts[0] == "agents" and len(parts) == 4:
        return int(parts[1]), int(parts[3])
    return None


def read(run_dir: Path) -> Trace:
    """RUN_DIR/trace, every stream in it (TraceError if there is none or one cannot be read)."""
    folder = Path(run_dir) / TRACE_DIR
    if not (folder / "plant.arrows").exists():
        raise TraceError(f"{folder}: no trace (plant.arrows): only a distributed run writes one")
    plant = read_stream(folder / "plant.arrows")
    lives: dict[int, list[Stream]] = {}
    ignored = []
    names = [p for p in folder.glob("agent*-*.arrows") if _stream_order(p) is not None]
    for path in sorted(names, key=_stream_order):
        for s in agent_lives(path):
            if s.meta.get("run") != plant.meta.get("run"):  # roles started by hand into a folder used before
                ignored.append(f"{s.label} (run {s.meta.get('run')!r}, the plant's {plant.meta.get('run')!r})")
                continue
            lives.setdefault(int(s.meta["robot"]), []).append(s)
    return Trace(folder, plant, lives, ignored)
