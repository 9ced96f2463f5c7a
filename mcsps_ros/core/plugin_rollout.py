"""Compiled episodes of a plug-in plant (:mod:`mcsps_ros.core.plugins`): kernels built from its own functions.

A plug-in gives two ``@numba.njit`` functions, ``start(key, episode, state)``
and ``step(state, action, key, episode, t, out) -> (reward, terminated)``.
:func:`plugin_kernels` closes over them and over the policy family (a
compile-time constant, so numba keeps only that family's branch) and returns
the plug-in's kernels:

* ``batch``: episodes ``episodes[p, m]`` in parallel (``prange``), one at a
  time per thread (:func:`_make_episode`), recorded or not;
* ``lanes_batch``: ``chunks`` ranges of episodes in parallel, each range
  ``lanes`` episodes side by side (a lane whose episode ends takes the next
  one), unrecorded;
* ``command``: the policy's command in one state (the controller, the tests).

Every lane runs the same scalar functions as the one-episode kernel, in the
same order (state scaling, features, logits, softmax weights and toss, or the
tanh squash, then the plant's step), so both kernels give each episode the
same bits (tested). The policy's toss is ``uniform01(key, episode, t,
PURPOSE_ACTION)`` (hoisted as :func:`~mcsps_ros.core.rng.stream_base`), the
package's Gibbs toss; the plant's own draws are its business, from the same
counters.

Policy maths (on the state scaled by ``x_k = (s_k - low_k) / span_k``, the
policy's box: the plug-in's ``state_low``/``state_high``, or ``low = 0``,
``span = 1`` (the state itself) for an RBF family with ``scaled=False``):

* RBF factors, per dimension k and centre c of that dimension:
  ``f_kc = exp(-d^2 / (2 sigma_k^2))`` with ``d = x_k - c``, or for a periodic
  dimension ``d = sin(x_k - c)``, computed as ``sin x_k cos c - cos x_k sin c``
  (:func:`~mcsps_ros.core.policies.acrobot_angle_factor`, the centres' cos and
  sin from libm). Features ``phi_j = ((f_0 f_1) f_2) ...`` over the grid of
  the dimensions' centres (first dimension outer), the product taken in
  dimension order: for two dimensions, the features of
  :func:`mcsps_ros.core.policies.gibbs_rbf_features`, bit for bit.
* Linear features: ``phi_k = 2 x_k - 1`` (the box mapped to [-1, 1]).
* Gibbs (discrete actions ``a_0..a_{n-1}``): logits ``l_i = c_i + sum_j
  w_ij phi_j`` (parameters ``[c_0, w_0., c_1, w_1., ...]``), weights
  ``exp(l_i - max l)`` (exactly 1 at the top) and the toss ``u`` picks the
  first ``i`` with ``u sum(e) <= e_0 + ... + e_i``: for three actions, the
  package's :func:`~mcsps_ros.core.policies.gibbs_choice`.
* Tanh (a continuous command in ``[lo, hi]``): ``mid + half tanh(z)``
  (``half tanh(z)`` when ``mid`` is 0). For the RBF features ``z = c + sum over
  the grid of the first d - 1 dimensions of (f_0 ... f_{d-2}) (sum_c w f_{d-1,c})``:
  the last dimension's weighted sum first, the order of the acrobot's policy
  (:func:`~mcsps_ros.core.policies.acrobot_torque_trig`), which spares one
  product per feature; for the linear ones ``z = c + w . phi``.
* An LQR region (tanh families): in the box ``rlow <= s <= rhigh`` (the raw
  state, inclusive) the command is ``clip(-sum_k K_k (s_k - s*_k), lo, hi)``,
  summed in component order, instead of the tanh: the acrobot's
  :func:`~mcsps_ros.core.policies.acrobot_lqr_torque` in its goal box.

Caching: the three outer kernels are cached on disk by numba under a key of
the plug-in's functions and the family (:class:`_PluginCache`; numba's own key
for a closure changes from process to process), so a later process loads them
instead of compiling them again, and an edited plug-in file compiles anew.
"""

import functools
import hashlib
import inspect
import math
import os

import numpy as np
from numba import njit, prange
from numba.core.caching import FunctionCache

