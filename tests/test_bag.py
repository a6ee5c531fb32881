"""The ROS 2 bag of a run (viz/bag.py), read back with rosbags' reader and, separately, with
the mcap library and a CDR decoder of our own."""

from __future__ import annotations

import math
import signal
import struct
import subprocess
from collections import Counter, defaultdict
from pathlib import Path

import numpy as np
import pytest
from mcap.exceptions import EndOfFile, McapError
from mcap.reader import make_reader
from mcap.stream_reader import StreamReader
from mcap.records import Channel, Message
from rosbags.rosbag2 import Reader, ReaderError
from ruamel.yaml import YAML

import launch
from broker_free_sim import scenario
from broker_free_sim.messages import Control, State, TickRecord
from broker_free_sim.model import rollout
from broker_free_sim.runlog import safety_summary, summary, write_outputs
from runtime.inprocess import InProcessRun
from viz import bag as bagmod
from tests.support import EXACT, PYTHON, ROOT, launch_main, metrics, run_to_end
from viz.bag import TYPESTORE, attach_bag, export_run, reindex

SHORT = {"duration": 1.5, "swarm.particles": 10, "swarm.generations": 5, "robots.radius": 0.02,
         "plant.measurement_noise": [0.002, 0.002], "network.kill": ["1@0.4"], "network.restart": ["1@0.8"]}


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A short in-process run (measurement noise, a kill and a restart) with a bag written
    live from its bus, and its run folder; also keeps every message."""
    sc = scenario.load(None, SHORT)
    out = tmp_path_factory.mktemp("bagrun")
    run = InProcessRun(sc, stream_to=out / "metrics.csv")
    messages: list = []
    run.bus.subscribe("**", messages.append)
    writer = attach_bag(run.bus, sc, out / "live", run_id="test-run")
    result = None
    try:
        run.run()
        result = summary(run.log, "inprocess", 1.0, run.step_times, agent_events=run.failures.events,
                         safety=safety_summary(run.plant.safety, sc))
        write_outputs(out, run.log, result)
    finally:
        writer.close(result)
    return sc, out, messages, result


def rosbags_messages(path: Path) -> dict[str, list[tuple[int, object]]]:
    """Topic -> [(log time, decoded message)], with rosbags' reader."""
    out = defaultdict(list)
    with Reader(path) as r:
        for conn, ns, data in r.messages():
            out[conn.topic].append((ns, TYPESTORE.deserialize_cdr(data, conn.msgtype)))
    return out


def mcap_raw(path: Path) -> dict[str, list[tuple[int, bytes]]]:
    """Topic -> [(log time, CDR bytes)], with the mcap library (ROS 2 profile, CDR channels)."""
    out = defaultdict(list)
    with open(bagmod.mcap_file(path), "rb") as f:
        reader = make_reader(f)
        assert reader.get_header().profile == "ros2"
        for schema, channel, message in reader.iter_messages():
            assert (schema.encoding, channel.message_encoding) == ("ros2msg", "cdr")
            out[channel.topic].append((message.log_time, bytes(message.data)))
    return out


def cdr_pose_stamped(data: bytes) -> tuple[int, int, str, tuple]:
    """geometry_msgs/PoseStamped from little-endian CDR, by hand: stamp, frame id, 7 doubles."""
    assert data[:4] == b"\x00\x01\x00\x00"  # CDR little endian
    body = data[4:]
    sec, nanosec, n = struct.unpack_from("<iII", body, 0)
    frame = body[12:12 + n - 1].decode()
    at = 12 + n
    at += -at % 8  # doubles align to 8 in the body
    return sec, nanosec, frame, struct.unpack_from("<7d", body, at)


def cdr_twist(data: bytes) -> tuple:
    assert data[:4] == b"\x00\x01\x00\x00"
    return struct.unpack_from("<6d", data, 4)


def theta(q) -> float:
    return 2.0 * math.atan2(q.z, q.w)


def wrapped(a, b) -> float:
    return abs((a - b + math.pi) % (2 * math.pi) - math.pi)


def metadata(path: Path) -> dict:
    return YAML(typ="safe").load((path / "metadata.yaml").read_text())["rosbag2_bagfile_information"]


