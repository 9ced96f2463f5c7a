"""Compiled batch rollouts against the plain-Python reference, batch independence, fitness and metrics."""

import numba
import numpy as np
import pytest

from mcsps_ros.problems import make_problem
from mcsps_ros.rng import uniform01

KEY = 0x5EED_1234_ABCD


def random_params(problem, n, seed):
    lo, hi = problem.bounds
    return np.random.default_rng(seed).uniform(lo, hi, (n, problem.n_parameters))


@pytest.mark.parametrize("name", ["pendulum", "mountain_car", "acrobot"])
def test_batch_agrees_with_reference_on_states(name):
    problem = make_problem(name)
    params = random_params(problem, 4, seed=1)
    episodes = np.arange(12).reshape(4, 3)
    result = problem.rollout(params, episodes, KEY, record=True)
    checked = 0
    for p in range(4):
        for m in range(result.states.shape[1]):
            states, commands, applied, rewards = problem.reference_episode(params[p], KEY, episodes[p, m])
            t = len(rewards)
            assert result.steps[p, m] == t
            np.testing.assert_allclose(result.states[p, m, :t + 1], states, rtol=0, atol=1e-9)
            np.testing.assert_array_equal(result.commands[p, m, :t], commands)
            np.testing.assert_allclose(result.applied[p, m, :t], applied, rtol=0, atol=1e-9)
            np.testing.assert_array_equal(result.rewards[p, m, :t], rewards)
            assert result.totals[p, m] == pytest.approx(rewards.sum())
            checked += t
    assert checked > 100


def test_long_episodes_agree_with_reference(balancing_policy):
    problem = make_problem("pendulum")
    p = balancing_policy
    result = problem.rollout(p, [[5]], KEY, record=True)
    states, *_ = problem.reference_episode(p, KEY, 5)
    assert result.steps[0, 0] > 500  # long enough that drift would show
    np.testing.assert_allclose(result.states[0, 0, :len(states)], states, rtol=0, atol=1e-9)


@pytest.mark.parametrize("name", ["pendulum", "mountain_car"])
def test_episode_alone_equals_episode_in_a_batch_of_1000(name, balancing_policy):
    problem = make_problem(name)
    params = random_params(problem, 1000, seed=2)
    if name == "pendulum":
        params[417] = balancing_policy
    episodes = np.arange(1000, 2000).reshape(1000, 1)
    batch = problem.rollout(params, episodes, KEY, record=True)
    alone = problem.rollout(params[417], [[1417]], KEY, record=True)
    t = alone.steps[0, 0]
    assert batch.steps[417, 0] == t
    np.testing.assert_array_equal(batch.states[417, 0, :t + 1], alone.states[0, 0, :t + 1])
    np.testing.assert_array_equal(batch.applied[417, 0, :t], alone.applied[0, 0, :t])


def test_results_do_not_depend_on_thread_count(balancing_policy):
    problem = make_problem("pendulum")
    params = random_params(problem, 50, seed=3)
    params[::5] = balancing_policy
    episodes = np.arange(200).reshape(50, 4)
    before = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        one = problem.rollout(params, episodes, KEY)
        numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)
        many = problem.rollout(params, episodes, KEY)
    finally:
        numba.set_num_threads(before)
    np.testing.assert_array_equal(one.totals, many.totals)
    np.testing.assert_array_equal(one.steps, many.steps)


def test_episodes_differ_across_indices_and_keys(balancing_policy):
    problem = make_problem("pendulum")
    p = balancing_policy
    a = problem.rollout(p, [[0, 1]], KEY, record=True)
    b = problem.rollout(p, [[0]], KEY + 1, record=True)
    assert not np.array_equal(a.states[0, 0, 0], a.states[0, 1, 0])
    assert not np.array_equal(a.states[0, 0, 0], b.states[0, 0, 0])


def test_initial_state_comes_from_the_counter_draws():
    problem = make_problem("mountain_car")
    r = problem.rollout(np.zeros(30), [[9]], KEY, record=True)
    with np.errstate(over="ignore"):
        x = -0.75 + 0.5 * uniform01.py_func(KEY, 9, 0, 0)
        v = -0.02 + 0.04 * uniform01.py_func(KEY, 9, 0, 1)
    np.testing.assert_array_equal(r.states[0, 0, 0], [x, v])


