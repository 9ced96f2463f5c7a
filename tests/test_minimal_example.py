"""examples/mcsps_minimal.py, the one-file numpy MCSPS, against the engine: the same history for the same seed.

The example imports nothing from mcsps_ros; these tests hold it to the engine bit for bit: whole histories
(every particle's position, velocity, personal best and stored estimate after every iteration, every fitness
estimate in the order it was made, the re-test figures), then the pieces on a policy that balances for the
full 3000 steps (the draws, the start state, every action and every transition of recorded episodes), then
the script as a user runs it.
"""

import importlib.util
import os
import signal
import subprocess
import sys

import numpy as np
import pytest

from mcsps_ros.core.plants import pendulum_initial_state
from mcsps_ros.core.problems import make_problem
from mcsps_ros.core.rng import PURPOSE_ACTION, PURPOSE_NOISE, uniform01
from mcsps_ros.core.search import MonteCarloSwarmPolicySearch, default_ahead

SCRIPT = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "examples", "mcsps_minimal.py")
_spec = importlib.util.spec_from_file_location("mcsps_minimal", SCRIPT)
example = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(example)


def bits(values):
    """The IEEE bit patterns of float64 ``values``: equal bits, not merely equal values (0.0 is not -0.0)."""
    return np.ascontiguousarray(values, dtype=np.float64).view(np.uint64)


def engine_search(seed, trajectories, retest, size, **options):
    return MonteCarloSwarmPolicySearch(make_problem("pendulum"), seed=seed, trajectories=trajectories,
                                       retest_trajectories=retest, size=size, **options)


@pytest.mark.parametrize("seed, trajectories, rows, cols", [(2009, 1, 5, 5), (77, 2, 3, 4)])
def test_same_history_as_the_engine(seed, trajectories, rows, cols):
    iterations, retest = 3, 5
    args = example.Args(seed=seed, iterations=iterations, trajectories=trajectories, retest_trajectories=retest,
                        rows=rows, cols=cols)
    lines = []
    ours = example.run(args, report=lines.append)
    assert len(ours) == len(lines) == iterations + 1
    # The engine as it runs by default (several particles asked at once), and one at a time with every
    # fitness estimate it is told logged in order.
    search = engine_search(seed, trajectories, retest, rows * cols)
    assert search.ahead > 1 and search.ahead == default_ahead(search.problem, trajectories, rows * cols)
    logged = engine_search(seed, trajectories, retest, rows * cols, ahead=1)
    told = []
    fitness = logged.problem.fitness

    def logging_fitness(rollouts):
        told.append(fitness(rollouts))
        return told[-1]

    logged.problem.fitness = logging_fitness
    confined = 0
    for mine in ours:
        where = f"seed {seed}, iteration {mine['iteration']}"
        record = search.step()
        told.clear()
        assert logged.step().as_dict() | {"seconds": 0} == record.as_dict() | {"seconds": 0}, where
        swarm = search.swarm
        for name in ("positions", "velocities", "best_positions", "best_fitness"):
            np.testing.assert_array_equal(bits(mine[name]), bits(getattr(swarm, name)), err_msg=f"{where}: {name}")
        np.testing.assert_array_equal(bits(mine["estimates"]), bits(np.concatenate(told)), err_msg=where)
        assert len(mine["estimates"]) == rows * cols * (1 if mine["iteration"] == 0 else 2), where
        assert (mine["iteration"], mine["best_index"], mine["best_estimate"], mine["best_metric"],
                mine["trajectories_used"]) == (record.iteration, record.best_index, record.best_estimate,
                                               record.best_metric, record.trajectories_used), where
        confined += int(np.count_nonzero((np.abs(mine["positions"]) == 100.0) & (mine["velocities"] == 0.0)))
    assert confined > 0, f"seed {seed}: no particle was confined, so confinement went untested"


@pytest.fixture(scope="module")
def balancing_policy():
    """A personal best the engine found that balances all its re-test episodes for 3000 steps."""
    seed = 1
    search = engine_search(seed, 1, 20, 25)
    for _ in range(120):
        record = search.step()
        if record.best_metric == 3000.0:
            return search.best()[0]
    pytest.fail(f"seed {seed}: the engine found no balancing policy in 120 iterations")


def test_random_numbers_are_the_engines():
    seed = 20261
    rng = np.random.default_rng(seed)
    counters = [(0, 0, 0, 0), (2 ** 63 - 1, 2 ** 40, 2999, PURPOSE_NOISE)]
    counters += [(int(rng.integers(2 ** 63)), int(rng.integers(10 ** 6)), int(rng.integers(3000)), int(p))
                 for p in rng.choice([0, 1, PURPOSE_ACTION, PURPOSE_NOISE], 2000)]
    ours = [example.uniform(*c) for c in counters]
    np.testing.assert_array_equal(bits(ours), bits([uniform01(*c) for c in counters]), err_msg=f"seed {seed}")
    assert 0.0 <= min(ours) and max(ours) < 1.0
    starts = [(example.initial_state(k, e), pendulum_initial_state(k, e)) for k, e, _, _ in counters[:200]]
    np.testing.assert_array_equal(bits([s for s, _ in starts]), bits([t for _, t in starts]), err_msg=f"seed {seed}")


