"""The lane kernels and the vector maths: accuracy, and the same bits on every path."""

import math

import numba
import numpy as np
import pytest
from numba import njit

from mcsps_ros.core import problems
from mcsps_ros.core.plants import mountain_car_step, pendulum_step
from mcsps_ros.core.policies import gibbs_rbf_action, softmax_weights
from mcsps_ros.core.problems import make_problem
from mcsps_ros.core.search import MonteCarloSwarmPolicySearch
from mcsps_ros.core.vmath import vcos, vexp, vsin, vtanh, whole_to_int

KEY = 0x5EED_1234_ABCD
GIBBS = ["pendulum", "mountain_car"]


def _loop(f):
    @njit
    def run(x, out):
        for i in range(x.size):
            out[i] = f(x[i])

    return run


@njit
def _libm(kind, x, out):
    for i in range(x.size):
        if kind == 3:
            out[i] = math.tanh(x[i])
        else:
            out[i] = math.exp(x[i]) if kind == 0 else (math.sin(x[i]) if kind == 1 else math.cos(x[i]))


@pytest.mark.parametrize("f, kind, low, high, max_ulp", [
    (vexp, 0, -745.0, 709.7, 1), (vexp, 0, -40.0, 0.0, 1),
    (vsin, 1, -10.0, 10.0, 1), (vcos, 2, -10.0, 10.0, 1),
    (vsin, 1, -8e5, 8e5, 2), (vcos, 2, -8e5, 8e5, 2),
    # tanh: near 0 (no cancellation: relative accuracy holds down to the subnormals), where the acrobot's
    # 2 tanh(acc) is not saturated, and far out (1.0 from about 19.1 on).
    (vtanh, 3, -1e-300, 1e-300, 4), (vtanh, 3, -1e-6, 1e-6, 4), (vtanh, 3, -1.0, 1.0, 4),
    (vtanh, 3, -25.0, 25.0, 4), (vtanh, 3, -800.0, 800.0, 4)])
def test_vector_maths_is_within_a_few_ulp_of_libm(f, kind, low, high, max_ulp):
    x = np.random.default_rng(kind).uniform(low, high, 2_000_000)
    ours, libm = np.empty_like(x), np.empty_like(x)
    _loop(f)(x, ours)
    _libm(kind, x, libm)
    ulp = np.abs(ours - libm) / np.spacing(np.abs(libm))
    assert ulp.max() <= max_ulp
    # plain Python gives the compiled bits (the reference replays call .py_func)
    with np.errstate(all="ignore"):
        np.testing.assert_array_equal([f.py_func(v) for v in x[:3000]], ours[:3000])


@njit
def _whole_to_int_all(x, out):
    for i in range(x.shape[0]):
        out[i] = whole_to_int(x[i])


def test_whole_to_int_is_the_integer_of_a_whole_float():
    x = np.concatenate([np.arange(-2000.0, 2001.0), [2.0**51 - 1, -(2.0**51 - 1), 2.0**40 + 3, -0.0]])
    out = np.empty(x.size, dtype=np.int64)
    _whole_to_int_all(x, out)
    np.testing.assert_array_equal(out, x.astype(np.int64))


@njit
def _softmax_rows(logits, vector, out):
    for i in range(logits.shape[0]):
        out[i, 0], out[i, 1], out[i, 2] = softmax_weights(logits[i, 0], logits[i, 1], logits[i, 2], vector)


def test_vector_softmax_skips_only_the_top_exponential():
    # The vector softmax evaluates two exponentials, not three: each weight must still be 1.0 at the top
    # (every tied top included) and vexp(l - top) elsewhere, bit for bit, as the per-logit rule gives.
    rng = np.random.default_rng(7)
    logits = rng.normal(0.0, 30.0, (30000, 3))
    logits[:10000] = np.round(logits[:10000] / 20.0)  # many equal logits, two- and three-way ties
    logits[10000:12000, 1] = logits[10000:12000, 0]
    logits[12000:14000, 2] = logits[12000:14000, 1]
    out = np.empty_like(logits)
    _softmax_rows(logits, True, out)
    top = logits.max(axis=1, keepdims=True)
    expected = np.empty_like(logits)
    for i, j in np.ndindex(*logits.shape):
        expected[i, j] = 1.0 if logits[i, j] == top[i, 0] else vexp(logits[i, j] - top[i, 0])
    np.testing.assert_array_equal(out, expected)
    assert ((out == 1.0).sum(axis=1) >= 1).all()
    assert ((logits == top).sum(axis=1) >= 2).sum() > 3000  # the sample has ties to get wrong


