"""The external evaluator's ROS-free part: episode seeds, the task's checks, ``name[i]``, the params-file block,
and the search box as a problem of the core's search (mcsps_ros/core/external.py)."""

import math
import os

import numpy as np
import pytest
import yaml

from mcsps_ros import config
from mcsps_ros.core.external import (FAILED_RETURN, PURPOSE_EXTERNAL_SEED, ExternalProblem, ExternalTask,
                                     TargetParameter, check_box, episode_seed, params_file_block, parse_parameter,
                                     parse_parameters, parse_seed_parameter, target_values, yaml_float)
from mcsps_ros.core.rng import stream_base
from mcsps_ros.core.search import MonteCarloSwarmPolicySearch, seed_streams
from mcsps_ros.recording import checkpoint

TASK = {"external.target_node": "/pid_controller", "external.parameters": ["kp", "ki", "kd"],
        "external.lower": [0.0, 0.0, 0.0], "external.upper": [2.0, 20.0, 0.05],
        "external.reset_service": "/reset", "external.seed_parameter": "/motor_simulator:seed",
        "external.return_topic": "/episode_return", "external.done_topic": "/done"}


# -- seeds ---------------------------------------------------------------------------------------------------

def test_episode_seeds_are_the_generators_counter_hash():
    rng = np.random.default_rng(20)
    keys = [0, 1, 2 ** 63 - 1] + [int(k) for k in rng.integers(0, 2 ** 63, 20)]
    episodes = [0, 1, 2 ** 62] + [int(e) for e in rng.integers(0, 2 ** 40, 20)]
    for key in keys:
        for episode in episodes:
            want = int(np.uint64(stream_base(key, episode, PURPOSE_EXTERNAL_SEED))) >> 33
            assert episode_seed(key, episode) == want
            assert 0 <= want < 2 ** 31


def test_episode_seeds_differ_between_streams_and_episodes():
    _, train, retest = seed_streams(0)
    seeds = {(k, e): episode_seed(k, e) for k in (train, retest, seed_streams(1)[1]) for e in range(2000)}
    assert len(set(seeds.values())) == len(seeds)  # no collision among 6000 (2**31 values: expected none)
    assert episode_seed(train, 5) == episode_seed(train, 5)


@pytest.mark.parametrize("key, episode", [(-1, 0), (0, -1), (2 ** 64, 0), (0, 2 ** 63)])
def test_episode_seeds_refuse_counters_out_of_range(key, episode):
    with pytest.raises(ValueError, match="episode seeds need"):
        episode_seed(key, episode)


# -- names and the box ---------------------------------------------------------------------------------------

@pytest.mark.parametrize("text, parsed", [("kp", TargetParameter("kp")), ("pid.kp", TargetParameter("pid.kp")),
                                          ("gains[2]", TargetParameter("gains", 2)),
                                          ("_a1.b_2[10]", TargetParameter("_a1.b_2", 10))])
def test_parameter_names_and_array_elements(text, parsed):
    assert parse_parameter(text) == parsed
    assert str(parsed) == text


@pytest.mark.parametrize("text", ["", "1kp", "kp[]", "kp[-1]", "kp]", "kp[1", "a..b", "kp[1][2]", "k p", 3, None])
def test_bad_parameter_names_are_one_line(text):
    with pytest.raises(ValueError, match="is not a parameter name") as exc:
        parse_parameter(text)
    assert "\n" not in str(exc.value)


@pytest.mark.parametrize("texts, says", [
    ([], "external.parameters is not set"),
    (["kp", "kp"], "names kp twice"),
    (["g[0]", "g[0]"], r"names g\[0\] twice"),
    (["g", "g[1]"], "uses 'g' both as a double and as a double array"),
])
def test_parameter_lists_are_checked(texts, says):
    with pytest.raises(ValueError, match=says):
        parse_parameters(texts)


def test_a_parameter_list():
    assert parse_parameters(["kp", "g[1]", "g[0]"]) == [TargetParameter("kp"), TargetParameter("g", 1),
                                                         TargetParameter("g", 0)]


