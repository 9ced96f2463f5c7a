"""``train``: run MCSPS in-process on one benchmark and print its progress (no ROS needed).

Defaults are the paper's pendulum protocol: 25 particles, 200 iterations,
M = 1 trajectory per estimate, the best re-tested on 500 fresh trajectories.
"""

import argparse
import sys

from .problems import PROBLEMS, PROTOCOL, make_problem
from .search import MonteCarloSwarmPolicySearch
from .swarm import PERSONAL_BEST_MODES, UPDATES



def build_parser():
    p = argparse.ArgumentParser(prog="train", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--benchmark", default="pendulum", choices=sorted(PROBLEMS))
    p.add_argument("--iterations", type=int, help="swarm sweeps (paper: 200 / 50 / 4000)")
    p.add_argument("--trajectories", type=int, help="M, trajectories per fitness estimate (paper: 1 / 30 / 1)")
    p.add_argument("--retest", type=int, help="fresh trajectories for re-testing the best (paper: 500 / 1000 / 1)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--swarm-size", type=int, default=25)
    p.add_argument("--topology", default="von_neumann", choices=("von_neumann", "ring", "global"))
    p.add_argument("--update", default="asynchronous", choices=UPDATES)
    p.add_argument("--personal-best", default="reestimate", choices=PERSONAL_BEST_MODES)
    p.add_argument("--every", type=int, default=10, help="print every N iterations")
    p.add_argument("--final-selection", action=argparse.BooleanOptionalAction, default=True,
                   help="after the run, re-test the personal bests tied with (or close to) the best on fresh "
                        "re-test trajectories and return the one that does best (default: on)")
    return p


def main(argv=None):
    args = build_parser().parse_args(argv)
    iterations, m, retest = PROTOCOL[args.benchmark]
    iterations = iterations if args.iterations is None else args.iterations
    m = m if args.trajectories is None else args.trajectories
    retest = retest if args.retest is None else args.retest
    try:
        problem = make_problem(args.benchmark)
        search = MonteCarloSwarmPolicySearch(problem, seed=args.seed, trajectories=m, retest_trajectories=retest,
                                             size=args.swarm_size, topology=args.topology, update=args.update,
                                             personal_best=args.personal_best)
    except ValueError as exc:
        print(f"train: {exc}", file=sys.stderr)
        return 2
    print(f"MCSPS on {args.benchmark}: {args.swarm_size} particles, {iterations} iterations, M = {m}, "
          f"best re-tested on {retest} trajectories, seed {args.seed}")

    def report(r):
        if r.iteration % args.every == 0 or r.iteration == iterations:
            print(f"iteration {r.iteration:5d}  best estimate {r.best_estimate:10.4f}  "
                  f"{problem.metric_name} {r.best_metric:8.1f}  trajectories {r.trajectories_used}")

    history = search.run(iterations, report)
    total = sum(r.seconds for r in history)
    print(f"final best: {problem.metric_name} {history[-1].best_metric:.1f} (mean over {retest} fresh "
          f"trajectories), {history[-1].trajectories_used} trajectories, {total:.1f} s")
    if args.final_selection:
        sel = search.final_selection()
        print(f"final selection: particle {sel.index} of {len(sel.candidates)} candidates, {problem.metric_name} "
              f"{sel.metric:.1f} (mean over {retest} further fresh trajectories), {sel.trajectories_used} "
              f"selection trajectories")
    return 0


if __name__ == "__main__":
    sys.exit(main())
