"""Gibbs RBF and acrobot RBF/LQR policies: features, probabilities, the toss, LQR gain, bad input."""

import math
import os
import platform
import subprocess
import sys

import numpy as np
import pytest
import scipy.linalg

from mcsps_ros.core.plants import acrobot_trig
from mcsps_ros.core.policies import (AcrobotRBFLQRPolicy, GibbsRBFPolicy, acrobot_angle_exponent, acrobot_centre_trig,
                                     acrobot_linearisation, check_parameters, gibbs_probabilities, gibbs_rbf_features,
                                     lqrd_gain)

PUBLISHED_K = np.array([-240.7946, -59.8844, -88.3753, -25.8847])


def features(policy, state):
    phi = np.empty(policy.n_features + policy.centres[1].size)
    gibbs_rbf_features(state[0], state[1], policy.centres[0], policy.centres[1], policy.inv_two_sigma_sq,
                       policy.state_low, policy.state_span, phi)
    return phi[:policy.n_features]


def test_pendulum_features_by_hand():
    pol = GibbsRBFPolicy.for_pendulum()
    phi = features(pol, (0.0, 0.0))
    # Centres (theta outer, theta_dot inner); sigma = 1: exp(-((pi/4)^2 + 1) / 2) at a corner.
    corner = math.exp(-((math.pi / 4) ** 2 + 1.0) / 2.0)
    assert phi[4] == 1.0
    assert phi[0] == pytest.approx(corner, rel=1e-14)
    assert phi[1] == pytest.approx(math.exp(-(math.pi / 4) ** 2 / 2), rel=1e-14)  # (-pi/4, 0)
    assert phi[3] == pytest.approx(math.exp(-0.5), rel=1e-14)                      # (0, -1)


def test_mountain_car_features_use_the_scaled_state():
    pol = GibbsRBFPolicy.for_mountain_car()
    phi = features(pol, (-1.2, -0.07))   # scaled (0, 0): the first centre
    assert phi[0] == pytest.approx(1.0)
    assert phi[8] == pytest.approx(math.exp(-2.0 / (2 * 0.09)))
    phi = features(pol, (0.5, 0.07))     # scaled (1, 1): the last centre
    assert phi[8] == pytest.approx(1.0)


def test_probabilities_and_toss():
    pol = GibbsRBFPolicy.for_pendulum()
    p = np.zeros(30)
    assert pol.action(p, (0.0, 0.0), 0.33) == -1
    assert pol.action(p, (0.0, 0.0), 0.34) == 0
    assert pol.action(p, (0.0, 0.0), 0.67) == 1
    # Constants (0, 0, ln 2): P = (1/4, 1/4, 1/2).
    p[20] = math.log(2.0)
    probs = gibbs_probabilities(p, np.zeros(9), 9)
    assert probs == pytest.approx((0.25, 0.25, 0.5), abs=1e-15)
    assert [pol.action(p, (0.3, 0.2), u) for u in (0.24, 0.26, 0.49, 0.51)] == [-1, 0, 0, 1]


def test_large_logits_do_not_overflow():
    pol = GibbsRBFPolicy.for_pendulum()
    p = np.zeros(30)
    p[11:20] = 100.0   # action 0: logit up to ~ 100 * 9 at the centre
    p[1:10] = -100.0
    probs = gibbs_probabilities(p, features(pol, (0.0, 0.0)), 9)
    assert all(math.isfinite(x) for x in probs)
    assert probs[1] == pytest.approx(1.0)
    assert pol.action(p, (0.0, 0.0), 0.999) == 0


def test_parameter_counts_follow_the_grid():
    assert GibbsRBFPolicy.for_pendulum().n_parameters == 30
    assert GibbsRBFPolicy.for_mountain_car().n_parameters == 30
    assert GibbsRBFPolicy((np.linspace(-1, 1, 5), np.linspace(-1, 1, 4)), 0.5).n_parameters == 3 * 21
    assert AcrobotRBFLQRPolicy().n_parameters == 257


def test_linearisation_matches_reference():
    a, b = acrobot_linearisation()
    expected_a = np.array([[0, 0, 1, 0], [0, 0, 0, 1], [12.6, -12.6, 0, 0], [-16.8, 46.2, 0, 0]])
    np.testing.assert_allclose(a, expected_a, atol=1e-12)
    np.testing.assert_allclose(b.ravel(), [0, 0, -30 / 7, 96 / 7], atol=1e-12)


def test_lqrd_gain_matches_published_k():
    a, b = acrobot_linearisation()
    k = lqrd_gain(a, b, np.eye(4), np.eye(1), 0.01).ravel()
    np.testing.assert_allclose(k, PUBLISHED_K, atol=1e-4)
    np.testing.assert_allclose(AcrobotRBFLQRPolicy().gain, PUBLISHED_K, atol=1e-4)
    np.testing.assert_array_equal(AcrobotRBFLQRPolicy().gain, k)  # the policy's (cached) default is this gain