def test_vector_exp_edges():
    assert vexp(0.0) == 1.0 and vexp(-0.0) == 1.0  # the softmax's top weight stays exactly 1
    assert vexp(-800.0) == 0.0 and vexp(-745.0) == math.exp(-745.0)  # subnormal, rounded once
    assert vsin(0.0) == 0.0 and vcos(0.0) == 1.0
    assert vtanh(0.0) == 0.0 and math.copysign(1.0, vtanh(-0.0)) == -1.0  # the sign of zero, as libm
    assert vtanh(5e-324) == 5e-324 and vtanh(1e-10) == 1e-10
    assert vtanh(19.5) == 1.0 == math.tanh(19.5) and vtanh(-1e308) == -1.0 and vtanh(math.inf) == 1.0


def _mixed_params(problem, balancing_policy, n, seed):
    lo, hi = problem.bounds
    params = np.random.default_rng(seed).uniform(lo, hi, (n, problem.n_parameters))
    if problem.name == "pendulum":
        params[::3] = balancing_policy  # long episodes beside ones that fall in a few steps
    return params


@pytest.mark.parametrize("maths", ["libm", "vector"])
@pytest.mark.parametrize("name", GIBBS)
def test_lane_kernel_gives_the_scalar_kernels_bits(name, maths, balancing_policy, monkeypatch):
    problem = make_problem(name, maths=maths)
    params = _mixed_params(problem, balancing_policy, 90, seed=1)
    episodes = np.arange(270).reshape(90, 3)
    lanes = problem.rollout(params, episodes, KEY)
    monkeypatch.setattr(problems, "LANE_MIN_EPISODES", 10 ** 9)  # every batch through the scalar kernel
    scalar = problem.rollout(params, episodes, KEY)
    np.testing.assert_array_equal(lanes.totals, scalar.totals)
    np.testing.assert_array_equal(lanes.steps, scalar.steps)
    assert lanes.steps.max() > 1000 and lanes.steps.min() < 100  # lanes refilled at different times


@pytest.mark.parametrize("maths", ["libm", "vector"])
@pytest.mark.parametrize("name", GIBBS)
@pytest.mark.parametrize("n, per_policy, record", [(3, 3, False), (13, 1, True), (7, 3, True), (150, 2, False),
                                                 (150, 2, True)])
def test_lanes_that_end_early_hand_their_slot_on(name, maths, n, per_policy, record, balancing_policy, pumping_policy,
                                                 monkeypatch):
    # Episodes of very different lengths in one lane block: finished lanes are replaced by the last live
    # one (and, past 256 lanes per thread, by the next episode first); odd sizes pad the last block.
    problem = make_problem(name, maths=maths)
    params = _mixed_params(problem, balancing_policy, n, seed=n)
    if name == "mountain_car":
        params[::3] = pumping_policy  # 80-170 steps to the goal, beside 1500-step random policies
    episodes = np.arange(n * per_policy).reshape(n, per_policy) + 5
    before = numba.get_num_threads()
    try:
        numba.set_num_threads(1)  # one range: 300 episodes refill lanes, then drain them
        monkeypatch.setattr(problems, "LANE_MIN_EPISODES", 1)
        lanes = problem.rollout(params, episodes, KEY, record=record)
        monkeypatch.setattr(problems, "LANE_MIN_EPISODES", 10 ** 9)
        scalar = problem.rollout(params, episodes, KEY, record=record)
    finally:
        numba.set_num_threads(before)
    assert lanes.steps.max() == problem.max_steps and lanes.steps.min() < 200
    assert len(np.unique(lanes.steps)) >= 3  # lanes end at different times
    np.testing.assert_array_equal(lanes.totals, scalar.totals)
    np.testing.assert_array_equal(lanes.steps, scalar.steps)
    if record:
        for field in ("states", "commands", "applied", "rewards"):
            np.testing.assert_array_equal(getattr(lanes, field), getattr(scalar, field))