from .policies import acrobot_angle_factor, rbf_factor, rbf_scale
from .rng import PURPOSE_ACTION, stream_base, stream_uniform

# Policy families, the closure constant of the kernels.
GIBBS_RBF = 0
GIBBS_LINEAR = 1
TANH_RBF = 2
TANH_LINEAR = 3


@njit(cache=True, error_model="numpy", inline="always")
def scale_state(state, low, span, x):
    """``x[k] = (state[k] - low[k]) / span[k]`` (:func:`~mcsps_ros.core.policies.rbf_scale`)."""
    for k in range(state.shape[0]):
        x[k] = rbf_scale(state[k], low[k], span[k])


@njit(cache=True, error_model="numpy")
def rbf_axis_factors(x, centres, offsets, inv_two_sigma_sq, periodic, centre_cos, centre_sin, factors):
    """``factors[offsets[k] + c]``: the RBF factor of scaled state ``x[k]`` and centre c of dimension k.

    ``exp(-(x_k - c)^2 / (2 sigma_k^2))``, or on a ``periodic`` dimension ``exp(-sin^2(x_k - c) / (2 sigma_k^2))``
    from ``sin x_k``, ``cos x_k`` and the centre's ``centre_cos``, ``centre_sin`` (the acrobot's angle factor).
    ``centres`` holds every dimension's centres one after the other, dimension k's from ``offsets[k]`` to
    ``offsets[k + 1]``; ``inv_two_sigma_sq[k]`` is ``1 / (2 sigma_k^2)``.
    """
    for k in range(x.shape[0]):
        inv = inv_two_sigma_sq[k]
        if periodic[k]:
            sin_x = math.sin(x[k])
            cos_x = math.cos(x[k])
            for c in range(offsets[k], offsets[k + 1]):
                factors[c] = acrobot_angle_factor(sin_x, cos_x, centre_cos[c], centre_sin[c], inv, False)
        else:
            for c in range(offsets[k], offsets[k + 1]):
                factors[c] = rbf_factor(x[k], centres[c], inv, False)


@njit(cache=True, error_model="numpy")
def rbf_grid(factors, offsets, n_dims, phi):
    """Fill ``phi`` with the products of the first ``n_dims`` dimensions' factors over their grid; returns
    how many (1, with ``phi[0] = 1``, for no dimension).

    The grid's first dimension is outer; each product is ``((f_0 f_1) f_2) ...``, the per-dimension factors
    multiplied in dimension order (for two dimensions the features of
    :func:`~mcsps_ros.core.policies.gibbs_rbf_features`).
    """
    if n_dims == 0:
        phi[0] = 1.0
        return 1
    for c in range(offsets[1] - offsets[0]):
        phi[c] = factors[offsets[0] + c]
    n = offsets[1] - offsets[0]
    for k in range(1, n_dims):
        first = offsets[k]
        n_k = offsets[k + 1] - first
        # Expand in place from the back: entry a of the n so far becomes entries a n_k .. a n_k + n_k - 1.
        for a in range(n - 1, -1, -1):
            prev = phi[a]
            for c in range(n_k - 1, -1, -1):
                phi[a * n_k + c] = prev * factors[first + c]
        n *= n_k
    return n


@njit(cache=True, error_model="numpy", inline="always")
def linear_features(x, phi):
    """``phi[k] = 2 x[k] - 1``: the scaled state on [-1, 1]."""
    for k in range(x.shape[0]):
        phi[k] = 2.0 * x[k] - 1.0


@njit(cache=True, error_model="numpy")
def gibbs_pick(params, phi, n_features, n_actions, e, u):
    """The index of the action that toss ``u`` in [0, 1) picks from the softmax over the logits.

    ``e``: ``n_actions`` floats of scratch (the unnormalised weights).
    """
    stride = 1 + n_features
    top = -math.inf
    for i in range(n_actions):
        logit = params[i * stride]
        for j in range(n_features):
            logit += params[i * stride + 1 + j] * phi[j]
        e[i] = logit
        top = max(top, logit)
    total = 0.0
    for i in range(n_actions):
        e[i] = 1.0 if e[i] == top else math.exp(e[i] - top)
        total += e[i]
    t = u * total
    acc = 0.0
    for i in range(n_actions - 1):
        acc += e[i]
        if t <= acc:
            return i
    return n_actions - 1


