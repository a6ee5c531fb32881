"""The command line's flag table: each flag sets its scenario field, in scenario units, and
a bad value is reported under the field and the flag."""

from __future__ import annotations

import argparse

import pytest

import launch
from broker_free_sim import scenario
from broker_free_sim.faults import LinkParams, parse_faults
from runtime import cli


def parse(*argv):
    p = argparse.ArgumentParser()
    cli.add_scenario_flags(p)
    return p.parse_args(argv)


def test_fault_flags_set_their_fields_in_scenario_units():
    args = parse("--delay", "2", "--jitter", "0.5", "--drop", "0.1", "--burst", "0.05", "0.5",
                 "--partition", "0|1@1-2", "--partition", "1|2@3-4")
    ov = cli.overrides(args)
    assert ov == {"network.faults.delay": 0.002, "network.faults.jitter": 0.0005, "network.faults.drop": 0.1,
                  "network.faults.burst": [0.05, 0.5], "network.faults.partitions": ["0|1@1-2", "1|2@3-4"]}
    raw = {"network": {"mode": "sync", "faults": {"drop": 0.9, "partitions": ["0|2@0-1"]}}}
    out = scenario.apply_overrides(raw, ov)
    assert raw["network"]["faults"] == {"drop": 0.9, "partitions": ["0|2@0-1"]}  # not modified
    cfg = parse_faults(out["network"]["faults"], None, 3)
    assert cfg.default == LinkParams(0.002, 0.0005, "uniform", 0.1, (0.05, 0.5))
    assert [str(p) for p in cfg.partitions] == ["0|1@1-2", "1|2@3-4"]  # the flags' list replaces the file's
    assert out["network"]["mode"] == "sync" and cli.overrides(parse()) == {}


def test_every_flag_sets_a_field_the_scenario_knows(tmp_path):
    schedule = tmp_path / "schedule.csv"
    schedule.write_text("t_s,link,delay_ms,loss\n0,*,1,0\n")
    good = {"duration": "3", "controller": "cpso", "gap-every": "7", "seed": "4", "particles": "5", "generations": "6",
            "exchange-every": "3", "robots": "4",
            "formation": "line", "graph": "nearest", "nearest": "2", "mode": "async", "exchange-timeout": "2", "control-timeout": "3",
            "delay": "1", "jitter": "1", "jitter-distribution": "normal", "drop": "0.2", "burst": ["0.1", "0.5"],
            "partition": "0|1@0-1", "kill": "1@2", "restart": "1@3", "speed": "2", "budget": "50",
            "generation-time": "2", "bandwidth": "250", "queue": "4", "neighbour-seeds": "current",
            "radius": "0.1", "no-avoidance": [], "sense-radius": "1.5", "iterations": "7", "relaxation": "0.8",
            "first-step": "random", "process-noise": ["0.001", "0.002"], "measurement-noise": ["0.003", "0.004"],
            "mismatch": "0.1", "rate-limit": ["0.5", "1.0"], "input-delay": "2", "link-schedule": str(schedule),
            "agents-per-process": "3"}
    # --bandwidth-trace replaces --bandwidth (both at once are refused): tests/test_link_traces.py;
    # --link-trace needs sync mode and a recorded run: tests/test_replay.py
    assert set(good) | {"bandwidth-trace", "link-trace"} == {f.name for f in cli.FLAGS}
    argv = [x for name, v in good.items() for x in [f"--{name}", *([v] if isinstance(v, str) else v)]]
    sc = scenario.load(None, cli.overrides(parse(*argv)))
    net = sc.network
    assert (sc.duration, sc.controller, sc.gap_every, sc.seed, sc.swarm.particles, sc.swarm.generations,
            sc.swarm.exchange_every, sc.robots) == (3.0, "cpso", 7, 4, 5, 6, 3, 4)
    assert (sc.formation_name, sc.graph_name, net.mode, net.exchange_timeout, net.control_timeout) == (
        "line", "nearest", "async", 2.0, 3.0)
    assert sc.neighbours == ((1, 2), (0, 2, 3), (0, 1, 3), (1, 2))  # each robot's 2 nearest slots, both ways
    assert sc.swarm.neighbour_seeds == "current" and sc.params["dmpc"] == {"iterations": 7, "relaxation": 0.8}
    assert sc.swarm.first_step == "random"
    assert sc.plant.to_dict() == {"process_noise": [0.001, 0.002], "measurement_noise": [0.003, 0.004],
                                  "mismatch": 0.1, "rate_limit": [0.5, 1.0], "input_delay": 2}
    assert (sc.safety.radius, sc.safety.avoid, sc.safety.sense_radius, sc.safety.min_separation) == (0.1, False, 1.5, 0.25)
    assert net.faults.default == LinkParams(0.001, 0.001, "normal", 0.2, (0.1, 0.5), 250.0, 4)
    assert net.faults.schedule.path == str(schedule) and net.faults.link(0, 1).schedule.at(0) == (0.001, 0.0)
    assert (net.kill, net.restart, net.speed, net.compute_budget, net.generation_time, net.agents_per_process) == (
        ((1, 2.0),), ((1, 3.0),), 2.0, 0.05, 0.002, 3)


