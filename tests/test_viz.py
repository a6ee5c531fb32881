"""The Rerun recording and the PNG figures of a run, read back with Rerun's own reader."""

from __future__ import annotations

import copy
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from rerun.chunk import RrdReader

from broker_free_sim import scenario
from broker_free_sim.model import rollout
from broker_free_sim.messages import Best, Control, TickRecord, State, Telemetry
from runtime.inprocess import InProcessRun, run_inprocess
from tests.support import ROOT, index_values, png_size, summary, temporal
from viz import plots
from viz.recorder import Recorder

SHORT = {"duration": 2.0, "swarm.particles": 20, "swarm.generations": 10}


def short_scenario():
    return scenario.load(None, SHORT)


def record(sc, k: int, poses, e_t: float = 0.0, e_f: float = 0.0) -> TickRecord:
    """A plant record of tick k with the given poses (inputs zero, no fallback)."""
    m = sc.robots
    links = sum(len(nb) for nb in sc.neighbours)
    return TickRecord(k, k * sc.dt, e_t, e_f, 0.0, np.zeros(links), np.nan, np.nan, np.nan, np.nan, np.nan,
                   np.zeros((0, 3), np.int64), np.zeros(m), np.zeros(3),
                   np.asarray(poses, float), np.zeros((m, 2)), np.zeros((m, 2)), np.zeros(m, np.int64))


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """One short in-process run fed to a Recorder over the bus; also keeps every message."""
    sc = short_scenario()
    path = tmp_path_factory.mktemp("rec") / "run.rrd"
    run = InProcessRun(sc)
    messages: list = []
    recorder = Recorder(sc, path, "test-run")
    try:
        run.bus.subscribe("**", recorder.log_message)
        run.bus.subscribe("**", messages.append)
        run.run()
    finally:
        recorder.close({"ticks": sc.ticks, "note": "closed by the fixture"})
    return sc, path, messages


def value_at(chunks, tick: int, column: str):
    """The value of a component column in the row logged at `tick`."""
    for ch in chunks:
        rb = ch.to_record_batch()
        ticks = rb.column("tick").to_pylist()
        if tick in ticks:
            return rb.column(column)[ticks.index(tick)].as_py()
    raise KeyError(tick)


def replay(sc, messages, path: Path, ticks: int, **kw) -> Recorder:
    """A Recorder fed the messages of the first `ticks` ticks (up to that tick's TickRecord)."""
    rec = Recorder(sc, path, "replay", **kw)
    for msg in messages:
        if msg.tick >= ticks:
            break
        rec.log_message(msg)
    return rec


def test_recording_holds_both_views_series_and_a_row_per_tick(recorded):
    sc, path, messages = recorded
    series = temporal(path)
    m, ticks = sc.robots, sc.ticks
    per_tick = (["metrics/e_T", "metrics/e_F", "metrics/log10_closed_loop_cost", "world/reference/point",
                 "world/formation/actual", "world/formation/desired", "frame/polygon"]
                + [f"metrics/slot_error/{j}" for j in range(m)]
                + [f"{view}/{kind}/{j}" for j in range(m) for view in ("world", "frame") for kind in ("robots", "plans")]
                + [f"robots/{j}/{name}" for j in range(m)
                   for name in ("log10_cost", "log10_spread", "compute_ms", "wait_ms", "rejected", "generations")]
                + [f"links/{i}-{j}/{c}" for j in range(m) for i in sc.neighbours[j]
                   for c in ("dropped", "overflow", "missed", "kbit_s")])
    for entity in per_tick:
        assert index_values(series["/" + entity], "tick") == list(range(ticks)), entity
    assert index_values(series["/metrics/e_F"], "sim_time") == [round(k * sc.dt * 1e9) for k in range(ticks)]
    g = sc.swarm.generations
    for j in range(m):
        assert index_values(series[f"/swarm/{j}/log10_spread"], "generation") == list(range(ticks * g))
        with_endpoints = [t.tick for t in messages if type(t) is Telemetry and t.robot == j and len(t.endpoints)]
        for view in ("world", "frame"):
            assert index_values(series.get(f"/{view}/swarm/{j}", []), "tick") == with_endpoints
    assert "log_time" not in {name for chunks in series.values() for ch in chunks for name in ch.timeline_names}
    (properties,) = [ch.to_record_batch() for ch in RrdReader(path).stream().to_chunks()
                     if ch.entity_path == "/__properties"]
    assert properties.column("RecordingInfo:name").to_pylist() == [[f"{sc.name} test-run"]]
    assert "RecordingInfo:start_time" not in properties.schema.names  # no wall clock
    (recording,) = RrdReader(path).recordings()
    assert (recording.application_id, recording.recording_id) == ("formation-mpc", "test-run")


