"""A run as a ROS 2 bag: a rosbag2 folder (metadata.yaml and one MCAP file) of CDR-encoded
standard messages, written with rosbags (no ROS install), for Foxglove, `ros2 bag play` and
RViz (docs/ros2.md).

Stamps are simulated time (tick k at k dt, from 0), and /clock carries it. Two sources give
one bag: a `BagWriter` fed a run's messages as they come (the Recorder's feed: plans and
measured poses come only from there), or `export_run` from a finished run folder
(metrics.csv, scenario.json, summary.json: poses, inputs, figures, events; no plans).

Chunks are closed and handed to the file every `flush_ticks` ticks, so a run that is killed
leaves a bag readable up to its last chunk, without metadata.yaml and without the MCAP
summary; `reindex` (`--reindex`, after `ros2 bag reindex`) makes it a whole bag again.

    python -m viz.bag RUN_DIR [--out BAG_DIR]
    python -m viz.bag --reindex BAG_DIR
    python -m viz.bag --info BAG_DIR
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime
from rosbags.rosbag2 import Reader, ReaderError, Writer
from rosbags.rosbag2.enums import CompressionFormat, CompressionMode, StoragePlugin
from rosbags.typesys import Stores, get_typestore

from broker_free_sim import scenario as scenario_mod
from broker_free_sim.messages import Best, Control, State, Telemetry, TickRecord
from broker_free_sim.model import rollout
from broker_free_sim.runlog import GAPS
from broker_free_sim.scenario import Scenario
from viz.layout import robot_colors, slot_spacing
from viz.plots import RunDirError, load_metrics, require

TYPESTORE = get_typestore(Stores.ROS2_JAZZY)  # the message definitions and RIHS01 hashes of Jazzy
T = TYPESTORE.types
FRAME = "map"  # the world frame; robot j's body frame is robot_j
NODE = "formation_mpc"  # the name /events entries carry
POSE_HISTORY = 64  # ticks of poses kept for controls that arrive before their tick's state
INFO, WARN = 20, 30  # rcl_interfaces/msg/Log levels
FIGURES = ("e_T", "e_F", "closed_loop_cost", "prediction_error")  # /metrics/<name>, every tick
SAFETY_FIGURES = ("min_separation", "min_clearance")  # where the run measures safety

_QOS_TIME0 = QosTime(0, 0)
_QOS_TIME_INF = QosTime(2147483647, 4294967295)


def _qos(latched: bool) -> list[Qos]:
    """The offered QoS ros2 bag play republishes with: reliable, depth 10; transient local
    (latched) for what is sent once, so a late subscriber (RViz started after play) gets it."""
    return [Qos(QosHistory.KEEP_LAST, 10 if not latched else 1, QosReliability.RELIABLE,
                QosDurability.TRANSIENT_LOCAL if latched else QosDurability.VOLATILE, _QOS_TIME_INF, _QOS_TIME_INF,
                QosLiveliness.AUTOMATIC, _QOS_TIME_INF, False)]


LATCHED = frozenset({"/reference"})  # sent once: transient local, so a late subscriber gets it


@dataclass(frozen=True)
class Topic:
    name: str
    msgtype: str

    @property
    def latched(self) -> bool:
        return self.name in LATCHED


def topics(scenario: Scenario, live: bool) -> list[Topic]:
    """The bag's topics, in the order they are declared (and listed in metadata.yaml). `live`:
    fed the run's messages (plans, costs and, with measurement noise, measured poses)."""
    sc = scenario
    out = [Topic("/clock", "rosgraph_msgs/msg/Clock"), Topic("/reference", "nav_msgs/msg/Path"),
           Topic("/reference/pose", "geometry_msgs/msg/PoseStamped"), Topic("/tf", "tf2_msgs/msg/TFMessage"),
           Topic("/markers", "visualization_msgs/msg/MarkerArray"), Topic("/events", "rcl_interfaces/msg/Log")]
    for j in range(sc.robots):
        out += [Topic(f"/robot_{j}/pose", "geometry_msgs/msg/PoseStamped"),
                Topic(f"/robot_{j}/cmd_vel", "geometry_msgs/msg/Twist")]
        if live:
            out += [Topic(f"/robot_{j}/plan", "nav_msgs/msg/Path"), Topic(f"/robot_{j}/cost", "std_msgs/msg/Float64")]
            if any(sc.plant.measurement_noise):
                out.append(Topic(f"/robot_{j}/measured_pose", "geometry_msgs/msg/PoseStamped"))
    out += [Topic(f"/metrics/{name}", "std_msgs/msg/Float64") for name in figures(sc)]
    return out


