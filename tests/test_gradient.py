"""The likelihood-ratio policy gradient (mcsps_ros.core.gradient): estimator pieces, budget, improvement; its
compiled step against the plain route it replaced, and the recording pool it records into."""

import json

import numpy as np
import pytest

from mcsps_ros.core.gradient import (PolicyGradient, ReferencePolicyGradient, gibbs_weighted_score, gpomdp_score,
                                     gpomdp_weights, leave_one_out_baseline, rewards_to_go)
from mcsps_ros.core.lockstep import run_lockstep
from mcsps_ros.core.policies import gibbs_probabilities, gibbs_rbf_features
from mcsps_ros.core.problems import RecordingPool, make_problem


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


# -- the step's compiled route against the plain one it replaced -----------------------------------------------

def _fresh(problem):
    """``problem`` with fresh recording arrays every call: the route before the recording pool."""
    problem.reuse_recording_buffers = False
    return problem


def _history(history):
    # As text: the initial estimate is NaN, which == would call different.
    return json.dumps([{k: v for k, v in r.as_dict().items() if k != "seconds"} for r in history])


def test_gpomdp_score_is_the_plain_routes_bits(balancing_policy, pumping_policy):
    # Recorded batches of many lengths (balancing, falling, random), a batch with no reward, and discount 1.
    rng = np.random.default_rng(9)
    cases = 0
    for name, good, discount in (("pendulum", balancing_policy, 0.9), ("mountain_car", pumping_policy, 1.0),
                                 ("mountain_car", pumping_policy, 0.99)):
        problem = _fresh(make_problem(name))
        pol = problem.policy
        pg = PolicyGradient(problem, discount=discount)
        for k in range(4):
            pg.theta = good if k % 2 else rng.uniform(-3, 3, problem.n_parameters)
            r = problem.rollout(pg.theta, np.arange(10 * k, 10 * k + 10)[None, :], 31, record=True)
            np.testing.assert_array_equal(pg.batch_gradient(r), pg.gradient(r))
            cases += bool(pg.gradient(r).any())
    assert cases >= 8
    # No reward at all: zero weights, so no score, and the plain route's zeros.
    problem = make_problem("pendulum")
    pol = problem.policy
    zeros = np.zeros((3, 5))
    states, commands, steps = rng.normal(size=(3, 6, 2)), np.ones((3, 5)), np.array([5, 2, 4])
    grad = np.zeros(30)
    gpomdp_score(np.ones(30), states, commands, zeros, steps, 0.9, pol.centres[0], pol.centres[1],
                 pol.inv_two_sigma_sq, pol.state_low, pol.state_span, np.empty((3, 5)), np.empty(5),
                 np.empty(5, dtype=np.int64), np.empty(12), grad)
    np.testing.assert_array_equal(grad, np.zeros(30))


@pytest.mark.parametrize("name, maths, start, steps", [
    ("pendulum", "libm", "zero", 40), ("pendulum", "vector", "partial", 30), ("mountain_car", "libm", "zero", 12)])
def test_steps_are_the_reference_routes_bit_for_bit(name, maths, start, steps, balancing_policy):
    """Every step's theta and estimate, the re-tests and the counts: PolicyGradient on pooled recordings
    against ReferencePolicyGradient (the plain gradient) on fresh ones. ``partial``: a policy between
    random and balancing, whose batches balance whole (no reward: a zero gradient) or not."""
    initial = 0.3 * balancing_policy if start == "partial" else None
    runs = [PolicyGradient(make_problem(name, maths=maths), seed=4, retest_trajectories=20, retest_every=6,
                           initial=initial),
            ReferencePolicyGradient(_fresh(make_problem(name, maths=maths)), seed=4, retest_trajectories=20,
                                    retest_every=6, initial=initial)]
    traces = []
    for pg in runs:
        estimates, thetas = [], []
        for _ in range(steps):
            estimates.append(pg.step())
            thetas.append(pg.theta.copy())
        pg.run(steps + 2)  # a re-test, two more steps, a re-test
        traces.append((np.array(estimates), np.array(thetas), _history(pg.history), pg.theta,
                       pg.trainer.trajectories_used))
    (e, t, h, theta, used), (e_ref, t_ref, h_ref, theta_ref, used_ref) = traces
    np.testing.assert_array_equal(e, e_ref)
    np.testing.assert_array_equal(t, t_ref)
    assert h == h_ref and used == used_ref == 10 * (steps + 2)
    np.testing.assert_array_equal(theta, theta_ref)
    assert np.any(np.diff(t, axis=0) != 0)  # the steps moved theta
    if start == "partial":  # batches without a reward (a zero gradient) and with one, both
        assert 0 < np.count_nonzero(e == 0) < steps


