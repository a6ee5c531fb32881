"""Recorder: turns a run's messages into one Rerun `.rrd` file, laid out by viz/layout.py so
that it shows what the run is about without a click.

What is drawn: in the formation's frame, the desired slots, robots with headings and
labels, the actual polygon, plans, short trails, swarm end points, the obstacles; in the
world, the reference path, robots, trails, plans and obstacles; time series of the
errors, costs, spreads, gaps, safety, timing and link load. Timelines: `sim_time`,
`tick` and, per generation, `generation`; no wall clock.

Rows are buffered and sent with `send_columns` every `flush_ticks` ticks and at close,
one call per entity and flush (Rerun's cost is per call: one `log` per entity and tick
cost ~1.4 ms a tick for 3 robots, buffering ~0.15 ms plus ~5 ms a flush), so a file
stopped early is readable up to its last flush. At close the layout is sent (the only
one in the file: a logger killed outright leaves its data without a layout) and the
file is compacted (`rerun rrd optimize`: ~10x fewer chunks, so a long run opens fast),
which also writes the file's footer (its manifest of chunks): the stream itself is saved
without one, since Rerun's file sink keeps every chunk's entry of the footer in memory
until the end (~1.4 kB a chunk, ~9 chunks a tick: 12 kB a tick, 70 MB in 10 minutes of the
paper scenario, measured), so the recorder's memory stays flat however long the run.
The file is only ever written here: no viewer, no server.

A large team (viz/layout.py: more than PER_ROBOT_MAX robots) is recorded in batches, so
the number of entities does not grow with the team: one entity per kind holds every
robot (instance j is robot j: robots, plans in the frame), each per-robot series
becomes the team's min, median and max, once every robot has reported its tick (or the
tick is a flush window old: a robot that died), the per-link counters the team's totals;
only every k-th robot is labelled, and its trail, world plan and swarm end points drawn.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import subprocess
import sys
import warnings
from collections import defaultdict
from pathlib import Path

import numpy as np
import pyarrow as pa
import rerun as rr
import rerun.blueprint as rrb

from broker_free_sim.messages import LINK_COUNTS, Best, Control, TickRecord, State, Telemetry
from broker_free_sim.model import rollout
from broker_free_sim.scenario import Scenario
from viz.layout import COUNTERS, batched, blueprint, labelled, lighter, links, robot_colors, slot_spacing

APPLICATION_ID = "formation-mpc"
POSE_HISTORY = 64  # ticks of poses kept for controls that arrive after a later state
FRAME_TRAIL = 20  # ticks of trail in the formation's frame: short, it shows the relative motion
assert set(COUNTERS) <= set(LINK_COUNTS)
# Rerun's 2D view draws y downwards (rerun #1387): a static mirror on each subtree of the two
# views shows the plane the usual way up. Data stay in metres; bounds are in the mirrored frame.
WORLD_TREES = ("reference", "robots", "formation", "plans", "swarm", "obstacles", "measured")
FRAME_TREES = ("slots", "robots", "polygon", "plans", "swarm", "reference", "obstacles")
Y_UP = rr.Transform3D(scale=[1.0, -1.0, 1.0])
# Descriptors and batch types for building columns directly: 3-4x cheaper than `Archetype.columns()`.
SCALARS = rr.Scalars.descriptor_scalars()
POSITIONS, STRIPS = rr.Points2D.descriptor_positions(), rr.LineStrips2D.descriptor_strips()
ORIGINS, VECTORS = rr.Arrows2D.descriptor_origins(), rr.Arrows2D.descriptor_vectors()
STRIP_TYPE = rr.components.LineStrip2DBatch(np.zeros((1, 1, 2))).as_arrow_array().type
GREY = [[120, 120, 120]]  # the obstacles
STATS = ("min", "median", "max")  # a batched team's series: three lines over the robots
# A batched team's series (entity: what its lines are called, colour), the min and max lighter than the median.
TEAM_SERIES = {"metrics/slot_error": ("slot error", (31, 119, 180)), "robots/log10_cost": ("cost", (31, 119, 180)),
               "robots/log10_spread": ("spread", (44, 160, 44)), "robots/generations": ("generations", (31, 119, 180)),
               "swarm/log10_best_cost": ("best cost", (31, 119, 180)), "swarm/log10_spread": ("spread", (44, 160, 44)),
               "robots/compute_ms": ("compute", (31, 119, 180)), "robots/wait_ms": ("wait", (255, 127, 14)),
               "links/kbit_s": ("kbit/s in", (148, 103, 189)),
               "robots/v_applied": ("v applied", (31, 119, 180)),
               "robots/v_commanded": ("v commanded", (174, 199, 232)),
               "robots/omega_applied": ("omega applied", (214, 39, 40)),
               "robots/omega_commanded": ("omega commanded", (255, 152, 150))}

NOT_COMPACTED = "it is complete, only slower to open (no footer: `rerun rrd optimize` adds it)"

# ---------------------------------------------------------------- columns


def _scalars(values: np.ndarray) -> list[rr.ComponentColumn]:
    """A Scalars column, one value per row: what `rr.Scalars.columns` builds, at half its cost."""
    return [rr.ComponentColumn(SCALARS, rr.components.ScalarBatch(values))]


def _strips(strips, lengths=None) -> rr.ComponentColumn:
    """A LineStrips2D column, one strip per row: an (F, n, 2) array, or F arrays (n_i, 2) of any lengths;
    with `lengths`, that many strips a row.

    Strips of different lengths go into one Arrow list array by offsets; Rerun's own
    conversion of a list of strips converts them one by one, ~10x slower.
    """
    if isinstance(strips, np.ndarray):
        return rr.ComponentColumn(STRIPS, rr.components.LineStrip2DBatch(strips), lengths=lengths)
    offsets = np.zeros(len(strips) + 1, np.int32)
    np.cumsum([len(s) for s in strips], out=offsets[1:])
    points = pa.FixedSizeListArray.from_arrays(np.concatenate(strips).astype(np.float32).ravel(),
                                               type=STRIP_TYPE.value_type)
    return rr.ComponentColumn(STRIPS, rr.components.LineStrip2DBatch(
        pa.ListArray.from_arrays(offsets, points, type=STRIP_TYPE)), lengths=lengths)


def _positions(descriptor, xy: np.ndarray) -> rr.ComponentColumn:
    """A column of (F, n, 2) points or vectors: n a row."""
    batch = (rr.components.Vector2DBatch if descriptor is VECTORS else rr.components.Position2DBatch)
    return rr.ComponentColumn(descriptor, batch(xy.reshape(-1, 2)), lengths=np.full(len(xy), xy.shape[1]))


def _stat_column(values: np.ndarray) -> list[rr.ComponentColumn]:
    """A Scalars column of (F, 3) min, median and max: three series."""
    return [rr.ComponentColumn(SCALARS, rr.components.ScalarBatch(values.ravel()), lengths=np.full(len(values), 3))]


def _circles(obstacles: np.ndarray) -> np.ndarray:
    """(n,) bool: the obstacles that are circles (a segment of no length)."""
    return np.all(obstacles[:, 0:2] == obstacles[:, 2:4], axis=1)


def _stats(values: np.ndarray) -> np.ndarray:
    """Min, median and max over the last axis of the finite values; NaN (a gap) where there are none."""
    v = np.where(np.isfinite(values), values, np.nan)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # an all-NaN slice
        return np.stack([np.nanmin(v, -1), np.nanmedian(v, -1), np.nanmax(v, -1)], -1)


class _TeamTick:
    """A batched team's values of one tick, kept until every robot has reported it."""

    def __init__(self, m: int):
        self.values: dict[str, np.ndarray] = defaultdict(lambda: np.full(m, np.nan))  # by series, robot j's at j
        self.totals: dict[str, int] = {}  # team totals (cumulative counters) after the tick's latest report
        self.generations: list[tuple[np.ndarray, np.ndarray]] = []  # (best cost, spread) per robot, by generation
        self.reports = 0  # controls and telemetries: 2 m complete the tick


