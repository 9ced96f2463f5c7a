"""The paper's three plants, one definition of each dynamics.

Each plant is a set of scalar ``@njit`` functions (the single definition of
its physics, compiled into the batch kernels of :mod:`mcsps_ros.core.rollout` and
callable from plain Python through ``.py_func`` as the reference in tests)
and a small class that documents the task Gymnasium-style and offers a
per-step interface for the ROS simulator node.

Episode loop shared by all three (``docs/benchmarks.md``):
draw the initial state; then until the step cap or termination choose the
action from the pre-step state, apply the transition, compute reward and
termination from the post-step state, count the step.
"""

import math

import numpy as np
from numba import njit

from .rng import PURPOSE_INIT, PURPOSE_NOISE, uniform01
from .vmath import vcos, vsin

# --------------------------------------------------------------------------
# Inverted pendulum (paper section 3.1; Lagoudakis & Parr 2003)
# --------------------------------------------------------------------------
PENDULUM_GRAVITY = 9.8          # m/s^2
PENDULUM_POLE_MASS = 2.0        # kg
PENDULUM_CART_MASS = 8.0        # kg
PENDULUM_POLE_LENGTH = 0.5      # m
PENDULUM_ALPHA = 1.0 / (PENDULUM_POLE_MASS + PENDULUM_CART_MASS)  # 1/kg
PENDULUM_DT = 0.1               # s
PENDULUM_FORCE = 50.0           # N per unit action
PENDULUM_NOISE = 0.1            # relative actuator noise: +-5 N
PENDULUM_FALL_ANGLE = math.pi / 2  # rad
PENDULUM_MAX_STEPS = 3000
PENDULUM_INIT_HALF_WIDTH = 0.1  # theta, theta_dot ~ U[-0.1, 0.1]


@njit(cache=True, inline="always")
def pendulum_force(action, noise_u):
    """Applied force in N for action ``a`` in {-1, 0, 1} and ``noise_u`` in [0, 1).

    f = 50 (a + 0.1 U[-1, 1]): the noise acts for a = 0 too.
    """
    return PENDULUM_FORCE * (action + PENDULUM_NOISE * (2.0 * noise_u - 1.0))


# error_model="numpy": no zero-division check (the divisors here never vanish), so that a loop over
# episodes calling these steps can be vectorised; it changes no result.
@njit(cache=True, error_model="numpy", inline="always")
def pendulum_step(theta, theta_dot, force, vector=False):
    """One explicit-Euler step of tau = 0.1 s under ``force`` (N).

    theta_ddot = (g sin th - alpha m l sin(2 th) th_dot^2 / 2 - alpha cos(th) f)
                 / (4 l / 3 - alpha m l cos^2 th)        (paper, section 3.1)
    Both updates use the old state. Returns ``(theta, theta_dot, reward, done)``:
    reward -1 and done once |theta| >= pi/2, else 0. ``vector``: sin and cos
    from :mod:`mcsps_ros.core.vmath` instead of libm (the kernels' ``vector`` maths).
    """
    ml = PENDULUM_POLE_MASS * PENDULUM_POLE_LENGTH
    cos_th = vcos(theta) if vector else math.cos(theta)
    sin_th = vsin(theta) if vector else math.sin(theta)
    # sin(2 th) / 2 = sin th cos th: one trigonometric call fewer on the hot path.
    theta_ddot = (
        PENDULUM_GRAVITY * sin_th
        - PENDULUM_ALPHA * ml * sin_th * cos_th * theta_dot * theta_dot
        - PENDULUM_ALPHA * cos_th * force
    ) / (4.0 * PENDULUM_POLE_LENGTH / 3.0 - PENDULUM_ALPHA * ml * cos_th * cos_th)
    new_theta = theta + PENDULUM_DT * theta_dot
    new_theta_dot = theta_dot + PENDULUM_DT * theta_ddot
    if abs(new_theta) >= PENDULUM_FALL_ANGLE:
        return new_theta, new_theta_dot, -1.0, True
    return new_theta, new_theta_dot, 0.0, False


@njit(cache=True)
def pendulum_initial_state(key, episode):
    """(theta, theta_dot), both ~ U[-0.1, 0.1], from counter draws."""
    w = PENDULUM_INIT_HALF_WIDTH
    theta = -w + 2.0 * w * uniform01(key, episode, 0, PURPOSE_INIT)
    theta_dot = -w + 2.0 * w * uniform01(key, episode, 0, PURPOSE_INIT + 1)
    return theta, theta_dot


# --------------------------------------------------------------------------
# Mountain car (paper section 3.2; Sutton & Barto 1998, chapter 8)
# --------------------------------------------------------------------------
CAR_X_MIN = -1.2
CAR_X_MAX = 0.5                 # goal
CAR_V_MAX = 0.07
CAR_THRUST = 0.001
CAR_HILL = 0.0025               # gravity term: -0.0025 cos(3x)
CAR_MAX_STEPS = 1500
CAR_INIT_X = (-0.75, -0.25)
CAR_INIT_V = (-0.02, 0.02)


