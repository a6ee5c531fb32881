"""The joint problem and the centralised baselines (agents/problem.py, solvers.py, gaps.py, central.py):
costs, exact gradient, joint optimum, gaps, joint PSO."""

import dataclasses
import itertools

import numpy as np
import pytest

from agents import central, gaps, problem, solvers
from agents.controller import DistributedController, implementation
from broker_free_sim import scenario
from broker_free_sim.controllers import CONTROLLERS
from broker_free_sim.cost import swarm_cost
from broker_free_sim.model import rollout, shift_plan
from tests.support import EXACT, central_difference, distributed, inprocess, metrics, png_size, summary, temporal


def paper_problem(tick=7, jitter=0.02, seed=0):
    sc = scenario.load(None)
    rng = np.random.default_rng(seed)
    poses = np.asarray(sc.initial_poses, float) + rng.uniform(-jitter, jitter, (sc.robots, 3))
    return sc, problem.JointProblem.from_scenario(sc, tick, poses)


def tiny_problem(Q=(0.5, 0.5, 0.2), v_max=0.5):
    """2 robots, N = 3 (D = 4 each), the reference running away so that v_max can bind."""
    ref = np.array([[0.3, 0.1, 0.2], [0.4, 0.15, 0.3], [0.55, 0.25, 0.5]])
    return problem.JointProblem(poses=[[0.0, 0.0, 0.0], [0.1, -0.1, 0.5]], ref=ref,
                                offsets=[[0.0, 0.05], [0.0, -0.05]], neighbours=((1,), (0,)),
                                P=[1.0, 1.0, 0.3], Q=Q, dt=0.5, v_max=v_max, omega_max=2.0)


def random_plans(pr, rng, scale=0.5):
    return rng.uniform(scale * pr.lo, scale * pr.hi).reshape(pr.robots, pr.plan_size)


# ---------------------------------------------------------------- costs and gradient


def test_from_scenario_builds_the_agents_reference():
    sc, pr = paper_problem(tick=12)
    t = 12 * sc.dt + np.arange(sc.mpc.horizon) * sc.mpc.prediction_dt
    np.testing.assert_array_equal(pr.ref, sc.reference.poses(t))
    assert pr.plan_size == 2 * (sc.mpc.horizon - 1) and pr.neighbours == sc.neighbours
    np.testing.assert_array_equal(pr.lo, -pr.hi)


@pytest.mark.parametrize("graph", ["complete", "ring"])
def test_robot_costs_equal_the_agents_swarm_cost(graph):
    sc = scenario.load(None, {"robots.count": 4, "graph.kind": graph})
    rng = np.random.default_rng(1)
    poses = np.asarray(sc.initial_poses, float) + rng.uniform(-0.05, 0.05, (4, 3))
    pr = problem.JointProblem.from_scenario(sc, 3, poses)
    plans = random_plans(pr, rng, 0.3)
    want = []
    for j, nb in enumerate(pr.neighbours):
        nb_states = [rollout(pr.poses[i], plans[i], pr.dt) for i in nb]
        want.append(swarm_cost(pr.poses[j], plans[j][None], pr.dt, pr.ref, pr.offsets[j], pr.P, pr.Q,
                               nb_states, pr.offsets[list(nb)])[0])
    got = problem.robot_costs(pr, plans)
    np.testing.assert_allclose(got, want, rtol=1e-12)
    assert problem.team_cost(pr, plans) == pytest.approx(got.sum(), rel=1e-12)


def test_potential_counts_each_edge_once():
    _, pr = paper_problem()
    plans = random_plans(pr, np.random.default_rng(2), 0.2)
    err_track = problem.robot_costs(dataclasses.replace(pr, Q=np.zeros(3)), plans).sum()
    s, phi = problem.team_cost(pr, plans), problem.team_cost(pr, plans, potential=True)
    assert phi - err_track == pytest.approx((s - err_track) / 2, rel=1e-12)


@pytest.mark.parametrize("potential", [False, True])
def test_gradient_equals_central_finite_differences(potential):
    _, pr = paper_problem()
    rng = np.random.default_rng(3)
    for _ in range(3):
        x = random_plans(pr, rng, 0.3).ravel()
        f, g = problem.team_cost_and_grad(pr, x, potential)
        assert f == pytest.approx(problem.team_cost(pr, x, potential))
        fd = central_difference(lambda y: problem.team_cost(pr, y, potential), x, 1e-6)
        np.testing.assert_allclose(g, fd, rtol=0, atol=1e-7 * np.abs(g).max())


