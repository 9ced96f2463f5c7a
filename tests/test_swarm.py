"""The swarm: topologies, the constricted move, confinement, asynchronous sweeps, re-estimation costs."""

import numpy as np
import pytest

from mcsps_ros.core.problems import make_problem
from mcsps_ros.core.search import MonteCarloEvaluator
from mcsps_ros.core.swarm import (ACCELERATION, INERTIA, GlobalBestTopology, ParticleSwarm, RingTopology,
                                  VonNeumannTopology, _move_row, constricted_move)

# Informants of each particle of the 5 x 5 torus, k = 5 r + c: itself, north, south, west, east.
VON_NEUMANN_5X5 = {
    0: {0, 20, 5, 4, 1}, 1: {1, 21, 6, 0, 2}, 2: {2, 22, 7, 1, 3}, 3: {3, 23, 8, 2, 4}, 4: {4, 24, 9, 3, 0},
    5: {5, 0, 10, 9, 6}, 6: {6, 1, 11, 5, 7}, 7: {7, 2, 12, 6, 8}, 8: {8, 3, 13, 7, 9}, 9: {9, 4, 14, 8, 5},
    10: {10, 5, 15, 14, 11}, 11: {11, 6, 16, 10, 12}, 12: {12, 7, 17, 11, 13}, 13: {13, 8, 18, 12, 14},
    14: {14, 9, 19, 13, 10}, 15: {15, 10, 20, 19, 16}, 16: {16, 11, 21, 15, 17}, 17: {17, 12, 22, 16, 18},
    18: {18, 13, 23, 17, 19}, 19: {19, 14, 24, 18, 15}, 20: {20, 15, 0, 24, 21}, 21: {21, 16, 1, 20, 22},
    22: {22, 17, 2, 21, 23}, 23: {23, 18, 3, 22, 24}, 24: {24, 19, 4, 23, 20},
}


def initialise(swarm, fitness):
    swarm.ask()
    swarm.tell(fitness)


def test_von_neumann_neighbourhoods_of_all_25():
    topo = VonNeumannTopology()
    assert topo.size == 25
    for k, expected in VON_NEUMANN_5X5.items():
        assert set(topo.informants[k].tolist()) == expected
    # Symmetric: j informs k iff k informs j.
    for k in range(25):
        for j in topo.informants[k]:
            assert k in topo.informants[j]


def test_other_topologies():
    assert [set(s.tolist()) for s in RingTopology(5).informants] == [
        {4, 0, 1}, {0, 1, 2}, {1, 2, 3}, {2, 3, 4}, {3, 4, 0}]
    assert all(set(s.tolist()) == set(range(6)) for s in GlobalBestTopology(6).informants)
    assert (VonNeumannTopology.for_size(12).rows, VonNeumannTopology.for_size(12).cols) == (3, 4)


def test_one_update_by_hand():
    # v = w v + c1 r1 (b - x) + c2 r2 (l - x), x += v, with w = 0.729844, c = 1.496180.
    x, v = np.array([1.0, -2.0]), np.array([0.5, 0.0])
    b, l = np.array([2.0, -2.0]), np.array([3.0, 0.0])
    r1, r2 = np.array([0.5, 0.9]), np.array([0.25, 0.1])
    new_x, new_v = constricted_move(x, v, b, l, r1, r2, -10.0, 10.0)
    v0 = 0.729844 * 0.5 + 1.496180 * 0.5 * 1.0 + 1.496180 * 0.25 * 2.0   # 1.861102
    v1 = 0.0 + 0.0 + 1.496180 * 0.1 * 2.0                                 # 0.299236
    np.testing.assert_allclose(new_v, [v0, v1], rtol=1e-15)
    np.testing.assert_allclose(new_x, [1.0 + v0, -2.0 + v1], rtol=1e-15)
    assert (INERTIA, ACCELERATION) == (0.729844, 1.496180)


def test_confinement_clamps_and_stops_each_component():
    x, v = np.array([9.0, -9.0, 0.0]), np.array([5.0, -5.0, 1.0])
    new_x, new_v = constricted_move(x, v, x, x, np.zeros(3), np.zeros(3), -10.0, 10.0)
    # w v: 3.649 would carry 9 to 12.6 and -9 to -12.6: both clamped with zero velocity.
    np.testing.assert_array_equal(new_x, [10.0, -10.0, INERTIA])
    np.testing.assert_array_equal(new_v, [0.0, 0.0, INERTIA])


