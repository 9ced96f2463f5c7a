"""The final selection: the best of the tied personal bests, on fresh re-test episodes."""

import dataclasses

import numpy as np
import pytest

from mcsps_ros import train
from mcsps_ros.core.problems import make_problem
from mcsps_ros.core.search import SELECTION_CANDIDATES, MonteCarloSwarmPolicySearch
from mcsps_ros.reproduction import experiment
from mcsps_ros.reproduction.results import headline, load_results


def tied_search(balancing_policy, retest=40):
    """An initialised pendulum search whose personal bests are rigged: several ties, one of them good.

    Particles 0, 2 and 5 store the perfect estimate 0 (a tie), particle 7 is "close" (-4e-4: one fall at
    step 2500), particle 9 is perfect in truth but stores -0.01 (a fall at step 100, outside the tolerance);
    all others store -1. Only particle 5 holds a balancing policy among the candidates; the others hold
    the zero policy (uniformly random actions: a fall within about ten steps).
    """
    search = MonteCarloSwarmPolicySearch(make_problem("pendulum"), seed=11, retest_trajectories=retest)
    search.step()
    swarm = search.swarm
    swarm.best_positions[:] = 0.0
    swarm.best_fitness[:] = -1.0
    swarm.best_fitness[[0, 2, 5]] = 0.0
    swarm.best_fitness[7] = -4e-4
    swarm.best_fitness[9] = -0.01
    swarm.best_positions[5] = balancing_policy
    swarm.best_positions[9] = balancing_policy
    return search


def eager_race(problem, best_positions, candidates, key, first_episode, per, rounds):
    """The race as the rule says, every candidate left running every round (the reference of ``_Race``).

    Returns (winner's index in candidates, rounds run, its fitness sum, its metric sum, trajectories run).
    """
    fitness_sum = np.zeros(len(candidates))
    metric_sum = np.zeros(len(candidates))
    alive = np.arange(len(candidates))
    done, used = 0, 0
    while True:
        episodes = np.arange(first_episode + done * per, first_episode + (done + 1) * per)[None, :]
        rollouts = problem.rollout(best_positions[[candidates[k] for k in alive]],
                                   np.repeat(episodes, alive.size, axis=0), key)
        fitness_sum[alive] += problem.fitness(rollouts) * per
        metric_sum[alive] += problem.metric(rollouts) * per
        used += alive.size * per
        done += 1
        mean = fitness_sum[alive] / (done * per)
        alive = alive[mean == mean.max()]
        if alive.size == 1 or done == rounds:
            break
    pick = int(alive[0])
    return pick, done, fitness_sum[pick], metric_sum[pick], used


def test_candidates_are_the_ties_and_the_close_ones_best_estimate_first(balancing_policy):
    search = tied_search(balancing_policy)
    assert search.problem.selection_tolerance == 1e-3
    assert search.selection_candidates() == [0, 2, 5, 7]
    assert search.selection_candidates(tolerance=0.0) == [0, 2, 5]
    assert search.selection_candidates(tolerance=0.02) == [0, 2, 5, 7, 9]
    assert search.selection_candidates(max_candidates=2) == [0, 2]
    # The paper's pick is the first tie (lowest index), a bad policy here.
    assert search.swarm.best()[0] == 0


def test_selection_picks_the_best_of_the_tied_candidates(balancing_policy):
    search = tied_search(balancing_policy)
    sel = search.final_selection()
    assert sel.candidates == [0, 2, 5, 7]
    assert sel.index == 5
    np.testing.assert_array_equal(sel.position, balancing_policy)
    assert sel.estimate == 0.0
    assert sel.fitness == max(sel.candidate_fitness)
    assert sel.selection_metric > 2900 and sel.metric > 2900
    # The zero policy falls fast: the candidates it holds score far worse on the same episodes.
    assert max(sel.candidate_fitness[k] for k in (0, 1, 3)) < -0.01
    assert search.selection is sel


