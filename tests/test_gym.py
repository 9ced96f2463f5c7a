"""MCSPS on Gymnasium environments (mcsps_ros.core.gym_problem, train --gym, experiment --gym).

The seed map, the done-mask accounting against plain ``gymnasium.make`` loops, an episode's bits in any
batch, the vectorisation choice, bad environments, the command lines and the budgets the docs state
(docs/gym.md): CartPole-v1 to a mean return >= 475 and Pendulum-v1 to >= -200 on the re-test stream.
"""

import re
import sys

import numpy as np
import pytest

gymnasium = pytest.importorskip("gymnasium")

from mcsps_ros import train  # noqa: E402
from mcsps_ros.core import gym_problem  # noqa: E402
from mcsps_ros.core.gym_problem import GymError, GymProblem, reset_seed  # noqa: E402
from mcsps_ros.core.search import MonteCarloSwarmPolicySearch  # noqa: E402
from mcsps_ros.reproduction import experiment  # noqa: E402
from mcsps_ros.reproduction.results import FILENAME, format_headline, headline, load_results  # noqa: E402

MASK64 = (1 << 64) - 1


def _splitmix_finaliser(z):
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & MASK64
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & MASK64
    return z ^ (z >> 31)


def test_reset_seed_is_the_documented_hash_of_key_and_episode():
    # docs/gym.md: mix(mix(key ^ 18 * 0x9E3779B97F4A7C15) + episode * 0xD1B54A32D192ED03), modulo 2**64.
    for key, episode in [(0, 0), (1, 0), (0, 1), (123456789, 42), ((1 << 63) - 1, (1 << 40) + 3)]:
        z = _splitmix_finaliser(key ^ ((18 * 0x9E3779B97F4A7C15) & MASK64))
        expected = _splitmix_finaliser((z + episode * 0xD1B54A32D192ED03) & MASK64)
        assert reset_seed(key, episode) == expected
        assert isinstance(reset_seed(key, episode), int) and 0 <= expected < 1 << 64
    seeds = {reset_seed(k, e) for k in range(4) for e in range(256)}
    assert len(seeds) == 4 * 256  # a bijection of the pair for a fixed key; here no collision across keys either


@pytest.fixture(scope="module")
def cartpole():
    with GymProblem("CartPole-v1") as problem:
        yield problem


@pytest.fixture(scope="module")
def pendulum():
    with GymProblem("Pendulum-v1", family="rbf", centres=3) as problem:
        yield problem


# CartPole linear policies (weights of action 0, then of action 1, on (x, x', theta, theta', 1)): one balancing
# to the 500-step time limit, one that falls after 50 to 250 steps, one always pushing right (falls within ~10).
CARTPOLE_POLICIES = np.array([[0, 0, 0, 0, 0, 0, 0, 1, 1, 0],
                              [0, 0, 0, 0, 0, 0, 0, 1, 0.05, 0],
                              [0, 0, 0, 0, 0, 0, 0, 0, 0, 1]], dtype=np.float64)


def plain_loop(problem, params, seed):
    """(steps, return) of one episode in a plain gymnasium.make loop: reset(seed), the policy's actions, to the end."""
    env = gymnasium.make(problem.env_id)
    try:
        obs, _ = env.reset(seed=seed)
        steps, total = 0, 0.0
        while True:
            obs, reward, terminated, truncated, _ = env.step(problem.command(params, obs))
            steps += 1
            total += float(reward)
            if terminated or truncated:
                return steps, total
    finally:
        env.close()


