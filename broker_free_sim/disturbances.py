"""What makes the plant imperfect (the scenario's `[plant]` table): process and measurement
noise, actuators that differ from the model, rate limits and an input delay. All off by
default: the paper's plant is exact.

  process_noise = [s_xy, s_theta]      Gaussian noise added to each true pose after each
                                       integration step (m, rad per tick)
  measurement_noise = [s_xy, s_theta]  the pose each agent is told (its own, and those of
                                       the robots it senses) is the truth plus Gaussian
                                       noise; the plant and every metric keep the truth
  mismatch = m                         each robot's actuators realise g_v v and g_w omega,
                                       gains drawn per robot in [1 - m, 1 + m]; the
                                       controllers keep predicting with the nominal model
  rate_limit = [dv, domega]            the applied input changes by at most this per tick
  input_delay = K                      the control computed at tick k is applied at tick
                                       k + K; before, the plant holds the input it applied
                                       (standstill at the start); the agents are not told

Every draw comes from a generator keyed by (run seed, what it is for, robot, tick), so a
disturbance is the same in both runtimes and in every run, whatever else happens.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from broker_free_sim.validation import Table

# spawn keys of the plant's draws, apart from the robots' (their ids) and the others of a run
PROCESS, MEASUREMENT, SENSING, GAINS = 2**31 + 10, 2**31 + 11, 2**31 + 12, 2**31 + 13


@dataclass(frozen=True)
class Disturbances:
    process_noise: tuple[float, float] = (0.0, 0.0)
    measurement_noise: tuple[float, float] = (0.0, 0.0)
    mismatch: float = 0.0
    rate_limit: tuple[float, float] | None = None
    input_delay: int = 0

    @property
    def active(self) -> bool:
        return (any(self.process_noise) or any(self.measurement_noise) or self.mismatch > 0
                or self.rate_limit is not None or self.input_delay > 0)

    def to_dict(self) -> dict:
        return {"process_noise": list(self.process_noise), "measurement_noise": list(self.measurement_noise),
                "mismatch": self.mismatch, "rate_limit": None if self.rate_limit is None else list(self.rate_limit),
                "input_delay": self.input_delay}


def parse(t: Table) -> Disturbances:
    d = Disturbances()
    rate = t.get("rate_limit", None)
    out = Disturbances(
        process_noise=t.vector("process_noise", d.process_noise, 2, lo=0.0),
        measurement_noise=t.vector("measurement_noise", d.measurement_noise, 2, lo=0.0),
        mismatch=t.number("mismatch", d.mismatch, lo=0.0, hi=1.0, hi_open=True, why=" (a gain of 1 - m must stay > 0)"),
        rate_limit=None if rate is None else t.vector("rate_limit", rate, 2, lo=0.0, lo_open=True),
        input_delay=t.number("input_delay", d.input_delay, lo=0, hi=1000, integer=True),
    )
    t.close()
    return out


def draw(seed: int, purpose: int, robot: int, tick: int, size) -> np.ndarray:
    """Standard normal draws of one purpose for one robot at one tick."""
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(purpose, robot, tick))).standard_normal(size)


class Noise:
    """Seeded pose noise of one kind (process or measurement), and its realised RMS per robot."""

    def __init__(self, sigma: tuple[float, float], seed: int, purpose: int, robots: int):
        self.scale = np.array([sigma[0], sigma[0], sigma[1]], float)
        self.on = bool(self.scale.any())
        self.seed, self.purpose = seed, purpose
        self.sum2 = np.zeros((robots, 2))  # sum of squared xy distance and heading error
        self.count = np.zeros(robots, np.int64)

    def of(self, robot: int, tick: int) -> np.ndarray:
        """The noise (3,) on robot's pose at tick (zeros when off), tallied."""
        if not self.on:
            return np.zeros(3)
        e = self.scale * draw(self.seed, self.purpose, robot, tick, 3)
        self.sum2[robot] += (e[0] ** 2 + e[1] ** 2, e[2] ** 2)
        self.count[robot] += 1
        return e

    def rms(self) -> list[dict] | None:
        """Per robot, the realised RMS of the xy noise (m) and the heading noise (rad)."""
        if not self.on:
            return None
        n = np.maximum(self.count, 1)[:, None]
        xy, th = np.sqrt(self.sum2 / n).T
        return [{"xy": float(a), "theta": float(b)} for a, b in zip(xy, th)]


class Actuators:
    """Between the commanded inputs and the bodies: the input delay, the rate limit, the
    mismatch gains (drawn once per robot)."""

    def __init__(self, d: Disturbances, robots: int, seed: int):
        self.d = d
        m = d.mismatch
        self.gains = np.ones((robots, 2)) if m == 0 else np.array(
            [1.0 + m * (2.0 * np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(GAINS, j))).random(2) - 1.0)
             for j in range(robots)])
        self.queue: deque[np.ndarray] = deque()
        self.applied = np.zeros((robots, 2))  # the input applied over the last tick (held while delayed)

    def apply(self, commanded: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The input applied this tick (M, 2), after the delay and the rate limit, and what
        the actuators realise of it (the mismatch gains)."""
        d = self.d
        self.queue.append(np.array(commanded, float))
        wanted = self.queue.popleft() if len(self.queue) > d.input_delay else self.applied
        if d.rate_limit is not None:
            step = np.asarray(d.rate_limit, float)
            wanted = np.clip(wanted, self.applied - step, self.applied + step)
        self.applied = np.array(wanted, float)
        return self.applied.copy(), self.applied * self.gains

    def settings(self) -> dict:
        return {**self.d.to_dict(), **({"gains": np.round(self.gains, 6).tolist()} if self.d.mismatch else {})}

