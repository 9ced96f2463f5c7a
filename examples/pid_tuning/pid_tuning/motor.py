"""The plant: a small permanent-magnet DC motor with a flywheel, driven by a voltage. Plain Python, no ROS.

Equations (SI units):

    L di/dt     = V - R i - K w            armature current i [A], terminal voltage V [V]
    J dw/dt     = K i - b w - tau_load     shaft speed w [rad/s], load torque tau_load [N m]
    dtheta/dt   = w                        shaft angle theta [rad]

with the constants below (a 12 V motor of about 25 W driving a small flywheel). The voltage is saturated to
+-V_MAX before it is applied. The electrical time constant L/R (0.5 ms) is twenty times shorter than the
control step, so an explicit integrator (RK4, Euler) would need many sub-steps to stay stable; the voltage and
the load torque are held constant over each step (zero-order hold), and for such inputs the linear equations
have an exact solution, x(t + dt) = Ad x(t) + Bd u, computed once per step size (:func:`discretize`). One step
is then a 3 x 3 matrix-vector product, in plain Python floats, the same bits on every IEEE-754 machine.

An episode (:meth:`Motor.reset`) is a pure function of its seed and length: the load torque is a random
piecewise-constant brake (segments of 10 to 30 steps, each at a level drawn uniformly in [0, LOAD_MAX]) plus
white noise, all drawn from ``numpy.random.default_rng(seed)`` at the reset; the speed set-point ramps up from
rest at SETPOINT_RAMP (400 rad/s^2, well within what 12 V can do) to SETPOINTS[0], holds it, and steps to
SETPOINTS[1] half way (a step the motor can only follow with the voltage at its limit for a few steps).

The reward of step k (after the voltage V_k, held for dt, has moved the speed to w_{k+1}):

    r_k = -(w_ref,k - w_{k+1})^2 - VOLTAGE_WEIGHT * V_k^2          [(rad/s)^2]

V_k the applied (saturated) voltage and w_ref,k the set-point in force during the step. VOLTAGE_WEIGHT
(lambda, 0.1 (rad/s)^2 per V^2) makes a volt of effort cost as much as about 0.3 rad/s of error, enough to
penalise a controller that chatters between the rails, small next to the tracking error of a slow one.
"""

import functools
import math

import numpy as np

# Motor constants
RESISTANCE = 2.0            # R, armature resistance [ohm]
INDUCTANCE = 1.0e-3         # L, armature inductance [H]
TORQUE_CONSTANT = 0.05      # K, torque constant [N m / A] = back-EMF constant [V s / rad]
INERTIA = 2.0e-4            # J, rotor plus flywheel [kg m^2]
FRICTION = 1.0e-5           # b, viscous friction [N m s / rad]
V_MAX = 12.0                # supply voltage: the applied voltage is clamped to [-V_MAX, V_MAX] [V]

# Episode
DT = 0.01                   # control step [s]
EPISODE_STEPS = 150         # steps per episode (1.5 s)
SETPOINTS = (100.0, 120.0)  # speed set-point held in the first and in the second half of an episode [rad/s]
SETPOINT_RAMP = 400.0       # how fast the set-point rises from rest to SETPOINTS[0] [rad/s^2]
LOAD_MAX = 0.04             # largest level of the piecewise-constant load torque [N m]
LOAD_SEGMENT_STEPS = (10, 30)   # shortest and longest segment of constant load level [steps]
LOAD_NOISE = 0.005          # standard deviation of the white load-torque noise, per step [N m]
VOLTAGE_WEIGHT = 0.1        # lambda of the reward [(rad/s)^2 / V^2]


def _matmul(a, b):
    return [[sum(a[r][k] * b[k][c] for k in range(len(b))) for c in range(len(b[0]))] for r in range(len(a))]


def _expm(m):
    """exp(m) of a small square matrix (lists of floats): scaling and squaring with an 18-term Taylor series,
    accurate to a few units in the last place for the matrices used here (no numpy, no BLAS: the same bits
    on every machine)."""
    n = len(m)
    norm = max(sum(abs(x) for x in row) for row in m)
    squarings = max(0, math.ceil(math.log2(norm / 0.5))) if norm > 0.5 else 0
    scale = 2.0 ** -squarings                          # exact: a power of two
    a = [[x * scale for x in row] for row in m]
    result = [[1.0 if r == c else 0.0 for c in range(n)] for r in range(n)]
    term = [row[:] for row in result]
    for order in range(1, 19):
        term = [[x / order for x in row] for row in _matmul(term, a)]
        result = [[x + y for x, y in zip(rr, tr)] for rr, tr in zip(result, term)]
    for _ in range(squarings):
        result = _matmul(result, result)
    return result