@njit(cache=True, error_model="numpy", inline="always")
def mountain_car_step(x, x_dot, action, vector=False):
    """One step of the discrete-time car; ``action`` in {-1, 0, 1}.

    x_dot' = clip(x_dot + 0.001 a - 0.0025 cos(3 x), -0.07, 0.07) (old x);
    x' = x + x_dot'; at the left wall x' = -1.2, x_dot' = 0; at x' >= 0.5 the
    car is parked at the goal (x' = 0.5, x_dot' = 0), reward 0 and done;
    otherwise reward -1. Returns ``(x, x_dot, reward, done)``. ``vector``: cos
    from :mod:`mcsps_ros.core.vmath`.
    """
    v = x_dot + CAR_THRUST * action - CAR_HILL * (vcos(3.0 * x) if vector else math.cos(3.0 * x))
    v = min(max(v, -CAR_V_MAX), CAR_V_MAX)
    new_x = x + v
    if new_x <= CAR_X_MIN:
        new_x = CAR_X_MIN
        v = 0.0
    if new_x >= CAR_X_MAX:
        return CAR_X_MAX, 0.0, 0.0, True
    return new_x, v, -1.0, False


@njit(cache=True)
def mountain_car_initial_state(key, episode):
    """x ~ U[-0.75, -0.25], x_dot ~ U[-0.02, 0.02], from counter draws."""
    x = CAR_INIT_X[0] + (CAR_INIT_X[1] - CAR_INIT_X[0]) * uniform01(key, episode, 0, PURPOSE_INIT)
    v = CAR_INIT_V[0] + (CAR_INIT_V[1] - CAR_INIT_V[0]) * uniform01(key, episode, 0, PURPOSE_INIT + 1)
    return x, v


# --------------------------------------------------------------------------
# Swing-up acrobot (paper section 3.3; Spong 1995)
# --------------------------------------------------------------------------
ACRO_M1 = 1.0                   # kg
ACRO_M2 = 1.0
ACRO_L1 = 1.0                   # m
ACRO_LC1 = 0.5
ACRO_LC2 = 0.5
ACRO_I1 = 1.0 / 12.0            # kg m^2
ACRO_I2 = 1.0 / 12.0
ACRO_GRAVITY = 9.8
ACRO_DT = 0.01                  # s
ACRO_MAX_TORQUE = 2.0           # N m
ACRO_MAX_STEPS = 2000           # 20 s
ACRO_MAX_DTH1 = 9.0 * math.pi   # rad/s
ACRO_MAX_DTH2 = 4.0 * math.pi
ACRO_INITIAL_STATE = (1.5 * math.pi, 0.0, 0.0, 0.0)
# Goal box G (inclusive), also the LQR region.
ACRO_GOAL_TH1 = (math.pi / 4, 3 * math.pi / 4)
ACRO_GOAL_TH2 = math.pi / 4
ACRO_GOAL_DTH = math.pi / 2


@njit(cache=True, inline="always")
def acrobot_in_goal(th1, th2, dth1, dth2):
    """True inside the goal box G: th1 in [pi/4, 3pi/4], |th2| <= pi/4, |dth| <= pi/2."""
    return (ACRO_GOAL_TH1[0] <= th1 <= ACRO_GOAL_TH1[1] and abs(th2) <= ACRO_GOAL_TH2
            and abs(dth1) <= ACRO_GOAL_DTH and abs(dth2) <= ACRO_GOAL_DTH)


@njit(cache=True, error_model="numpy", inline="always")
def acrobot_trig(th1, th2, vector=False):
    """``(sin th1, cos th1, sin th2, cos th2)`` of the angles in rad: all the trigonometry of one step.

    :func:`acrobot_step_trig` and the policy (:func:`~mcsps_ros.core.policies.acrobot_torque_trig`)
    both take it, so a kernel computes it once per step. ``vector``: from :mod:`mcsps_ros.core.vmath`.
    """
    if vector:
        return vsin(th1), vcos(th1), vsin(th2), vcos(th2)
    return math.sin(th1), math.cos(th1), math.sin(th2), math.cos(th2)