def test_formation_frame_holds_positions_relative_to_the_reference(recorded):
    sc, path, messages = recorded
    series = temporal(path)
    records = {msg.tick: msg for msg in messages if type(msg) is TickRecord}
    k = 9
    ref = records[k].reference[:2]
    (origin,) = value_at(series["/frame/robots/1"], k, "Arrows2D:origins")
    assert np.allclose(origin, records[k].poses[1, :2] - ref, atol=1e-6)
    (polygon,) = value_at(series["/frame/polygon"], k, "LineStrips2D:strips")
    assert np.allclose(polygon, records[k].poses[[0, 1, 2, 0], :2] - ref, atol=1e-6)
    (trail,) = value_at(series["/frame/robots/1"], k, "LineStrips2D:strips")  # relative to the reference of its time
    assert np.allclose(trail, [records[t].poses[1, :2] - records[t].reference[:2] for t in range(k + 1)], atol=1e-6)
    control = next(msg for msg in messages if type(msg) is Control and msg.robot == 2 and msg.tick == k)
    horizon = sc.reference.poses(k * sc.dt + np.arange(sc.mpc.horizon) * sc.mpc.prediction_dt)[:, :2]
    (plan,) = value_at(series["/frame/plans/2"], k, "LineStrips2D:strips")
    assert np.allclose(plan, rollout(records[k].poses[2], control.plan, sc.mpc.prediction_dt)[:, :2] - horizon,
                       atol=1e-5)
    static = {ch.entity_path: ch for ch in RrdReader(path).stream().to_chunks() if ch.is_static}
    slots = static["/frame/slots"].to_record_batch().column("Points2D:positions").to_pylist()[0]
    assert np.allclose(slots, sc.offsets, atol=1e-6)


def test_world_rows_hold_trails_headings_and_rolled_out_plans(recorded):
    sc, path, messages = recorded
    series = temporal(path)
    poses = {msg.tick: msg.poses for msg in messages if type(msg) is TickRecord}
    k = 7
    (trail,) = value_at(series["/world/robots/2"], k, "LineStrips2D:strips")
    assert np.allclose(trail, [poses[t][2, :2] for t in range(k + 1)], atol=1e-6)  # float32 in the file
    (origin,), (vector,) = (value_at(series["/world/robots/2"], k, f"Arrows2D:{c}") for c in ("origins", "vectors"))
    assert np.allclose(origin, poses[k][2, :2], atol=1e-6)
    assert np.isclose(np.arctan2(vector[1], vector[0]), poses[k][2, 2], atol=1e-5)
    control = next(msg for msg in messages if type(msg) is Control and msg.robot == 1 and msg.tick == k)
    (plan,) = value_at(series["/world/plans/1"], k, "LineStrips2D:strips")
    assert np.allclose(plan, rollout(poses[k][1], control.plan, sc.mpc.prediction_dt)[:, :2], atol=1e-5)
    (polygon,) = value_at(series["/world/formation/actual"], k, "LineStrips2D:strips")
    assert np.allclose(polygon, poses[k][[0, 1, 2, 0], :2], atol=1e-6)