@functools.lru_cache(maxsize=16)
def discretize(dt):
    """(Ad, Bd): the exact step of length ``dt`` [s] of the state (i, w, theta) under the inputs (V, tau_load)
    held constant over it, as tuples of row tuples: Ad 3 x 3, Bd 3 x 2.

    From the exponential of the augmented matrix [[A, B], [0, 0]] dt (Van Loan), where the equations above
    read dx/dt = A x + B u.
    """
    R, L, K, J, b = RESISTANCE, INDUCTANCE, TORQUE_CONSTANT, INERTIA, FRICTION
    a = [[-R / L, -K / L, 0.0], [K / J, -b / J, 0.0], [0.0, 1.0, 0.0]]
    bu = [[1.0 / L, 0.0], [0.0, -1.0 / J], [0.0, 0.0]]
    m = [[x * dt for x in a[r] + bu[r]] for r in range(3)] + [[0.0] * 5, [0.0] * 5]
    e = _expm(m)
    return tuple(tuple(e[r][:3]) for r in range(3)), tuple(tuple(e[r][3:]) for r in range(3))


def load_torque_profile(seed, steps):
    """The load torque of each of ``steps`` steps [N m] for ``seed`` (an int >= 0), as Python floats.

    Drawn segment by segment (its length, its level, then its noise), so a longer episode of the same seed
    starts with the same loads as a shorter one.
    """
    rng = np.random.default_rng(seed)
    shortest, longest = LOAD_SEGMENT_STEPS
    load = []
    while len(load) < steps:
        length = int(rng.integers(shortest, longest + 1))
        level = float(rng.uniform(0.0, LOAD_MAX))
        load.extend(level + float(noise) for noise in rng.normal(0.0, LOAD_NOISE, length))
    return load[:steps]


def setpoint_profile(steps, dt=DT):
    """The speed set-point of each of ``steps`` steps of ``dt`` seconds [rad/s]. In the first half (steps // 2
    steps) the ramp from 0 at SETPOINT_RAMP, as it stands at the step's end, up to SETPOINTS[0]; then
    SETPOINTS[1]."""
    half = steps // 2
    return [min(SETPOINTS[0], SETPOINT_RAMP * ((k + 1) * dt)) if k < half else SETPOINTS[1] for k in range(steps)]


class Motor:
    """The motor of one episode at a time: :meth:`reset`, then :meth:`step` once per control step.

    Between steps the attributes ``speed`` [rad/s], ``angle`` [rad], ``current`` [A], ``setpoint_speed``
    [rad/s] and ``setpoint_angle`` [rad] (the set-point integrated: where the shaft would be had it followed
    the set-point) describe the present, step ``k`` of ``steps``, at time ``k dt``.
    """

    def __init__(self, dt=DT):
        if not (isinstance(dt, float) and math.isfinite(dt) and dt > 0.0):
            raise ValueError(f"dt must be a positive finite number of seconds, got {dt!r}")
        self.dt = dt
        self.dt_ns = round(dt * 1e9)      # the step in integer nanoseconds: the measurements' stamps
        if self.dt_ns < 1:
            raise ValueError(f"dt must be at least 1 ns, got {dt!r}")
        self.ad, self.bd = discretize(dt)
        self.steps = 0
        self.k = 0

    def reset(self, seed, steps=EPISODE_STEPS, load=None):
        """Start an episode of ``steps`` steps at rest (i = w = theta = 0, t = 0), with the load torque drawn
        from ``seed`` or, if given, the sequence ``load`` [N m] (at least ``steps`` values)."""
        if steps < 1:
            raise ValueError(f"an episode needs at least 1 step, got {steps}")
        self.load = load_torque_profile(seed, steps) if load is None else [float(x) for x in load[:steps]]
        if len(self.load) < steps:
            raise ValueError(f"load has {len(self.load)} values for {steps} steps")
        self.setpoints = setpoint_profile(steps, self.dt)
        self.steps = steps
        self.k = 0
        self.current = 0.0
        self.speed = 0.0
        self.angle = 0.0
        self.setpoint_angle = 0.0
        self.setpoint_speed = self.setpoints[0]

    @property
    def done(self):
        return self.k >= self.steps

    @property
    def time_ns(self):
        """The present time since the reset [ns] (k dt, in whole nanoseconds)."""
        return self.k * self.dt_ns

    def step(self, voltage):
        """Apply ``voltage`` [V] (clamped to +-V_MAX) for one step; returns the step's reward."""
        if self.done:
            raise RuntimeError("the episode has ended: reset first")
        v = min(max(voltage, -V_MAX), V_MAX)
        tau = self.load[self.k]
        setpoint = self.setpoints[self.k]
        (a00, a01, _), (a10, a11, _), (a20, a21, _) = self.ad     # theta does not drive i or w: zeros, and 1
        (b00, b01), (b10, b11), (b20, b21) = self.bd
        i, w = self.current, self.speed
        self.current = a00 * i + a01 * w + b00 * v + b01 * tau
        self.speed = a10 * i + a11 * w + b10 * v + b11 * tau
        self.angle = self.angle + (a20 * i + a21 * w + b20 * v + b21 * tau)
        self.setpoint_angle = self.setpoint_angle + setpoint * self.dt
        self.applied_voltage = v
        self.k += 1
        if not self.done:
            self.setpoint_speed = self.setpoints[self.k]
        error = setpoint - self.speed
        return -(error * error) - VOLTAGE_WEIGHT * (v * v)
