import math
import tomllib

import numpy as np
import pytest

from broker_free_sim import faults
from broker_free_sim.faults import (BLOCK, FailureSchedule, FaultConfig, FaultModel, LinkParams,
                                    parse_faults, parse_partition)
from broker_free_sim.scenario import ScenarioError

EXAMPLE = """
[network.faults]
delay = 0.002
jitter = 0.001
jitter_distribution = "uniform"
drop = 0.1
burst = [0.05, 0.5]
partitions = ["0,1|2@10-20"]
[[network.links]]
from = 0
to = 1
drop = 0.5
bandwidth = 250
queue = 10
"""


def model(seed=0, robots=3, links=None, **table):
    return FaultModel(parse_faults(table, links, robots), seed)


def verdicts(m, sender, receiver, seqs, t=0.0):
    return [m.decide(sender, receiver, s, t) for s in seqs]


def within(k, n, p, sds=4.5):
    """k successes in n trials is within `sds` binomial standard deviations of n p."""
    return abs(k - n * p) <= sds * math.sqrt(n * p * (1 - p))


def test_the_documented_example_parses():
    net = tomllib.loads(EXAMPLE)["network"]
    cfg = parse_faults(net["faults"], net["links"], 3)
    assert cfg.default == LinkParams(0.002, 0.001, "uniform", 0.1, (0.05, 0.5))
    assert cfg.link(0, 1) == LinkParams(0.002, 0.001, "uniform", 0.5, (0.05, 0.5), 250.0, 10)
    assert cfg.link(1, 0) == cfg.default
    assert [str(p) for p in cfg.partitions] == ["0,1|2@10-20"]
    assert not cfg.is_null and parse_faults(None, None, 3).is_null
    assert parse_faults({"burst": [0.0, 0.5], "delay": 0, "queue": 3}, [{"from": 0, "to": 2}], 3).is_null
    assert not parse_faults({"bandwidth": 1000}, None, 3).is_null  # a capacity limit is a fault of its own


def test_same_seed_same_verdicts_different_seed_different():
    table = dict(delay=0.001, jitter=0.002, drop=0.3, burst=[0.1, 0.4])
    seqs = range(1, 3 * BLOCK)
    a = verdicts(model(5, **table), 0, 1, seqs)
    assert a == verdicts(model(5, **table), 0, 1, seqs)
    assert a != verdicts(model(6, **table), 0, 1, seqs)
    assert a != verdicts(model(5, **table), 1, 0, seqs)  # each link has its own stream


def test_drop_rate_is_p_within_binomial_bounds():
    n = 100_000
    for p in (0.02, 0.3):
        m = model(1, drop=p)
        lost = sum(not v.delivered for v in verdicts(m, 2, 0, range(1, n + 1)))
        assert within(lost, n, p), (p, lost)
        assert m.counts()["total"]["drop"] == lost


def test_drop_zero_and_one_are_exact():
    assert all(v.delivered for v in verdicts(model(drop=0.0, jitter=0.001), 0, 1, range(1, 5000)))
    assert all(v.reason == "drop" for v in verdicts(model(drop=1.0), 0, 1, range(1, 5000)))


def runs(flags):
    """Lengths of the runs of True and of False in a boolean sequence."""
    edges = np.flatnonzero(np.diff(flags.astype(np.int8))) + 1
    pieces = np.split(flags, edges)[1:-1]  # the first and last runs are cut by the window
    return ([len(r) for r in pieces if r[0]], [len(r) for r in pieces if not r[0]])


