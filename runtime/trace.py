"""A distributed run's trace: every decision the clock rather than the seed made, so that
`launch.py --replay RUN_DIR` can rerun it in-process bit for bit (runtime/replay.py).

Given the scenario and its seed, a run is decided by what its processes happened to see:
- each agent, at each exchange round: which best of each neighbour was the newest it was
  handed (stamp and sequence number), or none; the rounds it ran in a tick (realtime's
  anytime stop) and the ticks whose state it acted on;
- the plant, at each tick: which robots' controls it applied, and which fell back;
- kills and restarts: an agent's life is a file of its own, from its first tick to its
  last.

Format: Arrow IPC streams (https://arrow.apache.org/docs/format/Columnar.html#ipc-streaming-format),
one per role and agent life, in RUN_DIR/trace/: `plant.arrows` and
`agent-<j>-<life>.arrows`, zstd-compressed, one record batch per tick, written before
the agent publishes its control (the plant: after it advanced the tick), so a killed
process or run leaves a readable prefix of complete ticks. Any Arrow reader opens them,
e.g. `pyarrow.ipc.open_stream(open(path, "rb")).read_all()`. Each stream's schema
metadata says what wrote it: the format and its version, the role, the scenario's
digest and the code's (the controllers and the plant), the neighbours.

Columns, agents (a row per exchange round): tick, round, final (its last round of the
tick), wall_ns (the agent's monotonic clock when the round's take returned), best (a
digest of the best it published at the round), and per neighbour, in the scenario's
order: from_tick, from_round, from_seq (the newest best of that neighbour handed over
at the round; -1: nothing newer than before). The plant (a row per tick): tick, wall_ns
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
VERSION = 1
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


def agent_schema(n: int) -> pa.Schema:
    """Per-neighbour columns are lists of n (variable-size lists: Arrow has no fixed-size list of 0)."""
    per = [(name, pa.list_(kind)) for name, kind in (("from_tick", pa.int32()), ("from_round", pa.int32()),
                                                        ("from_seq", pa.int64()))]
    return pa.schema([("tick", pa.int32()), ("round", pa.int32()), ("final", pa.bool_()), ("wall_ns", pa.int64()),
                      ("best", pa.int64()), *per])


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


def _new_life(folder: Path, robot: int) -> tuple[int, Path]:
    """The next free life number of robot's agent (a restart is a new life) and its file."""
    life = 0
    while True:
        path = folder / f"agent-{robot}-{life}.arrows"
        try:
            os.close(os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644))
            return life, path
        except FileExistsError:
            life += 1


class AgentTrace:
    """Robot j's agent: a row per exchange round, a batch per tick (see the module docstring)."""

    def __init__(self, out_dir: Path, scenario, robot: int, neighbours, run_id: str = ""):
        folder = Path(out_dir) / TRACE_DIR
        folder.mkdir(parents=True, exist_ok=True)
        self.neighbours = tuple(neighbours)
        self.index = {i: k for k, i in enumerate(self.neighbours)}
        self.life, path = _new_life(folder, robot)
        schema = agent_schema(len(self.neighbours)).with_metadata(
            _metadata(scenario, f"agent:{robot}", run_id, robot=robot, life=self.life,
                      neighbours=list(self.neighbours)))
        self.stream = _Stream(path, schema)
        self._clear()

    def _clear(self) -> None:
        self.tick, self.round, self.final, self.wall, self.poses, self.plans, self.costs = [], [], [], [], [], [], []
        self.from_tick, self.from_round, self.from_seq = [], [], []

    def round_done(self, best, taken) -> None:
        """The round of `best` (published) and the neighbours' bests handed over (None: its last round)."""
        self.tick.append(best.tick)
        self.round.append(best.generation)
        self.final.append(best.final)
        self.wall.append(time.monotonic_ns())
        self.poses.append(best.pose)
        self.plans.append(best.plan.copy())  # a controller may reuse its array: the digest is of what it sent
        self.costs.append(best.cost)
        n = len(self.neighbours)
        ft, fr, fs = [NONE] * n, [NONE] * n, [NONE] * n
        for m in taken or ():
            k = self.index[m.robot]
            if (m.tick, m.generation) > (ft[k], fr[k]):
                ft[k], fr[k], fs[k] = m.tick, m.generation, m.seq
        self.from_tick += ft
        self.from_round += fr
        self.from_seq += fs

    def tick_done(self) -> None:
        """The tick's rows to disk (before its control is published)."""
        if not self.tick:
            return
        offsets = pa.array(np.arange(len(self.tick) + 1, dtype=np.int32) * len(self.neighbours))
        fixed = [pa.ListArray.from_arrays(offsets, pa.array(values, kind))
                 for values, kind in ((self.from_tick, pa.int32()), (self.from_round, pa.int32()),
                                      (self.from_seq, pa.int64()))]
        digests = best_digests(self.poses, self.plans, self.costs)
        self.stream.write([pa.array(self.tick, pa.int32()), pa.array(self.round, pa.int32()), pa.array(self.final),
                           pa.array(self.wall, pa.int64()), pa.array(digests), *fixed])
        self._clear()

    def close(self) -> None:
        self.tick_done()
        self.stream.close()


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
    """One stream read back: its metadata, its columns as numpy arrays, and whether it ended cleanly."""

    path: Path
    meta: dict
    columns: dict = field(default_factory=dict)
    complete: bool = True  # False: cut short (a killed process), the complete batches kept

    @property
    def rows(self) -> int:
        return len(self.columns["tick"])


def read_stream(path: Path) -> Stream:
    """A stream's complete batches (a torn last batch, from a killed writer, is left out)."""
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
    table = pa.Table.from_batches(batches, schema=schema)
    columns = {}
    for name in schema.names:
        col = table.column(name)
        if pa.types.is_fixed_size_list(col.type) or pa.types.is_list(col.type):
            width = col.type.list_size if pa.types.is_fixed_size_list(col.type) else len(json.loads(meta["neighbours"]))
            flat = col.combine_chunks().flatten().to_numpy(zero_copy_only=False) if len(col) else np.zeros(0, np.int64)
            if flat.size != len(col) * width:
                raise TraceError(f"{path}: column {name} does not hold {width} values a row")
            columns[name] = np.asarray(flat).reshape(len(col), width)
        elif pa.types.is_string(col.type):
            columns[name] = col.to_pylist()
        else:
            columns[name] = col.to_numpy()
    return Stream(path, meta, columns, complete)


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


def read(run_dir: Path) -> Trace:
    """RUN_DIR/trace, every stream in it (TraceError if there is none or one cannot be read)."""
    folder = Path(run_dir) / TRACE_DIR
    if not (folder / "plant.arrows").exists():
        raise TraceError(f"{folder}: no trace (plant.arrows): only a distributed run writes one")
    plant = read_stream(folder / "plant.arrows")
    lives: dict[int, list[Stream]] = {}
    ignored = []
    names = [p for p in folder.glob("agent-*-*.arrows") if all(x.isdigit() for x in p.stem.split("-")[1:])]
    for path in sorted(names, key=lambda p: tuple(int(x) for x in p.stem.split("-")[1:])):
        s = read_stream(path)
        if s.meta.get("run") != plant.meta.get("run"):  # roles started by hand into a folder used before
            ignored.append(f"{path.name} (run {s.meta.get('run')!r}, the plant's {plant.meta.get('run')!r})")
            continue
        lives.setdefault(int(s.meta["robot"]), []).append(s)
    return Trace(folder, plant, lives, ignored)