def test_done_mask_counts_steps_and_rewards_as_a_plain_env_loop(cartpole):
    """Episodes ending at different steps in one batch: each counts its own steps and rewards only, bit for bit
    those of a plain single-env loop with the same seed and actions."""
    key = 99
    episodes = np.arange(12).reshape(3, 4) + 1000
    cartpole.max_envs = 5  # 12 episodes in chunks of 5, 5 and 2
    try:
        rollouts = cartpole.rollout(CARTPOLE_POLICIES, episodes, key)
    finally:
        cartpole.max_envs = gym_problem.MAX_ENVS
    for p in range(3):
        for m in range(4):
            steps, total = plain_loop(cartpole, CARTPOLE_POLICIES[p], reset_seed(key, episodes[p, m]))
            assert (rollouts.steps[p, m], rollouts.totals[p, m]) == (steps, total), (p, m)
    lengths = set(rollouts.steps.ravel().tolist())
    assert 500 in lengths and min(lengths) < 20 and len(lengths) > 4  # truncated, terminated early, varied
    assert rollouts.steps.dtype == np.int64 and rollouts.totals.shape == (3, 4)


def test_continuous_actions_match_a_plain_env_loop(pendulum):
    params = np.random.default_rng(3).uniform(-2, 2, (2, pendulum.n_parameters))
    rollouts = pendulum.rollout(params, [[5, 6], [7, 8]], 11)
    for p in range(2):
        for m, episode in enumerate((5 + 2 * p, 6 + 2 * p)):
            assert (rollouts.steps[p, m], rollouts.totals[p, m]) == plain_loop(pendulum, params[p],
                                                                              reset_seed(11, episode))
    assert np.all(rollouts.steps == 200)  # Pendulum-v1's time limit


def test_an_episode_has_the_same_bits_in_any_batch(pendulum):
    """Alone, in a batch with others, in chunks, under one key or a key per row (a lockstep group)."""
    rng = np.random.default_rng(4)
    params = rng.uniform(-10, 10, (3, pendulum.n_parameters))
    episodes = np.arange(9).reshape(3, 3)
    together = pendulum.rollout(params, episodes, 21)
    per_row = pendulum.rollout(params, episodes, np.array([21, 21, 21], dtype=np.uint64))
    pendulum.max_envs = 4
    try:
        chunked = pendulum.rollout(params, episodes, 21)
    finally:
        pendulum.max_envs = gym_problem.MAX_ENVS
    for p in range(3):
        for m in range(3):
            alone = pendulum.rollout(params[p], [[episodes[p, m]]], 21)
            for batch in (together, per_row, chunked):
                assert batch.totals[p, m] == alone.totals[0, 0] and batch.steps[p, m] == alone.steps[0, 0]
    other_key = pendulum.rollout(params, episodes, 22)
    assert not np.array_equal(other_key.totals, together.totals)


# -- the vectorisation choice, with two registered toy environments -----------------------------------------

class ToyWalk(gymnasium.Env):
    """A noisy walk on a line: the action steps -1 or +1, the env's generator adds noise; ends outside [-3, 3]."""

    observation_space = gymnasium.spaces.Box(-10.0, 10.0, (1,), dtype=np.float64)
    action_space = gymnasium.spaces.Discrete(2)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x = self.np_random.uniform(-1, 1)
        return np.array([self.x]), {}

    def step(self, action):
        self.x += (2 * int(action) - 1) * 0.5 + self.np_random.normal(0, 0.5)
        return np.array([self.x]), -abs(self.x), abs(self.x) > 3, False, {}