def test_compiled_row_move_is_constricted_move_bit_for_bit():
    # The swarm moves a particle in place with _move_row; equation (5) and confinement as constricted_move
    # computes them, every bit, bounds hit included (positions near the box, large velocities).
    rng = np.random.default_rng(8)
    lower, upper = np.full(40, -3.0), np.full(40, 3.0)
    lower[:5] = -1.0
    for _ in range(50):
        x = rng.uniform(-3, 3, (4, 40))
        v = rng.normal(0, 2, (4, 40))
        b = rng.uniform(-3, 3, (4, 40))
        r1, r2 = rng.random(40), rng.random(40)
        i, l = rng.integers(4), rng.integers(4)
        expected_x, expected_v = constricted_move(x[i], v[i], b[i], b[l], r1, r2, lower, upper)
        _move_row(x, v, b, i, l, r1, r2, lower, upper, INERTIA, ACCELERATION, ACCELERATION)
        np.testing.assert_array_equal(x[i], expected_x)
        np.testing.assert_array_equal(v[i], expected_v)
    assert np.any(expected_v == 0.0) and np.any(np.abs(expected_x) == 3.0)  # the bounds were reached


def test_local_best_is_the_first_maximum_among_informants():
    swarm = ParticleSwarm(2, (-10, 10), seed=3, noisy=False)
    initialise(swarm, np.zeros(25))
    swarm.best_fitness[[1, 5, 6, 20]] = [2.0, 2.0, 3.0, -np.inf]
    # Particle 0 of the 5 x 5 torus sees 0, 1, 4, 5, 20: 1 and 5 tie, the lower index wins.
    assert swarm.local_best(0) == 1
    assert swarm.local_best(1) == 6  # 0, 1, 2, 6, 21
    swarm.best_fitness[:] = -np.inf
    assert swarm.local_best(7) == 2  # all equal: the lowest informant (2, 6, 7, 8, 12)


def test_initial_swarm():
    swarm = ParticleSwarm(30, (-100, 100), seed=1)
    assert swarm.positions.shape == (25, 30)
    assert np.all(np.abs(swarm.positions) <= 100) and swarm.positions.std() > 40
    assert np.all(swarm.velocities == 0)
    np.testing.assert_array_equal(swarm.ask(), swarm.positions)


def test_asynchronous_sweep_reads_the_neighbourhood_best_just_before_moving():
    swarm = ParticleSwarm(2, (-10, 10), seed=3, noisy=False)
    initialise(swarm, np.zeros(25))         # initialise: all bests equal, ties go to the lowest index
    assert swarm.local_best(1) == 0
    rows = swarm.ask()               # particle 0 moves (its neighbourhood best is itself)
    assert rows.shape == (1, 2)      # deterministic: no re-estimation row
    swarm.tell([5.0])                # particle 0 improves
    np.testing.assert_array_equal(swarm.best_positions[0], rows[0])
    # Particle 5 (south of 0) and 4 (west, wrapped) now follow 0; particle 12 does not see it.
    assert swarm.local_best(5) == 0 and swarm.local_best(4) == 0 and swarm.local_best(12) == 7
    # Moving particle 1 uses l = b_0: with r drawn from the swarm's generator, recompute the move.
    rng_state = swarm.rng.bit_generator.state
    x1, v1, b1 = swarm.positions[1].copy(), swarm.velocities[1].copy(), swarm.best_positions[1].copy()
    moved = swarm.ask()[0]
    check = np.random.default_rng()
    check.bit_generator.state = rng_state
    r1, r2 = check.random(2), check.random(2)
    expected, _ = constricted_move(x1, v1, b1, swarm.best_positions[0], r1, r2, -10.0, 10.0)
    np.testing.assert_array_equal(moved, expected)


def test_personal_best_update_needs_strict_improvement():
    swarm = ParticleSwarm(2, (-10, 10), seed=4, noisy=False)
    initialise(swarm, np.full(25, 1.0))
    old = swarm.best_positions[0].copy()
    swarm.ask()
    swarm.tell([1.0])                # equal is not better
    np.testing.assert_array_equal(swarm.best_positions[0], old)


@pytest.mark.parametrize("mode, per_iteration", [("reestimate", 2), ("average", 2), ("keep", 1)])
def test_iteration_cost_in_trajectories(mode, per_iteration):
    problem = make_problem("pendulum")
    m = 3
    evaluator = MonteCarloEvaluator(problem, m, key=11)
    swarm = ParticleSwarm(problem.n_parameters, problem.bounds, seed=5, personal_best=mode)
    swarm.run_iteration(evaluator)
    assert evaluator.trajectories_used == 25 * m           # initialisation: S M
    swarm.run_iteration(evaluator)
    assert swarm.iteration == 1
    assert evaluator.trajectories_used == 25 * m + per_iteration * 25 * m   # 2 S M when re-estimating


