"""Batched, compiled episodes: many policies x many trajectories in one call.

The kernels call the plants' and policies' scalar ``@njit`` functions, so
the physics is defined once. Every random draw is
``uniform01(key, episode, step, purpose)`` (its per-episode part hoisted
out of the step loop): an episode's trajectory depends
only on the rollout key and its global episode index, never on the batch
it runs in or the thread that runs it.

An episode returns its total reward and its number of steps (the terminal
step included); fitness and metrics are derived from those in
:mod:`mcsps_ros.problems`. Recording (states, commands, applied force
or torque, rewards per step) is optional and costs memory of
``episodes x (max_steps + 1) x state_dim`` floats.
"""

import llvmlite.binding as llvm
import numpy as np
from numba import literally, njit, prange

from .plants import (ACRO_INITIAL_STATE, CAR_THRUST, acrobot_step, mountain_car_initial_state, mountain_car_step,
                     pendulum_force, pendulum_initial_state, pendulum_step)
from .policies import acrobot_torque, gibbs_choice, gibbs_rbf_action, rbf_factor, rbf_scale, softmax_weights
from .rng import PURPOSE_ACTION, PURPOSE_NOISE, stream_base, stream_uniform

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


@njit(cache=True)
def acrobot_episode(params, m1, m2, m3, m4, inv_two_s_sq, gain, max_steps, record, states, commands, applied,
                    rewards, scratch):
    """One acrobot episode from (3pi/2, 0, 0, 0); deterministic. Returns ``(total_reward, steps)``."""
    th1, th2, dth1, dth2 = ACRO_INITIAL_STATE
    if record:
        states[0, 0] = th1
        states[0, 1] = th2
        states[0, 2] = dth1
        states[0, 3] = dth2
    total = 0.0
    steps = 0
    while steps < max_steps:
        torque = acrobot_torque(params, th1, th2, dth1, dth2, m1, m2, m3, m4, inv_two_s_sq, gain, scratch)
        th1, th2, dth1, dth2, reward, done = acrobot_step(th1, th2, dth1, dth2, torque)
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
        if done:
            break
    return total, steps


@njit(cache=True, parallel=True)
def gibbs_batch(plant_id, params, episodes, starts, centres0, centres1, inv_two_sigma_sq, low, span, keys,
                max_steps, record, totals, steps, states, commands, applied, rewards, vector=False):
    """Episodes ``episodes[p, m]`` of policy ``params[p]`` under rollout key ``keys[p]``, in parallel.

    Fills ``totals`` and ``steps``. A key per row lets one call serve
    requests of several runs (trials in lockstep, :mod:`mcsps_ros.lockstep`).

    Start states are drawn from the counters unless ``starts`` has one row
    per episode (row p * M + m). With ``record``, episode p * M + m is
    recorded in row p * M + m of ``states``, ``commands``, ``applied`` and ``rewards``;
    otherwise those are 1-row placeholders.
    """
    n_pol, n_traj = episodes.shape
    given_starts = starts.shape[0] == n_pol * n_traj
    for i in prange(n_pol * n_traj):
        idx = np.int64(i)  # prange indices may be unsigned; keep integer arithmetic signed
        p = idx // n_traj
        m = idx - p * n_traj
        episode = episodes[p, m]
        key = keys[p]
        if given_starts:
            s0, s1 = starts[idx, 0], starts[idx, 1]
        elif plant_id == PENDULUM_ID:
            s0, s1 = pendulum_initial_state(key, episode)
        else:
            s0, s1 = mountain_car_initial_state(key, episode)
        r = idx if record else 0
        scratch = np.empty(centres0.shape[0] * centres1.shape[0] + centres1.shape[0])
        totals[p, m], steps[p, m] = gibbs_episode(
            plant_id, params[p], s0, s1, centres0, centres1, inv_two_sigma_sq, low, span, key, episode,
            max_steps, record, states[r], commands[r], applied[r], rewards[r], scratch, vector)


@njit(cache=True, parallel=True)
def acrobot_batch(params, m1, m2, m3, m4, inv_two_s_sq, gain, max_steps, record, totals, steps, states, commands,
                  applied, rewards):
    """One (deterministic) acrobot episode per row of ``params``, in parallel (recording as in gibbs_batch)."""
    for i in prange(params.shape[0]):
        p = np.int64(i)
        r = p if record else 0
        scratch = np.empty(m2.shape[0] + m3.shape[0] + m4.shape[0])
        totals[p], steps[p] = acrobot_episode(params[p], m1, m2, m3, m4, inv_two_s_sq, gain, max_steps, record,
                                              states[r], commands[r], applied[r], rewards[r], scratch)


# --------------------------------------------------------------------------
# Structure of arrays: many episodes side by side in SIMD lanes
# --------------------------------------------------------------------------
LANES = 256  # episodes advanced together per thread (the lane arrays stay in L1/L2)