@pytest.mark.parametrize("n, lower, upper, says", [
    (1, None, [1.0], r"external.lower is not set: give one bound per entry of external.parameters \(1\)"),
    (1, [0.0], [], r"external.upper is not set"),
    (3, [0.0, 0.0, 0.0], [1.0, 2.0], r"external.upper has 2 entries, external.parameters has 3"),
    (2, [0.0, math.nan], [1.0, 2.0], r"external.lower\[1\] = nan is not a finite number"),
    (2, [0.0, 0.0], [1.0, math.inf], r"external.upper\[1\] = inf is not a finite number"),
    (2, [0.0, True], [1.0, 2.0], r"external.lower\[1\] = True is not a finite number"),
    (2, [0.0, 2.0], [1.0, 2.0], r"external.lower\[1\] = 2.0 is not below external.upper\[1\] = 2.0"),
    (2, [0.0, 3.0], [1.0, 2.0], r"external.lower\[1\] = 3.0 is not below"),
])
def test_the_box_is_checked(n, lower, upper, says):
    with pytest.raises(ValueError, match=says) as exc:
        check_box(n, lower, upper)
    assert "\n" not in str(exc.value)


def test_a_box():
    lower, upper = check_box(2, [0.0, -1], [1.0, 2.5])
    assert lower.dtype == upper.dtype == np.float64 and list(lower) == [0.0, -1.0] and list(upper) == [1.0, 2.5]


@pytest.mark.parametrize("text, parsed", [("", ("", "")), ("/motor_simulator:seed", ("/motor_simulator", "seed")),
                                          ("sim:episode.seed", ("sim", "episode.seed"))])
def test_seed_parameter(text, parsed):
    assert parse_seed_parameter(text) == parsed


@pytest.mark.parametrize("text, says", [("seed", "must be NODE:PARAMETER"), (":seed", "is not a ROS name"),
                                        ("/sim:", "is not a parameter name"), ("/sim:seeds[0]", "an integer parameter"),
                                        ("/1sim:seed", "is not a ROS name")])
def test_bad_seed_parameters(text, says):
    with pytest.raises(ValueError, match=says):
        parse_seed_parameter(text)


# -- the task ------------------------------------------------------------------------------------------------

def test_a_task_from_the_optimizers_parameters():
    task = ExternalTask.from_values(TASK)
    assert task.names == ("kp", "ki", "kd") and task.target_node == "/pid_controller"
    assert list(task.upper) == [2.0, 20.0, 0.05] and task.reset_type == "std_srvs/srv/Trigger"
    assert (task.seed_node, task.seed_name) == ("/motor_simulator", "seed")
    assert task.return_topic == "/episode_return" and not task.reward_topic
    assert task.done_topic == "/done" and task.episode_duration == 0.0 and task.apply_best is True
    task = ExternalTask.from_values({**TASK, "external.return_topic": "", "external.reward_topic": "reward",
                                     "external.done_topic": "", "external.episode_duration": 1.5,
                                     "external.reset_type": "std_srvs/srv/Empty", "external.apply_best": False,
                                     "external.seed_parameter": ""})
    assert (task.reward_topic, task.episode_duration, task.reset_type, task.apply_best, task.seed_node) == (
        "reward", 1.5, "std_srvs/srv/Empty", False, "")


@pytest.mark.parametrize("change, says", [
    ({"external.target_node": ""}, "external.target_node is not set"),
    ({"external.target_node": "pid controller"}, "external.target_node = 'pid controller' is not a ROS name"),
    ({"external.parameters": None}, "external.parameters is not set"),
    ({"external.lower": [0.0, 0.0]}, "external.lower has 2 entries, external.parameters has 3"),
    ({"external.reset_service": ""}, "external.reset_service is not set"),
    ({"external.reset_type": "std_srvs/srv/SetBool"}, "external.reset_type = 'std_srvs/srv/SetBool' must be one of"),
    ({"external.reward_topic": "/reward"}, "set exactly one of external.reward_topic .* both are set"),
    ({"external.return_topic": ""}, "set exactly one of external.reward_topic .* neither is set"),
    ({"external.episode_duration": 2.0}, "set exactly one of external.episode_duration .* both are set"),
    ({"external.done_topic": ""}, "set exactly one of external.episode_duration .* neither is set"),
    ({"external.done_topic": "", "external.episode_duration": -1.0}, "must be a finite number of seconds >= 0"),
    ({"external.done_topic": "/do ne"}, "external.done_topic = '/do ne' is not a ROS name"),
])
def test_a_bad_task_is_one_line_naming_the_problem(change, says):
    with pytest.raises(ValueError, match=says) as exc:
        ExternalTask.from_values({**TASK, **change})
    assert "\n" not in str(exc.value)