def test_batched_swarm_costs_equal_the_single_plan_cost():
    _, pr = paper_problem()
    xs = np.stack([random_plans(pr, np.random.default_rng(s), 0.5).ravel() for s in range(7)], axis=1)
    for potential in (False, True):
        got = problem.joint_swarm_costs(pr, xs, potential)
        want = [problem.team_cost(pr, xs[:, p], potential) for p in range(xs.shape[1])]
        np.testing.assert_allclose(got, want, rtol=1e-13)


# ---------------------------------------------------------------- joint optimum


def test_minimise_joint_finds_the_tiny_problems_global_minimum():
    pr = tiny_problem()
    rng = np.random.default_rng(4)
    sol = solvers.minimise_joint(pr, solvers.default_starts(pr, None, rng, n_random=2))
    assert sol.converged and sol.starts_tried == 3 and sol.grad_norm < 1e-6
    assert np.all(sol.plans.ravel() >= pr.lo) and np.all(sol.plans.ravel() <= pr.hi)
    assert np.isclose(np.abs(sol.plans[:, :2]).max(), pr.v_max)  # a speed bound is active
    # No point of a 5^8 grid over the box does better ...
    axes = [np.linspace(lo, hi, 5) for lo, hi in zip(pr.lo, pr.hi)]
    grid = np.array(list(itertools.product(*axes))).T
    assert problem.joint_swarm_costs(pr, grid).min() >= sol.cost
    # ... nor do many starts over the whole box.
    many = solvers.minimise_joint(pr, [random_plans(pr, rng, 1.0) for _ in range(40)])
    assert many.cost >= sol.cost * (1 - 1e-10)


def test_default_starts_begin_with_the_shifted_previous_plan():
    pr = tiny_problem()
    prev = random_plans(pr, np.random.default_rng(5))
    starts = solvers.default_starts(pr, prev, np.random.default_rng(0), n_random=3)
    assert len(starts) == 5
    np.testing.assert_array_equal(starts[0], [shift_plan(p) for p in prev])
    np.testing.assert_array_equal(starts[1], 0.0)
    again = solvers.default_starts(pr, prev, np.random.default_rng(0), n_random=3)
    np.testing.assert_array_equal(starts[4], again[4])  # seeded


def test_optimality_gap_is_zero_at_the_optimum_and_never_negative():
    pr = tiny_problem()
    sol = solvers.minimise_joint(pr, solvers.default_starts(pr, None, np.random.default_rng(6)))
    assert abs(gaps.optimality_gap(pr, sol.plans, sol)) < 1e-9
    worse = pr.clip(sol.plans - 0.05).reshape(2, 4)
    assert gaps.optimality_gap(pr, worse, sol) > 1e-4
    # A "solution" worse than the plans judged (stopped after one iteration): the gap is
    # computed against a minimisation from the plans themselves, so it is ~0, not negative.
    poor = solvers.minimise_joint(pr, [random_plans(pr, np.random.default_rng(7), 1.0)], maxiter=1)
    assert poor.cost > sol.cost
    gap = gaps.optimality_gap(pr, sol.plans, poor)
    assert 0.0 <= gap < 1e-9


# ---------------------------------------------------------------- best response and Nash gap


def test_best_response_minimises_its_own_cost_only():
    pr = tiny_problem()
    plans = random_plans(pr, np.random.default_rng(8))
    before = problem.robot_costs(pr, plans)
    u, jmin = solvers.best_response(pr, 0, plans)
    after = plans.copy()
    after[0] = u
    costs = problem.robot_costs(pr, after)
    assert jmin == pytest.approx(costs[0], rel=1e-12) and jmin < before[0]
    assert np.all(u >= pr.lo[:4]) and np.all(u <= pr.hi[:4])
    # many starts for robot 0 alone do no better
    best = min(solvers.best_response(pr, 0, plans, start=random_plans(pr, np.random.default_rng(s), 1.0)[0])[1]
               for s in range(10))
    assert best >= jmin * (1 - 1e-10)


def test_nash_gap_vanishes_at_the_potentials_minimum_only():
    pr = tiny_problem()
    rng = np.random.default_rng(9)
    phi = solvers.minimise_joint(pr, solvers.default_starts(pr, None, rng), potential=True)
    assert gaps.nash_gap(pr, phi.plans) < 1e-8
    s_opt = solvers.minimise_joint(pr, solvers.default_starts(pr, None, rng))
    assert gaps.nash_gap(pr, s_opt.plans) > 1e-6  # the team optimum is no equilibrium
    assert gaps.nash_gap(pr, pr.clip(phi.plans - 0.05).reshape(2, 4)) > 1e-4
    with pytest.raises(ValueError, match="bounds"):
        gaps.nash_gap(pr, phi.plans + 0.05)  # v beyond v_max
    assert gaps.optimality_gap(pr, phi.plans, s_opt) > 1e-6  # ... and the equilibrium costs more


