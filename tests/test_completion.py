"""Swaps that finish: the completion metric on constructed runs, the passing convention that
breaks best-response DMPC's symmetric deadlock, and sensing without links that does not
chatter; the same in both runtimes."""

from __future__ import annotations

import numpy as np
import pytest

from experiments.sweep import figures
from broker_free_sim import scenario
from broker_free_sim.completion import completion
from broker_free_sim.passing import ghost_params, with_ghosts
from broker_free_sim.validation import ScenarioError
from runtime.inprocess import run_inprocess
from tests.support import EXACT, distributed, inprocess, summary

SQUARE = 0.13 * np.array([[-1.0, 0.0], [0.0, -1.0], [1.0, 0.0], [0.0, 1.0]])  # swap's deadlock: 0.18 m apart


def constructed(errors, poses, speeds):
    """completion() of swap (4 robots of radius 0.1: tolerance 0.1 m, rest below 0.025 m/s,
    safety distance 0.25 m, 0.45 m driven in a horizon, dt 0.1 s) on given per-tick slot
    errors, positions, speeds."""
    return completion(np.asarray(errors, float), np.asarray(poses, float), np.asarray(speeds, float),
                      scenario.load("swap"))


def test_a_run_completes_when_every_robot_stays_within_the_tolerance_of_its_slot():
    ticks, far = 30, 2.0 * SQUARE / 0.13  # robots 2 m from the centre: nothing to keep clear of
    poses, speeds = np.tile(far, (ticks, 1, 1)), np.full((ticks, 4), 0.3)
    errors = np.full((ticks, 4), 0.05)
    errors[:5, 0] = 0.5  # robot 0 arrives at tick 5
    errors[8:12, 1] = 0.2  # robot 1 is pushed off its slot from 0.8 to 1.2 s
    done = constructed(errors, poses, speeds)
    assert done == {"within_m": 0.1, "completed": True, "time_s": 1.2, "deadlocked_s": 0.0}
    errors[-1, 3] = 0.11  # just out at the end: not completed
    assert constructed(errors, poses, speeds)["completed"] is False
    assert constructed(errors, poses, speeds)["time_s"] is None


def test_deadlocked_time_is_a_standstill_short_of_the_slots_that_keeping_clear_holds():
    ticks = 30
    poses, errors = np.tile(SQUARE, (ticks, 1, 1)), np.full((ticks, 4), 1.0)
    speeds = np.full((ticks, 4), 0.3)
    speeds[10:25] = 0.01  # 1.5 s at rest round the centre
    assert constructed(errors, poses, speeds)["deadlocked_s"] == 1.5
    speeds[10:25, 2] = 0.1  # one of them moves on: not a standstill
    assert constructed(errors, poses, speeds)["deadlocked_s"] == 0.0
    speeds[10:25, 2] = 0.01
    errors[:, 2] = 0.0  # robot 2 has arrived; the others at rest beside it are still stuck
    assert constructed(errors, poses, speeds)["deadlocked_s"] == 1.5
    speeds[19:21] = 0.3  # two stretches of 0.9 s and 0.4 s: pauses, no deadlock
    assert constructed(errors, poses, speeds)["deadlocked_s"] == 0.0
    speeds[:] = 0.0
    held = np.tile(2.6 * SQUARE, (ticks, 1, 1))  # 0.48 m apart: within a horizon's drive (0.45 m) of the hinge
    assert constructed(errors, held, speeds)["deadlocked_s"] == 3.0
    apart = np.tile(10 * SQUARE, (ticks, 1, 1))  # at rest 1.8 m apart: nothing keeps them
    assert constructed(errors, apart, speeds)["deadlocked_s"] == 0.0
    assert constructed(np.zeros((ticks, 4)), poses, speeds)["deadlocked_s"] == 0.0  # arrived


@pytest.mark.parametrize("table,field", [
    ({"complete_within": 0}, "safety.complete_within"),
    ({"complete_within": "near"}, "safety.complete_within"),
    ({"passing": "left"}, "safety.passing"),
    ({"sensed_track": "straight"}, "safety.sensed_track"),
])
def test_a_bad_completion_passing_or_track_key_names_its_field(table, field):
    with pytest.raises(ScenarioError) as e:
        scenario.from_dict({**scenario.read_tables("swap"), "safety": table})
    assert e.value.field == field


def test_the_defaults_and_the_paper_scenarios_have_no_ghosts():
    swap, paper = scenario.load("swap").safety, scenario.load(None).safety
    assert (swap.complete_within, swap.passing, swap.sensed_track) == (0.1, "right", "observed")
    assert paper.complete_within == 0.01
    assert not ghost_params(paper, scenario.load(None).mpc).any()  # no separation, no ghosts
    sc = scenario.load("swap", {"safety.passing": "none"})
    assert not ghost_params(sc.safety, sc.mpc).any()


