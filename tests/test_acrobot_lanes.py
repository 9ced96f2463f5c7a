"""The acrobot's lane kernel and vector maths: the same bits on every path.

Policies: uniform random parameters (the benchmark's own choice) and three rows of seed 0 that swing
the acrobot into the goal box (found by rolling out 1000 random rows once), so that the LQR side of
the policy's goal-box select runs in the lanes.
"""

import math

import numba
import numpy as np
import pytest

from mcsps_ros.core import plants, policies, problems
from mcsps_ros.core.problems import make_problem

MATHS = ["libm", "vector"]
GOAL_ROWS = [165, 336, 872]           # rows of uniform(-300, 300, (1000, 257)), seed 0, that reach the goal box
GOAL_TOTALS_LIBM = [19.0, 16.0, 16.0]  # their steps in the goal box with libm maths (every release's bits)


def _seed0_rows():
    return np.random.default_rng(0).uniform(-300.0, 300.0, (1000, 257))


def _mixed_params(n, seed):
    """``n`` random policies with the three goal-reaching ones spread among them."""
    params = np.random.default_rng(seed).uniform(-300.0, 300.0, (n, 257))
    goal = _seed0_rows()[GOAL_ROWS]
    for k, row in enumerate(goal):
        params[(k * n) // 3] = row
    return params


def _episodes(n):
    return np.zeros((n, 1), dtype=np.int64)


def _scalar(problem, params, monkeypatch):
    with monkeypatch.context() as m:
        m.setattr(problems, "ACRO_LANE_MIN_POLICIES", 10 ** 9)  # every batch through the scalar kernel
        return problem.rollout(params, _episodes(params.shape[0]))


def _threads(n):
    return min(n, numba.config.NUMBA_NUM_THREADS)


@pytest.mark.parametrize("maths", MATHS)
@pytest.mark.parametrize("n, threads", [(6, 1), (13, 1), (32, 1), (45, 1), (77, 2), (130, 2), (130, 1)])
def test_lane_kernel_gives_the_scalar_kernels_bits(maths, n, threads, monkeypatch):
    # Batches smaller than the 32-lane block or not multiples of it, 1 and 2 numba threads (2 threads
    # split the batch into chunks of their own: a block then starts mid-batch).
    problem = make_problem("acrobot", maths=maths)
    params = _mixed_params(n, seed=n)
    before = numba.get_num_threads()
    try:
        numba.set_num_threads(_threads(threads))
        lanes = problem.rollout(params, _episodes(n))
    finally:
        numba.set_num_threads(before)
    scalar = _scalar(problem, params, monkeypatch)
    np.testing.assert_array_equal(lanes.totals, scalar.totals)
    np.testing.assert_array_equal(lanes.steps, scalar.steps)
    assert (lanes.steps == 2000).all()
    assert lanes.totals.max() > 0  # some lanes reached the goal box, so the LQR select ran


@pytest.mark.parametrize("maths", MATHS)
@pytest.mark.parametrize("max_steps", [1, 37, 777])
def test_lane_kernel_is_exact_for_shorter_episodes(maths, max_steps, monkeypatch):
    problem = make_problem("acrobot", maths=maths)
    problem.max_steps = max_steps
    params = _mixed_params(40, seed=max_steps)
    lanes = problem.rollout(params, _episodes(40))
    scalar = _scalar(problem, params, monkeypatch)
    np.testing.assert_array_equal(lanes.totals, scalar.totals)
    np.testing.assert_array_equal(lanes.steps, scalar.steps)
    assert (lanes.steps == max_steps).all()


def test_libm_totals_are_those_of_earlier_releases():
    # Seed-0 rows through the lanes (a batch of 64: rows 0-60, none of which reaches the goal box, and
    # the three that do) and alone (the scalar kernel): the totals of the release before the lanes.
    problem = make_problem("acrobot")
    seed0 = _seed0_rows()
    rows = seed0[list(range(61)) + GOAL_ROWS]
    lanes = problem.rollout(rows, _episodes(64))
    np.testing.assert_array_equal(lanes.totals[:, 0], [0.0] * 61 + GOAL_TOTALS_LIBM)
    for k, expected in zip(GOAL_ROWS, GOAL_TOTALS_LIBM):
        assert problem.rollout(seed0[k], _episodes(1)).totals[0, 0] == expected


@pytest.mark.parametrize("maths", MATHS)
def test_transitions_replay_through_the_scalar_reference(maths):
    # A recorded goal-reaching episode against the plain-Python .py_func replay, then each transition
    # alone from its recorded state and torque; the lanes (not recorded) give its total.
    problem = make_problem("acrobot", maths=maths)
    vector = maths == "vector"
    params = _seed0_rows()[GOAL_ROWS[0]]
    rec = problem.rollout(params, _episodes(1), record=True)
    states, commands, applied, rewards = problem.reference_episode(params)
    np.testing.assert_array_equal(rec.states[0, 0], states)  # contract 1e-9; they agree bit for bit
    np.testing.assert_array_equal(rec.commands[0, 0], commands)
    np.testing.assert_array_equal(rec.rewards[0, 0], rewards)
    pol = problem.policy
    grid = pol.kernel_grid()
    scratch = np.empty(12)
    lqr_steps = 0
    for t in range(2000):
        s = rec.states[0, 0, t]
        tau = policies.acrobot_torque.py_func(params, *s, *grid, pol.inv_two_s_sq, pol.gain, scratch, vector)
        assert tau == rec.commands[0, 0, t]
        nxt = plants.acrobot_step.py_func(*s, rec.applied[0, 0, t], vector)
        np.testing.assert_array_equal(nxt[:4], rec.states[0, 0, t + 1])
        assert nxt[4] == rec.rewards[0, 0, t]
        if plants.acrobot_in_goal.py_func(*s):
            # The goal box's side of the policy: the LQR torque, not 2 tanh of the RBF sum.
            assert tau == policies.acrobot_lqr_torque.py_func(*s, *pol.gain)
            lqr_steps += 1
    assert lqr_steps > 0
    many = problem.rollout(np.repeat(params[None], 33, axis=0), _episodes(33))
    assert (many.totals == rec.totals[0, 0]).all()


@pytest.mark.parametrize("maths", MATHS)
def test_episode_is_the_same_alone_in_any_batch_and_thread_count(maths):
    problem = make_problem("acrobot", maths=maths)
    params = _mixed_params(70, seed=2)
    before = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        one = problem.rollout(params, _episodes(70))
        numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)
        many = problem.rollout(params, _episodes(70))
        shuffled = np.random.default_rng(3).permutation(70)
        other = problem.rollout(params[shuffled], _episodes(70))
    finally:
        numba.set_num_threads(before)
    np.testing.assert_array_equal(one.totals, many.totals)
    np.testing.assert_array_equal(other.totals, many.totals[shuffled])
    for k in (0, 23, 46, 69):  # 0, 23 and 46 reach the goal box
        alone = problem.rollout(params[k], _episodes(1))
        assert alone.totals[0, 0] == many.totals[k, 0]