@njit(cache=True, error_model="numpy", inline="always")
def _lane_action(q, s0, s1, low0, low1, span0, span1, c00, c01, c02, c10, c11, c12, inv_two_sigma_sq,
                 u, vector):
    """:func:`~mcsps_ros.policies.gibbs_rbf_action` for the 3 x 3 grid, without its loops and scratch array.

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
    if given_starts:
        a, b = starts[idx, 0], starts[idx, 1]
    elif plant_id == PENDULUM_ID:
        a, b = pendulum_initial_state(key, episode)
    else:
        a, b = mountain_car_initial_state(key, episode)
    s0[i] = a
    s1[i] = b
    pol[i] = p
    ep[i] = idx
    base_a[i] = stream_base(key, episode, PURPOSE_ACTION)
    base_n[i] = stream_base(key, episode, PURPOSE_NOISE)
    step[i] = 0
    total[i] = 0.0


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
    With ``record``, a scalar pass after each step copies every live lane's
    state, action, applied force and reward into row p * M + m of the
    per-step arrays, laid out as :func:`gibbs_batch` records them.
    """
    literally(vector)  # compile each maths separately: the choice folds away inside the lane loops
    literally(record)  # likewise: without recording, the lane loops are those of the unrecorded kernel
    n_traj = episodes.shape[1]
    given_starts = starts.shape[0] == episodes.size
    n0 = centres0.shape[0]
    n1 = centres1.shape[0]
    stride = 1 + n0 * n1
    w = min(lanes, last - first)
    s0 = np.zeros(w)
    s1 = np.zeros(w)
    done = np.zeros(w, dtype=np.bool_)
    total = np.zeros(w)
    pol = np.zeros(w, dtype=np.int64)
    ep = np.zeros(w, dtype=np.int64)
    step = np.zeros(w, dtype=np.int64)
    base_a = np.zeros(w, dtype=np.uint64)
    base_n = np.zeros(w, dtype=np.uint64)
    live = np.zeros(w, dtype=np.bool_)
    act = np.zeros(w)  # this step's action, applied force and reward per lane (kept when recording)
    frc = np.zeros(w)
    rew = np.zeros(w)
    lane_params = np.zeros((params.shape[1], w))  # lane-major copy: the lane loops read it contiguously
    nxt = first
    for i in range(w):
        _start_lane(i, nxt, plant_id, episodes, starts, given_starts, n_traj, keys, s0, s1, pol, ep, base_a,
                    base_n, step, total)
        if record:
            states[nxt, 0, 0] = s0[i]
            states[nxt, 0, 1] = s1[i]
        lane_params[:, i] = params[pol[i]]
        live[i] = True
        nxt += 1
    active = w
    low0, low1, span0, span1 = low[0], low[1], span[0], span[1]
    c00, c01, c02 = centres0[0], centres0[1], centres0[2]
    c10, c11, c12 = centres1[0], centres1[1], centres1[2]
    pendulum = plant_id == PENDULUM_ID
    while active > 0:
        # Lane loops (one per plant, so that no branch is left inside): vectorised by LLVM.
        if pendulum:
            for i in range(w):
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
                    act[i] = action
                    frc[i] = force
                    rew[i] = r
        else:
            for i in range(w):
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
                    act[i] = action
                    frc[i] = CAR_THRUST * action
                    rew[i] = r
        if record:  # scalar pass: the step just made, into each live lane's episode row
            for i in range(w):
                if live[i]:
                    row = ep[i]
                    t = step[i]
                    states[row, t, 0] = s0[i]
                    states[row, t, 1] = s1[i]
                    commands[row, t - 1] = act[i]
                    applied[row, t - 1] = frc[i]
                    rewards[row, t - 1] = rew[i]
        # Scalar pass: finished lanes report and take the next episode (or go idle).
        for i in range(w):
            if live[i] and (done[i] or step[i] == max_steps):
                idx = ep[i]
                p = idx // n_traj
                totals[p, idx - p * n_traj] = total[i]
                steps[p, idx - p * n_traj] = step[i]
                if nxt < last:
                    _start_lane(i, nxt, plant_id, episodes, starts, given_starts, n_traj, keys, s0, s1, pol, ep,
                                base_a, base_n, step, total)
                    if record:
                        states[nxt, 0, 0] = s0[i]
                        states[nxt, 0, 1] = s1[i]
                    lane_params[:, i] = params[pol[i]]
                    nxt += 1
                else:
                    live[i] = False
                    active -= 1
                    s0[i] = 0.0  # an idle lane keeps stepping harmlessly from rest
                    s1[i] = 0.0


@njit(cache=True, parallel=True)
def gibbs_lanes_batch(plant_id, params, episodes, starts, centres0, centres1, inv_two_sigma_sq, low, span, keys,
                      max_steps, lanes, chunks, totals, steps, vector, record, states, commands, applied, rewards):
    """:func:`gibbs_batch` in structure-of-arrays form: ``chunks`` ranges of episodes in parallel.

    ``keys[p]`` is the rollout key of row p and recording is laid out as in :func:`gibbs_batch`.
    """
    n = episodes.size
    for c in prange(chunks):
        first = np.int64(c) * n // chunks
        last = (np.int64(c) + 1) * n // chunks
        if last <= first:
            continue
        # Constant flags per call of gibbs_lanes: each combination is compiled on its own (literally).
        if vector:
            if record:
                gibbs_lanes(plant_id, params, episodes, starts, centres0, centres1, inv_two_sigma_sq, low, span,
                            keys, max_steps, first, last, lanes, totals, steps, True, True, states, commands,
                            applied, rewards)
            else:
                gibbs_lanes(plant_id, params, episodes, starts, centres0, centres1, inv_two_sigma_sq, low, span,
                            keys, max_steps, first, last, lanes, totals, steps, True, False, states, commands,
                            applied, rewards)
        else:
            if record:
                gibbs_lanes(plant_id, params, episodes, starts, centres0, centres1, inv_two_sigma_sq, low, span,
                            keys, max_steps, first, last, lanes, totals, steps, False, True, states, commands,
                            applied, rewards)
            else:
                gibbs_lanes(plant_id, params, episodes, starts, centres0, centres1, inv_two_sigma_sq, low, span,
                            keys, max_steps, first, last, lanes, totals, steps, False, False, states, commands,
                            applied, rewards)
