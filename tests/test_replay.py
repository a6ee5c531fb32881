"""Wall-clock runs got back: every distributed run writes a trace (runtime/trace.py), and
`launch.py --replay RUN_DIR` reruns it in-process with a byte-identical metrics.csv
(runtime/replay.py); a trace that does not fit, or one cut short, is said so.

The real runs here are async and realtime: what they do depends on the machine's timing,
which is exactly what the trace captures; the assertion is equality with that run, so no
timing enters it."""

from __future__ import annotations

import json
import shutil

import pyarrow as pa
import pyarrow.ipc as ipc
import pytest

from runtime import trace as trace_mod
from tests.support import EXACT, SMALL, distributed, inprocess, launch_main, summary

FAULTS = ["--delay", "2", "--drop", "0.2"]


def real_run(tmp_path, name, *args, timeout=120):
    """A distributed run that ended with status 0: its folder."""
    distributed(tmp_path, name, *args, timeout=timeout)
    return tmp_path / name


def replay(run_dir, out, *extra):
    """launch.py --replay, in this process (the replay is in-process): (status, stderr)."""
    return launch_main("--replay", run_dir, "--out", out, "--quiet", "--no-record", *extra)


def assert_replays(tmp_path, run_dir):
    code, err = replay(run_dir, tmp_path / "replayed")
    assert code == 0, err
    assert (tmp_path / "replayed" / "metrics.csv").read_bytes() == (run_dir / "metrics.csv").read_bytes()
    s = summary(tmp_path / "replayed")
    assert s["runtime"] == "replay" and s["replay"]["identical"] is True and s["replay"]["complete"] is True
    return s


@pytest.fixture(scope="module")
def traced(tmp_path_factory):
    """One async run with drops and delay: replayed as it is, and tampered with in copies."""
    tmp = tmp_path_factory.mktemp("traced")
    return real_run(tmp, "run", "--mode", "async", "--duration", "2", *SMALL, *FAULTS)


def test_an_async_run_with_drops_and_delay_replays_bit_for_bit(traced, tmp_path):
    t = trace_mod.read(traced)
    assert t.complete and t.plant.rows == 20 and sorted(t.lives) == [0, 1, 2]
    assert assert_replays(tmp_path, traced)["ticks"] == 20


def test_a_realtime_run_with_a_kill_and_a_restart_replays_bit_for_bit(tmp_path):
    out = real_run(tmp_path, "rt", "--mode", "realtime", "--duration", "4", *SMALL, *FAULTS,
                   "--kill", "1@1", "--restart", "1@2")
    t = trace_mod.read(out)
    assert len(t.lives[1]) == 2  # the killed life and the restarted one, each its own stream
    killed, restarted = t.lives[1]
    assert killed.columns["tick"].max() < 10 <= restarted.columns["tick"].min()  # killed at tick 10, no tick after
    fell_back = (t.plant.columns["applied"][:, 1] == -1)
    assert fell_back[10:20].any()  # robot 1 was gone for a while: the plant followed its fallback
    assert_replays(tmp_path, out)


def test_dmpc_in_async_replays_bit_for_bit(tmp_path):
    out = real_run(tmp_path, "dmpc", "--controller", "dmpc", "--mode", "async", "--duration", "1.5", *FAULTS)
    assert_replays(tmp_path, out)


def copy_of(run_dir, tmp_path):
    dst = tmp_path / "copy"
    shutil.copytree(run_dir, dst, ignore=shutil.ignore_patterns("replay"))
    return dst


def rewrite(path, column, row, change):
    """The stream at `path` with one value changed, change(old) (its schema and metadata kept)."""
    with open(path, "rb") as f:
        table = ipc.open_stream(f).read_all()
    values = table.column(column).to_pylist()
    values[row] = change(values[row])
    table = table.set_column(table.schema.get_field_index(column), table.schema.field(column),
                             pa.array(values, table.schema.field(column).type))
    with open(path, "wb") as f, ipc.new_stream(f, table.schema) as w:
        w.write_table(table)


def test_a_trace_for_another_scenario_is_refused_naming_it(traced, tmp_path):
    run = copy_of(traced, tmp_path)
    sc = json.loads((run / "scenario.json").read_text())
    sc["seed"] = 7
    (run / "scenario.json").write_text(json.dumps(sc))
    code, err = replay(run, tmp_path / "r")
    assert code == 2
    assert "plant.arrows" in err and "another scenario" in err


