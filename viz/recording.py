"""Recorder: turns a run's messages into one Rerun `.rrd` file with a default blueprint.

Every tick leaves one row per entity: the world (reference, robots with headings and
trails, formation polygons, each robot's predicted plan) and the scalar series (errors,
costs, spreads, timings, message counts), plus each robot's swarm convergence per
generation on a `generation` timeline. Rows are buffered and sent with `send_columns`
every `flush_ticks` ticks and at close, one call per entity and flush: Rerun's cost is
per call (~50-100 us on a 2-core machine), so one `log` per entity and tick cost
~1.4 ms a tick for 3 robots, buffering ~0.15 ms a tick plus ~5 ms a flush.
The file is only ever written here: no viewer, no server.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import rerun as rr
import rerun.blueprint as rrb

from broker_free_sim.model import rollout
from broker_free_sim.scenario import Scenario
from broker_free_sim.messages import Best, Control, Metrics, State, Telemetry

APPLICATION_ID = "formation-mpc"
POSE_HISTORY = 64  # ticks of poses kept for controls that arrive after a later state
MESSAGE_COUNTS = ("late", "missed", "rejected", "dropped", "max_age")  # max_age: oldest neighbour plan used, ticks
TELEMETRY_SERIES = ("spread", "compute_ms", "wait_ms") + tuple(f"messages/{c}" for c in MESSAGE_COUNTS)
# Rerun's 2D view draws y downwards and ignores view coordinates (rerun #1387): a static
# mirror on each world subtree shows the plane the usual way up. Data stay in world units.
WORLD_TREES = ("reference", "robots", "formation", "plans", "swarm")
Y_UP = rr.Transform3D(scale=[1.0, -1.0, 1.0])
# Descriptors and batch types for building columns directly: 3-4x cheaper than `Archetype.columns()`.
SCALARS = rr.Scalars.descriptor_scalars()
POSITIONS, STRIPS = rr.Points2D.descriptor_positions(), rr.LineStrips2D.descriptor_strips()
ORIGINS, VECTORS = rr.Arrows2D.descriptor_origins(), rr.Arrows2D.descriptor_vectors()
STRIP_TYPE = rr.components.LineStrip2DBatch(np.zeros((1, 1, 2))).as_arrow_array().type
PALETTE = np.array([[31, 119, 180], [255, 127, 14], [44, 160, 44], [214, 39, 40], [148, 103, 189],
                    [140, 86, 75], [227, 119, 194], [127, 127, 127], [188, 189, 34], [23, 190, 207]],
                   dtype=np.uint8)  # matplotlib's tab10, so the PNGs and the viewer agree


def robot_colors(m: int) -> np.ndarray:
    """(m, 3) uint8 colours, robot j gets tab10[j mod 10]."""
    return PALETTE[np.arange(m) % len(PALETTE)]


def robot_series(m: int) -> dict[str, list[str]]:
    """The per-robot scalar series, grouped as the blueprint shows them."""
    return {
        "cost": [f"robots/{j}/cost" for j in range(m)],
        "spread": [f"robots/{j}/spread" for j in range(m)],
        "timing [ms]": [f"robots/{j}/{name}" for j in range(m) for name in ("compute_ms", "wait_ms")],
        "messages": [f"robots/{j}/messages/{name}" for j in range(m) for name in MESSAGE_COUNTS],
        "swarm best cost": [f"swarm/{j}/best_cost" for j in range(m)],
        "swarm spread": [f"swarm/{j}/spread" for j in range(m)],
    }


def series_name(path: str) -> str:
    """Legend name of a per-robot series: `robots/2/messages/late` -> `late 2`."""
    parts = path.split("/")
    j = next(x for x in parts if x.isdigit())
    return f"{parts[-1] if parts[-1] != j else parts[-2]} {j}".replace("_", " ")


def blueprint(m: int) -> rrb.Blueprint:
    """World view large on the left over the text log; the time series grouped on the right."""
    groups = robot_series(m)

    def series(name, contents):
        return rrb.TimeSeriesView(name=name, origin="/", contents=contents)

    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial2DView(name="world", origin="world"),
                rrb.TextLogView(name="log", origin="log"),
                row_shares=[5, 1],
            ),
            rrb.Vertical(
                rrb.Tabs(series("errors", ["metrics/e_T", "metrics/e_F"]),
                         series("closed-loop cost", ["metrics/closed_loop_cost"]),
                         series("prediction error", ["metrics/prediction_error"]),
                         series("slot errors", "metrics/slot_error/**"), name="metrics"),
                rrb.Tabs(*(series(name, groups[name]) for name in ("cost", "spread", "swarm best cost",
                                                                    "swarm spread")), name="cost / spread"),
                series("timing [ms]", groups["timing [ms]"]),
                series("messages", groups["messages"]),
            ),
            column_shares=[3, 2],
        ),
        rrb.TimePanel(timeline="sim_time"),
        collapse_panels=False,
    )


def _scalars(values: np.ndarray) -> list[rr.ComponentColumn]:
    """A Scalars column, one value per row: what `rr.Scalars.columns` builds, at half its cost."""
    return [rr.ComponentColumn(SCALARS, rr.components.ScalarBatch(values))]


def _strips(strips) -> rr.ComponentColumn:
    """A LineStrips2D column, one strip per row: an (F, n, 2) array, or F arrays (n_i, 2) of any lengths.

    Strips of different lengths go into one Arrow list array by offsets; Rerun's own
    conversion of a list of strips converts them one by one, ~10x slower.
    """
    if isinstance(strips, np.ndarray):
        return rr.ComponentColumn(STRIPS, rr.components.LineStrip2DBatch(strips))
    offsets = np.zeros(len(strips) + 1, np.int32)
    np.cumsum([len(s) for s in strips], out=offsets[1:])
    points = pa.FixedSizeListArray.from_arrays(np.concatenate(strips).astype(np.float32).ravel(),
                                               type=STRIP_TYPE.value_type)
    return rr.ComponentColumn(STRIPS, rr.components.LineStrip2DBatch(
        pa.ListArray.from_arrays(offsets, points, type=STRIP_TYPE)))


class Recorder:
    """Writes one run's messages to `path` as a Rerun recording; call `close()` in a `finally`."""

    def __init__(self, scenario: Scenario, path: Path, run_id: str, flush_ticks: int = 10):
        self.scenario, self.path, self.run_id = scenario, Path(path), run_id
        self.flush_ticks = max(1, int(flush_ticks))
        m = self.m = scenario.robots
        self.dt, self.generations = scenario.dt, scenario.swarm.generations
        self.prediction_dt = scenario.mpc.prediction_dt
        self.offsets = np.asarray(scenario.offsets, dtype=float)
        self.arrow_length = 0.6 * np.linalg.norm(self.offsets, axis=1).max(initial=0.0) or 0.05  # ~ formation size
        self.closing = np.arange(m + 1) % m  # robot order, back to the first: a closed polygon
        self.closed = False

        self.path.parent.mkdir(parents=True, exist_ok=True)
        # No wall clock in the data: neither the log_time timeline nor the default start_time
        # property. (Chunk and row ids are time-based still, so files are never byte-identical.)
        self.rec = rr.RecordingStream(application_id=APPLICATION_ID, recording_id=run_id, send_properties=False)
        self.rec.save(self.path, default_blueprint=blueprint(m))
        rr.set_log_time_enabled(False, recording=self.rec)
        self.rec.send_recording_name(f"{scenario.name} {run_id}")

        self.handlers = {State: self._on_state, Best: self._on_best, Control: self._on_control,
                         Telemetry: self._on_telemetry, Metrics: self._on_metrics}
        self.time_tick: int | None = None  # the tick the stream's clock is set to
        self.last_tick = 0
        self.next_flush = self.flush_ticks  # flush once the ticks before this one are complete
        self.poses = np.array(scenario.initial_poses, dtype=float)
        self.pose_tick = np.full(m, -1)
        # controls waiting for their tick's pose, per robot and tick: over Zenoh a robot's
        # controls can overtake the plant's states on the way to the logger
        self.pending: list[dict[int, Control]] = [{} for _ in range(m)]
        self.pose_at: list[dict[int, np.ndarray]] = [{} for _ in range(m)]  # recent poses by tick
        self.trail_len = scenario.recording.trail
        self.trail = np.empty((max(2 * self.trail_len, 1), m, 2))
        self.trail_n = 0
        self.fallback = np.zeros(m, bool)
        self.metric_paths = ["metrics/e_T", "metrics/e_F", "metrics/closed_loop_cost", "metrics/prediction_error"] + [
            f"metrics/slot_error/{j}" for j in range(m)]
        # Rows kept until the next flush, one list per source: (tick, ...) tuples.
        self.world_rows: list[tuple] = []
        self.cost_rows: list[list[tuple]] = [[] for _ in range(m)]
        self.plan_rows: list[list[tuple]] = [[] for _ in range(m)]
        self.telemetry_rows: list[list[tuple]] = [[] for _ in range(m)]
        self.generation_rows: list[list[tuple]] = [[] for _ in range(m)]
        self.indexes: dict[bytes, list[rr.TimeColumn]] = {}  # time columns by ticks, within one flush
        self._log_static()
        sw = scenario.swarm
        self.info(f"scenario {scenario.name}: {m} robots, swarm {sw.particles} particles x {sw.generations} "
                  f"generations, seed {scenario.seed}, mode {scenario.network.mode}, duration {scenario.duration:g} s, "
                  f"dt {scenario.dt:g} s, run {run_id}", tick=0)

    # -- public interface -------------------------------------------------------
    def log_message(self, msg) -> None:
        """Log any run message (State, Best, Control, Telemetry, Metrics); a no-op once closed."""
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
        """Flush, log the summary, write the file's footer. Safe to call twice and from `finally`."""
        if self.closed:
            return
        try:
            self._send_rows()
            if summary is not None:
                self.info("summary\n" + json.dumps(summary, indent=2, default=str), tick=self.last_tick)
            self.rec.flush()
        finally:
            self.closed = True
            self.rec.disconnect()

    def __enter__(self) -> "Recorder":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- message handlers -------------------------------------------------------
    def _on_state(self, s: State) -> None:
        self._set_pose(s.robot, s.tick, s.pose)
        self._see(s.tick)

    def _on_best(self, b: Best) -> None:
        if b.final:  # hundreds per tick otherwise; the final one carries the plan's start pose
            self._set_pose(b.robot, b.tick, b.pose)
            self._see(b.tick)

    def _on_control(self, c: Control) -> None:
        self.cost_rows[c.robot].append((c.tick, c.cost))
        pose = self.pose_at[c.robot].get(c.tick)
        if pose is not None:
            self._add_plan(c, pose)
        else:
            self.pending[c.robot][c.tick] = c  # its State (or Metrics) has not come yet
        self._see(c.tick)

    def _on_telemetry(self, t: Telemetry) -> None:
        j, k = t.robot, t.tick
        spread = float(t.spread[-1]) if len(t.spread) else np.nan
        self.telemetry_rows[j].append((k, spread, 1e3 * t.compute_s, 1e3 * t.wait_s, int(np.sum(t.late)),
                                       int(np.sum(t.missed)), t.rejected, int(np.sum(t.dropped)),
                                       int(np.max(t.age, initial=0))))
        if len(t.best_cost):
            self.generation_rows[j].append((k, np.asarray(t.best_cost, float), np.asarray(t.spread, float)))
        if len(t.endpoints):  # every particles_every ticks only: logged at once
            self._set_time(k)
            self.rec.log(f"world/swarm/{j}", rr.Points2D.from_fields(positions=np.asarray(t.endpoints)[:, :2]))
        self._see(k)

    def _on_metrics(self, mt: Metrics) -> None:
        k = mt.tick
        for j in range(self.m):
            self._set_pose(j, k, mt.poses[j])
        self._warn_fallbacks(k, np.asarray(mt.fallback, bool))
        p = self.poses
        xy = p[:, :2].copy()
        heading = self.arrow_length * np.column_stack([np.cos(p[:, 2]), np.sin(p[:, 2])])
        trail = self._push_trail(xy)
        errors = mt.prediction_error[~np.isnan(mt.prediction_error)]  # links with a prediction
        team = [mt.closed_loop_cost, errors.mean() if errors.size else np.nan]
        self.world_rows.append((k, [mt.e_T, mt.e_F, *team, *np.asarray(mt.slot_error, float)], xy, heading,
                                np.asarray(mt.reference, float)[:2], trail))
        self._see(k)
        if k + 1 >= self.next_flush:  # the metrics close a tick: ticks < k + 1 are complete
            self.flush()
            self.next_flush = k + 1 + self.flush_ticks

    # -- sending ------------------------------------------------------------------
    def _log_static(self) -> None:
        """Reference path, colours, labels and series styles: logged once, static."""
        sc, rec, m = self.scenario, self.rec, self.m
        colors = robot_colors(m)
        for tree in WORLD_TREES:
            rec.log(f"world/{tree}", Y_UP, static=True)
        t = np.linspace(0.0, sc.duration, max(2, min(sc.ticks + 1, 5000)))
        rec.log("world/reference/path", rr.LineStrips2D([sc.reference.poses(t)[:, :2]], colors=[[90, 90, 90]],
                                                        radii=rr.Radius.ui_points(1.0)), static=True)
        rec.log("world/reference/point", rr.Points2D.from_fields(colors=[[0, 0, 0]], radii=rr.Radius.ui_points(5.0)),
                static=True)
        rec.log("world/formation/actual", rr.LineStrips2D.from_fields(colors=[[40, 40, 40]],
                                                                      radii=rr.Radius.ui_points(1.5)), static=True)
        rec.log("world/formation/desired", rr.LineStrips2D.from_fields(colors=[[160, 160, 160]],
                                                                       radii=rr.Radius.ui_points(1.0)), static=True)
        for j in range(m):
            c = [colors[j]]
            rec.log(f"world/robots/{j}", rr.Points2D.from_fields(colors=c, labels=[str(j)], radii=rr.Radius.ui_points(5.0)),
                    rr.Arrows2D.from_fields(colors=c, radii=rr.Radius.ui_points(1.5)),
                    rr.LineStrips2D.from_fields(colors=c, radii=rr.Radius.ui_points(1.0)), static=True)
            rec.log(f"world/plans/{j}", rr.LineStrips2D.from_fields(colors=c, radii=rr.Radius.ui_points(1.0)), static=True)
            rec.log(f"world/swarm/{j}", rr.Points2D.from_fields(colors=c, radii=rr.Radius.ui_points(1.5)), static=True)
            for path in [f"metrics/slot_error/{j}"] + [p for group in robot_series(m).values()
                                                       for p in group if p.split("/")[1] == str(j)]:
                rec.log(path, rr.SeriesLines(colors=c, names=series_name(path)), static=True)
        rec.log("metrics/e_T", rr.SeriesLines(colors=[[31, 119, 180]], names="e_T"), static=True)
        rec.log("metrics/e_F", rr.SeriesLines(colors=[[214, 39, 40]], names="e_F"), static=True)
        rec.log("metrics/closed_loop_cost", rr.SeriesLines(colors=[[44, 160, 44]], names="closed-loop cost"), static=True)
        rec.log("metrics/prediction_error", rr.SeriesLines(colors=[[148, 103, 189]], names="prediction error [m]"),
                static=True)

    def _index(self, ticks) -> list[rr.TimeColumn]:
        """The tick and sim_time columns of rows at these ticks; shared by the series of one flush."""
        ticks = np.asarray(ticks, dtype=np.int64)
        key = ticks.tobytes()
        if key not in self.indexes:
            self.indexes[key] = [rr.TimeColumn("tick", sequence=ticks),
                                 rr.TimeColumn("sim_time", duration=ticks * self.dt)]
        return self.indexes[key]

    def _send_rows(self) -> None:
        """Every buffered row, one `send_columns` call per entity."""
        send = self.rec.send_columns
        self.indexes.clear()
        if self.world_rows:
            rows, self.world_rows = self.world_rows, []
            ticks, scalars, xy, heading, ref, trails = zip(*rows)
            index = self._index(ticks)
            scalars, xy, heading, ref = np.array(scalars), np.stack(xy), np.stack(heading), np.stack(ref)
            for i, path in enumerate(self.metric_paths):
                send(path, indexes=index, columns=_scalars(scalars[:, i]))
            for j in range(self.m):
                points = rr.components.Position2DBatch(xy[:, j])
                columns = [rr.ComponentColumn(POSITIONS, points), rr.ComponentColumn(ORIGINS, points),
                           rr.ComponentColumn(VECTORS, rr.components.Vector2DBatch(heading[:, j]))]
                if self.trail_len:
                    columns.append(_strips([trail[:, j] for trail in trails]))
                send(f"world/robots/{j}", indexes=index, columns=columns)
            send("world/reference/point", indexes=index,
                 columns=[rr.ComponentColumn(POSITIONS, rr.components.Position2DBatch(ref))])
            send("world/formation/actual", indexes=index, columns=[_strips(xy[:, self.closing])])
            desired = (ref[:, None, :] + self.offsets)[:, self.closing]
            send("world/formation/desired", indexes=index, columns=[_strips(desired)])
        for j in range(self.m):
            if self.cost_rows[j]:
                ticks, cost = zip(*self.cost_rows[j])
                self.cost_rows[j] = []
                send(f"robots/{j}/cost", indexes=self._index(ticks), columns=_scalars(np.array(cost)))
            if self.plan_rows[j]:
                ticks, states = zip(*self.plan_rows[j])
                self.plan_rows[j] = []
                send(f"world/plans/{j}", indexes=self._index(ticks), columns=[_strips(np.stack(states))])
            if self.telemetry_rows[j]:
                rows, self.telemetry_rows[j] = np.array(self.telemetry_rows[j], dtype=float), []
                index = self._index(rows[:, 0])
                for i, name in enumerate(TELEMETRY_SERIES, start=1):
                    send(f"robots/{j}/{name}", indexes=index, columns=_scalars(rows[:, i]))
            if self.generation_rows[j]:
                self._send_generations(j)

    def _send_generations(self, j: int) -> None:
        """Robot j's best cost and spread after each generation, on the global generation index."""
        ticks, costs, spreads = zip(*self.generation_rows[j])
        self.generation_rows[j] = []
        g, lengths = self.generations, np.array([len(c) for c in costs])  # fewer than g: a stopped swarm
        start = np.cumsum(lengths) - lengths
        ticks = np.repeat(np.asarray(ticks, np.int64), lengths)
        within = np.arange(lengths.sum()) - np.repeat(start, lengths)  # generation l - 1 within its tick
        index = [rr.TimeColumn("generation", sequence=ticks * g + within),
                 rr.TimeColumn("sim_time", duration=(ticks + within / g) * self.dt)]
        self.rec.send_columns(f"swarm/{j}/best_cost", indexes=index, columns=_scalars(np.concatenate(costs)))
        self.rec.send_columns(f"swarm/{j}/spread", indexes=index, columns=_scalars(np.concatenate(spreads)))

    def _text(self, text: str, level, tick: int | None) -> None:
        if self.closed:
            return
        # Every entry gets a tick: an entry without one would be static and replace the last.
        self._set_time(self.last_tick if tick is None else tick)
        self.rec.log("log", rr.TextLog(text, level=level))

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

    def _set_pose(self, j: int, k: int, pose) -> None:
        history = self.pose_at[j]
        if k not in history:
            history[k] = np.array(pose, dtype=float)
            if len(history) > POSE_HISTORY:
                del history[min(history)]
        c = self.pending[j].pop(k, None)
        if c is not None:
            self._add_plan(c, history[k])
        if k < self.pose_tick[j]:
            return
        self.poses[j] = pose
        self.pose_tick[j] = k

    def _add_plan(self, c: Control, pose) -> None:
        """The predicted positions of the robot's plan, rolled out from its pose at that tick."""
        states = rollout(pose, c.plan, self.prediction_dt)
        self.plan_rows[c.robot].append((c.tick, states[:, :2]))

    def _push_trail(self, xy: np.ndarray) -> np.ndarray | None:
        """Append this tick's positions; a copy of the last `trail` of them, (n, M, 2), or None."""
        if self.trail_len == 0:
            return None
        if self.trail_n == len(self.trail):  # full: keep the newest trail_len - 1, then append
            keep = self.trail_len - 1
            self.trail[:keep] = self.trail[self.trail_n - keep:self.trail_n]
            self.trail_n = keep
        self.trail[self.trail_n] = xy
        self.trail_n += 1
        return self.trail[max(0, self.trail_n - self.trail_len):self.trail_n].copy()

    def _warn_fallbacks(self, k: int, fell_back: np.ndarray) -> None:
        """A warning when a robot starts, or stops, running on the plant's fallback input."""
        for j in np.flatnonzero(fell_back != self.fallback):
            self.warn(f"robot {j}: {'fallback input (no control in time)' if fell_back[j] else 'controls again'}"
                      f" at tick {k}", tick=k)
        self.fallback = fell_back
