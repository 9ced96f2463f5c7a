"""Batched, compiled episodes: many policies x many trajectories in one call.

The kernels call the plants' and policies' scalar ``@njit`` functions, so
the physics is defined once. Every random draw is
``uniform01(key, episode, step, purpose)`` (its per-episode part hoisted
out of the step loop): an episode's trajectory depends
only on the rollout key and its global episode index, never on the batch
it runs in or the thread that runs it.

An episode returns its total reward and its number of steps (the terminal
step included); fitness and metrics are derived from those in
:mod:`mcsps_ros.core.problems`. Recording (states, commands, applied force
or torque, rewards per step) is optional and costs memory of
``episodes x (max_steps + 1) x state_dim`` floats.
"""

import functools
import math

import llvmlite.binding as llvm
import numpy as np
from numba import literally, njit, prange

from .plants import (ACRO_INITIAL_STATE, CAR_THRUST, acrobot_step_trig, acrobot_trig, mountain_car_initial_state,
                     mountain_car_step, pendulum_force, pendulum_initial_state, pendulum_step)
from .plants import acrobot_in_goal
from .policies import acrobot_torque_trig, gibbs_choice, gibbs_rbf_action, rbf_factor, rbf_scale, softmax_weights
from .policies import acrobot_angle_exponent, acrobot_lqr_torque, acrobot_squash
from .rng import PURPOSE_ACTION, PURPOSE_NOISE, stream_base, stream_uniform
from .vmath import vexp

PENDULUM_ID = 0
MOUNTAIN_CAR_ID = 1

# A lane loop reads and writes a dozen arrays that numba cannot mark as distinct, so LLVM must check at run
# time that they do not overlap; its default limit on such checks is far below what the loops need and it
# would leave them scalar. The checks run once per loop over the lanes, not per lane. (Process-wide LLVM
# options: they only let more loops vectorise; they change no result, as no fast-math flag is set.)
llvm.set_option("", "-runtime-memory-check-threshold=1024")
llvm.set_option("", "-vectorize-memory-check-threshold=1024")


@njit(cache=True)
def gibbs_episode(plant_id, params, s0, s1, centres0, centres1, inv_two_sigma_sq, low, span, key, episode,
                  max_steps, record, states, commands, applied, rewards, scratch, vector=False):
    """One pendulum (``plant_id`` 0) or mountain-car (1) episode from ``(s0, s1)`` under the Gibbs RBF policy.

    Returns ``(total_reward, steps)``. With ``record`` it fills
    ``states[0..steps]`` (start state first), ``commands[0..steps-1]`` (the
    action), ``applied[0..steps-1]`` (N for the pendulum, thrust for the car)
    and ``rewards[0..steps-1]``.
    """
    if record:
        states[0, 0] = s0
        states[0, 1] = s1
    action_stream = stream_base(key, episode, PURPOSE_ACTION)
    noise_stream = stream_base(key, episode, PURPOSE_NOISE)
    total = 0.0
    steps = 0
    while steps < max_steps:
        u = stream_uniform(action_stream, steps)
        action = gibbs_rbf_action(params, s0, s1, centres0, centres1, inv_two_sigma_sq, low, span, u, scratch,
                                  vector)
        if plant_id == PENDULUM_ID:
            force = pendulum_force(action, stream_uniform(noise_stream, steps))
            s0, s1, reward, done = pendulum_step(s0, s1, force, vector)
        else:
            force = CAR_THRUST * action
            s0, s1, reward, done = mountain_car_step(s0, s1, action, vector)
        total += reward
        if record:
            states[steps + 1, 0] = s0
            states[steps + 1, 1] = s1
            commands[steps] = action
            applied[steps] = force
            rewards[steps] = reward
        steps += 1
        if done:
            break
    return total, steps


@njit(cache=True, inline="always")
def gibbs_start_state(plant_id, starts, given_starts, idx, key, episode):
    """Start state of flat episode ``idx`` (episode ``episode`` of rollout ``key``): row ``idx`` of ``starts``
    if ``given_starts``, else the plant's counter-based draw."""
    if given_starts:
        return starts[idx, 0], starts[idx, 1]
    if plant_id == PENDULUM_ID:
        return pendulum_initial_state(key, episode)
    return mountain_car_initial_state(key, episode)


@njit(cache=True, error_model="numpy", inline="always")
def acrobot_hopeless(total, steps_left, cutoff):
    """Whether an episode, ``total`` steps in the goal box and ``steps_left`` to go, cannot end above ``cutoff``.

    Even in the goal box for every step left it ends at ``total + steps_left``. A swarm
    discards the estimate of a new position that does not beat its personal best (the plant is
    deterministic, so the best's stored estimate is exact): such an episode may stop here, and the
    swarm's history is the same (``docs/kernels.md``, "Hopeless acrobot episodes stop early").
    """
    return total + steps_left <= cutoff