def test_deterministic_problem_costs_s_per_iteration():
    problem = make_problem("acrobot")
    evaluator = MonteCarloEvaluator(problem, 1)
    swarm = ParticleSwarm(problem.n_parameters, problem.bounds, seed=6, noisy=problem.noisy)
    swarm.run_iteration(evaluator)
    swarm.run_iteration(evaluator)
    assert evaluator.trajectories_used == 50


def test_reestimate_replaces_and_average_pools_the_stored_estimate():
    for mode, expected in (("reestimate", -3.0), ("average", (1.0 - 3.0) / 2), ("keep", 1.0)):
        swarm = ParticleSwarm(2, (-10, 10), seed=7, personal_best=mode)
        initialise(swarm, np.full(25, 1.0))
        rows = swarm.ask()
        assert len(rows) == (1 if mode == "keep" else 2)
        fresh = [-5.0, -3.0] if mode != "keep" else [-5.0]
        swarm.tell(fresh)            # new position -5 is not better than the best's estimate
        assert swarm.best_fitness[0] == expected, mode


def test_synchronous_update_asks_for_the_whole_swarm():
    swarm = ParticleSwarm(3, (-1, 1), seed=8, update="synchronous")
    initialise(swarm, np.zeros(25))
    rows = swarm.ask()
    assert rows.shape == (50, 3)     # 25 new positions, then 25 personal bests
    np.testing.assert_array_equal(rows[:25], swarm.positions)
    swarm.tell(np.r_[np.arange(25.0), np.zeros(25)])
    assert swarm.iteration == 1
    assert swarm.best()[0] == 24


def test_same_seed_same_history():
    problem = make_problem("pendulum")

    def history(seed):
        evaluator = MonteCarloEvaluator(problem, 1, key=seed)
        swarm = ParticleSwarm(problem.n_parameters, problem.bounds, seed=seed)
        out = []
        for _ in range(4):
            swarm.run_iteration(evaluator)
            out.append((swarm.positions.copy(), swarm.best_fitness.copy()))
        return out

    a, b, c = history(1), history(1), history(2)
    for (pa, fa), (pb, fb) in zip(a, b):
        np.testing.assert_array_equal(pa, pb)
        np.testing.assert_array_equal(fa, fb)
    assert not np.array_equal(a[-1][0], c[-1][0])


def test_ask_twice_returns_the_pending_request():
    swarm = ParticleSwarm(2, (-1, 1), seed=9)
    swarm.tell(swarm.ask()[:, 0])
    first = swarm.ask().copy()
    np.testing.assert_array_equal(swarm.ask(), first)


@pytest.mark.parametrize("kwargs, message", [
    ({"size": 0}, "swarm size must be >= 1"),
    ({"dimension": 0}, "dimension must be >= 1"),
    ({"topology": "star"}, "unknown topology"),
    ({"update": "lazy"}, "unknown swarm update"),
    ({"personal_best": "forget"}, "unknown personal_best"),
    ({"bounds": (1, 1)}, "lower < upper"),
    ({"inertia": float("nan")}, "inertia must be finite"),
])
def test_bad_swarm_configuration(kwargs, message):
    args = {"dimension": 2, "bounds": (-1, 1), **kwargs}
    with pytest.raises(ValueError, match=message):
        ParticleSwarm(**args)


def test_bad_tell():
    swarm = ParticleSwarm(2, (-1, 1), seed=10)
    with pytest.raises(RuntimeError, match="without a pending ask"):
        swarm.tell(np.zeros(25))
    swarm.ask()
    with pytest.raises(ValueError, match="expects 25 fitness values"):
        swarm.tell(np.zeros(24))
    with pytest.raises(ValueError, match="finite"):
        swarm.tell(np.full(25, np.nan))


def twin_swarms(**kwargs):
    """Two swarms of the same seed, initialised alike: one asked one particle at a time, one asked ahead."""
    one, ahead = (ParticleSwarm(2, (-10, 10), seed=21, noisy=False, **kwargs) for _ in range(2))
    fitness = np.zeros(25)
    fitness[1] = 1.0  # particle 0 moves towards 1's best; 1's neighbourhood best is its own
    for swarm in (one, ahead):
        initialise(swarm, fitness)
    return one, ahead