def test_lockstep_gradients_on_pooled_recordings_are_the_reference_alone(balancing_policy):
    """Three runs whose recorded batches share one call and a pooled slab a round (the rollouts a run was
    sent live on into the next round), against each reference run alone on fresh arrays."""
    serving = make_problem("pendulum")

    def runs(cls, problem_of):
        return [cls(problem_of(), seed=s, retest_trajectories=20, retest_every=5, initial=start)
                for s, start in ((1, None), (2, 0.3 * balancing_policy), (3, None))]

    together = runs(PolicyGradient, lambda: make_problem("pendulum"))
    histories = run_lockstep([pg.requests(15) for pg in together], serving)
    alone = runs(ReferencePolicyGradient, lambda: _fresh(make_problem("pendulum")))
    assert [_history(h) for h in histories] == [_history(pg.run(15)) for pg in alone]
    for a, b in zip(together, alone):
        np.testing.assert_array_equal(a.theta, b.theta)
    assert len(serving._pool._slabs) == 2  # one slab a round, alternately: the pool's two


# -- the recording pool ------------------------------------------------------------------------------------------

FIELDS = ("totals", "steps", "states", "commands", "applied", "rewards")


@pytest.mark.parametrize("name", ["pendulum", "mountain_car"])
def test_pooled_recordings_are_fresh_arrays_bit_for_bit(name, balancing_policy, pumping_policy):
    pooled, fresh = make_problem(name), _fresh(make_problem(name))
    good = balancing_policy if name == "pendulum" else pumping_policy
    # Calls of the scalar kernel (< 8 episodes) and of the lanes, shrinking and growing, each a mix of
    # policies whose episodes are short (random actions) and long (good), so that rows are reused with
    # old entries past their new ends.
    mixes = [(good, 0), (0, good), (good,), (0, 0, good), (0,), (good, 0, good), (0, good)]
    shortened = 0
    previous = np.zeros(0, dtype=np.int64)
    for k, (mix, per) in enumerate(zip(mixes, (6, 6, 3, 7, 5, 3, 10))):
        params = np.array([np.zeros(30) if isinstance(q, int) else q for q in mix])
        episodes = np.arange(100 * k, 100 * k + params.shape[0] * per).reshape(params.shape[0], per)
        a, b = pooled.rollout(params, episodes, 17, record=True), fresh.rollout(params, episodes, 17, record=True)
        for field in FIELDS:
            np.testing.assert_array_equal(getattr(a, field), getattr(b, field), err_msg=f"call {k}: {field}")
        steps = a.steps.reshape(-1)
        rows = min(steps.size, previous.size)
        shortened += np.count_nonzero(steps[:rows] < previous[:rows])
        previous = np.maximum(steps, np.pad(previous, (0, max(0, steps.size - previous.size)))[:steps.size])
        if k == 3:
            held, kept = a, {field: getattr(b, field) for field in FIELDS}
    assert shortened > 5
    for field in FIELDS:  # the rollouts still held were not overwritten by the calls after them
        np.testing.assert_array_equal(getattr(held, field), kept[field], err_msg=field)
    assert len(pooled._pool._slabs) == 2
    with pytest.raises(ValueError, match="read-only"):
        held.states[0, 0, 0, 0] = 1.0
    fresh.rollout(params, episodes, 17, record=True).states[0, 0, 0, 0] = 1.0  # fresh arrays stay writable


def test_pool_hands_out_a_slab_only_when_nothing_refers_to_it():
    pool = RecordingPool(2, 6, slabs=2, max_bytes=10_000)
    slab, views = pool.take(4)
    for view in views:
        view[...] = 7.0  # a kernel that failed after writing anywhere
    pool.settle(slab, views, None)
    other, other_views = pool.take(3)
    assert other is not slab  # views of the first are still alive
    del views, other_views, view
    again, views = pool.take(3)
    assert again is slab  # free again, and the first that fits
    states, *per_step = views
    states[:, :3] = 1.0
    for a in per_step:
        a[:, :2] = 1.0
    pool.settle(again, views, np.array([2, 2, 2]))  # past the ends: the zeros back, whatever was there
    assert np.all(states[:, 3:] == 0) and all(np.all(a[:, 2:] == 0) for a in per_step)
    assert all(not a.flags.writeable for a in views)
    assert pool.take(1000) is None  # above max_bytes: fresh arrays