def test_the_flags_given_as_words_parse_to_the_same_overrides():
    """cli.words (what runtime/hosts.py repeats on every host) inverts the options: each kind of
    flag (a number, a choice, a pair, a repeated one, a switch, one scaled to scenario units)."""
    args = parse("--duration", "0.1", "--controller", "dmpc", "--burst", "0.05", "0.5", "--partition", "0|1@1-2",
                 "--partition", "1|2@3-4", "--no-avoidance", "--delay", "20", "--seed", "3")
    words = cli.words(args)
    assert words[:2] == ["--duration", "0.1"] and cli.overrides(parse(*words)) == cli.overrides(args)
    assert cli.words(parse()) == []


def test_a_new_robot_count_drops_the_per_robot_lists():
    raw = {"robots": {"count": 3, "initial_poses": [[0, 0, 0]] * 3}, "formation": {"offsets": [[0, 0]] * 3},
           "graph": {"kind": "explicit", "edges": [[0, 1]]}}
    out = scenario.apply_overrides(raw, {"robots.count": 5})
    assert out == {"robots": {"count": 5, "initial": "slots"}, "formation": {}, "graph": {"kind": "ring"}}
    assert scenario.from_dict(out).robots == 5


@pytest.mark.parametrize("argv, field, flag", [
    (["--drop", "2"], "network.faults.drop", "--drop"),
    (["--delay", "-1"], "network.faults.delay", "--delay"),
    (["--burst", "0.5", "-0.5"], "network.faults.burst", "--burst"),
    (["--partition", "0|1@0-1", "--partition", "0|9@1-2"], "network.faults.partitions[1]", "--partition"),
    (["--robots", "0"], "robots.count", "--robots"),
    (["--exchange-timeout", "0"], "network.exchange_timeout", "--exchange-timeout"),
    (["--kill", "5@1"], "network.kill[0]", "--kill"),
    (["--kill", "1"], "network.kill[0]", "--kill"),
    (["--restart", "1@-2"], "network.restart[0]", "--restart"),
    (["--restart", "1@x"], "network.restart[0]", "--restart"),
    (["--gap-every", "-1"], "gap_every", "--gap-every"),
    (["--bandwidth", "0"], "network.faults.bandwidth", "--bandwidth"),
    (["--queue", "-1"], "network.faults.queue", "--queue"),
    (["--budget", "200"], "network.compute_budget", "--budget"),  # sync: at most the 100 ms control period
    (["--generation-time", "0"], "network.generation_time", "--generation-time"),
    (["--generation-time", "150"], "network.generation_time", "--generation-time"),  # one must fit the budget
])
def test_a_bad_flag_exits_2_naming_its_field_and_the_flag(tmp_path, capsys, argv, field, flag):
    assert launch.main(["--inprocess", *argv, "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert f"scenario field '{field}'" in err and f"(set by {flag})" in err
    assert not (tmp_path / "out").exists()


def test_a_bad_field_in_the_file_names_no_flag(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("[network.faults]\ndrop = 3\n")
    assert launch.main([str(bad), "--inprocess"]) == 2
    err = capsys.readouterr().err
    assert "'network.faults.drop'" in err and "set by" not in err


@pytest.mark.parametrize("argv, says", [
    (["--inprocess", "--controller", "central-magic"], "invalid choice: 'central-magic'"),
    (["--controller", "central-opt"], "run it with --inprocess"),
    (["--inprocess", "--controller", "central-pso", "--drop", "0.1"], "faults, --kill and --restart need a distributed"),
    (["--inprocess", "--mode", "async"], "async mode runs on the wall clock"),
])
def test_a_controller_that_cannot_run_so_exits_2(tmp_path, capsys, argv, says):
    with pytest.raises(SystemExit) as e:
        launch.main([*argv, "--out", str(tmp_path / "out")])
    assert e.value.code == 2 and says in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_a_budget_that_cuts_the_rounds_asked_for_is_said():
    """300 generations at 0.5 ms of simulated compute do not fit a 100 ms tick: 200 run,
    and the warning says so; what fits, or a wall-clock mode, gives none."""
    from broker_free_sim.timing import Timing
    sc = scenario.load("paper_triangle", {"swarm.generations": 300})
    assert Timing(sc).rounds == (200, 200, 200)
    assert cli.budget_warning(sc) == ("swarm.generations = 300 rounds at 0.5 ms of simulated compute each do not fit "
                                      "the 100 ms budget a tick: every robot runs 200 "
                                      "(--generation-time or --budget changes this)")
    slow = scenario.load("paper_triangle", {"network.generation_time": [0.0005, 0.002, 0.0005]})
    assert "robot 1 runs 50 " in cli.budget_warning(slow)
    assert cli.budget_warning(scenario.load("paper_triangle", {})) is None
    assert cli.budget_warning(scenario.load("paper_triangle", {"swarm.generations": 300,
                                                               "network.generation_time": 0.0003})) is None
    assert cli.budget_warning(scenario.load("paper_triangle", {"swarm.generations": 300, "network.mode": "async"})) is None