def scipy_lqrd_gain(a, b, q, r, dt):
    """The same gain through scipy and BLAS (the route of earlier releases): a reference to ~1e-11."""
    n, m = b.shape
    az = np.zeros((n + m, n + m))
    az[:n, :n], az[:n, n:] = a, b
    e = scipy.linalg.expm(np.block([[-az.T, scipy.linalg.block_diag(q, r)], [np.zeros_like(az), az]]) * dt)
    phi = e[n + m:, n + m:]
    w = phi.T @ e[:n + m, n + m:]
    ad, bd, qd, nd, rd = phi[:n, :n], phi[:n, n:], w[:n, :n], w[:n, n:], w[n:, n:]
    p = scipy.linalg.solve_discrete_are(ad, bd, qd, rd, s=nd)
    return np.linalg.solve(rd + bd.T @ p @ bd, bd.T @ p @ ad + nd.T)


@pytest.mark.parametrize("q, r, dt", [(np.eye(4), np.eye(1), 0.01), (np.diag([10.0, 5.0, 1.0, 0.5]), 3 * np.eye(1), 0.05),
                                      (np.eye(4), np.eye(1), 0.2)])
def test_lqrd_gain_equals_scipy_route(q, r, dt):
    a, b = acrobot_linearisation()
    k = lqrd_gain(a, b, q, r, dt)
    assert k.shape == (1, 4)
    np.testing.assert_allclose(k, scipy_lqrd_gain(a, b, q, r, dt), rtol=1e-9)


def test_lqrd_gain_of_a_two_input_plant_equals_scipy_route():
    a = np.array([[0.0, 1.0, 0.0], [2.0, -0.5, 1.0], [0.0, 0.0, -1.0]])
    b = np.array([[0.0, 0.0], [1.0, 0.5], [0.0, 1.0]])
    k = lqrd_gain(a, b, np.eye(3), np.diag([1.0, 2.0]), 0.1)
    np.testing.assert_allclose(k, scipy_lqrd_gain(a, b, np.eye(3), np.diag([1.0, 2.0]), 0.1), rtol=1e-9)


def test_lqrd_gain_rejects_an_unstabilisable_plant():
    # The unstable second state has no input and no coupling: no gain stabilises it.
    a, b = np.diag([0.0, 1.0]), np.array([[1.0], [0.0]])
    with pytest.raises(ValueError, match="lqrd_gain"):
        lqrd_gain(a, b, np.eye(2), np.eye(1), 0.1)


@pytest.mark.skipif(platform.machine() != "x86_64", reason="OpenBLAS core type names of x86-64")
def test_acrobot_gain_bits_do_not_depend_on_the_blas_kernels():
    # OpenBLAS picks its kernels by CPU; forcing other core types stands in for other machines. With numpy's
    # matrix routines the gain differed in its last 17 bits between Haswell and SkylakeX kernels.
    script = ("from mcsps_ros.core.policies import AcrobotRBFLQRPolicy as P, acrobot_linearisation as L; "
              "p = P(); a, b = L(); print(p.gain.tobytes().hex(), a.tobytes().hex(), b.tobytes().hex(), "
              "p.centre_trig[0].tobytes().hex())")
    outputs = set()
    for core in ("Prescott", "Sandybridge", "Haswell"):
        env = dict(os.environ, OPENBLAS_CORETYPE=core)
        done = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, check=True)
        outputs.add(done.stdout)
    policy = AcrobotRBFLQRPolicy()
    outputs.add(" ".join(x.tobytes().hex() for x in (policy.gain, *acrobot_linearisation(), policy.centre_trig[0]))
                + "\n")
    assert len(outputs) == 1


def test_acrobot_switches_to_lqr_in_the_goal_box():
    pol = AcrobotRBFLQRPolicy()
    p = np.full(257, 300.0)  # the RBF would saturate at +2
    # In the box: tau = -K . (0.001, 0, 0, 0) = 0.2408 N m.
    assert pol.torque(p, (math.pi / 2 + 0.001, 0.0, 0.0, 0.0)) == pytest.approx(-pol.gain[0] * 0.001)
    # Far from upright the LQR would ask for more than 2 N m: clamped (the authors' [-2, -2] bug not copied).
    assert pol.torque(p, (math.pi / 2 + 0.1, 0.0, 0.0, 0.0)) == 2.0
    assert pol.torque(p, (math.pi / 2 - 0.1, 0.0, 0.0, 0.0)) == -2.0
    # Outside: 2 tanh(RBF); hanging down at rest.
    assert pol.torque(p, (1.5 * math.pi, 0.0, 0.0, 0.0)) == pytest.approx(2.0)
    assert pol.torque(np.zeros(257), (1.5 * math.pi, 0.0, 0.0, 0.0)) == 0.0


