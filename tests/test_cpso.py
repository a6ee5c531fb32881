import numpy as np

from agents import cpso
from agents.controller import create as Agent
from broker_free_sim import scenario, streams


def move_key(seed, g, robot=0, tick=0):
    return streams.key(seed, streams.SWARM_MOVE, robot, tick, g)


def init_key(seed, robot=0, tick=0):
    return streams.key(seed, streams.SWARM_INIT, robot, tick)


def minimise(f, dim, lo, hi, particles=60, generations=300, seed=0):
    """Plain PSO out of the swarm's own steps: initial_swarm, update_bests, move."""
    lo, hi = np.full(dim, lo), np.full(dim, hi)
    box = cpso.Bounds.of(lo, hi, 0.2)
    s = cpso.initial_swarm([], lo, hi, particles, init_key(seed))
    for g in range(1, generations + 1):
        cpso.update_bests(s, f(s.x))
        w = cpso.inertia(g, generations, 0.9, 0.4)
        cpso.move(s, w, 2.0, 2.0, box, move_key(seed, g))
    return s


def sphere(x):  # x: (D, P)
    return ((x - 1.5) ** 2).sum(axis=0)


def rosenbrock(x):
    return (100 * (x[1:] - x[:-1] ** 2) ** 2 + (1 - x[:-1]) ** 2).sum(axis=0)


def test_swarm_minimises_a_shifted_sphere():
    s = minimise(sphere, 6, -10, 10)
    assert s.gbest_cost < 1e-8
    np.testing.assert_allclose(s.gbest, 1.5, atol=1e-4)


def test_swarm_minimises_rosenbrock():
    s = minimise(rosenbrock, 2, -5, 5, generations=400)
    assert s.gbest_cost < 1e-6
    np.testing.assert_allclose(s.gbest, [1.0, 1.0], atol=1e-2)


def test_positions_stay_in_bounds_and_velocities_are_clamped():
    lo, hi = np.array([-1.0, -3.0]), np.array([1.0, 3.0])
    box = cpso.Bounds.of(lo, hi, 0.2)
    s = cpso.initial_swarm([], lo, hi, 50, init_key(1))
    for g in range(20):
        cpso.update_bests(s, -np.abs(s.x).sum(axis=0))  # pushes every particle to the corners
        cpso.move(s, 0.9, 2.0, 2.0, box, move_key(1, g))
        assert (s.x >= lo[:, None]).all() and (s.x <= hi[:, None]).all()
        assert (np.abs(s.v) <= box.vmax[:, None] + 1e-12).all()


def test_initial_swarm_holds_the_seeds_first_and_draws_the_same_rest():
    lo, hi = -np.ones(4), np.ones(4)
    seeds = [np.full(4, 0.5), np.full(4, -0.25)]
    a = cpso.initial_swarm(seeds, lo, hi, 10, init_key(5))
    b = cpso.initial_swarm([], lo, hi, 10, init_key(5))
    np.testing.assert_array_equal(a.x[:, 0], 0.5)
    np.testing.assert_array_equal(a.x[:, 1], -0.25)
    np.testing.assert_array_equal(a.x[:, 2:], b.x[:, 2:])
    assert (a.v == 0).all() and np.isinf(a.pbest_cost).all()
    assert (b.x >= -1).all() and (b.x <= 1).all() and len(np.unique(b.x)) == b.x.size
    c = cpso.initial_swarm([], lo, hi, 10, init_key(5, tick=1))  # another tick, other particles
    assert not np.isin(c.x, b.x).any()


def test_the_uniform_particles_are_draw_i_p_plus_p_of_the_stream():
    """Particle p of dimension i is lo + (hi - lo) u with u the 53-bit uniform of draw
    i P + p of the robot's SWARM_INIT stream of the tick (broker_free_sim/streams.py)."""
    lo, hi = np.array([-1.0, 0.0, 2.0]), np.array([1.0, 5.0, 2.5])
    key = init_key(9, robot=4, tick=7)
    s = cpso.initial_swarm([], lo, hi, 6, key)
    u = (streams.draws(key, 18) >> np.uint64(11)).astype(np.float64) * 2.0 ** -53
    np.testing.assert_array_equal(s.x, lo[:, None] + (hi - lo)[:, None] * u.reshape(3, 6))


def test_inertia_falls_linearly_from_start_to_end():
    w = [cpso.inertia(g, 5, 0.9, 0.4) for g in range(1, 6)]
    np.testing.assert_allclose(w, [0.9, 0.775, 0.65, 0.525, 0.4])