@njit(cache=True, error_model="numpy", inline="always")
def acrobot_step(th1, th2, dth1, dth2, torque, vector=False):
    """One explicit-Euler step of dt = 0.01 s under ``torque`` (N m) on joint 2.

    D(q) q_ddot + h + phi = (0, tau), solved by Cramer's rule; all four
    components step from the old derivative. Then th1 wraps into
    [-pi/2, 3pi/2], th2 into [-pi, pi], th1_dot is clamped to +-9 pi and
    th2_dot to +-4 pi. Returns ``(th1, th2, dth1, dth2, reward, done)`` with
    reward 1 when the post-step state is in the goal box; never done.
    ``vector``: sin and cos from :mod:`mcsps_ros.core.vmath` instead of libm.
    """
    s1, c1, s2, c2 = acrobot_trig(th1, th2, vector)
    return acrobot_step_trig(th1, th2, dth1, dth2, s1, c1, s2, c2, torque)


@njit(cache=True, error_model="numpy", inline="always")
def acrobot_step_trig(th1, th2, dth1, dth2, s1, c1, s2, c2, torque):
    """:func:`acrobot_step` given ``(s1, c1, s2, c2) = acrobot_trig(th1, th2)`` of the pre-step state.

    cos(th1 + th2) is c1 c2 - s1 s2 (within an ulp or two of the direct cosine), so the step and
    the policy share four trigonometric values.
    """
    d11 = (ACRO_M1 * ACRO_LC1 * ACRO_LC1
           + ACRO_M2 * (ACRO_L1 * ACRO_L1 + ACRO_LC2 * ACRO_LC2 + 2.0 * ACRO_L1 * ACRO_LC2 * c2)
           + ACRO_I1 + ACRO_I2)
    d12 = ACRO_M2 * (ACRO_LC2 * ACRO_LC2 + ACRO_L1 * ACRO_LC2 * c2) + ACRO_I2
    d22 = ACRO_M2 * ACRO_LC2 * ACRO_LC2 + ACRO_I2
    h1 = -ACRO_M2 * ACRO_L1 * ACRO_LC2 * s2 * (dth2 * dth2 + 2.0 * dth1 * dth2)
    h2 = ACRO_M2 * ACRO_L1 * ACRO_LC2 * s2 * dth1 * dth1
    phi2 = ACRO_M2 * ACRO_LC2 * ACRO_GRAVITY * (c1 * c2 - s1 * s2)
    phi1 = (ACRO_M1 * ACRO_LC1 + ACRO_M2 * ACRO_L1) * ACRO_GRAVITY * c1 + phi2
    # Cramer's rule on [[d11, d12], [d12, d22]] q_ddot = (-h1 - phi1, tau - h2 - phi2).
    rhs1 = -h1 - phi1
    rhs2 = torque - h2 - phi2
    det = d11 * d22 - d12 * d12
    ddth1 = (rhs1 * d22 - d12 * rhs2) / det
    ddth2 = (d11 * rhs2 - d12 * rhs1) / det

    th1 = th1 + ACRO_DT * dth1
    th2 = th2 + ACRO_DT * dth2
    dth1 = dth1 + ACRO_DT * ddth1
    dth2 = dth2 + ACRO_DT * ddth2
    if th1 < -0.5 * math.pi:
        th1 += 2.0 * math.pi
    elif th1 > 1.5 * math.pi:
        th1 -= 2.0 * math.pi
    if th2 < -math.pi:
        th2 += 2.0 * math.pi
    elif th2 > math.pi:
        th2 -= 2.0 * math.pi
    dth1 = min(max(dth1, -ACRO_MAX_DTH1), ACRO_MAX_DTH1)
    dth2 = min(max(dth2, -ACRO_MAX_DTH2), ACRO_MAX_DTH2)
    reward = 1.0 if acrobot_in_goal(th1, th2, dth1, dth2) else 0.0
    return th1, th2, dth1, dth2, reward, False


# --------------------------------------------------------------------------
# Task classes: documentation plus a per-step interface (simulator node).
# --------------------------------------------------------------------------
class InvertedPendulum:
    """Cart-pole balancing (paper section 3.1, the setting of Lagoudakis & Parr).

    State: ``(theta, theta_dot)``: pole angle from upright (rad) and its rate
    (rad/s). Start: both ~ U[-0.1, 0.1].
    Actions: a in {-1, 0, +1}; force f = 50 (a + 0.1 U[-1, 1]) N, i.e.
    {-50, 0, 50} N plus U[-5, 5] N noise.
    Transition: explicit Euler, tau = 0.1 s (:func:`pendulum_step`).
    Reward: -1 when |theta| >= pi/2 (the episode ends), else 0.
    Cap: 3000 steps. Metric: balancing steps, the falling step included.
    """

    name = "pendulum"
    state_names = ("theta", "theta_dot")
    state_units = ("rad", "rad/s")
    actions = (-1, 0, 1)
    gravity = PENDULUM_GRAVITY
    pole_mass = PENDULUM_POLE_MASS
    cart_mass = PENDULUM_CART_MASS
    pole_length = PENDULUM_POLE_LENGTH
    alpha = PENDULUM_ALPHA
    dt = PENDULUM_DT
    force_strength = PENDULUM_FORCE
    noise = PENDULUM_NOISE
    max_steps = PENDULUM_MAX_STEPS
    noisy = True

    def __init__(self, vector=False):
        self.vector = bool(vector)  # sin/cos from mcsps_ros.core.vmath (the kernels' "vector" maths)

    def initial_state(self, key, episode):
        """The start state of ``episode`` under rollout ``key``."""
        return np.array(pendulum_initial_state(key, episode))

    def step(self, state, action, key, episode, step):
        """Apply ``action`` at ``step`` of ``episode``.

        Returns ``(next_state, reward, terminated, applied_force_N)``.
        """
        force = pendulum_force(action, uniform01(key, episode, step, PURPOSE_NOISE))
        th, thd, reward, done = pendulum_step(float(state[0]), float(state[1]), force, self.vector)
        return np.array((th, thd)), reward, done, force


