"""The communication-sensitive metrics (closed-loop cost, prediction error) and the
exchange period, by hand and in both runtimes."""

from __future__ import annotations

import math

import numpy as np
import pytest

from broker_free_sim import scenario
from broker_free_sim.messages import Control
from broker_free_sim.plant import Plant
from runtime.inprocess import run_inprocess
from tests.support import EXACT, distributed, inprocess, summary

HAND = {"name": "hand", "duration": 0.3, "dt": 0.1,
        "robots": {"count": 2, "initial_poses": [[0.0, 0.5, 0.0], [0.0, -0.5, 0.0]]},
        "formation": {"offsets": [[0.0, 0.5], [0.0, -0.5]]}, "graph": {"kind": "complete"},
        "reference": {"kind": "line", "start": [0.0, 0.0], "heading": 0.0, "speed": 1.0},
        "mpc": {"horizon": 2, "prediction_dt": 0.1, "P": [1.0, 1.0, 1.0], "Q": [1.0, 1.0, 1.0]}}


def test_closed_loop_cost_and_prediction_error_by_hand():
    """Two robots on their slots of a reference moving at 1 m/s along x, N = 2 (one input).
    Robot 0 drives on (v = 1): its slot errors stay 0. Robot 1 turns on the spot
    (omega = 1): at the second state its error is (0.1, 0, -0.1). J_0 = |e_0 - e_1|^2 = 0.02,
    J_1 = |e_1|^2 + |e_1 - e_0|^2 = 0.04. Robot 0 predicted robot 1 at x = 0.1, 0.2 (it stays
    at x = 0): errors 0.1 and 0.2, mean 0.15; robot 1 predicted robot 0 exactly."""
    plant = Plant(scenario.from_dict(HAND))
    controls = {0: Control(0, 0, 1.0, 0.0, np.array([1.0, 0.0]), 0.0, np.array([[[0.1, -0.5], [0.2, -0.5]]])),
                1: Control(1, 0, 0.0, 1.0, np.array([0.0, 1.0]), 0.0, np.array([[[0.0, 0.5], [0.1, 0.5]]]))}
    record = plant.advance(controls)
    assert math.isclose(record.closed_loop_cost, 0.06, rel_tol=1e-12)
    np.testing.assert_allclose(record.prediction_error, [0.15, 0.0], rtol=0, atol=1e-15)  # links 1->0, 0->1

    # Tick 1, robot 1 silent: it follows its fallback (its one-input plan is used up: standstill),
    # robot 0 is costed against that; nobody's prediction of robot 1's link is judged.
    stay = np.array([[[0.1, -0.5], [0.1, -0.5]]])  # robot 0 predicts robot 1 at x = 0.1; it stands at x = 0
    record = plant.advance({0: Control(0, 1, 1.0, 0.0, np.array([1.0, 0.0]), 0.0, stay)})
    assert record.fallback.tolist() == [0, 1] and record.inputs[1].tolist() == [0.0, 0.0]
    np.testing.assert_allclose(record.prediction_error[0], 0.1, rtol=1e-12)  # robot 1 stands at x = 0
    assert math.isnan(record.prediction_error[1])
    # e_0 = 0 again; e_1 = (0.1, 0, -0.1) then (0.2, 0, -0.1): J_0 = 0.02 + 0.05, J_1 = 2 J_0
    assert math.isclose(record.closed_loop_cost, 3 * 0.07, rel_tol=1e-12)


def test_metrics_csv_and_summary_carry_the_new_metrics(tmp_path):
    sc = scenario.load(None, {"duration": 1.0, "swarm.particles": 10, "swarm.generations": 5})
    result = run_inprocess(sc, tmp_path, quiet=True, plots=False)
    cols = np.genfromtxt(tmp_path / "metrics.csv", delimiter=",", names=True)
    assert cols.dtype.names[:6] == ("tick", "t", "e_T", "e_F", "closed_loop_cost", "prediction_error")
    cost, err = cols["closed_loop_cost"], cols["prediction_error"]
    assert result["closed_loop_cost"] == {"initial": cost[0], "max": cost.max(), "mean_last_half": cost[5:].mean(),
                                         "final": cost[-1]}
    assert result["prediction_error"]["mean_last_half"] == err[5:].mean()
    assert set(result["prediction_error"]["links"]) == {f"{i}->{j}" for j in range(3) for i in range(3) if i != j}