def test_trail_keeps_the_last_trail_positions(tmp_path):
    raw = copy.deepcopy(short_scenario().source)
    raw["recording"] = {"trail": 3, "particles_every": 0}
    sc = scenario.from_dict(raw)
    rec = Recorder(sc, tmp_path / "trail.rrd", "trail", flush_ticks=4)
    for k in range(11):  # x = k: the trail's x values name the ticks it holds
        poses = np.array(sc.initial_poses) + [k, 0.0, 0.0]
        rec.log_message(record(sc, k, poses))
    rec.close()
    robot = temporal(tmp_path / "trail.rrd")["/world/robots/0"]
    for k, held in ((0, [0]), (1, [0, 1]), (2, [0, 1, 2]), (5, [3, 4, 5]), (10, [8, 9, 10])):
        (trail,) = value_at(robot, k, "LineStrips2D:strips")
        assert np.allclose(np.array(trail)[:, 0], held), k


def test_plan_waits_for_its_pose_when_the_control_comes_first(tmp_path):
    """Over Zenoh a control can overtake its tick's state: the plan is rolled out from the right pose."""
    sc = short_scenario()
    rec = Recorder(sc, tmp_path / "order.rrd", "order")
    plan = np.concatenate([np.full(9, 1.0), np.zeros(9)])  # 1 m/s straight ahead
    pose = np.array([2.0, 3.0, 0.0])
    rec.log_message(Control(0, 4, 1.0, 0.0, plan, 0.5, np.zeros((2, 10, 2))))
    rec.log_message(State(0, 4, 0.4, pose))
    rec.log_message(State(1, 5, 0.5, pose))
    rec.log_message(Control(1, 4, 1.0, 0.0, plan, 0.5, np.zeros((2, 10, 2))))  # older than the pose held: no plan to draw
    rec.close()
    series = temporal(tmp_path / "order.rrd")
    (strip,) = value_at(series["/world/plans/0"], 4, "LineStrips2D:strips")
    assert np.allclose(np.array(strip)[[0, -1]], [[2.0, 3.0], [2.0 + 9 * sc.mpc.prediction_dt, 3.0]], atol=1e-5)
    assert "/world/plans/1" not in series and index_values(series["/robots/1/log10_cost"], "tick") == [4]


def test_recording_logs_only_final_bests(recorded):
    """Each robot's warm start and final best of every tick reach the recorder (its rounds
    between stay with its team), and none of them becomes a row of its own."""
    sc, path, messages = recorded
    bests = [msg for msg in messages if type(msg) is Best]
    assert len(bests) == 2 * sc.ticks * sc.robots and sum(b.final for b in bests) == sc.ticks * sc.robots
    for entity, chunks in temporal(path).items():
        if not entity.startswith(("/swarm/", "/log")):  # per generation and text: checked elsewhere
            assert sum(ch.num_rows for ch in chunks) <= sc.ticks, entity


