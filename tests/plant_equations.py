"""The plants and policies written out a second time, from docs/benchmarks.md, for the tests.

Plain float math (and numpy for the acrobot's 2x2 solve and its 256 basis
functions), sharing no code with mcsps_ros.core.plants or mcsps_ros.core.policies: every
constant is a literal from benchmarks.md, and where the package takes a
shortcut (Cramer's rule, sin th cos th, separable exponentials) this takes the
textbook route, so an error in either shows as a disagreement.
"""

import math

import numpy as np
import pytest

from mcsps_ros.core.rng import PURPOSE_ACTION, PURPOSE_INIT, PURPOSE_NOISE, uniform01

G = 9.8

# -- inverted pendulum ----------------------------------------------------------------------------------
PENDULUM_MAX_STEPS = 3000


def pendulum_force(action, u):
    """f = 50 (a + 0.1 U[-1, 1]) N, with U[-1, 1] = 2u - 1 for the noise draw u in [0, 1)."""
    return 50.0 * (action + 0.1 * (2.0 * u - 1.0))


def pendulum_next(theta, theta_dot, force):
    """``((theta', theta_dot'), reward, done)`` after one Euler step of tau = 0.1 s."""
    m, cart, l = 2.0, 8.0, 0.5
    alpha = 1.0 / (m + cart)
    acc = ((G * math.sin(theta) - 0.5 * alpha * m * l * math.sin(2.0 * theta) * theta_dot ** 2
            - alpha * math.cos(theta) * force) / (4.0 * l / 3.0 - alpha * m * l * math.cos(theta) ** 2))
    new = (theta + 0.1 * theta_dot, theta_dot + 0.1 * acc)
    fell = abs(new[0]) >= math.pi / 2
    return new, (-1.0 if fell else 0.0), fell


def pendulum_start(u_theta, u_theta_dot):
    """Both components ~ U[-0.1, 0.1] from their two draws."""
    return -0.1 + 0.2 * u_theta, -0.1 + 0.2 * u_theta_dot


# -- mountain car ---------------------------------------------------------------------------------------
CAR_MAX_STEPS = 1500


def car_next(x, x_dot, action):
    """``((x', x_dot'), reward, done)``, in the order benchmarks.md gives."""
    v = min(max(x_dot + 0.001 * action - 0.0025 * math.cos(3.0 * x), -0.07), 0.07)
    new_x = x + v
    if new_x <= -1.2:
        new_x, v = -1.2, 0.0
    if new_x >= 0.5:
        return (0.5, 0.0), 0.0, True
    return (new_x, v), -1.0, False


def car_start(u_x, u_x_dot):
    return -0.75 + 0.5 * u_x, -0.02 + 0.04 * u_x_dot


# -- Gibbs RBF policy -----------------------------------------------------------------------------------
def gibbs_action(params, state, benchmark, u):
    """The action in {-1, 0, 1}: softmax over c_i + sum_j a_ij phi_j, then the toss ``u``."""
    if benchmark == "pendulum":
        s = state
        centres, sigma = ((-math.pi / 4, 0.0, math.pi / 4), (-1.0, 0.0, 1.0)), 1.0
    else:
        s = ((state[0] + 1.2) / 1.7, (state[1] + 0.07) / 0.14)
        centres, sigma = ((0.0, 0.5, 1.0), (0.0, 0.5, 1.0)), 0.3
    phi = [math.exp(-((s[0] - c0) ** 2 + (s[1] - c1) ** 2) / (2.0 * sigma ** 2))
           for c0 in centres[0] for c1 in centres[1]]
    logits = [params[10 * i] + sum(params[10 * i + 1 + j] * phi[j] for j in range(9)) for i in range(3)]
    top = max(logits)
    weights = [math.exp(v - top) for v in logits]
    p0, p1 = weights[0] / sum(weights), weights[1] / sum(weights)
    return -1.0 if u <= p0 else (0.0 if u <= p0 + p1 else 1.0)


# -- acrobot --------------------------------------------------------------------------------------------
ACRO_MAX_STEPS = 2000
ACRO_START = (1.5 * math.pi, 0.0, 0.0, 0.0)
PUBLISHED_LQR_GAIN = (-240.7946, -59.8844, -88.3753, -25.8847)


def wrap(angle, low, high):
    """Into [low, high] by adding or subtracting 2 pi once."""
    if angle < low:
        return angle + 2.0 * math.pi
    if angle > high:
        return angle - 2.0 * math.pi
    return angle


def acrobot_in_goal(th1, th2, dth1, dth2):
    return (math.pi / 4 <= th1 <= 3 * math.pi / 4 and -math.pi / 4 <= th2 <= math.pi / 4
            and abs(dth1) <= math.pi / 2 and abs(dth2) <= math.pi / 2)