@pytest.mark.parametrize("name", GIBBS)
def test_vector_episode_is_the_same_alone_in_any_batch_and_thread_count(name, balancing_policy):
    problem = make_problem(name, maths="vector")
    params = _mixed_params(problem, balancing_policy, 600, seed=2)
    episodes = np.arange(1000, 1600).reshape(600, 1)
    before = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        one = problem.rollout(params, episodes, KEY)
        numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)
        many = problem.rollout(params, episodes, KEY)
        shuffled = np.random.default_rng(3).permutation(600)
        other = problem.rollout(params[shuffled], episodes[shuffled], KEY)
    finally:
        numba.set_num_threads(before)
    np.testing.assert_array_equal(one.totals, many.totals)
    np.testing.assert_array_equal(one.steps, many.steps)
    np.testing.assert_array_equal(other.steps, many.steps[shuffled])
    for k in (0, 3, 417):
        alone = problem.rollout(params[k], episodes[k:k + 1], KEY)
        assert (alone.totals[0, 0], alone.steps[0, 0]) == (many.totals[k, 0], many.steps[k, 0])


@pytest.mark.parametrize("name", GIBBS)
def test_vector_transitions_replay_through_the_scalar_reference(name, balancing_policy):
    # Step by step: each recorded transition from its recorded state, action and noise through .py_func.
    problem = make_problem(name, maths="vector")
    params = _mixed_params(problem, balancing_policy, 3, seed=4)
    result = problem.rollout(params, np.arange(6).reshape(3, 2), KEY, record=True)
    checked = 0
    for p in range(3):
        for m in range(2):
            t = int(result.steps[p, m])
            states, commands, applied, rewards = problem.reference_episode(params[p], KEY, 2 * p + m)
            assert len(rewards) == t
            np.testing.assert_array_equal(commands, result.commands[p, m, :t])
            np.testing.assert_allclose(result.states[p, m, :t + 1], states, rtol=0, atol=1e-9)
            for s in range(t):
                before = result.states[p, m, s]
                if name == "pendulum":
                    nxt = pendulum_step.py_func(before[0], before[1], result.applied[p, m, s], True)
                else:
                    nxt = mountain_car_step.py_func(before[0], before[1], int(result.commands[p, m, s]), True)
                np.testing.assert_allclose(nxt[:2], result.states[p, m, s + 1], rtol=0, atol=1e-9)
                assert nxt[2] == result.rewards[p, m, s]
            checked += t
    assert checked > 1000
    # The lane kernel (not recorded) ends every episode where the recorded scalar run does.
    plain = problem.rollout(params, np.arange(6).reshape(3, 2), KEY)
    np.testing.assert_array_equal(plain.steps, result.steps)


@pytest.mark.parametrize("name", GIBBS)
def test_vector_episode_through_the_per_step_interface_of_the_nodes(name, balancing_policy):
    # The ROS simulator calls problem.plant.step and the controller problem.command: the same bits.
    problem = make_problem(name, maths="vector")
    params = _mixed_params(problem, balancing_policy, 1, seed=5)[0]
    batch = problem.rollout(np.repeat(params[None], 40, axis=0), np.arange(40).reshape(40, 1), KEY)
    episode = 0
    state = problem.plant.initial_state(KEY, episode)
    total, steps, done = 0.0, 0, False
    while not done and steps < problem.max_steps:
        action = problem.command(params, state, KEY, episode, steps)
        state, reward, done, _ = problem.plant.step(state, int(action), KEY, episode, steps)
        total += reward
        steps += 1
    assert (total, steps) == (batch.totals[0, 0], batch.steps[0, 0])