@njit(cache=True, error_model="numpy", inline="always")
def tanh_rbf_score(params, prefix, n_prefix, factors, last_first, n_last):
    """``c + sum_a prefix[a] (sum_c w_{a n_last + c} f_{last, c})``: the tanh RBF policy's score.

    ``prefix``: the :func:`rbf_grid` products of all dimensions but the last; ``factors[last_first ..]``
    the last dimension's ``n_last`` factors. The inner sum starts from 0.0 and runs over the last
    dimension's centres, as :func:`~mcsps_ros.core.policies.acrobot_torque_trig` sums.
    """
    z = params[0]
    for a in range(n_prefix):
        inner = 0.0
        for c in range(n_last):
            inner += params[1 + a * n_last + c] * factors[last_first + c]
        z += prefix[a] * inner
    return z


@njit(cache=True, error_model="numpy", inline="always")
def linear_score(params, phi, n_features):
    """``c + w . phi``."""
    z = params[0]
    for j in range(n_features):
        z += params[1 + j] * phi[j]
    return z


@njit(cache=True, error_model="numpy", inline="always")
def tanh_command(z, lo, hi):
    """``mid + half tanh(z)``, a command in [lo, hi]; on a range symmetric about 0, ``half tanh(z)``
    (no ``0 +``: the acrobot's ``2 tanh``, the sign of a zero kept)."""
    mid = 0.5 * (lo + hi)
    half = 0.5 * (hi - lo)
    if mid == 0.0:
        return half * math.tanh(z)
    return mid + half * math.tanh(z)


@njit(cache=True, error_model="numpy", inline="always")
def in_region(state, region_low, region_high):
    """Whether ``region_low[k] <= state[k] <= region_high[k]`` for every component (the LQR region)."""
    for k in range(state.shape[0]):
        if not (region_low[k] <= state[k] <= region_high[k]):
            return False
    return True


@njit(cache=True, error_model="numpy", inline="always")
def lqr_command(state, gain, target, lo, hi):
    """``clip(-sum_k K_k (s_k - s*_k), lo, hi)``, the sum in component order (as
    :func:`~mcsps_ros.core.policies.acrobot_lqr_torque`'s)."""
    acc = gain[0] * (state[0] - target[0])
    for k in range(1, state.shape[0]):
        acc += gain[k] * (state[k] - target[k])
    return min(max(-acc, lo), hi)


class _PluginCache(FunctionCache):
    """numba's disk cache of a kernel closure, keyed by ``salt`` instead of its pickled closure variables.

    numba keys a closure by the pickle of its cells, and a dispatcher pickles with an identifier drawn at
    random in each process (and with the dispatchers its code refers to): a closure over the plug-in's
    functions would never be found again. ``salt`` says what the cells hold: the plug-in's functions (module,
    name and the contents of their source file, so that an edit compiles anew) and the policy family.
    """

    def __init__(self, py_func, salt):
        super().__init__(py_func)
        self._salt = salt

    def _index_key(self, sig, codegen):
        digest = hashlib.sha256
        return (sig, codegen.magic_tuple(), (digest(self._py_func.__code__.co_code).hexdigest(),
                                             digest(self._salt.encode()).hexdigest()))


def _cached(dispatcher, salt):
    """``dispatcher`` (made with ``cache=False``) with a :class:`_PluginCache` of ``salt``."""
    dispatcher._cache = _PluginCache(dispatcher.py_func, salt)
    return dispatcher


def _identity(function):
    """What a plug-in's compiled function is, for :class:`_PluginCache`: its name and its source file's
    contents (not its path: a copy installed elsewhere loads the same kernels)."""
    py_func = function.py_func
    try:
        with open(inspect.getfile(py_func), "rb") as f:
            source = hashlib.sha256(f.read()).hexdigest()
    except (OSError, TypeError):
        source = f"no-source-{os.getpid()}-{id(function)}"  # no file: a key of this process only
    return f"{py_func.__module__}.{py_func.__qualname__}@{source}"


