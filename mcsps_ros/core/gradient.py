"""Likelihood-ratio policy gradient (GPOMDP with a baseline) on the Gibbs RBF policy.

The paper (section 3.1) compares MCSPS with "a standard gradient ascent of
the value function [1]" that needed about 200,000 pendulum trajectories, and
names its meta-parameters: learning rate and forgetting factor. This module
is that comparison method, on the same problem objects, policy and budget
accounting as the swarm (every simulated trajectory counts; re-tests do not).

Estimator (GPOMDP / REINFORCE with a baseline, Baxter & Bartlett 2001;
Williams 1992). For a batch of N trajectories of the current policy pi_theta,

    g = 1/N sum_n sum_t grad log pi(a_t^n | s_t^n) (G_t^n - b_t^n),
    G_t = sum_{t' >= t} gamma^(t' - t) r_t'       (discounted reward to go)

with the problem's own per-step rewards (pendulum: 0, and -1 at the fall;
mountain car: -1 per step) and gamma the forgetting factor. With gamma < 1 a
later fall is a smaller penalty, which is what makes the pendulum's
one-reward signal informative. (As usual for GPOMDP, the gamma^t weight of
the exact discounted gradient is left out: gamma acts as a bias-variance
trade-off on the undiscounted objective, Baxter & Bartlett's beta.) The baseline b_t^n is the leave-one-out mean
of G_t over the other trajectories of the batch still running at step t (an
unbiased, time-dependent baseline). For the Gibbs policy of paper 3.1,

    d log P_a / d c_i = [i = a] - P_i,   d log P_a / d a_ij = ([i = a] - P_i) phi_j(s).

Update: theta <- clip(theta + alpha g, bounds), plain gradient ascent with a
constant learning rate alpha; the initial policy is theta = 0 (uniformly
random actions) unless given.

Each step computes g in one compiled call, :func:`gpomdp_score` (returns,
baseline and score of the batch together, in scratch arrays of the run), on recorded arrays the problem reuses from step to step
(:class:`~mcsps_ros.core.problems.RecordingPool`). :meth:`PolicyGradient.gradient`
is the plain route they replaced (:func:`gpomdp_weights`, then
:func:`gibbs_weighted_score`), kept as the reference:
:class:`ReferencePolicyGradient` runs it, and on a problem with
``reuse_recording_buffers`` False gives the same history bit for bit (tested).
"""

import time

import numpy as np
from numba import njit

from .policies import gibbs_probabilities, gibbs_rbf_features
from .problems import _GibbsProblem
from .search import IterationRecord, MonteCarloEvaluator, _at_least_one, drive, seed_streams

# Settings used for the paper comparison unless overridden. The paper gives none; these were picked
# by a small sweep (alpha in 0.5..100, gamma in 0.9..0.99, N = 10) on two seeds of 20,000
# trajectories each: larger alpha collapses to an always-push policy, gamma = 0.99 learns slowly.
DEFAULT_LEARNING_RATE = 2.0
DEFAULT_DISCOUNT = 0.9        # forgetting factor: credit reaches about 10 steps (1 s) back from a fall
DEFAULT_BATCH = 10            # trajectories per gradient estimate
DEFAULT_RETEST_EVERY = 10     # gradient steps between re-tests of the current policy


@njit(cache=True)
def gibbs_weighted_score(params, states, commands, steps, weights, centres0, centres1, inv_two_sigma_sq, low,
                         span, grad):
    """Add sum_n sum_t weights[n, t] grad log pi(a_t^n | s_t^n) into ``grad`` (length 3 (1 + n_features)).

    ``states[n, t]`` is the pre-step state of step t, ``commands[n, t]`` the
    action in {-1, 0, 1} taken there, ``steps[n]`` the episode length (the
    arrays of :meth:`Problem.rollout` with ``record=True``, flattened to N rows).
    """
    n_features = centres0.shape[0] * centres1.shape[0]
    stride = 1 + n_features
    phi = np.empty(n_features + centres1.shape[0])
    for n in range(steps.shape[0]):
        for t in range(steps[n]):
            w = weights[n, t]
            if w == 0.0:
                continue
            gibbs_rbf_features(states[n, t, 0], states[n, t, 1], centres0, centres1, inv_two_sigma_sq, low, span,
                               phi)
            p0, p1, p2 = gibbs_probabilities(params, phi, n_features)
            a = int(commands[n, t]) + 1
            for i in range(3):
                p = p0 if i == 0 else (p1 if i == 1 else p2)
                d = w * ((1.0 if i == a else 0.0) - p)
                base = i * stride
                grad[base] += d
                for j in range(n_features):
                    grad[base + 1 + j] += d * phi[j]