def test_burst_loss_runs_and_rate_match_the_chain():
    p_enter, p_exit, n = 0.05, 0.5, 200_000
    m = model(2, burst=[p_enter, p_exit])
    lost = np.array([not v.delivered for v in verdicts(m, 0, 1, range(1, n + 1))])
    # Loss rate: the chain's stationary bad probability; the variance of a two-state
    # chain's mean is the binomial one times (1 + lam) / (1 - lam), lam = 1 - p_enter - p_exit.
    pi, lam = p_enter / (p_enter + p_exit), 1 - p_enter - p_exit
    sd = math.sqrt(pi * (1 - pi) * (1 + lam) / (1 - lam) / n)
    assert abs(lost.mean() - pi) <= 4.5 * sd
    bad_runs, good_runs = runs(lost)
    for lengths, p in ((bad_runs, p_exit), (good_runs, p_enter)):  # geometric, mean 1/p, variance (1-p)/p^2
        sd = math.sqrt((1 - p) / p**2 / len(lengths))
        assert abs(np.mean(lengths) - 1 / p) <= 4.5 * sd, (p, np.mean(lengths))
    assert m.counts()["total"]["burst"] == lost.sum() and m.counts()["total"]["drop"] == 0


def test_drop_applies_in_the_good_state_only():
    n, p = 100_000, 0.2
    v = verdicts(model(3, drop=p, burst=[0.1, 0.3]), 0, 1, range(1, n + 1))
    reasons = [x.reason for x in v]
    good = n - reasons.count("burst")
    assert within(reasons.count("drop"), good, p)
    assert within(reasons.count("burst"), n, 0.1 / 0.4, sds=4.5 * math.sqrt((1 + 0.6) / (1 - 0.6)))


@pytest.mark.parametrize("p_enter,p_exit", [(0.1, 0.3), (0.8, 0.7), (1.0, 1.0), (0.0, 0.5), (0.3, 0.0)])
@pytest.mark.parametrize("start_bad", [False, True])
def test_vectorised_gilbert_elliott_is_the_step_by_step_chain(p_enter, p_exit, start_bad):
    u = np.random.default_rng(4).random(500)
    bad, expected = start_bad, []
    for x in u:
        bad = x >= p_exit if bad else x < p_enter
        expected.append(bad)
    assert faults.gilbert_elliott(u, p_enter, p_exit, start_bad).tolist() == expected


def test_partition_cuts_exactly_the_cross_group_links_in_its_window():
    m = model(robots=4, partitions=["0,1|2@10-20"])  # robot 3 is in no group: keeps its links
    seq = 0
    for t in (0.0, 9.999, 10.0, 15.0, 19.999, 20.0, 30.0):
        seq += 1
        for s in range(4):
            for r in range(4):
                if s != r:
                    v = m.decide(s, r, seq, t)
                    cut = 10 <= t < 20 and {s, r} in ({0, 2}, {1, 2})
                    assert v == (faults.PARTITIONED if cut else faults.Verdict(True, 0.0, "")), (s, r, t)
    assert m.counts()["total"]["partition"] == 3 * 4  # 4 cut links at t = 10, 15, 19.999


def test_partitions_compose_and_take_precedence_over_loss():
    m = model(robots=3, drop=1.0, partitions=["0|1@0-5", "0|2@3-inf"])
    assert m.decide(0, 1, 1, 4.0).reason == "partition" and m.decide(0, 2, 1, 4.0).reason == "partition"
    assert m.decide(1, 0, 1, 6.0).reason == "drop" and m.decide(2, 0, 1, 1e9).reason == "partition"


@pytest.mark.parametrize("dist,mean,sd", [("uniform", 0.5, math.sqrt(1 / 12)), ("exponential", 1.0, 1.0),
                                          ("normal", math.sqrt(2 / math.pi), math.sqrt(1 - 2 / math.pi))])
def test_jitter_distributions(dist, mean, sd):
    delay, jitter, n = 0.002, 0.001, 50_000
    d = np.array([v.delay_s for v in verdicts(model(8, delay=delay, jitter=jitter, jitter_distribution=dist),
                                             1, 2, range(1, n + 1))])
    z = (d - delay) / jitter
    assert z.min() >= 0 and abs(z.mean() - mean) <= 4.5 * sd / math.sqrt(n)
    if dist == "uniform":
        assert z.max() < 1 and z.min() < 1e-3 and z.max() > 1 - 1e-3