def _named(tag, **options):
    """``numba.njit(**options)`` of a function renamed ``<name>_<tag>``.

    numba names a compiled function's machine code after its qualified name and a counter of the compiling
    process; two plug-ins' kernels compiled in two processes and loaded from the cache into a third could then
    define the same symbol, and the second would call the first's code. The tag (of the plug-in's functions and
    family) keeps every plug-in's names apart.
    """
    def jit(function):
        function.__qualname__ = f"{function.__qualname__}_{tag}"
        return njit(**options)(function)

    return jit


# The policy's arguments after (params, state, u) in every kernel, in this order (PluginPolicy.kernel_args):
# the box (low, span), the RBF centres of every dimension (centres, offsets), their widths, which dimensions
# are periodic and the centres' cos and sin, the discrete actions, the command's range (lo, hi) and the LQR
# region (gain, target, region_low, region_high; empty arrays for none).


@functools.cache
def _make_policy(family):
    rbf = family in (GIBBS_RBF, TANH_RBF)
    gibbs = family in (GIBBS_RBF, GIBBS_LINEAR)

    @_named(f"family{family}", error_model="numpy")
    def policy(params, state, u, low, span, centres, offsets, inv_two_sigma_sq, periodic, centre_cos, centre_sin,
               actions, lo, hi, gain, target, region_low, region_high, x, phi, factors, e):
        """The command in ``state`` for toss ``u``: an action's value, the tanh command or the LQR's."""
        if not gibbs and gain.shape[0] > 0 and in_region(state, region_low, region_high):
            return lqr_command(state, gain, target, lo, hi)
        scale_state(state, low, span, x)
        d = x.shape[0]
        if rbf:
            rbf_axis_factors(x, centres, offsets, inv_two_sigma_sq, periodic, centre_cos, centre_sin, factors)
            if gibbs:
                n = rbf_grid(factors, offsets, d, phi)
                return actions[gibbs_pick(params, phi, n, actions.shape[0], e, u)]
            n_prefix = rbf_grid(factors, offsets, d - 1, phi)
            z = tanh_rbf_score(params, phi, n_prefix, factors, offsets[d - 1], offsets[d] - offsets[d - 1])
            return tanh_command(z, lo, hi)
        linear_features(x, phi)
        if gibbs:
            return actions[gibbs_pick(params, phi, d, actions.shape[0], e, u)]
        return tanh_command(linear_score(params, phi, d), lo, hi)

    return policy