def figures(scenario: Scenario) -> tuple[str, ...]:
    """The /metrics/<name> topics of a run: metrics.csv's columns of the same names."""
    return FIGURES + (GAPS if scenario.gap_every else ()) + (SAFETY_FIGURES if scenario.safety.measured else ())


# ---------------------------------------------------------------- messages


def _time(ns: int):
    return T["builtin_interfaces/msg/Time"](sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def _header(ns: int, frame: str = FRAME):
    return T["std_msgs/msg/Header"](stamp=_time(ns), frame_id=frame)


def _point(x: float, y: float):
    return T["geometry_msgs/msg/Point"](x=float(x), y=float(y), z=0.0)


def _quaternion(theta: float):
    """A rotation by theta about z."""
    return T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=math.sin(0.5 * theta), w=math.cos(0.5 * theta))


def _pose(p):
    return T["geometry_msgs/msg/Pose"](position=_point(p[0], p[1]), orientation=_quaternion(float(p[2])))


def _pose_stamped(ns: int, p):
    return T["geometry_msgs/msg/PoseStamped"](header=_header(ns), pose=_pose(p))


def _vector(x=0.0, y=0.0, z=0.0):
    return T["geometry_msgs/msg/Vector3"](x=float(x), y=float(y), z=float(z))


def _color(rgb, alpha: float = 1.0):
    r, g, b = (float(c) / 255.0 for c in rgb)
    return T["std_msgs/msg/ColorRGBA"](r=r, g=g, b=b, a=float(alpha))


def _marker(ns: int, space: str, ident: int, kind: int, pose, scale, color, points=(), colors=()):
    """A marker that stays until the next one of its (space, id) replaces it (lifetime 0)."""
    return T["visualization_msgs/msg/Marker"](
        header=_header(ns), ns=space, id=ident, type=kind, action=0, pose=pose, scale=_vector(*scale),
        color=color, lifetime=T["builtin_interfaces/msg/Duration"](sec=0, nanosec=0), frame_locked=False,
        points=list(points), colors=list(colors), texture_resource="",
        texture=T["sensor_msgs/msg/CompressedImage"](header=_header(0, ""), format="", data=np.zeros(0, np.uint8)),
        uv_coordinates=[], text="", mesh_resource="",
        mesh_file=T["visualization_msgs/msg/MeshFile"](filename="", data=np.zeros(0, np.uint8)),
        mesh_use_embedded_materials=False)


def _ns(k: int, dt: float) -> int:
    """Simulated nanoseconds of tick k (the Recorder's sim_time)."""
    return round(k * dt * 1e9)


# ---------------------------------------------------------------- the writer


