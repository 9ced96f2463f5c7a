"""Trials in lockstep: one kernel call for many runs, each run's bits as alone."""

import json

import numpy as np
import pytest

from mcsps_ros.core.gradient import PolicyGradient
from mcsps_ros.core.lockstep import run_lockstep, serve_together
from mcsps_ros.core.problems import LANE_MIN_EPISODES, make_problem
from mcsps_ros.core.search import MonteCarloEvaluator, MonteCarloSwarmPolicySearch, RolloutRequest, drive, serve
from mcsps_ros.reproduction import experiment
from mcsps_ros.reproduction.results import FILENAME

KEYS = np.array([3, 2**62 + 5, 7, 2**63 - 1], dtype=np.uint64)


def random_params(n, seed=0):
    return np.random.default_rng(seed).uniform(-20, 20, (n, 30))


@pytest.mark.parametrize("maths", ["libm", "vector"])
@pytest.mark.parametrize("name", ["pendulum", "mountain_car"])
@pytest.mark.parametrize("per_policy", [1, 40])  # 4 or 160 episodes: the scalar kernel, then the lane kernel
def test_a_key_per_row_gives_the_episodes_of_separate_calls(name, maths, per_policy):
    problem = make_problem(name, maths=maths)
    params = random_params(KEYS.size)
    episodes = np.arange(KEYS.size * per_policy).reshape(KEYS.size, per_policy) + 11
    assert (episodes.size >= LANE_MIN_EPISODES) == (per_policy == 40)
    together = problem.rollout(params, episodes, KEYS)
    for p, key in enumerate(KEYS):
        alone = problem.rollout(params[p], episodes[p:p + 1], int(key))
        np.testing.assert_array_equal(together.totals[p], alone.totals[0])
        np.testing.assert_array_equal(together.steps[p], alone.steps[0])
    recorded = problem.rollout(params, episodes, KEYS, record=True)  # the scalar kernel, recording
    np.testing.assert_array_equal(recorded.steps, together.steps)
    alone = problem.rollout(params[1], episodes[1:2], int(KEYS[1]), record=True)
    np.testing.assert_array_equal(recorded.states[1], alone.states[0])
    # One key for all rows is the same as that key repeated.
    same = problem.rollout(params, episodes, int(KEYS[0]))
    np.testing.assert_array_equal(same.totals, problem.rollout(params, episodes, np.full(KEYS.size, KEYS[0])).totals)


def test_bad_keys_are_refused():
    problem = make_problem("pendulum")
    with pytest.raises(ValueError, match="shape"):
        problem.rollout(random_params(2), [[0], [1]], np.zeros(3, dtype=np.uint64))
    with pytest.raises(ValueError, match="non-negative integers"):
        problem.rollout(random_params(2), [[0], [1]], np.array([1, -1]))


def test_serving_together_gives_each_request_its_own_rollouts():
    """Different M, recorded and not, in one round: each request gets what it gets when served alone."""
    problem = make_problem("pendulum")
    requests = [RolloutRequest(random_params(2, 1), np.arange(6).reshape(2, 3), 5),
                RolloutRequest(random_params(1, 2), np.arange(40).reshape(1, 40) + 100, 6),
                RolloutRequest(random_params(1, 3), np.arange(2).reshape(1, 2), 5, record=True),
                RolloutRequest(random_params(3, 4), np.arange(3).reshape(3, 1), 9)]
    for request, got in zip(requests, serve_together(problem, requests)):
        want = serve(problem, request)
        for field in ("totals", "steps", "states", "commands", "applied", "rewards"):
            a, b = getattr(want, field), getattr(got, field)
            assert (a is None) == (b is None), field
            if a is not None:
                np.testing.assert_array_equal(a, b, err_msg=field)


def history(records):
    return [r.as_dict() | {"seconds": 0} for r in records]