def test_every_pose_and_input_equals_metrics_csv_with_rosbags_reader(run):
    sc, out, _, _ = run
    cols = metrics(out)
    ticks = len(cols["tick"])
    assert ticks == sc.ticks
    topics = rosbags_messages(out / "live")
    stamps = [round(k * sc.dt * 1e9) for k in range(ticks)]
    assert [ns for ns, _ in topics["/clock"]] == stamps
    assert [c.clock.sec * 10**9 + c.clock.nanosec for _, c in topics["/clock"]] == stamps
    for j in range(sc.robots):
        poses, twists = topics[f"/robot_{j}/pose"], topics[f"/robot_{j}/cmd_vel"]
        assert [ns for ns, _ in poses] == stamps == [ns for ns, _ in twists]
        for k, ((_, p), (_, tw)) in enumerate(zip(poses, twists)):
            assert p.header.frame_id == "map"
            assert p.header.stamp.sec * 10**9 + p.header.stamp.nanosec == stamps[k]
            assert (p.pose.position.x, p.pose.position.y) == (cols[f"x_{j}"][k], cols[f"y_{j}"][k])  # exactly
            assert wrapped(theta(p.pose.orientation), cols[f"theta_{j}"][k]) < 1e-12  # through a quaternion
            assert (tw.linear.x, tw.angular.z) == (cols[f"v_{j}"][k], cols[f"omega_{j}"][k])
            assert (tw.linear.y, tw.linear.z, tw.angular.x, tw.angular.y) == (0.0, 0.0, 0.0, 0.0)
    for name in ("e_T", "e_F", "closed_loop_cost"):
        assert [m.data for _, m in topics[f"/metrics/{name}"]] == cols[name].tolist()
    tf = topics["/tf"][7][1].transforms
    assert [t.child_frame_id for t in tf] == [f"robot_{j}" for j in range(sc.robots)] + ["reference"]
    assert tf[2].transform.translation.x == cols["x_2"][7] and tf[2].header.frame_id == "map"


def test_the_mcap_library_reads_the_same_poses_and_inputs(run):
    sc, out, _, _ = run
    cols = metrics(out)
    raw = mcap_raw(out / "live")
    for j in range(sc.robots):
        poses = [(ns, cdr_pose_stamped(data)) for ns, data in raw[f"/robot_{j}/pose"]]
        assert len(poses) == sc.ticks
        for k, (ns, (sec, nanosec, frame, (x, y, z, qx, qy, qz, qw))) in enumerate(poses):
            assert ns == sec * 10**9 + nanosec == round(k * sc.dt * 1e9) and frame == "map"
            assert (x, y, z, qx, qy) == (cols[f"x_{j}"][k], cols[f"y_{j}"][k], 0.0, 0.0, 0.0)
            assert wrapped(2 * math.atan2(qz, qw), cols[f"theta_{j}"][k]) < 1e-12
        inputs = [cdr_twist(data) for _, data in raw[f"/robot_{j}/cmd_vel"]]
        assert [(t[0], t[5]) for t in inputs] == list(zip(cols[f"v_{j}"], cols[f"omega_{j}"]))


