"""The random streams of numerics version 2 (broker_free_sim/streams.py): SplitMix64 against
its published answers, keys that depend on every field they are made of, uniforms in their
ranges, and the move's draws taken as documented."""

import numpy as np
from numba import njit

from agents import cpso
from broker_free_sim import streams

# SplitMix64 seeded 0: the first outputs of Vigna's reference splitmix64.c
SPLITMIX64_SEED_0 = [0xE220A8397B1DCDAF, 0x6E789E6AA1B965F4, 0x06C45D188009454F, 0xF88BB8A8724C81EC,
                     0x1B39896A51A8749B]


def test_splitmix64_gives_its_published_outputs():
    assert [int(z) for z in streams.draws(0, 5)] == SPLITMIX64_SEED_0


def test_a_stream_is_splitmix64_seeded_with_its_key():
    """Draw c of the stream keyed k is SplitMix64(k)'s output c + 1: the generator's own
    recurrence (state += GAMMA, output mix64(state)) written out in Python integers."""
    key = int(streams.key(123456789, streams.SWARM_MOVE, 7, 42, 3))
    mask = 2**64 - 1

    def mix(z):
        z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & mask
        z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & mask
        return z ^ (z >> 31)

    state, expected = key, []
    for _ in range(6):
        state = (state + 0x9E3779B97F4A7C15) & mask
        expected.append(mix(state))
    assert [int(z) for z in streams.draws(key, 6)] == expected


def test_every_field_of_a_key_changes_it():
    base = (2**63 - 1, streams.SWARM_MOVE, 95, 599, 100)  # the largest seed the scenario allows
    keys = {int(streams.key(*base))}
    for i in range(5):
        for delta in (1, -1):
            fields = list(base)
            fields[i] += delta
            keys.add(int(streams.key(*fields)))
    assert len(keys) == 11
    assert int(streams.key(0, 1, 0)) != int(streams.key(0, 0, 1))  # the fields' order counts


@njit
def _pairs(key, n):
    out = np.empty((n, 2))
    for c in range(n):
        out[c, 0], out[c, 1] = streams.uniform_pair(streams.absorb(key, c))
    return out


def test_uniforms_lie_in_their_ranges_and_look_uniform():
    key = streams.key(5, streams.SWARM_MOVE, 1, 2, 3)
    u = _pairs(key, 200_000)
    assert (u > 0).all() and (u < 1).all()
    for col in (u[:, 0], u[:, 1]):
        counts = np.histogram(col, bins=20, range=(0, 1))[0]
        chi2 = ((counts - 10_000) ** 2 / 10_000).sum()
        assert chi2 < 50  # chi-square, 19 degrees of freedom: p < 1e-4 beyond 45
    assert abs(np.corrcoef(u[:, 0], u[:, 1])[0, 1]) < 0.01  # the two halves of a draw are not correlated
    z = streams.draws(key, 100_000)
    u53 = (z >> np.uint64(11)).astype(np.float64) * 2.0 ** -53
    assert (u53 >= 0).all() and (u53 < 1).all() and abs(u53.mean() - 0.5) < 0.005


def test_the_move_takes_r1_and_r2_from_draw_i_p_plus_p():
    """Dimension i, particle p of a swarm of P: r1 and r2 are the high and low halves of draw
    i P + p of the move's stream (eq. 3 written out here in numpy)."""
    rng = np.random.default_rng(0)
    d, p = 4, 7
    lo, hi = -np.ones(d), np.ones(d)
    box = cpso.Bounds.of(lo, hi, 0.2)
    s = cpso.initial_swarm([], lo, hi, p, streams.key(1, streams.SWARM_INIT, 0))
    s.v = rng.uniform(-0.1, 0.1, (d, p))
    s.pbest = rng.uniform(-1, 1, (d, p))
    s.best = 3
    x0, v0, gb = s.x.copy(), s.v.copy(), s.pbest[:, 3].copy()
    key = streams.key(1, streams.SWARM_MOVE, 0, 0, 1)
    cpso.move(s, 0.7, 1.5, 2.5, box, key)
    z = streams.draws(key, d * p).reshape(d, p)
    r1 = (z >> np.uint64(32)).astype(np.float64) * 2.0 ** -32 + 2.0 ** -33
    r2 = (z & np.uint64(0xFFFFFFFF)).astype(np.float64) * 2.0 ** -32 + 2.0 ** -33
    v = np.clip(0.7 * v0 + 1.5 * r1 * (s.pbest - x0) + 2.5 * r2 * (gb[:, None] - x0), -box.vmax[:, None],
                box.vmax[:, None])
    np.testing.assert_array_equal(s.v, v)
    np.testing.assert_array_equal(s.x, np.clip(x0 + v, lo[:, None], hi[:, None]))