def test_a_ghost_stands_to_the_others_right_and_towards_the_robot():
    """Robot j at the origin, another at (0.5, 0) coming towards it: its ghost is moved to
    its own right (+y, j's left) and back towards j; one beyond `engage` has none."""
    others = np.array([[[0.5, 0.0], [0.4, 0.0]], [[9.0, 0.0], [9.0, 0.0]]])
    got = with_ghosts(others, np.zeros(3), np.array([0.1, 0.05, 1.0]))
    assert got.shape == (3, 2, 2) and np.array_equal(got[:2], others)
    np.testing.assert_allclose(got[2], [[0.45, 0.1], [0.35, 0.1]], rtol=0, atol=1e-15)
    assert with_ghosts(others, np.zeros(3), np.zeros(3)) is others


def run(tmp_path, name, path="swap", **ov):
    sc = scenario.load(path, ov)
    return run_inprocess(sc, tmp_path / name, quiet=True, plots=False)


@pytest.mark.parametrize("drop", [0.0, 0.3])
def test_dmpc_completes_the_swap_without_a_contact(tmp_path, drop):
    """Without the convention the four robots stop 0.18 m from the centre at 1.7 s and stay
    (deadlocked); with it they turn round each other and complete in 4.0 s (0 % loss)."""
    ov = {"controller": "dmpc", "duration": 8.0, "network.faults.drop": drop}
    done = run(tmp_path, "right", **ov)
    assert done["completion"]["completed"] and done["completion"]["time_s"] < 7.0
    assert done["safety"]["collisions"] == 0 and done["completion"]["deadlocked_s"] == 0.0
    row = figures(done)
    assert (row["completed"], row["complete_s"]) == (1, done["completion"]["time_s"])
    if drop == 0.0:
        stuck = run(tmp_path, "none", **ov, **{"safety.passing": "none"})
        assert not stuck["completion"]["completed"] and stuck["completion"]["deadlocked_s"] > 5.0
        assert figures(stuck)["complete_s"] is None


def test_two_robots_head_on_pass_each_other_on_the_right(tmp_path):
    toml = tmp_path / "head_on.toml"
    toml.write_text('base = "swap"\nname = "head_on"\n[robots]\ncount = 2\nradius = 0.1\ninitial = "poses"\n'
                    'initial_poses = [[-1.0, 0.0, 0.0], [1.0, 0.0, 3.141592653589793]]\n'
                    '[formation]\noffsets = [[1.0, 0.0], [-1.0, 0.0]]\n')
    done = run(tmp_path, "head_on", toml, controller="dmpc", duration=8.0)
    assert done["completion"]["completed"] and done["safety"]["collisions"] == 0
    rows = np.genfromtxt(tmp_path / "head_on" / "metrics.csv", delimiter=",", names=True)
    passing = np.abs(rows["x_0"] - rows["x_1"]) < 0.3  # side by side
    assert passing.any()
    assert (rows["y_0"][passing] < 0).all() and (rows["y_1"][passing] > 0).all()  # each on its own right


def test_robots_that_only_sense_each_other_do_not_chatter(tmp_path):
    """Every link cut, sensing within 1.5 m (seed 0, 8 s): predicted at their heading and
    speed, with no convention, the robots dodge in and out of contact; at the velocity
    their positions show, passing on the right, none touches and the swap completes."""
    ov = {"duration": 8.0, "network.faults.drop": 1.0, "safety.sense_radius": 1.5}
    now = run(tmp_path, "now", **ov)
    assert now["safety"]["collisions"] == 0 and now["completion"]["completed"]
    before = run(tmp_path, "before", **ov, **{"safety.passing": "none", "safety.sensed_track": "heading"})
    assert before["safety"]["collisions"] >= 2


def test_the_convention_and_the_observed_tracks_are_the_same_in_both_runtimes(tmp_path):
    """dmpc on swap over a ring (robot j senses the robot opposite, which it shares no plan
    with) under 30 % loss: the robots meet and pass within the 3 s."""
    toml = tmp_path / "swap_ring.toml"
    toml.write_text('base = "swap"\nname = "swap_ring"\n[graph]\nkind = "ring"\n[safety]\nsense_radius = 1.5\n')
    args = [toml, "--controller", "dmpc", "--iterations", "4", "--duration", "3", "--drop", "0.3", *EXACT]
    assert distributed(tmp_path, "d", *args) == inprocess(tmp_path, "i", *args)
    d, i = summary(tmp_path / "d"), summary(tmp_path / "i")
    assert d["completion"] == i["completion"] and d["safety"] == i["safety"]
    assert d["safety"]["min_separation"] < 0.3  # they met
    off = run(tmp_path, "off", toml, controller="dmpc", duration=3.0, **{"dmpc.iterations": 4,
                                                                         "network.faults.drop": 0.3,
                                                                         "safety.passing": "none"})
    assert off["safety"]["min_separation"] != d["safety"]["min_separation"]  # the ghosts acted