def test_metadata_counts_every_topic_right(run):
    sc, out, messages, result = run
    meta = metadata(out / "live")
    counts = {t["topic_metadata"]["name"]: t["message_count"] for t in meta["topics_with_message_count"]}
    types = {t["topic_metadata"]["name"]: t["topic_metadata"]["type"] for t in meta["topics_with_message_count"]}
    ticks = sc.ticks
    per_robot = {j: Counter(type(m).__name__ for m in messages if getattr(m, "robot", None) == j)
                 for j in range(sc.robots)}
    expected = {"/clock": ticks, "/reference": 1, "/reference/pose": ticks, "/tf": ticks, "/markers": ticks}
    for j in range(sc.robots):
        expected |= {f"/robot_{j}/pose": ticks, f"/robot_{j}/cmd_vel": ticks,
                     f"/robot_{j}/plan": per_robot[j]["Control"], f"/robot_{j}/cost": per_robot[j]["Control"],
                     f"/robot_{j}/measured_pose": per_robot[j]["State"]}
    records = [m for m in messages if type(m) is TickRecord]
    flags = np.vstack([np.zeros(sc.robots), [r.fallback for r in records]])
    fallback_changes = int(np.sum(np.diff(flags, axis=0) != 0))
    assert fallback_changes >= 2  # the killed robot fell back, and came back
    collisions = sum(len(r.collisions) for r in records)
    expected["/events"] = 1 + fallback_changes + collisions + len(result["agent_events"])
    expected |= {f"/metrics/{name}": ticks for name in ("e_T", "e_F", "closed_loop_cost")}
    expected["/metrics/prediction_error"] = sum(not np.all(np.isnan(r.prediction_error)) for r in records)
    expected["/metrics/min_separation"] = sum(not math.isnan(r.min_separation) for r in records)
    expected["/metrics/min_clearance"] = 0  # no obstacles
    assert per_robot[1]["Control"] < ticks  # killed for a while: fewer plans
    assert counts == expected
    assert meta["message_count"] == sum(expected.values())
    assert {name: len(v) for name, v in mcap_raw(out / "live").items()} == {k: v for k, v in expected.items() if v}
    assert types["/robot_0/plan"] == "nav_msgs/msg/Path" and types["/events"] == "rcl_interfaces/msg/Log"
    assert types["/markers"] == "visualization_msgs/msg/MarkerArray" and types["/tf"] == "tf2_msgs/msg/TFMessage"
    assert meta["storage_identifier"] == "mcap" and meta["starting_time"]["nanoseconds_since_epoch"] == 0
    assert all(t["topic_metadata"]["type_description_hash"].startswith("RIHS01_")
               for t in meta["topics_with_message_count"])


def test_plans_start_at_the_told_pose_and_measured_poses_are_what_the_agents_were_told(run):
    sc, out, messages, _ = run
    topics = rosbags_messages(out / "live")
    states = {(m.robot, m.tick): m for m in messages if type(m) is State}
    controls = [m for m in messages if type(m) is Control and m.robot == 2]
    plans = topics["/robot_2/plan"]
    assert len(plans) == len(controls)
    step = round(sc.mpc.prediction_dt * 1e9)
    for (ns, path), c in zip(plans, controls):
        expected = rollout(states[(2, c.tick)].pose, c.plan, sc.mpc.prediction_dt)
        assert ns == round(c.tick * sc.dt * 1e9) and len(path.poses) == sc.mpc.horizon
        got = np.array([[p.pose.position.x, p.pose.position.y, theta(p.pose.orientation)] for p in path.poses])
        assert np.array_equal(got[:, :2], expected[:, :2])
        assert np.allclose(np.cos(got[:, 2] - expected[:, 2]), 1.0)
        assert [p.header.stamp.sec * 10**9 + p.header.stamp.nanosec for p in path.poses] == [
            ns + i * step for i in range(sc.mpc.horizon)]
    cols = metrics(out)
    measured = topics["/robot_0/measured_pose"]
    told = [states[(0, k)].pose for k in range(sc.ticks)]
    assert [(m.pose.position.x, m.pose.position.y) for _, m in measured] == [(p[0], p[1]) for p in told]
    assert not np.array_equal([m.pose.position.x for _, m in measured], cols["x_0"])  # noise: not the truth
    assert [c.data for _, c in topics["/robot_2/cost"]] == [c.cost for c in controls]


def test_markers_show_bodies_headings_polygon_and_slots(run):
    sc, out, messages, _ = run
    records = {m.tick: m for m in messages if type(m) is TickRecord}
    (ns, markers), = [(ns, m) for ns, m in rosbags_messages(out / "live")["/markers"] if ns == round(9 * sc.dt * 1e9)]
    by = {(m.ns, m.id): m for m in markers.markers}
    assert set(by) == ({("bodies", j) for j in range(3)} | {("headings", j) for j in range(3)}
                       | {("formation", 0), ("slots", 0)})
    poses, ref = records[9].poses, records[9].reference
    body = by[("bodies", 1)]
    assert (body.pose.position.x, body.pose.position.y) == tuple(poses[1, :2])
    assert body.scale.x == pytest.approx(2 * sc.safety.radius)
    polygon = [(p.x, p.y) for p in by[("formation", 0)].points]
    assert polygon == [tuple(poses[i, :2]) for i in (0, 1, 2, 0)]
    slots = np.array([(p.x, p.y) for p in by[("slots", 0)].points])
    assert np.allclose(slots, ref[:2] + np.asarray(sc.offsets))
    texts = [m.msg for _, m in rosbags_messages(out / "live")["/events"]]
    assert texts[0].startswith("scenario paper_triangle: 3 robots")
    assert "robot 1 killed at t = 0.4 s" in texts and "robot 1 restarted at t = 0.8 s" in texts
    assert any(t.startswith("robot 1: fallback input") for t in texts)


