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

import numpy as np
from numba import njit, prange

from .plants import (ACRO_INITIAL_STATE, CAR_THRUST, acrobot_step, mountain_car_initial_state, mountain_car_step,
                     pendulum_force, pendulum_initial_state, pendulum_step)
from .policies import acrobot_torque, gibbs_rbf_action
from .rng import PURPOSE_ACTION, PURPOSE_NOISE, stream_base, stream_uniform

PENDULUM_ID = 0
MOUNTAIN_CAR_ID = 1


@njit(cache=True)
def gibbs_episode(plant_id, params, s0, s1, centres0, centres1, inv_two_sigma_sq, low, span, key, episode,
                  max_steps, record, states, commands, applied, rewards, scratch):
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
        action = gibbs_rbf_action(params, s0, s1, centres0, centres1, inv_two_sigma_sq, low, span, u, scratch)
        if plant_id == PENDULUM_ID:
            force = pendulum_force(action, stream_uniform(noise_stream, steps))
            s0, s1, reward, done = pendulum_step(s0, s1, force)
        else:
            force = CAR_THRUST * action
            s0, s1, reward, done = mountain_car_step(s0, s1, action)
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
def gibbs_batch(plant_id, params, episodes, starts, centres0, centres1, inv_two_sigma_sq, low, span, key,
                max_steps, record, totals, steps, states, commands, applied, rewards):
    """Episodes ``episodes[p, m]`` of policy ``params[p]``, in parallel; fills ``totals`` and ``steps``.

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
            max_steps, record, states[r], commands[r], applied[r], rewards[r], scratch)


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