def rewards_to_go(rewards, steps, discount):
    """G_t = sum_{t' >= t} gamma^(t' - t) r_t' for each row of ``rewards`` (N, T); zero past the end.

    With :func:`leave_one_out_baseline`, the readable reference of :func:`gpomdp_weights` (which the
    gradient uses; the tests check that both give the same bits).
    """
    # lfilter runs the recursion G_t = r_t + gamma G_{t+1} along the reversed time axis. Imported here:
    # scipy.signal costs every process that imports this module about a second of CPU, and only this
    # reference (the tests') uses it.
    from scipy.signal import lfilter

    r = np.where(np.arange(rewards.shape[1])[None, :] < steps[:, None], rewards, 0.0)
    return lfilter([1.0], [1.0, -discount], r[:, ::-1], axis=1)[:, ::-1]


def leave_one_out_baseline(returns, steps):
    """b_t^n: mean of G_t over the batch's other trajectories still running at t (0 if there is none)."""
    alive = np.arange(returns.shape[1])[None, :] < steps[:, None]
    total = (returns * alive).sum(axis=0)[None, :]
    count = alive.sum(axis=0)[None, :]
    others = count - alive
    with np.errstate(invalid="ignore", divide="ignore"):
        b = np.where(others > 0, (total - returns * alive) / np.maximum(others, 1), 0.0)
    return b * alive


@njit(cache=True)
def gpomdp_weights(rewards, steps, discount):
    """G_t^n - b_t^n for each row of ``rewards`` (N, T), zero past each row's end: the weights of the score.

    :func:`rewards_to_go` minus :func:`leave_one_out_baseline` in one compiled pass, with their
    operations in their order (G_t = r_t + gamma G_{t+1}; the batch total of G_t summed over rows in row
    order; b = (total - G) / others), so the same bits; the gradient calls it once per step.
    """
    n, t_max = rewards.shape
    returns = np.zeros((n, t_max))
    for i in range(n):
        g = 0.0
        for t in range(min(steps[i], t_max) - 1, -1, -1):
            g = rewards[i, t] + discount * g
            returns[i, t] = g
    weights = np.zeros((n, t_max))
    for t in range(t_max):
        total = 0.0
        count = 0
        for i in range(n):
            if t < steps[i]:
                total = returns[i, t] if count == 0 else total + returns[i, t]
                count += 1
        for i in range(n):
            if t < steps[i]:
                others = count - 1
                b = (total - returns[i, t]) / others if others > 0 else 0.0
                weights[i, t] = returns[i, t] - b
    return weights


