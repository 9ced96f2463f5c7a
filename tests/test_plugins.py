"""Plug-in plants: the spec's checks, the registry, the generic kernels and the cart-pole example package.

The cart-pole (examples/cartpole) is imported from its folder for the in-process tests and registered for
this module only (other modules take ``cartpole`` for an unknown name); one test installs it with pip into
a temporary folder and runs ``train --benchmark cartpole`` on its entry point.
"""

import dataclasses
import math
import os
import shutil
import subprocess
import sys
from importlib.metadata import EntryPoint
from pathlib import Path

import numba
import numpy as np
import pytest

from mcsps_ros import train
from mcsps_ros.core import plants, plugins
from mcsps_ros.core.plugins import GibbsRBF, Linear, Plant, PluginError, register_plant, unregister_plant
from mcsps_ros.core.problems import MountainCarProblem, make_problem
from mcsps_ros.core.rng import PURPOSE_INIT, PURPOSE_NOISE, uniform01
from mcsps_ros.core.search import MonteCarloSwarmPolicySearch

REPO = Path(__file__).resolve().parents[1]
EXAMPLE = REPO / "examples" / "cartpole"
sys.path.insert(0, str(EXAMPLE))
import mcsps_cartpole  # noqa: E402


@pytest.fixture(scope="module")
def cartpole():
    register_plant(mcsps_cartpole.PLANT, replace=True)
    yield make_problem("cartpole")
    unregister_plant("cartpole")


# -- a plug-in that is the built-in mountain car: the generic Gibbs RBF kernels against the package's ----------
@numba.njit(cache=True)
def car_start(key, episode, state):
    x, v = plants.mountain_car_initial_state(key, episode)
    state[0] = x
    state[1] = v


@numba.njit(cache=True)
def car_step(state, action, key, episode, t, out):
    x, v, reward, done = plants.mountain_car_step(state[0], state[1], action, False)
    out[0] = x
    out[1] = v
    return reward, done


CAR = Plant(name="car_plugin", state_names=("x", "x_dot"), state_units=("1", "1/step"),
            state_low=(plants.CAR_X_MIN, -plants.CAR_V_MAX), state_high=(plants.CAR_X_MAX, plants.CAR_V_MAX),
            actions=(-1.0, 0.0, 1.0), dt=0.05, max_steps=plants.CAR_MAX_STEPS, start=car_start, step=car_step,
            policy=GibbsRBF(centres_per_dim=3, sigma=0.3), metric="steps")


def test_mountain_car_as_a_plug_in_gives_the_built_in_bits():
    # d = 2, K = 3, three actions: the generic features, logits, softmax and toss are the package's Gibbs RBF
    # policy operation for operation, so every episode's return and length match the built-in's bit for bit.
    register_plant(CAR, replace=True)
    try:
        problem = make_problem("car_plugin")
        builtin = MountainCarProblem()
        assert problem.n_parameters == builtin.n_parameters == 30
        params = np.random.default_rng(5).uniform(-30.0, 30.0, (2, 30))
        # Row 0 pushes with the velocity (a score of 40 on the features of the low and the high speed
        # centres, for the actions -1 and +1): the car reaches the goal, so both kinds of ends are compared.
        params[0] = 0.0
        params[0, 1:10][[0, 3, 6]] = 40.0
        params[0, 21:30][[2, 5, 8]] = 40.0
        episodes = np.arange(16).reshape(2, 8)
        mine, theirs = problem.rollout(params, episodes, 99), builtin.rollout(params, episodes, 99)
        assert np.array_equal(mine.totals, theirs.totals) and np.array_equal(mine.steps, theirs.steps)
        assert (mine.steps < plants.CAR_MAX_STEPS).any()  # some reach the goal: both kinds of ends compared
        np.testing.assert_array_equal(problem.fitness(mine), builtin.fitness(theirs))
    finally:
        unregister_plant("car_plugin")