def assert_same_swarm(a, b):
    for name in ("positions", "velocities", "best_positions", "best_fitness", "best_samples"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    assert (a.iteration, a._cursor, a.evaluations) == (b.iteration, b._cursor, b.evaluations)
    assert a.rng.bit_generator.state == b.rng.bit_generator.state


def test_a_chain_whose_reads_did_not_change_is_kept_whole():
    one, ahead = twin_swarms()
    rows = ahead.ask(ahead=3)
    assert rows.shape == (3, 2)                   # particles 0, 1, 2 moved at once
    for k in range(3):
        np.testing.assert_array_equal(one.ask(), rows[k:k + 1])
        one.tell([-1.0])                          # no particle improves: nothing the chain read changes
    assert ahead.tell([-1.0, -1.0, -1.0]) == 3
    assert_same_swarm(one, ahead)


def test_a_broken_chain_is_undone_and_asked_again():
    one, ahead = twin_swarms()
    rows = ahead.ask(ahead=3)
    # Particle 0 improves past 1: particle 1 (east of 0) was moved towards its own best, now towards 0's.
    # It and particle 2 after it are undone.
    assert ahead.tell([5.0, 7.0, 7.0]) == 1
    one.ask()
    one.tell([5.0])
    assert_same_swarm(one, ahead)                 # generator rewound to after particle 0's draws
    again = ahead.ask(ahead=3)
    assert not np.array_equal(again[0], rows[1])  # particle 1's move now reads 0's new best
    np.testing.assert_array_equal(one.ask(), again[:1])


def test_asking_ahead_keeps_what_the_one_at_a_time_swarm_refuses():
    with pytest.raises(ValueError, match="ahead must be >= 1"):
        twin_swarms()[1].ask(ahead=0)
    _, swarm = twin_swarms()
    swarm.ask(ahead=2)
    with pytest.raises(RuntimeError, match="look-ahead ask is pending"):
        swarm.state()
    swarm.tell([0.0, 0.0])
    swarm.state()  # once told, the state is the one-at-a-time swarm's


@pytest.mark.parametrize("name, mode", [("pendulum", "reestimate"), ("pendulum", "average"), ("pendulum", "keep"),
                                        ("mountain_car", "reestimate"), ("acrobot", "reestimate")])
def test_a_search_asking_ahead_has_the_one_at_a_time_history(name, mode):
    from mcsps_ros.core.search import MonteCarloSwarmPolicySearch

    problem = make_problem(name)
    iterations = {"pendulum": 12, "mountain_car": 2, "acrobot": 3}[name]
    runs, wasted = {}, {}
    for ahead in (1, 4, 25):
        search = MonteCarloSwarmPolicySearch(problem, seed=5, trajectories=2 if name == "mountain_car" else 1,
                                             retest_trajectories=10, ahead=ahead, personal_best=mode)
        tell = search.swarm.tell
        wasted[ahead] = 0

        def counting_tell(fitness, tell=tell, ahead=ahead):
            used = tell(fitness)
            wasted[ahead] += len(fitness) - used
            return used

        search.swarm.tell = counting_tell
        runs[ahead] = (search.run(iterations), search)
    history, base = runs[1]
    for ahead in (4, 25):
        other_history, other = runs[ahead]
        assert [dict(r.as_dict(), seconds=0) for r in other_history] == [dict(r.as_dict(), seconds=0)
                                                                          for r in history]
        assert_same_swarm(base.swarm, other.swarm)
        assert (other.evaluator.next_episode, other.evaluator.trajectories_used) == (
            base.evaluator.next_episode, base.evaluator.trajectories_used)
    assert wasted[1] == 0 and wasted[25] > 0  # chains did break, and were undone


def test_cutoffs_are_the_stored_bests_of_the_asked_particles():
    swarm = ParticleSwarm(2, (-10, 10), seed=9, noisy=False)
    swarm.ask()
    assert swarm.cutoffs() is None  # the initial positions are all kept
    values = np.arange(25, dtype=np.float64)
    initialise(swarm, values)
    swarm.ask(ahead=3)
    np.testing.assert_array_equal(swarm.cutoffs(), values[:3])
    kept = swarm.best_positions.copy()
    swarm.tell(values[:3])  # at the cutoff: discarded, as any value below it would be
    np.testing.assert_array_equal(swarm.best_positions, kept)
    swarm.ask(ahead=2)
    np.testing.assert_array_equal(swarm.cutoffs(), values[3:5])
    swarm.tell([3.5, -1.0])
    assert swarm.best_fitness[3] == 3.5 and swarm.best_fitness[4] == 4.0
    with pytest.raises(RuntimeError, match="pending"):
        swarm.cutoffs()
    sync = ParticleSwarm(2, (-10, 10), seed=9, noisy=False, update="synchronous")
    initialise(sync, values)
    sync.ask()
    np.testing.assert_array_equal(sync.cutoffs(), values)
    noisy = ParticleSwarm(2, (-10, 10), seed=9)  # re-estimates: the new position meets a fresh estimate
    initialise(noisy, values)
    noisy.ask()
    assert noisy.cutoffs() is None