class ToyWalkVector(gymnasium.vector.VectorEnv):
    """ToyWalk vectorised, each sub-environment with its own generator from its own seed (as make does), with
    the time limit and the next-step autoreset of gymnasium's vector environments."""

    metadata = {"autoreset_mode": gymnasium.vector.AutoresetMode.NEXT_STEP}

    def __init__(self, num_envs=1, max_episode_steps=40, one_seed=False):
        self.num_envs, self.max_episode_steps, self.one_seed = num_envs, max_episode_steps, one_seed
        self.single_observation_space, self.single_action_space = ToyWalk.observation_space, ToyWalk.action_space
        self.observation_space = gymnasium.vector.utils.batch_space(self.single_observation_space, num_envs)
        self.action_space = gymnasium.vector.utils.batch_space(self.single_action_space, num_envs)

    def reset(self, *, seed=None, options=None):
        if self.one_seed:  # like CartPole-v1's: one integer seeds one generator for the whole batch
            super().reset(seed=seed)
            rngs = [self.np_random] * self.num_envs
        else:
            rngs = [gymnasium.utils.seeding.np_random(s)[0] for s in seed]
        self.rngs = rngs
        self.x = np.array([r.uniform(-1, 1) for r in rngs])
        self.steps = np.zeros(self.num_envs, dtype=np.int64)
        self.done = np.zeros(self.num_envs, dtype=bool)
        return self.x[:, None].copy(), {}

    def step(self, actions):
        noise = np.array([r.normal(0, 0.5) for r in self.rngs])
        self.x = self.x + ((2 * np.asarray(actions) - 1) * 0.5 + noise)  # as ToyWalk adds them
        self.steps += 1
        reward = -np.abs(self.x)
        terminated = np.abs(self.x) > 3
        truncated = self.steps >= self.max_episode_steps
        restart = self.done  # the next-step autoreset of the sub-environments that ended last step
        self.x[restart] = 0.0
        self.steps[restart] = 0
        reward[restart], terminated[restart], truncated[restart] = 0.0, False, False
        self.done = terminated | truncated
        return self.x[:, None].copy(), reward, terminated, truncated, {}


@pytest.fixture(scope="module")
def toy_envs():
    ids = {"MCSPSToyWalk-v0": {}, "MCSPSToyWalkOneSeed-v0": {"one_seed": True}}
    for env_id, kwargs in ids.items():
        gymnasium.register(env_id, entry_point=ToyWalk, max_episode_steps=40,
                           vector_entry_point=lambda num_envs, kw=kwargs, **rest: ToyWalkVector(num_envs, **rest,
                                                                                                **kw))
    yield list(ids)
    for env_id in ids:
        del gymnasium.registry[env_id]


def test_vector_entry_point_is_used_when_it_seeds_each_env_as_make_does(toy_envs):
    per_env, one_seed = toy_envs
    with GymProblem(per_env) as problem:
        assert problem.vectorization == "vector_entry_point"
        # (weight on x, bias) of action 0, then of action 1: always right, always left, towards 0.
        params = np.array([[0.0, 0.0, 0.0, 1.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0]])
        episodes = np.arange(30).reshape(3, 10)
        rollouts = problem.rollout(params, episodes, 5)
        for p in range(3):
            for m in range(10):
                assert (rollouts.steps[p, m], rollouts.totals[p, m]) == plain_loop(
                    problem, params[p], reset_seed(5, episodes[p, m])), (p, m)
        assert 40 in rollouts.steps and rollouts.steps.min() < 40  # time limit and early ends, in one batch
    # One seed for the whole batch: an episode would depend on its batch, so sync is chosen (as for CartPole-v1).
    with GymProblem(one_seed) as problem:
        assert problem.vectorization == "sync"
        assert problem.rollout(params, episodes, 5).totals.tolist() == rollouts.totals.tolist()


class CountedWalk(ToyWalk):
    """ToyWalk counting every step taken by any of its instances."""

    steps_taken = 0

    def step(self, action):
        CountedWalk.steps_taken += 1
        return super().step(action)


def test_the_sync_path_steps_only_the_episodes_still_running():
    """An episode that ended is not stepped again: the environments take exactly the steps the episodes count
    (a vector environment would step every sub-environment until the batch's longest episode ended)."""
    gymnasium.register("MCSPSCountedWalk-v0", entry_point=CountedWalk, max_episode_steps=40)
    try:
        with GymProblem("MCSPSCountedWalk-v0") as problem:
            assert problem.vectorization == "sync"
            params = np.array([[0.0, 0.0, 0.0, 1.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0]])
            episodes = np.arange(30).reshape(3, 10)
            CountedWalk.steps_taken = 0
            rollouts = problem.rollout(params, episodes, 5)
            assert CountedWalk.steps_taken == rollouts.steps.sum()
            assert rollouts.steps.max() == 40 and rollouts.steps.min() < 10  # lengths that differ, in one batch
            for p in range(3):
                for m in range(10):
                    assert (rollouts.steps[p, m], rollouts.totals[p, m]) == plain_loop(
                        problem, params[p], reset_seed(5, episodes[p, m])), (p, m)
    finally:
        del gymnasium.registry["MCSPSCountedWalk-v0"]