def test_libm_history_is_unchanged_by_the_lane_kernels(monkeypatch):
    # The default maths through the lane kernels: the seed-0 history of every earlier release.
    search = MonteCarloSwarmPolicySearch(make_problem("pendulum"), seed=0)
    late = {}
    history = search.run(200, lambda r: late.setdefault("state", search.state()) if r.iteration == 180 else None)
    assert (history[-1].best_metric, history[-1].trajectories_used, history[-1].best_index) == (2993.478, 10025, 0)
    # The one-episode-at-a-time kernel gives the same records, bit for bit: from the start (short episodes)
    # and from iteration 180 on (balancing ones); the whole run through it would cost seconds more.
    monkeypatch.setattr(problems, "LANE_MIN_EPISODES", 10 ** 9)
    early = MonteCarloSwarmPolicySearch(make_problem("pendulum"), seed=0).run(30)
    resumed = MonteCarloSwarmPolicySearch(make_problem("pendulum"), seed=0)
    resumed.restore(late["state"])
    assert min(r.best_metric for r in history[180:]) > 2900
    assert [r.as_dict() | {"seconds": 0} for r in history[:31] + history[181:]] == \
        [r.as_dict() | {"seconds": 0} for r in early + resumed.run(200)[181:]]


def test_unknown_maths():
    with pytest.raises(ValueError, match="unknown maths"):
        make_problem("pendulum", maths="fast")
    with pytest.raises(ValueError, match="unknown maths"):
        make_problem("acrobot", maths="fast")
    assert make_problem("acrobot", maths="vector").plant.vector  # the acrobot has vector maths too


def test_experiment_runs_with_vector_maths(tmp_path):
    from mcsps_ros.reproduction import experiment
    from mcsps_ros.reproduction.results import load_results

    argv = ["--benchmark", "mountain_car", "--trials", "1", "--iterations", "2", "--trajectories", "2", "--retest",
            "40", "--seed", "4", "--workers", "1", "--quiet"]
    assert experiment.main(argv + ["--maths", "vector", "--out", str(tmp_path / "v")]) == 0
    res = load_results(tmp_path / "v")
    assert res.config["problem"] == {"maths": "vector"}
    again = MonteCarloSwarmPolicySearch(make_problem("mountain_car", maths="vector"), seed=res.trials[0]["seed"],
                                        trajectories=2, retest_trajectories=40)
    assert [r.best_metric for r in again.run(2)] == res.trials[0]["metric"]
    args = experiment.build_parser().parse_args(["--benchmark", "acrobot", "--maths", "vector", "--out", "x"])
    assert experiment.make_config(args)["problem"] == {"maths": "vector"}


@njit
def _differing_actions(params, states, us, c0, c1, inv, low, span):
    scratch = np.empty(12)
    diff = 0
    for i in range(us.size):
        p = params[i % params.shape[0]]
        a = gibbs_rbf_action(p, states[i, 0], states[i, 1], c0, c1, inv, low, span, us[i], scratch, False)
        b = gibbs_rbf_action(p, states[i, 0], states[i, 1], c0, c1, inv, low, span, us[i], scratch, True)
        diff += a != b
    return diff


def test_the_two_maths_rarely_part_ways(balancing_policy):
    # Not a contract (docs/kernels.md): how often libm and vector maths choose another action or end an
    # episode at another step, on seeded samples.
    pol = make_problem("pendulum").policy
    rng = np.random.default_rng(0)
    n = 2_000_000
    # Moderate logits, so that the probabilities are not all 0 or 1 and many tosses land near a threshold.
    params = rng.uniform(-100, 100, (1000, 30)) * rng.uniform(0, 0.05, (1000, 1))
    states = np.column_stack([rng.uniform(-1.5, 1.5, n), rng.uniform(-3, 3, n)])
    assert _differing_actions(params, states, rng.random(n), pol.centres[0], pol.centres[1], pol.inv_two_sigma_sq,
                              pol.state_low, pol.state_span) == 0
    libm, vector = make_problem("pendulum"), make_problem("pendulum", maths="vector")
    episodes = np.arange(2000).reshape(2000, 1)
    good = np.repeat(balancing_policy[None], 2000, axis=0)
    assert np.array_equal(libm.rollout(good, episodes, 5).steps, vector.rollout(good, episodes, 5).steps)
    rand = np.random.default_rng(1).uniform(-100, 100, (2000, 30))
    differ = int((libm.rollout(rand, episodes, 5).steps != vector.rollout(rand, episodes, 5).steps).sum())
    assert 0 < differ <= 5  # measured: 1 of 2000 random-policy episodes ends at another step