@njit(cache=True)
def acrobot_episode(params, trig1, trig2, m3, m4, inv_two_s_sq, gain, max_steps, record, states, commands, applied,
                    rewards, scratch, cutoff, vector=False):
    """One acrobot episode from (3pi/2, 0, 0, 0); deterministic. Returns ``(total_reward, steps)``.

    ``cutoff``: the episode stops after the first step from which it can no longer end above it
    (:func:`acrobot_hopeless`; ``-inf``: never); its total is then the steps in the goal box so far,
    at most ``cutoff``. ``vector``: sin, cos, exp and tanh from :mod:`mcsps_ros.core.vmath` in the
    policy and the step.
    """
    literally(vector)  # one compilation per maths: the libm code has no maths branch left in its loops
    th1, th2, dth1, dth2 = ACRO_INITIAL_STATE
    if record:
        states[0, 0] = th1
        states[0, 1] = th2
        states[0, 2] = dth1
        states[0, 3] = dth2
    total = 0.0
    steps = 0
    while steps < max_steps:
        s1, c1, s2, c2 = acrobot_trig(th1, th2, vector)
        torque = acrobot_torque_trig(params, th1, th2, dth1, dth2, s1, c1, s2, c2, trig1, trig2, m3, m4,
                                     inv_two_s_sq, gain, scratch, vector)
        th1, th2, dth1, dth2, reward, done = acrobot_step_trig(th1, th2, dth1, dth2, s1, c1, s2, c2, torque)
        total += reward
        if record:
            states[steps + 1, 0] = th1
            states[steps + 1, 1] = th2
            states[steps + 1, 2] = dth1
            states[steps + 1, 3] = dth2
            commands[steps] = torque
            applied[steps] = torque
            rewards[steps] = reward
        steps += 1
        if done or acrobot_hopeless(total, max_steps - steps, cutoff):
            break
    return total, steps


def gibbs_batch(plant_id, params, episodes, starts, centres0, centres1, inv_two_sigma_sq, low, span, keys,
                max_steps, record, totals, steps, states, commands, applied, rewards, vector=False):
    """Episodes ``episodes[p, m]`` of policy ``params[p]`` under rollout key ``keys[p]``, in parallel.

    Fills ``totals`` and ``steps``. A key per row lets one call serve
    requests of several runs (trials in lockstep, :mod:`mcsps_ros.core.lockstep`).

    Start states are drawn from the counters unless ``starts`` has one row
    per episode (row p * M + m). With ``record``, episode p * M + m is
    recorded in row p * M + m of ``states``, ``commands``, ``applied`` and ``rewards``;
    otherwise those are 1-row placeholders. Runs :func:`gibbs_batch_kernel` of the plant and maths.
    """
    gibbs_batch_kernel(int(plant_id), bool(vector))(
        params, episodes, starts, centres0, centres1, inv_two_sigma_sq, low, span, keys, max_steps, record, totals,
        steps, states, commands, applied, rewards)


# A kernel's compile-time constants are closure variables: numba freezes them into the code, so each
# plant and maths compiles into a dispatcher of its own, on its first call, and a run compiles only what
# it uses (a flag passed as an argument compiled every branch of it). numba's disk cache keys a closure
# by its variables' values too, so each one is cached under its own entry.
@functools.cache
def gibbs_batch_kernel(plant_id, vector):
    """The compiled :func:`gibbs_batch` of plant ``plant_id`` (0 pendulum, 1 mountain car) with ``vector``
    maths or libm's: a numba dispatcher, made on the first request (``plant_id`` int, ``vector`` bool)."""

    @njit(cache=True, parallel=True)
    def batch(params, episodes, starts, centres0, centres1, inv_two_sigma_sq, low, span, keys, max_steps, record,
              totals, steps, states, commands, applied, rewards):
        n_pol, n_traj = episodes.shape
        given_starts = starts.shape[0] == n_pol * n_traj
        for i in prange(n_pol * n_traj):
            idx = np.int64(i)  # prange indices may be unsigned; keep integer arithmetic signed
            p = idx // n_traj
            m = idx - p * n_traj
            episode = episodes[p, m]
            key = keys[p]
            s0, s1 = gibbs_start_state(plant_id, starts, given_starts, idx, key, episode)
            r = idx if record else 0
            scratch = np.empty(centres0.shape[0] * centres1.shape[0] + centres1.shape[0])
            totals[p, m], steps[p, m] = gibbs_episode(
                plant_id, params[p], s0, s1, centres0, centres1, inv_two_sigma_sq, low, span, key, episode,
                max_steps, record, states[r], commands[r], applied[r], rewards[r], scratch, vector)

    return batch


def acrobot_batch(params, trig1, trig2, m3, m4, inv_two_s_sq, gain, max_steps, record, totals, steps, states,
                  commands, applied, rewards, cutoffs, vector=False):
    """One (deterministic) acrobot episode per row of ``params``, in parallel (recording as in gibbs_batch).

    ``cutoffs[p]``: :func:`acrobot_episode`'s cutoff of row ``p`` (``-inf`` runs it whole). Runs
    :func:`acrobot_batch_kernel` of the maths.
    """
    acrobot_batch_kernel(bool(vector))(params, trig1, trig2, m3, m4, inv_two_s_sq, gain, max_steps, record, totals,
                                       steps, states, commands, applied, rewards, cutoffs)