def test_per_link_override_beats_the_global_setting():
    m = model(robots=3, links=[{"from": 0, "to": 1, "drop": 1.0}, {"from": 1, "to": 0, "burst": []}],
              delay=0.001, burst=[1.0, 0.0])
    assert m.config.link(0, 1) == LinkParams(delay=0.001, drop=1.0, burst=(1.0, 0.0))
    assert all(v.reason == "burst" for v in verdicts(m, 0, 2, range(1, 100)))  # the global chain: always bad
    assert all(v.reason == "burst" for v in verdicts(m, 0, 1, range(1, 100)))  # bad state first, then drop
    assert all(v == faults.Verdict(True, 0.001, "") for v in verdicts(m, 1, 0, range(1, 100)))


@pytest.mark.parametrize("table", [dict(drop=0.3, jitter=0.001, jitter_distribution="normal"),
                                   dict(drop=0.1, burst=[0.2, 0.3], delay=0.001, jitter=0.002)])
def test_skipped_seqs_give_the_same_verdicts_as_a_run_that_saw_all(table):
    n = 6 * BLOCK
    full = verdicts(model(9, **table), 0, 2, range(n))
    rng = np.random.default_rng(0)
    seen = sorted(set(rng.choice(np.arange(1, BLOCK), 50).tolist()) | {BLOCK, BLOCK + 1, 5 * BLOCK - 1, n - 1})
    assert verdicts(model(9, **table), 0, 2, seen) == [full[s] for s in seen]


def test_a_seq_going_back_is_a_restart_with_its_own_reproducible_stream():
    def run(seed):
        m = model(seed, drop=0.5)
        first = verdicts(m, 1, 0, range(1, 301))
        again = verdicts(m, 1, 0, range(1, 301))  # the sender restarted at 1
        return m, first, again

    m, first, again = run(3)
    assert first != again  # a new epoch, not a replay of the first
    assert (first, again) == run(3)[1:]
    assert m.counts()["links"]["1->0"]["restarts"] == 1 and m.counts()["total"]["seen"] == 600
    with pytest.raises(ValueError):
        m.decide(1, 0, -1, 0.0)


def test_counts_totals_equal_what_decide_returned():
    m = model(11, robots=3, drop=0.2, burst=[0.05, 0.4], partitions=["0|1,2@1-2"])
    got = {"": 0, "drop": 0, "burst": 0, "partition": 0}
    per_link = {}
    for seq in range(1, 2001):
        for s, r in ((0, 1), (1, 0), (2, 1), (1, 2)):
            v = m.decide(s, r, seq, seq * 0.001)
            got[v.reason] += 1
            per_link[s, r] = per_link.get((s, r), 0) + v.delivered
    c = m.counts()
    assert c["total"] == {"seen": 8000, "delivered": got[""], "drop": got["drop"], "burst": got["burst"],
                          "partition": got["partition"], "restarts": 0}
    assert got["partition"] == 2 * 1000 and min(got.values()) > 0
    assert {k: v["delivered"] for k, v in c["links"].items()} == {f"{s}->{r}": n for (s, r), n in per_link.items()}