def test_tied_candidates_race_for_all_rounds_and_the_first_wins(balancing_policy):
    search = tied_search(balancing_policy, retest=10)
    search.swarm.best_positions[[0, 2]] = balancing_policy  # three identical candidates: a tie every round
    first = search.retester.next_episode
    sel = search.final_selection(rounds=3, confirm_trajectories=7)
    assert sel.rounds == 3 and sel.index == 0
    # Round 1: 4 candidates; the zero policy (particle 7) drops out. Rounds 2 and 3 are decided by the 3
    # tied ones; all balance, so round 2 runs the leader and one runner-up (two left: the race goes on),
    # the last round the leader alone.
    assert sel.trajectories_used == 4 * 10 + 2 * 10 + 10 + 7
    assert eager_race(search.problem, search.swarm.best_positions, sel.candidates, search.retester.key,
                      first, 10, 3)[4] == 4 * 10 + 2 * 3 * 10
    one = tied_search(balancing_policy, retest=10).final_selection(rounds=3)
    assert one.rounds == 1  # a single best after the first round ends the race


@pytest.fixture(scope="module")
def mixed_policies(balancing_policy):
    """Pendulum policies from bad to perfect (personal bests of short searches, and a balancing one), and
    whether each balanced all of 50 episodes."""
    problem = make_problem("pendulum", maths="vector")
    pool = [balancing_policy]
    for seed, iterations, best in ((2, 6, 2), (3, 10, 1), (4, 20, 4)):
        s = MonteCarloSwarmPolicySearch(problem, seed=seed, retest_trajectories=5)
        s.run(iterations)
        pool.extend(s.swarm.best_positions[np.argsort(-s.swarm.best_fitness)[:best]])
    pool = np.array(pool)
    balanced = problem.rollout(pool, np.repeat(np.arange(50)[None, :], len(pool), axis=0), 99).steps == 3000
    return pool, balanced.all(axis=1)


def test_race_runs_fewer_episodes_to_the_outcome_of_running_them_all(mixed_policies):
    # Eight candidates that all store the perfect 0, drawn from policies that balance always, often or
    # never; few episodes a round and many rounds, so leaders fall in later rounds, the runners-up behind
    # them catch up on the rounds they skipped, and some races end with nobody balancing every episode.
    pool, perfect = mixed_policies
    assert 0 < perfect.sum() < len(pool)
    rng = np.random.default_rng(5)
    seen = {"leader fell": 0, "nobody left at 0": 0, "fewer run": 0}
    for case in range(32):
        search = MonteCarloSwarmPolicySearch(make_problem("pendulum", maths="vector"), seed=case,
                                             retest_trajectories=2)
        search.step()
        swarm = search.swarm
        swarm.best_fitness[:] = -1.0
        swarm.best_fitness[:8] = 0.0
        # Every other case without the perfect ones, so that leaders fall.
        choices = np.flatnonzero(~perfect) if case % 2 else np.arange(len(pool))
        swarm.best_positions[:8] = pool[rng.choice(choices, 8)]
        first = search.retester.next_episode
        sel = search.final_selection(rounds=8, confirm_trajectories=5)
        assert sel.candidates == list(range(8))
        pick, rounds, fitness, metric, used = eager_race(search.problem, swarm.best_positions, sel.candidates,
                                                         search.retester.key, first, 2, 8)
        n = rounds * 2
        assert (sel.index, sel.rounds, sel.fitness, sel.selection_metric) == (sel.candidates[pick], rounds,
                                                                              fitness / n, metric / n)
        assert sel.trajectories_used - 5 <= used
        # The confirmation follows the rounds' episodes, as when every candidate runs every round.
        assert search.retester.next_episode == first + 2 * rounds + 5
        seen["leader fell"] += sel.index != sel.candidates[int(np.argmax(sel.candidate_fitness))]
        seen["nobody left at 0"] += max(sel.candidate_fitness) == 0 > sel.fitness
        seen["fewer run"] += sel.trajectories_used - 5 < used
    assert min(seen.values()) >= 2, seen


def test_selection_uses_the_same_fresh_episodes_for_every_candidate(balancing_policy):
    search = tied_search(balancing_policy, retest=10)
    first = search.retester.next_episode
    sel = search.final_selection()
    problem = search.problem
    episodes = np.arange(first, first + 10)[None, :]
    for k, fit in zip(sel.candidates, sel.candidate_fitness):
        r = problem.rollout(search.swarm.best_positions[k], episodes, search.retester.key)
        assert problem.fitness(r)[0] == fit
    confirm = problem.rollout(sel.position, np.arange(first + 10, first + 20)[None, :], search.retester.key)
    assert problem.metric(confirm)[0] == sel.metric