def test_a_balancing_episode_step_by_step(balancing_policy):
    """Every action and transition of recorded 3000-step episodes, from the engine's own states and draws."""
    problem = make_problem("pendulum")
    params, key = balancing_policy, 123456789
    episodes = np.arange(4)[None, :]
    recorded = problem.rollout(params, episodes, key, record=True)
    assert (recorded.steps == 3000).all()  # the point of the policy: the whole capped episode is compared
    plain = params.tolist()
    for m, index in enumerate(episodes[0]):
        where = f"episode {index} of key {key}"
        assert example.run_episode(params, key, int(index), 3000) == (3000, 0.0), where
        states = recorded.states[0, m]
        np.testing.assert_array_equal(bits(example.initial_state(key, int(index))), bits(states[0]), err_msg=where)
        actions, forces, after = [], [], []
        for t, state in enumerate(states[:3000].tolist()):  # Python floats, as the example steps
            actions.append(example.gibbs_action(plain, *state, example.uniform(key, int(index), t, PURPOSE_ACTION)))
            noise = example.uniform(key, int(index), t, PURPOSE_NOISE)
            forces.append(example.FORCE * (actions[-1] + example.NOISE * (2.0 * noise - 1.0)))
            after.append(example.pendulum_step(*state, float(recorded.applied[0, m, t])))
        np.testing.assert_array_equal(actions, recorded.commands[0, m], err_msg=where)
        np.testing.assert_array_equal(bits(forces), bits(recorded.applied[0, m]), err_msg=where)
        np.testing.assert_array_equal(bits(after), bits(states[1:]), err_msg=where)
    # The episode's outcome through the estimate the swarm uses, against the engine's kernels (lanes: >= 8).
    many = np.arange(10, 26)[None, :]
    batch = problem.rollout(params, many, key)
    np.testing.assert_array_equal(bits(example.estimate(params, key, 10, 16, 3000)),
                                  bits([problem.fitness(batch)[0], problem.metric(batch)[0]]))


def test_falls_match_the_engine_for_random_policies():
    """Steps to the fall and the per-step fitness of random policies, whose episodes end at all lengths."""
    seed = 4242
    rng = np.random.default_rng(seed)
    params = rng.uniform(-3.0, 3.0, (40, example.N_PARAMETERS))
    problem = make_problem("pendulum")
    result = problem.rollout(params, np.arange(40)[:, None], 99, record=True)
    ours = [example.run_episode(p, 99, i, 3000) for i, p in enumerate(params)]
    taken = np.concatenate([result.commands[i, 0, :s] for i, s in enumerate(result.steps[:, 0])])
    assert set(taken) == {-1.0, 0.0, 1.0}, f"seed {seed}: all three actions should be taken"
    np.testing.assert_array_equal([s for s, _ in ours], result.steps[:, 0], err_msg=f"seed {seed}")
    np.testing.assert_array_equal(bits([r for _, r in ours]), bits(result.totals[:, 0]), err_msg=f"seed {seed}")
    assert len(set(s for s, _ in ours)) > 5, f"seed {seed}: the falls should come at many different steps"


def run_script(*argv, timeout=120):
    return subprocess.run([sys.executable, SCRIPT, *argv], capture_output=True, text=True, timeout=timeout)


def test_the_script_prints_the_engines_history():
    seed = 3
    done = run_script("--seed", str(seed), "--iterations", "2", "--retest-trajectories", "5")
    assert done.returncode == 0, done.stderr
    lines = done.stdout.splitlines()
    assert lines[0].startswith("MCSPS on the pendulum: Args(seed=3, iterations=2"), lines[0]
    search = engine_search(seed, 1, 5, 25)
    for line, record in zip(lines[1:], search.run(2), strict=True):
        expected = (f"iteration {record.iteration:3d}  best particle {record.best_index:2d}  estimate "
                    f"{record.best_estimate:+.6f}  re-test {record.best_metric:6.1f} steps  trajectories "
                    f"{record.trajectories_used:5d}  (")
        assert line.startswith(expected), f"seed {seed}: {line!r} is not {expected!r}..."


@pytest.mark.parametrize("argv, message", [
    (["--trajectories", "0"], "--trajectories must be >= 1, got 0"),
    (["--iterations", "-1"], "--iterations must be >= 0, got -1"),
    (["--bound", "nan"], "--bound must be positive and finite, got nan"),
    (["--rows", "two"], "argument --rows: invalid int value: 'two'"),
])
def test_bad_arguments_get_one_line(argv, message):
    done = run_script(*argv)
    assert done.returncode == 2
    assert done.stdout == ""
    assert done.stderr.splitlines()[-1].endswith(message), done.stderr
    assert "Traceback" not in done.stderr


def test_ctrl_c_stops_the_script_with_130():
    process = subprocess.Popen([sys.executable, SCRIPT, "--paper"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                               text=True)
    try:
        header = process.stdout.readline()  # the run has started (the paper's run lasts many minutes)
        assert header.startswith("MCSPS on the pendulum:"), header
        process.send_signal(signal.SIGINT)
        out, err = process.communicate(timeout=60)
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
    assert process.returncode == 130, err
    assert "Traceback" not in err
