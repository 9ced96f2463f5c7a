"""Counter-based random numbers for reproducible, batch-independent rollouts.

Every draw inside a rollout is a pure function of four integers,
``(key, episode, step, purpose)``: the run's 64-bit key (from a numpy
``SeedSequence``), the global episode index, the step index within the
episode and a small integer naming what the number is for. No generator
state is carried between draws, so an episode gives the same trajectory
whether it runs alone, inside a batch of 10,000, on another thread or in
another process.

The hash is SplitMix64's finaliser (Steele, Lea & Flood 2014) applied to a
Weyl-sequence combination of the four counters; its 53 high bits give a
double in [0, 1).
"""

import numpy as np
from numba import njit

from .vmath import bits_as_float

# What a draw is for; part of the counter so that streams never overlap.
PURPOSE_INIT = 0       # initial state, component index added: 0, 1, ...
PURPOSE_ACTION = 16    # the policy's action toss
PURPOSE_NOISE = 17     # actuator noise

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_MIX1 = np.uint64(0xBF58476D1CE4E5B9)
_MIX2 = np.uint64(0x94D049BB133111EB)
_EPISODE_STRIDE = np.uint64(0xD1B54A32D192ED03)
_STEP_STRIDE = np.uint64(0xAEF17502108EF2D9)
_S30 = np.uint64(30)
_S27 = np.uint64(27)
_S31 = np.uint64(31)
_S11 = np.uint64(11)
_TO_UNIT = 1.0 / 9007199254740992.0  # 2**-53
_S26 = np.uint64(26)
_LOW26 = np.uint64((1 << 26) - 1)
_TWO52_BITS = np.uint64(0x4330000000000000)  # the bits of 2**52
_TWO52 = 4503599627370496.0


@njit(cache=True, inline="always")
def to_unit(z):
    """``np.float64(z >> 11) * 2**-53`` for a uint64 ``z``: its 53 high bits as a double in [0, 1).

    The 53-bit integer is converted in two exact halves of 27 and 26 bits (each or-ed into the
    mantissa of 2**52, less 2**52), whose sum is the integer exactly: the same double. x86 has packed
    int64-to-float64 conversions only with AVX-512DQ; on AVX2 LLVM converts lane by lane.
    """
    m = z >> _S11
    hi = bits_as_float(np.int64((m >> _S26) | _TWO52_BITS)) - _TWO52
    lo = bits_as_float(np.int64((m & _LOW26) | _TWO52_BITS)) - _TWO52
    return (hi * 67108864.0 + lo) * _TO_UNIT


@njit(cache=True, inline="always")
def mix64(z):
    """SplitMix64 finaliser: a bijective avalanche of a uint64."""
    z = (z ^ (z >> _S30)) * _MIX1
    z = (z ^ (z >> _S27)) * _MIX2
    return z ^ (z >> _S31)


@njit(cache=True)
def stream_base(key, episode, purpose):
    """The per-episode part of :func:`uniform01`, hashed once per episode and purpose."""
    z = mix64(np.uint64(key) ^ (np.uint64(purpose) * _GOLDEN))
    return mix64(z + np.uint64(episode) * _EPISODE_STRIDE)


@njit(cache=True, inline="always")
def stream_uniform(base, step):
    """``uniform01(key, episode, step, purpose)`` given ``base = stream_base(key, episode, purpose)`` (the
    same bits: :func:`to_unit` gives the double ``uniform01`` converts to, with no int-to-float instruction)."""
    # Cast: an int64 base mixed with uint64 would be promoted to float64.
    z = mix64(np.uint64(base) + np.uint64(step) * _STEP_STRIDE)
    return to_unit(z)


@njit(cache=True)
def uniform01(key, episode, step, purpose):
    """The double in [0, 1) for draw ``(key, episode, step, purpose)``.

    All four arguments are non-negative integers below 2**63 (numba passes
    Python ints as int64). Plain Python may call ``uniform01.py_func`` under
    ``np.errstate(over="ignore")`` (uint64 products wrap by design) and gets
    the same bits. Hot loops hoist :func:`stream_base` out of the step loop;
    this self-contained form is the reference they are tested against.
    """
    z = mix64(np.uint64(key) ^ (np.uint64(purpose) * _GOLDEN))
    z = mix64(z + np.uint64(episode) * _EPISODE_STRIDE)
    z = mix64(z + np.uint64(step) * _STEP_STRIDE)
    return np.float64(z >> _S11) * _TO_UNIT


def rollout_key(seed_sequence):
    """A 63-bit rollout key drawn from a ``numpy.random.SeedSequence``."""
    return int(seed_sequence.generate_state(1, dtype=np.uint64)[0]) >> 1
