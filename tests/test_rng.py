"""The counter-based generator: pure function of its counters, compiled and plain Python agree."""

import numpy as np

from numba import njit

from mcsps_ros.core.rng import rollout_key, stream_base, stream_uniform, to_unit, uniform01


def test_compiled_and_python_agree_bit_for_bit():
    with np.errstate(over="ignore"):
        for args in [(0, 0, 0, 0), (2**63 - 1, 123456789, 2999, 17), (42, 7, 3, 16)]:
            assert uniform01(*args) == uniform01.py_func(*args)


def test_each_counter_changes_the_draw():
    base = uniform01(1, 2, 3, 16)
    assert len({base, uniform01(2, 2, 3, 16), uniform01(1, 3, 3, 16), uniform01(1, 2, 4, 16),
                uniform01(1, 2, 3, 17)}) == 5
    assert uniform01(1, 2, 3, 16) == base  # no hidden state


def test_draws_look_uniform():
    u = np.array([uniform01(9, e, s, 16) for e in range(200) for s in range(100)])
    assert u.min() >= 0.0 and u.max() < 1.0
    assert abs(u.mean() - 0.5) < 0.01
    assert abs(u.var() - 1 / 12) < 0.002
    hist, _ = np.histogram(u, bins=10, range=(0, 1))
    assert hist.min() > 1800 and hist.max() < 2200


def test_rollout_key_comes_from_the_seed_sequence():
    key = rollout_key(np.random.SeedSequence(5))
    assert key == rollout_key(np.random.SeedSequence(5))
    assert 0 <= key < 2**63
    uniform01(key, 0, 0, 0)  # accepted by the compiled function
    assert rollout_key(np.random.SeedSequence(5)) != rollout_key(np.random.SeedSequence(6))


def test_hoisted_streams_equal_the_reference_draw():
    for key, episode, purpose in [(1, 2, 16), (2**63 - 1, 10**9, 17), (0, 0, 0)]:
        base = np.uint64(stream_base(key, episode, purpose))  # numba returns a Python int
        for step in (0, 1, 2999):
            assert stream_uniform(base, step) == uniform01(key, episode, step, purpose)


@njit
def _to_unit_all(z, out):
    for i in range(z.shape[0]):  # a loop LLVM vectorises, as in the lane kernels
        out[i] = to_unit(z[i])


def test_to_unit_converts_the_53_high_bits_exactly():
    z = np.random.default_rng(4).integers(0, 2**64, 200_000, dtype=np.uint64, endpoint=False)
    z[:6] = [0, 2**11 - 1, 2**11, 2**63 - 1, 2**63, 2**64 - 1]  # 0, the first step, around the sign bit, the top
    out = np.empty(z.size)
    _to_unit_all(z, out)
    np.testing.assert_array_equal(out, (z >> np.uint64(11)).astype(np.float64) * 2.0**-53)
    assert out[0] == 0.0 and out[2] == 2.0**-53 and out[5] == 1.0 - 2.0**-53