@pytest.mark.parametrize("maths", MATHS)
def test_episode_through_the_per_step_interface_of_the_nodes(maths):
    # The ROS simulator calls problem.plant.step and the controller problem.command: the same bits.
    problem = make_problem("acrobot", maths=maths)
    params = _seed0_rows()[GOAL_ROWS[1]]
    batch = problem.rollout(np.repeat(params[None], 40, axis=0), _episodes(40))
    state = problem.plant.initial_state()
    total = 0.0
    for step in range(problem.max_steps):
        torque = problem.command(params, state, 0, 0, step)
        state, reward, done, _ = problem.plant.step(state, torque, 0, 0, step)
        total += reward
        assert not done
    assert total == batch.totals[0, 0] > 0


def test_vector_and_libm_agree_per_transition():
    # docs/kernels.md: from the same state, the two maths give torques within 1e-12 N m and next states
    # within 1e-13 (measured: 5.6e-14 and 1.8e-15); whole episodes part ways (the swing-up is chaotic).
    libm = make_problem("acrobot")
    vector = make_problem("acrobot", maths="vector")
    rows = _seed0_rows()[GOAL_ROWS]
    rec = libm.rollout(rows, _episodes(3), record=True)
    pol = libm.policy
    grid = pol.kernel_grid()
    scratch = np.empty(12)
    worst_torque = worst_state = 0.0
    for k in range(3):
        for t in range(0, 2000, 3):
            s = rec.states[k, 0, t]
            tl = policies.acrobot_torque(rows[k], *s, *grid, pol.inv_two_s_sq, pol.gain, scratch, False)
            tv = policies.acrobot_torque(rows[k], *s, *grid, pol.inv_two_s_sq, pol.gain, scratch, True)
            worst_torque = max(worst_torque, abs(tl - tv))
            nl = np.array(plants.acrobot_step(*s, tl, False)[:4])
            nv = np.array(plants.acrobot_step(*s, tl, True)[:4])
            worst_state = max(worst_state, float(np.abs(nl - nv).max()))
    assert worst_torque <= 1e-12 and worst_state <= 1e-13
    assert worst_torque > 0 and worst_state > 0  # they are two definitions, not one
    totals = vector.rollout(rows, _episodes(3)).totals[:, 0]
    assert (totals > 0).all()  # measured 19, 16, 15 (libm: 19, 16, 16; before the shared sines: 19, 16, 17)