# ---------------------------------------------------------------- centralised PSO


def test_central_pso_step_keeps_the_cpso_budget_and_improves_on_its_warm_start(monkeypatch):
    sc, pr = paper_problem()
    swarm = dataclasses.replace(sc.swarm, particles=30, generations=15)
    counted = []
    real = central.joint_swarm_costs

    def counting(problem, xs, potential=False):
        counted.append(problem.robots * xs.shape[1])
        return real(problem, xs, potential)

    monkeypatch.setattr(central, "joint_swarm_costs", counting)
    previous = random_plans(pr, np.random.default_rng(10), 0.05)
    res = central.central_pso_step(pr, previous, 11, 4, swarm)
    assert len(counted) == swarm.generations  # one batched call per generation
    assert sum(counted) == res.rollouts == pr.robots * swarm.particles * swarm.generations
    warm_cost = problem.team_cost(pr, solvers.shift_joint(previous))
    assert res.history[0] <= warm_cost and res.cost < warm_cost
    assert np.all(np.diff(res.history) <= 0) and res.cost == res.history[-1]
    assert res.cost == pytest.approx(problem.team_cost(pr, res.plans), rel=1e-12)
    assert np.all(res.plans.ravel() >= pr.lo) and np.all(res.plans.ravel() <= pr.hi)
    again = central.central_pso_step(pr, previous, 11, 4, swarm)
    np.testing.assert_array_equal(res.plans, again.plans)  # all randomness from the run's streams
    other = central.central_pso_step(pr, previous, 11, 5, swarm)  # another tick draws other particles
    assert not np.array_equal(res.plans, other.plans)


def test_gap_meter_gives_zero_for_the_optimum_and_positive_gaps_elsewhere():
    """Each gap vanishes at its own optimum: the optimality gap at the team cost's, the
    potential and Nash gaps at the potential's (a Nash equilibrium); S's optimum is not
    quite an equilibrium (its Nash gap ~1e-5 here)."""
    sc, pr = paper_problem(tick=12)
    starts = solvers.default_starts(pr, None, np.random.default_rng(0))
    optimum = solvers.minimise_joint(pr, starts).plans
    assert gaps.GapMeter(sc).measure(12, pr.poses, optimum)[0] < 1e-9
    equilibrium = solvers.minimise_joint(pr, starts, potential=True).plans
    _, potential_gap, nash_gap = gaps.GapMeter(sc).measure(12, pr.poses, equilibrium)
    assert potential_gap < 1e-9 and nash_gap < 1e-7
    optimum = equilibrium
    rng = np.random.default_rng(1)
    perturbed = pr.clip(optimum + rng.normal(0, 0.05, optimum.shape)).reshape(optimum.shape)
    measured = gaps.GapMeter(sc).measure(12, pr.poses, perturbed)
    assert all(g > 1e-3 for g in measured)


@pytest.mark.parametrize("kind", central.CENTRAL_CONTROLLERS)
def test_a_central_controller_runs_the_paper_scenario_with_the_usual_outputs(tmp_path, kind):
    from runtime.cli import summary_table
    from runtime.inprocess import run_inprocess
    sc = scenario.load(None, {"duration": 1.0, "controller": kind, "swarm.particles": 30, "swarm.generations": 30})
    summary = run_inprocess(sc, tmp_path / kind, quiet=True, record=tmp_path / kind / "run.rrd")
    assert summary["controller"] == kind and summary["ticks"] == 10 and summary["messages"]["sent"] == 0
    assert "generations" not in summary  # no agents ran generations (a swarm's G there crashed the table)
    assert "formation e_F" in summary_table(summary)  # the launcher prints it at the end of a run
    cols = metrics(tmp_path / kind)
    assert (cols["prediction_error"] == 0).all()  # each robot's plan is optimised against the others' own
    assert png_size(tmp_path / kind / "trajectories.png") == (1200, 800)
    assert len(temporal(tmp_path / kind / "run.rrd")["/metrics/e_F"]) > 0
    cpso = run_inprocess(scenario.load(None, {"duration": 0.1}), tmp_path / "cpso", quiet=True, plots=False)
    if kind == "central-opt":  # the exact joint minimum costs the team less than CPSO at the same first state
        assert cols["closed_loop_cost"][0] < cpso["closed_loop_cost"]["initial"]