def test_a_record_that_does_not_fit_is_an_error_naming_it(traced, tmp_path):
    run = copy_of(traced, tmp_path)
    stream = run / "trace" / "agent-2-0.arrows"
    columns = trace_mod.read_stream(stream).columns
    row = next(i for i in range(len(columns["tick"])) if columns["tick"][i] < 5 and (columns["from_tick"][i] >= 0).any())
    tick = columns["tick"][row]
    rewrite(stream, "from_tick", row, lambda old: [9 if t >= 0 else t for t in old])  # a best of tick 9: not yet
    code, err = replay(run, tmp_path / "r")
    assert code == 2
    assert f"agent-2-0.arrows row {row} (tick {tick}," in err and "(9," in err and "not published" in err

    rewrite(stream, "from_round", row, lambda old: [999] * len(old))  # no such round
    code, err = replay(run, tmp_path / "r2")
    assert code == 2 and f"agent-2-0.arrows row {row}" in err and "from_round outside" in err


def test_a_best_the_replay_does_not_reproduce_stops_it_naming_robot_tick_and_round(traced, tmp_path):
    run = copy_of(traced, tmp_path)
    rewrite(run / "trace" / "agent-1-0.arrows", "best", 3, lambda old: old + 1)
    code, err = replay(run, tmp_path / "r")
    assert code == 1
    assert "robot 1, tick 0, round 3" in err and "differs" in err


def test_a_trace_cut_short_replays_its_complete_ticks_and_says_so(traced, tmp_path):
    run = copy_of(traced, tmp_path)
    plant = run / "trace" / "plant.arrows"
    whole = trace_mod.read_stream(plant).rows
    data = plant.read_bytes()
    plant.write_bytes(data[:len(data) * 2 // 3])  # a run killed mid-write
    cut = trace_mod.read_stream(plant)
    assert not cut.complete and 0 < cut.rows < whole
    code, err = replay(run, tmp_path / "r")
    assert code == 0, err
    s = summary(tmp_path / "r")
    assert s["replay"]["complete"] is False and s["replay"]["ticks"] == cut.rows
    assert s["replay"]["identical"] is True  # the real run's first rows, byte for byte
    real_rows = (run / "metrics.csv").read_text().splitlines()
    assert (tmp_path / "r" / "metrics.csv").read_text().splitlines() == real_rows[:cut.rows + 1]


def test_replay_refuses_scenario_flags(traced, tmp_path):
    code, err = replay(traced, tmp_path / "r", "--drop", "0.5")
    assert code == 2 and "--drop" in err


def test_a_run_folder_without_a_trace_is_an_error(tmp_path):
    code, err = launch_main("--replay", tmp_path, "--quiet")
    assert code == 2 and "scenario.json" in err


# ---------------------------------------------------------------- the same network under another run


def test_a_recorded_network_gives_equal_runs_in_both_runtimes_and_its_ages(traced, tmp_path):
    """--link-trace: a sync run under the recorded run's per-link staleness. Equal in both
    runtimes; with the same controller its plans are exactly as old, in ticks, as the
    recorded run's were; and it is not the run without the recorded network."""
    from runtime.trace_stats import link_series
    args = ["--duration", "2", *SMALL, "--link-trace", traced]  # as long as the recorded run
    csv = inprocess(tmp_path, "i", *args)
    assert distributed(tmp_path, "d", *args, *EXACT) == csv
    assert csv != inprocess(tmp_path, "plain", "--duration", "2", *SMALL)
    recorded = link_series(trace_mod.read(traced), 20)
    replayed = link_series(trace_mod.read(tmp_path / "d"), 20)
    for link, rec in recorded.items():
        new = replayed[link]
        assert (new["at"] == rec["at"]).all() and (new["held"] == rec["held"]).all()
        ahead = rec["age_rounds"] < 0  # async: the neighbour was ahead; sync takes its newest, age 0
        assert (new["age_rounds"][~ahead] == rec["age_rounds"][~ahead]).all(), link
        assert (new["age_rounds"][ahead] == 0).all()


def test_a_recorded_network_that_lacks_a_link_or_a_sync_mode_is_refused(traced, tmp_path):
    code, err = launch_main("scenarios/ring5.toml", "--inprocess", "--duration", "1", "--link-trace", traced,
                            "--quiet", "--no-record", "--out", tmp_path / "ring")
    assert code == 2 and "not in the recorded run" in err
    code, err = launch_main("--mode", "async", "--duration", "1", "--link-trace", traced, "--quiet", "--no-record",
                            "--out", tmp_path / "async")
    assert code == 2 and "network.link_trace" in err and "sync" in err
    code, err = launch_main("--inprocess", "--duration", "1", "--link-trace", tmp_path, "--quiet", "--no-record",
                            "--out", tmp_path / "none")
    assert code == 2 and "network.link_trace" in err and "trace/plant.arrows" in err