def test_searches_in_lockstep_give_their_histories_alone():
    problem = make_problem("pendulum")
    seeds = [1, 2, 3, 4]

    def search(seed):
        return MonteCarloSwarmPolicySearch(problem, seed=seed, retest_trajectories=40)

    alone = [search(s).run(4) for s in seeds]
    searches = [search(s) for s in seeds]
    together = run_lockstep([s.requests(4) for s in searches], problem)
    assert [history(h) for h in together] == [history(h) for h in alone]
    # drive() of the generators is run(): step() and requests() are one definition.
    s = search(1)
    assert history(drive(s.requests(4), problem)) == history(alone[0])


def test_an_evaluator_of_its_own_is_used_as_before():
    """A MonteCarloEvaluator over another problem object (as the ROS evaluator): it evaluates itself."""
    problem = make_problem("pendulum")

    class Counting:  # another object with the problem's interface: not this search's problem
        calls = 0

        def __getattr__(self, name):
            return getattr(problem, name)

        def rollout(self, *args, **kwargs):
            Counting.calls += 1
            return problem.rollout(*args, **kwargs)

    plain = MonteCarloSwarmPolicySearch(problem, seed=8, retest_trajectories=20)
    own = MonteCarloSwarmPolicySearch(problem, seed=8, retest_trajectories=20)
    own.evaluator = MonteCarloEvaluator(Counting(), 1, own.evaluator.key)
    assert history(own.run(2)) == history(plain.run(2))
    assert Counting.calls == 1 + 2 * 25  # every training estimate through it: the swarm, then one particle a call


def test_gradients_in_lockstep_give_their_histories_alone():
    problem = make_problem("pendulum")

    def method(seed):
        return PolicyGradient(problem, seed=seed, retest_trajectories=40, retest_every=5)

    alone = [method(s).run(23) for s in (1, 2, 3)]
    stops = [3, 100, 100]  # the first stops at its first re-test reaching 3 steps: runs of different lengths
    methods = [method(s) for s in (1, 2, 3)]
    runs = [m.requests(23, callback=lambda r, s=s: r.best_metric < s) for m, s in zip(methods, stops)]
    together = run_lockstep(runs, problem)
    assert len(together[0]) < len(together[1]) == len(alone[1])
    dumps = [json.dumps(history(h)) for h in together]  # json: the initial estimate is nan
    assert dumps[1:] == [json.dumps(history(h)) for h in alone[1:]]
    assert dumps[0] == json.dumps(history(alone[0][:len(together[0])]))


def config(argv):
    return experiment.make_config(experiment.build_parser().parse_args(argv + ["--out", "unused"]))


def without_wall_times(record):
    return json.dumps({k: v for k, v in record.items() if k not in ("seconds", "wall_seconds")})


@pytest.mark.parametrize("argv", [
    ["--benchmark", "pendulum", "--iterations", "3", "--retest", "30"],             # M = 1, re-estimate
    ["--benchmark", "pendulum", "--iterations", "3", "--retest", "30", "--personal-best", "keep"],
    ["--benchmark", "pendulum", "--iterations", "3", "--retest", "30", "--personal-best", "average"],
    ["--benchmark", "pendulum", "--iterations", "3", "--retest", "30", "--update", "synchronous"],
    ["--benchmark", "pendulum", "--iterations", "3", "--retest", "30", "--final-selection"],
    ["--benchmark", "pendulum", "--iterations", "3", "--retest", "30", "--maths", "vector"],
    ["--benchmark", "mountain_car", "--iterations", "1", "--retest", "40"],          # M = 30
    ["--benchmark", "acrobot", "--iterations", "1", "--swarm-size", "4"],
    ["--benchmark", "pendulum", "--method", "gradient", "--iterations", "12", "--retest", "30",
     "--retest-every", "4"],
], ids=["pendulum", "keep", "average", "synchronous", "final_selection", "vector", "mountain_car", "acrobot",
        "gradient"])
def test_a_lockstep_group_gives_the_trials_of_run_trial_at(argv):
    c = config(argv)
    indices = [4, 0, 2]
    group = experiment.run_trials_at(c, 9, indices)
    assert [r["trial"] for r in group] == indices
    # Alone and one particle at a time; the group asks ahead (default_ahead): the same records.
    assert [without_wall_times(r) for r in group] == [without_wall_times(experiment.run_trial_at(c, 9, k, ahead=1))
                                                      for k in indices]