def test_a_continuous_command_gives_the_same_bits_in_every_kernel():
    # TanhRBF (the tanh branch and the RBF features of both kernels): lanes, one episode at a time, recorded,
    # and the plain-Python replay agree bit for bit; the command stays in its range.
    register_plant(dataclasses.replace(CAR, name="car_continuous", actions=None, continuous=(-1.0, 1.0),
                                       policy=plugins.TanhRBF(centres_per_dim=3, sigma=0.3)), replace=True)
    try:
        problem = make_problem("car_continuous")
        assert problem.n_parameters == 1 + 9
        params = np.random.default_rng(6).uniform(-3.0, 3.0, (2, 10))
        episodes = np.arange(16).reshape(2, 8)
        lanes = problem.rollout(params, episodes, 5)
        totals, steps = problem.run_scalar(params, episodes, 5)
        assert np.array_equal(lanes.totals, totals) and np.array_equal(lanes.steps, steps)
        recorded = problem.rollout(params[:1], episodes[:1, :1], 5, record=True)
        n = int(recorded.steps[0, 0])
        assert recorded.totals[0, 0] == totals[0, 0] and n == steps[0, 0]
        commands = recorded.commands[0, 0, :n]
        assert np.all(np.abs(commands) <= 1.0) and len(set(commands.tolist())) > 10
        ref_states, ref_commands, _ = problem.reference_episode(params[:1], 5, 0)
        assert np.array_equal(ref_commands, commands) and np.array_equal(ref_states, recorded.states[0, 0, :n + 1])
    finally:
        unregister_plant("car_continuous")


# -- kernels ---------------------------------------------------------------------------------------------
def test_lanes_and_one_episode_kernel_give_the_same_bits(cartpole):
    params = np.random.default_rng(1).uniform(-20.0, 20.0, (3, cartpole.n_parameters))
    params[2] = 0.0
    episodes = np.arange(100, 130).reshape(3, 10)
    keys = np.array([7, 8, 2**62 + 3], dtype=np.uint64)
    lanes = cartpole.rollout(params, episodes, keys)           # 30 episodes: the lane kernel
    totals, steps = cartpole.run_scalar(params, episodes, keys)
    assert np.array_equal(lanes.totals, totals) and np.array_equal(lanes.steps, steps)
    recorded = cartpole.rollout(params, episodes, keys, record=True)  # recorded: the one-episode kernel
    assert np.array_equal(recorded.totals, totals) and np.array_equal(recorded.steps, steps)
    # One row alone, in a batch of its own, gives its episodes the same bits.
    alone = cartpole.rollout(params[1:2], episodes[1:2], keys[1])
    assert np.array_equal(alone.totals[0], totals[1]) and np.array_equal(alone.steps[0], steps[1])
    assert len(set(steps.ravel().tolist())) > 3  # episodes of many lengths


def test_starts_and_cutoffs_are_checked(cartpole):
    params = np.zeros((1, cartpole.n_parameters))
    with pytest.raises(ValueError, match=r"starts must be a finite \(2, 4\) array"):
        cartpole.rollout(params, [[0, 1]], 0, starts=np.zeros((2, 3)))
    given = cartpole.rollout(params, [[0, 1]], 0, starts=np.zeros((2, 4)), record=True)
    assert np.array_equal(given.states[0, :, 0], np.zeros((2, 4)))
    with pytest.raises(ValueError, match="cutoffs must have shape"):
        cartpole.rollout(params, [[0]], 0, cutoffs=[1.0, 2.0])


