"""External traces driving the link model: a Mahimahi capacity trace (--bandwidth-trace) and a
per-link schedule of delay and loss (--link-schedule): the readers, the link's arithmetic
against a step-by-step Mahimahi, the verdicts, and runs in both runtimes."""

from __future__ import annotations

import collections
import itertools

import numpy as np
import pytest

from broker_free_sim import scenario
from broker_free_sim.capacity_trace import MTU, read_trace
from broker_free_sim.faults import FaultModel, LinkParams, parse_faults
from broker_free_sim.inbox import Inbox
from broker_free_sim.link_schedule import read_schedule
from broker_free_sim.messages import Best
from broker_free_sim.scenario import ScenarioError
from broker_free_sim.timing import Link, Timing
from tests.support import EXACT, SMALL, distributed, inprocess, run_to_end, summary

MS = 1_000_000  # ns
FIELD = "network.faults.bandwidth_trace"


def trace_file(tmp_path, text, name="trace"):
    path = tmp_path / name
    path.write_text(text)
    return path


def trace_link(tmp_path, text, queue=None):
    return Link(LinkParams(bandwidth_trace=read_trace(trace_file(tmp_path, text), FIELD), queue=queue))


def mahimahi(times_ms, sends):
    """Mahimahi's LinkQueue step by step: each opportunity in turn carries up to MTU bytes of
    the messages handed over strictly before it, first in first out; the end of each send."""
    period = times_ms[-1]
    opportunities = (k * period * MS + t * MS for k in itertools.count() for t in times_ms)
    queue, ends, i = collections.deque(), [None] * len(sends), 0
    for at in opportunities:
        while i < len(sends) and sends[i][0] < at:
            queue.append([sends[i][1], i])
            i += 1
        room = MTU
        while room and queue:
            take = min(room, queue[0][0])
            queue[0][0] -= take
            room -= take
            if queue[0][0] == 0:
                ends[queue.popleft()[1]] = at
        if i == len(sends) and not queue:
            return ends


# ---------------------------------------------------------------- the Mahimahi reader


def test_a_trace_of_ones_is_12_mbit_s(tmp_path):
    link = trace_link(tmp_path, "1\n")
    assert link.trace.kbit_s == 12_000
    assert link.transmit(0, 15_000) == 10 * MS  # 10 packets of 1,500 bytes, one a ms
    assert link.transmit(20 * MS, 1500) == 21 * MS  # the opportunity at the send instant is not its own
    assert link.transmit(int(21.5 * MS), 1) == 22 * MS


def test_a_looping_trace_delivers_the_same_in_every_period(tmp_path):
    """Opportunities at 2, 2, 5 and 10 ms of a 10 ms period: 4,500 bytes take three."""
    times = read_trace(trace_file(tmp_path, "2\n2\n5\n10\n"), FIELD)
    assert (times.count, times.period_ns) == (4, 10 * MS)
    for k in range(0, 10**6, 99_991):  # periods far into the run: arithmetic, no walk
        start = k * 10 * MS
        link = trace_link(tmp_path, "2\n2\n5\n10\n")
        assert link.transmit(start, 4500) == start + 5 * MS
        assert link.transmit(start + 6 * MS, 3000) == start + 12 * MS  # 10 ms, then the next period's first 2 ms
        assert link.transmit(start + 6 * MS, 1500) == start + 12 * MS  # the second opportunity at 12 ms
    assert [times.opportunities_by(t * MS) for t in (0, 1, 2, 4, 5, 10, 11, 12, 25)] == [0, 0, 2, 2, 3, 4, 4, 6, 11]


def test_repeated_timestamps_are_several_opportunities_in_that_millisecond(tmp_path):
    assert trace_link(tmp_path, "5\n5\n").transmit(0, 3000) == 5 * MS  # two at 5 ms
    assert trace_link(tmp_path, "5\n5\n").transmit(0, 3001) == 10 * MS  # a third: the next period's
    assert trace_link(tmp_path, "5\n").transmit(0, 3000) == 10 * MS