def test_a_robots_draws_do_not_depend_on_the_robot_count():
    """Robot 1's first swarm (every particle drawn: first_step random) is the same in a
    team of three and of six, and another seed or robot draws another."""
    from broker_free_sim.messages import State

    def first_swarm(sc, robot):
        agent = Agent(sc, robot)
        step = agent.control_step(State(robot, 0, 0.0, np.asarray(sc.initial_poses[robot], float)))
        next(step)
        step.send([])
        return agent.swarm.pbest.copy()  # the particles evaluated in generation 1

    ov = {"swarm.first_step": "random", "swarm.particles": 8, "swarm.generations": 3}
    three = scenario.load(None, {**ov, "robots.count": 3})
    six = scenario.load(None, {**ov, "robots.count": 6})
    np.testing.assert_array_equal(first_swarm(three, 1), first_swarm(six, 1))
    assert not np.array_equal(first_swarm(three, 1), first_swarm(three, 2))
    assert not np.array_equal(first_swarm(three, 1), first_swarm(scenario.load(None, {**ov, "seed": 1}), 1))


def test_best_particles_do_not_get_worse_over_generations(small_paper):
    from runtime.inprocess import InProcessRun
    run = InProcessRun(small_paper)
    run.tick()
    for a in run.agents:
        assert np.all(np.diff(a.last_costs) <= 1e-12)  # stale-cost global best is monotone


def _agent_in_its_first_round(name, overrides):
    """Robot 0's CPSO agent of `name` in the first round of tick 0: its TeamInputs gathered."""
    from broker_free_sim.messages import State
    sc = scenario.load(name, overrides)
    agent = Agent(sc, 0)
    step = agent.control_step(State(0, 0, 0.0, np.asarray(sc.initial_poses[0], float)))
    next(step)
    step.send([])  # begin, then the rounds up to the first exchange
    return sc, agent


def test_the_team_kernels_inputs_are_its_parameters_by_name():
    import inspect
    names = ("r", "g", "w", "do_move") + cpso.TeamInputs._fields
    assert tuple(inspect.signature(cpso.robot_generation.py_func).parameters) == names
    for kernel in (cpso.team_generation, cpso.robot_generations):  # they hand TeamInputs on as they get them
        assert tuple(inspect.signature(kernel.py_func).parameters) == ("which", "generation", "w", "do_move", "inputs")


def test_a_generation_evaluates_and_moves_as_the_swarms_public_steps_do():
    """One generation of the team kernel against the pieces it fuses, called by name
    elsewhere: its costs are cost.swarm_cost's (eq. 8 with P and Q, the keep-clear terms,
    the obstacles) and its move is move()'s with the agent's Bounds, c1, c2 and the draws
    of the robot's stream for the tick and generation. P != Q, c1 != c2 and every pair of
    bounds differ, so any two inputs handed over in each other's place change the result."""
    from broker_free_sim.cost import swarm_cost
    sc, agent = _agent_in_its_first_round("corridor", {"mpc.P": [0.3, 0.2, 0.01], "mpc.Q": [0.1, 0.05, 0.002],
                                                        "swarm.c1": 1.5, "swarm.c2": 2.5,
                                                        "safety.min_separation": 0.5})  # robots start 0.3 apart
    inputs = agent._inputs
    assert not np.allclose(inputs.P, inputs.Q) and inputs.c1 != inputs.c2
    rng = np.random.default_rng(3)
    b = agent.bounds
    fresh = cpso.initial_swarm([], b.lo, b.hi, sc.swarm.particles, init_key(3))
    fresh.v = rng.uniform(-b.vmax[:, None], b.vmax[:, None], fresh.x.shape)
    a = agent.arrays
    a.x[0], a.v[0], a.pbest[0], a.pbest_cost[0], a.best[0] = fresh.x, fresh.v, fresh.pbest, fresh.pbest_cost, 0
    g = 5
    cpso.robot_generations(np.array([0]), np.array([g]), np.array([0.7]), np.array([True]), *inputs)

    avoided = agent.cost_context()[1]
    args = (agent._pose, fresh.x.T, sc.mpc.prediction_dt, agent._ref, agent.offset, sc.mpc.P, sc.mpc.Q,
            agent.neighbour_states(), agent.nb_offsets)
    costs = swarm_cost(*args, sc.safety, avoided)
    assert (costs > swarm_cost(*args) + 1.0).all()  # the keep-clear terms take part
    np.testing.assert_allclose(a.pbest_cost[0], costs, rtol=1e-13)
    cpso.update_bests(fresh, costs)
    assert (a.best[0], a.costs[0, g - 1]) == (fresh.best, fresh.gbest_cost)
    cpso.move(fresh, 0.7, 1.5, 2.5, b, move_key(sc.seed, g, robot=0, tick=0))
    np.testing.assert_array_equal(a.x[0], fresh.x)
    np.testing.assert_array_equal(a.v[0], fresh.v)