def test_selection_is_counted_apart_and_leaves_the_search_alone(balancing_policy):
    search = tied_search(balancing_policy, retest=40)
    training, retests = search.evaluator.trajectories_used, search.retester.trajectories_used
    history = [r.as_dict() for r in search.history]
    fitness, positions = search.swarm.best_fitness.copy(), search.swarm.best_positions.copy()
    sel = search.final_selection(trajectories=30, confirm_trajectories=20)
    assert sel.trajectories_used == 4 * 30 + 20 == search.selection_trajectories_used
    assert (search.evaluator.trajectories_used, search.retester.trajectories_used) == (training, retests)
    assert [r.as_dict() for r in search.history] == history
    np.testing.assert_array_equal(search.swarm.best_fitness, fitness)
    np.testing.assert_array_equal(search.swarm.best_positions, positions)
    # A second selection draws further fresh episodes and counts them too.
    search.final_selection(trajectories=30, confirm_trajectories=20)
    assert search.selection_trajectories_used == 2 * 140


def test_same_seed_same_choice():
    def selected(seed):
        s = MonteCarloSwarmPolicySearch(make_problem("pendulum"), seed=seed, retest_trajectories=30)
        s.run(15)
        return s.final_selection()

    a, b, c = selected(6), selected(6), selected(7)
    assert a.as_dict() == b.as_dict()
    assert a.candidate_fitness != c.candidate_fitness


def test_deterministic_problem_needs_one_trajectory_per_candidate():
    s = MonteCarloSwarmPolicySearch(make_problem("acrobot"), seed=0, retest_trajectories=1)
    s.run(2)
    sel = s.final_selection(trajectories=50, confirm_trajectories=50)
    assert sel.trajectories_used == len(sel.candidates) + 1
    # Ties only (tolerance 0), and an exact estimate: the re-test equals what is stored.
    assert all(s.swarm.best_fitness[k] == s.swarm.best_fitness.max() for k in sel.candidates)
    assert sel.metric == sel.fitness == sel.estimate
    assert len(sel.candidates) <= SELECTION_CANDIDATES


def test_bad_selection_settings():
    s = MonteCarloSwarmPolicySearch(make_problem("pendulum"), seed=0, retest_trajectories=5)
    with pytest.raises(RuntimeError, match="run the search first"):
        s.final_selection()
    s.step()
    with pytest.raises(ValueError, match="tolerance must be"):
        s.final_selection(tolerance=-1.0)
    with pytest.raises(ValueError, match="selection candidates must be"):
        s.final_selection(max_candidates=0)
    with pytest.raises(ValueError, match="selection trajectories must be"):
        s.final_selection(trajectories=0)
    with pytest.raises(ValueError, match="selection rounds must be"):
        s.final_selection(rounds=0)


def test_train_without_selection_reproduces_the_old_history(capsys):
    # Seed 0, the paper's protocol: the final re-test of the paper's pick as measured before the
    # selection existed (2993.478 balancing steps).
    assert train.main(["--no-final-selection", "--every", "50"]) == 0
    without = capsys.readouterr().out
    assert "final best: balancing_steps 2993.5" in without and "final selection" not in without
    assert train.main(["--every", "50"]) == 0
    with_selection = capsys.readouterr().out
    # The selection runs after the search: every progress line is the same.
    lines = [line for line in without.splitlines() if line.startswith("iteration")]
    assert len(lines) == 5 and lines == [line for line in with_selection.splitlines() if line.startswith("iteration")]
    assert "final selection: particle" in with_selection and "balancing_steps 3000.0" in with_selection


def test_experiment_records_the_selection_without_changing_the_history(tmp_path, capsys):
    common = ["--benchmark", "pendulum", "--trials", "2", "--iterations", "8", "--retest", "20", "--seed", "3",
              "--workers", "1", "--quiet"]
    assert experiment.main(common + ["--out", str(tmp_path / "plain")]) == 0
    assert experiment.main(common + ["--final-selection", "--out", str(tmp_path / "sel")]) == 0
    assert "final selection: mean" in capsys.readouterr().out
    plain, sel = load_results(tmp_path / "plain"), load_results(tmp_path / "sel")
    assert plain.config["final_selection"] is False and sel.config["final_selection"] is True
    for a, b in zip(plain.trials, sel.trials):
        for name in ("metric", "estimate", "trajectories", "final_best"):
            assert a[name] == b[name]
        assert "final_selection" not in a
        chosen = b["final_selection"]
        assert chosen["trajectories_used"] == 20 * len(chosen["candidates"]) + 20
        assert len(chosen["position"]) == 30
    h = headline(sel)
    assert 0 <= h["share_selected_at_2990"] <= 1 and "selected_metric_mean" not in headline(plain)


