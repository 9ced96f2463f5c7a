#!/usr/bin/env python3
"""Regenerate ``bags/example_<benchmark>.mcap``: train a policy with the core, record a few episodes.

    python scripts/make_example_bags.py [--benchmark NAME ...] [--out-dir bags] [--seed 0]

Each file holds the trained best policy and fresh episodes of it (a rollout
key of their own, not the training or re-test stream), with the seed, key
and training configuration as metadata, and must stay under 1 MB (zstd
chunks). Takes about a minute on two cores.
"""

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from mcsps_ros.core.problems import PROBLEMS, make_problem
from mcsps_ros.core.rng import rollout_key
from mcsps_ros.core.search import MonteCarloSwarmPolicySearch
from mcsps_ros.recording.bag import read_recording, record_best_policy

MAX_BYTES = 1_000_000
# Training per benchmark: enough for a good example policy, not the paper's full protocol.
# episodes: how many are recorded (a pendulum episode that balances is 3000 steps, about 0.4 MB).
SETTINGS = {
    "pendulum": {"iterations": 200, "trajectories": 1, "retest_trajectories": 500, "episodes": 2},
    "mountain_car": {"iterations": 50, "trajectories": 30, "retest_trajectories": 100, "episodes": 5},
    "acrobot": {"iterations": 300, "trajectories": 1, "retest_trajectories": 1, "episodes": 1},
}


def recording_key(seed):
    """The rollout key of the recorded episodes: child 3 of the run's SeedSequence (the search uses 0-2)."""
    return rollout_key(np.random.SeedSequence(seed).spawn(4)[3])


def make_bag(benchmark, out_dir, seed):
    """Train, record and check one example bag; returns (path, size in bytes, best metric)."""
    settings = dict(SETTINGS[benchmark])
    episodes = settings.pop("episodes")
    problem = make_problem(benchmark)
    search = MonteCarloSwarmPolicySearch(problem, seed=seed, trajectories=settings["trajectories"],
                                         retest_trajectories=settings["retest_trajectories"])
    start = time.perf_counter()
    history = search.run(settings["iterations"])
    position, estimate = search.best()
    key = recording_key(seed)
    path = Path(out_dir) / f"example_{benchmark}.mcap"
    metadata = {"seed": seed, "configuration": {**settings, "swarm_size": search.swarm.size},
                "best_estimate": float(estimate), problem.metric_name: history[-1].best_metric,
                "generator": "scripts/make_example_bags.py"}
    record_best_policy(problem, position, path, key, episodes=episodes, metadata=metadata)
    size = path.stat().st_size
    recording = read_recording(path)  # the bag must read back whole
    steps = [e.steps for e in recording.episodes]
    print(f"{path}: {size / 1e3:.0f} kB, {len(steps)} episodes of {steps} steps, {problem.metric_name} "
          f"{history[-1].best_metric:.1f} (re-test), trained in {time.perf_counter() - start:.1f} s")
    if size >= MAX_BYTES:
        raise SystemExit(f"{path} is {size} bytes, over the {MAX_BYTES} byte limit")
    return path, size, history[-1].best_metric


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--benchmark", action="append", choices=sorted(PROBLEMS),
                        help="benchmark to regenerate (repeatable; default all)")
    parser.add_argument("--out-dir", default=str(Path(__file__).resolve().parent.parent / "bags"))
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    for benchmark in args.benchmark or list(SETTINGS):
        make_bag(benchmark, args.out_dir, args.seed)
    return 0


if __name__ == "__main__":
    sys.exit(main())