def test_export_from_a_run_folder_gives_the_live_bag_topics_bit_for_bit(run, tmp_path):
    sc, out, _, _ = run
    a, b = export_run(out, tmp_path / "a"), export_run(out, tmp_path / "b")
    for name in ("metadata.yaml", "a.mcap"):  # deterministic: the same bytes twice (the name aside)
        twice = (b / name.replace("a.mcap", "b.mcap")).read_bytes().replace(b"b.mcap", b"a.mcap")
        assert (a / name).read_bytes() == twice
    live, exported = mcap_raw(out / "live"), mcap_raw(a)
    shared = ["/clock", "/reference/pose", "/tf", "/markers", *(f"/robot_{j}/{k}" for j in range(3)
                                                                 for k in ("pose", "cmd_vel")),
              *(f"/metrics/{n}" for n in ("e_T", "e_F", "closed_loop_cost", "prediction_error", "min_separation"))]
    for topic in shared:
        assert exported[topic] == live[topic], topic
    assert not any("/plan" in t or "measured" in t for t in exported)  # a run folder holds no plans
    texts = [m.msg for _, m in rosbags_messages(a)["/events"]]
    assert "robot 1 killed at t = 0.4 s" in texts and "robot 1 restarted at t = 0.8 s" in texts
    assert metadata(a)["custom_data"]["formation_mpc.source"] == "run folder"


CHILD = """
import os, signal, sys
import numpy as np
from broker_free_sim import scenario
from viz.bag import BagWriter
sc = scenario.load(None, {"duration": 3.0})
w = BagWriter(sc, sys.argv[1], "killed", live=False, flush_ticks=2)  # chunks smaller than a file buffer
for k in range(23):  # x = k names the tick; tick 22 is in the chunk still open
    poses = np.array(sc.initial_poses) + [k, 0.0, 0.0]
    w.add_tick(k, poses, np.zeros((3, 2)), sc.reference.poses(k * sc.dt), {"e_T": 0.0, "e_F": 0.0})
os.kill(os.getpid(), signal.SIGKILL)
"""


def pose_ticks(raw) -> list[int]:
    return [round(cdr_pose_stamped(data)[3][0]) for _, data in raw]


def test_a_killed_writer_leaves_a_bag_readable_up_to_its_last_chunk(tmp_path):
    bag = tmp_path / "killed"
    child = subprocess.run([PYTHON, "-c", CHILD, str(bag)], cwd=ROOT, capture_output=True, timeout=120)
    assert child.returncode == -signal.SIGKILL, child.stderr.decode()
    assert not (bag / "metadata.yaml").exists()
    with pytest.raises((ReaderError, FileNotFoundError)):  # no metadata.yaml: rosbags cannot open it as it is
        Reader(bag).open()
    with pytest.raises(McapError):  # no footer: the mcap library's indexed reader cannot either
        with open(bagmod.mcap_file(bag), "rb") as f:
            list(make_reader(f).iter_messages())
    raw = defaultdict(list)  # the mcap library's streaming reader: every record up to the cut
    with open(bagmod.mcap_file(bag), "rb") as f:
        channels = {}
        with pytest.raises(EndOfFile):
            for record in StreamReader(f).records:
                if isinstance(record, Channel):
                    channels[record.id] = record.topic
                elif isinstance(record, Message):
                    raw[channels[record.channel_id]].append((record.log_time, bytes(record.data)))
    assert pose_ticks(raw["/robot_0/pose"]) == list(range(22))
    counts = reindex(bag)
    assert counts["/robot_0/pose"] == counts["/clock"] == 22 and counts["/events"] == 1
    listed = metadata(bag)["topics_with_message_count"]
    assert {t["topic_metadata"]["name"]: t["message_count"] for t in listed} == counts
    topics = rosbags_messages(bag)
    assert [round(m.pose.position.x) for _, m in topics["/robot_0/pose"]] == list(range(22))
    assert pose_ticks(mcap_raw(bag)["/robot_0/pose"]) == list(range(22))


