"""The paper's three plants as plug-in specs (:class:`~mcsps_ros.core.plugins.Plant`): one way to define a plant.

``PENDULUM``, ``MOUNTAIN_CAR`` and ``ACROBOT`` are plants of the same kind as
a user's (``docs/own_plant.md``): two ``@numba.njit`` functions each, which
call the single definition of the plant's dynamics in
:mod:`mcsps_ros.core.plants` (start state, noise, step, reward and
termination; no equation is written twice), the paper's policy family with
its centres and widths, its protocol defaults and its metric.
:func:`mcsps_ros.core.plugins.find_plant` returns them for the built-in
names, and ``PluginProblem(name)`` (or ``PluginProblem(PENDULUM)``) runs one
through the generic plug-in kernels of :mod:`mcsps_ros.core.plugin_rollout`,
which give the built-in kernels' episodes bit for bit (libm maths;
``tests/test_paper_plugins.py``). ``make_problem(name)`` keeps building the
built-in problems, whose specialised kernels are the faster route and offer
what plug-ins do not (``--maths vector``, the acrobot's early cutoffs, the
policy gradient, recordings of the applied force).

What the paper's policies need beyond a box-scaled grid of RBFs, and the
spec offers to any plug-in:

* the pendulum's features see the state itself, on centres of their own
  (``GibbsRBF(centres=..., scaled=False)``);
* the acrobot's angle features are ``exp(-sin^2(theta - c) / (2 s^2))``
  (``periodic=(0, 1)``), its widths differ per dimension (``sigma`` one per
  dimension), and inside its goal box an LQR gives the torque
  (:class:`~mcsps_ros.core.plugins.LQRRegion`);
* the pendulum's fitness is the return per step (``fitness="return_per_step"``),
  and the final selection's tolerance and best possible fitness are the
  built-ins' (``selection_tolerance``, ``max_fitness``).

Not kept by a spec: the ``applied`` column of a recorded episode holds the
command the step got (the pendulum's noisy force and the car's thrust are
inside their steps).
"""

import math

import numpy as np
from numba import njit

from . import plants
from .plugins import GibbsRBF, LQRRegion, Plant, TanhRBF
from .policies import _default_acrobot_gain
from .problems import PROTOCOL
from .rng import PURPOSE_NOISE, uniform01


def _protocol(name):
    iterations, trajectories, retest = PROTOCOL[name]
    return {"iterations": iterations, "trajectories": trajectories, "retest": retest, "swarm_size": 25}


# --------------------------------------------------------------------------
# Inverted pendulum (paper section 3.1)
# --------------------------------------------------------------------------
@njit(cache=True)
def pendulum_start(key, episode, state):
    """theta, theta_dot ~ U[-0.1, 0.1] (rad, rad/s): :func:`~mcsps_ros.core.plants.pendulum_initial_state`."""
    theta, theta_dot = plants.pendulum_initial_state(key, episode)
    state[0] = theta
    state[1] = theta_dot


@njit(cache=True)
def pendulum_step(state, action, key, episode, t, out):
    """Action a in {-1, 0, 1}: force 50 (a + 0.1 U[-1, 1]) N with the noise draw ``PURPOSE_NOISE``, then
    :func:`~mcsps_ros.core.plants.pendulum_step` (reward -1 and the end once |theta| >= pi/2)."""
    force = plants.pendulum_force(action, uniform01(key, episode, t, PURPOSE_NOISE))
    theta, theta_dot, reward, done = plants.pendulum_step(state[0], state[1], force, False)
    out[0] = theta
    out[1] = theta_dot
    return reward, done


PENDULUM = Plant(
    name="pendulum",
    state_names=plants.InvertedPendulum.state_names,
    state_units=plants.InvertedPendulum.state_units,
    # Descriptive only: the policy sees the state itself (scaled=False). theta ends at +-pi/2.
    state_low=(-plants.PENDULUM_FALL_ANGLE, -2.0 * math.pi),
    state_high=(plants.PENDULUM_FALL_ANGLE, 2.0 * math.pi),
    actions=(-1.0, 0.0, 1.0),
    dt=plants.PENDULUM_DT,
    max_steps=plants.PENDULUM_MAX_STEPS,
    start=pendulum_start,
    step=pendulum_step,
    # Paper 3.1: 3 x 3 centres on the raw (theta, theta_dot), sigma = 1 (GibbsRBFPolicy.for_pendulum).
    policy=GibbsRBF(centres=((-math.pi / 4, 0.0, math.pi / 4), (-1.0, 0.0, 1.0)), sigma=1.0, scaled=False,
                    bounds=(-100.0, 100.0)),
    metric="steps",
    protocol=_protocol("pendulum"),
    noisy=True,
    description="cart-pole balancing of Lagoudakis & Parr (paper 3.1)",
    # The authors' fitness: -1/T for a fall at step T, 0 for 3000 steps balanced (PendulumProblem's per_step).
    fitness="return_per_step",
    selection_tolerance=1e-3,
    max_fitness=0.0,
)


