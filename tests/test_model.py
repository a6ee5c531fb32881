import math

import numpy as np
import pytest

from broker_free_sim.model import rollout, shift_plan, sincos_increment, step, wrap_angle
from tests.support import hand_rollout


def test_rollout_matches_step_by_step_loop():
    rng = np.random.default_rng(3)
    plans = np.column_stack([rng.uniform(-10, 10, (50, 9)), rng.uniform(-math.pi, math.pi, (50, 9))])
    pose = np.array([0.3, -1.2, 2.9])
    states = rollout(pose, plans, 0.1)
    assert states.shape == (50, 10, 3)
    for p in range(50):
        np.testing.assert_allclose(states[p], hand_rollout(pose, plans[p], 0.1), rtol=0, atol=1e-12)


def test_rollout_of_one_plan_and_the_plant_step_agree():
    plan = np.array([1.0, 2.0, 0.5, -0.3, 0.2, 0.9])
    pose = np.array([0.0, 0.0, 0.4])
    states = rollout(pose, plan, 0.1)
    np.testing.assert_allclose(states[1], step(pose, 1.0, -0.3, 0.1), atol=1e-15)


def test_sincos_polynomial_is_exact_on_the_allowed_range():
    for a in np.linspace(-math.pi, math.pi, 2001):
        s, c = sincos_increment(a)
        assert abs(s - math.sin(a)) < 2e-15 and abs(c - math.cos(a)) < 2e-15


@pytest.mark.parametrize("a, wrapped", [(math.pi, math.pi), (-math.pi, math.pi), (3 * math.pi, math.pi),
                                        (0.5, 0.5), (2 * math.pi + 0.25, 0.25), (-4.0, 2 * math.pi - 4.0)])
def test_wrap_angle_lands_in_minus_pi_to_pi(a, wrapped):
    assert wrap_angle(a) == pytest.approx(wrapped, abs=1e-12)


def test_shift_plan_drops_first_input_of_each_channel_and_repeats_the_last():
    plan = np.array([1.0, 2.0, 3.0, 10.0, 20.0, 30.0])
    np.testing.assert_array_equal(shift_plan(plan), [2.0, 3.0, 3.0, 20.0, 30.0, 30.0])