def cartpole_next(state, action, u):
    """Gymnasium CartPole-v1's Euler step written out again, with the example's noisy push."""
    gravity, masscart, masspole, length, tau = 9.8, 1.0, 0.1, 0.5, 0.02
    total_mass = masspole + masscart
    polemass_length = masspole * length
    x, x_dot, theta, theta_dot = state
    force = action + 1.0 * (2.0 * u - 1.0)
    costheta, sintheta = math.cos(theta), math.sin(theta)
    temp = (force + polemass_length * (theta_dot * theta_dot) * sintheta) / total_mass  # np.square, as Gymnasium
    thetaacc = (gravity * sintheta - costheta * temp) / (
        length * (4.0 / 3.0 - masspole * (costheta * costheta) / total_mass))
    xacc = temp - polemass_length * thetaacc * costheta / total_mass
    new = (x + tau * x_dot, x_dot + tau * xacc, theta + tau * theta_dot, theta_dot + tau * thetaacc)
    limit = 12 * 2 * math.pi / 360
    return new, 1.0, bool(new[0] < -2.4 or new[0] > 2.4 or new[2] < -limit or new[2] > limit)


def test_cartpole_steps_are_the_plain_python_equations_bit_for_bit(cartpole):
    params = np.random.default_rng(2).uniform(-20.0, 20.0, (1, cartpole.n_parameters))
    key = 12345
    rec = cartpole.rollout(params, np.arange(8).reshape(1, 8), key, record=True)
    with np.errstate(over="ignore"):
        for m in range(8):
            n = int(rec.steps[0, m])
            states = rec.states[0, m]
            start = [-0.05 + 0.1 * uniform01.py_func(key, m, 0, PURPOSE_INIT + i) for i in range(4)]
            assert states[0].tolist() == start
            for t in range(n):
                assert rec.commands[0, m, t] in (-10.0, 10.0)
                new, reward, done = cartpole_next(states[t], rec.commands[0, m, t],
                                                  uniform01.py_func(key, m, t, PURPOSE_NOISE))
                assert states[t + 1].tolist() == list(new) and rec.rewards[0, m, t] == reward
                assert done == (t == n - 1 and n < 500)
            assert rec.totals[0, m] == n
    # The plain-Python replay (the policy's and the plant's .py_func) gives the kernel's episode.
    ref_states, ref_commands, ref_rewards = cartpole.reference_episode(params, key, 3)
    n = int(rec.steps[0, 3])
    assert np.array_equal(ref_states, rec.states[0, 3, :n + 1]) and np.array_equal(ref_commands,
                                                                                     rec.commands[0, 3, :n])


def test_cartpole_physics_is_gymnasiums():
    gymnasium = pytest.importorskip("gymnasium")
    env = gymnasium.make("CartPole-v1").unwrapped
    env.reset(seed=0)
    rng = np.random.default_rng(3)
    for _ in range(50):
        state = rng.uniform([-2, -2, -0.2, -2], [2, 2, 0.2, 2])
        action = int(rng.integers(2))
        env.state = state.copy()
        obs, reward, terminated, _, _ = env.step(action)
        ours = mcsps_cartpole.dynamics(*state, 10.0 if action == 1 else -10.0)
        # Gymnasium takes cos and sin from numpy, the example from libm: the same to the last bits.
        np.testing.assert_allclose(ours, env.state, rtol=1e-13, atol=1e-15)


# -- the search --------------------------------------------------------------------------------------------
def test_search_on_a_plug_in_is_reproducible(cartpole):
    def history(seed):
        search = MonteCarloSwarmPolicySearch(cartpole, seed=seed, trajectories=2, retest_trajectories=16, size=9)
        return [(r.best_estimate, r.best_metric, r.trajectories_used, r.best_index) for r in search.run(4)]

    first = history(4)
    assert history(4) == first
    assert history(5) != first
    assert first[-1][2] == 9 * 2 + 4 * 9 * 2 * 2  # initial swarm, then M for the particle and its best
    assert search_configuration(cartpole)["benchmark"] == "cartpole"


def search_configuration(problem):
    return MonteCarloSwarmPolicySearch(problem, seed=0).configuration()


# -- the registry ------------------------------------------------------------------------------------------
@numba.njit(cache=True)
def zero_start(key, episode, state):
    state[0] = 0.0