def test_cpsos_gaps_are_small_after_3_s_and_the_same_in_both_runtimes(tmp_path):
    """Measured (paper scenario, seed 0): median after 3 s 0.02-0.03 % for every gap."""
    args = ["--duration", "4", "--gap-every", "5", *EXACT]
    csv_text = inprocess(tmp_path, "i", *args)
    s = summary(tmp_path / "i")
    for key in ("optimality_gap", "potential_gap", "nash_gap"):
        assert s[key]["measured"] == 8 and s[key]["median_after_3s"] < 0.005, (key, s[key])
    assert distributed(tmp_path, "d", *args) == csv_text  # the plant process measures the same


# ---------------------------------------------------------------- one robot's problem and the distributed controllers


def test_a_robots_cost_and_gradient_are_the_swarms_cost_and_its_finite_differences():
    _, pr = paper_problem()
    rng = np.random.default_rng(12)
    plans = random_plans(pr, rng, 0.3)
    for j in range(pr.robots):
        robot = solvers.RobotProblem.of_team(pr, j, plans)
        u = plans[j]
        f, g = robot.cost_and_grad(u)
        assert f == pytest.approx(problem.robot_costs(pr, plans)[j], rel=1e-11)
        fd = central_difference(robot.cost, u, 1e-6)
        np.testing.assert_allclose(g, fd, rtol=0, atol=1e-7 * np.abs(g).max())


@pytest.mark.parametrize("name", ["dmpc", "gradient"])
def test_a_distributed_controller_runs_in_both_runtimes_alike_with_drops(tmp_path, name):
    """dmpc (3 best responses a step) and the README's example (gradient steps), 30 %
    of the plans lost: the distributed run equals the in-process one, and the team forms
    (e_F over the second half below a quarter of its initial 0.21 m, which robots that
    stood still would keep; measured: dmpc 0.004 m, the gradient steps 0.026 m)."""
    args = ["paper_tuned", "--controller", name, "--duration", "3", "--drop", "0.3", *EXACT]
    if name == "dmpc":
        args += ["--iterations", "3"]
    assert distributed(tmp_path, "d", *args) == inprocess(tmp_path, "i", *args)
    s = summary(tmp_path / "d")
    rounds = 3 if name == "dmpc" else 20
    assert s["controller"] == name and s["messages"]["sent"] == 3 * 30 * (rounds + 1)
    e_f = s["formation_error"]
    assert e_f["mean_last_half"] < e_f["initial"] / 4


def test_dmpc_converges_to_the_neighbours_best_responses():
    """In lockstep with enough rounds dmpc's plans are a Nash equilibrium of the step: each
    robot's plan is (nearly) its best response to the others'."""
    from agents.controller import create, run_steps
    from broker_free_sim.messages import State
    sc = scenario.load("paper_tuned", {"controller": "dmpc", "dmpc.iterations": 30})
    poses = np.asarray(sc.initial_poses, float) + np.array([[0.02, 0.0, 0.0], [0.0, -0.03, 0.1], [0.0, 0.0, 0.0]])
    agents = [create(sc, j) for j in range(3)]

    def exchange(bests):
        return {j: [b for i, b in bests.items() if i != j] for j in bests}
    controls = run_steps({j: a.control_step(State(j, 0, 0.0, poses[j])) for j, a in enumerate(agents)}, exchange)
    pr = problem.JointProblem.from_scenario(sc, 0, poses)
    plans = np.array([controls[j].plan for j in range(3)])
    assert gaps.nash_gap(pr, plans) < 1e-4  # measured: 1.2e-5 at the default relaxation
    assert all(a.last_spreads[-1] < a.last_spreads[0] / 100 for a in agents)  # the steps shrink


# ---------------------------------------------------------------- the registry


@pytest.mark.parametrize("name", list(CONTROLLERS))
def test_every_registration_names_a_class_of_its_kind(name):
    """broker_free_sim/controllers.py names each implementation as a "module:Class" string
    that agents.controller.implementation imports when a run starts: a class renamed or
    moved fails here. Distributed ones are DistributedControllers (one per robot, the
    exchange's contract), central ones CentralControllers (one for the team); the field
    that counts the rounds names a field of the swarm or a parameter of the controller."""
    registration = CONTROLLERS[name]
    cls = implementation(name)
    assert isinstance(cls, type)
    assert issubclass(cls, DistributedController if registration.distributed else central.CentralController)
    assert not issubclass(cls, central.CentralController if registration.distributed else DistributedController)
    table, _, key = registration.rounds.partition(".")
    if table == "swarm":
        assert key in {f.name for f in dataclasses.fields(scenario.Swarm)}
    elif table:
        assert table == name and key in registration.params
    else:
        assert not registration.distributed  # a central solver with no rounds to count
