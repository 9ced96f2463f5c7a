"""The likelihood-ratio policy gradient (mcsps_ros.core.gradient): estimator pieces, budget, improvement."""

import numpy as np
import pytest

from mcsps_ros.core.gradient import PolicyGradient, gibbs_weighted_score, gpomdp_weights, leave_one_out_baseline, rewards_to_go
from mcsps_ros.core.policies import gibbs_probabilities, gibbs_rbf_features
from mcsps_ros.core.problems import make_problem


def _log_likelihood(problem, theta, states, actions):
    pol = problem.policy
    phi = np.empty(pol.n_features + pol.centres[1].size)
    total = 0.0
    for s, a in zip(states, actions):
        gibbs_rbf_features(s[0], s[1], pol.centres[0], pol.centres[1], pol.inv_two_sigma_sq, pol.state_low,
                           pol.state_span, phi)
        total += np.log(gibbs_probabilities(theta, phi, pol.n_features)[int(a) + 1])
    return total


@pytest.mark.parametrize("name", ["pendulum", "mountain_car"])
def test_score_matches_finite_differences(name):
    problem = make_problem(name)
    rng = np.random.default_rng(3)
    theta = rng.normal(0, 1.0, problem.n_parameters)
    r = problem.rollout(theta, np.arange(2)[None, :], 11, record=True)
    steps = r.steps[0]
    weights = np.ones((2, r.commands.shape[2]))
    grad = np.zeros(problem.n_parameters)
    pol = problem.policy
    gibbs_weighted_score(theta, r.states[0], r.commands[0], steps, weights, pol.centres[0], pol.centres[1],
                         pol.inv_two_sigma_sq, pol.state_low, pol.state_span, grad)
    states = np.concatenate([r.states[0, n, :steps[n]] for n in range(2)])
    actions = np.concatenate([r.commands[0, n, :steps[n]] for n in range(2)])
    numeric = np.zeros_like(grad)
    h = 1e-6
    for d in range(theta.size):
        e = np.zeros_like(theta)
        e[d] = h
        numeric[d] = (_log_likelihood(problem, theta + e, states, actions)
                      - _log_likelihood(problem, theta - e, states, actions)) / (2 * h)
    np.testing.assert_allclose(grad, numeric, rtol=1e-5, atol=1e-5)


def test_rewards_to_go_and_leave_one_out_baseline():
    rewards = np.array([[0.0, 0.0, -1.0, 0.0], [0.0, -1.0, 0.0, 0.0]])
    steps = np.array([3, 2])
    g = rewards_to_go(rewards, steps, 0.5)
    np.testing.assert_allclose(g, [[-0.25, -0.5, -1.0, 0.0], [-0.5, -1.0, 0.0, 0.0]])
    b = leave_one_out_baseline(g, steps)
    # each running trajectory's baseline is the other one's return while both run, 0 when alone
    np.testing.assert_allclose(b, [[-0.5, -1.0, 0.0, 0.0], [-0.25, -0.5, 0.0, 0.0]])


@pytest.mark.parametrize("name, discount", [("pendulum", 0.9), ("mountain_car", 0.99), ("mountain_car", 1.0)])
def test_compiled_weights_are_the_references_bits(name, discount, balancing_policy, pumping_policy):
    # Recorded batches with episodes of many lengths (balancing, falling, random) and the hand example.
    problem = make_problem(name)
    rng = np.random.default_rng(5)
    checked = 0
    for k in range(6):
        good = balancing_policy if name == "pendulum" else pumping_policy
        theta = good if k % 2 else rng.uniform(-3, 3, problem.n_parameters)
        r = problem.rollout(theta, np.arange(10 * k, 10 * k + 10)[None, :], 21, record=True)
        steps = r.steps[0]
        rewards = r.rewards[0][:, :steps.max()]
        g = rewards_to_go(rewards, steps, discount)
        reference = g - leave_one_out_baseline(g, steps)
        np.testing.assert_array_equal(gpomdp_weights(np.ascontiguousarray(rewards), steps, discount), reference)
        checked += np.count_nonzero(reference)
    assert checked > 200
    rewards = np.array([[0.0, 0.0, -1.0, 0.0], [0.0, -1.0, 0.0, 0.0]])
    np.testing.assert_allclose(gpomdp_weights(rewards, np.array([3, 2]), 0.5),
                               [[0.25, 0.5, -1.0, 0.0], [-0.25, -0.5, 0.0, 0.0]])


def test_budget_counts_every_trajectory():
    pg = PolicyGradient(make_problem("pendulum"), seed=1, batch=7, retest_trajectories=5, retest_every=4)
    history = pg.run(10)
    assert [r.iteration for r in history] == [0, 4, 8, 10]
    assert [r.trajectories_used for r in history] == [0, 28, 56, 70]
    lower, upper = pg.problem.bounds
    assert np.all((pg.theta >= lower) & (pg.theta <= upper))


def test_gradient_improves_pendulum_policy():
    """On a fixed seed, 150 steps of 10 trajectories (1500 in all) must clearly beat the random initial policy."""
    problem = make_problem("pendulum")
    pg = PolicyGradient(problem, seed=0, retest_trajectories=200, retest_every=150)
    history = pg.run(150)
    start, end = history[0], history[-1]
    assert end.trajectories_used == 1500
    assert end.best_metric > 5 * start.best_metric, (start, end)
    # the same on the problem's fitness (equation 4, per-step mode), fresh trajectories
    episodes = np.arange(10_000, 10_200)[None, :]
    before = problem.fitness(problem.rollout(np.zeros(30), episodes, 99))[0]
    after = problem.fitness(problem.rollout(pg.theta, episodes, 99))[0]
    assert after > before


def test_rejects_acrobot_and_bad_settings():
    with pytest.raises(ValueError, match="Gibbs"):
        PolicyGradient(make_problem("acrobot"))
    with pytest.raises(ValueError, match="discount"):
        PolicyGradient(make_problem("pendulum"), discount=1.5)
    with pytest.raises(ValueError, match="learning rate"):
        PolicyGradient(make_problem("pendulum"), learning_rate=0)