def test_recording_has_static_reference_text_log_and_blueprint(recorded):
    sc, path, _ = recorded
    reader = RrdReader(path)
    static = {ch.entity_path: ch for ch in reader.stream().to_chunks() if ch.is_static}
    strips = static["/world/reference/path"].to_record_batch().column("LineStrips2D:strips").to_pylist()
    start = sc.reference.poses(0.0)[:2]
    assert np.allclose(strips[0][0][0], start, atol=1e-6) and len(strips[0][0]) > sc.ticks
    texts = [t for ch in temporal(path)["/log"] for t in ch.to_record_batch().column("TextLog:text").to_pylist()]
    texts = [t[0] for t in texts]
    assert any(t.startswith(f"scenario {sc.name}: 3 robots, cpso, swarm 20 particles") for t in texts)
    assert any(t.startswith("summary") and "closed by the fixture" in t for t in texts)

    views = final_views(path)
    assert "formation (frame of the reference point)" in views and "world" in views and "log" in views
    frame, world = views["formation (frame of the reference point)"], views["world"]
    assert (frame["ViewBlueprint:class_identifier"], frame["ViewBlueprint:space_origin"]) == (["2D"], ["frame"])
    half = frame["VisualBounds2D:range"][0]["x_range"][1]
    assert 1.5 * np.linalg.norm(sc.offsets, axis=1).max() < half < 1.0  # the formation fills the view
    x_range = world["VisualBounds2D:range"][0]["x_range"]
    path_x = sc.reference.poses(np.linspace(0, sc.duration, 50))[:, 0]
    assert x_range[0] < path_x.min() and path_x.max() < x_range[1]
    errors = views["errors [m]"]["ScalarAxis:range"][0]  # fitted at close to the data after the first second
    tail = [msg for msg in _messages_after(recorded, 1.0)]
    assert errors[1] == pytest.approx(1.15 * max(max(m.e_T, m.e_F) for m in tail))
    assert not any(name.endswith("(cumulative, per link)") for name in views)  # a clean run: no messages view
    assert sum(v["ViewBlueprint:class_identifier"] == ["TimeSeries"] for v in views.values()) >= 8
    panels = blueprint_properties(path)
    assert panels["/selection_panel"]["PanelBlueprint:state"] == [2] == panels["/blueprint_panel"]["PanelBlueprint:state"]
    assert panels["/time_panel"]["TimePanelBlueprint:play_state"] == [3]  # following: opens on the final state


def _messages_after(recorded, t):
    return [msg for msg in recorded[2] if type(msg) is TickRecord and msg.t >= t]


def blueprint_properties(path: Path) -> dict:
    """The layout's entities and their latest components. A closed file holds exactly one
    layout: with two, a compacted file may open on either in the viewer."""
    reader = RrdReader(path)
    stores = reader.blueprints()
    assert len(stores) == 1, stores
    props = {}
    for ch in reader.stream(store=stores[0]).to_chunks():
        rb = ch.to_record_batch()
        props.setdefault(ch.entity_path, {}).update(
            {f.name: rb.column(f.name)[rb.num_rows - 1].as_py() for f in rb.schema if ":" in f.name})
    return props


def final_views(path: Path) -> dict:
    """The final layout's views by name, each with its own and its sub-entities' components."""
    props = blueprint_properties(path)
    views = {}
    for entity, p in props.items():
        if entity.startswith("/view/") and entity.count("/") == 2:
            views[p["ViewBlueprint:display_name"][0]] = {k: v for sub, q in props.items()
                                                        if sub == entity or sub.startswith(entity + "/")
                                                        for k, v in q.items()}
    return views


def test_recording_closed_half_way_holds_ten_ticks(recorded, tmp_path):
    sc, _, messages = recorded
    path = tmp_path / "half.rrd"
    rec = replay(sc, messages, path, ticks=10, flush_ticks=4)
    rec.warn("robot 1: late particles", tick=3)
    rec.close()
    rec.close()  # idempotent
    rec.log_message(messages[-1])  # late messages after close are ignored
    assert len(RrdReader(path).store()) > 0  # store() needs the footer that close() writes
    series = temporal(path)
    assert index_values(series["/metrics/e_F"], "tick") == list(range(10))
    assert index_values(series["/world/robots/2"], "tick") == list(range(10))
    assert index_values(series["/frame/robots/2"], "tick") == list(range(10))
    assert RrdReader(path).blueprints()
    entries = [(text[0], level[0], tick) for ch in series["/log"] for text, level, tick in zip(
        *(ch.to_record_batch().column(c).to_pylist() for c in ("TextLog:text", "TextLog:level", "tick")))]
    assert ("robot 1: late particles", "WARN", 3) in entries