def acrobot_next(th1, th2, dth1, dth2, torque):
    """``((th1', th2', dth1', dth2'), reward, done)``: D q_ddot + h + phi = (0, tau) by a linear solve."""
    m1 = m2 = 1.0
    l1, lc1, lc2, i1, i2 = 1.0, 0.5, 0.5, 1.0 / 12.0, 1.0 / 12.0
    d11 = m1 * lc1 ** 2 + m2 * (l1 ** 2 + lc2 ** 2 + 2 * l1 * lc2 * math.cos(th2)) + i1 + i2
    d12 = m2 * (lc2 ** 2 + l1 * lc2 * math.cos(th2)) + i2
    d22 = m2 * lc2 ** 2 + i2
    h1 = -m2 * l1 * lc2 * math.sin(th2) * (dth2 ** 2 + 2 * dth1 * dth2)
    h2 = m2 * l1 * lc2 * math.sin(th2) * dth1 ** 2
    phi2 = m2 * lc2 * G * math.cos(th1 + th2)
    phi1 = (m1 * lc1 + m2 * l1) * G * math.cos(th1) + phi2
    ddth1, ddth2 = np.linalg.solve([[d11, d12], [d12, d22]], [-h1 - phi1, torque - h2 - phi2])
    dt = 0.01
    new = (wrap(th1 + dt * dth1, -math.pi / 2, 1.5 * math.pi), wrap(th2 + dt * dth2, -math.pi, math.pi),
           min(max(dth1 + dt * ddth1, -9 * math.pi), 9 * math.pi),
           min(max(dth2 + dt * ddth2, -4 * math.pi), 4 * math.pi))
    return new, (1.0 if acrobot_in_goal(*new) else 0.0), False


def acrobot_torque(params, state, gain):
    """LQR in the goal box (``gain``: K), else 2 tanh(p0 + sum_j p_j psi_j) over all 256 basis functions."""
    th1, th2, dth1, dth2 = state
    if acrobot_in_goal(*state):
        u = -sum(k * x for k, x in zip(gain, (th1 - math.pi / 2, th2, dth1, dth2)))
        return min(max(u, -2.0), 2.0)
    angles = np.linspace(-math.pi / 4, 3 * math.pi / 4, 4)
    speeds = np.linspace(-9.0, 9.0, 4)
    a1 = np.sin(th1 - angles) ** 2 / (2 * 0.25 ** 2)
    a2 = np.sin(th2 - angles) ** 2 / (2 * 0.25 ** 2)
    a3 = (dth1 - speeds) ** 2 / (2 * 2.25 ** 2)
    a4 = (dth2 - speeds) ** 2 / (2 * 2.25 ** 2)
    # th1 outer ... th2_dot inner: index 64 i + 16 j + 4 k + l.
    exponent = a1[:, None, None, None] + a2[None, :, None, None] + a3[None, None, :, None] + a4[None, None, None, :]
    return 2.0 * math.tanh(params[0] + float(np.dot(params[1:], np.exp(-exponent).ravel())))


# -- a recorded episode, step by step --------------------------------------------------------------------
def check_episode(name, params, key, episode, states, commands, applied, rewards, gain=None):
    """Replay one recorded episode step by step with the equations above.

    From each recorded pre-step state: the policy's command, the applied force or torque, the next
    state, the reward, and that the episode ends exactly at the first termination or at the cap.
    Returns the number of steps checked.
    """
    if name == "acrobot":
        step, cap = acrobot_next, ACRO_MAX_STEPS
        assert tuple(states[0]) == ACRO_START
    else:
        step, cap = (pendulum_next, PENDULUM_MAX_STEPS) if name == "pendulum" else (car_next,
                                                                                          CAR_MAX_STEPS)
        start = pendulum_start if name == "pendulum" else car_start
        # Start state from the counter draws (component k: purpose PURPOSE_INIT + k).
        draws = [uniform01(key, episode, 0, PURPOSE_INIT + k) for k in range(2)]
        np.testing.assert_allclose(states[0], start(*draws), rtol=0, atol=1e-15)
    n = len(rewards)
    assert len(states) == n + 1 and len(commands) == len(applied) == n
    for t in range(n):
        s = tuple(float(v) for v in states[t])
        if name == "acrobot":
            assert commands[t] == pytest.approx(acrobot_torque(params, s, gain), rel=1e-12, abs=1e-12), t
            assert applied[t] == commands[t]
            drive = applied[t]
        else:
            toss = uniform01(key, episode, t, PURPOSE_ACTION)
            assert commands[t] == gibbs_action(params, s, name, toss), t
            if name == "pendulum":
                drive = pendulum_force(commands[t], uniform01(key, episode, t, PURPOSE_NOISE))
                assert applied[t] == pytest.approx(drive, rel=0, abs=1e-12), t
            else:
                drive = commands[t]
                assert applied[t] == pytest.approx(0.001 * drive, rel=0, abs=1e-18), t
        expected, reward, done = step(*s, drive)
        np.testing.assert_allclose(states[t + 1], expected, rtol=1e-12, atol=1e-12, err_msg=f"step {t}")
        assert rewards[t] == reward, t
        assert done == (t == n - 1 and n < cap), (t, n)   # ends at the first termination only
    assert n == cap or done
    return n