@functools.cache
def acrobot_batch_kernel(vector):
    """The compiled :func:`acrobot_batch` with ``vector`` maths or libm's (see :func:`gibbs_batch_kernel`)."""

    @njit(cache=True, parallel=True)
    def batch(params, trig1, trig2, m3, m4, inv_two_s_sq, gain, max_steps, record, totals, steps, states, commands,
              applied, rewards, cutoffs):
        for i in prange(params.shape[0]):
            p = np.int64(i)
            r = p if record else 0
            scratch = np.empty(trig2.shape[1] + m3.shape[0] + m4.shape[0])
            totals[p], steps[p] = acrobot_episode(params[p], trig1, trig2, m3, m4, inv_two_s_sq, gain, max_steps,
                                                  record, states[r], commands[r], applied[r], rewards[r], scratch,
                                                  cutoffs[p], vector)

    return batch


# --------------------------------------------------------------------------
# Structure of arrays: many episodes side by side in SIMD lanes
# --------------------------------------------------------------------------
LANES = 256  # episodes advanced together per thread (the lane arrays stay in L1/L2)
# With vector maths the Gibbs lane loops run over whole blocks of this many lanes: LLVM vectorises them
# 8 doubles at a time, and a partial block would run as a scalar remainder loop, slower than an idle lane.
# (With libm maths the maths calls stay scalar and the loops are not padded.) It changes no result.
LANE_BLOCK = 8


@njit(cache=True, error_model="numpy", inline="always")
def _lane_action(q, s0, s1, low0, low1, span0, span1, c00, c01, c02, c10, c11, c12, inv_two_sigma_sq,
                 u, vector):
    """:func:`~mcsps_ros.core.policies.gibbs_rbf_action` for the 3 x 3 grid, without its loops and scratch array.

    ``q`` holds the 30 parameters as a tuple (an array argument would cost reference counting inside
    the lane loop, which stops LLVM vectorising it). The same scalar functions in the same order
    (features of axis 1 first, logits accumulated in feature order), so the same bits; a lane loop
    calling it has no inner loop and vectorises.
    """
    x0 = rbf_scale(s0, low0, span0)
    x1 = rbf_scale(s1, low1, span1)
    t0 = rbf_factor(x1, c10, inv_two_sigma_sq, vector)
    t1 = rbf_factor(x1, c11, inv_two_sigma_sq, vector)
    t2 = rbf_factor(x1, c12, inv_two_sigma_sq, vector)
    a0 = q[0]
    a1 = q[10]
    a2 = q[20]
    e = rbf_factor(x0, c00, inv_two_sigma_sq, vector)
    phi = e * t0
    a0 += q[1] * phi
    a1 += q[11] * phi
    a2 += q[21] * phi
    phi = e * t1
    a0 += q[2] * phi
    a1 += q[12] * phi
    a2 += q[22] * phi
    phi = e * t2
    a0 += q[3] * phi
    a1 += q[13] * phi
    a2 += q[23] * phi
    e = rbf_factor(x0, c01, inv_two_sigma_sq, vector)
    phi = e * t0
    a0 += q[4] * phi
    a1 += q[14] * phi
    a2 += q[24] * phi
    phi = e * t1
    a0 += q[5] * phi
    a1 += q[15] * phi
    a2 += q[25] * phi
    phi = e * t2
    a0 += q[6] * phi
    a1 += q[16] * phi
    a2 += q[26] * phi
    e = rbf_factor(x0, c02, inv_two_sigma_sq, vector)
    phi = e * t0
    a0 += q[7] * phi
    a1 += q[17] * phi
    a2 += q[27] * phi
    phi = e * t1
    a0 += q[8] * phi
    a1 += q[18] * phi
    a2 += q[28] * phi
    phi = e * t2
    a0 += q[9] * phi
    a1 += q[19] * phi
    a2 += q[29] * phi
    w0, w1, w2 = softmax_weights(a0, a1, a2, vector)
    action = gibbs_choice(w0, w1, w2, u)
    return action


@njit(cache=True, error_model="numpy")
def _start_lane(i, idx, plant_id, episodes, starts, given_starts, n_traj, keys, s0, s1, pol, ep, base_a, base_n,
                step, total):
    """Load flat episode ``idx`` (row p * M + m, rollout key ``keys[p]``) into lane ``i``."""
    p = idx // n_traj
    episode = episodes[p, idx - p * n_traj]
    key = keys[p]
    a, b = gibbs_start_state(plant_id, starts, given_starts, idx, key, episode)
    s0[i] = a
    s1[i] = b
    pol[i] = p
    ep[i] = idx
    base_a[i] = stream_base(key, episode, PURPOSE_ACTION)
    base_n[i] = stream_base(key, episode, PURPOSE_NOISE)
    step[i] = 0
    total[i] = 0.0


@njit(cache=True, error_model="numpy")
def _move_lane(j, i, s0, s1, done, total, pol, ep, step, base_a, base_n, lane_params):
    """Copy lane ``j`` of the Gibbs lane arrays into slot ``i``."""
    s0[i] = s0[j]
    s1[i] = s1[j]
    done[i] = done[j]
    total[i] = total[j]
    pol[i] = pol[j]
    ep[i] = ep[j]
    step[i] = step[j]
    base_a[i] = base_a[j]
    base_n[i] = base_n[j]
    for k in range(lane_params.shape[0]):  # a loop: a slice assignment compiles numba's shape checks
        lane_params[k, i] = lane_params[k, j]