def test_the_schema_holds_the_external_parameters(tmp_path):
    path = tmp_path / "task.yaml"
    path.write_text(yaml.safe_dump({"/mcsps/optimizer": {"ros__parameters": {
        "evaluator": "external", "external": {k.split(".", 1)[1]: v for k, v in TASK.items()}}}}))
    values = config.check_params_file(str(path))["optimizer"]
    assert ExternalTask.from_values(values).names == ("kp", "ki", "kd")
    path.write_text("/mcsps/optimizer:\n  ros__parameters:\n    external:\n      lower: [0, 0.0, 0.0]\n")
    with pytest.raises(config.ConfigError, match=r"'external.lower' = \[0, 0.0, 0.0\] must be a list of "
                                                 r"floating-point numbers \(entry 0 is 0; write 1.0, not 1\)"):
        config.check_params_file(str(path))


# -- values on the target and the params-file block -------------------------------------------------------------

def test_target_values_set_whole_arrays_with_the_tuned_elements():
    params = parse_parameters(["kp", "g[2]", "g[0]", "pid.kd"])
    values = target_values(params, np.array([1.5, -2.0, 3.0, 0.25]), {"g": [9.0, 8.0, 7.0]})
    assert values == {"kp": 1.5, "g": [3.0, 8.0, -2.0], "pid.kd": 0.25}
    assert all(type(v) is float for v in values["g"]) and type(values["kp"]) is float
    with pytest.raises(ValueError, match=r"g\[2\] is beyond the array parameter 'g' of 2 entries"):
        target_values(params, [0.0] * 4, {"g": [0.0, 0.0]})
    with pytest.raises(ValueError, match="current value of the array parameter 'g' is not known"):
        target_values(params, [0.0] * 4)


def test_yaml_floats_read_back_bit_for_bit():
    rng = np.random.default_rng(7)
    values = [0.0, -0.0, 1.0, 1e-5, -3e20, 5e-324, 1.7976931348623157e308, 0.1, 2.0 / 3.0]
    values += list(rng.normal(size=50) * 10.0 ** rng.integers(-30, 30, 50))
    for v in values:
        text = yaml_float(v)
        back = yaml.safe_load(f"x: {text}")["x"]
        assert isinstance(back, float) and np.float64(back).view(np.uint64) == np.float64(v).view(np.uint64), text
    with pytest.raises(ValueError, match="has no params-file form"):
        yaml_float(math.nan)


def test_the_params_file_block_sets_the_same_doubles():
    rng = np.random.default_rng(8)
    params = parse_parameters(["kp", "ki", "kd", "pid.limit", "g[1]"])
    position = rng.normal(size=5) * np.array([1.0, 1e-7, 1e9, 3.0, 2.0])
    values = target_values(params, position, {"g": [0.5, 0.0, 1.5]})
    block = params_file_block("/pid_controller", values)
    assert block.splitlines()[:3] == ["/pid_controller:", "  ros__parameters:", f"    kp: {yaml_float(position[0])}"]
    read = yaml.safe_load(block)["/pid_controller"]["ros__parameters"]
    got = [read["kp"], read["ki"], read["kd"], read["pid"]["limit"], read["g"][1]]
    assert np.array_equal(np.array(got).view(np.uint64), position.view(np.uint64))
    assert read["g"][0] == 0.5 and read["g"][2] == 1.5


# -- the problem -------------------------------------------------------------------------------------------------

def quadratic_runner(calls=None):
    """A seeded stand-in for a simulator: the return is minus the squared distance to (1, 2, 0.01) plus noise
    drawn from the episode's seed, and values with kd above 0.04 are "refused" (as a target's range would)."""
    def run(params, episodes, key):
        if calls is not None:
            calls.append((params.copy(), episodes.copy(), key))
        totals = np.zeros(episodes.shape)
        for p in range(episodes.shape[0]):
            for m in range(episodes.shape[1]):
                if params[p, 2] > 0.04:
                    totals[p, m] = FAILED_RETURN
                    continue
                noise = np.random.default_rng(episode_seed(key, episodes[p, m])).normal()
                totals[p, m] = -float(np.sum((params[p] - [1.0, 2.0, 0.01]) ** 2)) + 0.01 * noise
        return totals, np.ones(episodes.shape, dtype=np.int64)
    return run


def make_problem(runner=None):
    task = ExternalTask.from_values(TASK)
    problem = ExternalProblem(task.names, task.lower, task.upper, target=task.target_node)
    problem.runner = runner or quadratic_runner()
    return problem