def test_older_results_files_still_load(tmp_path):
    # A file written before the option existed: no config key, no per-trial field.
    assert experiment.main(["--trials", "1", "--iterations", "1", "--retest", "5", "--workers", "1", "--quiet",
                            "--out", str(tmp_path)]) == 0
    path = tmp_path / "results.jsonl"
    import json

    lines = [json.loads(line) for line in path.read_text().splitlines()]
    del lines[0]["config"]["final_selection"]
    path.write_text("\n".join(json.dumps(obj) for obj in lines) + "\n")
    res = load_results(path)
    h = headline(res)
    assert h["trials"] == 1 and "selected_metric_mean" not in h


def test_experiment_refuses_selection_for_the_gradient():
    args = experiment.build_parser().parse_args(["--method", "gradient", "--final-selection", "--out", "x"])
    with pytest.raises(ValueError, match="--final-selection applies to the swarm"):
        experiment.make_config(args)


def choice_text(sel):
    """The log lines' words for the winner and the number of tied personal bests that raced."""
    if len(sel.candidates) == 1:
        return f"particle {sel.index}, the only candidate"
    return f"particle {sel.index} of {len(sel.candidates)} candidates"


def test_the_choice_is_said_in_words_that_fit_the_count(balancing_policy):
    search = tied_search(balancing_policy)
    sel = search.final_selection()
    assert len(sel.candidates) > 1 and sel.choice() == f"particle {sel.index} of {len(sel.candidates)} candidates"
    alone = dataclasses.replace(sel, candidates=[sel.index], candidate_fitness=sel.candidate_fitness[:1])
    assert alone.choice() == f"particle {sel.index}, the only candidate"


def test_optimizer_node_logs_and_records_the_selected_policy(tmp_path):
    from ros_helpers import run_node_cmd, unique_namespace

    from mcsps_ros.recording.bag import read_recording

    bag = tmp_path / "sel.mcap"
    tiny = ["-p", "seed:=3", "-p", "iterations:=3", "-p", "swarm.size:=4", "-p", "retest_trajectories:=5",
            "-p", f"bag_path:={bag}"]
    res = run_node_cmd("optimizer", "-r", f"__ns:={unique_namespace()}", *tiny, timeout=90)
    assert res.returncode == 0, res.stderr
    search = MonteCarloSwarmPolicySearch(make_problem("pendulum"), seed=3, retest_trajectories=5, size=4)
    search.run(3)
    sel = search.final_selection()
    assert (f"final best: balancing_steps {sel.metric:.1f} (mean over 5 fresh trajectories)" in res.stderr
            and f"final selection: {choice_text(sel)}, {sel.trajectories_used} selection trajectories"
            in res.stderr), res.stderr
    rec = read_recording(bag)
    np.testing.assert_array_equal(rec.policies[0], sel.position)
    assert rec.metadata["best_metric"] == sel.metric
    off = run_node_cmd("optimizer", "-r", f"__ns:={unique_namespace()}", *tiny[:-2], "-p", "bag_path:=none",
                       "-p", "final_selection:=false", timeout=90)
    assert off.returncode == 0 and "final selection" not in off.stderr, off.stderr


def test_report_summary_shows_the_selection_as_an_extra_row(tmp_path):
    from mcsps_ros.reproduction import report

    common = ["--benchmark", "pendulum", "--trials", "2", "--iterations", "3", "--retest", "10", "--workers", "1",
              "--quiet"]
    assert experiment.main(common + ["--final-selection", "--out", str(tmp_path / "sel")]) == 0
    assert experiment.main(common + ["--personal-best", "keep", "--out", str(tmp_path / "keep")]) == 0
    written = report.draw([tmp_path / "sel", tmp_path / "keep"], tmp_path / "fig", grid_trajectories=1)
    summary = open(written[-1]).read()
    assert "| reestimate, final selection | 2 |" in summary
    assert "paper's pick vs final selection" in summary
