"""Episode-steps per second of the compiled batch rollouts, policy included.

For each plant with its policy, at batch sizes 1, 25 and 10,000 episodes per
call, on one core and on all cores (numba threads), prints steps/s, the
ratio to the issue's target (one core: pendulum and mountain car 8 M/s,
acrobot 2 M/s) and the peak resident memory of the process so far. Every
figure is measured in this run; there is no comparison with the authors'
C++ code, which is not available here.

Policies: the pendulum uses a policy from a short seeded search, so
episodes last 3000 steps instead of falling in ~10; the mountain car
and acrobot use random parameters (episodes run 1500 and 2000 steps).

    python benchmarks/rollout.py            # table
    python benchmarks/rollout.py --json     # one JSON object per line
"""

import argparse
import json
import resource
import sys
import time

import numba
import numpy as np

from mcsps_ros.problems import make_problem
from mcsps_ros.search import MonteCarloSwarmPolicySearch

TARGET = {"pendulum": 8e6, "mountain_car": 8e6, "acrobot": 2e6}


def benchmark_policy(problem, seed=0):
    if problem.name == "pendulum":
        # Search until the best balances on 100 fresh trajectories (seed 0: 88 iterations, 0.3 s).
        search = MonteCarloSwarmPolicySearch(problem, seed=seed, retest_trajectories=100)
        search.run(200, callback=lambda record: record.best_metric < 2990)
        return search.best()[0]
    lo, hi = problem.bounds
    return np.random.default_rng(seed).uniform(lo, hi, problem.n_parameters)


def peak_rss_mb():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: kB


def measure(problem, params, batch, min_seconds):
    """Steps/s over repeated calls of ``batch`` episodes until ``min_seconds`` have passed."""
    rows = np.repeat(params[None, :], batch, axis=0)
    next_episode = 0
    problem.rollout(rows[:1], [[0]], 1)  # compile / load from cache outside the timing
    steps = 0
    start = time.perf_counter()
    while True:
        episodes = np.arange(next_episode, next_episode + batch).reshape(batch, 1)
        next_episode += batch
        steps += int(problem.rollout(rows, episodes, 12345).steps.sum())
        elapsed = time.perf_counter() - start
        if elapsed >= min_seconds:
            return steps / elapsed


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--plants", nargs="+", default=["pendulum", "mountain_car", "acrobot"])
    parser.add_argument("--batches", nargs="+", type=int, default=[1, 25, 10000])
    parser.add_argument("--min-seconds", type=float, default=1.0, help="time per measurement")
    parser.add_argument("--json", action="store_true", help="one JSON object per line")
    args = parser.parse_args(argv)

    all_cores = numba.config.NUMBA_NUM_THREADS
    if not args.json:
        print(f"numba {numba.__version__}, {all_cores} threads available, float64")
        print(f"{'plant':13s} {'batch':>6s} {'cores':>5s} {'steps/s':>12s} {'vs target':>9s} "
              f"{'peak MB':>8s}")
    for name in args.plants:
        problem = make_problem(name)
        params = benchmark_policy(problem)
        for batch in args.batches:
            for cores in sorted({1, all_cores}):
                numba.set_num_threads(cores)
                rate = measure(problem, params, batch, args.min_seconds)
                row = {"plant": name, "batch": batch, "cores": cores, "steps_per_s": round(rate),
                       "peak_rss_mb": round(peak_rss_mb(), 1)}
                if args.json:
                    print(json.dumps(row), flush=True)
                else:
                    print(f"{name:13s} {batch:6d} {cores:5d} {rate:12,.0f} {rate / TARGET[name]:8.2f}x "
                          f"{row['peak_rss_mb']:8.1f}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