class MountainCar:
    """Escape the valley (paper section 3.2, Sutton & Barto chapter 8).

    State: ``(x, x_dot)``: position in [-1.2, 0.5] and velocity in
    [-0.07, 0.07] (unitless, per step). Start: x ~ U[-0.75, -0.25],
    x_dot ~ U[-0.02, 0.02].
    Actions: a in {-1, 0, +1} (thrust 0.001 a); the dynamics are noiseless.
    Reward: -1 per step, 0 at the goal x = 0.5 (the episode ends).
    Cap: 1500 steps. Metric: steps to goal, the goal step included.
    The paper gives no time step; the simulator node publishes at ``dt``.
    """

    name = "mountain_car"
    state_names = ("x", "x_dot")
    state_units = ("1", "1/step")
    actions = (-1, 0, 1)
    x_min = CAR_X_MIN
    x_max = CAR_X_MAX
    v_max = CAR_V_MAX
    thrust = CAR_THRUST
    hill = CAR_HILL
    dt = 0.05  # s, a documented default for real-time display only
    max_steps = CAR_MAX_STEPS
    noisy = True  # the start state and the policy's toss are random

    def __init__(self, vector=False):
        self.vector = bool(vector)  # cos from mcsps_ros.core.vmath (the kernels' "vector" maths)

    def initial_state(self, key, episode):
        """The start state of ``episode`` under rollout ``key``."""
        return np.array(mountain_car_initial_state(key, episode))

    def step(self, state, action, key, episode, step):
        """Returns ``(next_state, reward, terminated, applied_thrust)``."""
        x, v, reward, done = mountain_car_step(float(state[0]), float(state[1]), action, self.vector)
        return np.array((x, v)), reward, done, CAR_THRUST * action


class Acrobot:
    """Swing-up acrobot (paper section 3.3, Spong's model).

    State: ``(th1, th2, th1_dot, th2_dot)`` in rad and rad/s; th1 = pi/2 is
    upright and 3pi/2 hangs down, th2 is relative to link 1. Start:
    (3pi/2, 0, 0, 0), fixed. Action: torque on joint 2 in [-2, 2] N m.
    Transition: explicit Euler, dt = 0.01 s (:func:`acrobot_step`).
    Reward: +1 per post-step state in the goal box, else 0; no termination.
    Cap: 2000 steps (20 s). Metric: steps in the goal box. Deterministic.
    ``vector``: sin and cos of the step from :mod:`mcsps_ros.core.vmath`.
    """

    name = "acrobot"
    state_names = ("theta1", "theta2", "theta1_dot", "theta2_dot")
    state_units = ("rad", "rad", "rad/s", "rad/s")
    m1, m2 = ACRO_M1, ACRO_M2
    l1 = ACRO_L1
    lc1, lc2 = ACRO_LC1, ACRO_LC2
    i1, i2 = ACRO_I1, ACRO_I2
    gravity = ACRO_GRAVITY
    dt = ACRO_DT
    max_torque = ACRO_MAX_TORQUE
    max_steps = ACRO_MAX_STEPS
    noisy = False

    def __init__(self, vector=False):
        self.vector = bool(vector)  # sin/cos from mcsps_ros.core.vmath (the kernels' "vector" maths)

    def initial_state(self, key=0, episode=0):
        """(3pi/2, 0, 0, 0): hanging down at rest."""
        return np.array(ACRO_INITIAL_STATE)

    def step(self, state, torque, key=0, episode=0, step=0):
        """Returns ``(next_state, reward, terminated, applied_torque_Nm)``."""
        torque = float(min(max(torque, -ACRO_MAX_TORQUE), ACRO_MAX_TORQUE))
        *s, reward, done = acrobot_step(float(state[0]), float(state[1]), float(state[2]), float(state[3]), torque,
                                        self.vector)
        return np.array(s), reward, done, torque


PLANTS = {cls.name: cls for cls in (InvertedPendulum, MountainCar, Acrobot)}