@pytest.mark.parametrize("table,links,field", [
    ({"delay": -0.001}, None, "network.faults.delay"),
    ({"jitter": "1ms"}, None, "network.faults.jitter"),
    ({"jitter_distribution": "gauss"}, None, "network.faults.jitter_distribution"),
    ({"drop": 1.5}, None, "network.faults.drop"),
    ({"drop": True}, None, "network.faults.drop"),
    ({"drop": float("nan")}, None, "network.faults.drop"),
    ({"burst": [0.1]}, None, "network.faults.burst"),
    ({"burst": [0.1, 1.2]}, None, "network.faults.burst"),
    ({"burst": 0.1}, None, "network.faults.burst"),
    ({"partitions": "0|1@0-1"}, None, "network.faults.partitions"),
    ({"partitions": ["0|1@0-1", "0|3@0-1"]}, None, "network.faults.partitions[1]"),
    ({"partitions": [7]}, None, "network.faults.partitions[0]"),
    ({"dorp": 0.1}, None, "network.faults.dorp"),
    ([0.1], None, "network.faults"),
    (None, {"from": 0, "to": 1}, "network.links"),
    (None, [{"from": 0, "to": 1}, 5], "network.links[1]"),
    (None, [{"to": 1}], "network.links[0].from"),
    (None, [{"from": 0, "to": 3}], "network.links[0].to"),
    (None, [{"from": -1, "to": 1}], "network.links[0].from"),
    (None, [{"from": 1, "to": 1}], "network.links[0].to"),
    (None, [{"from": 0, "to": 1}, {"from": 2, "to": 1}, {"from": 0, "to": 1}], "network.links[2].to"),
    (None, [{"from": 0, "to": 1, "drop": -0.1}], "network.links[0].drop"),
    (None, [{"from": 0, "to": 1, "burst": [2, 0]}], "network.links[0].burst"),
    (None, [{"from": 0, "to": 1, "partitions": []}], "network.links[0].partitions"),
    ({"bandwidth": 0}, None, "network.faults.bandwidth"),
    ({"bandwidth": -250}, None, "network.faults.bandwidth"),
    ({"bandwidth": "250k"}, None, "network.faults.bandwidth"),
    ({"bandwidth": float("nan")}, None, "network.faults.bandwidth"),
    ({"queue": -1}, None, "network.faults.queue"),
    ({"queue": 2.5}, None, "network.faults.queue"),
    ({"queue": True}, None, "network.faults.queue"),
    (None, [{"from": 0, "to": 1, "bandwidth": 0.0}], "network.links[0].bandwidth"),
])
def test_every_bad_field_raises_scenario_error_naming_it(table, links, field):
    with pytest.raises(ScenarioError) as e:
        parse_faults(table, links, 3)
    assert e.value.field == field


@pytest.mark.parametrize("text,groups,t0,t1", [
    ("0,1|2@10-20", ((0, 1), (2,)), 10.0, 20.0),
    (" 3 | 0 , 2 | 1 @ 0.5 - 1e1 ", ((3,), (0, 2), (1,)), 0.5, 10.0),
    ("0|1@0-inf", ((0,), (1,)), 0.0, math.inf),
])
def test_partition_strings_parse(text, groups, t0, t1):
    p = parse_partition(text, 4)
    assert (p.groups, p.t0, p.t1) == (groups, t0, t1)
    assert parse_partition(str(p), 4) == p


@pytest.mark.parametrize("text", ["0,1|2", "0,1@10-20", "0,1|2@20-10", "0|1@5-5", "0|1@-1-5", "0|1@1-2-3",
                                  "0|1@a-b", "0|1@nan-5", "0|1@inf-inf", "0|4@0-1", "0|0@0-1", "0,|1@0-1",
                                  "|1@0-1", "0|-1@0-1", "0|1.0@0-1", "0|x@0-1", ""])
def test_bad_partition_strings_raise_naming_the_flag(text):
    with pytest.raises(ScenarioError) as e:
        parse_partition(text, 4, "--partition")
    assert e.value.field == "--partition" and "0,1|2@10-20" in str(e.value)


def test_config_to_dict_round_trips():
    net = tomllib.loads(EXAMPLE)["network"]
    cfg = parse_faults(net["faults"], net["links"], 3)
    d = cfg.to_dict()
    links = d.pop("links")
    assert parse_faults(d, links, 3) == cfg
    assert FaultConfig().to_dict()["burst"] == []


def test_failure_schedule_acts_in_time_order_and_logs_what_happened(paper):
    from broker_free_sim import scenario
    sc = scenario.load(None, {"network.kill": ["2@1.5", "1@0.5"], "network.restart": ["1@1.0"]})
    schedule, acted = FailureSchedule(sc.network), []

    def act(what, robot):
        acted.append((what, robot))
        return robot != 2  # the kill of robot 2 does not happen (say it was dead already)

    for k in range(20):
        schedule.run(k, k * 0.1, act)
    assert acted == [("kill", 1), ("restart", 1), ("kill", 2)]
    assert schedule.events == [{"robot": 1, "event": "killed", "tick": 5, "t": 0.5},
                               {"robot": 1, "event": "restarted", "tick": 10, "t": 1.0}]