# Recorded Gibbs lanes keep each lane's last steps on a tape of this many entries per lane and copy a
# lane's run of entries into its episode's rows when the episode ends or the tape is full: runs of
# consecutive stores, where a copy of every step into up to 256 rows touched 5 x 256 pages per step
# (docs/kernels.md, "Recording in lanes", for the figures, and for tapes of 16 to 256 entries: 64 is
# within 2 % of the best and much faster than 16). A compile-time constant: the lane loop's stores then
# have a known stride, and LLVM vectorises it (with a length chosen at run time it did not). The tapes
# are entry-major, tape[entry, lane]: a step's stores are contiguous, where lane-major ones were a
# scatter, which AVX2 has no instruction for (4-12 % faster recorded lanes there, docs/kernels.md).
TAPE_STEPS = 64


@njit(cache=True, error_model="numpy", inline="always")
def _flush_lane(i, last_entry, tape_from, ep, step, tape_s0, tape_s1, tape_act, tape_frc, tape_rew, states,
                commands, applied, rewards):
    """Copy lane ``i``'s tape entries ``tape_from[i]..last_entry`` into its episode's row ``ep[i]``.

    Entry ``last_entry`` is the lane's latest step, which took it to ``step[i]`` steps; entry k is step
    t = step[i] - 1 - (last_entry - k): its action, force and reward at t, its post-step state at t + 1.
    """
    row = ep[i]
    t = step[i] - 1 - (last_entry - tape_from[i])
    for k in range(tape_from[i], last_entry + 1):
        states[row, t + 1, 0] = tape_s0[k, i]
        states[row, t + 1, 1] = tape_s1[k, i]
        commands[row, t] = tape_act[k, i]
        applied[row, t] = tape_frc[k, i]
        rewards[row, t] = tape_rew[k, i]
        t += 1