@numba.njit(cache=True)
def nan_step(state, action, key, episode, t, out):
    out[0] = math.nan if t == 3 else state[0] + action
    return 0.0, False


@numba.njit(cache=True)
def drift_step(state, action, key, episode, t, out):
    out[0] = state[0] + 0.01 * action
    return -abs(out[0]), abs(out[0]) > 1.0


def python_step(state, action, key, episode, t, out):
    return 0.0, False


ONE_D = dict(state_names=("x",), state_units=("m",), state_low=(-1.0,), state_high=(1.0,), dt=0.1,
             max_steps=50, start=zero_start, step=drift_step, actions=(-1.0, 1.0), policy=Linear())


def test_register_at_run_time_then_unregister():
    with pytest.raises(ValueError, match=r"unknown benchmark 'drift'; built-in: acrobot, mountain_car, pendulum"):
        make_problem("drift")
    # The mountain-car plug-in's functions under another name, metric and protocol: its kernels are the ones
    # the test above compiled (kernels are keyed by the plug-in's functions and policy family only).
    register_plant(dataclasses.replace(CAR, name="drift", metric="return", protocol={"iterations": 3}))
    try:
        assert "drift" in plugins.plugin_names() and plugins.protocol("drift") == (3, 1, 100, 25)
        problem = make_problem("drift")
        assert problem.metric_name == "return" and problem.n_parameters == 30
        rollouts = problem.rollout(np.zeros((1, 30)), np.arange(8).reshape(1, 8), 0)
        np.testing.assert_array_equal(problem.metric(rollouts), problem.fitness(rollouts))
        assert problem.fitness(rollouts)[0] == rollouts.totals.mean() < 0
        with pytest.raises(PluginError, match="'drift': a plug-in of this name is already registered"):
            register_plant(Plant(name="drift", **ONE_D))
    finally:
        unregister_plant("drift")
    with pytest.raises(ValueError, match="unknown benchmark 'drift'"):
        make_problem("drift")


BAD = [
    (dict(name="pendulum"), "plug-in 'pendulum': the name is a built-in benchmark's"),
    (dict(state_units=("m", "s")), "plug-in 'bad': state_units has 2 entries, state_names has 1"),
    (dict(state_low=(0.0, 1.0)), "plug-in 'bad': state_low has 2 entries, state_names has 1"),
    (dict(state_high=(-2.0,)), "plug-in 'bad': state_low must be below state_high; not for 'x'"),
    (dict(step=python_step), "plug-in 'bad': step must be a @numba.njit function, got function"),
    (dict(policy=object()), "plug-in 'bad': unknown policy family object; choose one of GibbsRBF, TanhRBF, Linear"),
    (dict(policy=GibbsRBF(), actions=None, continuous=(-1.0, 1.0)), "plug-in 'bad': GibbsRBF needs discrete"),
    (dict(actions=None), "plug-in 'bad': give either actions"),
    (dict(metric="reward"), "plug-in 'bad': unknown metric 'reward'"),
    (dict(protocol={"iterations": -1}), "plug-in 'bad': protocol iterations must be an integer >= 0"),
    (dict(max_steps=0), "plug-in 'bad': max_steps must be an integer >= 1"),
]


@pytest.mark.parametrize("change, message", BAD, ids=[m.split(": ", 1)[1][:30] for _, m in BAD])
def test_bad_plug_ins_are_one_clear_line(change, message):
    with pytest.raises(PluginError) as info:
        register_plant(Plant(**{**ONE_D, "name": "bad", **change}))
    assert str(info.value).startswith(message) and "\n" not in str(info.value)
    assert "bad" not in plugins.plugin_names()