def test_messages_share_an_opportunity_and_span_several_as_mahimahi_does(tmp_path):
    link = trace_link(tmp_path, "1\n")
    assert [link.transmit(t, 500) for t in (0, MS // 10, MS // 5)] == [MS, MS, MS]  # 1,500 bytes in one
    assert link.transmit(MS // 2, 600) == 2 * MS  # nothing spare at 1 ms: the next
    assert link.transmit(3 * MS, 100) == 4 * MS  # the link idled at 2 ms: its 900 spare bytes were lost
    assert link.transmit(4 * MS, 100) == 5 * MS  # handed over at 4 ms: that opportunity went without it


@pytest.mark.parametrize("seed", range(6))
def test_the_link_ends_each_message_where_a_step_by_step_mahimahi_does(tmp_path, seed):
    rng = np.random.default_rng(seed)
    times = np.sort(rng.integers(0, 40, rng.integers(1, 30)))
    times[-1] = max(times[-1], 1)
    gaps = rng.integers(0, 3, 300) * MS if seed % 2 else rng.integers(0, 3 * MS, 300)  # odd: on opportunities
    sends = list(zip(np.cumsum(gaps).tolist(), rng.integers(1, 5000, 300).tolist()))
    link = trace_link(tmp_path, "".join(f"{t}\n" for t in times))
    ends = []
    for t, size in sends:
        bound = link.earliest_arrival(t)
        ends.append(link.transmit(t, size))
        assert ends[-1] >= bound
    assert ends == mahimahi(times.tolist(), sends)


def test_in_the_wall_clock_modes_a_link_reads_its_trace_from_its_first_message(tmp_path):
    trace = read_trace(trace_file(tmp_path, "1\n"), FIELD)
    sc = scenario.load(None, {"network.mode": "async", FIELD: str(tmp_path / "trace")})
    link = Inbox(0, (1,), Timing(sc), FaultModel(sc.network.faults, 0)).links[0]
    assert link.origin is None and link.trace == trace
    t0 = 987_654_321_012_345  # a monotonic clock's ns
    assert link.transmit(t0, 3000) == t0 + 2 * MS and link.clock(t0 + 5) == 5
    sync = scenario.load(None, {FIELD: str(tmp_path / "trace")})
    assert Inbox(0, (1,), Timing(sync), FaultModel(sync.network.faults, 0)).links[0].origin == 0


def test_a_full_queue_drops_behind_a_trace(tmp_path):
    link = trace_link(tmp_path, "1\n", queue=1)
    assert link.transmit(0, 15_000) == 10 * MS
    assert link.transmit(1 * MS, 1500) == 11 * MS  # waits behind the first
    assert link.transmit(2 * MS, 1500) is None  # one waits already: overflow
    assert link.transmit(10 * MS, 1500) == 12 * MS  # the first is done: this one begins behind the second


@pytest.mark.parametrize("text,problem", [
    ("", "is empty"), ("\n", "line 1 is empty"), ("1\n\n2\n", "line 2 is empty"), ("3\n-1\n", "line 2 is '-1'"),
    ("5\n7\n6\n", "line 3 (6) is before line 2 (7)"), ("1\nten\n", "line 2 is 'ten'"), ("0\n0\n", "ends at 0 ms"),
    ("1.5\n", "line 1 is '1.5'"), ("9" * 30 + "\n", "line 1 is past"), ("1\n\u00b2\n", "not ASCII")])
def test_a_bad_trace_is_refused_naming_its_file_and_line(tmp_path, text, problem):
    path = trace_file(tmp_path, text)
    with pytest.raises(ScenarioError) as e:
        scenario.load(None, {FIELD: str(path)})
    assert e.value.field == FIELD and str(path) in str(e.value) and problem in str(e.value)


def test_a_bad_trace_flag_exits_2_naming_the_line(tmp_path):
    path = trace_file(tmp_path, "1\n2\nx\n")
    code, _, err = run_to_end("--bandwidth-trace", path, "--inprocess", "--quiet", "--no-record", "--out",
                              tmp_path / "o", timeout=60)
    assert code == 2 and f"{path} line 3 is 'x'" in err and "set by --bandwidth-trace" in err


def test_a_trace_is_per_link_and_replaces_a_bandwidth(tmp_path):
    path = str(trace_file(tmp_path, "1\n"))
    cfg = parse_faults({"bandwidth_trace": path}, [{"from": 0, "to": 1, "bandwidth": 250},
                                                   {"from": 1, "to": 0, "bandwidth_trace": ""}], 3)
    assert cfg.link(0, 2).bandwidth_trace.path == path and cfg.link(0, 1).bandwidth_trace is None
    assert cfg.link(0, 1).bandwidth == 250 and cfg.link(1, 0).is_null and not cfg.is_null
    assert cfg.link(0, 2).bandwidth_trace is cfg.link(2, 1).bandwidth_trace  # the file read once
    d = cfg.to_dict()
    assert parse_faults(d, d.pop("links"), 3) == cfg  # summary.json's form reads back
    with pytest.raises(ScenarioError, match="not both"):
        parse_faults({"bandwidth_trace": path, "bandwidth": 100}, None, 3)
    # a flag's capacity replaces the scenario file's other one
    raw = scenario.apply_overrides({"network": {"faults": {"bandwidth": 100}}}, {FIELD: path})
    assert raw["network"]["faults"] == {"bandwidth_trace": path}
    with pytest.raises(ScenarioError, match="not both"):
        scenario.load(None, {FIELD: path, "network.faults.bandwidth": 100.0})


def test_a_scenario_file_reads_its_traces_from_its_own_folder(tmp_path):
    (tmp_path / "traces").mkdir()
    trace_file(tmp_path / "traces", "1\n", "t")
    (tmp_path / "traces" / "s.csv").write_text("t_s,link,delay_ms,loss\n0,*,3,0\n")
    (tmp_path / "sc.toml").write_text('[network.faults]\nbandwidth_trace = "traces/t"\n'
                                      'link_schedule = "traces/s.csv"\n')
    sc = scenario.load(tmp_path / "sc.toml")
    assert sc.network.faults.default.bandwidth_trace.path == str(tmp_path / "traces" / "t")
    assert sc.network.faults.link(1, 2).schedule.at(0) == (0.003, 0.0)


# ---------------------------------------------------------------- the schedule

SCHEDULE = """# a handover on 0->1, then every link lost for half a second
t_s,link,delay_ms,loss
0,*,2,0
1,0->1,20,0.5
1,*,4,0
2,0->1,0,0
3,*,0,1
3.5,*,0,0
"""


def schedule_of(tmp_path, text=SCHEDULE, robots=3):
    path = tmp_path / "schedule.csv"
    path.write_text(text)
    return read_schedule(path, robots, "network.faults.link_schedule")


def test_each_link_follows_its_rows_and_the_every_link_rows(tmp_path):
    s = schedule_of(tmp_path)
    a, b = s.of_link(0, 1), s.of_link(1, 0)
    at = lambda line, t: line.at(round(t * 1e9))  # noqa: E731
    assert [at(a, t) for t in (0, 0.999, 1, 1.5, 2, 3, 3.4, 3.5, 99)] == [
        (0.002, 0), (0.002, 0), (0.020, 0.5), (0.020, 0.5), (0, 0), (0, 1), (0, 1), (0, 0), (0, 0)]
    assert [at(b, t) for t in (0, 1, 2, 3, 3.5)] == [(0.002, 0), (0.004, 0), (0.004, 0), (0, 1), (0, 0)]
    assert schedule_of(tmp_path, "t_s,link,delay_ms,loss\n5,*,7,0\n").of_link(0, 2).at(0) == (0, 0)  # before: none
    assert a.least_delay_from(0) == 0 and schedule_of(tmp_path, "t_s,link,delay_ms,loss\n0,*,7,0\n1,*,3,0\n"
                                                      ).of_link(0, 1).least_delay_from(0) == 0.003


def test_the_delay_in_force_at_the_send_time_applies(tmp_path):
    """Robot 1 hears robot 0 over 1 ms of its own plus the schedule's delay at each send."""
    schedule_of(tmp_path, "t_s,link,delay_ms,loss\n0,*,2,0\n1,0->1,20,0\n1,*,4,0\n2,*,5,0\n")
    sc = scenario.load(None, {"network.faults.delay": 0.001,
                              "network.faults.link_schedule": str(tmp_path / "schedule.csv")})
    inbox = Inbox(1, (0,), Timing(sc), FaultModel(sc.network.faults, 0))
    for seq, t in enumerate((500 * MS, 999 * MS, 1000 * MS, 2500 * MS), 1):
        # all of tick 0: the row in force is the send time's, not the tick's
        inbox.offer(Best(0, 0, seq, np.zeros(3), np.zeros(18), 0.0, False, seq), 272, t)
    assert sorted(a for a, *_ in inbox.arriving) == [503 * MS, 1002 * MS, 1021 * MS, 2506 * MS]
    # what robot 1 waits for: nothing sent from 1.5 s on arrives before 1 + 5 ms after it
    assert inbox.links[0].earliest_arrival(1500 * MS) == 1506 * MS - 1


def test_a_loss_of_one_drops_everything_in_its_window_and_nothing_outside(tmp_path):
    schedule_of(tmp_path)  # every link lost for 3 <= t < 3.5 s
    model = FaultModel(parse_faults({"link_schedule": str(tmp_path / "schedule.csv"), "jitter": 0.001}, None, 3), 3)
    times = np.arange(0, 5 * 10**9, 5 * MS)  # a message every 5 ms for 5 s
    lost = np.array([not model.decide(1, 2, seq, 0.0, int(t)).delivered for seq, t in enumerate(times, 1)])
    window = (times >= 3 * 10**9) & (times < int(3.5e9))
    assert lost[window].all() and not lost[~window].any()
    assert model.counts()["total"]["drop"] == window.sum()


def test_scheduled_loss_is_the_drop_uniform_of_each_message(tmp_path):
    """A schedule's loss p with drop 0 loses exactly the messages a drop of p loses (the same
    draws per seq); a schedule of nothing gives the verdicts of no schedule, bit for bit."""
    n, table = 3000, {"drop": 0.3, "jitter": 0.002, "burst": [0.05, 0.5]}
    schedule = str(tmp_path / "schedule.csv")
    plain = FaultModel(parse_faults(table, None, 3), 9)
    schedule_of(tmp_path, "t_s,link,delay_ms,loss\n0,*,0,0\n")
    sched = FaultModel(parse_faults({**table, "link_schedule": schedule}, None, 3), 9)
    assert [plain.decide(0, 1, s, 0.0) for s in range(1, n)] == [sched.decide(0, 1, s, 0.0, 0) for s in range(1, n)]
    schedule_of(tmp_path, "t_s,link,delay_ms,loss\n0,*,0,0.4\n")
    half = FaultModel(parse_faults({"link_schedule": schedule}, None, 3), 9)
    drop = FaultModel(parse_faults({"drop": 0.4}, None, 3), 9)
    lost = [not half.decide(2, 0, s, 0.0, 0).delivered for s in range(1, n)]
    assert lost == [not drop.decide(2, 0, s, 0.0).delivered for s in range(1, n)] and 0.3 < np.mean(lost) < 0.5


@pytest.mark.parametrize("text,problem", [
    ("", "no header"), ("t,link,delay_ms,loss\n0,*,0,0\n", "line 1: the header"),
    ("t_s,link,delay_ms,loss\n", "no row"), ("t_s,link,delay_ms,loss\n0,*,0\n", "line 2: 3 columns"),
    ("t_s,link,delay_ms,loss\n-1,*,0,0\n", "line 2: t_s '-1'"),
    ("t_s,link,delay_ms,loss\n\n# x\n2,*,0,0\n1,*,0,0\n", "line 5: t_s 1 is before"),
    ("t_s,link,delay_ms,loss\n0,0-1,0,0\n", "line 2: link '0-1'"),
    ("t_s,link,delay_ms,loss\n0,0->3,0,0\n", "out of range 0..2"),
    ("t_s,link,delay_ms,loss\n0,1->1,0,0\n", "to itself"),
    ("t_s,link,delay_ms,loss\n0,*,-2,0\n", "delay_ms '-2'"), ("t_s,link,delay_ms,loss\n0,*,0,1.5\n", "loss '1.5'"),
    ("t_s,link,delay_ms,loss\n0,*,nan,0\n", "delay_ms 'nan'"),
    ("t_s,link,delay_ms,loss\n0,0->1,0,0\n0,0->1,1,0\n", "line 3: a second row for 0->1")])
def test_a_bad_schedule_row_is_refused_naming_its_line(tmp_path, text, problem):
    path = tmp_path / "schedule.csv"
    path.write_text(text)
    with pytest.raises(ScenarioError) as e:
        scenario.load(None, {"network.faults.link_schedule": str(path)})
    assert e.value.field == "network.faults.link_schedule" and problem in str(e.value) and str(path) in str(e.value)


def test_the_example_files_load():
    sc = scenario.load(scenario.SCENARIO_DIR / "traced_links.toml")
    faults = sc.network.faults
    traces = scenario.SCENARIO_DIR / "traces"
    assert faults.default.bandwidth_trace.path == str(traces / "outage_every_second.trace")
    assert faults.schedule.path == str(traces / "handover.csv")
    assert 1000 < faults.default.bandwidth_trace.kbit_s < 3000


# ---------------------------------------------------------------- runs

TRACE_ARGS = ["--duration", "1", *SMALL, *EXACT]


@pytest.fixture(scope="module")
def plain_run(tmp_path_factory):
    return inprocess(tmp_path_factory.mktemp("plain"), "plain", *TRACE_ARGS)


def run_args(tmp_path, option):
    if option == "trace":
        return ["--bandwidth-trace", trace_file(tmp_path, "2\n")]  # 6 Mbit/s: a best waits for its opportunity
    path = tmp_path / "schedule.csv"
    path.write_text("t_s,link,delay_ms,loss\n0,*,0,0\n0.3,*,3,0\n0.6,0->1,0,1\n")
    return ["--link-schedule", path]


@pytest.mark.parametrize("option", ["trace", "schedule"])
def test_a_traced_run_changes_the_run_and_the_distributed_run_equals_the_inprocess(tmp_path, plain_run, option):
    extra = run_args(tmp_path, option)
    traced = inprocess(tmp_path, "i", *TRACE_ARGS, *extra)
    assert traced != plain_run
    messages = summary(tmp_path / "i")["messages"]
    if option == "schedule":  # 0->1 loses all 21 bests a tick from 0.6 s on: ticks 6-9
        assert messages["links"]["0->1"]["dropped"] == 4 * 21 and messages["dropped"] == 4 * 21
    else:  # a best sent between two opportunities waits for the next: a round or more late
        assert messages["missed"] > 0 and messages["dropped"] == 0
    assert distributed(tmp_path, "d", *TRACE_ARGS, *extra) == traced
    assert summary(tmp_path / "d")["messages"] == messages