@njit(cache=True)
def gpomdp_score(params, states, commands, rewards, steps, discount, centres0, centres1, inv_two_sigma_sq, low,
                 span, returns, total, count, phi, grad):
    """Add sum_n sum_t (G_t^n - b_t^n) grad log pi(a_t^n | s_t^n) into ``grad``: the GPOMDP score of a batch.

    :func:`gpomdp_weights` and :func:`gibbs_weighted_score` in one call, with their operations in their
    order, so the same bits: G_t = r_t + gamma G_{t+1} per row; the batch total of G_t over the rows
    still running at t, summed in row order; each step's weight G - (total - G) / others, formed where
    the score needs it rather than stored; a zero weight skipped. A batch whose returns are all zero
    (every pendulum episode balanced) has only zero weights and adds nothing. ``states``, ``commands``,
    ``rewards`` and ``steps`` as :func:`gibbs_weighted_score` takes them (read only to each row's end);
    ``returns`` (>= N x T), ``total``, ``count`` (>= T) and ``phi`` (n0 n1 + n1) are scratch arrays.
    """
    n = steps.shape[0]
    t_max = 0
    nonzero = False
    for i in range(n):
        t_max = max(t_max, steps[i])
        g = 0.0
        for t in range(steps[i] - 1, -1, -1):
            g = rewards[i, t] + discount * g
            returns[i, t] = g
            nonzero = nonzero or g != 0.0
    if not nonzero:
        return
    for t in range(t_max):
        count[t] = 0
    for i in range(n):
        for t in range(steps[i]):
            total[t] = returns[i, t] if count[t] == 0 else total[t] + returns[i, t]
            count[t] += 1
    n_features = centres0.shape[0] * centres1.shape[0]
    stride = 1 + n_features
    for i in range(n):
        for t in range(steps[i]):
            others = count[t] - 1
            b = (total[t] - returns[i, t]) / others if others > 0 else 0.0
            w = returns[i, t] - b
            if w == 0.0:
                continue
            # gibbs_weighted_score's step, operation for operation.
            gibbs_rbf_features(states[i, t, 0], states[i, t, 1], centres0, centres1, inv_two_sigma_sq, low, span,
                               phi)
            p0, p1, p2 = gibbs_probabilities(params, phi, n_features)
            a = int(commands[i, t]) + 1
            for k in range(3):
                p = p0 if k == 0 else (p1 if k == 1 else p2)
                d = w * ((1.0 if k == a else 0.0) - p)
                base = k * stride
                grad[base] += d
                for j in range(n_features):
                    grad[base + 1 + j] += d * phi[j]