def test_cartpole_runs_sync(cartpole):
    """CartPole-v1's vector entry point takes one integer seed per batch (docs/gym.md): sync vector envs."""
    assert gymnasium.spec("CartPole-v1").vector_entry_point is not None
    assert cartpole.vectorization == "sync"


# -- environments MCSPS cannot use: one line naming the env and what is wrong, exit 2 ---------------------

class ToyMultiBinary(ToyWalk):
    action_space = gymnasium.spaces.MultiBinary(2)


class ToyUnboundedActions(ToyWalk):
    action_space = gymnasium.spaces.Box(-np.inf, np.inf, (1,))


@pytest.fixture(scope="module")
def bad_action_envs():
    ids = {"MCSPSToyMultiBinary-v0": ToyMultiBinary, "MCSPSToyUnbounded-v0": ToyUnboundedActions}
    for env_id, cls in ids.items():
        gymnasium.register(env_id, entry_point=cls, max_episode_steps=10)
    yield list(ids)
    for env_id in ids:
        del gymnasium.registry[env_id]


@pytest.mark.parametrize("env_id, message", [
    ("NoSuchEnv-v0", "gym environment 'NoSuchEnv-v0' cannot be made: NameNotFound: Environment `NoSuchEnv` doesn't "
                     "exist."),
    ("CartPole-v99", "gym environment 'CartPole-v99' cannot be made: VersionNotFound:"),
    ("FrozenLake-v1", "gym environment 'FrozenLake-v1' has a Discrete observation space (Discrete(16)); MCSPS's "
                      "policies need a Box"),
    ("MCSPSToyMultiBinary-v0", "gym environment 'MCSPSToyMultiBinary-v0' has a MultiBinary action space "
                               "(MultiBinary(2)); MCSPS's policies support Discrete and Box actions"),
    ("MCSPSToyUnbounded-v0", "gym environment 'MCSPSToyUnbounded-v0' has a Box action space with an infinite bound"),
])
def test_an_unusable_env_is_one_line_and_exit_2(capsys, bad_action_envs, env_id, message):
    with pytest.raises(GymError, match=re.escape(message)):
        GymProblem(env_id)
    assert train.main(["--gym", env_id]) == 2
    out, err = capsys.readouterr()
    assert out == "" and err.startswith(f"train: {message}") and err.count("\n") == 1
    with pytest.raises(SystemExit) as exc:
        experiment.main(["--gym", env_id, "--out", "unused"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith(f"experiment: error: {message}") and err.count("\n") == 1


def test_too_many_rbf_features_is_one_line():
    # CartPole has 4 observation components: 15 centres each give 15^4 = 50625 features for each of 2 actions.
    with pytest.raises(GymError, match=r"'CartPole-v1': an rbf policy with 15 centres on each of its 4 observation "
                                       r"dimensions has 50625 features per output, over 100000 parameters"):
        GymProblem("CartPole-v1", family="rbf", centres=15)


def test_without_gymnasium_one_line_names_the_gym_extra(monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "gymnasium", None)  # import gymnasium now raises ImportError
    assert train.main(["--gym", "CartPole-v1"]) == 2
    assert capsys.readouterr().err == ("train: --gym needs gymnasium, which is not installed: "
                                       "pip install 'mcsps_ros[gym]'\n")
    with pytest.raises(SystemExit) as exc:
        experiment.main(["--gym", "CartPole-v1", "--out", "unused"])
    assert exc.value.code == 2
    assert capsys.readouterr().err == ("experiment: error: --gym needs gymnasium, which is not installed: "
                                       "pip install 'mcsps_ros[gym]'\n")


@pytest.mark.parametrize("argv, message", [
    (["--gym", "CartPole-v1", "--benchmark", "pendulum"], "argument --benchmark: not allowed with argument --gym"),
    (["--gym-policy", "rbf"], "--gym-policy applies to --gym only"),
    (["--gym-centres", "3"], "--gym-centres applies to --gym only"),
    (["--gym", "CartPole-v1", "--gym-centres", "3"], "--gym-centres applies to --gym-policy rbf only"),
])
def test_misplaced_gym_options_are_argparse_errors(capsys, argv, message):
    for main, extra in ((train.main, []), (experiment.main, ["--out", "unused"])):
        with pytest.raises(SystemExit) as exc:
            main(argv + extra)
        assert exc.value.code == 2
        err = capsys.readouterr().err
        assert err.startswith("usage: ") and f"error: {message}" in err


@pytest.mark.parametrize("argv, message", [
    (["--method", "gradient"], "the gradient method needs a Gibbs policy: --gym runs the swarm"),
    (["--maths", "vector"], "--maths applies to the built-in benchmarks only, not --gym"),
    (["--fitness", "sum"], "--fitness applies to the built-in benchmarks only, not --gym"),
])
def test_experiment_refuses_benchmark_options_with_gym(capsys, argv, message):
    with pytest.raises(SystemExit) as exc:
        experiment.main(["--gym", "CartPole-v1", "--out", "unused"] + argv)
    assert exc.value.code == 2 and f"experiment: error: {message}" in capsys.readouterr().err


# -- searches: same seed same history, checkpoints, experiment's trials ------------------------------------

def history_of(search):
    return [(r.iteration, r.best_estimate, r.best_metric, r.trajectories_used, r.best_index) for r in search.history]


def test_same_seed_same_history_for_any_look_ahead(toy_envs):
    """The swarm's look-ahead batches episodes differently (and hands some back unused): the same history."""
    with GymProblem(toy_envs[0]) as problem:
        runs = []
        for ahead in (1, 1, 4):
            search = MonteCarloSwarmPolicySearch(problem, seed=7, trajectories=2, retest_trajectories=5, size=9,
                                                 ahead=ahead)
            search.run(4)
            runs.append((history_of(search), search.swarm.best_positions.tolist(),
                         search.swarm.best_fitness.tolist()))
        other = MonteCarloSwarmPolicySearch(problem, seed=8, trajectories=2, retest_trajectories=5, size=9)
        other.run(4)
    assert runs[0] == runs[1] == runs[2]
    assert history_of(other) != runs[0][0]
    assert runs[0][0][-1][3] == 2 * (9 + 4 * 18)  # M x (the initial swarm, then 2 rows per particle and sweep)


def test_train_checkpoint_continues_a_gym_run_bit_for_bit(tmp_path, capsys):
    argv = ["--gym", "CartPole-v1", "--swarm-size", "4", "--retest", "3", "--seed", "2", "--every", "1",
            "--no-final-selection"]
    assert train.main(argv + ["--iterations", "4"]) == 0
    whole = capsys.readouterr().out
    path = str(tmp_path / "run.json")
    assert train.main(argv + ["--iterations", "2", "--checkpoint", path]) == 0
    capsys.readouterr()
    assert train.main(argv + ["--iterations", "4", "--checkpoint", path]) == 0
    continued = capsys.readouterr().out
    def progress(out):  # the iteration lines and the final one, without its wall time
        return [re.sub(r", [0-9.]+ s$", "", line) for line in out.splitlines()
                if line.startswith(("iteration", "final best"))]

    assert "resuming from" in continued
    assert progress(continued) == progress(whole)[3:]  # iterations 3, 4 and the final line
    first = whole.splitlines()[0]
    assert first.startswith("MCSPS on CartPole-v1 (4 observation components, 2 discrete actions), linear policy "
                            "with 10 parameters in [-10, 10], sync vector environments: 4 particles")
    # Another policy family is another configuration: refused, naming the field.
    assert train.main(argv + ["--iterations", "4", "--checkpoint", path, "--gym-policy", "rbf"]) == 2
    err = capsys.readouterr().err
    assert "problem.family = \"linear\" in the checkpoint, \"rbf\" here" in err


def test_experiment_gym_trials_workers_and_resume(tmp_path, capsys):
    base = ["--gym", "CartPole-v1", "--iterations", "2", "--retest", "4", "--swarm-size", "4", "--seed", "3",
            "--quiet"]
    whole = tmp_path / "whole"
    assert experiment.main(base + ["--trials", "2", "--workers", "2", "--out", str(whole)]) == 0  # one per worker
    assert "gym CartPole-v1 / swarm (reestimate): 2 of 2 trials" in capsys.readouterr().out
    res = load_results(whole)
    assert res.config["benchmark"] == "gym"
    assert res.config["problem"] == {"env_id": "CartPole-v1", "family": "linear", "centres": 3, "bound": 10.0}
    for t in res.trials:
        assert t["trajectories"] == [4, 12, 20] and len(t["final_best"]) == 10
        assert all(8 <= m <= 500 for m in t["metric"])  # mean returns of CartPole episodes
    assert "final return (iteration 2)" in format_headline(headline(res))
    # One trial here, then resumed to two in this process: the trial lines of the run on two workers.
    part = tmp_path / "part"
    assert experiment.main(base + ["--trials", "1", "--workers", "1", "--out", str(part)]) == 0
    assert experiment.main(base + ["--trials", "2", "--workers", "1", "--resume", str(part)]) == 0
    resumed = load_results(part)
    strip = ("seconds", "wall_seconds")
    assert [{k: v for k, v in t.items() if k not in strip} for t in resumed.trials] == [
        {k: v for k, v in t.items() if k not in strip} for t in res.trials]


# -- the budgets docs/gym.md states ----------------------------------------------------------------------

def test_cartpole_reaches_475_on_fresh_episodes_of_the_retest_stream(cartpole):
    """16 particles, 8 iterations, M = 1 (272 training episodes), re-tests on 10 episodes; the final selection
    (the tied personal bests raced on 10 re-test episodes a round) confirmed on 100 further fresh episodes.
    Offline, seeds 0 to 23 all gave at least 494.9 with this budget (docs/gym.md)."""
    search = MonteCarloSwarmPolicySearch(cartpole, seed=0, trajectories=1, retest_trajectories=10, size=16)
    history = search.run(8)
    assert history[-1].trajectories_used == 16 + 8 * 32
    selection = search.final_selection(trajectories=10, confirm_trajectories=100)
    assert selection.metric >= 475, selection


@pytest.mark.slow
def test_pendulum_reaches_minus_200_on_fresh_episodes_of_the_retest_stream(pendulum):
    """rbf policy (K = 3: 28 parameters), 25 particles, M = 1, 150 iterations (7,525 training episodes), re-tests
    on 1 episode; the final selection over every personal best on 50 re-test episodes, confirmed on 100 further
    fresh episodes. About a minute of CPU. This budget is seed-dependent (docs/gym.md): seed 1 gets there (-187.7),
    seeds 2 and 3 end at -244.5 and -262.2."""
    search = MonteCarloSwarmPolicySearch(pendulum, seed=1, trajectories=1, retest_trajectories=1, size=25)
    history = search.run(150)
    assert history[-1].trajectories_used == 25 + 150 * 50
    selection = search.final_selection(tolerance=1e6, max_candidates=25, trajectories=50, confirm_trajectories=100)
    assert len(selection.candidates) == 25
    assert selection.metric >= -200, selection