def test_the_problem_scores_returns_and_sets_nothing_outside_the_box():
    calls = []
    problem = make_problem(quadratic_runner(calls))
    result = problem.rollout(np.array([[1.0, 2.0, 0.01], [0.0, 0.0, 0.05]]), np.array([[3, 4], [5, 6]]), 11)
    assert result.totals.shape == (2, 2) and result.totals[1, 0] == FAILED_RETURN
    assert np.array_equal(problem.fitness(result), result.totals.mean(axis=1))
    assert np.array_equal(problem.metric(result), problem.fitness(result))  # the metric is the mean return
    assert calls[0][2] == 11 and np.array_equal(calls[0][1], [[3, 4], [5, 6]])
    with pytest.raises(ValueError, match=r"kd = 0.06 is outside the search box \[0.0, 0.05\]"):
        problem.rollout(np.array([[1.0, 2.0, 0.06]]), np.array([[0]]), 11)
    with pytest.raises(ValueError, match="not recorded"):
        problem.rollout(np.array([[1.0, 2.0, 0.0]]), np.array([[0]]), 11, record=True)
    assert len(calls) == 1  # refused before the runner: nothing outside the box reaches the target
    problem.runner = lambda params, episodes, key: (np.full(episodes.shape, math.inf), np.zeros(episodes.shape))
    with pytest.raises(ValueError, match="non-finite return"):
        problem.rollout(np.array([[1.0, 2.0, 0.0]]), np.array([[0]]), 11)
    problem.runner = None
    with pytest.raises(RuntimeError, match="runner is not set"):
        problem.rollout(np.array([[1.0, 2.0, 0.0]]), np.array([[0]]), 11)


def test_failed_particles_rank_last_and_stay_finite():
    assert math.isfinite(FAILED_RETURN * 10 ** 6) and math.isfinite(FAILED_RETURN * 10 ** 6 / 10 ** 6)
    problem = make_problem()
    search = MonteCarloSwarmPolicySearch(problem, seed=2, trajectories=3, retest_trajectories=2, size=9, ahead=1)
    history = search.run(4)
    swarm = search.swarm
    assert np.all(np.isfinite(swarm.best_fitness))
    failed = swarm.best_positions[:, 2] > 0.04
    assert np.all(swarm.best_fitness[failed] == FAILED_RETURN)
    if (~failed).any():
        assert swarm.best_fitness[~failed].min() > FAILED_RETURN
    assert np.all((swarm.positions >= problem.lower) & (swarm.positions <= problem.upper))
    assert history[-1].best_metric > -10.0  # a real return re-tested


def test_every_episode_of_the_run_is_in_the_box_and_seeded_by_its_stream():
    calls = []
    problem = make_problem(quadratic_runner(calls))
    search = MonteCarloSwarmPolicySearch(problem, seed=4, trajectories=1, retest_trajectories=3, size=4, ahead=1)
    search.run(2)
    search.final_selection()
    _, train, retest = seed_streams(4)
    assert {key for _, _, key in calls} == {train, retest}
    for params, episodes, key in calls:
        assert np.all((params >= problem.lower) & (params <= problem.upper))
    # Training episodes are numbered 0, 1, ... in the order asked, each once.
    trained = np.concatenate([e.ravel() for _, e, k in calls if k == train])
    assert np.array_equal(trained, np.arange(trained.size))
    # One particle at a time (no look-ahead): no episode of the system is run for nothing.
    assert search.evaluator.trajectories_used == trained.size


def test_the_same_seed_gives_the_same_history_and_a_checkpoint_continues_it(tmp_path):
    def run(iterations, path=None):
        search = MonteCarloSwarmPolicySearch(make_problem(), seed=5, trajectories=1, retest_trajectories=2, size=4,
                                             ahead=1)
        if path is not None and os.path.exists(path):
            checkpoint.load_into(path, search)
        search.run(iterations)
        if path is not None:
            checkpoint.save(path, search)
        return search

    whole = run(5)
    state = tmp_path / "run.json"
    run(2, state)
    resumed = run(5, state)
    assert whole.state()["swarm"] == resumed.state()["swarm"]
    strip = [{k: v for k, v in r.as_dict().items() if k != "seconds"} for r in whole.history]
    assert strip == [{k: v for k, v in r.as_dict().items() if k != "seconds"} for r in resumed.history]
    # The task is part of the configuration: a checkpoint of another box or target is refused.
    doc = checkpoint.read(state)
    assert doc["configuration"]["benchmark"] == "external"
    assert doc["configuration"]["problem.names"] == ["kp", "ki", "kd"]
    other = ExternalProblem(["kp", "ki", "kd"], [0.0, 0.0, 0.0], [2.0, 20.0, 0.1], target="/pid_controller")
    other.runner = quadratic_runner()
    with pytest.raises(checkpoint.CheckpointMismatch, match="problem.upper"):
        checkpoint.load_into(state, MonteCarloSwarmPolicySearch(other, seed=5, trajectories=1, retest_trajectories=2,
                                                                size=4, ahead=1))