@functools.cache
def plugin_kernels(start, step, family):
    """The kernels of a plug-in's ``start`` and ``step`` with policy ``family``: a :class:`Kernels`.

    Made once per process per (start, step, family); numba compiles each on its first call (or loads it
    from its disk cache).
    """
    salt = f"start {_identity(start)}|step {_identity(step)}|family {family}"
    tag = hashlib.sha256(salt.encode()).hexdigest()[:16]
    policy = _make_policy(family)

    @_named(tag, error_model="numpy")
    def episode(params, key, ep, start_state, given, max_steps, record, states, commands, applied, rewards, low,
                span, centres, offsets, inv_two_sigma_sq, periodic, centre_cos, centre_sin, actions, lo, hi, gain,
                target, region_low, region_high, s, nxt, x, phi, factors, e):
        """One episode; returns ``(total reward, steps)``. ``s``, ``nxt``: state scratch (d floats each)."""
        if given:
            for k in range(s.shape[0]):
                s[k] = start_state[k]
        else:
            start(key, ep, s)
        if record:
            for k in range(s.shape[0]):
                states[0, k] = s[k]
        base_a = stream_base(key, ep, PURPOSE_ACTION)
        total = 0.0
        steps = 0
        while steps < max_steps:
            u = stream_uniform(base_a, steps)
            a = policy(params, s, u, low, span, centres, offsets, inv_two_sigma_sq, periodic, centre_cos, centre_sin,
                       actions, lo, hi, gain, target, region_low, region_high, x, phi, factors, e)
            r, done = step(s, a, key, ep, np.int64(steps), nxt)
            total += r
            for k in range(s.shape[0]):
                s[k] = nxt[k]
            if record:
                for k in range(s.shape[0]):
                    states[steps + 1, k] = s[k]
                commands[steps] = a
                applied[steps] = a
                rewards[steps] = r
            steps += 1
            if done:
                break
        return total, steps

    @_named(tag, parallel=True, error_model="numpy")
    def batch(params, episodes, starts, given, keys, max_steps, record, totals, steps, states, commands, applied,
              rewards, low, span, centres, offsets, inv_two_sigma_sq, periodic, centre_cos, centre_sin, actions, lo,
              hi, gain, target, region_low, region_high, n_features):
        """Episodes ``episodes[p, m]`` of ``params[p]`` under ``keys[p]``, one per thread at a time.

        Start states from ``start``, or with ``given`` row p M + m of ``starts``; recorded into
        row p M + m of the per-step arrays with ``record`` (else they are 1-row placeholders).
        """
        n_pol, n_traj = episodes.shape
        d = low.shape[0]
        for i in prange(n_pol * n_traj):
            idx = np.int64(i)
            p = idx // n_traj
            m = idx - p * n_traj
            r = idx if record else 0
            g = idx if given else 0
            s = np.empty(d)
            nxt = np.empty(d)
            x = np.empty(d)
            phi = np.empty(n_features)
            factors = np.empty(centres.shape[0])
            e = np.empty(max(actions.shape[0], 1))
            totals[p, m], steps[p, m] = episode(
                params[p], keys[p], episodes[p, m], starts[g], given, max_steps, record, states[r], commands[r],
                applied[r], rewards[r], low, span, centres, offsets, inv_two_sigma_sq, periodic, centre_cos,
                centre_sin, actions, lo, hi, gain, target, region_low, region_high, s, nxt, x, phi, factors, e)

    @_named(tag, error_model="numpy", inline="always")
    def start_lane(i, idx, episodes, starts, given, n_traj, keys, s, flat, row, ep_of, key_of, base_a, step_of,
                   total):
        p = idx // n_traj
        ep = episodes[p, idx - p * n_traj]
        if given:
            for k in range(s.shape[1]):
                s[i, k] = starts[idx, k]
        else:
            start(keys[p], ep, s[i])
        flat[i] = idx
        row[i] = p
        ep_of[i] = ep
        key_of[i] = keys[p]
        base_a[i] = stream_base(keys[p], ep, PURPOSE_ACTION)
        step_of[i] = 0
        total[i] = 0.0

    rbf = family in (GIBBS_RBF, TANH_RBF)
    gibbs = family in (GIBBS_RBF, GIBBS_LINEAR)

    @_named(tag, error_model="numpy")
    def lane_commands(active, s, u, lane_params, low, span, centres, offsets, inv_two_sigma_sq, periodic, centre_cos,
                      centre_sin, actions, lo, hi, gain, target, region_low, region_high, xs, phi, fac, logit, top,
                      weight_sum, sin_x, cos_x, command):
        """``command[i]`` of the live lanes 0..active-1: :func:`policy` lane by lane, written as loops over
        the lanes (lane-major arrays, so that LLVM vectorises what has no maths call) in the same order of
        operations, hence the same bits. A lane in the LQR region gets its LQR command in the end (its
        tanh command, computed with the others', is dropped)."""
        d = low.shape[0]
        n_f = phi.shape[0]
        for k in range(d):
            for i in range(active):
                xs[k, i] = rbf_scale(s[i, k], low[k], span[k])
        n = d  # the features the logits or the score sum over
        if rbf:
            for k in range(d):
                inv = inv_two_sigma_sq[k]
                if periodic[k]:
                    for i in range(active):
                        sin_x[i] = math.sin(xs[k, i])
                        cos_x[i] = math.cos(xs[k, i])
                    for c in range(offsets[k], offsets[k + 1]):
                        for i in range(active):
                            fac[c, i] = acrobot_angle_factor(sin_x[i], cos_x[i], centre_cos[c], centre_sin[c], inv,
                                                             False)
                else:
                    for c in range(offsets[k], offsets[k + 1]):
                        for i in range(active):
                            fac[c, i] = rbf_factor(xs[k, i], centres[c], inv, False)
            n_dims = d if gibbs else d - 1  # the tanh's score sums the last dimension first (tanh_rbf_score)
            if n_dims == 0:
                for i in range(active):
                    phi[0, i] = 1.0
                n = 1
            else:
                for c in range(offsets[1] - offsets[0]):
                    for i in range(active):
                        phi[c, i] = fac[offsets[0] + c, i]
                n = offsets[1] - offsets[0]
                for k in range(1, n_dims):
                    first = offsets[k]
                    n_k = offsets[k + 1] - first
                    for a in range(n - 1, -1, -1):
                        for c in range(n_k - 1, -1, -1):
                            for i in range(active):
                                phi[a * n_k + c, i] = phi[a, i] * fac[first + c, i]
                    n *= n_k
        else:
            for k in range(d):
                for i in range(active):
                    phi[k, i] = 2.0 * xs[k, i] - 1.0
        stride = 1 + n_f
        if gibbs:
            n_a = actions.shape[0]
            for i in range(active):
                top[i] = -math.inf
                weight_sum[i] = 0.0
            for a in range(n_a):
                for i in range(active):
                    logit[a, i] = lane_params[a * stride, i]
                for j in range(n_f):
                    for i in range(active):
                        logit[a, i] += lane_params[a * stride + 1 + j, i] * phi[j, i]
                for i in range(active):
                    top[i] = max(top[i], logit[a, i])
            for a in range(n_a):
                for i in range(active):
                    logit[a, i] = 1.0 if logit[a, i] == top[i] else math.exp(logit[a, i] - top[i])
                    weight_sum[i] += logit[a, i]
            for i in range(active):  # the toss: the first action whose cumulative weight reaches u sum(e)
                t = u[i] * weight_sum[i]
                acc = 0.0
                pick = n_a - 1
                for a in range(n_a - 1):
                    acc += logit[a, i]
                    if t <= acc:
                        pick = a
                        break
                command[i] = actions[pick]
            return
        for i in range(active):
            top[i] = lane_params[0, i]
        if rbf:
            last = offsets[d - 1]
            n_last = offsets[d] - last
            for a in range(n):
                for i in range(active):
                    weight_sum[i] = 0.0  # the inner sum over the last dimension (tanh_rbf_score's inner)
                for c in range(n_last):
                    for i in range(active):
                        weight_sum[i] += lane_params[1 + a * n_last + c, i] * fac[last + c, i]
                for i in range(active):
                    top[i] += phi[a, i] * weight_sum[i]
        else:
            for j in range(n):
                for i in range(active):
                    top[i] += lane_params[1 + j, i] * phi[j, i]
        for i in range(active):
            command[i] = tanh_command(top[i], lo, hi)
        if gain.shape[0] > 0:
            for i in range(active):
                if in_region(s[i], region_low, region_high):
                    command[i] = lqr_command(s[i], gain, target, lo, hi)

    @_named(tag, error_model="numpy")
    def lanes(params, episodes, starts, given, keys, max_steps, first, last, width, totals, steps, low, span, centres,
              offsets, inv_two_sigma_sq, periodic, centre_cos, centre_sin, actions, lo, hi, gain, target, region_low,
              region_high, n_features):
        """Flat episodes ``first..last-1``, ``width`` at a time side by side (see the module docstring)."""
        n_traj = episodes.shape[1]
        d = low.shape[0]
        n_par = params.shape[1]
        w = min(width, last - first)
        s = np.zeros((w, d))
        nxt = np.zeros((w, d))
        total = np.zeros(w)
        step_of = np.zeros(w, dtype=np.int64)
        done = np.zeros(w, dtype=np.bool_)
        flat = np.zeros(w, dtype=np.int64)    # the lane's episode: its flat index p M + m,
        row = np.zeros(w, dtype=np.int64)     # its policy's row p,
        ep_of = np.zeros(w, dtype=np.int64)   # its global index
        key_of = np.zeros(w, dtype=np.uint64)  # and its row's key
        base_a = np.zeros(w, dtype=np.uint64)
        lane_params = np.zeros((n_par, w))  # lane-major copy of each lane's policy
        xs = np.zeros((d, w))
        phi = np.zeros((n_features, w))
        fac = np.zeros((centres.shape[0], w))
        logit = np.zeros((max(actions.shape[0], 1), w))
        top = np.zeros(w)
        weight_sum = np.zeros(w)
        sin_x = np.zeros(w)
        cos_x = np.zeros(w)
        u = np.zeros(w)
        command = np.zeros(w)
        nxt_ep = first
        for i in range(w):
            start_lane(i, nxt_ep, episodes, starts, given, n_traj, keys, s, flat, row, ep_of, key_of, base_a,
                       step_of, total)
            for k in range(n_par):
                lane_params[k, i] = params[row[i], k]
            nxt_ep += 1
        active = w
        while active > 0:
            for i in range(active):
                u[i] = stream_uniform(base_a[i], step_of[i])
            lane_commands(active, s, u, lane_params, low, span, centres, offsets, inv_two_sigma_sq, periodic,
                          centre_cos, centre_sin, actions, lo, hi, gain, target, region_low, region_high, xs, phi,
                          fac, logit, top, weight_sum, sin_x, cos_x, command)
            for i in range(active):
                r, dn = step(s[i], command[i], key_of[i], ep_of[i], step_of[i], nxt[i])
                total[i] += r
                done[i] = dn
                step_of[i] += 1
            s, nxt = nxt, s  # every live lane stepped: the next states become the states
            i = np.int64(0)
            while i < active:
                if not (done[i] or step_of[i] == max_steps):
                    i += 1
                    continue
                idx = flat[i]
                p = idx // n_traj
                totals[p, idx - p * n_traj] = total[i]
                steps[p, idx - p * n_traj] = step_of[i]
                if nxt_ep < last:
                    start_lane(i, nxt_ep, episodes, starts, given, n_traj, keys, s, flat, row, ep_of, key_of,
                               base_a, step_of, total)
                    for k in range(n_par):
                        lane_params[k, i] = params[row[i], k]
                    nxt_ep += 1
                    i += 1
                    continue
                active -= 1
                if i < active:  # slot i takes the last live lane, which this pass has still to check
                    for k in range(d):
                        s[i, k] = s[active, k]
                    for k in range(n_par):
                        lane_params[k, i] = lane_params[k, active]
                    total[i] = total[active]
                    step_of[i] = step_of[active]
                    done[i] = done[active]
                    flat[i] = flat[active]
                    row[i] = row[active]
                    ep_of[i] = ep_of[active]
                    key_of[i] = key_of[active]
                    base_a[i] = base_a[active]

    @_named(tag, parallel=True, error_model="numpy")
    def lanes_batch(params, episodes, starts, given, keys, max_steps, width, chunks, totals, steps, low, span, centres,
                    offsets, inv_two_sigma_sq, periodic, centre_cos, centre_sin, actions, lo, hi, gain, target,
                    region_low, region_high, n_features):
        """:func:`batch` unrecorded, in ``chunks`` ranges of lanes run in parallel."""
        n = episodes.size
        for c in prange(chunks):
            first = np.int64(c) * n // chunks
            last = (np.int64(c) + 1) * n // chunks
            if last > first:
                lanes(params, episodes, starts, given, keys, max_steps, first, last, width, totals, steps, low, span,
                      centres, offsets, inv_two_sigma_sq, periodic, centre_cos, centre_sin, actions, lo, hi, gain,
                      target, region_low, region_high, n_features)

    @_named(tag, error_model="numpy")
    def command(params, state, u, low, span, centres, offsets, inv_two_sigma_sq, periodic, centre_cos, centre_sin,
                actions, lo, hi, gain, target, region_low, region_high, n_features):
        """The policy's command in ``state`` for toss ``u``."""
        d = low.shape[0]
        return policy(params, state, u, low, span, centres, offsets, inv_two_sigma_sq, periodic, centre_cos,
                      centre_sin, actions, lo, hi, gain, target, region_low, region_high, np.empty(d),
                      np.empty(n_features), np.empty(centres.shape[0]), np.empty(max(actions.shape[0], 1)))

    return Kernels(*(_cached(k, salt) for k in (batch, lanes_batch, command)), policy)


class Kernels:
    """A plug-in's compiled kernels (see :func:`plugin_kernels`); ``policy`` is the per-step policy function."""

    __slots__ = ("batch", "lanes_batch", "command", "policy")

    def __init__(self, batch, lanes_batch, command, policy):
        self.batch, self.lanes_batch, self.command, self.policy = batch, lanes_batch, command, policy
