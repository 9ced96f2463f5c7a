"""The search loop: the issue's acceptance run, reproducibility, re-test bookkeeping, bad input (the CLI: test_train.py)."""

import numpy as np
import pytest

from mcsps_ros.core.problems import make_problem
from mcsps_ros.core.search import MonteCarloEvaluator, MonteCarloSwarmPolicySearch


def test_seeded_pendulum_run_balances_for_3000_steps():
    search = MonteCarloSwarmPolicySearch(make_problem("pendulum"), seed=0, trajectories=1,
                                         retest_trajectories=500)
    history = search.run(200)
    assert [r.iteration for r in history] == list(range(201))
    assert history[-1].trajectories_used == 25 + 200 * 2 * 25
    assert history[-1].best_metric >= 2990
    # The re-test is reporting only: a fresh check of the final best on its own 500 trajectories.
    position, _ = search.best()
    fresh = MonteCarloEvaluator(search.problem, 500, key=987654321)
    assert search.problem.metric(fresh.rollouts(position))[0] >= 2950


def test_same_seed_same_history():
    def run(seed):
        s = MonteCarloSwarmPolicySearch(make_problem("mountain_car"), seed=seed, trajectories=2,
                                        retest_trajectories=10)
        s.run(3)
        return s

    a, b, c = run(4), run(4), run(5)
    assert [r.as_dict() | {"seconds": 0} for r in a.history] == [r.as_dict() | {"seconds": 0} for r in b.history]
    np.testing.assert_array_equal(a.swarm.best_positions, b.swarm.best_positions)
    assert not np.array_equal(a.swarm.best_positions, c.swarm.best_positions)


def test_a_seed_sequence_child_is_a_seed():
    children = np.random.SeedSequence(2009).spawn(2)
    runs = [MonteCarloSwarmPolicySearch(make_problem("pendulum"), seed=c, retest_trajectories=5) for c in children]
    again = MonteCarloSwarmPolicySearch(make_problem("pendulum"), seed=np.random.SeedSequence(2009).spawn(2)[1],
                                        retest_trajectories=5)
    np.testing.assert_array_equal(runs[1].swarm.positions, again.swarm.positions)
    assert not np.array_equal(runs[0].swarm.positions, runs[1].swarm.positions)


def test_retest_is_reused_while_the_best_is_unchanged():
    s = MonteCarloSwarmPolicySearch(make_problem("pendulum"), seed=1, retest_trajectories=7)
    s.step()
    used = s.retester.trajectories_used
    position, _ = s.best()
    assert s.retest(position) == s.history[0].best_metric
    assert s.retester.trajectories_used == used
    s.retest(position + 1.0)
    assert s.retester.trajectories_used == used + 7


def test_callback_can_stop_the_run():
    s = MonteCarloSwarmPolicySearch(make_problem("pendulum"), seed=2, retest_trajectories=5)
    history = s.run(50, callback=lambda r: r.iteration < 3)
    assert len(history) == 4


def test_options_reach_the_swarm():
    s = MonteCarloSwarmPolicySearch(make_problem("pendulum"), seed=3, size=9, topology="ring",
                                    update="synchronous", personal_best="keep")
    assert (s.swarm.size, s.swarm.topology.name, s.swarm.update, s.swarm.personal_best) == (
        9, "ring", "synchronous", "keep")


@pytest.mark.parametrize("kwargs, message", [
    ({"trajectories": 0}, r"trajectories per estimate \(M\) must be an integer >= 1"),
    ({"trajectories": 1.5}, "must be an integer"),
    ({"retest_trajectories": 0}, "retest trajectories must be"),
    ({"size": 0}, "swarm size must be >= 1"),
])
def test_bad_search_settings(kwargs, message):
    with pytest.raises(ValueError, match=message):
        MonteCarloSwarmPolicySearch(make_problem("pendulum"), **kwargs)
