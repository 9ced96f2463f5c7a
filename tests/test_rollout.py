"""Batch rollouts against a second formulation of the physics and policies (plant_equations.py, from
benchmarks.md), batch independence, fitness and metrics."""

import math

import numba
import numpy as np
import pytest

import plant_equations as eq
from mcsps_ros.core.problems import make_problem
from mcsps_ros.core.rng import uniform01

KEY = 0x5EED_1234_ABCD


def random_params(problem, n, seed):
    lo, hi = problem.bounds
    return np.random.default_rng(seed).uniform(lo, hi, (n, problem.n_parameters))


@pytest.mark.parametrize("name", ["pendulum", "mountain_car", "acrobot"])
def test_recorded_batch_follows_the_equations_of_benchmarks_md(name):
    problem = make_problem(name)
    params = random_params(problem, 4, seed=1)
    episodes = np.arange(12).reshape(4, 3)
    result = problem.rollout(params, episodes, KEY, record=True)
    gain = problem.policy.gain if name == "acrobot" else None
    if gain is not None:
        np.testing.assert_allclose(gain, eq.PUBLISHED_LQR_GAIN, rtol=1e-4)   # K as benchmarks.md gives it
    checked = 0
    for p in range(4):
        for m in range(result.states.shape[1]):
            t = int(result.steps[p, m])
            checked += eq.check_episode(name, params[p], KEY, episodes[p, m], result.states[p, m, :t + 1],
                                             result.commands[p, m, :t], result.applied[p, m, :t],
                                             result.rewards[p, m, :t], gain)
            assert result.totals[p, m] == pytest.approx(result.rewards[p, m, :t].sum())
    assert checked > 100


def test_long_balancing_episode_follows_the_equations(balancing_policy):
    problem = make_problem("pendulum")
    result = problem.rollout(balancing_policy, [[5]], KEY, record=True)
    t = int(result.steps[0, 0])
    assert t > 500  # long enough to reach states far from the start
    eq.check_episode("pendulum", balancing_policy, KEY, 5, result.states[0, 0, :t + 1],
                          result.commands[0, 0, :t], result.applied[0, 0, :t], result.rewards[0, 0, :t])


def test_acrobot_lqr_branch_follows_the_equations():
    """Started in the goal box (given through the controller's per-state command), the LQR acts."""
    problem = make_problem("acrobot")
    params = random_params(problem, 1, seed=7)[0]
    state = (math.pi / 2 + 0.002, -0.001, -0.01, 0.01)   # |K x| < 2: the torque is not clipped
    tau = problem.command(params, np.array(state))
    expected = eq.acrobot_torque(params, state, eq.PUBLISHED_LQR_GAIN)
    assert eq.acrobot_in_goal(*state) and abs(expected) < 2.0
    assert tau == pytest.approx(expected, rel=2e-4)
    nxt, reward, _, applied = problem.plant.step(np.array(state), tau)
    np.testing.assert_allclose(nxt, eq.acrobot_next(*state, tau)[0], rtol=1e-12, atol=1e-12)
    assert (reward, applied) == (1.0, tau)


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
