"""Parametric policies of the paper: the Gibbs RBF policy and the acrobot's RBF/LQR switch.

As for the plants, the per-step maths lives in ``@njit`` functions shared by
the batch kernels, the ROS controller node and (through ``.py_func``) the
plain-Python reference; the classes hold configuration (centres, widths,
parameter bounds) and validate parameter vectors.
"""

import functools
import math
from fractions import Fraction

import numpy as np
from numba import njit

from .lqr import lqrd_gain
from .plants import (ACRO_DT, ACRO_GRAVITY, ACRO_I1, ACRO_I2, ACRO_L1, ACRO_LC1, ACRO_LC2, ACRO_M1,
                     ACRO_M2, ACRO_MAX_TORQUE, CAR_V_MAX, CAR_X_MAX, CAR_X_MIN, acrobot_in_goal, acrobot_trig)
from .vmath import vexp, vtanh


def check_parameters(params, size, what="policy"):
    """Return ``params`` as a float64 vector, or raise ``ValueError`` naming the problem."""
    try:
        p = np.asarray(params, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{what} parameters are not numbers: {exc}") from None
    if p.ndim != 1 or p.size != size:
        raise ValueError(f"{what} expects {size} parameters, got shape {p.shape}")
    bad = np.flatnonzero(~np.isfinite(p))
    if bad.size:
        raise ValueError(f"{what} parameters must be finite; index {int(bad[0])} is {p[bad[0]]}")
    return p


def _grid_axis(values, name):
    axis = np.asarray(values, dtype=np.float64)
    if axis.ndim != 1 or axis.size < 1 or not np.all(np.isfinite(axis)):
        raise ValueError(f"{name} must be a non-empty list of finite numbers, got {values!r}")
    return axis


def _positive(value, name):
    value = float(value)
    if not (math.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be a positive finite number, got {value!r}")
    return value


# --------------------------------------------------------------------------
# Gibbs (softmax) RBF policy over three actions
# --------------------------------------------------------------------------
@njit(cache=True, error_model="numpy", inline="always")
def rbf_factor(x, centre, inv_two_sigma_sq, vector=False):
    """exp(-(x - centre)^2 / (2 sigma^2)): one axis of a Gaussian RBF (``vector``: :func:`~mcsps_ros.core.vmath.vexp`)."""
    d = x - centre
    a = -d * d * inv_two_sigma_sq
    return vexp(a) if vector else math.exp(a)


@njit(cache=True, error_model="numpy", inline="always")
def rbf_scale(s, low, span):
    """The state component as the RBFs see it: (s - low) / span."""
    return (s - low) / span


@njit(cache=True, error_model="numpy")
def gibbs_rbf_features(s0, s1, centres0, centres1, inv_two_sigma_sq, low, span, phi, vector=False):
    """Fill ``phi[0..n0 n1 - 1]`` with the RBF features of state ``(s0, s1)``.

    The state is first scaled, s_k <- (s_k - low[k]) / span[k]; then
    phi_j = exp(-|s - mu_j|^2 / (2 sigma^2)) over the grid ``centres0 x centres1``
    (first axis outer), computed as a product of per-axis exponentials.
    ``phi`` needs n0 n1 + n1 floats (the tail is scratch).
    """
    x0 = rbf_scale(s0, low[0], span[0])
    x1 = rbf_scale(s1, low[1], span[1])
    n0 = centres0.shape[0]
    n1 = centres1.shape[0]
    tail = n0 * n1
    for k in range(n1):
        phi[tail + k] = rbf_factor(x1, centres1[k], inv_two_sigma_sq, vector)
    j = 0
    for a in range(n0):
        e0 = rbf_factor(x0, centres0[a], inv_two_sigma_sq, vector)
        for k in range(n1):
            phi[j] = e0 * phi[tail + k]
            j += 1


@njit(cache=True, error_model="numpy", inline="always")
def softmax_weights(l0, l1, l2, vector=False):
    """exp(l_i - max_k l_k) for three logits (the top weight is exactly 1)."""
    top = max(l0, max(l1, l2))
    # The top weight is exp(0) = 1 exactly; skipping that call changes no bit (vexp(0) is 1 too).
    if vector:
        # Lanes compute both sides of a select, so skip the top's exponential by which logit it is:
        # x and y are the other two (a tie at the top gives vexp(0) = 1, as the scalar branch does).
        first = l0 == top
        second = l1 == top
        x = l1 if first else l0
        y = l2 if first or second else l1
        ex = vexp(x - top)
        ey = vexp(y - top)
        if first:
            return 1.0, ex, ey
        if second:
            return ex, 1.0, ey
        return ex, ey, 1.0
    e0 = 1.0 if l0 == top else math.exp(l0 - top)
    e1 = 1.0 if l1 == top else math.exp(l1 - top)
    e2 = 1.0 if l2 == top else math.exp(l2 - top)
    return e0, e1, e2


@njit(cache=True, error_model="numpy")
def gibbs_weights(params, phi, n_features, vector=False):
    """Unnormalised action weights exp(logit_i - max_k logit_k), logit_i = c_i + sum_j a_ij phi_j.

    Layout: ``params[i * (1 + n)]`` is c_i and the next n entries are a_ij
    (paper 3.1; logits reach several hundred, hence the max subtraction).
    """
    stride = 1 + n_features
    l0 = params[0]
    l1 = params[stride]
    l2 = params[2 * stride]
    for j in range(n_features):
        l0 += params[1 + j] * phi[j]
        l1 += params[stride + 1 + j] * phi[j]
        l2 += params[2 * stride + 1 + j] * phi[j]
    return softmax_weights(l0, l1, l2, vector)


@njit(cache=True)
def gibbs_probabilities(params, phi, n_features):
    """(P0, P1, P2) of actions (-1, 0, +1): the normalised :func:`gibbs_weights`."""
    e0, e1, e2 = gibbs_weights(params, phi, n_features)
    total = e0 + e1 + e2
    return e0 / total, e1 / total, e2 / total


@njit(cache=True, error_model="numpy", inline="always")
def gibbs_choice(e0, e1, e2, u):
    """The action in {-1, 0, +1} for weights ``e`` and toss ``u`` in [0, 1).

    a = -1 if u <= P0, 0 if u <= P0 + P1, else +1, compared as
    u (e0 + e1 + e2) <= e0 ... on the unnormalised weights (no divisions).
    """
    t = u * (e0 + e1 + e2)
    if t <= e0:
        return -1
    if t <= e0 + e1:
        return 0
    return 1


@njit(cache=True, error_model="numpy")
def gibbs_rbf_action(params, s0, s1, centres0, centres1, inv_two_sigma_sq, low, span, u, scratch, vector=False):
    """Draw an action in {-1, 0, +1} from the Gibbs RBF policy (paper 3.1, 3.2).

    With u in [0, 1): a = -1 if u <= P0, 0 if u <= P0 + P1, else +1, with P
    from the features of :func:`gibbs_rbf_features` (see :func:`gibbs_choice`).
    ``scratch`` holds n0 n1 + n1 floats. ``vector``: exp from :mod:`mcsps_ros.core.vmath`.
    """
    gibbs_rbf_features(s0, s1, centres0, centres1, inv_two_sigma_sq, low, span, scratch, vector)
    e0, e1, e2 = gibbs_weights(params, scratch, centres0.shape[0] * centres1.shape[0], vector)
    return gibbs_choice(e0, e1, e2, u)


class GibbsRBFPolicy:
    """Softmax over three actions of RBF networks with a constant each (30 parameters by default).

    ``centres`` is a pair of per-axis centre lists (grid, first axis outer),
    ``sigma`` the common width, and the RBFs see the state scaled by
    ``(s - state_low) / state_span``. ``bounds`` is the box in which the swarm
    draws and confines parameters.
    """

    n_actions = 3

    def __init__(self, centres, sigma, state_low=(0.0, 0.0), state_span=(1.0, 1.0), bounds=(-100.0, 100.0),
                 vector=False):
        self.centres = tuple(_grid_axis(c, f"centres[{k}]") for k, c in enumerate(centres))
        if len(self.centres) != 2:
            raise ValueError(f"GibbsRBFPolicy needs centres for 2 state axes, got {len(self.centres)}")
        self.sigma = _positive(sigma, "sigma")
        self.inv_two_sigma_sq = 1.0 / (2.0 * self.sigma ** 2)
        self.state_low = _grid_axis(state_low, "state_low")
        self.state_span = np.array([_positive(s, "state_span") for s in state_span])
        self.bounds = _check_bounds(bounds)
        self.n_parameters = self.n_actions * (1 + self.centres[0].size * self.centres[1].size)
        self.n_features = self.centres[0].size * self.centres[1].size
        self._scratch = np.empty(self.n_features + self.centres[1].size)
        self.vector = bool(vector)  # exp from mcsps_ros.core.vmath (the kernels' "vector" maths)

    @classmethod
    def for_pendulum(cls, centres=((-math.pi / 4, 0.0, math.pi / 4), (-1.0, 0.0, 1.0)), sigma=1.0,
                     bounds=(-100.0, 100.0), vector=False):
        """Paper 3.1: 3 x 3 centres on the raw (theta, theta_dot), sigma = 1."""
        return cls(centres, sigma, bounds=bounds, vector=vector)

    @classmethod
    def for_mountain_car(cls, centres=((0.0, 0.5, 1.0), (0.0, 0.5, 1.0)), sigma=0.3, bounds=(-100.0, 100.0),
                         vector=False):
        """Paper 3.2: 3 x 3 centres on the state scaled to [0, 1], sigma = 0.3."""
        return cls(centres, sigma, state_low=(CAR_X_MIN, -CAR_V_MAX),
                   state_span=(CAR_X_MAX - CAR_X_MIN, 2 * CAR_V_MAX), bounds=bounds, vector=vector)

    def action(self, params, state, u):
        """The action in {-1, 0, 1} for ``state`` and toss ``u`` in [0, 1)."""
        return int(gibbs_rbf_action(params, float(state[0]), float(state[1]), self.centres[0], self.centres[1],
                                    self.inv_two_sigma_sq, self.state_low, self.state_span, float(u),
                                    self._scratch, self.vector))


# --------------------------------------------------------------------------
# Acrobot: tanh RBF swing-up, LQR inside the goal box
# --------------------------------------------------------------------------
def acrobot_centre_trig(centres):
    """``(2, n)`` array of cos and sin of an angle axis's RBF centres (rad), computed with libm.

    The policy's angle factors take these instead of the centres: sin(th - c) = sin th cos c - cos th sin c.
    """
    centres = np.asarray(centres, dtype=np.float64).ravel()
    # math's (libm), not numpy's: numpy picks SIMD loops by CPU, which need not give libm's bits.
    return np.array([[math.cos(c) for c in centres], [math.sin(c) for c in centres]]).reshape(2, centres.size)


@njit(cache=True, error_model="numpy", inline="always")
def acrobot_angle_exponent(sin_th, cos_th, cos_c, sin_c, inv_two_s_sq):
    """-sin^2(th - c) / (2 s^2) from sin th, cos th and the centre's cos c, sin c (rad).

    sin(th - c) = sin th cos c - cos th sin c: the state's sine and cosine serve every centre and the
    plant's step (:func:`~mcsps_ros.core.plants.acrobot_trig`), so a step needs no sine per centre.
    """
    d = sin_th * cos_c - cos_th * sin_c
    return -d * d * inv_two_s_sq


@njit(cache=True, error_model="numpy", inline="always")
def acrobot_angle_factor(sin_th, cos_th, cos_c, sin_c, inv_two_s_sq, vector=False):
    """exp(-sin^2(th - c) / (2 s^2)): one angle axis of the acrobot's RBFs (see :func:`acrobot_angle_exponent`).

    ``vector``: exp from :mod:`mcsps_ros.core.vmath`.
    """
    a = acrobot_angle_exponent(sin_th, cos_th, cos_c, sin_c, inv_two_s_sq)
    return vexp(a) if vector else math.exp(a)


@njit(cache=True, error_model="numpy", inline="always")
def acrobot_lqr_torque(th1, th2, dth1, dth2, g0, g1, g2, g3):
    """clip(-K . (th1 - pi/2, th2, th1_dot, th2_dot), -2, 2) in N m, K = (g0, g1, g2, g3)."""
    u = -(g0 * (th1 - 0.5 * math.pi) + g1 * th2 + g2 * dth1 + g3 * dth2)
    return min(max(u, -ACRO_MAX_TORQUE), ACRO_MAX_TORQUE)


@njit(cache=True, error_model="numpy", inline="always")
def acrobot_squash(acc, vector=False):
    """2 tanh(acc) in N m: the swing-up torque from the RBF sum (``vector``: :func:`~mcsps_ros.core.vmath.vtanh`)."""
    return ACRO_MAX_TORQUE * (vtanh(acc) if vector else math.tanh(acc))


@njit(cache=True, error_model="numpy")
def acrobot_torque(params, th1, th2, dth1, dth2, trig1, trig2, m3, m4, inv_two_s_sq, gain, scratch, vector=False):
    """Torque in [-2, 2] N m for the pre-step state (paper equation 6, corrected).

    :func:`acrobot_torque_trig` with the state's sines and cosines from
    :func:`~mcsps_ros.core.plants.acrobot_trig`. ``trig1``, ``trig2``: cos and sin of the
    angle centres (:func:`acrobot_centre_trig`); ``m3``, ``m4``: the velocity centres (rad/s).
    """
    s1, c1, s2, c2 = acrobot_trig(th1, th2, vector)
    return acrobot_torque_trig(params, th1, th2, dth1, dth2, s1, c1, s2, c2, trig1, trig2, m3, m4, inv_two_s_sq,
                               gain, scratch, vector)


@njit(cache=True, error_model="numpy", inline="always")
def acrobot_torque_trig(params, th1, th2, dth1, dth2, s1, c1, s2, c2, trig1, trig2, m3, m4, inv_two_s_sq, gain,
                        scratch, vector=False):
    """:func:`acrobot_torque` given ``(s1, c1, s2, c2)``, the sines and cosines of th1 and th2.

    Inside the goal box: tau = clip(-K . (th1 - pi/2, th2, th1_dot, th2_dot), -2, 2).
    Elsewhere: tau = 2 tanh(p0 + sum_j p_j exp(-sin^2(th1 - m1)/(2 s1^2)
    - sin^2(th2 - m2)/(2 s2^2) - (th1_dot - m3)^2/(2 s3^2) - (th2_dot - m4)^2/(2 s4^2)))
    over the grid m1 x m2 x m3 x m4 (m1 outer), as a product of per-axis
    exponentials; sin(th - m) = sin th cos m - cos th sin m (:func:`acrobot_angle_exponent`).
    ``inv_two_s_sq[k]`` is 1 / (2 s_k^2); ``scratch`` holds
    len(m2) + len(m3) + len(m4) floats. ``vector``: exp and tanh from
    :mod:`mcsps_ros.core.vmath`. The sums run in this order (``inner`` over the
    last axis from 0.0, then ``acc``): the lane kernel
    (:func:`mcsps_ros.core.rollout.acrobot_lanes`) repeats it operation for operation.
    """
    if acrobot_in_goal(th1, th2, dth1, dth2):
        return acrobot_lqr_torque(th1, th2, dth1, dth2, gain[0], gain[1], gain[2], gain[3])
    n2 = trig2.shape[1]
    n3 = m3.shape[0]
    n4 = m4.shape[0]
    for k in range(n2):
        scratch[k] = acrobot_angle_factor(s2, c2, trig2[0, k], trig2[1, k], inv_two_s_sq[1], vector)
    for k in range(n3):
        scratch[n2 + k] = rbf_factor(dth1, m3[k], inv_two_s_sq[2], vector)
    for k in range(n4):
        scratch[n2 + n3 + k] = rbf_factor(dth2, m4[k], inv_two_s_sq[3], vector)
    acc = params[0]
    j = 1
    for a in range(trig1.shape[1]):
        e1 = acrobot_angle_factor(s1, c1, trig1[0, a], trig1[1, a], inv_two_s_sq[0], vector)
        for b in range(n2):
            e12 = e1 * scratch[b]
            for c in range(n3):
                e123 = e12 * scratch[n2 + c]
                inner = 0.0
                for d in range(n4):
                    inner += params[j + d] * scratch[n2 + n3 + d]
                acc += e123 * inner
                j += n4
    return acrobot_squash(acc, vector)


def acrobot_linearisation():
    """(A, B) of the continuous acrobot linearised about upright at rest.

    State (th1 - pi/2, th2, th1_dot, th2_dot). At th1 = pi/2, th2 = 0:
    q_ddot = D^-1 (-dphi/dq dq + (0, tau)), with D the inertia matrix and
    dphi/dq the gravity Jacobian; gives A[2:, :2] = [[12.6, -12.6], [-16.8, 46.2]]
    and B = (0, 0, -30/7, 96/7) for the paper's constants. D^-1 and the products are exact
    rationals of the float64 constants, rounded once: no BLAS, so the same bits on every machine.
    """
    f = Fraction
    d11 = f(ACRO_M1) * f(ACRO_LC1) ** 2 + f(ACRO_M2) * (f(ACRO_L1) ** 2 + f(ACRO_LC2) ** 2
                                                        + 2 * f(ACRO_L1) * f(ACRO_LC2)) + f(ACRO_I1) + f(ACRO_I2)
    d12 = f(ACRO_M2) * (f(ACRO_LC2) ** 2 + f(ACRO_L1) * f(ACRO_LC2)) + f(ACRO_I2)
    d22 = f(ACRO_M2) * f(ACRO_LC2) ** 2 + f(ACRO_I2)
    det = d11 * d22 - d12 * d12
    inertia_inv = ((d22 / det, -d12 / det), (-d12 / det, d11 / det))
    # -d(phi)/dq at upright: sin(pi/2) = 1 and the cos terms vanish.
    g1 = (f(ACRO_M1) * f(ACRO_LC1) + f(ACRO_M2) * f(ACRO_L1)) * f(ACRO_GRAVITY)
    g2 = f(ACRO_M2) * f(ACRO_LC2) * f(ACRO_GRAVITY)
    stiffness = ((g1 + g2, g2), (g2, g2))
    a = np.zeros((4, 4))
    a[0, 2] = a[1, 3] = 1.0
    for i in range(2):
        for j in range(2):
            a[2 + i, j] = float(inertia_inv[i][0] * stiffness[0][j] + inertia_inv[i][1] * stiffness[1][j])
    b = np.zeros((4, 1))
    b[2:, 0] = [float(inertia_inv[0][1]), float(inertia_inv[1][1])]
    return a, b


@functools.cache
def _default_acrobot_gain():
    """:func:`lqrd_gain` of the linearised acrobot, Q = I, R = 1, dt = ACRO_DT, as a tuple.

    Computed once per process: the decimal arithmetic takes about 12 ms, and ``experiment`` builds a
    policy per trial.
    """
    a, b = acrobot_linearisation()
    return tuple(lqrd_gain(a, b, np.eye(4), np.eye(1), ACRO_DT).ravel())


class AcrobotRBFLQRPolicy:
    """The acrobot controller: 2 tanh(RBF) swing-up, LQR inside the goal box (paper 3.3).

    Defaults are the authors' code: angle centres linspace(-pi/4, 3pi/4, 4),
    velocity centres linspace(-9, 9, 4), widths (0.25, 0.25, 2.25, 2.25),
    257 parameters (bias first), parameters in [-300, 300]. The paper's text
    (centres up to 5pi/4, velocity widths 4.5) is available through the
    arguments. The LQR gain is computed with :func:`lqrd_gain` (Q = I, R = 1,
    dt = 0.01 s) unless ``gain`` is given. ``vector``: sin, exp and tanh from
    :mod:`mcsps_ros.core.vmath` (``maths="vector"``; the lane kernels' SIMD maths).
    """

    def __init__(self, centres=None, widths=(0.25, 0.25, 2.25, 2.25), bounds=(-300.0, 300.0), gain=None,
                 vector=False):
        if centres is None:
            angles = np.linspace(-math.pi / 4, 3 * math.pi / 4, 4)
            speeds = np.linspace(-9.0, 9.0, 4)
            centres = (angles, angles, speeds, speeds)
        self.centres = tuple(_grid_axis(c, f"centres[{k}]") for k, c in enumerate(centres))
        if len(self.centres) != 4:
            raise ValueError(f"AcrobotRBFLQRPolicy needs centres for 4 state axes, got {len(self.centres)}")
        if len(widths) != 4:
            raise ValueError(f"AcrobotRBFLQRPolicy needs 4 widths, got {len(widths)}")
        self.widths = np.array([_positive(w, f"widths[{k}]") for k, w in enumerate(widths)])
        self.inv_two_s_sq = 1.0 / (2.0 * self.widths ** 2)
        self.bounds = _check_bounds(bounds)
        if gain is None:
            gain = np.array(_default_acrobot_gain())
        self.gain = check_parameters(np.ravel(gain), 4, "LQR gain")
        self.n_parameters = 1 + int(np.prod([c.size for c in self.centres]))
        self._scratch = np.empty(sum(c.size for c in self.centres[1:]))
        # cos and sin of the angle centres, the form the angle factors take (acrobot_angle_exponent).
        self.centre_trig = (acrobot_centre_trig(self.centres[0]), acrobot_centre_trig(self.centres[1]))
        self.vector = bool(vector)  # sin/exp/tanh from mcsps_ros.core.vmath (the kernels' "vector" maths)

    def torque(self, params, state):
        """Torque in N m for the 4-component ``state``."""
        return float(acrobot_torque(params, float(state[0]), float(state[1]), float(state[2]), float(state[3]),
                                    *self.kernel_grid(), self.inv_two_s_sq, self.gain, self._scratch, self.vector))

    def kernel_grid(self):
        """``(trig1, trig2, m3, m4)``: the centres as :func:`acrobot_torque` takes them."""
        return self.centre_trig[0], self.centre_trig[1], self.centres[2], self.centres[3]


def _check_bounds(bounds):
    lower, upper = (float(v) for v in bounds)
    if not (math.isfinite(lower) and math.isfinite(upper) and lower < upper):
        raise ValueError(f"parameter bounds must be finite with lower < upper, got {bounds!r}")
    return lower, upper