def test_a_step_giving_nan_is_caught_on_the_probe_episode():
    register_plant(Plant(name="nan_plant", **{**ONE_D, "step": nan_step}))
    try:
        with pytest.raises(PluginError, match=r"^plug-in 'nan_plant': step gives a non-finite state \[nan\] at step 3"):
            make_problem("nan_plant")
    finally:
        unregister_plant("nan_plant")


def test_an_entry_point_that_fails_to_import(cartpole, monkeypatch, capsys):
    broken = EntryPoint("broken", "no_such_module_for_mcsps:PLANT", plugins.ENTRY_POINT_GROUP)
    monkeypatch.setattr(plugins, "_entry_points", lambda: [broken])
    assert plugins.plugin_names() == ["broken", "cartpole"]  # listed without being imported
    with pytest.raises(PluginError, match=r"^plug-in 'broken': its entry point 'no_such_module_for_mcsps:PLANT' "
                                          r"failed to import: ModuleNotFoundError"):
        make_problem("broken")
    with pytest.raises(SystemExit) as exit_info:
        train.main(["--benchmark", "broken"])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith("train: error: argument --benchmark: plug-in 'broken': its entry point")
    with pytest.raises(SystemExit):
        train.main(["--benchmark", "nosuch"])
    assert capsys.readouterr().err.strip().endswith(
        "unknown benchmark 'nosuch'; built-in: acrobot, mountain_car, pendulum; plug-ins: broken, cartpole")