@pytest.mark.filterwarnings("ignore:RRD file has no footer")
def test_flushed_recording_is_readable_before_close(recorded, tmp_path):
    """Series are sent every flush_ticks ticks; what was flushed is in the file, the rest not yet."""
    sc, _, messages = recorded
    path = tmp_path / "open.rrd"
    rec = replay(sc, messages, path, ticks=17, flush_ticks=5)
    try:
        series = temporal(path)  # the file has no footer yet
        assert index_values(series["/metrics/e_F"], "tick") == list(range(15))
        assert index_values(series["/robots/1/log10_cost"], "tick") == list(range(15))
    finally:
        rec.close()
    assert index_values(temporal(path)["/metrics/e_F"], "tick") == list(range(17))


CHILD = """
import os, signal, sys
from pathlib import Path
import numpy as np
from broker_free_sim import scenario
from tests.test_viz import record
from viz.recorder import Recorder
sc = scenario.load(None, {"duration": 2.0})
rec = Recorder(sc, Path(sys.argv[1]), "killed", flush_ticks=5)
for k in range(12):  # flushes after ticks 4 and 9
    rec.log_message(record(sc, k, sc.initial_poses, 0.01 * k, 0.02 * k))
os.kill(os.getpid(), signal.SIGKILL)  # no close, no atexit, no time for background writers
"""


@pytest.mark.filterwarnings("ignore:RRD file has no footer")
def test_killed_recorder_leaves_a_readable_file(tmp_path):
    path = tmp_path / "killed.rrd"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    child = subprocess.run([sys.executable, "-c", CHILD, str(path)], cwd=ROOT, env=env, timeout=60,
                           capture_output=True, text=True)
    assert child.returncode == -signal.SIGKILL, child.stderr
    series = temporal(path)
    assert index_values(series["/metrics/e_T"], "tick") == list(range(10))  # flushed; ticks 10, 11 were not


def test_recorder_rejects_what_is_not_a_run_message(tmp_path):
    rec = Recorder(short_scenario(), tmp_path / "x.rrd", "x")
    try:
        with pytest.raises(TypeError, match="not a run message"):
            rec.log_message({"tick": 0})
    finally:
        rec.close()


# ---------------------------------------------------------------- plots


def test_plots_draw_the_runs_paths_and_errors(tmp_path):
    sc = short_scenario()
    run_inprocess(sc, tmp_path, quiet=True, plots=False)
    cols = plots.load_metrics(tmp_path / "metrics.csv")
    traj = plots.trajectories_figure(sc, cols).axes[0]
    paths = [line.get_xydata() for line in traj.lines if line.get_linestyle() == "-" and len(line.get_xydata()) == 20]
    for j in range(sc.robots):  # each robot's path, tick by tick
        assert any(np.array_equal(p, np.column_stack([cols[f"x_{j}"], cols[f"y_{j}"]])) for p in paths), j
    top, bottom = plots.errors_figure(sc, cols).axes
    np.testing.assert_array_equal(top.lines[0].get_xydata(), np.column_stack([cols["t"], cols["e_T"]]))
    np.testing.assert_array_equal(bottom.lines[0].get_xydata(), np.column_stack([cols["t"], cols["e_F"]]))
    for p in plots.make_plots(tmp_path):
        assert png_size(p) == (1200, 800)


def test_plots_cli_remakes_figures_and_exits_2_on_a_bad_folder(tmp_path, capsys):
    with pytest.raises(SystemExit) as missing:
        plots.main([str(tmp_path / "nowhere")])
    assert missing.value.code == 2 and "no such folder" in capsys.readouterr().err
    with pytest.raises(SystemExit) as empty:
        plots.main([str(tmp_path)])
    assert empty.value.code == 2 and "no metrics.csv" in capsys.readouterr().err
    run_inprocess(scenario.load(None, {"duration": 0.5, "swarm.particles": 10, "swarm.generations": 3}), tmp_path, quiet=True)
    pngs = [tmp_path / "trajectories.png", tmp_path / "errors.png"]
    for p in pngs:
        p.unlink(missing_ok=True)
    assert plots.main([str(tmp_path)]) == 0
    assert all(png_size(p) == (1200, 800) for p in pngs)
    assert capsys.readouterr().out.split() == [str(p) for p in pngs]


