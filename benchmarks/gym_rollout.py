"""Environment steps per second of ``train --gym`` rollouts, against a ``gymnasium.make_vec`` loop.

For each environment with its policy, at several batch sizes (episodes per
``rollout`` call, random policies from a seeded generator, one episode each),
prints the steps per second of :meth:`mcsps_ros.core.gym_problem.GymProblem.rollout`
and of the problem's own vector-environment route (the one a vector entry
point takes, and the sync path's before it) on
``gymnasium.make_vec(ENV_ID, vectorization_mode="sync")``: reset with every
seed, the same policy's actions, a done mask over the next-step autoreset,
stepped until the batch's longest episode has ended. Both count the same
episode steps (the returns are checked to be the same bits) and run in this
process, one after the other, in the same run; ``ratio`` is the rollout's
speed over the loop's. Only steps inside an episode are counted: the loop's
steps of sub-environments that already ended are its overhead.

CartPole-v1 with random linear policies has episodes of very different
lengths (a few to 500 steps); Pendulum-v1's all last 200.

    python benchmarks/gym_rollout.py
    python benchmarks/gym_rollout.py --json docs/data/gym_rollout.json
"""

import argparse
import sys
import time

import gymnasium
import numpy as np

import run_info
from mcsps_ros.core.gym_problem import GymProblem, reset_seed

ENVIRONMENTS = (("CartPole-v1", "linear"), ("Pendulum-v1", "rbf"))
BATCHES = (1, 8, 64, 256)


def measure(env_id, family, batch, repeats, seed):
    """One row: steps/s of the rollout and of the make_vec loop over ``repeats`` batches of ``batch`` episodes."""
    with GymProblem(env_id, family=family) as problem:
        rng = np.random.default_rng(seed)
        params = rng.uniform(-problem.bound, problem.bound, (repeats, batch, problem.n_parameters))
        problem.rollout(params[0], np.zeros((batch, 1), dtype=np.int64), 0)  # make the environments first
        start = time.perf_counter()
        ours = [problem.rollout(params[r], np.arange(batch)[:, None] + r * batch, seed) for r in range(repeats)]
        ours_seconds = time.perf_counter() - start
        env = gymnasium.make_vec(env_id, num_envs=batch, vectorization_mode="sync")  # made once, as ours
        try:
            start = time.perf_counter()
            # The route of the vector entry point, on a sync vector environment: the loop before the sync path.
            theirs = [problem._play_vector_env(env, problem.weights(params[r]),
                                               [reset_seed(seed, e) for e in range(r * batch, (r + 1) * batch)])
                      for r in range(repeats)]
            theirs_seconds = time.perf_counter() - start
        finally:
            env.close()
    for a, (totals, steps) in zip(ours, theirs):
        if not (np.array_equal(a.totals.ravel(), totals) and np.array_equal(a.steps.ravel(), steps)):
            raise SystemExit(f"gym_rollout: {env_id} batch {batch}: the two loops' returns differ")
    counted = int(sum(a.steps.sum() for a in ours))
    return {"env": env_id, "policy": family, "batch": batch, "episodes": repeats * batch, "steps": counted,
            "steps_per_s": counted / ours_seconds, "make_vec_steps_per_s": counted / theirs_seconds,
            "ratio": theirs_seconds / ours_seconds}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--batches", type=int, nargs="+", default=list(BATCHES))
    p.add_argument("--episodes", type=int, default=512, help="episodes per row (at least one batch)")
    p.add_argument("--seed", type=int, default=2009)
    run_info.add_json_argument(p)
    args = p.parse_args(argv)
    if any(b < 1 for b in args.batches) or args.episodes < 1:
        p.error("--batches and --episodes must be >= 1")
    rows = []
    out = sys.stderr if args.json == "-" else sys.stdout  # the document alone on stdout
    print(f"{'environment':<13} {'policy':<7} {'batch':>5} {'episodes':>8} {'steps/s':>10} {'make_vec':>10} "
          f"{'ratio':>6}", file=out)
    for env_id, family in ENVIRONMENTS:
        for batch in args.batches:
            row = measure(env_id, family, batch, max(1, args.episodes // batch), args.seed)
            rows.append({k: round(v, 3) if isinstance(v, float) else v for k, v in row.items()})
            print(f"{env_id:<13} {family:<7} {batch:>5} {row['episodes']:>8} {row['steps_per_s']:>10,.0f} "
                  f"{row['make_vec_steps_per_s']:>10,.0f} {row['ratio']:>5.2f}x", file=out, flush=True)
    if args.json:
        run_info.write(run_info.document("gym_rollout", rows, argv, seed=args.seed), args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