# -- the example as an installed package ----------------------------------------------------------------------
@pytest.fixture(scope="module")
def installed_cartpole(tmp_path_factory):
    target = tmp_path_factory.mktemp("cartpole_site")
    build = tmp_path_factory.mktemp("cartpole_build")
    # pip builds in a copy of the folder: the example's source stays clean (no build/ or egg-info in it).
    shutil.copytree(EXAMPLE, build / "cartpole", ignore=shutil.ignore_patterns("__pycache__"))
    result = subprocess.run([sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--no-index",
                             "--no-build-isolation", "--target", str(target), str(build / "cartpole")],
                            capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr
    return target


def test_train_balances_the_installed_cartpole(installed_cartpole):
    env = {**os.environ, "PYTHONPATH": str(installed_cartpole)}
    script = Path(sys.executable).parent / "train"
    cmd = [str(script)] if script.exists() else [sys.executable, "-m", "mcsps_ros.train"]
    result = subprocess.run(cmd + ["--benchmark", "cartpole", "--seed", "3"], capture_output=True, text=True,
                            env=env, cwd=installed_cartpole, timeout=600)
    assert result.returncode == 0, result.stderr
    lines = result.stdout.splitlines()
    # The protocol is the plug-in's: 25 particles, 15 iterations (775 training trajectories), re-tests on 100.
    assert lines[0] == ("MCSPS on cartpole: 25 particles, 15 iterations, M = 1, best re-tested on 100 "
                        "trajectories, seed 3")
    assert "trajectories 775" in lines[-3]
    final = lines[-1]
    assert final.startswith("final selection: ") and ", steps " in final
    steps = float(final.split(", steps ")[1].split()[0])
    assert steps >= 475.0  # of 500: balanced on fresh trajectories of the re-test stream


def test_experiment_runs_trials_of_a_plug_in(cartpole, tmp_path, capsys):
    from mcsps_ros.reproduction import experiment
    from mcsps_ros.reproduction.results import format_headline, headline, load_results

    out = tmp_path / "exp"
    assert experiment.main(["--benchmark", "cartpole", "--trials", "2", "--iterations", "2", "--retest", "8",
                            "--workers", "1", "--quiet", "--out", str(out)]) == 0
    results = load_results(out / "results.jsonl")
    assert results.benchmark == "cartpole" and len(results.trials) == 2
    assert results.config["swarm"]["size"] == 25 and results.config["metric"] == "steps"
    assert "final steps (iteration 2)" in format_headline(headline(results))
    assert "cartpole / swarm" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        experiment.main(["--benchmark", "cartpole", "--method", "gradient", "--out", str(tmp_path / "g")])
    assert "the gradient method needs a Gibbs policy" in capsys.readouterr().err


def test_node_parameters_take_a_plug_in(cartpole):
    from mcsps_ros import config

    benchmark = config.SHARED["benchmark"]
    assert benchmark.problem("cartpole") is None
    assert benchmark.problem("nosuch") == ("must be one of acrobot, mountain_car, pendulum or an installed plug-in "
                                           "plant")
    assert config.defaults("optimizer", "cartpole")["iterations"] == 15
    assert config.defaults("optimizer", "cartpole")["swarm.size"] == 25
    plant = cartpole.plant  # the built-in plants' interface, as the simulator node steps it
    state = plant.initial_state(3, 4)
    nxt, reward, done, applied = plant.step(state, 10.0, 3, 4, 0)
    assert reward == 1.0 and not done and applied == 10.0 and nxt.shape == (4,)


@pytest.mark.ros
def test_nodes_train_a_plug_in_through_the_ros_evaluator(cartpole, installed_cartpole, tmp_path, monkeypatch):
    # The simulator/controller pair and the optimizer find the installed plug-in by its entry point; the ros
    # evaluator's run is the in-process batch run, bit for bit (its checkpoint holds the whole state).
    from ros_helpers import assert_checkpoint_matches, output, start_node, stop, unique_namespace

    monkeypatch.setenv("PYTHONPATH", str(installed_cartpole))
    ns, logs, state = unique_namespace(), str(tmp_path), tmp_path / "state.json"
    common = ["-p", "benchmark:=cartpole"]
    pair = [start_node("simulator", ns, *common, "-p", "mode:=lockstep", log_dir=logs),
            start_node("controller", ns, *common, log_dir=logs)]
    opt = start_node("optimizer", ns, *common, "-p", "evaluator:=ros", "-p", "seed:=3", "-p", "iterations:=2",
                     "-p", "swarm.size:=4", "-p", "retest_trajectories:=3", "-p", f"checkpoint_path:={state}",
                     log_dir=logs, cwd=logs)   # its best-policy MCAP goes to the test's folder
    try:
        status = opt.wait(timeout=300)  # a hang guard only
    finally:
        stop(opt)
        stop(*pair)
    _, err = output(opt)
    assert status == 0, err
    assert "MCSPS on cartpole: 4 particles, 2 iterations" in err and "ros evaluator" in err
    search = MonteCarloSwarmPolicySearch(cartpole, seed=3, trajectories=1, retest_trajectories=3, size=4)
    search.run(2)
    assert_checkpoint_matches(state, search)


@pytest.mark.ros
def test_a_node_names_a_broken_plug_in_in_one_line(tmp_path):
    # A package whose entry point fails to import: the node's parameter check says so, exit 2, no traceback.
    site = tmp_path / "site"
    (site / "broken_plant-0.1.dist-info").mkdir(parents=True)
    (site / "broken_plant-0.1.dist-info" / "METADATA").write_text("Metadata-Version: 2.1\nName: broken-plant\n"
                                                                  "Version: 0.1\n")
    (site / "broken_plant-0.1.dist-info" / "entry_points.txt").write_text(
        "[mcsps_ros.plants]\nbroken = no_such_module_for_mcsps:PLANT\n")
    env = {**os.environ, "PYTHONPATH": str(site)}
    result = subprocess.run([sys.executable, "-m", "mcsps_ros.nodes.simulator", "--ros-args", "-p",
                             "benchmark:=broken"], capture_output=True, text=True, env=env, timeout=120)
    assert result.returncode == 2 and "Traceback" not in result.stderr, result.stderr
    assert ("parameter 'benchmark' = 'broken' plug-in 'broken': its entry point 'no_such_module_for_mcsps:PLANT' "
            "failed to import: ModuleNotFoundError") in result.stderr.strip().splitlines()[-1]
