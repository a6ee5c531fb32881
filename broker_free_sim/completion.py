"""Whether a run gets there: completion, its time, and the time the team stood deadlocked.

e_F and e_T say how far the robots are from their slots on average; a swap that ends
half done and one that ends with every robot a millimetre off can share a mean. What a
roboticist asks is whether the task finished and when:

- **completed**: at the last tick every robot is within `safety.complete_within` of its
  slot (reference + offset);
- **time_s**: the first time from which every robot stays within it to the end of the
  run (None: not completed);
- **deadlocked_s**: the time the team stood deadlocked: some robot away from its slot
  (beyond the tolerance), every robot away from its slot at rest (applied speed below
  `REST` x v_max), and at least one of them within reach of a keep-clear term over its
  horizon (another robot's centre within the safety distance plus the way it can drive
  in a horizon, v_max (N - 1) dT, or an obstacle's reach plus the same): stopped by
  keeping clear, not arrived; counted in stretches of at least `STANDSTILL` s (a robot
  that pauses for a tick to let another by is not deadlocked). The horizon, not the next
  tick: robots that plan by stale plans under heavy loss stop farther apart, held by
  where they predict each other to be.

All of it is computed from the plant's true poses, slot errors and applied inputs, the
same in both runtimes (broker_free_sim/runlog.py keeps them).
"""

from __future__ import annotations

import numpy as np

from broker_free_sim.safety import pair_distances, segment_distances

REST = 0.05  # a robot applying less than this share of v_max stands still
STANDSTILL = 1.0  # s: the shortest standstill counted as a deadlock


def completion(slot_errors, poses, speeds, scenario) -> dict:
    """summary.json's `completion` from per-tick slot errors (T, M), poses (T, M, >=2) and
    applied speeds (T, M)."""
    sc, s = scenario, scenario.safety
    within = s.complete_within
    err = np.asarray(slot_errors, float).reshape(-1, sc.robots)
    arrived = err <= within
    all_in = arrived.all(axis=1)
    # the first tick of the run's last stretch with every robot within the tolerance
    out_ticks = np.flatnonzero(~all_in)
    completed = bool(all_in.size and all_in[-1])
    first = int(out_ticks[-1] + 1) if out_ticks.size else 0
    stuck = deadlocked(arrived, np.asarray(poses, float), np.asarray(speeds, float), scenario)
    return {"within_m": within, "completed": completed,
            "time_s": round(first * sc.dt, 9) if completed else None,
            "deadlocked_s": round(int(stuck.sum()) * sc.dt, 9)}


def deadlocked(arrived, poses, speeds, scenario) -> np.ndarray:
    """(T,) bool: the ticks at which the team stands deadlocked (see the module docstring)."""
    sc, s = scenario, scenario.safety
    t = arrived.shape[0]
    out = np.zeros(t, bool)
    if not s.active or t == 0:
        return out
    ahead = sc.mpc.horizon_travel
    at_rest = np.abs(speeds) < REST * sc.mpc.v_max
    away = ~arrived
    candidates = np.flatnonzero(away.any(axis=1) & ~(away & ~at_rest).any(axis=1))
    obstacles = s.kernel_obstacles()
    for k in candidates:
        p = poses[k, :, :2]
        engaged = np.zeros(sc.robots, bool)
        if s.separating and sc.robots > 1:
            engaged |= (pair_distances(p) < s.min_separation + ahead).any(axis=1)
        if s.clearing:
            engaged |= (segment_distances(p, s.obstacles) < obstacles[None, :, 5] + ahead).any(axis=1)
        out[k] = bool((engaged & away[k]).any())
    return long_stretches(out, int(round(STANDSTILL / sc.dt)))


def long_stretches(flags, length: int) -> np.ndarray:
    """flags (T,) bool with only its runs of at least `length` ticks kept."""
    out = np.zeros_like(flags)
    edges = np.flatnonzero(np.diff(np.concatenate([[0], flags.astype(np.int8), [0]])))
    for start, end in zip(edges[::2], edges[1::2]):
        if end - start >= length:
            out[start:end] = True
    return out