def test_vector_flags_reach_the_per_step_classes():
    problem = make_problem("acrobot", maths="vector")
    assert problem.plant.vector and problem.policy.vector and problem.vector
    assert not make_problem("acrobot").plant.vector
    s = (1.0, 0.4, -2.0, 3.0)
    assert plants.acrobot_step(*s, 0.5, True) == plants.acrobot_step.py_func(*s, 0.5, True)
    assert math.isclose(plants.acrobot_step(*s, 0.5, True)[0], plants.acrobot_step(*s, 0.5)[0], rel_tol=1e-15)


def _expected_stop(rewards, cutoff, max_steps):
    """(total, steps) of an episode with these per-step rewards stopped at the first hopeless step."""
    total = 0.0
    for t, r in enumerate(rewards, start=1):
        total += r
        if total + (max_steps - t) <= cutoff:
            return total, t
    return total, max_steps


@pytest.mark.parametrize("maths", MATHS)
@pytest.mark.parametrize("threads", [1, 2])
def test_a_cutoff_stops_an_episode_at_its_first_hopeless_step(maths, threads, monkeypatch):
    # Goal-reaching rows and random ones, each with cutoffs below, at and above its whole total, none
    # (-inf) and high ones (1500: a row that never reaches the goal box stops at step 500), in one
    # batch: the lanes then run episodes of different lengths side by side and start new ones midway.
    problem = make_problem("acrobot", maths=maths)
    T = problem.max_steps
    rows = np.concatenate([_seed0_rows()[GOAL_ROWS], _mixed_params(5, seed=7)])
    recorded = problem.rollout(rows, _episodes(len(rows)), record=True)
    whole = recorded.totals[:, 0]
    assert whole.max() > 0
    params, cutoffs, expected = [], [], []
    for k, row in enumerate(rows):
        for cutoff in (whole[k] - 1, whole[k], whole[k] + 3, -np.inf, 1500.0, 1995.0):
            params.append(row)
            cutoffs.append(cutoff)
            expected.append(_expected_stop(recorded.rewards[k, 0], cutoff, T))
    params, cutoffs = np.array(params), np.array(cutoffs)
    want_totals = np.array([e[0] for e in expected])
    want_steps = np.array([e[1] for e in expected])
    before = numba.get_num_threads()
    try:
        numba.set_num_threads(_threads(threads))
        lanes = problem.rollout(params, _episodes(len(params)), cutoffs=cutoffs)
    finally:
        numba.set_num_threads(before)
    scalar = _scalar_with(problem, params, cutoffs, monkeypatch)
    for got in (lanes, scalar):
        np.testing.assert_array_equal(got.totals[:, 0], want_totals)
        np.testing.assert_array_equal(got.steps[:, 0], want_steps)
    # What a swarm relies on: exact above the cutoff, at most the cutoff otherwise.
    exact = np.repeat(whole, 6)
    above = exact > cutoffs
    np.testing.assert_array_equal(lanes.totals[above, 0], exact[above])
    assert (lanes.totals[~above, 0] <= cutoffs[~above]).all()
    assert (lanes.steps[above, 0] == T).all()
    assert 500 in want_steps and (want_steps < T).sum() > len(rows)  # under 1500 a random row stops at 500


def _scalar_with(problem, params, cutoffs, monkeypatch):
    with monkeypatch.context() as m:
        m.setattr(problems, "ACRO_LANE_MIN_POLICIES", 10 ** 9)
        return problem.rollout(params, _episodes(params.shape[0]), cutoffs=cutoffs)


@pytest.mark.parametrize("cutoffs, message", [(np.zeros(3), r"shape \(4,\)"), (np.array([0, 1, np.nan, 2]), "NaN")])
def test_bad_cutoffs_are_refused(cutoffs, message):
    for name in ("acrobot", "pendulum"):
        problem = make_problem(name)
        params = np.zeros((4, problem.n_parameters))
        with pytest.raises(ValueError, match=message):
            problem.rollout(params, _episodes(4), 0, cutoffs=cutoffs)