def _gibbs_lanes_of(pendulum):
    """:func:`gibbs_lanes` of the pendulum (``pendulum`` True) or the mountain car.

    The plant is a closure variable: numba then prunes the other plant's lane loop before it types the
    function, where a plant argument (even a literal one) left both loops for LLVM to compile. One
    definition of the lanes serves both plants.
    """

    @njit(cache=True, error_model="numpy")
    def gibbs_lanes(plant_id, params, episodes, starts, centres0, centres1, inv_two_sigma_sq, low, span, keys,
                    max_steps, first, last, lanes, totals, steps, vector, record, states, commands, applied, rewards):
        """Flat episodes ``first..last-1`` of a batch, ``lanes`` at a time in structure-of-arrays form.

        Each step runs the lanes through the same scalar functions as
        :func:`gibbs_episode`, in the same order (features, logits in feature
        order, softmax weights, toss, plant step), written as loops over lanes
        so that LLVM vectorises them; a lane whose episode has ended takes the
        next episode of the range. Every lane's arithmetic is that of the scalar
        kernel, so each episode's total and steps are the scalar kernel's bits.
        With ``record``, each step's post-step state, action, applied force and
        reward go to the lane's tape (``TAPE_STEPS`` entries) in the lane loop;
        a lane's run of entries is copied into row p * M + m of the per-step
        arrays, laid out as :func:`gibbs_batch` records them, when its episode
        ends, when it moves to another slot, and when the tape is full.
        """
        literally(vector)  # compile each maths separately: the choice folds away inside the lane loops
        literally(record)  # likewise: without recording, the lane loops are those of the unrecorded kernel
        n_traj = episodes.shape[1]
        given_starts = starts.shape[0] == episodes.size
        w = min(lanes, last - first)
        block = LANE_BLOCK if vector else 1
        width = -(-w // block) * block  # idle lanes pad the loops to whole vectors
        s0 = np.zeros(width)
        s1 = np.zeros(width)
        done = np.zeros(width, dtype=np.bool_)
        total = np.zeros(width)
        pol = np.zeros(width, dtype=np.int64)
        ep = np.zeros(width, dtype=np.int64)
        step = np.zeros(width, dtype=np.int64)
        base_a = np.zeros(width, dtype=np.uint64)
        base_n = np.zeros(width, dtype=np.uint64)
        tape_len = TAPE_STEPS if record else 1
        # Recording: per step and lane the post-step state, action, applied force and reward (docstring).
        tape_s0 = np.zeros((tape_len, width))
        tape_s1 = np.zeros((tape_len, width))
        tape_act = np.zeros((tape_len, width))
        tape_frc = np.zeros((tape_len, width))
        tape_rew = np.zeros((tape_len, width))
        tape_from = np.zeros(width, dtype=np.int64)  # a lane's first entry not yet copied
        tb = 0  # the tape entry this step writes
        n_par = params.shape[1]
        lane_params = np.zeros((n_par, width))  # lane-major copy: the lane loops read it contiguously
        nxt = first
        for i in range(w):
            _start_lane(i, nxt, plant_id, episodes, starts, given_starts, n_traj, keys, s0, s1, pol, ep, base_a,
                        base_n, step, total)
            if record:
                states[nxt, 0, 0] = s0[i]
                states[nxt, 0, 1] = s1[i]
            for k in range(n_par):
                lane_params[k, i] = params[pol[i], k]
            nxt += 1
        active = w  # lanes 0..active-1 hold live episodes; the rest are idle
        low0, low1, span0, span1 = low[0], low[1], span[0], span[1]
        c00, c01, c02 = centres0[0], centres0[1], centres0[2]
        c10, c11, c12 = centres1[0], centres1[1], centres1[2]
        while active > 0:
            # Lane loops (one per plant, so that no branch is left inside): vectorised by LLVM. They run over
            # the live lanes rounded up to whole blocks.
            looped = -(-active // block) * block
            if pendulum:
                for i in range(looped):
                    q = (lane_params[0, i], lane_params[1, i], lane_params[2, i], lane_params[3, i], lane_params[4, i],
                         lane_params[5, i], lane_params[6, i], lane_params[7, i], lane_params[8, i], lane_params[9, i],
                         lane_params[10, i], lane_params[11, i], lane_params[12, i], lane_params[13, i],
                         lane_params[14, i], lane_params[15, i], lane_params[16, i], lane_params[17, i],
                         lane_params[18, i], lane_params[19, i], lane_params[20, i], lane_params[21, i],
                         lane_params[22, i], lane_params[23, i], lane_params[24, i], lane_params[25, i],
                         lane_params[26, i], lane_params[27, i], lane_params[28, i], lane_params[29, i])
                    action = _lane_action(q, s0[i], s1[i], low0, low1, span0, span1, c00, c01, c02, c10, c11, c12,
                                          inv_two_sigma_sq, stream_uniform(base_a[i], step[i]), vector)
                    force = pendulum_force(action, stream_uniform(base_n[i], step[i]))
                    n0_, n1_, r, d = pendulum_step(s0[i], s1[i], force, vector)
                    s0[i] = n0_
                    s1[i] = n1_
                    total[i] += r
                    done[i] = d
                    step[i] += 1
                    if record:
                        tape_s0[tb, i] = n0_
                        tape_s1[tb, i] = n1_
                        tape_act[tb, i] = action
                        tape_frc[tb, i] = force
                        tape_rew[tb, i] = r
            else:
                for i in range(looped):
                    q = (lane_params[0, i], lane_params[1, i], lane_params[2, i], lane_params[3, i], lane_params[4, i],
                         lane_params[5, i], lane_params[6, i], lane_params[7, i], lane_params[8, i], lane_params[9, i],
                         lane_params[10, i], lane_params[11, i], lane_params[12, i], lane_params[13, i],
                         lane_params[14, i], lane_params[15, i], lane_params[16, i], lane_params[17, i],
                         lane_params[18, i], lane_params[19, i], lane_params[20, i], lane_params[21, i],
                         lane_params[22, i], lane_params[23, i], lane_params[24, i], lane_params[25, i],
                         lane_params[26, i], lane_params[27, i], lane_params[28, i], lane_params[29, i])
                    action = _lane_action(q, s0[i], s1[i], low0, low1, span0, span1, c00, c01, c02, c10, c11, c12,
                                          inv_two_sigma_sq, stream_uniform(base_a[i], step[i]), vector)
                    n0_, n1_, r, d = mountain_car_step(s0[i], s1[i], action, vector)
                    s0[i] = n0_
                    s1[i] = n1_
                    total[i] += r
                    done[i] = d
                    step[i] += 1
                    if record:
                        tape_s0[tb, i] = n0_
                        tape_s1[tb, i] = n1_
                        tape_act[tb, i] = action
                        tape_frc[tb, i] = CAR_THRUST * action
                        tape_rew[tb, i] = r
            # Scalar pass: finished lanes report and take the next episode; when none is left, the last live
            # lane moves into the finished one's slot, so the live lanes stay in front and the lane loops
            # shrink with them (a lane's arithmetic does not depend on its slot).
            i = np.int64(0)  # not the literal 0: the calls below would compile for that type too
            while i < active:
                if not (done[i] or step[i] == max_steps):
                    i += 1
                    continue
                idx = ep[i]
                p = idx // n_traj
                totals[p, idx - p * n_traj] = total[i]
                steps[p, idx - p * n_traj] = step[i]
                if record:
                    _flush_lane(i, tb, tape_from, ep, step, tape_s0, tape_s1, tape_act, tape_frc, tape_rew, states,
                                commands, applied, rewards)
                    tape_from[i] = tb + 1  # the slot's next episode starts at the next entry
                if nxt < last:
                    _start_lane(i, nxt, plant_id, episodes, starts, given_starts, n_traj, keys, s0, s1, pol, ep,
                                base_a, base_n, step, total)
                    if record:
                        states[nxt, 0, 0] = s0[i]
                        states[nxt, 0, 1] = s1[i]
                    for k in range(n_par):
                        lane_params[k, i] = params[pol[i], k]
                    nxt += 1
                    i += 1
                    continue
                active -= 1
                if i < active:  # slot i takes lane `active`, which this pass has still to check
                    if record:  # its steps so far go to its row first: its tape column is left behind
                        _flush_lane(active, tb, tape_from, ep, step, tape_s0, tape_s1, tape_act, tape_frc, tape_rew,
                                    states, commands, applied, rewards)
                    _move_lane(active, i, s0, s1, done, total, pol, ep, step, base_a, base_n, lane_params)
            if record:
                if tb == tape_len - 1:  # tape full: every live lane's run goes to its row, the tape restarts
                    for i in range(active):
                        _flush_lane(i, tb, tape_from, ep, step, tape_s0, tape_s1, tape_act, tape_frc, tape_rew,
                                    states, commands, applied, rewards)
                        tape_from[i] = 0
                    tb = 0
                else:
                    tb += 1
            for i in range(active, looped):  # idle lanes step harmlessly from rest
                s0[i] = 0.0
                s1[i] = 0.0
                step[i] = 0
    return gibbs_lanes


gibbs_lanes_pendulum = _gibbs_lanes_of(True)
gibbs_lanes_mountain_car = _gibbs_lanes_of(False)


def gibbs_lanes_batch(plant_id, params, episodes, starts, centres0, centres1, inv_two_sigma_sq, low, span, keys,
                      max_steps, lanes, chunks, totals, steps, vector, record, states, commands, applied, rewards):
    """:func:`gibbs_batch` in structure-of-arrays form: ``chunks`` ranges of episodes in parallel.

    ``keys[p]`` is the rollout key of row p and recording is laid out as in :func:`gibbs_batch`. Runs
    :func:`gibbs_lanes_kernel` of the plant, maths and recording.
    """
    gibbs_lanes_kernel(int(plant_id), bool(vector), bool(record))(
        params, episodes, starts, centres0, centres1, inv_two_sigma_sq, low, span, keys, max_steps, lanes, chunks,
        totals, steps, states, commands, applied, rewards)


@functools.cache
def gibbs_lanes_kernel(plant_id, vector, record):
    """The compiled :func:`gibbs_lanes_batch` of plant ``plant_id``, ``vector`` maths or libm's, recording
    or not: a numba dispatcher made on the first request (see :func:`gibbs_batch_kernel`). Each calls
    :func:`gibbs_lanes` with the three as constants, so it compiles one lane loop of one kind."""

    @njit(cache=True, parallel=True)
    def batch(params, episodes, starts, centres0, centres1, inv_two_sigma_sq, low, span, keys, max_steps, lanes,
              chunks, totals, steps, states, commands, applied, rewards):
        n = episodes.size
        for c in prange(chunks):
            first = np.int64(c) * n // chunks
            last = (np.int64(c) + 1) * n // chunks
            if last <= first:
                continue
            if plant_id == PENDULUM_ID:  # a constant: numba keeps one branch
                gibbs_lanes_pendulum(plant_id, params, episodes, starts, centres0, centres1, inv_two_sigma_sq, low,
                                     span, keys, max_steps, first, last, lanes, totals, steps, vector, record, states,
                                     commands, applied, rewards)
            else:
                gibbs_lanes_mountain_car(plant_id, params, episodes, starts, centres0, centres1, inv_two_sigma_sq,
                                         low, span, keys, max_steps, first, last, lanes, totals, steps, vector, record,
                                         states, commands, applied, rewards)

    return batch


# --------------------------------------------------------------------------
# The acrobot in lanes
# --------------------------------------------------------------------------
# Acrobot episodes per block, a compile-time constant (see acrobot_lanes): their 257 x 32 lane-major
# parameters (66 kB) stay near L1. Measured faster than 16, 64 or 128.
ACRO_LANES = 32
# LLVM's interleave count for the acrobot lane loops (see acrobot_rollout_lanes): each loop body is a
# long dependent chain (sin, then exp; the polynomial steps), and 4 vectors in flight per iteration
# hide its latency. Measured 10.7-11.9 M steps/s without, 12.7-12.8 M with (64-lane blocks, one core,
# CPU time on a loaded machine).
ACRO_INTERLEAVE = 4


@njit(cache=True, error_model="numpy", inline="always")
def _exp(x, vector):
    """e**x from libm or :func:`~mcsps_ros.core.vmath.vexp`, as
    :func:`~mcsps_ros.core.policies.acrobot_angle_factor` takes it."""
    return vexp(x) if vector else math.exp(x)


@njit(cache=True, error_model="numpy", inline="always")
def _inner4(lane_params, j, i, f4):
    """acrobot_torque_trig's ``inner`` for lane ``i``: (((0 + p_j f4_0) + p_j+1 f4_1) + ...) over 4 centres."""
    inner = 0.0
    inner += lane_params[j, i] * f4[0, i]
    inner += lane_params[j + 1, i] * f4[1, i]
    inner += lane_params[j + 2, i] * f4[2, i]
    inner += lane_params[j + 3, i] * f4[3, i]
    return inner


@njit(cache=True, error_model="numpy", inline="always")
def _load_acrobot_lane(i, p, params, lane_params, th1, th2, dth1, dth2, total, left, max_steps, policy, cut,
                       cutoffs):
    # Lane i starts policy p's episode from the initial state.
    for k in range(params.shape[1]):
        lane_params[k, i] = params[p, k]
    th1[i], th2[i], dth1[i], dth2[i] = ACRO_INITIAL_STATE
    total[i] = 0.0
    left[i] = max_steps
    policy[i] = p
    cut[i] = cutoffs[p]


@njit(cache=True, error_model="numpy")
def acrobot_lanes(params, trig1, trig2, m3, m4, inv_two_s_sq, gain, max_steps, first, last, totals, steps, cutoffs,
                  vector):
    """Acrobot episodes of policies ``first..last-1``, ``ACRO_LANES`` at a time, side by side in lanes.

    The same IEEE operations in the same order as :func:`acrobot_episode`
    (:func:`~mcsps_ros.core.plants.acrobot_trig`, then
    :func:`~mcsps_ros.core.policies.acrobot_torque_trig` and
    :func:`~mcsps_ros.core.plants.acrobot_step_trig`, whose scalar ``@njit`` pieces are
    inlined here), written as loops whose innermost loop runs over the lanes
    so that LLVM vectorises them: the state's sines and cosines, per-axis RBF factors (``f1..f4``, axis by
    axis), then ``acc`` from the bias over the grid in the scalar order
    (``inner`` from 0.0 over the last axis, its 4 centres written out; the
    third axis's 4 too), then the torque (LQR and 2 tanh both computed, the
    goal box selects: the branch of the scalar policy) and the step. Needs 4
    centres on axes 3 and 4 (the paper's grid); fills ``totals[p]`` and
    ``steps[p]``.

    A lane's episode ends after ``max_steps`` steps, when its step reports
    ``done`` (the acrobot never does) or once :func:`acrobot_hopeless` holds
    for ``cutoffs[p]``, as :func:`acrobot_episode` stops; the lane then
    starts the next policy's episode (policies start lowest cutoff first),
    so lanes run episodes of different lengths side by side. With no cutoff
    (``-inf``) all of a block's episodes start and end together.

    The lane arrays have rows of the constant length ``ACRO_LANES`` and every
    lane loop runs over all of them (a constant trip count: no remainder
    loop; an idle lane, with no policy left to start, runs on uncounted).
    Call it through :func:`acrobot_rollout_lanes`.
    """
    literally(vector)  # compile each maths separately: the choice folds away inside the lane loops
    if trig2.shape[1] != 4 or m3.shape[0] != 4 or m4.shape[0] != 4:
        raise ValueError("acrobot_lanes needs 4 centres on axes 2, 3 and 4")
    W = ACRO_LANES
    n1 = trig1.shape[1]
    n2 = trig2.shape[1]
    n_par = params.shape[1]
    th1 = np.empty(W)
    th2 = np.empty(W)
    dth1 = np.empty(W)
    dth2 = np.empty(W)
    total = np.empty(W)
    # Steps left as a float64: whole numbers, exact; an int64 counter would need a conversion per
    # lane for acrobot_hopeless, which AVX2 has no packed instruction for.
    left = np.empty(W)
    live = np.empty(W, dtype=np.bool_)
    ended = np.empty(W, dtype=np.bool_)
    cut = np.empty(W)
    policy = np.empty(W, dtype=np.int64)
    acc = np.empty(W)
    sin1 = np.empty(W)  # acrobot_trig of the pre-step state, shared by the policy and the step
    cos1 = np.empty(W)
    sin2 = np.empty(W)
    cos2 = np.empty(W)
    f1 = np.empty((n1, W))
    f2 = np.empty((n2, W))
    f3 = np.empty((4, W))
    f4 = np.empty((4, W))
    lane_params = np.empty((n_par, W))  # lane-major: the innermost loops read it contiguously
    g0, g1, g2, g3 = gain[0], gain[1], gain[2], gain[3]
    inv0, inv1, inv2, inv3 = inv_two_s_sq[0], inv_two_s_sq[1], inv_two_s_sq[2], inv_two_s_sq[3]
    # Policies start in the order of their cutoffs, lowest first: a high cutoff stops its episode early
    # (from step max_steps - cutoff on), so the episodes that end the call are short ones, and few lanes
    # idle at its end. An episode's bits do not depend on its lane or start.
    order = first + np.argsort(cutoffs[first:last], kind="mergesort")
    following = 0  # the next policy to start: order[following]
    for i in range(W):
        if following < order.size:
            _load_acrobot_lane(i, order[following], params, lane_params, th1, th2, dth1, dth2, total, left, max_steps,
                               policy, cut, cutoffs)
            following += 1
            live[i] = True
        else:
            # Idle from the start: a zero policy from the initial state, uncounted.
            for k in range(n_par):
                lane_params[k, i] = 0.0
            th1[i], th2[i], dth1[i], dth2[i] = ACRO_INITIAL_STATE
            total[i] = 0.0
            left[i] = max_steps
            cut[i] = math.inf
            live[i] = False
    active = min(W, last - first)
    while active > 0:
        for i in range(W):
            sin1[i], cos1[i], sin2[i], cos2[i] = acrobot_trig(th1[i], th2[i], vector)
        # RBF factors of the pre-step state, one axis at a time (acrobot_torque_trig's scratch and e1).
        # The angle factors in two passes (exponent, then exp): the same operations, and two short
        # loops that keep their constants in registers run faster than one long one.
        for a in range(n1):
            cc, sc = trig1[0, a], trig1[1, a]
            for i in range(W):
                f1[a, i] = acrobot_angle_exponent(sin1[i], cos1[i], cc, sc, inv0)
            for i in range(W):
                f1[a, i] = _exp(f1[a, i], vector)
        for a in range(n2):
            cc, sc = trig2[0, a], trig2[1, a]
            for i in range(W):
                f2[a, i] = acrobot_angle_exponent(sin2[i], cos2[i], cc, sc, inv1)
            for i in range(W):
                f2[a, i] = _exp(f2[a, i], vector)
        for a in range(4):
            c = m3[a]
            for i in range(W):
                f3[a, i] = rbf_factor(dth1[i], c, inv2, vector)
        for a in range(4):
            c = m4[a]
            for i in range(W):
                f4[a, i] = rbf_factor(dth2[i], c, inv3, vector)
        # acc = p0 + sum over (a, bb, c) of ((e1 e2) e3) inner, in acrobot_torque_trig's order.
        for i in range(W):
            acc[i] = lane_params[0, i]
        j = 1
        for a in range(n1):
            for i in range(W):
                e1 = f1[a, i]
                s = acc[i]
                for bb in range(4):
                    e12 = e1 * f2[bb, i]
                    s += e12 * f3[0, i] * _inner4(lane_params, j + 16 * bb, i, f4)
                    s += e12 * f3[1, i] * _inner4(lane_params, j + 16 * bb + 4, i, f4)
                    s += e12 * f3[2, i] * _inner4(lane_params, j + 16 * bb + 8, i, f4)
                    s += e12 * f3[3, i] * _inner4(lane_params, j + 16 * bb + 12, i, f4)
                acc[i] = s
            j += 64
        # Torque (the goal box picks LQR or 2 tanh: a select, not a branch) and the plant step.
        for i in range(W):
            a1, a2, v1, v2 = th1[i], th2[i], dth1[i], dth2[i]
            lqr = acrobot_lqr_torque(a1, a2, v1, v2, g0, g1, g2, g3)
            swing = acrobot_squash(acc[i], vector)
            torque = lqr if acrobot_in_goal(a1, a2, v1, v2) else swing
            n_a1, n_a2, n_v1, n_v2, reward, done = acrobot_step_trig(a1, a2, v1, v2, sin1[i], cos1[i], sin2[i],
                                                                     cos2[i], torque)
            th1[i] = n_a1
            th2[i] = n_a2
            dth1[i] = n_v1
            dth2[i] = n_v2
            on = live[i]
            total[i] = total[i] + reward if on else total[i]
            left[i] = left[i] - 1.0 if on else left[i]
            # Bitwise, not short-circuit: a select the loop vectorises.
            ended[i] = on & (done | (left[i] == 0.0) | acrobot_hopeless(total[i], left[i], cut[i]))
        # Report the episodes that ended; their lanes start the next policies, or go idle.
        for i in range(W):
            if ended[i]:
                totals[policy[i]] = total[i]
                steps[policy[i]] = max_steps - np.int64(left[i])
                if following < order.size:
                    _load_acrobot_lane(i, order[following], params, lane_params, th1, th2, dth1, dth2, total, left,
                                       max_steps, policy, cut, cutoffs)
                    following += 1
                else:
                    live[i] = False
                    active -= 1


def acrobot_lanes_batch(params, trig1, trig2, m3, m4, inv_two_s_sq, gain, max_steps, chunks, totals, steps, cutoffs,
                        vector):
    """:func:`acrobot_batch` without recording, in lanes: ``chunks`` ranges of policies in parallel.

    Runs :func:`acrobot_lanes_kernel` of the maths; call it through :func:`acrobot_rollout_lanes`.
    """
    acrobot_lanes_kernel(bool(vector))(params, trig1, trig2, m3, m4, inv_two_s_sq, gain, max_steps, chunks, totals,
                                       steps, cutoffs)


@functools.cache
def acrobot_lanes_kernel(vector):
    """The compiled :func:`acrobot_lanes_batch` with ``vector`` maths or libm's (see :func:`gibbs_batch_kernel`)."""

    @njit(cache=True, parallel=True)
    def batch(params, trig1, trig2, m3, m4, inv_two_s_sq, gain, max_steps, chunks, totals, steps, cutoffs):
        n = params.shape[0]
        for c in prange(chunks):
            first = np.int64(c) * n // chunks
            last = (np.int64(c) + 1) * n // chunks
            if last <= first:
                continue
            acrobot_lanes(params, trig1, trig2, m3, m4, inv_two_s_sq, gain, max_steps, first, last, totals, steps,
                          cutoffs, vector)

    return batch


def acrobot_rollout_lanes(params, trig1, trig2, m3, m4, inv_two_s_sq, gain, max_steps, chunks, totals, steps, cutoffs,
                          vector):
    """:func:`acrobot_lanes_batch`, compiled (on its first call, unless cached) with LLVM's loop
    interleave count forced to ``ACRO_INTERLEAVE``.

    ``-force-vector-interleave`` is a process-wide LLVM option read while
    LLVM optimises; it is set for this call only and then reset to 0 (LLVM's
    default: its cost model decides), so the other kernels compile as
    before. Interleaving changes the code's shape, not its operations: the
    results are the same bits either way. (A kernel that another thread
    happens to compile meanwhile is interleaved too: speed only.)
    """
    llvm.set_option("", f"-force-vector-interleave={ACRO_INTERLEAVE}")
    try:
        acrobot_lanes_batch(params, trig1, trig2, m3, m4, inv_two_s_sq, gain, max_steps, chunks, totals, steps,
                            cutoffs, vector)
    finally:
        llvm.set_option("", "-force-vector-interleave=0")
