"""What stopping hopeless acrobot episodes saves: the same searches with and without, in one run.

A new position's estimate changes the swarm only if it beats its particle's personal best
(:meth:`mcsps_ros.core.swarm.ParticleSwarm.cutoffs`), and an acrobot episode that can no longer do so
may stop (:func:`mcsps_ros.core.rollout.acrobot_hopeless`). This runs ``--trials`` acrobot searches of
``--iterations`` sweeps in one lockstep group (one process, one numba thread, as a worker of
``experiment`` runs them), first with whole episodes and then with hopeless ones stopped, checks
that the two give the same histories, and prints each one's wall time, the share of the episode-steps
it ran and the ratio of the times. The saving grows with the personal bests, so with the iterations:
the paper's runs have 4000.

    python benchmarks/pruning.py                               # 8 trials x 1000 iterations
    python benchmarks/pruning.py --trials 12 --iterations 4000   # the paper's iterations
    python benchmarks/pruning.py --repeat 3    # 3 pairs, alternating (a noisy machine: see the spread)
    python benchmarks/pruning.py --json  # one JSON object per line
"""

import argparse
import json
import os
import sys
import time

from mcsps_ros.core.cpu import wide_vector_environ

os.environ.update(wide_vector_environ())  # as experiment's vector-maths workers compile (before numba starts)

import numba  # noqa: E402
import numpy as np  # noqa: E402

from mcsps_ros.core.lockstep import run_lockstep  # noqa: E402
from mcsps_ros.core.problems import make_problem  # noqa: E402
from mcsps_ros.core.search import MonteCarloSwarmPolicySearch  # noqa: E402


def run(prune, trials, iterations, seed, maths):
    """``(histories, seconds, share of the whole episodes' steps run)`` of one lockstep group."""
    problem = make_problem("acrobot", maths=maths)
    ran = [0, 0]
    rollout = problem.rollout

    def counting(*args, **kwargs):
        result = rollout(*args, **kwargs)
        ran[0] += int(result.steps[:, 0].sum())
        ran[1] += result.steps.shape[0] * problem.max_steps
        return result

    problem.rollout = counting
    seeds = np.random.SeedSequence(seed).spawn(trials)
    searches = [MonteCarloSwarmPolicySearch(problem, seed=s, retest_trajectories=1, prune=prune) for s in seeds]
    start = time.perf_counter()
    histories = run_lockstep([s.requests(iterations) for s in searches], problem)
    seconds = time.perf_counter() - start
    keep = [[(r.iteration, r.best_estimate, r.best_metric, r.trajectories_used, r.best_index) for r in h]
            for h in histories]
    return keep, seconds, ran[0] / ran[1]


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--trials", type=int, default=8)
    p.add_argument("--iterations", type=int, default=1000)
    p.add_argument("--seed", type=int, default=2009)
    p.add_argument("--maths", choices=("vector", "libm"), default="vector")
    p.add_argument("--repeat", type=int, default=1,
                   help="pairs of runs, alternating (the ratio of each pair is printed; their median last)")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    numba.set_num_threads(1)
    run(False, 1, 1, args.seed, args.maths)  # compile outside the timed runs
    same, ratios = True, []
    for _ in range(max(1, args.repeat)):
        rows = {}
        for prune in (False, True):
            histories, seconds, share = run(prune, args.trials, args.iterations, args.seed, args.maths)
            rows[prune] = (histories, seconds, share)
            row = {"prune": prune, "trials": args.trials, "iterations": args.iterations, "maths": args.maths,
                   "seconds": round(seconds, 2), "steps_share": round(share, 4)}
            print(json.dumps(row) if args.json else
                  f"{'stopped when hopeless' if prune else 'whole episodes':>22}: {seconds:8.1f} s, "
                  f"{100 * share:5.1f} % of the steps", flush=True)
        same = same and rows[True][0] == rows[False][0]
        ratios.append(rows[False][1] / rows[True][1])
        if args.json:
            print(json.dumps({"same_histories": same, "speedup": round(ratios[-1], 3)}), flush=True)
        else:
            print(f"same histories: {same}; whole / stopped time: {ratios[-1]:.2f}x", flush=True)
    if len(ratios) > 1:
        median = float(np.median(ratios))
        print(json.dumps({"median_speedup": round(median, 3)}) if args.json
              else f"median of {len(ratios)}: {median:.2f}x")
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