class PolicyGradient:
    """GPOMDP gradient ascent on a Gibbs RBF problem (pendulum or mountain car).

    ``run(iterations)`` makes ``iterations`` gradient steps of ``batch``
    trajectories each and returns a history of :class:`IterationRecord` rows
    (iteration 0 is the initial policy, then every ``retest_every`` steps and
    the last one), in the same shape as the swarm's so the runner and report
    treat both alike: ``best_estimate`` is the problem's fitness (equation 4)
    of the current policy on its latest batch, ``best_metric`` the mean metric
    over ``retest_trajectories`` fresh ones. Seeds as for
    :class:`MonteCarloSwarmPolicySearch`: one ``SeedSequence(seed)`` spawns the
    (unused here) swarm stream, the training key and the re-test key.
    """

    def __init__(self, problem, seed=0, batch=DEFAULT_BATCH, retest_trajectories=500,
                 learning_rate=DEFAULT_LEARNING_RATE, discount=DEFAULT_DISCOUNT, retest_every=DEFAULT_RETEST_EVERY,
                 initial=None):
        if not isinstance(problem, _GibbsProblem):
            raise ValueError(f"the policy gradient needs a Gibbs RBF problem (pendulum, mountain_car), "
                             f"not {problem.name!r}")
        if not (np.isfinite(learning_rate) and learning_rate > 0):
            raise ValueError(f"learning rate must be positive, got {learning_rate!r}")
        if not (0.0 < discount <= 1.0):
            raise ValueError(f"discount (forgetting factor) must be in (0, 1], got {discount!r}")
        self.problem = problem
        self.batch = _at_least_one(batch, "gradient batch (trajectories per gradient)")
        self.retest_every = _at_least_one(retest_every, "retest_every")
        self.learning_rate, self.discount = float(learning_rate), float(discount)
        _, train_key, retest_key = seed_streams(seed)
        self.trainer = MonteCarloEvaluator(problem, self.batch, train_key)
        self.retester = MonteCarloEvaluator(problem, _at_least_one(retest_trajectories, "retest trajectories"),
                                            retest_key)
        theta = np.zeros(problem.n_parameters) if initial is None else initial
        self.theta = problem.check_parameters(theta)[0].copy()
        # gpomdp_score's scratch, made once: a batch's returns, and per step the batch total and count.
        pol = problem.policy
        self._returns = np.empty((self.batch, problem.max_steps))
        self._total = np.empty(problem.max_steps)
        self._count = np.empty(problem.max_steps, dtype=np.int64)
        self._phi = np.empty(pol.n_features + pol.centres[1].size)
        self.iteration = 0
        self.estimate = float("nan")
        self.history = []

    # The runner asks every method for these two.
    def best(self):
        """``(position, estimate)``: the current policy and its latest batch fitness."""
        return self.theta.copy(), self.estimate

    def gradient(self, rollouts):
        """The GPOMDP estimate g from a recorded batch (one policy, N trajectories): the plain route.

        :func:`gpomdp_weights` on the batch's rewards, then :func:`gibbs_weighted_score`: the reference
        of :meth:`batch_gradient`, which :meth:`step` uses (the same bits in one compiled call).
        """
        pol = self.problem.policy
        steps = rollouts.steps[0]
        n, t_max = steps.size, rollouts.commands.shape[2]
        states = rollouts.states[0]
        # Steps past the batch's longest episode have zero reward, return and weight in every row: leaving
        # them out changes no bit and spares work on the (N, max_steps) arrays.
        rewards = rollouts.rewards[0].reshape(n, t_max)[:, :max(1, int(steps.max()))]
        weights = gpomdp_weights(np.ascontiguousarray(rewards), steps, self.discount)
        grad = np.zeros(self.problem.n_parameters)
        gibbs_weighted_score(self.theta, states, rollouts.commands[0], steps, weights, pol.centres[0],
                             pol.centres[1], pol.inv_two_sigma_sq, pol.state_low, pol.state_span, grad)
        return grad / n

    def batch_gradient(self, rollouts):
        """:meth:`gradient`'s g, bit for bit, from one :func:`gpomdp_score` call on the run's scratch arrays."""
        pol = self.problem.policy
        steps = rollouts.steps[0]
        grad = np.zeros(self.problem.n_parameters)
        gpomdp_score(self.theta, rollouts.states[0], rollouts.commands[0], rollouts.rewards[0], steps, self.discount,
                     pol.centres[0], pol.centres[1], pol.inv_two_sigma_sq, pol.state_low, pol.state_span,
                     self._returns, self._total, self._count, self._phi, grad)
        return grad / steps.size

    def step(self):
        """One gradient step on a fresh batch; returns the batch's fitness estimate (before the step)."""
        return drive(self.step_requests(), self.problem)

    def step_requests(self):
        """:meth:`step` as a request generator: yields the batch's recorded request, is sent its rollouts."""
        rollouts = yield self.trainer.request(self.theta, record=True)
        self.estimate = float(self.problem.fitness(rollouts)[0])
        lower, upper = self.problem.bounds
        self.theta = np.clip(self.theta + self.learning_rate * self.batch_gradient(rollouts), lower, upper)
        self.iteration += 1
        return self.estimate

    def _record_requests(self, seconds):
        rollouts = yield self.retester.request(self.theta)
        metric = float(self.problem.metric(rollouts)[0])
        record = IterationRecord(self.iteration, self.estimate, metric, self.trainer.trajectories_used, 0, seconds)
        self.history.append(record)
        return record

    def run(self, iterations, callback=None):
        """Make ``iterations`` gradient steps; ``callback(record)`` after each re-test (stop by returning False)."""
        return drive(self.requests(iterations, callback), self.problem)

    def requests(self, iterations, callback=None):
        """:meth:`run` as a request generator (as :meth:`MonteCarloSwarmPolicySearch.requests`); returns the history."""
        target = int(iterations)
        if target < 0:
            raise ValueError(f"iterations must be >= 0, got {iterations}")
        start = time.perf_counter()
        if not self.history:
            record = yield from self._record_requests(0.0)
            if callback is not None and callback(record) is False:
                return self.history
        while self.iteration < target:
            yield from self.step_requests()
            if self.iteration % self.retest_every == 0 or self.iteration == target:
                now = time.perf_counter()
                record = yield from self._record_requests(now - start)
                start = now
                if callback is not None and callback(record) is False:
                    break
        return self.history


class ReferencePolicyGradient(PolicyGradient):
    """:class:`PolicyGradient` by the plain :meth:`~PolicyGradient.gradient` each step, the route before
    :func:`gpomdp_score`. The same history, bit for bit; the tests and ``benchmarks/reproduce_profile.py``
    compare the two. (The route before the recording pool too, if the problem that serves its batches
    has ``reuse_recording_buffers`` set to False.)"""

    def batch_gradient(self, rollouts):
        return self.gradient(rollouts)