def test_a_lossy_run_shows_the_counters_that_moved(tmp_path):
    sc = scenario.load(None, {**SHORT, "network.faults.drop": 0.3})
    run_inprocess(sc, tmp_path, quiet=True, record=tmp_path / "run.rrd", plots=False)
    views = final_views(tmp_path / "run.rrd")
    assert "dropped (cumulative, per link)" in views and "missed (cumulative, per link)" in views
    assert "overflow (cumulative, per link)" not in views  # no queue: nothing overflowed
    dropped = temporal(tmp_path / "run.rrd")["/links/1-0/dropped"]
    saved = summary(tmp_path)
    last = max(index_values(dropped, "tick"))
    assert value_at(dropped, last, "Scalars:scalars") == [saved["messages"]["links"]["1->0"]["dropped"]]


def test_compare_draws_each_runs_errors_and_refuses_bad_input(tmp_path, capsys):
    a, b = tmp_path / "a", tmp_path / "b"
    run_inprocess(short_scenario(), a, quiet=True, plots=False)
    run_inprocess(scenario.load(None, {**SHORT, "network.faults.drop": 1.0}), b, quiet=True, plots=False)
    runs = [("a", plots.load_metrics(a / "metrics.csv")), ("b", plots.load_metrics(b / "metrics.csv"))]
    top, bottom = plots.compare_figure(runs).axes
    for ax, name in ((top, "e_T"), (bottom, "e_F")):
        assert ax.get_yscale() == "log" and [line.get_label() for line in ax.lines] == ["a", "b"]
        for line, (_, cols) in zip(ax.lines, runs):
            drawn = np.where(cols[name] > 0, cols[name], np.nan)  # zeros have no log: left out
            np.testing.assert_array_equal(line.get_xydata(), np.column_stack([cols["t"], drawn]))
    out = tmp_path / "cmp.png"
    assert plots.main(["--compare", str(out), str(a), str(b), "--labels", "clean", "cut"]) == 0
    assert png_size(out) == (1200, 800) and capsys.readouterr().out.split() == [str(out)]
    for argv, reason in ((["--compare", str(out), str(a), "--labels", "x", "y"], "2 labels for 1 runs"),
                         ([str(a), str(b)], "go with --compare"),
                         (["--compare", str(out), str(a), str(tmp_path)], "no metrics.csv")):
        with pytest.raises(SystemExit) as e:
            plots.main(argv)
        assert e.value.code == 2 and reason in capsys.readouterr().err, argv


def test_a_recording_with_bodies_obstacles_and_disturbances_shows_them(tmp_path):
    """corridor's walls and bodies, a collision logged as a warning (no avoidance), the
    safety view; with measurement noise and an input delay the told poses beside the true
    ones and the inputs applied beside those commanded."""
    sc = scenario.load("corridor", {"duration": 2.0, "swarm.particles": 10, "swarm.generations": 5,
                                    "robots.initial": "poses", "robots.initial_poses": [[2.0, 0.3, 0.0], [1.0, 0.0, 0.0],
                                                                                        [1.0, -0.3, 0.0]],
                                    "safety.avoid": False, "plant.measurement_noise": [0.01, 0.0],
                                    "plant.input_delay": 1})
    run_inprocess(sc, tmp_path, quiet=True, record=tmp_path / "run.rrd", plots=False)
    series = temporal(tmp_path / "run.rrd")
    for entity in ("/metrics/min_separation", "/metrics/min_clearance", "/metrics/safety_distance", "/world/measured/0",
                   "/robots/1/v_applied", "/robots/1/v_commanded", "/frame/obstacles/segments"):
        assert entity in series, entity
    views = final_views(tmp_path / "run.rrd")
    assert "safety [m]" in views and "inputs applied and commanded" in views
    texts = [str(v) for ch in series["/log"] for v in ch.to_record_batch().column("TextLog:text").to_pylist()]
    assert any("collision at tick 0: robot 0 and obstacle" in t for t in texts)  # robot 0 starts in the wall