# --------------------------------------------------------------------------
# Mountain car (paper section 3.2)
# --------------------------------------------------------------------------
@njit(cache=True)
def mountain_car_start(key, episode, state):
    """x ~ U[-0.75, -0.25], x_dot ~ U[-0.02, 0.02]: :func:`~mcsps_ros.core.plants.mountain_car_initial_state`."""
    x, x_dot = plants.mountain_car_initial_state(key, episode)
    state[0] = x
    state[1] = x_dot


@njit(cache=True)
def mountain_car_step(state, action, key, episode, t, out):
    """:func:`~mcsps_ros.core.plants.mountain_car_step` (thrust 0.001 a; reward -1, 0 and the end at the goal)."""
    x, x_dot, reward, done = plants.mountain_car_step(state[0], state[1], action, False)
    out[0] = x
    out[1] = x_dot
    return reward, done


MOUNTAIN_CAR = Plant(
    name="mountain_car",
    state_names=plants.MountainCar.state_names,
    state_units=plants.MountainCar.state_units,
    state_low=(plants.CAR_X_MIN, -plants.CAR_V_MAX),   # paper 3.2: the features see the state scaled to [0, 1]
    state_high=(plants.CAR_X_MAX, plants.CAR_V_MAX),
    actions=(-1.0, 0.0, 1.0),
    dt=plants.MountainCar.dt,
    max_steps=plants.CAR_MAX_STEPS,
    start=mountain_car_start,
    step=mountain_car_step,
    policy=GibbsRBF(centres_per_dim=3, sigma=0.3, bounds=(-100.0, 100.0)),
    metric="steps",
    protocol=_protocol("mountain_car"),
    noisy=True,
    description="escape the valley, Sutton & Barto chapter 8 (paper 3.2)",
    selection_tolerance=2.0,  # MountainCarProblem's: 2 steps, inside a 30-trajectory mean's noise
)


# --------------------------------------------------------------------------
# Swing-up acrobot (paper section 3.3)
# --------------------------------------------------------------------------
@njit(cache=True)
def acrobot_start(key, episode, state):
    """(3pi/2, 0, 0, 0): hanging down at rest, every episode."""
    for k in range(4):
        state[k] = plants.ACRO_INITIAL_STATE[k]


@njit(cache=True)
def acrobot_step(state, action, key, episode, t, out):
    """:func:`~mcsps_ros.core.plants.acrobot_step` under torque ``action`` (N m, the policy keeps it in
    [-2, 2]); reward 1 in the goal box, never the end."""
    th1, th2, dth1, dth2, reward, done = plants.acrobot_step(state[0], state[1], state[2], state[3], action, False)
    out[0] = th1
    out[1] = th2
    out[2] = dth1
    out[3] = dth2
    return reward, done


_ACRO_ANGLES = tuple(np.linspace(-math.pi / 4, 3 * math.pi / 4, 4).tolist())  # the authors' code's centres
_ACRO_SPEEDS = tuple(np.linspace(-9.0, 9.0, 4).tolist())

ACROBOT = Plant(
    name="acrobot",
    state_names=plants.Acrobot.state_names,
    state_units=plants.Acrobot.state_units,
    # Descriptive only (scaled=False): the ranges the step wraps and clamps the state into.
    state_low=(-0.5 * math.pi, -math.pi, -plants.ACRO_MAX_DTH1, -plants.ACRO_MAX_DTH2),
    state_high=(1.5 * math.pi, math.pi, plants.ACRO_MAX_DTH1, plants.ACRO_MAX_DTH2),
    continuous=(-plants.ACRO_MAX_TORQUE, plants.ACRO_MAX_TORQUE),
    dt=plants.ACRO_DT,
    max_steps=plants.ACRO_MAX_STEPS,
    start=acrobot_start,
    step=acrobot_step,
    # Paper 3.3 with the authors' code's centres and widths (AcrobotRBFLQRPolicy's defaults): 2 tanh of
    # 4^4 RBFs, sin^2 distances on the angles; the discrete LQR (Q = I, R = 1, dt = 0.01 s) in the goal box.
    policy=TanhRBF(
        centres=(_ACRO_ANGLES, _ACRO_ANGLES, _ACRO_SPEEDS, _ACRO_SPEEDS),
        sigma=(0.25, 0.25, 2.25, 2.25),
        scaled=False,
        periodic=(0, 1),
        bounds=(-300.0, 300.0),
        lqr=LQRRegion(
            gain=_default_acrobot_gain(),
            target=(0.5 * math.pi, 0.0, 0.0, 0.0),
            low=(plants.ACRO_GOAL_TH1[0], -plants.ACRO_GOAL_TH2, -plants.ACRO_GOAL_DTH, -plants.ACRO_GOAL_DTH),
            high=(plants.ACRO_GOAL_TH1[1], plants.ACRO_GOAL_TH2, plants.ACRO_GOAL_DTH, plants.ACRO_GOAL_DTH),
        ),
    ),
    metric="return",  # steps in the goal box: the sum of the rewards
    protocol=_protocol("acrobot"),
    noisy=False,
    description="swing-up acrobot of Spong (paper 3.3)",
)

PLANTS = {plant.name: plant for plant in (PENDULUM, MOUNTAIN_CAR, ACROBOT)}
