import math

import numpy as np

from broker_free_sim.cost import swarm_cost
from tests.support import hand_rollout


def eq8(pose, plan, dt, ref, offset, P, Q, nb_states, nb_offsets):
    """Direct transcription of eq. 8, one particle, loops only."""
    def err(state, off, k):
        return np.array([ref[k, 0] + off[0] - state[0], ref[k, 1] + off[1] - state[1],
                         math.remainder(ref[k, 2] - state[2], 2 * math.pi)])
    own = hand_rollout(pose, plan, dt)
    j = 0.0
    for k in range(len(ref)):
        e = err(own[k], offset, k)
        j += e @ np.diag(P) @ e
        for s, off in zip(nb_states, nb_offsets):
            d = e - err(s[k], off, k)
            j += d @ np.diag(Q) @ d
    return j


def test_swarm_cost_matches_a_direct_transcription_of_eq8():
    rng = np.random.default_rng(7)
    n_states, dt = 10, 0.1
    plans = np.column_stack([rng.uniform(-1, 1, (40, 9)), rng.uniform(-math.pi, math.pi, (40, 9))])
    pose = np.array([0.1, -0.2, 1.4])
    ref = np.column_stack([rng.normal(size=(n_states, 2)), rng.uniform(-3, 3, n_states)])
    offset = np.array([0.0, 0.0577])
    nb_plans = rng.uniform(-1, 1, (2, 18))
    nb_states = [hand_rollout(np.array([0.0, 0.05 * i, 1.5]), p, dt) for i, p in enumerate(nb_plans)]
    nb_offsets = [np.array([0.05, -0.0289]), np.array([-0.05, -0.0289])]
    P, Q = np.array([0.1, 0.2, 0.3]), np.array([0.4, 0.5, 0.6])
    got = swarm_cost(pose, plans, dt, ref, offset, P, Q, nb_states, nb_offsets)
    want = [eq8(pose, p, dt, ref, offset, P, Q, nb_states, nb_offsets) for p in plans]
    np.testing.assert_allclose(got, want, rtol=1e-10)


def test_cost_without_neighbours_is_the_tracking_term_alone():
    ref = np.zeros((3, 3))
    plans = np.zeros((1, 4))
    pose = np.array([1.0, 0.0, 0.0])  # 1 m from the slot at every predicted state
    got = swarm_cost(pose, plans, 0.1, ref, np.zeros(2), [2.0, 2.0, 2.0], [1.0, 1.0, 1.0], [], [])
    assert got[0] == 3 * 2.0
