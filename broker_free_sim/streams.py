"""Random streams keyed by what they serve: the draws of numerics version 2.

Every draw the controllers' compiled kernels make is a pure function of the run's seed
and of what it serves: draw c of the stream keyed (seed, purpose, robot, tick,
generation). No draw depends on the order in which the robots run, on the thread or the
process that runs them, or on how many draws came before it, so the same scenario and
seed give the same run in every runtime and process layout, however the robots are
grouped into processes and however a process splits them over its threads.

The generator is SplitMix64 (Steele, Lea and Flood, "Fast splittable pseudorandom number
generators", OOPSLA 2014; the reference is Vigna's splitmix64.c): output n >= 1 of
SplitMix64 seeded s is mix64(s + n GAMMA). Used as a keyed hash:

    absorb(k, f) = mix64(k + (f + 1) GAMMA)           SplitMix64 seeded k, output f + 1
    key          = absorb(absorb(absorb(absorb(seed, purpose), robot), tick), generation)
    draw(key, c) = absorb(key, c)                     c = 0, 1, 2, ...

so a stream is the SplitMix64 sequence seeded with its key, and a key is a chain of them.
Known answers (tests/test_streams.py): SplitMix64 seeded 0 gives 0xE220A8397B1DCDAF,
0x6E789E6AA1B965F4, 0x06C45D188009454F, 0xF88BB8A8724C81EC, 0x1B39896A51A8749B.

Why SplitMix64 and not Philox4x32-10 (Salmon et al. 2011), measured on the 2-core
development machine inside the swarm's move (100 particles x 18 dimensions, r1 and r2
for each, numba, no fastmath): SplitMix64 added 0.9 us to a move of 0.7 us, Philox4x32-10
(verified against Random123's known answers) 3.2 us even unrolled and vectorised, as
much as a third of a whole generation; numpy's PCG64, drawn in Python as numerics 1 did,
cost 10 us. Integer arithmetic is exact, so a vectorised hash gives the same bits as a
scalar one on every machine.

Uniforms. The move's r1 and r2 (eq. 3) are 32-bit uniforms, the high and the low half of
one draw: u = (m + 1/2) / 2^32 for the half m, in (0, 1), a step of 2.3e-10, far finer
than any effect on a swarm. One hash then serves two uniforms, which halves the draws'
cost on machines whose vector units lack a 64-bit multiply (AVX2); on AVX-512 the two
cost the same. Positions drawn once a control step (the initial swarm) take 53 bits:
u = (z >> 11) / 2^53, in [0, 1), numpy's own construction.

Purposes (the key's second word) are the constants below. Streams that are not on the
compiled hot path keep numpy generators keyed with numpy.random.SeedSequence by what they
serve: the link model's verdicts (faults.py: seed, sender, receiver, epoch), the plant's
noise and mismatch (disturbances.py: seed, purpose, robot, tick), the initial jitter of
the start poses (scenario.py) and central-opt's random starts (agents/central.py).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from broker_free_sim import NUMERICS  # noqa: F401 -- the version these streams are part of

SWARM_INIT = 1  # a swarm's uniform particles at the start of a control step: key (seed, robot, tick, 0)
SWARM_MOVE = 2  # r1, r2 of the move after generation g: key (seed, robot, tick, g)
TEAM = 2**32  # the "robot" of a swarm over the whole team's joint plan (central-pso)

GAMMA = np.uint64(0x9E3779B97F4A7C15)  # SplitMix64's increment: 2^64 over the golden ratio, odd
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_LOW = np.uint64(0xFFFFFFFF)
_S30, _S27, _S31, _S32, _S11 = (np.uint64(s) for s in (30, 27, 31, 32, 11))
_ONE = np.uint64(1)
_HALF_ULP32 = 2.0 ** -33
_SCALE32 = 2.0 ** -32
_SCALE53 = 2.0 ** -53


@njit(cache=True, inline="always")
def mix64(z):
    """SplitMix64's finaliser (Stafford's mix 13): a bijection of the 64-bit words."""
    z = (z ^ (z >> _S30)) * _M1
    z = (z ^ (z >> _S27)) * _M2
    return z ^ (z >> _S31)


@njit(cache=True, inline="always")
def absorb(key, field):
    """Output field + 1 of SplitMix64 seeded `key` (both taken as uint64)."""
    return mix64(np.uint64(key) + (np.uint64(field) + _ONE) * GAMMA)


@njit(cache=True, inline="always")
def stream_key(seed, purpose, robot, tick, generation):
    """The key of one stream: (seed, purpose, robot, tick, generation) chained through absorb."""
    return absorb(absorb(absorb(absorb(seed, purpose), robot), tick), generation)


@njit(cache=True, inline="always")
def uniform_pair(z):
    """Two 32-bit uniforms in (0, 1) from one draw: its high half, its low half."""
    return (np.float64(z >> _S32) * _SCALE32 + _HALF_ULP32, np.float64(z & _LOW) * _SCALE32 + _HALF_ULP32)


@njit(cache=True, inline="always")
def uniform53(z):
    """A 53-bit uniform in [0, 1) from one draw."""
    return np.float64(z >> _S11) * _SCALE53


@njit(cache=True)
def _draws(key, n):
    out = np.empty(n, np.uint64)
    for c in range(n):
        out[c] = absorb(key, c)
    return out


@njit(cache=True)
def _key(seed, purpose, robot, tick, generation):
    return stream_key(np.uint64(seed), np.uint64(purpose), np.uint64(robot), np.uint64(tick), np.uint64(generation))


def key(seed: int, purpose: int, robot: int, tick: int = 0, generation: int = 0) -> np.uint64:
    """stream_key from Python (the kernels chain it themselves), as a np.uint64: a Python int
    of 2^63 or more would reach a kernel as an int64 and overflow."""
    return np.uint64(_key(np.uint64(seed), np.uint64(purpose), np.uint64(robot), np.uint64(tick),
                          np.uint64(generation)))


def draws(stream: int | np.uint64, n: int) -> np.ndarray:
    """The first n draws (uint64) of the stream with this key: SplitMix64 seeded with it."""
    return _draws(np.uint64(stream), n)