class BagWriter:
    """Writes one run to the rosbag2 folder `path` (which must not exist); call `close()` in a
    `finally`. Feed it with `log_message` (any run message) or, from a run folder, `add_tick`."""

    def __init__(self, scenario: Scenario, path: Path, run_id: str, live: bool = True, flush_ticks: int = 10):
        self.scenario, self.path, self.run_id, self.live = scenario, Path(path), run_id, live
        self.flush_ticks = max(1, int(flush_ticks))
        sc = scenario
        self.m, self.dt, self.prediction_dt = sc.robots, sc.dt, sc.mpc.prediction_dt
        self.offsets = np.asarray(sc.offsets, float)
        self.told_apart = any(sc.plant.measurement_noise)
        self.colors = robot_colors(self.m)
        spacing = slot_spacing(sc)
        self.body = 2.0 * sc.safety.radius if sc.safety.radius else 0.3 * spacing  # a point robot: a dot
        self.arrow = 0.5 * spacing
        self.figures = figures(sc)
        self.closed = False
        self.handlers = {State: self._on_state, Control: self._on_control, TickRecord: self._on_record,
                         Best: None, Telemetry: None}  # bests and swarm telemetry have no ROS counterpart here
        self.plan_pose_at: list[dict[int, np.ndarray]] = [{} for _ in range(self.m)]  # the poses plans start from
        self.pending: list[dict[int, Control]] = [{} for _ in range(self.m)]  # controls before their state
        self.fallback = np.zeros(self.m, bool)
        self.last_tick = 0
        self.next_flush = self.flush_ticks

        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.writer = Writer(self.path, version=9, storage_plugin=StoragePlugin.MCAP)
        self.writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)  # zstd chunks inside the MCAP
        for key, value in (("run_id", run_id), ("scenario", sc.name), ("source", "run" if live else "run folder")):
            self.writer.set_custom_data(f"formation_mpc.{key}", value)
        self.writer.open()
        self.connections = {t.name: self.writer.add_connection(t.name, t.msgtype, typestore=TYPESTORE,
                                                               offered_qos_profiles=_qos(t.latched))
                            for t in topics(sc, live)}
        self._write_reference()
        sw = sc.swarm
        self.info(f"scenario {sc.name}: {self.m} robots, {sc.controller}, swarm {sw.particles} particles x "
                  f"{sw.generations} generations, seed {sc.seed}, mode {sc.network.mode}, duration "
                  f"{sc.duration:g} s, dt {sc.dt:g} s, run {run_id}", tick=0)

    # -- public interface -------------------------------------------------------
    def log_message(self, msg) -> None:
        """Log any run message (State, Best, Control, Telemetry, TickRecord); a no-op once closed."""
        if self.closed:
            return
        try:
            handler = self.handlers[type(msg)]
        except KeyError:
            raise TypeError(f"BagWriter.log_message: not a run message: {type(msg).__name__}") from None
        if handler is not None:
            handler(msg)

    def add_tick(self, k: int, poses, inputs, reference, values: dict, fallback=None, collisions=()) -> None:
        """One tick's topics: the true poses (M, 3) at k, the inputs (M, 2) applied over [k, k+1),
        the reference pose, the figures by name (NaN: not measured), the fallback flags and the
        contacts that begin at k ((robot, other robot, obstacle), -1: none)."""
        if self.closed:
            return
        ns = _ns(k, self.dt)
        poses, inputs, reference = np.asarray(poses, float), np.asarray(inputs, float), np.asarray(reference, float)
        self._write("/clock", ns, T["rosgraph_msgs/msg/Clock"](clock=_time(ns)))
        self._write("/reference/pose", ns, _pose_stamped(ns, reference))
        transforms = [self._transform(ns, f"robot_{j}", poses[j]) for j in range(self.m)]
        transforms.append(self._transform(ns, "reference", reference))
        self._write("/tf", ns, T["tf2_msgs/msg/TFMessage"](transforms=transforms))
        for j in range(self.m):
            self._write(f"/robot_{j}/pose", ns, _pose_stamped(ns, poses[j]))
            self._write(f"/robot_{j}/cmd_vel", ns, T["geometry_msgs/msg/Twist"](
                linear=_vector(x=inputs[j, 0]), angular=_vector(z=inputs[j, 1])))
        markers = self._markers(ns, poses, reference)
        self._write("/markers", ns, T["visualization_msgs/msg/MarkerArray"](markers=markers))
        for name in self.figures:
            value = values.get(name, math.nan)
            if value is not None and not math.isnan(value):
                self._write(f"/metrics/{name}", ns, T["std_msgs/msg/Float64"](data=float(value)))
        if fallback is not None:
            self._warn_fallbacks(k, np.asarray(fallback, bool))
        for a, b, obstacle in np.asarray(collisions, np.int64).reshape(-1, 3).tolist():
            self.warn(f"collision at tick {k}: robots {a} and {b}" if b >= 0 else
                      f"collision at tick {k}: robot {a} and obstacle {obstacle}", tick=k)
        self.last_tick = max(self.last_tick, k)
        if k + 1 >= self.next_flush:  # the tick's record closes it: ticks < k + 1 are complete
            self.flush()
            self.next_flush = k + 1 + self.flush_ticks

    def warn(self, text: str, tick: int | None = None) -> None:
        self._log(text, WARN, tick)

    def info(self, text: str, tick: int | None = None) -> None:
        self._log(text, INFO, tick)

    def flush(self) -> None:
        """Close the open chunk and hand it to the file: a process killed after this leaves it readable."""
        if self.closed or self.writer.storage is None:
            return
        storage = self.writer.storage  # rosbags' MCAP storage (its version pinned): it closes chunks at 1 MiB only
        if storage.chunk.bio.tell():
            storage.close_chunk()
        storage.bio.flush()

    def close(self, summary: dict | None = None, contacts: bool = False) -> None:
        """Write the agent events of summary.json (kills, restarts, joins, losses) and, with
        `contacts`, its collisions (a run folder's: a live bag has them at their ticks), then
        the MCAP summary and metadata.yaml. Safe to call twice and from `finally`."""
        if self.closed:
            return
        try:
            events = [(e["tick"], f"robot {e['robot']} {e['event']} at t = {e['t']:g} s")
                      for e in (summary or {}).get("agent_events") or ()]
            if contacts:
                events += [(c["tick"], f"collision at tick {c['tick']}: robots {c['robots'][0]} and {c['robots'][1]}"
                            if "obstacle" not in c else
                            f"collision at tick {c['tick']}: robot {c['robots'][0]} and obstacle {c['obstacle']}")
                           for c in ((summary or {}).get("safety") or {}).get("contacts") or ()]
            for tick, text in sorted(events, key=lambda e: e[0]):
                self.warn(text, tick)
        finally:
            self.closed = True
            self.writer.close()

    def __enter__(self) -> "BagWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- message handlers -------------------------------------------------------
    def _on_state(self, s: State) -> None:
        """The pose robot j is told: the start of its plan; with measurement noise not the truth."""
        ns = _ns(s.tick, self.dt)
        if self.told_apart:
            self._write(f"/robot_{s.robot}/measured_pose", ns, _pose_stamped(ns, s.pose))
        history = self.plan_pose_at[s.robot]
        history[s.tick] = np.array(s.pose, float)
        if len(history) > POSE_HISTORY:
            del history[min(history)]
        c = self.pending[s.robot].pop(s.tick, None)
        if c is not None:
            self._write_plan(c, history[s.tick])

    def _on_control(self, c: Control) -> None:
        ns = _ns(c.tick, self.dt)
        self._write(f"/robot_{c.robot}/cost", ns, T["std_msgs/msg/Float64"](data=float(c.cost)))
        pose = self.plan_pose_at[c.robot].get(c.tick)
        if pose is not None:
            self._write_plan(c, pose)
        else:  # over Zenoh a control can overtake its tick's state
            self.pending[c.robot][c.tick] = c
            if len(self.pending[c.robot]) > POSE_HISTORY:
                del self.pending[c.robot][min(self.pending[c.robot])]

    def _on_record(self, mt: TickRecord) -> None:
        values = {"e_T": mt.e_T, "e_F": mt.e_F, "closed_loop_cost": mt.closed_loop_cost,
                  "prediction_error": _nanmean(mt.prediction_error),
                  **{name: getattr(mt, name) for name in GAPS + SAFETY_FIGURES}}
        self.add_tick(mt.tick, mt.poses, mt.inputs, mt.reference, values, mt.fallback, mt.collisions)

    # -- writing ------------------------------------------------------------------
    def _write(self, topic: str, ns: int, msg) -> None:
        self.writer.write(self.connections[topic], ns, TYPESTORE.serialize_cdr(msg, msg.__msgtype__))

    def _write_plan(self, c: Control, pose) -> None:
        """The plan as the path it predicts from the pose it was made at, each state stamped at its time."""
        ns = _ns(c.tick, self.dt)
        step = round(self.prediction_dt * 1e9)
        states = rollout(pose, c.plan, self.prediction_dt)
        poses = [_pose_stamped(ns + i * step, p) for i, p in enumerate(states)]
        self._write(f"/robot_{c.robot}/plan", ns, T["nav_msgs/msg/Path"](header=_header(ns), poses=poses))

    def _write_reference(self) -> None:
        """The whole reference path, once at time 0 (latched)."""
        sc = self.scenario
        t = np.arange(sc.ticks + 1) * sc.dt
        poses = sc.reference.poses(t)
        path = [_pose_stamped(_ns(k, sc.dt), p) for k, p in enumerate(poses)]
        self._write("/reference", 0, T["nav_msgs/msg/Path"](header=_header(0), poses=path))

    def _transform(self, ns: int, child: str, p):
        return T["geometry_msgs/msg/TransformStamped"](
            header=_header(ns), child_frame_id=child,
            transform=T["geometry_msgs/msg/Transform"](translation=_vector(p[0], p[1]),
                                                       rotation=_quaternion(float(p[2]))))

    def _markers(self, ns: int, poses: np.ndarray, reference: np.ndarray) -> list:
        """Bodies with heading arrows, the formation polygon, the desired slots and the obstacles."""
        marker, kinds = T["visualization_msgs/msg/Marker"], []
        m, thin = self.m, 0.1 * self.arrow
        for j in range(m):
            color = _color(self.colors[j])
            kinds.append(_marker(ns, "bodies", j, marker.CYLINDER, _pose(poses[j]),
                                 (self.body, self.body, 0.2 * self.body), color))
            kinds.append(_marker(ns, "headings", j, marker.ARROW, _pose(poses[j]), (self.arrow, thin, thin), color))
        still = _pose((0.0, 0.0, 0.0))
        closing = np.arange(m + 1) % m
        kinds.append(_marker(ns, "formation", 0, marker.LINE_STRIP, still, (0.5 * thin, 0.0, 0.0), _color((40, 40, 40)),
                             [_point(*poses[i, :2]) for i in closing]))
        slots = reference[:2] + self.offsets
        kinds.append(_marker(ns, "slots", 0, marker.SPHERE_LIST, still, (0.5 * self.body,) * 3, _color((160, 160, 160)),
                             [_point(*s) for s in slots], [_color(c, 0.6) for c in self.colors]))
        grey = _color((120, 120, 120))
        for o, (ax, ay, bx, by, r) in enumerate(np.asarray(self.scenario.safety.obstacles, float).tolist()):
            if (ax, ay) == (bx, by):  # a disc
                kinds.append(_marker(ns, "obstacles", o, marker.CYLINDER, _pose((ax, ay, 0.0)), (2 * r, 2 * r, 0.05),
                                     grey))
            else:  # a wall: a segment as thick as the obstacle (a thin line for radius 0)
                kinds.append(_marker(ns, "obstacles", o, marker.LINE_STRIP, still, (max(2 * r, 0.5 * thin), 0.0, 0.0),
                                     grey, [_point(ax, ay), _point(bx, by)]))
        return kinds

    def _log(self, text: str, level: int, tick: int | None) -> None:
        if self.closed:
            return
        ns = _ns(self.last_tick if tick is None else tick, self.dt)
        self._write("/events", ns, T["rcl_interfaces/msg/Log"](stamp=_time(ns), level=level, name=NODE, msg=text,
                                                                file="", function="", line=0))

    def _warn_fallbacks(self, k: int, fell_back: np.ndarray) -> None:
        """A warning when a robot starts, or stops, running on the plant's fallback input."""
        for j in np.flatnonzero(fell_back != self.fallback):
            self.warn(f"robot {j}: {'fallback input (no control in time)' if fell_back[j] else 'controls again'}"
                      f" at tick {k}", tick=k)
        self.fallback = fell_back