def test_a_large_team_is_recorded_in_few_entities_and_keeps_every_robots_pose(tmp_path):
    """Past viz.layout.PER_ROBOT_MAX robots one entity per kind holds the whole team (instance j is robot j):
    the per-robot layout gave 679 entities for these 24 robots, and the viewer slows down with hundreds."""
    sc = scenario.load(None, {"duration": 0.6, "swarm.particles": 10, "swarm.generations": 4, "robots.count": 24,
                              "graph.kind": "ring", "formation.pattern": "polygon"})
    path = tmp_path / "team.rrd"
    run, messages = InProcessRun(sc), []
    recorder = Recorder(sc, path, "team")
    try:
        run.bus.subscribe("**", recorder.log_message)
        run.bus.subscribe("**", messages.append)
        run.run()
    finally:
        recorder.close()
    assert len({ch.entity_path for ch in RrdReader(path).stream().to_chunks()}) <= 64
    series = temporal(path)
    records = {msg.tick: msg for msg in messages if type(msg) is TickRecord}
    assert index_values(series["/world/robots"], "tick") == list(range(sc.ticks))
    k = 4
    ref = records[k].reference[:2]
    for entity, origin in (("/world/robots", 0.0), ("/frame/robots", ref)):
        positions = value_at(series[entity], k, "Points2D:positions")
        assert np.allclose(positions, records[k].poses[:, :2] - origin, atol=1e-6), entity  # all 24, robot j at j
    plans = value_at(series["/frame/plans"], k, "LineStrips2D:strips")
    control = next(msg for msg in messages if type(msg) is Control and msg.robot == 17 and msg.tick == k)
    horizon = sc.reference.poses(k * sc.dt + np.arange(sc.mpc.horizon) * sc.mpc.prediction_dt)[:, :2]
    assert len(plans) == sc.robots
    assert np.allclose(plans[17], rollout(records[k].poses[17], control.plan, sc.mpc.prediction_dt)[:, :2] - horizon,
                       atol=1e-5)
    # per-robot series as the team's min, median and max, every tick
    costs = [np.log10(msg.cost) for msg in messages if type(msg) is Control and msg.tick == k]
    assert len(costs) == sc.robots
    for entity, values in (("/robots/log10_cost", costs), ("/metrics/slot_error", records[k].slot_error)):
        assert index_values(series[entity], "tick") == list(range(sc.ticks)), entity
        assert np.allclose(value_at(series[entity], k, "Scalars:scalars"),
                           [np.min(values), np.median(values), np.max(values)]), entity
    static = {ch.entity_path: ch.to_record_batch() for ch in RrdReader(path).stream().to_chunks() if ch.is_static}
    labels = static["/frame/robots/labels"].column("Points2D:labels").to_pylist()[0]
    assert 6 <= len(labels) <= 12 and labels[:2] == ["robot 0", "robot 2"]  # every other robot of 24
    assert len(value_at(series["/frame/robots/labels"], k, "Points2D:positions")) == len(labels)
    views = final_views(path)
    assert views["log10 cost (min, median, max)"]["ViewContents:query"] == ["robots/log10_cost"]
    assert views["link load [kbit/s] in per robot (min, median, max)"]["ViewContents:query"] == ["links/kbit_s"]


