"""Cart-pole balancing (Barto, Sutton & Anderson 1983) as an mcsps_ros plug-in plant.

The constants and the equations are those of Gymnasium's ``CartPole-v1``:
gravity 9.8 m/s^2, cart 1.0 kg, pole 0.1 kg, half-length 0.5 m, push 10 N,
tau 0.02 s, explicit Euler (Gymnasium's default ``kinematics_integrator``);
an episode ends when |x| > 2.4 m or |theta| > 12 degrees, or after 500 steps
(reward 1 per step, the last one included, so the return is the episode's
length). Start: every component uniform on [-0.05, 0.05], drawn from the
counters ``uniform01(key, episode, 0, PURPOSE_INIT + i)``.

One difference from Gymnasium: the push is noisy. The force is
``a + NOISE (2 u - 1)`` N, ``a`` in {-10, +10} N, ``u = uniform01(key, episode,
t, PURPOSE_NOISE)``: up to 1 N either way, drawn afresh each step, so that
a policy is judged on more than its start states.

Install it (``pip install examples/cartpole``) and ``train --benchmark
cartpole`` finds it through the entry point ``mcsps_ros.plants``.
"""

import math

import numba

from mcsps_ros.core.plugins import Linear, Plant
from mcsps_ros.core.rng import PURPOSE_INIT, PURPOSE_NOISE, uniform01

GRAVITY = 9.8            # m/s^2
MASS_CART = 1.0          # kg
MASS_POLE = 0.1          # kg
TOTAL_MASS = MASS_POLE + MASS_CART
LENGTH = 0.5             # m, half the pole's length
POLEMASS_LENGTH = MASS_POLE * LENGTH
FORCE_MAG = 10.0         # N
NOISE = 1.0              # N, the push's noise half-width
TAU = 0.02               # s per step
X_LIMIT = 2.4            # m
THETA_LIMIT = 12 * 2 * math.pi / 360  # rad, as Gymnasium computes it
START_HALF_WIDTH = 0.05
MAX_STEPS = 500


@numba.njit(cache=True)
def start(key, episode, state):
    """(x, x_dot, theta, theta_dot), each uniform on [-0.05, 0.05]."""
    for i in range(4):
        state[i] = -START_HALF_WIDTH + 2.0 * START_HALF_WIDTH * uniform01(key, episode, 0, PURPOSE_INIT + i)


@numba.njit(cache=True)
def dynamics(x, x_dot, theta, theta_dot, force):
    """One Euler step of tau under ``force`` (N), Gymnasium's ``CartPole-v1`` expressions in its order."""
    costheta = math.cos(theta)
    sintheta = math.sin(theta)
    temp = (force + POLEMASS_LENGTH * (theta_dot * theta_dot) * sintheta) / TOTAL_MASS
    thetaacc = (GRAVITY * sintheta - costheta * temp) / (
        LENGTH * (4.0 / 3.0 - MASS_POLE * (costheta * costheta) / TOTAL_MASS))
    xacc = temp - POLEMASS_LENGTH * thetaacc * costheta / TOTAL_MASS
    return x + TAU * x_dot, x_dot + TAU * xacc, theta + TAU * theta_dot, theta_dot + TAU * thetaacc


@numba.njit(cache=True)
def step(state, action, key, episode, t, out):
    """Push ``action`` (N, +-10) plus the noise; writes the next state, returns (1.0, terminated)."""
    force = action + NOISE * (2.0 * uniform01(key, episode, t, PURPOSE_NOISE) - 1.0)
    x, x_dot, theta, theta_dot = dynamics(state[0], state[1], state[2], state[3], force)
    out[0] = x
    out[1] = x_dot
    out[2] = theta
    out[3] = theta_dot
    terminated = x < -X_LIMIT or x > X_LIMIT or theta < -THETA_LIMIT or theta > THETA_LIMIT
    return 1.0, terminated


PLANT = Plant(
    name="cartpole",
    description="cart-pole balancing, Gymnasium CartPole-v1's physics with a noisy push",
    state_names=("x", "x_dot", "theta", "theta_dot"),
    state_units=("m", "m/s", "rad", "rad/s"),
    # The box the policy scales the state by (the limits, and speeds an upright run stays within).
    state_low=(-X_LIMIT, -3.0, -THETA_LIMIT, -3.5),
    state_high=(X_LIMIT, 3.0, THETA_LIMIT, 3.5),
    actions=(-FORCE_MAG, FORCE_MAG),
    dt=TAU,
    max_steps=MAX_STEPS,
    start=start,
    step=step,
    policy=Linear(bounds=(-100.0, 100.0)),  # a softmax of linear scores on the scaled state: 10 parameters
    metric="steps",
    # 15 sweeps of 25 particles (775 training trajectories): every one of 30 seeds tried balanced it
    # (final selection, mean of 100 fresh re-test trajectories >= 499.8 of 500 steps).
    protocol=dict(iterations=15, trajectories=1, retest=100, swarm_size=25),
)