def test_given_start_states_are_used():
    problem = make_problem("mountain_car")
    starts = np.array([[-1.2, 0.0], [0.49, 0.07]])
    r = problem.rollout(np.zeros((2, 30)), [[0], [1]], KEY, record=True, starts=starts)
    np.testing.assert_array_equal(r.states[:, 0, 0], starts)
    assert r.steps[1, 0] == 1   # 0.49 + 0.07 - ... reaches the goal in one step
    with pytest.raises(ValueError, match="starts must be"):
        problem.rollout(np.zeros((2, 30)), [[0], [1]], KEY, starts=starts[:1])


def test_pendulum_fitness_modes_and_metric(balancing_policy):
    per_step = make_problem("pendulum")
    summed = make_problem("pendulum", fitness="sum")
    params = random_params(per_step, 3, seed=4)
    params[2] = balancing_policy
    episodes = np.arange(15).reshape(3, 5)
    r = per_step.rollout(params, episodes, KEY)
    falls = r.steps < 3000
    np.testing.assert_allclose(per_step.trajectory_fitness(r), np.where(falls, -1.0 / r.steps, 0.0))
    np.testing.assert_allclose(summed.trajectory_fitness(summed.rollout(params, episodes, KEY)),
                               np.where(falls, -1.0, 0.0))
    np.testing.assert_allclose(per_step.fitness(r), (np.where(falls, -1.0 / r.steps, 0.0)).mean(axis=1))
    np.testing.assert_allclose(per_step.metric(r), r.steps.mean(axis=1))


def test_mountain_car_fitness_counts_steps_before_the_goal():
    problem = make_problem("mountain_car")
    starts = np.array([[0.45, 0.07]] * 2 + [[-0.5, 0.0]])
    params = np.zeros((1, 30))
    r = problem.rollout(params, [[0, 1, 2]], KEY, starts=starts)
    # Goal at step T: T - 1 rewards of -1, then 0. Never reached: -1500.
    np.testing.assert_array_equal(problem.trajectory_fitness(r), -(r.steps - 1) - (r.steps == 1500))
    assert problem.metric(r)[0] == pytest.approx(r.steps.mean())


def test_acrobot_fitness_is_steps_in_goal_and_deterministic():
    problem = make_problem("acrobot")
    params = random_params(problem, 3, seed=5)
    r1 = problem.rollout(params, [[0], [1], [2]], 1, record=True)
    r2 = problem.rollout(params, [[7], [8], [9]], 99)
    np.testing.assert_array_equal(r1.totals, r2.totals)
    np.testing.assert_array_equal(r1.steps, 2000)
    np.testing.assert_array_equal(problem.fitness(r1), r1.rewards[:, 0].sum(axis=1))


@pytest.mark.parametrize("name, options, message", [
    ("cartpole", {}, "unknown benchmark 'cartpole'"),
    ("pendulum", {"fitness": "mean"}, "unknown pendulum fitness"),
    ("mountain_car", {"colour": "red"}, "bad option for benchmark 'mountain_car'"),
])
def test_bad_problem_names_and_options(name, options, message):
    with pytest.raises(ValueError, match=message):
        make_problem(name, **options)


def test_rollout_rejects_bad_parameters_and_episodes():
    problem = make_problem("pendulum")
    with pytest.raises(ValueError, match="expects 30 parameters"):
        problem.rollout(np.zeros(31), [[0]], KEY)
    with pytest.raises(ValueError, match="finite"):
        problem.rollout(np.full(30, np.nan), [[0]], KEY)
    with pytest.raises(ValueError, match="episodes must have shape"):
        problem.rollout(np.zeros((2, 30)), [[0]], KEY)
    with pytest.raises(ValueError, match="non-negative"):
        problem.rollout(np.zeros(30), [[-1]], KEY)


@pytest.mark.parametrize("name", ["pendulum", "mountain_car", "acrobot"])
def test_per_step_command_is_the_kernels_choice(name):
    # The ROS controller calls problem.command once per state; it must choose what the batch kernel chose.
    problem = make_problem(name)
    params = random_params(problem, 1, seed=6)[0]
    r = problem.rollout(params, [[3]], KEY, record=True)
    t = int(r.steps[0, 0])
    chosen = [problem.command(params, r.states[0, 0, s], KEY, 3, s) for s in range(t)]
    np.testing.assert_array_equal(chosen, r.commands[0, 0, :t])