def test_under_total_loss_the_prediction_error_of_the_second_half_is_none(tmp_path):
    """Every neighbour's plan ages out after one horizon (1 s): nothing is predicted in the
    second half, so no mean of it is reported (not the mean over the first second)."""
    sc = scenario.load(None, {"duration": 3.0, "swarm.particles": 10, "swarm.generations": 5,
                              "network.faults.drop": 1.0})
    result = run_inprocess(sc, tmp_path, quiet=True, plots=False)
    err = np.genfromtxt(tmp_path / "metrics.csv", delimiter=",", names=True)["prediction_error"]
    assert not np.isnan(err[:5]).any() and np.isnan(err[15:]).all()
    assert result["prediction_error"]["mean_last_half"] is None and result["prediction_error"]["initial"] == err[0]


@pytest.mark.parametrize("k, rounds", [(1, 21), (5, 5), (20, 2), (7, 4)])
def test_the_exchange_period_sets_the_rounds_per_step(tmp_path, k, rounds):
    """G = 20: bests at generation 0, every K-th, and the last."""
    sc = scenario.load(None, {"duration": 0.5, "swarm.particles": 10, "swarm.generations": 20,
                              "swarm.exchange_every": k})
    result = run_inprocess(sc, tmp_path, quiet=True, plots=False)
    assert result["messages"]["sent"] == 3 * 5 * rounds and result["exchange_every"] == k
    assert result["messages"]["missed"] == 0  # every round but the last waited for all


def test_distributed_run_with_an_exchange_period_equals_inprocess(tmp_path):
    args = ["paper_tuned", "--duration", "2", "--particles", "30", "--generations", "30", "--exchange-every", "10",
            *EXACT]
    assert distributed(tmp_path, "d", *args) == inprocess(tmp_path, "i", *args)
    d = summary(tmp_path / "d")
    assert d["messages"]["sent"] == 3 * 20 * 4 and d["messages"] == summary(tmp_path / "i")["messages"]


def prediction_error(tmp_path, name, **ov) -> float:
    """The mean over seeds 0-3 of the prediction error's mean over the second half (one
    seed's spreads by 10x: 0.6-6e-5 m with every best exchanged, over seeds 0-5)."""
    errors = []
    for seed in range(4):
        sc = scenario.load("paper_tuned", {"duration": 5.0, "swarm.particles": 30, "swarm.generations": 30,
                                           "seed": seed, **ov})
        result = run_inprocess(sc, tmp_path / f"{name}-{seed}", quiet=True, plots=False)
        errors.append(result["prediction_error"]["mean_last_half"])
    return float(np.mean(errors))


def test_prediction_error_rises_with_drops_and_with_the_exchange_period(tmp_path):
    """Measured (means over seeds 0-3): 3.0e-5 m with every best exchanged; 1.3e-4 m with
    K = 10 (4x); 7.6e-4 m with 90 % of them lost (25x)."""
    every = prediction_error(tmp_path, "k1")
    assert prediction_error(tmp_path, "k10", **{"swarm.exchange_every": 10}) > 3 * every
    assert prediction_error(tmp_path, "d90", **{"network.faults.drop": 0.9}) > 10 * every


def test_paper_tuned_converges_and_90_percent_loss_costs_on_every_seed(tmp_path):
    """20 s, full swarm, seeds 0-2: e_F < 1e-3 m (measured ~3e-5); with 90 % of the bests
    lost, e_F and the closed-loop cost lie above every seed's loss-free value."""
    def run(seed, drop):
        sc = scenario.load("paper_tuned", {"duration": 20.0, "seed": seed, "network.faults.drop": drop})
        return run_inprocess(sc, tmp_path / f"{seed}-{drop}", quiet=True, plots=False)

    clean = [run(seed, 0.0) for seed in range(3)]
    lossy = [run(seed, 0.9) for seed in range(3)]
    assert max(s["formation_error"]["mean_last_half"] for s in clean) < 1e-3
    for key in ("formation_error", "closed_loop_cost"):
        assert min(s[key]["mean_last_half"] for s in lossy) > max(s[key]["mean_last_half"] for s in clean), key