def test_a_bag_cut_short_is_reindexed_to_its_whole_chunks(run, tmp_path):
    """A file cut in the middle of its fourth chunk (a chunk every 2 ticks) keeps ticks 0-5."""
    sc, out, _, _ = run
    full = export_run(out, tmp_path / "full", flush_ticks=2)
    with open(bagmod.mcap_file(full), "rb") as f:
        chunks = sorted(make_reader(f).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
    assert len(chunks) > 4
    fourth = chunks[3]
    cut = tmp_path / "cut"
    cut.mkdir()
    data = bagmod.mcap_file(full).read_bytes()
    (cut / "cut.mcap").write_bytes(data[:fourth.chunk_start_offset + fourth.chunk_length // 2])
    counts = reindex(cut)
    assert counts["/robot_0/pose"] == counts["/clock"] == 6
    assert mcap_raw(cut)["/robot_0/pose"] == mcap_raw(full)["/robot_0/pose"][:6]
    assert metadata(cut)["message_count"] == sum(counts.values())
    assert [t["topic_metadata"]["name"] for t in metadata(cut)["topics_with_message_count"]] == [
        t["topic_metadata"]["name"] for t in metadata(full)["topics_with_message_count"]]  # every topic, in order


def test_bad_folders_exit_2_naming_the_problem(run, tmp_path, capsys):
    sc, out, _, _ = run

    def fails(argv, *words):
        with pytest.raises(SystemExit) as e:
            bagmod.main([str(a) for a in argv])
        err = capsys.readouterr().err
        assert e.value.code == 2 and all(w in err for w in words), err

    fails([tmp_path / "nowhere"], "nowhere", "no such folder")
    fails([tmp_path], "no metrics.csv")
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "scenario.json").write_text((out / "scenario.json").read_text())
    lines = (out / "metrics.csv").read_text().splitlines()
    header = lines[0].split(",")
    drop = header.index("theta_1")
    (broken / "metrics.csv").write_text("\n".join(",".join(c for i, c in enumerate(line.split(",")) if i != drop)
                                                  for line in lines) + "\n")
    fails([broken], "metrics.csv", "theta_1")
    fails([out, "--out", out / "live"], "live", "exists already")
    fails(["--info", out], "no metadata.yaml")
    fails(["--reindex", tmp_path], "no .mcap")
    (broken / "scenario.json").write_text('{"robots": {"count": -1}}')
    fails([broken], "scenario.json", "robots.count")


def test_launch_bag_flag_writes_a_bag_beside_the_run(tmp_path, capsys):
    out = tmp_path / "run"
    args = ["--inprocess", "--duration", "0.5", "--particles", "8", "--generations", "3", "--no-record",
            "--quiet", "--out", str(out)]
    assert launch.main(args + ["--bag"]) == 0
    meta = metadata(out / "bag")
    counts = {t["topic_metadata"]["name"]: t["message_count"] for t in meta["topics_with_message_count"]}
    assert counts["/robot_2/pose"] == counts["/clock"] == 5
    with pytest.raises(SystemExit) as e:  # the bag is there: refused before running, not overwritten
        launch.main(args + ["--bag"])
    assert e.value.code == 2 and "exists already" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        launch.main(["--role", "plant", "--run-id", "x", "--insecure", "--bag"])
    assert e.value.code == 2 and "--bag" in capsys.readouterr().err


def test_a_distributed_runs_logger_writes_the_live_bag_of_the_in_process_run(tmp_path):
    """--bag on a distributed run: the logger writes the bag as it hears the run (plans
    included), and its poses, inputs and plans are the in-process run's, byte for byte."""
    args = ["--duration", "0.5", "--particles", "8", "--generations", "3", *EXACT, "--quiet", "--bag"]
    code, _, err = run_to_end(*args, "--out", tmp_path / "d", timeout=180)
    assert code == 0, err
    code, err = launch_main(*args, "--inprocess", "--out", tmp_path / "i")
    assert code == 0, err
    d, i = mcap_raw(tmp_path / "d" / "bag"), mcap_raw(tmp_path / "i" / "bag")
    topics = [f"/robot_{j}/{what}" for j in range(3) for what in ("pose", "cmd_vel", "plan")]
    assert all(len(d[t]) == 5 for t in topics)
    assert {t: d[t] for t in topics} == {t: i[t] for t in topics}