def test_trials_stopping_at_different_iterations_leave_the_group_as_alone():
    c = config(["--benchmark", "pendulum", "--iterations", "12", "--retest", "30", "--stop-at", "60"])
    alone = [experiment.run_trial_at(c, 1, k) for k in range(6)]
    lengths = {len(r["iteration"]) for r in alone}
    assert len(lengths) > 1 and any(r["stopped_early"] for r in alone), "seed 1 gives no early stop to test"
    group = experiment.run_trials_at(c, 1, list(range(6)))
    assert [without_wall_times(r) for r in group] == [without_wall_times(r) for r in alone]


def trial_lines(path):
    lines = [json.loads(line) for line in open(path, encoding="utf-8")]
    trials = sorted((t for t in lines if t["kind"] == "trial"), key=lambda t: t["trial"])
    return [without_wall_times(t) for t in trials]


@pytest.mark.parametrize("workers", ["1", "2"])
def test_the_results_file_is_the_same_in_lockstep(tmp_path, workers):
    argv = ["--trials", "7", "--iterations", "3", "--retest", "20", "--seed", "5", "--workers", workers, "--quiet"]
    assert experiment.main(argv + ["--lockstep", "1", "--ahead", "1", "--out", str(tmp_path / "alone")]) == 0
    assert experiment.main(argv + ["--lockstep", "4", "--out", str(tmp_path / "four")]) == 0
    assert trial_lines(tmp_path / "four" / FILENAME) == trial_lines(tmp_path / "alone" / FILENAME)
    assert len(trial_lines(tmp_path / "four" / FILENAME)) == 7


def test_groups_and_the_default_size():
    assert experiment.lockstep_groups([5, 1, 2, 8, 9], 2) == [[5, 1], [2, 8], [9]]
    assert experiment.default_lockstep(4, 2) == 1        # small runs: one trial per group, as before
    assert experiment.default_lockstep(8, 2) == 2
    assert experiment.default_lockstep(60, 2) == 15      # at least 2 groups per worker
    assert experiment.default_lockstep(1000, 2) == 63     # 16 groups (8 per worker) of at most 64
    assert experiment.default_lockstep(300, 2) == 50      # 6 equal groups, 3 per worker: not 4 x 64 + 44
    assert experiment.default_lockstep(300, 3) == 50      # 6 groups, 2 per worker
    for trials, workers in ((1000, 2), (300, 2), (300, 3), (977, 4), (65, 1)):
        k = experiment.default_lockstep(trials, workers)
        groups = experiment.lockstep_groups(range(trials), k)
        assert k <= experiment.LOCKSTEP_MAX and len(groups) % workers == 0
    with pytest.raises(SystemExit):
        experiment.main(["--lockstep", "0", "--out", "unused"])


def test_the_default_look_ahead():
    def ahead(argv, group):
        c = config(argv)
        return experiment.default_ahead(c, make_problem(c["benchmark"], **c["problem"]), group)

    assert ahead(["--benchmark", "acrobot"], 1) == 25                        # deterministic: the whole sweep
    assert ahead(["--benchmark", "acrobot", "--swarm-size", "9"], 64) == 9
    assert ahead(["--benchmark", "pendulum"], 5) == 4                        # 2 rows per particle: 40 >= 32
    assert ahead(["--benchmark", "pendulum"], 8) == 2
    assert ahead(["--benchmark", "pendulum"], 64) == 1                       # rounds are large already
    assert ahead(["--benchmark", "pendulum", "--personal-best", "keep"], 16) == 2   # 1 row per particle
    assert ahead(["--benchmark", "mountain_car"], 1) == 1                    # M = 30: 60 episodes a particle
    assert ahead(["--benchmark", "mountain_car", "--trajectories", "2"], 2) == 4
    assert ahead(["--benchmark", "pendulum", "--update", "synchronous"], 1) == 1
    assert ahead(["--benchmark", "pendulum", "--method", "gradient"], 1) == 1
    with pytest.raises(SystemExit):
        experiment.main(["--ahead", "0", "--out", "unused"])
    # One search on its own (train, the optimizer's batch evaluator) takes the same rule with one run.
    assert MonteCarloSwarmPolicySearch(make_problem("acrobot")).ahead == 25
    assert MonteCarloSwarmPolicySearch(make_problem("pendulum")).ahead == 4
    assert MonteCarloSwarmPolicySearch(make_problem("mountain_car"), trajectories=30).ahead == 1


