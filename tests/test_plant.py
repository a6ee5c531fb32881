"""The plant's imperfections (broker_free_sim/disturbances.py): seeded by (run seed, robot,
tick), the input delay and the rate limit by hand, the metrics on the truth, and both
runtimes alike with all of them on."""

from __future__ import annotations

import numpy as np
import pytest

from broker_free_sim import scenario
from broker_free_sim.messages import Control
from broker_free_sim.metrics import formation_metrics
from broker_free_sim.plant import Plant
from tests.support import EXACT, SMALL, distributed, inprocess, summary


def control(j, tick, v, omega, n=18):
    plan = np.concatenate([np.full(n // 2, v), np.full(n // 2, omega)])
    return Control(j, tick, v, omega, plan, 0.0, np.zeros((2, n // 2 + 1, 2)))


def run_plant(ticks=20, **ov):
    plant = Plant(scenario.load(None, ov))
    states = []
    for k in range(ticks):
        states.append(plant.states())
        plant.advance({j: control(j, k, 0.5, 0.2 * (j - 1)) for j in range(3)})
    return plant, states


def test_noise_and_mismatch_are_keyed_by_seed_robot_and_tick():
    noisy = {"plant.process_noise": [0.01, 0.02], "plant.measurement_noise": [0.03, 0.04], "plant.mismatch": 0.2}
    a, b, c = run_plant(**noisy), run_plant(**noisy), run_plant(**noisy, seed=1)
    for (pa, sa), (pb, sb) in ((a, b), (a, c)):
        same = np.array_equal(pa.poses, pb.poses) and all(
            np.array_equal(x.pose, y.pose) for s1, s2 in zip(sa, sb) for x, y in zip(s1, s2))
        assert same == (pb is b[0])
    assert not np.array_equal(a[0].actuators.gains[0], a[0].actuators.gains[1])  # one draw per robot
    assert np.all(np.abs(a[0].actuators.gains - 1) <= 0.2)
    rms = a[0].disturbances()
    assert 0.005 < rms["process_noise_rms"][0]["xy"] < 0.03 and 0.02 < rms["measurement_noise_rms"][2]["theta"] < 0.06
    # robot 1's noise at tick 5 does not depend on the other robots, nor on what came before
    two = Plant(scenario.load(None, {**noisy, "robots.count": 5}))
    assert np.array_equal(two.measurement_noise.of(1, 5), a[0].measurement_noise.of(1, 5))


def test_the_input_delay_applies_each_control_k_ticks_later():
    plant = Plant(scenario.load(None, {"plant.input_delay": 2}))
    applied = []
    for k in range(6):
        r = plant.advance({j: control(j, k, 0.1 * (k + 1), -0.1 * (k + 1)) for j in range(3)})
        applied.append(r.inputs[0].tolist())
        assert r.commanded[0].tolist() == pytest.approx([0.1 * (k + 1), -0.1 * (k + 1)])
    np.testing.assert_allclose(applied, [[0, 0], [0, 0], [0.1, -0.1], [0.2, -0.2], [0.3, -0.3], [0.4, -0.4]])


def test_the_rate_limit_binds():
    plant = Plant(scenario.load(None, {"plant.rate_limit": [0.25, 1.0]}))
    seen = [plant.advance({j: control(j, k, 1.0, -3.0) for j in range(3)}).inputs[1].tolist() for k in range(6)]
    np.testing.assert_allclose(seen, [[0.25, -1.0], [0.5, -2.0], [0.75, -3.0], [1.0, -3.0], [1.0, -3.0], [1.0, -3.0]])


def test_the_metrics_and_the_bodies_use_the_truth():
    """With 5 cm of measurement noise the agents are told other poses than the plant keeps;
    the record's poses, e_F and e_T are those of the true poses, and the bodies move as the
    model says from the truth (no mismatch, no process noise)."""
    sc = scenario.load(None, {"plant.measurement_noise": [0.05, 0.05]})
    plant = Plant(sc)
    for k in range(5):
        truth = plant.poses.copy()
        told = np.array([s.pose for s in plant.states()])
        assert np.abs(told - truth).max() > 1e-3
        r = plant.advance({j: control(j, k, 0.3, 0.1) for j in range(3)})
        np.testing.assert_array_equal(r.poses, truth)
        e_t, e_f, _ = formation_metrics(truth, sc.offsets, sc.reference.poses(r.t), sc.neighbours)
        assert (r.e_T, r.e_F) == (e_t, e_f)
        x = truth[:, 0] + 0.1 * np.cos(truth[:, 2]) * 0.3
        np.testing.assert_allclose(plant.poses[:, 0], x, rtol=0, atol=1e-15)


def test_distributed_runs_equal_inprocess_with_every_disturbance_on(tmp_path):
    args = ["paper_tuned", "--duration", "2", *SMALL, *EXACT, "--process-noise", "0.001", "0.002",
            "--measurement-noise", "0.003", "0.003", "--mismatch", "0.1", "--rate-limit", "0.5", "1.0",
            "--input-delay", "1"]
    assert distributed(tmp_path, "d", *args) == inprocess(tmp_path, "i", *args)
    d, i = summary(tmp_path / "d"), summary(tmp_path / "i")
    assert d["plant"] == i["plant"] and d["plant"]["input_delay"] == 1


@pytest.mark.parametrize("raw,field", [
    ({"process_noise": [0.1]}, "plant.process_noise"),
    ({"measurement_noise": [-0.1, 0.0]}, "plant.measurement_noise"),
    ({"mismatch": 1.0}, "plant.mismatch"),
    ({"mismatch": -0.1}, "plant.mismatch"),
    ({"rate_limit": [0.0, 1.0]}, "plant.rate_limit"),
    ({"input_delay": 1.5}, "plant.input_delay"),
    ({"slip": 0.1}, "plant.slip"),
])
def test_every_bad_plant_key_names_its_field(raw, field):
    with pytest.raises(scenario.ScenarioError) as e:
        scenario.from_dict({**scenario.read_tables(None), "plant": raw})
    assert e.value.field == field