@pytest.mark.filterwarnings("ignore:RRD file has no footer")
def test_a_large_teams_tick_is_recorded_when_a_robot_stops_reporting(tmp_path):
    """A tick's team values wait for every robot; one that never reports (dead) holds them back
    at most a flush window, and the others' values are the team's."""
    sc = scenario.load(None, {"duration": 1.2, "robots.count": 12, "graph.kind": "ring",
                              "formation.pattern": "polygon"})
    rec = Recorder(sc, tmp_path / "dead.rrd", "dead", flush_ticks=3)
    costs = {}
    for k in range(sc.ticks):
        for j in range(sc.robots):
            if j != 5:  # robot 5 is dead: no control, no telemetry
                costs[k, j] = 0.1 * (k + 1) * (j + 1)
                rec.log_message(Control(j, k, 0.0, 0.0, np.zeros(2 * sc.mpc.horizon - 2), costs[k, j],
                                        np.zeros((2, 10, 2))))
        rec.log_message(record(sc, k, sc.initial_poses))
    rec.flush()
    flushed = index_values(temporal(tmp_path / "dead.rrd")["/robots/log10_cost"], "tick")
    assert flushed and flushed == list(range(len(flushed))) and len(flushed) < sc.ticks
    rec.close()
    chunks = temporal(tmp_path / "dead.rrd")["/robots/log10_cost"]
    assert index_values(chunks, "tick") == list(range(sc.ticks))
    alive = np.log10([costs[7, j] for j in range(sc.robots) if j != 5])
    assert np.allclose(value_at(chunks, 7, "Scalars:scalars"), [alive.min(), np.median(alive), alive.max()])


def _rss_mb() -> float:
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith("VmRSS:")) / 1024


def test_the_recorders_memory_does_not_grow_with_the_ticks_and_the_file_gets_its_footer_at_close(tmp_path):
    """Rerun's file sink keeps every chunk's footer entry in memory when it writes the footer
    itself (about 22 kB a tick here, flushing every tick: 6.7 MB over these 300 ticks); the
    recorder streams without it and the compaction at close writes it."""
    from rerun_bindings import check_for_rrd_footer
    sc = scenario.load(None, {"duration": 35.0})
    path = tmp_path / "long.rrd"
    rec = Recorder(sc, path, "long", flush_ticks=1)
    try:
        for k in range(50):
            rec.log_message(record(sc, k, sc.initial_poses, 0.01, 0.02))
        rec.flush()
        before = _rss_mb()
        for k in range(50, 350):
            rec.log_message(record(sc, k, sc.initial_poses, 0.01, 0.02))
        rec.flush()
        grown = _rss_mb() - before
    finally:
        rec.close()
    assert grown < 3.0, f"the recorder's resident memory grew by {grown:.1f} MB over 300 ticks"
    assert check_for_rrd_footer(path)
    assert index_values(temporal(path)["/metrics/e_T"], "tick") == list(range(350))


def test_a_recorder_stopped_while_it_compacts_leaves_the_file_whole_and_nothing_beside_it(tmp_path, monkeypatch):
    """Ctrl-C or SIGTERM while the optimizer runs: subprocess.run stops it, the partial
    output is removed and the recording stays as written, every tick in it (without the
    footer only the optimizer writes). The logger's optimizer also dies with the logger
    (its parent-death signal, runtime/logger_process.py), and the launcher lets a logger
    finish compacting after a completed run (runtime/launcher.py)."""
    import viz.recorder as recorder_mod
    sc = short_scenario()
    path = tmp_path / "stopped.rrd"
    rec = Recorder(sc, path, "stopped", flush_ticks=5)
    for k in range(12):
        rec.log_message(record(sc, k, sc.initial_poses, 0.01 * k, 0.02 * k))

    def interrupted(argv, **kw):
        Path(argv[-1]).write_bytes(b"partial")  # the optimizer's output, cut short
        raise KeyboardInterrupt  # as a Shutdown from SIGTERM would, in the logger
    monkeypatch.setattr(recorder_mod.subprocess, "run", interrupted)
    with pytest.raises(KeyboardInterrupt):
        rec.close()
    monkeypatch.undo()
    assert not path.with_name("stopped.rrd.compacting").exists()
    assert index_values(temporal(path)["/metrics/e_T"], "tick") == list(range(12))