def _log10(x: float) -> float:
    return math.log10(x) if x > 0 else math.nan  # NaN rows are left out


class Recorder:
    """Writes one run's messages to `path` as a Rerun recording; call `close()` in a `finally`."""

    def __init__(self, scenario: Scenario, path: Path, run_id: str, flush_ticks: int = 10, compact: bool = True,
                 child_setup=None):
        """child_setup: run in the compaction's process before it starts (the logger process
        passes its parent-death signal: the compaction ends with the logger, no orphan)."""
        self.scenario, self.path, self.run_id = scenario, Path(path), run_id
        self.flush_ticks, self.compact = max(1, int(flush_ticks)), compact
        self.child_setup = child_setup
        m = self.m = scenario.robots
        self.dt, self.generations = scenario.dt, scenario.rounds
        self.prediction_dt, self.horizon = scenario.mpc.prediction_dt, scenario.mpc.horizon
        self.offsets = np.asarray(scenario.offsets, dtype=float)
        self.arrow_length = 0.5 * slot_spacing(scenario)  # a heading arrow reaches half way to the next slot
        self.closing = np.arange(m + 1) % m  # robot order, back to the first: a closed polygon
        self.links = links(scenario)
        self.closed = False

        self.path.parent.mkdir(parents=True, exist_ok=True)
        # No wall clock in the data: neither the log_time timeline nor the default start_time
        # property. (Chunk and row ids are time-based still, so files are never byte-identical.)
        self.rec = rr.RecordingStream(application_id=APPLICATION_ID, recording_id=run_id, send_properties=False)
        # The layout is sent once, at close: `rerun rrd optimize` turns every blueprint's
        # activation into "make active" in an order of its own, so with a start layout
        # in the file as well the viewer could open on either (seen: the start one).
        # Without the footer while streaming (bounded memory, see above); the compaction adds it at close.
        # With compact=False the stream writes its own, as the file is left as written.
        with _stderr_silenced():  # Rerun warns at once that a footerless file is slow to open: it gets one at close
            self.rec.save(self.path, write_footer=not compact)
        rr.set_log_time_enabled(False, recording=self.rec)
        self.rec.send_recording_name(f"{scenario.name} {run_id}")

        self.handlers = {State: self._on_state, Best: self._on_best, Control: self._on_control,
                         Telemetry: self._on_telemetry, TickRecord: self._on_record}
        self.time_tick: int | None = None  # the tick the stream's clock is set to
        self.last_tick = 0
        self.next_flush = self.flush_ticks  # flush once the ticks before this one are complete
        self.poses = np.array(scenario.initial_poses, dtype=float)
        self.pose_tick = np.full(m, -1)
        # controls waiting for their tick's pose, per robot and tick: over Zenoh a robot's
        # controls can overtake the plant's states on the way to the logger
        self.pending: list[dict[int, Control]] = [{} for _ in range(m)]
        self.pose_at: list[dict[int, np.ndarray]] = [{} for _ in range(m)]  # recent poses by tick
        self.plan_pose_at: list[dict[int, np.ndarray]] = [{} for _ in range(m)]  # told poses (measurement noise)
        self.told_apart = any(scenario.plant.measurement_noise)  # the agents are told other poses than the truth
        self.trail_len = scenario.recording.trail
        self.frame_trail_len = min(self.trail_len, FRAME_TRAIL)
        self.trail = np.empty((max(2 * self.trail_len, 1), m, 2))  # world positions, and the reference's
        self.ref_trail = np.empty((max(2 * self.trail_len, 1), 2))
        self.trail_n = 0
        self.fallback = np.zeros(m, bool)
        self.totals = {(i, j): dict.fromkeys(COUNTERS, 0) for i, j in self.links}  # per link, over the run
        self.rejected = np.zeros(m, np.int64)
        # Rows kept until the next flush: scalar series by entity, (tick, value); the rest per source.
        self.scalar_rows: dict[str, list[tuple[int, float]]] = defaultdict(list)
        self.errors_after_1s = 0.0  # the largest e_T or e_F after the first second: the axis at close
        self.world_rows: list[tuple] = []  # per tick: positions, headings, reference (the frame's obstacles), trails
        self.plan_rows: list[list[tuple]] = [[] for _ in range(m)]
        self.measured_rows: list[list[tuple[int, np.ndarray]]] = [[] for _ in range(m)]  # (tick, told position)
        self.told_rows: list[tuple[int, np.ndarray]] = []  # a batched team: (tick, (m, 2) told positions)
        self.generation_rows: list[list[tuple]] = [[] for _ in range(m)]
        self.indexes: dict[bytes, list[rr.TimeColumn]] = {}  # time columns by ticks, within one flush
        # A batched team (one entity per kind): its series' rows as (tick, min/median/max), its
        # ticks until complete, each robot's newest plan, told pose and swarm end points.
        self.batched, self.shown = batched(scenario), labelled(m)  # shown: labelled; trail, world plan, swarm
        self.stat_rows: dict[str, list[tuple[int, np.ndarray]]] = defaultdict(list)
        self.team_ticks: dict[int, _TeamTick] = {}
        self.team_sent: set[int] = set()  # ticks whose team rows are out: a later report is left out
        self.team_counts = dict.fromkeys(COUNTERS, 0)  # over every link, over the run
        self.team_generation_rows: list[tuple[int, np.ndarray, np.ndarray]] = []  # (tick, (m, g) costs, spreads)
        self.plan_now: list[tuple | None] = [None] * m  # (tick, world, frame)
        self.plan_batch_rows: list[tuple[int, list, list]] = []
        self.told = self.poses[:, :2].copy()
        self.ends_now: list[tuple | None] = [None] * m  # (world, frame)
        self.ends_fresh = False
        self._log_static()
        sw = scenario.swarm
        self.info(f"scenario {scenario.name}: {m} robots, {scenario.controller}, swarm {sw.particles} particles x "
                  f"{sw.generations} generations, seed {scenario.seed}, mode {scenario.network.mode}, duration "
                  f"{scenario.duration:g} s, dt {scenario.dt:g} s, run {run_id}", tick=0)

    # -- public interface -------------------------------------------------------
    def log_message(self, msg) -> None:
        """Log any run message (State, Best, Control, Telemetry, TickRecord); a no-op once closed."""
        if self.closed:
            return
        handler = self.handlers.get(type(msg))
        if handler is None:
            raise TypeError(f"Recorder.log_message: not a run message: {type(msg).__name__}")
        handler(msg)

    def warn(self, text: str, tick: int | None = None) -> None:
        self._text(text, rr.TextLogLevel.WARN, tick)

    def info(self, text: str, tick: int | None = None) -> None:
        self._text(text, rr.TextLogLevel.INFO, tick)

    def flush(self) -> None:
        """Send the buffered rows and wait until they are in the file (readable if we die after)."""
        if self.closed:
            return
        self._send_rows()
        self.rec.flush()

    def close(self, summary: dict | None = None) -> None:
        """Flush, log the summary, send the final layout, write the file's footer, compact
        the file. Safe to call twice and from `finally`."""
        if self.closed:
            return
        try:
            self._send_rows(final=True)
            if summary is not None:
                self.info("summary\n" + json.dumps(summary, indent=2, default=str), tick=self.last_tick)
            self.rec.send_blueprint(self.final_blueprint(), make_active=True, make_default=True)
            self.rec.flush()
        finally:
            self.closed = True
            self.rec.disconnect()
        if self.compact:
            self._compact()

    def final_blueprint(self) -> rrb.Blueprint:
        """The layout with what the data showed: e_T/e_F's range after the first second, and
        the message counters that moved."""
        top = self.errors_after_1s
        if self.batched:  # the team's totals
            moved = [f"links/{c}" for c, n in self.team_counts.items() if n]
            moved += ["robots/rejected"] if self.rejected.any() else []
        else:
            moved = [f"links/{i}-{j}/{c}" for (i, j), totals in self.totals.items() for c, n in totals.items() if n]
            moved += [f"robots/{j}/rejected" for j in range(self.m) if self.rejected[j]]
        if not self.scenario.network.faults.is_null and not moved:  # faults but nothing counted: show the zeros
            moved = ([f"links/{c}" for c in COUNTERS] if self.batched else
                     [f"links/{i}-{j}/{c}" for i, j in self.links for c in COUNTERS])
        return blueprint(self.scenario, error_range=(0.0, 1.15 * top) if top > 0 else None, counters=moved)

    def __enter__(self) -> "Recorder":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- message handlers -------------------------------------------------------
    def _on_state(self, s: State) -> None:
        """A robot's pose as it is told: with measurement noise not the truth (the tick
        record brings that), drawn beside it; its plan starts from it."""
        if self.told_apart:
            if self.batched:  # drawn with the tick's record
                self.told[s.robot] = s.pose[:2]
            else:
                self.measured_rows[s.robot].append((s.tick, np.array(s.pose[:2], dtype=float)))
            self._set_pose_for_plans(s.robot, s.tick, s.pose)
        else:
            self._set_pose(s.robot, s.tick, s.pose)
        self._see(s.tick)

    def _on_best(self, b: Best) -> None:
        if b.final:  # hundreds per tick otherwise; the final one carries the plan's start pose
            self._set_pose(b.robot, b.tick, b.pose)
            self._see(b.tick)

    def _on_control(self, c: Control) -> None:
        if not self.batched:
            self.scalar_rows[f"robots/{c.robot}/log10_cost"].append((c.tick, _log10(c.cost)))
        elif (team := self._team(c.tick)) is not None:
            team.values["robots/log10_cost"][c.robot] = _log10(c.cost)
            team.reports += 1
        pose = (self.plan_pose_at if self.told_apart else self.pose_at)[c.robot].get(c.tick)
        if pose is not None:
            self._add_plan(c, pose)
        else:
            self.pending[c.robot][c.tick] = c  # its State (or TickRecord) has not come yet
        self._see(c.tick)

    def _on_telemetry(self, t: Telemetry) -> None:
        if self.batched:
            return self._on_team_telemetry(t)
        j, k = t.robot, t.tick
        rows = self.scalar_rows
        if len(t.spread):
            rows[f"robots/{j}/log10_spread"].append((k, _log10(float(t.spread[-1]))))
        rows[f"robots/{j}/compute_ms"].append((k, 1e3 * t.compute_s))
        if t.iterations:
            rows[f"robots/{j}/generations"].append((k, t.iterations))
        rows[f"robots/{j}/wait_ms"].append((k, 1e3 * t.wait_s))
        for n, sender in enumerate(t.neighbours.tolist()):
            totals = self.totals.get((sender, j))
            if totals is None:
                continue
            for c in COUNTERS:
                totals[c] += int(getattr(t, c)[n])
                rows[f"links/{sender}-{j}/{c}"].append((k, totals[c]))
            rows[f"links/{sender}-{j}/kbit_s"].append((k, 8e-3 * int(t.bytes[n]) / self.dt))
            if t.age[n] >= 0:
                rows[f"links/{sender}-{j}/age_ticks"].append((k, int(t.age[n])))
        self.rejected[j] += t.rejected
        rows[f"robots/{j}/rejected"].append((k, int(self.rejected[j])))
        if len(t.best_cost):
            self.generation_rows[j].append((k, np.asarray(t.best_cost, float), np.asarray(t.spread, float)))
        if len(t.endpoints):  # every particles_every ticks only: logged at once
            self._set_time(k)
            ends = np.asarray(t.endpoints)[:, :2]
            self.rec.log(f"world/swarm/{j}", rr.Points2D.from_fields(positions=ends))
            ref_end = self.scenario.reference.poses(k * self.dt + (self.horizon - 1) * self.prediction_dt)[:2]
            self.rec.log(f"frame/swarm/{j}", rr.Points2D.from_fields(positions=ends - ref_end))
        self._see(k)

    def _on_team_telemetry(self, t: Telemetry) -> None:
        """A batched team's telemetry: robot j's values into its tick's, the team's counters,
        its swarm's end points kept for the tick's record."""
        j, k = t.robot, t.tick
        known = [n for n, sender in enumerate(t.neighbours.tolist()) if (sender, j) in self.totals]
        for n in known:
            totals = self.totals[(int(t.neighbours[n]), j)]
            for c in COUNTERS:
                totals[c] += int(getattr(t, c)[n])
        for c in COUNTERS:
            self.team_counts[c] += int(getattr(t, c)[known].sum())
        self.rejected[j] += t.rejected
        team = self._team(k)
        if team is not None:
            v = team.values
            if len(t.spread):
                v["robots/log10_spread"][j] = _log10(float(t.spread[-1]))
            v["robots/compute_ms"][j], v["robots/wait_ms"][j] = 1e3 * t.compute_s, 1e3 * t.wait_s
            if t.iterations:
                v["robots/generations"][j] = t.iterations
            v["links/kbit_s"][j] = 8e-3 * int(t.bytes[known].sum()) / self.dt
            team.totals = {**{f"links/{c}": n for c, n in self.team_counts.items()},
                           "robots/rejected": int(self.rejected.sum())}
            if len(t.best_cost):
                team.generations.append((np.asarray(t.best_cost, float), np.asarray(t.spread, float)))
            team.reports += 1
        if len(t.endpoints):
            ends = np.asarray(t.endpoints, float)[:, :2]
            ref_end = self.scenario.reference.poses(k * self.dt + (self.horizon - 1) * self.prediction_dt)[:2]
            self.ends_now[j], self.ends_fresh = (ends, ends - ref_end), True
        self._see(k)

    def _team(self, k: int) -> _TeamTick | None:
        """Tick k's team values; None once its rows are out."""
        if k in self.team_sent:
            return None
        if k not in self.team_ticks:
            self.team_ticks[k] = _TeamTick(self.m)
        return self.team_ticks[k]

    def _on_record(self, mt: TickRecord) -> None:
        k = mt.tick
        for j in range(self.m):
            self._set_pose(j, k, mt.poses[j])
        self._warn_fallbacks(k, np.asarray(mt.fallback, bool))
        p = self.poses
        xy, ref = p[:, :2].copy(), np.asarray(mt.reference, float)[:2]
        heading = self.arrow_length * np.column_stack([np.cos(p[:, 2]), np.sin(p[:, 2])])
        trail, frame_trail = self._push_trail(xy, ref)
        self.world_rows.append((k, xy, heading, ref, trail, frame_trail))
        rows = self.scalar_rows
        for name, value in (("e_T", mt.e_T), ("e_F", mt.e_F), ("prediction_error", _nanmean(mt.prediction_error)),
                            ("log10_closed_loop_cost", _log10(mt.closed_loop_cost))):
            rows[f"metrics/{name}"].append((k, value))
        if self.batched:
            self.stat_rows["metrics/slot_error"].append((k, _stats(np.asarray(mt.slot_error, float))))
        else:
            for j, e in enumerate(np.asarray(mt.slot_error, float).tolist()):
                rows[f"metrics/slot_error/{j}"].append((k, e))
        for name in ("optimality", "potential", "nash"):
            gap = getattr(mt, f"{name}_gap")
            if not math.isnan(gap):
                rows[f"metrics/gaps/{name}"].append((k, _log10(100.0 * gap)))
        if mt.t >= 1.0:
            self.errors_after_1s = max(self.errors_after_1s, mt.e_T, mt.e_F)
        if self.scenario.safety.measured:
            self._on_safety(k, mt)
        d = self.scenario.plant
        if (d.input_delay or d.rate_limit is not None) and self.batched:
            for n, name in enumerate(("v", "omega")):
                self.stat_rows[f"robots/{name}_applied"].append((k, _stats(np.asarray(mt.inputs, float)[:, n])))
                self.stat_rows[f"robots/{name}_commanded"].append((k, _stats(np.asarray(mt.commanded, float)[:, n])))
        elif d.input_delay or d.rate_limit is not None:  # what the plant applied beside what was asked for
            for j in range(self.m):
                for n, name in enumerate(("v", "omega")):
                    rows[f"robots/{j}/{name}_applied"].append((k, float(mt.inputs[j, n])))
                    rows[f"robots/{j}/{name}_commanded"].append((k, float(mt.commanded[j, n])))
        if self.batched:
            self._on_team_record(k)
        self._see(k)
        if k + 1 >= self.next_flush:  # the metrics close a tick: ticks < k + 1 are complete
            self.flush()
            self.next_flush = k + 1 + self.flush_ticks

    def _on_team_record(self, k: int) -> None:
        """A batched team at tick k: the newest plans (in the world the shown robots') and told
        poses; the shown robots' swarm end points, logged at once."""
        none = np.zeros((0, 2))  # no plan yet: an empty strip keeps instance j robot j's
        self.plan_batch_rows.append((k, [p[1] if p else none for p in (self.plan_now[j] for j in self.shown)],
                                     [p[2] if p else none for p in self.plan_now]))
        if self.told_apart:
            self.told_rows.append((k, self.told.copy()))
        if self.ends_fresh:
            self.ends_fresh = False
            have = [j for j in self.shown if self.ends_now[j] is not None]
            colors = np.repeat([lighter(c, 0.3) for c in robot_colors(self.m)[have]],
                               [len(self.ends_now[j][0]) for j in have], axis=0)
            self._set_time(k)
            for tree, view in (("world", 0), ("frame", 1)):
                self.rec.log(f"{tree}/swarm", rr.Points2D(np.concatenate([self.ends_now[j][view] for j in have]),
                                                          colors=colors, radii=rr.Radius.ui_points(1.5)))

    def _on_safety(self, k: int, mt: TickRecord) -> None:
        """The safety series, each collision as a warning (the obstacles in the formation's frame
        go with the tick's world row)."""
        rows = self.scalar_rows
        rows["metrics/safety_distance"].append((k, self.scenario.safety.min_separation))
        for name in ("min_separation", "min_clearance"):
            rows[f"metrics/{name}"].append((k, getattr(mt, name)))
        for a, b, obstacle in np.asarray(mt.collisions).tolist():
            self.warn(f"collision at tick {k}: robots {a} and {b}" if b >= 0 else
                      f"collision at tick {k}: robot {a} and obstacle {obstacle}", tick=k)

    def _log_obstacles(self, path: str, obstacles: np.ndarray, origin=None) -> None:
        """Static: segments as strips of their radius (a thin line for a wall of radius 0), circles
        as discs, grey; at their place relative to `origin`, or without one only their look (their
        places then come by tick: _send_obstacles)."""
        circle, r = _circles(obstacles), obstacles[:, 4]
        if origin is not None:
            a, b = obstacles[:, 0:2] - origin, obstacles[:, 2:4] - origin
        if circle.any():
            look = {"radii": r[circle], "colors": GREY}
            self.rec.log(f"{path}/circles", rr.Points2D.from_fields(**look) if origin is None
                         else rr.Points2D(a[circle], **look), static=True)
        if (~circle).any():
            look = {"radii": [x if x > 0 else rr.Radius.ui_points(2.0) for x in r[~circle]], "colors": GREY}
            self.rec.log(f"{path}/segments", rr.LineStrips2D.from_fields(**look) if origin is None
                         else rr.LineStrips2D(np.stack([a[~circle], b[~circle]], axis=1), **look), static=True)

    def _send_obstacles(self, path: str, obstacles: np.ndarray, index, origins: np.ndarray) -> None:
        """The obstacles relative to each row's origin (F, 2): circles' centres and segments' strips."""
        circle = _circles(obstacles)
        a = obstacles[None, :, 0:2] - origins[:, None, :]
        b = obstacles[None, :, 2:4] - origins[:, None, :]
        if circle.any():
            self.rec.send_columns(f"{path}/circles", indexes=index, columns=[_positions(POSITIONS, a[:, circle])])
        if (~circle).any():
            segments = np.stack([a[:, ~circle], b[:, ~circle]], axis=2)  # (F, n, 2 ends, 2)
            self.rec.send_columns(f"{path}/segments", indexes=index, columns=[
                _strips(segments.reshape(-1, 2, 2), np.full(len(origins), segments.shape[1]))])

    # -- sending ------------------------------------------------------------------
    def _log_static(self) -> None:
        """Reference path, desired slots, colours, labels and series styles: logged once, static."""
        sc, rec, m = self.scenario, self.rec, self.m
        colors = robot_colors(m)
        for tree in WORLD_TREES:
            rec.log(f"world/{tree}", Y_UP, static=True)
        for tree in FRAME_TREES:
            rec.log(f"frame/{tree}", Y_UP, static=True)
        t = np.linspace(0.0, sc.duration, max(2, min(sc.ticks + 1, 5000)))
        rec.log("world/reference/path", rr.LineStrips2D([sc.reference.poses(t)[:, :2]], colors=[[90, 90, 90]],
                                                        radii=rr.Radius.ui_points(1.0)), static=True)
        rec.log("world/reference/point", rr.Points2D.from_fields(colors=[[0, 0, 0]], radii=rr.Radius.ui_points(5.0)),
                static=True)
        rec.log("frame/reference", rr.Points2D([[0.0, 0.0]], colors=[[0, 0, 0]], radii=rr.Radius.ui_points(4.0),
                                               labels=["reference"]), static=True)
        rec.log("frame/slots", rr.Points2D(self.offsets, colors=colors, radii=rr.Radius.ui_points(8.0),
                                           labels=[f"slot {j}" for j in range(m)], show_labels=False), static=True)
        rec.log("frame/slots/polygon", rr.LineStrips2D([self.offsets[self.closing]], colors=[[170, 170, 170]],
                                                       radii=rr.Radius.ui_points(1.5)), static=True)
        for path in ("world/formation/actual", "frame/polygon"):
            rec.log(path, rr.LineStrips2D.from_fields(colors=[[40, 40, 40]], radii=rr.Radius.ui_points(1.5)), static=True)
        rec.log("world/formation/desired", rr.LineStrips2D.from_fields(colors=[[160, 160, 160]],
                                                                       radii=rr.Radius.ui_points(1.0)), static=True)
        if len(sc.safety.obstacles):
            self._log_obstacles("world/obstacles", sc.safety.obstacles, np.zeros(2))
            self._log_obstacles("frame/obstacles", sc.safety.obstacles)  # placed by tick, about the reference
        body = sc.safety.radius  # robots drawn as bodies of their radius, else as dots
        for j in range(0 if self.batched else m):
            c = [colors[j]]
            rec.log(f"world/robots/{j}", rr.Points2D.from_fields(colors=c, radii=body or rr.Radius.ui_points(4.0)),
                    rr.Arrows2D.from_fields(colors=c, radii=rr.Radius.ui_points(1.5)),
                    rr.LineStrips2D.from_fields(colors=c, radii=rr.Radius.ui_points(1.0)), static=True)
            rec.log(f"frame/robots/{j}", rr.Points2D.from_fields(colors=c, labels=[f"robot {j}"],
                                                                 radii=body or rr.Radius.ui_points(6.0)),
                    rr.Arrows2D.from_fields(colors=c, radii=rr.Radius.ui_points(2.0)),
                    rr.LineStrips2D.from_fields(colors=[lighter(colors[j], 0.4)], radii=rr.Radius.ui_points(1.0)),
                    static=True)
            for tree in ("world", "frame"):
                rec.log(f"{tree}/plans/{j}", rr.LineStrips2D.from_fields(colors=c, radii=rr.Radius.ui_points(1.0)),
                        static=True)
                rec.log(f"{tree}/swarm/{j}", rr.Points2D.from_fields(colors=[lighter(colors[j], 0.3)],
                                                                     radii=rr.Radius.ui_points(1.5)), static=True)
            styles = {f"metrics/slot_error/{j}": (c, f"robot {j}", 1.5),
                      f"robots/{j}/log10_cost": (c, f"robot {j}", 1.5),
                      f"robots/{j}/log10_spread": (c, f"robot {j}", 1.5),
                      f"swarm/{j}/log10_best_cost": (c, f"robot {j}", 1.0),
                      f"swarm/{j}/log10_spread": (c, f"robot {j}", 1.0),
                      f"robots/{j}/compute_ms": (c, f"robot {j} compute", 2.0),
                      f"robots/{j}/generations": (c, f"robot {j}", 1.5),
                      f"robots/{j}/wait_ms": ([lighter(colors[j])], f"robot {j} wait", 1.0),
                      f"robots/{j}/rejected": (c, f"robot {j} rejected", 1.5)}
            for n in ("v", "omega"):
                styles[f"robots/{j}/{n}_applied"] = (c, f"robot {j} {n} applied", 1.5)
                styles[f"robots/{j}/{n}_commanded"] = ([lighter(colors[j])], f"robot {j} {n} commanded", 1.0)
            if self.told_apart:  # the pose it is told, a lighter dot beside the true one
                rec.log(f"world/measured/{j}", rr.Points2D.from_fields(colors=[lighter(colors[j], 0.5)],
                                                                       radii=rr.Radius.ui_points(3.0)), static=True)
            for path, (color, name, width) in styles.items():
                rec.log(path, rr.SeriesLines(colors=color, names=name, widths=width), static=True)
        if self.batched:
            self._log_static_team(colors, body)
        # a link in its receiver's colour, lighter for each further sender (a batched team: team totals)
        for i, j in [] if self.batched else self.links:
            shade = lighter(colors[j], 0.45 * sc.neighbours[j].index(i) / max(1, len(sc.neighbours[j]) - 1))
            for c in COUNTERS + ("kbit_s",):
                rec.log(f"links/{i}-{j}/{c}", rr.SeriesLines(colors=[shade], names=f"{i}→{j} {c}", widths=1.5),
                        static=True)
        for path, color, name in (("metrics/e_T", [31, 119, 180], "e_T"), ("metrics/e_F", [214, 39, 40], "e_F"),
                                  ("metrics/log10_closed_loop_cost", [44, 160, 44], "closed-loop cost"),
                                  ("metrics/prediction_error", [148, 103, 189], "prediction error"),
                                  ("metrics/gaps/optimality", [31, 119, 180], "optimality gap"),
                                  ("metrics/gaps/potential", [44, 160, 44], "potential gap"),
                                  ("metrics/gaps/nash", [214, 39, 40], "Nash gap"),
                                  ("metrics/min_separation", [31, 119, 180], "smallest separation"),
                                  ("metrics/safety_distance", [120, 120, 120], "safety distance"),
                                  ("metrics/min_clearance", [44, 160, 44], "smallest clearance")):
            rec.log(path, rr.SeriesLines(colors=[color], names=name, widths=1.5), static=True)

    def _log_static_team(self, colors: np.ndarray, body: float) -> None:
        """A batched team's colours by instance (robot j's at j), labels of the shown robots, series styles."""
        rec, m, light = self.rec, self.m, lighter(colors, 0.4)
        radius = body or rr.Radius.ui_points(4.0)
        rec.log("world/robots", rr.Points2D.from_fields(colors=colors, radii=radius),
                rr.Arrows2D.from_fields(colors=colors, radii=rr.Radius.ui_points(1.0)), static=True)
        rec.log("world/trails", rr.LineStrips2D.from_fields(colors=colors[self.shown], radii=rr.Radius.ui_points(1.0)),
                static=True)
        # every robot's label on hover; the shown ones' drawn (the viewer hides the labels of a large batch)
        rec.log("frame/robots", rr.Points2D.from_fields(colors=colors, labels=[f"robot {j}" for j in range(m)],
                                                        show_labels=False, radii=body or rr.Radius.ui_points(5.0)),
                rr.Arrows2D.from_fields(colors=colors, radii=rr.Radius.ui_points(1.5)),
                rr.LineStrips2D.from_fields(colors=light, radii=rr.Radius.ui_points(1.0)), static=True)
        rec.log("frame/robots/labels", rr.Points2D.from_fields(
            colors=colors[self.shown], radii=rr.Radius.ui_points(1.0), labels=[f"robot {j}" for j in self.shown],
            show_labels=True), static=True)
        for tree, shown in (("world", self.shown), ("frame", slice(None))):
            rec.log(f"{tree}/plans", rr.LineStrips2D.from_fields(colors=colors[shown], radii=rr.Radius.ui_points(1.0)),
                    static=True)
        if self.told_apart:
            rec.log("world/measured", rr.Points2D.from_fields(colors=lighter(colors, 0.5),
                                                              radii=rr.Radius.ui_points(2.0)), static=True)
        for path, (name, color) in TEAM_SERIES.items():
            rec.log(path, rr.SeriesLines(colors=[lighter(color, 0.5), color, lighter(color, 0.5)],
                                         names=[f"{name} {s}" for s in STATS], widths=[1.0, 2.0, 1.0]), static=True)
        for path, name in [(f"links/{c}", f"{c}, all links") for c in COUNTERS] + [("robots/rejected", "rejected")]:
            rec.log(path, rr.SeriesLines(colors=[[214, 39, 40]], names=name, widths=1.5), static=True)

    def _index(self, ticks) -> list[rr.TimeColumn]:
        """The tick and sim_time columns of rows at these ticks; shared by the series of one flush."""
        ticks = np.asarray(ticks, dtype=np.int64)
        key = ticks.tobytes()
        if key not in self.indexes:
            self.indexes[key] = [rr.TimeColumn("tick", sequence=ticks),
                                 rr.TimeColumn("sim_time", duration=ticks * self.dt)]
        return self.indexes[key]

    def _send_rows(self, final: bool = False) -> None:
        """Every buffered row, one `send_columns` call per entity (a batched team's ticks once
        complete, or old, or `final`)."""
        send = self.rec.send_columns
        self.indexes.clear()
        if self.batched:
            self._close_team_ticks(final)
            self._send_stats()
        rows, self.scalar_rows = self.scalar_rows, defaultdict(list)
        for path, series in rows.items():
            ticks, values = np.array(series, dtype=float).T
            keep = np.isfinite(values)  # a NaN (no prediction, a zero cost's log) is a gap, not a row
            if keep.any():
                send(path, indexes=self._index(ticks[keep]), columns=_scalars(values[keep]))
        if self.world_rows:
            world, self.world_rows = self.world_rows, []
            ticks, xy, heading, ref, trails, frame_trails = zip(*world)
            index = self._index(ticks)
            xy, heading, ref = np.stack(xy), np.stack(heading), np.stack(ref)
            rel = xy - ref[:, None, :]
            if self.batched:
                self._send_team_world(index, xy, heading, rel, trails, frame_trails)
            for j in range(0 if self.batched else self.m):
                for tree, pos, trail in (("world", xy, trails), ("frame", rel, frame_trails)):
                    points = rr.components.Position2DBatch(pos[:, j])
                    columns = [rr.ComponentColumn(POSITIONS, points), rr.ComponentColumn(ORIGINS, points),
                               rr.ComponentColumn(VECTORS, rr.components.Vector2DBatch(heading[:, j]))]
                    if trail[0] is not None:
                        columns.append(_strips([tr[:, j] for tr in trail]))
                    send(f"{tree}/robots/{j}", indexes=index, columns=columns)
            send("world/reference/point", indexes=index,
                 columns=[rr.ComponentColumn(POSITIONS, rr.components.Position2DBatch(ref))])
            send("world/formation/actual", indexes=index, columns=[_strips(xy[:, self.closing])])
            send("frame/polygon", indexes=index, columns=[_strips(rel[:, self.closing])])
            desired = (ref[:, None, :] + self.offsets)[:, self.closing]
            send("world/formation/desired", indexes=index, columns=[_strips(desired)])
            if len(self.scenario.safety.obstacles):
                self._send_obstacles("frame/obstacles", self.scenario.safety.obstacles, index, ref)
        if self.told_rows:
            told, self.told_rows = self.told_rows, []
            send("world/measured", indexes=self._index([k for k, _ in told]),
                 columns=[_positions(POSITIONS, np.stack([xy for _, xy in told]))])
        if self.plan_batch_rows:
            plans, self.plan_batch_rows = self.plan_batch_rows, []
            index = self._index([k for k, _, _ in plans])
            for tree, view in (("world", 1), ("frame", 2)):
                strips = _strips([s for row in plans for s in row[view]], np.full(len(plans), len(plans[0][view])))
                send(f"{tree}/plans", indexes=index, columns=[strips])
        for j in range(self.m):
            if self.plan_rows[j]:
                ticks, states, frame_states = zip(*self.plan_rows[j])
                self.plan_rows[j] = []
                index = self._index(ticks)
                send(f"world/plans/{j}", indexes=index, columns=[_strips(np.stack(states))])
                send(f"frame/plans/{j}", indexes=index, columns=[_strips(np.stack(frame_states))])
            if self.measured_rows[j]:
                ticks, xy = zip(*self.measured_rows[j])
                self.measured_rows[j] = []
                send(f"world/measured/{j}", indexes=self._index(ticks),
                     columns=[rr.ComponentColumn(POSITIONS, rr.components.Position2DBatch(np.stack(xy)))])
            if self.generation_rows[j]:
                self._send_generations(j)

    def _send_team_world(self, index, xy, heading, rel, trails, frame_trails) -> None:
        """A batched team's rows of (F, m, 2) positions, headings and trails: every robot in one entity a view,
        the labels and world trails of the shown robots."""
        send, n, shown = self.rec.send_columns, len(xy), self.shown
        for tree, pos in (("world", xy), ("frame", rel)):
            columns = [_positions(POSITIONS, pos), _positions(ORIGINS, pos), _positions(VECTORS, heading)]
            if tree == "frame" and frame_trails[0] is not None:
                columns.append(_strips([s for tr in frame_trails for s in tr.transpose(1, 0, 2)], np.full(n, self.m)))
            send(f"{tree}/robots", indexes=index, columns=columns)
        send("frame/robots/labels", indexes=index, columns=[_positions(POSITIONS, rel[:, shown])])
        if trails[0] is not None:
            strips = _strips([s for tr in trails for s in tr[:, shown].transpose(1, 0, 2)], np.full(n, len(shown)))
            send("world/trails", indexes=index, columns=[strips])

    def _close_team_ticks(self, final: bool) -> None:
        """A batched team's complete ticks (every robot's control and telemetry), those a flush
        window old (a robot that died) and, at close, all: into rows of min, median and max."""
        done = sorted(k for k, team in self.team_ticks.items()
                      if final or team.reports >= 2 * self.m or k < self.last_tick - self.flush_ticks)
        for k in done:
            team = self.team_ticks.pop(k)
            self.team_sent.add(k)
            for name, values in team.values.items():
                self.stat_rows[name].append((k, _stats(values)))
            for name, total in team.totals.items():
                self.scalar_rows[name].append((k, total))
            if team.generations:
                costs, spreads = (np.full((len(team.generations), self.generations), np.nan) for _ in range(2))
                for r, (c, sp) in enumerate(team.generations):
                    costs[r, :len(c)], spreads[r, :len(sp)] = c, sp
                self.team_generation_rows.append((k, costs, spreads))

    def _send_stats(self) -> None:
        """A batched team's series: three values a row (min, median, max), by tick and by generation."""
        rows, self.stat_rows = self.stat_rows, defaultdict(list)
        for path, series in rows.items():
            ticks, values = np.array([k for k, _ in series]), np.stack([v for _, v in series])
            keep = np.isfinite(values).all(axis=1)
            if keep.any():
                self.rec.send_columns(path, indexes=self._index(ticks[keep]), columns=_stat_column(values[keep]))
        if not self.team_generation_rows:
            return
        rows, self.team_generation_rows = self.team_generation_rows, []
        g = self.generations
        generation = np.concatenate([k * g + np.arange(g) for k, _, _ in rows])
        seconds = np.concatenate([(k + np.arange(g) / g) * self.dt for k, _, _ in rows])
        for name, view in (("log10_best_cost", 1), ("log10_spread", 2)):
            with np.errstate(divide="ignore", invalid="ignore"):
                values = np.concatenate([_stats(np.log10(row[view]).T) for row in rows])  # (generations, 3)
            keep = np.isfinite(values).all(axis=1)
            if keep.any():
                self.rec.send_columns(f"swarm/{name}", indexes=[
                    rr.TimeColumn("generation", sequence=generation[keep]),
                    rr.TimeColumn("sim_time", duration=seconds[keep])], columns=_stat_column(values[keep]))

    def _send_generations(self, j: int) -> None:
        """Robot j's best cost and spread after each generation, on the global generation index."""
        ticks, costs, spreads = zip(*self.generation_rows[j])
        self.generation_rows[j] = []
        g, lengths = self.generations, np.array([len(c) for c in costs])  # fewer than g: a stopped swarm
        start = np.cumsum(lengths) - lengths
        ticks = np.repeat(np.asarray(ticks, np.int64), lengths)
        within = np.arange(lengths.sum()) - np.repeat(start, lengths)  # generation l - 1 within its tick
        generation = ticks * g + within
        seconds = (ticks + within / g) * self.dt
        for name, values in (("log10_best_cost", np.concatenate(costs)), ("log10_spread", np.concatenate(spreads))):
            with np.errstate(divide="ignore", invalid="ignore"):
                logs = np.log10(values)
            keep = np.isfinite(logs)
            if keep.any():
                self.rec.send_columns(f"swarm/{j}/{name}", indexes=[
                    rr.TimeColumn("generation", sequence=generation[keep]),
                    rr.TimeColumn("sim_time", duration=seconds[keep])], columns=_scalars(logs[keep]))

    def _text(self, text: str, level, tick: int | None) -> None:
        if self.closed:
            return
        # Every entry gets a tick: an entry without one would be static and replace the last.
        self._set_time(self.last_tick if tick is None else tick)
        self.rec.log("log", rr.TextLog(text, level=level))

    def _compact(self) -> None:
        """Rewrite the file with Rerun's optimizer (fewer, larger chunks, and the footer),
        atomically: a failure or an interruption (the optimizer is then stopped) leaves the
        file as written, complete, and no partial file beside it."""
        tmp = self.path.with_name(self.path.name + ".compacting")
        try:
            subprocess.run([sys.executable, "-m", "rerun", "rrd", "optimize", str(self.path), "-o", str(tmp)],
                           check=True, capture_output=True, timeout=300, preexec_fn=self.child_setup)
            os.replace(tmp, self.path)
        except (OSError, subprocess.SubprocessError) as e:
            tmp.unlink(missing_ok=True)
            print(f"warning: could not compact {self.path} ({e}); {NOT_COMPACTED}", file=sys.stderr)
        except BaseException:  # stopped (Ctrl-C, SIGTERM): subprocess.run has killed the optimizer
            tmp.unlink(missing_ok=True)
            raise

    # -- bookkeeping -------------------------------------------------------------
    def _set_time(self, k: int) -> None:
        if k != self.time_tick:
            self.time_tick = k
            self.rec.set_time("tick", sequence=k)
            self.rec.set_time("sim_time", duration=k * self.dt)

    def _see(self, k: int) -> None:
        """Track the newest tick; flush if a whole window went by without the metrics that close ticks."""
        self.last_tick = max(self.last_tick, k)
        if k >= self.next_flush + self.flush_ticks:
            self.flush()
            self.next_flush = k + self.flush_ticks

    def _set_pose_for_plans(self, j: int, k: int, pose) -> None:
        """The pose robot j's plan of tick k starts from (what it was told), apart from the truth."""
        self.plan_pose_at[j][k] = np.array(pose, dtype=float)
        if len(self.plan_pose_at[j]) > POSE_HISTORY:
            del self.plan_pose_at[j][min(self.plan_pose_at[j])]
        c = self.pending[j].pop(k, None)
        if c is not None:
            self._add_plan(c, self.plan_pose_at[j][k])

    def _set_pose(self, j: int, k: int, pose) -> None:
        history = self.pose_at[j]
        if k not in history:
            history[k] = np.array(pose, dtype=float)
            if len(history) > POSE_HISTORY:
                del history[min(history)]
        c = None if self.told_apart else self.pending[j].pop(k, None)
        if c is not None:
            self._add_plan(c, history[k])
        if k < self.pose_tick[j]:
            return
        self.poses[j] = pose
        self.pose_tick[j] = k

    def _add_plan(self, c: Control, pose) -> None:
        """The predicted positions of the robot's plan, rolled out from its pose at that tick;
        in the frame, each relative to the reference point at its own time."""
        states = rollout(pose, c.plan, self.prediction_dt)[:, :2]
        ref = self.scenario.reference.poses(c.tick * self.dt + np.arange(self.horizon) * self.prediction_dt)[:, :2]
        if not self.batched:
            self.plan_rows[c.robot].append((c.tick, states, states - ref))
        elif self.plan_now[c.robot] is None or self.plan_now[c.robot][0] <= c.tick:  # drawn with the next record
            self.plan_now[c.robot] = (c.tick, states, states - ref)

    def _push_trail(self, xy: np.ndarray, ref: np.ndarray):
        """Append this tick's positions; copies of the last `trail` of them (n, M, 2) in the
        world, and of the last few relative to the reference of their time (None: no trail)."""
        if self.trail_len == 0:
            return None, None
        if self.trail_n == len(self.trail):  # full: keep the newest trail_len - 1, then append
            keep = self.trail_len - 1
            self.trail[:keep] = self.trail[self.trail_n - keep:self.trail_n]
            self.ref_trail[:keep] = self.ref_trail[self.trail_n - keep:self.trail_n]
            self.trail_n = keep
        self.trail[self.trail_n], self.ref_trail[self.trail_n] = xy, ref
        self.trail_n += 1
        world = self.trail[max(0, self.trail_n - self.trail_len):self.trail_n].copy()
        n = self.trail_n
        near = slice(max(0, n - self.frame_trail_len), n)
        return world, self.trail[near] - self.ref_trail[near][:, None, :]

    def _warn_fallbacks(self, k: int, fell_back: np.ndarray) -> None:
        """A warning when a robot starts, or stops, running on the plant's fallback input."""
        for j in np.flatnonzero(fell_back != self.fallback):
            self.warn(f"robot {j}: {'fallback input (no control in time)' if fell_back[j] else 'controls again'}"
                      f" at tick {k}", tick=k)
        self.fallback = fell_back


@contextlib.contextmanager
def _stderr_silenced():
    """File descriptor 2 to /dev/null for the duration (Rerun's Rust side writes there; its
    level is fixed when rerun is imported). Only around a call that logs nothing else."""
    sys.stderr.flush()
    saved = os.dup(2)
    try:
        with open(os.devnull, "wb") as null:
            os.dup2(null.fileno(), 2)
        yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)


def _nanmean(x) -> float:
    x = np.asarray(x, float)
    x = x[~np.isnan(x)]
    return float(x.mean()) if x.size else math.nan