@pytest.mark.parametrize("maths", ["libm", "vector"])
@pytest.mark.parametrize("name", ["pendulum", "mountain_car"])
def test_recorded_lane_batches_are_the_scalar_kernels_recordings(name, maths, monkeypatch):
    """Recorded batches of >= 32 episodes (a lockstep round of gradient batches) run in the lane kernel."""
    from mcsps_ros.core import problems

    problem = make_problem(name, maths=maths)
    params = random_params(KEYS.size, seed=7)
    episodes = np.arange(KEYS.size * 80).reshape(KEYS.size, 80)  # 320 > LANES: lanes take new episodes
    lanes = problem.rollout(params, episodes, KEYS, record=True)
    monkeypatch.setattr(problems, "LANE_MIN_EPISODES", 10 ** 9)  # every batch through the scalar kernel
    scalar = problem.rollout(params, episodes, KEYS, record=True)
    for field in ("totals", "steps", "states", "commands", "applied", "rewards"):
        np.testing.assert_array_equal(getattr(lanes, field), getattr(scalar, field), err_msg=field)
    assert lanes.steps.min() < lanes.steps.max()  # episodes of different lengths


def test_runs_on_one_shared_pool_give_the_files_of_their_own_pools(tmp_path):
    c = config(["--trials", "5", "--iterations", "2", "--retest", "20", "--maths", "vector"])
    with experiment.worker_pool(2, "vector") as pool:
        for name in ("first", "second"):  # the second run finds the pool's workers as the first left them
            _, interrupted = experiment.run_experiment(c, 3, str(tmp_path / name), workers=2, progress=False,
                                                       pool=pool)
            assert not interrupted
        # Closed early (an interrupt), the results end the shared pool too: nothing goes on running.
        results = experiment._local_results(c, 3, list(range(5)), 2, lockstep=1, pool=pool)
        next(results)
        results.close()
        with pytest.raises(ValueError, match="not running"):
            pool.apply(int)
    experiment.run_experiment(c, 3, str(tmp_path / "own"), workers=2, progress=False)
    own = trial_lines(tmp_path / "own" / FILENAME)
    assert len(own) == 5
    assert trial_lines(tmp_path / "first" / FILENAME) == own == trial_lines(tmp_path / "second" / FILENAME)


def test_acrobot_searches_stopping_hopeless_episodes_keep_their_histories():
    # ParticleSwarm.cutoffs through the lockstep round and the lane kernel (3 searches, 75 rows a call)
    # and alone asking one particle at a time (the scalar kernel): the history of whole episodes, in
    # fewer steps.
    def run(prune, seeds, ahead=None):
        problem = make_problem("acrobot", maths="vector")
        ran = []
        rollout = problem.rollout

        def counting(*args, **kwargs):
            result = rollout(*args, **kwargs)
            ran.append((int(result.steps[:, 0].sum()), result.steps.shape[0] * problem.max_steps))
            return result

        problem.rollout = counting
        searches = [MonteCarloSwarmPolicySearch(problem, seed=s, retest_trajectories=1, ahead=ahead, prune=prune)
                    for s in seeds]
        histories = run_lockstep([s.requests(100) for s in searches], problem)
        return [history(h) for h in histories], sum(r[0] for r in ran) / sum(r[1] for r in ran)

    whole, whole_share = run(False, [4, 5, 6])
    pruned, pruned_share = run(True, [4, 5, 6])
    assert pruned == whole
    assert whole_share == 1.0 and pruned_share < 0.999
    alone, alone_share = run(True, [5], ahead=1)
    assert alone == whole[1:2] and alone_share < 1.0
