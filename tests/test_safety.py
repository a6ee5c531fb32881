"""Bodies, obstacles and keeping clear: the keep-clear cost terms (by hand and against the
gradient), the safety metrics on constructed contacts, the new keys' validation, and the
scenarios where something is at stake."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agents import problem
from broker_free_sim import scenario
from broker_free_sim.cost import swarm_cost
from broker_free_sim.safety import Safety, SafetyMeter, clearances, constant_velocity, sensed_states, sensing_tracks
from broker_free_sim.validation import ScenarioError
from tests.support import EXACT, SMALL, central_difference, distributed, inprocess, summary


def straight_plan(v: float, steps: int) -> np.ndarray:
    return np.concatenate([np.full(steps, v), np.zeros(steps)])


def test_the_keep_clear_terms_by_hand():
    """A robot at the origin drives along x at 1 m/s, dT 0.1 s: at 0.1, 0.2, 0.3, 0.4 m.
    Separation from a robot standing at (0.25, 0), reach 0.2, weight 100: hinges 0.05, 0.15,
    0.15, 0.05, so 100 (2 x 0.0025 + 2 x 0.0225) = 5. Clearance from a wall from (0.1, 0.1) to
    (0.3, 0.1) of radius 0.02, body 0.03, gap 0.07 (reach 0.12), weight 1000: 0.1 m from it at
    three states, hinges 0.02: 1000 x 3 x 0.0004 = 1.2. No other term (P = Q = 0)."""
    ref, pose, plan = np.zeros((5, 3)), np.zeros(3), straight_plan(1.0, 4)
    apart = Safety(radius=0.03, min_separation=0.2, separation_weight=100.0, clearance=0.07, clearance_weight=1000.0)
    standing = np.tile([0.25, 0.0], (5, 1))[None]
    got = swarm_cost(pose, plan[None], 0.1, ref, np.zeros(2), [0, 0, 0], [0, 0, 0], [], [], apart, standing)
    assert got[0] == pytest.approx(5.0, rel=1e-12)
    wall = Safety(radius=0.03, clearance=0.07, clearance_weight=1000.0, obstacles=np.array([[0.1, 0.1, 0.3, 0.1, 0.02]]))
    got = swarm_cost(pose, plan[None], 0.1, ref, np.zeros(2), [0, 0, 0], [0, 0, 0], [], [], wall)
    assert got[0] == pytest.approx(1.2, rel=1e-9)
    off = Safety(radius=0.03, min_separation=0.2, avoid=False, obstacles=wall.obstacles, clearance=0.07)
    assert swarm_cost(pose, plan[None], 0.1, ref, np.zeros(2), [0, 0, 0], [0, 0, 0], [], [], off, standing)[0] == 0


def crowded_problem():
    """Three robots close together, one far robot sensed by robot 0 only, an obstacle among them."""
    sc = scenario.load(None, {"robots.count": 4, "graph.kind": "chain", "robots.radius": 0.06,
                              "safety.sense_radius": 0.5, "safety.separation_weight": 50.0,
                              "safety.clearance_weight": 80.0})
    sc = _with_obstacles(sc, [[0.05, 0.3, 0.15, 0.35, 0.03], [-0.2, 0.1, -0.2, 0.1, 0.05]])
    poses = np.array([[0.0, 0.0, 0.3], [0.08, 0.05, 1.2], [0.16, 0.0, 2.0], [0.3, -0.3, -1.0]])
    return sc, problem.JointProblem.from_scenario(sc, 3, poses, speeds=[0.2, 0.1, 0.0, 0.3])


def _with_obstacles(sc, rows):
    raw = dict(sc.source, obstacles=[{"from": r[0:2], "to": r[2:4], "radius": r[4]} for r in rows])
    return scenario.from_dict(raw)


def test_a_robot_keeps_clear_of_those_it_senses_that_share_no_plan():
    sc, pr = crowded_problem()
    # chain 0-1-2-3: robot 0 senses 1 (a neighbour: kept clear through its plan), 2 and 3
    assert sorted(zip(pr.track_owner.tolist(), [tuple(np.round(t[0], 6)) for t in pr.tracks])) == [
        (0, (0.16, 0.0)), (0, (0.3, -0.3)), (1, (0.3, -0.3)), (2, (0.0, 0.0)), (3, (0.0, 0.0)), (3, (0.08, 0.05))]
    np.testing.assert_allclose(pr.tracks[1, 3] - pr.tracks[1, 0], 0.3 * 0.3 * np.array([np.cos(-1.0), np.sin(-1.0)]))


@pytest.mark.parametrize("potential", [False, True])
def test_the_gradient_with_keep_clear_terms_equals_finite_differences(potential):
    _, pr = crowded_problem()
    rng = np.random.default_rng(3)
    active = 0
    for _ in range(3):
        x = rng.uniform(0.3 * pr.lo, 0.3 * pr.hi)
        f, g = problem.team_cost_and_grad(pr, x, potential)
        plain = problem.team_cost(problem.JointProblem(pr.poses, pr.ref, pr.offsets, pr.neighbours, pr.P, pr.Q, pr.dt,
                                                       pr.v_max, pr.omega_max), x, potential)
        active += f > plain * (1 + 1e-6)  # the hinges are on
        assert f == pytest.approx(problem.team_cost(pr, x, potential), rel=1e-12)
        fd = central_difference(lambda y: problem.team_cost(pr, y, potential), x, 1e-7)
        np.testing.assert_allclose(g, fd, rtol=0, atol=1e-6 * np.abs(g).max())
    assert active == 3


def test_robot_costs_and_the_joint_costs_agree_with_keep_clear_terms():
    _, pr = crowded_problem()
    rng = np.random.default_rng(4)
    xs = np.stack([rng.uniform(0.3 * pr.lo, 0.3 * pr.hi) for _ in range(5)], axis=1)
    for p in range(5):
        assert problem.robot_costs(pr, xs[:, p]).sum() == pytest.approx(problem.team_cost(pr, xs[:, p]), rel=1e-12)
    np.testing.assert_allclose(problem.joint_swarm_costs(pr, xs), [problem.team_cost(pr, xs[:, p]) for p in range(5)],
                               rtol=1e-13)


def test_the_potential_counts_each_neighbour_separation_once():
    sc = scenario.load(None, {"robots.radius": 0.1, "mpc.P": [0, 0, 0], "mpc.Q": [0, 0, 0]})
    poses = np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.0, 0.1, 0.0]])  # all within 0.25 of each other
    pr = problem.JointProblem.from_scenario(sc, 0, poses)
    x = np.zeros(pr.robots * pr.plan_size)
    assert problem.team_cost(pr, x, potential=True) == pytest.approx(problem.team_cost(pr, x) / 2, rel=1e-12)


def test_safety_metrics_on_constructed_contacts():
    s = Safety(radius=0.1, min_separation=0.25, obstacles=np.array([[1.0, 0.0, 1.0, 0.0, 0.2]]))
    meter = SafetyMeter(s, 3)
    far = np.array([[0.0, 0.0, 0.0], [0.0, 0.5, 0.0], [0.0, -0.5, 0.0]])
    assert meter.measure(0, 0.0, far) == (pytest.approx(0.5), pytest.approx(0.7))
    close = far.copy()
    close[1, :2] = [0.0, 0.15]  # bodies of 0.1 overlap, below the 0.25 safety distance
    close[2, :2] = [0.75, 0.0]  # its body 0.05 into the obstacle
    sep, clr = meter.measure(1, 0.1, close)
    assert sep == pytest.approx(0.15) and clr == pytest.approx(-0.05)
    assert meter.onsets_now.tolist() == [[2, -1, 0], [0, 1, -1]]
    meter.measure(2, 0.2, close)  # still touching: no new collision
    assert len(meter.onsets_now) == 0
    meter.measure(3, 0.3, far)
    meter.measure(4, 0.4, close)  # a new contact after they parted
    result = meter.summary(0.1)
    assert result["collisions"] == 4 and result["ticks_below"] == 3 and result["time_below_s"] == pytest.approx(0.3)
    assert result["min_separation"] == pytest.approx(0.15) and result["min_clearance"] == pytest.approx(-0.05)
    assert result["contacts"][:2] == [{"tick": 1, "t": 0.1, "robots": [2], "obstacle": 0},
                                      {"tick": 1, "t": 0.1, "robots": [0, 1]}]


def test_clearance_to_a_segment_and_sensing_at_constant_velocity():
    wall = np.array([[0.0, 0.0, 2.0, 0.0, 0.1]])
    np.testing.assert_allclose(clearances(np.array([[1.0, 0.5], [-0.3, 0.4], [2.0, 0.0]]), wall, 0.05)[:, 0],
                               [0.35, 0.35, -0.15])
    track = constant_velocity(np.array([[1.0, 2.0, math.pi / 2, 0.5]]), 3, 0.1)
    np.testing.assert_allclose(track[0], [[1.0, 2.0], [1.0, 2.05], [1.0, 2.1]], atol=1e-15)
    s = Safety(sense_radius=1.0, min_separation=0.2)
    poses = np.array([[0.0, 0.0, 0.0], [0.9, 0.0, 0.0], [3.0, 0.0, 0.0]])
    sensed = sensed_states(poses, [0.1, 0.2, 0.3], s)
    assert [ids.tolist() for ids, _ in sensed] == [[1], [0], []]
    np.testing.assert_allclose(sensed[0][1], [[0.9, 0.0, 0.0, 0.2]])
    tracks, owner = sensing_tracks(poses, None, ((), (), ()), s, 3, 0.1)
    assert owner.tolist() == [0, 1] and tracks.shape == (2, 3, 2)
    assert sensing_tracks(poses, None, ((1,), (0,), ()), s, 3, 0.1)[1].tolist() == []  # neighbours share plans


@pytest.mark.parametrize("raw,field", [
    ({"robots": {"radius": -0.1}}, "robots.radius"),
    ({"obstacles": {"center": [0, 0], "radius": 1}}, "obstacles"),
    ({"obstacles": [{"center": [0, 0]}]}, "obstacles[0].radius"),
    ({"obstacles": [{"center": [0, 0], "radius": 0}]}, "obstacles[0].radius"),
    ({"obstacles": [{"center": [0, 0], "radius": 1}, {"from": [0, 0]}]}, "obstacles[1].to"),
    ({"obstacles": [{"center": [0, 0], "from": [1, 1], "radius": 1}]}, "obstacles[0].center"),
    ({"obstacles": [{"from": [0, 0], "to": [1, "x"]}]}, "obstacles[0].to"),
    ({"obstacles": [{"from": [0, 0], "to": [1, 1], "radius": -1}]}, "obstacles[0].radius"),
    ({"obstacles": [{"from": [0, 0], "to": [1, 1], "height": 1}]}, "obstacles[0].height"),
    ({"safety": {"avoid": "yes"}}, "safety.avoid"),
    ({"safety": {"min_separation": -1}}, "safety.min_separation"),
    ({"safety": {"clearance": float("nan")}}, "safety.clearance"),
    ({"safety": {"separation_weight": -1}}, "safety.separation_weight"),
    ({"safety": {"sense_radius": "far"}}, "safety.sense_radius"),
    ({"safety": {"margin": 0.1}}, "safety.margin"),
    ({"reference": {"kind": "fixed", "point": [0]}}, "reference.point"),
])
def test_every_bad_safety_key_names_its_field(raw, field):
    with pytest.raises(ScenarioError) as e:
        scenario.from_dict({**scenario.read_tables(None), **raw})
    assert e.value.field == field


def test_safety_defaults_follow_the_radius_and_the_paper_has_none():
    s = scenario.load(None, {"robots.radius": 0.2}).safety
    assert (s.min_separation, s.clearance, s.separating, s.clearing) == (0.5, 0.1, True, False)
    paper = scenario.load(None).safety
    assert not paper.active and not paper.measured


@pytest.mark.parametrize("name,duration", [("swap", 20.0), ("corridor", 22.0)])
def test_the_scenario_collides_without_avoidance_and_stays_clear_with_it(tmp_path, name, duration):
    """swap: every path crosses the centre; corridor: the formation closes up through a funnel
    into a corridor 0.5 m wide (it is through at 20 s). Measured (seed 0): swap's smallest
    separation 0.245 m with avoidance, 6 collisions without; corridor's 0.173 m and a
    clearance of 0.025 m, 4 collisions with the walls without."""
    from runtime.inprocess import run_inprocess

    def safety(**ov):
        sc = scenario.load(name, {"duration": duration, **ov})
        return sc, run_inprocess(sc, tmp_path / str(ov), quiet=True, plots=False)["safety"]

    sc, clear = safety()
    assert clear["collisions"] == 0 and clear["contacts"] == []
    assert clear["min_separation"] > 2 * sc.safety.radius
    if len(sc.safety.obstacles):
        assert clear["min_clearance"] > 0
    _, crash = safety(**{"safety.avoid": False})
    assert crash["collisions"] > 0 and crash["settings"]["avoid"] is False


def test_distributed_runs_equal_inprocess_with_bodies_obstacles_and_sensing(tmp_path):
    """swap on a ring graph (each robot shares plans with two, senses the third within 2.5
    m) around an obstacle at the centre, small swarm: the robots meet within the 3 s."""
    toml = tmp_path / "swap_ring.toml"
    toml.write_text('base = "swap"\nname = "swap_ring"\n[graph]\nkind = "ring"\n[safety]\nsense_radius = 2.5\n'
                    '[[obstacles]]\ncenter = [0.0, 0.0]\nradius = 0.1\n')
    args = [toml, "--duration", "3", *SMALL, *EXACT]
    assert distributed(tmp_path, "d", *args) == inprocess(tmp_path, "i", *args)
    d, i = summary(tmp_path / "d"), summary(tmp_path / "i")
    assert d["safety"] == i["safety"] and d["safety"]["min_clearance"] < 0.3  # the obstacle was close