def test_acrobot_rbf_by_hand_for_one_weight():
    pol = AcrobotRBFLQRPolicy()
    p = np.zeros(257)
    p[0] = 0.1
    p[1] = 0.5  # centre (-pi/4, -pi/4, -9, -9)
    th1, th2, d1, d2 = 0.0, 0.0, -8.0, -9.5
    e = math.exp(-math.sin(th1 + math.pi / 4) ** 2 / (2 * 0.25 ** 2) - math.sin(th2 + math.pi / 4) ** 2
                 / (2 * 0.25 ** 2) - (d1 + 9) ** 2 / (2 * 2.25 ** 2) - (d2 + 9) ** 2 / (2 * 2.25 ** 2))
    assert pol.torque(p, (th1, th2, d1, d2)) == pytest.approx(2 * math.tanh(0.1 + 0.5 * e), rel=1e-12)


@pytest.mark.parametrize("vector", [False, True])
def test_acrobot_angle_exponent_from_the_states_sine_and_cosine(vector):
    # sin(th - c) = sin th cos c - cos th sin c, with the state's sin and cos as the plant's step takes them:
    # close to -sin^2(th - c) / (2 s^2) over the whole angle range, and 0 (or nearly) at the centre itself.
    inv = 1.0 / (2 * 0.25 ** 2)
    centres = np.linspace(-math.pi / 4, 3 * math.pi / 4, 4)
    trig = acrobot_centre_trig(centres)
    np.testing.assert_array_equal(trig, [[math.cos(c) for c in centres], [math.sin(c) for c in centres]])
    worst = 0.0
    for th in np.r_[np.linspace(-math.pi, 1.5 * math.pi, 2001), centres]:
        s1, c1, s2, c2 = acrobot_trig(th, -th, vector)
        for k, c in enumerate(centres):
            got = acrobot_angle_exponent.py_func(s1, c1, trig[0, k], trig[1, k], inv)
            worst = max(worst, abs(got + math.sin(th - c) ** 2 * inv))
            assert got <= 0.0
            other = acrobot_angle_exponent.py_func(s2, c2, trig[0, k], trig[1, k], inv)
            worst = max(worst, abs(other + math.sin(-th - c) ** 2 * inv))
    assert worst < 2e-14  # exponents up to inv = 8; measured 6.2e-15 with either maths
    for k, c in enumerate(centres):
        s1, c1, _, _ = acrobot_trig(c, 0.0, vector)
        # exactly 0 with libm; the vector sine (within 2 ulp of libm's) leaves at most about 1e-31
        assert abs(acrobot_angle_exponent.py_func(s1, c1, trig[0, k], trig[1, k], inv)) < 1e-29


def test_paper_centres_and_widths_are_an_option():
    angles = np.linspace(-math.pi / 4, 5 * math.pi / 4, 4)
    speeds = np.linspace(-9, 9, 4)
    pol = AcrobotRBFLQRPolicy(centres=(angles, angles, speeds, speeds), widths=(0.25, 0.25, 4.5, 4.5))
    assert pol.n_parameters == 257
    assert pol.centres[0][-1] == pytest.approx(5 * math.pi / 4)


@pytest.mark.parametrize("params, message", [
    (np.zeros(29), "expects 30 parameters"),
    (np.zeros((2, 15)), "expects 30 parameters"),
    (np.r_[np.zeros(29), np.nan], "finite; index 29"),
    (np.r_[np.inf, np.zeros(29)], "finite; index 0"),
    (["a"] * 30, "not numbers"),
])
def test_bad_parameter_vectors_are_rejected(params, message):
    with pytest.raises(ValueError, match=message):
        check_parameters(params, 30)


@pytest.mark.parametrize("kwargs, message", [
    ({"sigma": 0.0}, "sigma must be a positive"),
    ({"sigma": float("nan")}, "sigma must be a positive"),
    ({"bounds": (1.0, -1.0)}, "lower < upper"),
    ({"centres": ((), (0.0,))}, "non-empty"),
])
def test_bad_policy_configuration_is_rejected(kwargs, message):
    with pytest.raises(ValueError, match=message):
        GibbsRBFPolicy.for_pendulum(**kwargs)


@pytest.mark.parametrize("args, match", [
    ((np.eye(4), np.ones((4, 1)), np.eye(4), np.eye(1), 0.0), "sample time"),
    ((np.eye(4), np.ones((4, 1)), np.eye(4), np.eye(1), float("nan")), "sample time"),
    ((np.eye(4), np.ones((4, 1)), np.eye(3), np.eye(1), 0.01), "do not fit"),
    ((np.full((4, 4), np.inf), np.ones((4, 1)), np.eye(4), np.eye(1), 0.01), "finite"),
])
def test_lqrd_gain_rejects_bad_input(args, match):
    with pytest.raises(ValueError, match=match):
        lqrd_gain(*args)