def attach_bag(bus, scenario: Scenario, path: Path | None, run_id: str):
    """A BagWriter at `path` subscribed to every message on `bus` (None: fed by hand), or, for
    no path, a writer that writes nothing: the one line a runtime needs, with `close(summary)`."""
    if path is None:
        return NoBag()
    writer = BagWriter(scenario, path, run_id)
    if bus is not None:
        bus.subscribe("**", writer.log_message)
    return writer


class NoBag:
    """What attach_bag gives without a path: every call does nothing."""

    def log_message(self, msg) -> None: ...
    def warn(self, text: str, tick: int | None = None) -> None: ...
    def info(self, text: str, tick: int | None = None) -> None: ...
    def flush(self) -> None: ...
    def close(self, summary: dict | None = None, contacts: bool = False) -> None: ...


def _nanmean(x) -> float:
    x = np.asarray(x, float)
    x = x[~np.isnan(x)]
    return float(x.mean()) if x.size else math.nan


# ---------------------------------------------------------------- from a run folder


def export_run(run_dir: Path, bag: Path | None = None, flush_ticks: int = 10) -> Path:
    """A bag of a finished run from its folder (metrics.csv, scenario.json and, if there,
    summary.json), at `bag` (default RUN_DIR/bag). RunDirError names what is missing."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise RunDirError(f"{run_dir}: no such folder")
    require(run_dir, "metrics.csv", "scenario.json")
    bag = run_dir / "bag" if bag is None else Path(bag)
    if bag.exists():
        raise RunDirError(f"{bag}: exists already (a bag is never overwritten: remove it, or choose another --out)")
    try:
        sc = scenario_mod.from_dict(json.loads((run_dir / "scenario.json").read_text()))
    except ValueError as e:  # ScenarioError, or not JSON
        raise RunDirError(f"{run_dir / 'scenario.json'}: {e}") from None
    cols = load_metrics(run_dir / "metrics.csv")
    per_robot = [f"{c}_{j}" for j in range(sc.robots) for c in ("x", "y", "theta", "v", "omega")]
    missing = [c for c in ("tick", *per_robot) if c not in cols]
    if missing:
        raise RunDirError(f"{run_dir / 'metrics.csv'}: no column(s) {', '.join(missing)} for the scenario's "
                          f"{sc.robots} robots")
    summary = None
    if (run_dir / "summary.json").is_file():
        try:
            summary = json.loads((run_dir / "summary.json").read_text())
        except ValueError as e:
            raise RunDirError(f"{run_dir / 'summary.json'}: not JSON ({e})") from None
    data = np.column_stack([cols[c] for c in per_robot]).reshape(-1, sc.robots, 5)
    ticks = cols["tick"]
    if not np.all(np.isfinite(data)) or not np.array_equal(ticks, np.arange(len(ticks))):
        raise RunDirError(f"{run_dir / 'metrics.csv'}: a row without a pose or input, or ticks not 0, 1, 2, ...")
    writer = BagWriter(sc, bag, run_id=str((summary or {}).get("run_id") or run_dir.name), live=False,
                       flush_ticks=flush_ticks)
    try:
        for k in range(len(ticks)):
            values = {name: cols[name][k] for name in writer.figures if name in cols}
            writer.add_tick(k, data[k, :, :3], data[k, :, 3:], sc.reference.poses(k * sc.dt), values)
    finally:
        writer.close(summary, contacts=True)
    return bag


# ---------------------------------------------------------------- a killed run's bag


def mcap_file(bag: Path) -> Path:
    """The one .mcap file of a rosbag2 folder."""
    files = sorted(Path(bag).glob("*.mcap"))
    if len(files) != 1:
        raise RunDirError(f"{bag}: {'no' if not files else len(files)} .mcap file(s), expected one "
                          "(is this a rosbag2 folder written by formation-mpc?)")
    return files[0]


def complete_records(path: Path):
    """The channels, as (topic, msgtype, None, None) when declared, and the messages, as (topic,
    msgtype, log time, CDR bytes), of the complete chunks of an MCAP file in file order, also of
    a file cut short (a killed writer): reading stops at the first record that is not whole."""
    from mcap.exceptions import McapError
    from mcap.records import Channel, Message, Schema
    from mcap.stream_reader import StreamReader
    schemas, channels = {}, {}
    with open(path, "rb") as f:
        try:
            for record in StreamReader(f, record_size_limit=1 << 30).records:
                if isinstance(record, Schema):
                    schemas[record.id] = record.name
                elif isinstance(record, Channel) and record.id not in channels:
                    channels[record.id] = (record.topic, schemas[record.schema_id])
                    yield (*channels[record.id], None, None)
                elif isinstance(record, Message):
                    yield (*channels[record.channel_id], record.log_time, bytes(record.data))
        except (McapError, ValueError, KeyError):  # the cut: a record ends early, or garbage after it
            return


def reindex(bag: Path) -> dict[str, int]:
    """Make a killed run's bag whole again: rewrite its MCAP from the messages of its complete
    chunks, with the summary section and a metadata.yaml, so that every reader opens it.
    Returns the messages per topic."""
    bag = Path(bag)
    if not bag.is_dir():
        raise RunDirError(f"{bag}: no such folder")
    source = mcap_file(bag)
    tmp = bag.with_name(bag.name + ".reindexing")
    shutil.rmtree(tmp, ignore_errors=True)
    counts: dict[str, int] = {}
    writer = Writer(tmp, version=9, storage_plugin=StoragePlugin.MCAP)
    writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
    writer.open()
    connections = {}
    try:
        for topic, msgtype, ns, data in complete_records(source):
            if data is None:  # a channel, in the order the writer declared them
                connections[topic] = writer.add_connection(topic, msgtype, typestore=TYPESTORE,
                                                           offered_qos_profiles=_qos(topic in LATCHED))
                counts[topic] = 0
            else:
                writer.write(connections[topic], ns, data)
                counts[topic] += 1
        writer.close()
    except BaseException:
        writer.abort()
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    os.replace(tmp / f"{tmp.name}.mcap", source)
    text = (tmp / "metadata.yaml").read_text().replace(f"{tmp.name}.mcap", source.name)
    (bag / "metadata.yaml").write_text(text)
    shutil.rmtree(tmp)
    return counts


def info(bag: Path) -> str:
    """What `ros2 bag info` says of a bag: duration, messages, and per topic its type and count."""
    if not (Path(bag) / "metadata.yaml").is_file():
        raise RunDirError(f"{bag}: no metadata.yaml (not a bag folder; a killed run's bag has none until --reindex)")
    with Reader(Path(bag)) as r:
        lines = [f"{bag}: {r.duration / 1e9:.3f} s of simulated time, {r.message_count} messages",
                 *(f"  {c.topic:34} {c.msgtype:36} {c.msgcount:8}" for c in r.connections)]
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m viz.bag", description="A ROS 2 bag (rosbag2 folder: metadata.yaml and an MCAP file) of a "
        "run, for Foxglove, ros2 bag play and RViz (docs/ros2.md): exported from a run's output folder (poses, "
        "inputs, reference, tf, markers, metrics and events; the plans and measured poses come only from a bag "
        "written during the run), or a killed run's bag made whole again.")
    parser.add_argument("path", metavar="RUN_DIR", type=Path,
                        help="a run's output folder (metrics.csv, scenario.json, summary.json); with --reindex or "
                             "--info, a bag folder")
    parser.add_argument("--out", type=Path, metavar="BAG_DIR", help="the bag folder to write (default RUN_DIR/bag; "
                        "it must not exist)")
    parser.add_argument("--reindex", action="store_true", help="PATH is the bag of a killed run (an MCAP file cut "
                        "short, no metadata.yaml): rewrite it from its complete chunks, with its index and "
                        "metadata.yaml, like ros2 bag reindex")
    parser.add_argument("--info", action="store_true", help="PATH is a bag: print its duration and its topics with "
                        "their types and message counts")
    args = parser.parse_args(argv)
    if args.reindex and args.info:
        parser.error("--reindex and --info: one at a time")
    if args.out is not None and (args.reindex or args.info):
        parser.error("--out goes with an export (a RUN_DIR), not with --reindex or --info")
    try:
        if args.reindex:
            counts = reindex(args.path)
            print(f"{args.path}: {sum(counts.values())} messages on {len(counts)} topics kept")
        elif args.info:
            print(info(args.path))
        else:
            print(export_run(args.path, args.out))
    except RunDirError as e:
        parser.error(str(e))  # exits with status 2
    except ReaderError as e:
        parser.error(f"{args.path}: not a whole bag ({e}); a killed run's bag opens after --reindex")
    return 0


if __name__ == "__main__":
    sys.exit(main())
