"""``train``: run MCSPS in-process on one benchmark and print its progress (no ROS needed).

Defaults are the paper's pendulum protocol: 25 particles, 200 iterations,
M = 1 trajectory per estimate, the best re-tested on 500 fresh trajectories.
``--gym ENV_ID`` searches a policy on a Gymnasium environment instead (the
``gym`` extra; docs/gym.md): 50 iterations, M = 1, re-tests on 100 episodes
unless told otherwise.
``--checkpoint PATH`` saves the run as it goes and continues it when PATH
exists (:mod:`mcsps_ros.recording.checkpoint`).
"""

if __name__ == "__main__":  # python -m: the signal handler goes in before the imports below
    from mcsps_ros.entry import train as _entry

    raise SystemExit(_entry())


import argparse
import os
import signal
import sys

from . import stopping
from .core import plugins, warmup
from .core.gym_problem import DEFAULT_CENTRES, FAMILIES, GYM_PROTOCOL, GymProblem
from .core.problems import PROBLEMS, make_problem
from .core.search import MonteCarloSwarmPolicySearch
from .core.swarm import PERSONAL_BEST_MODES, UPDATES
from .recording import checkpoint


def at_least(low):
    """An argparse type: an integer >= ``low`` (argparse then prints the usage line and exits 2)."""
    def parse(text):
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be an integer >= {low}, got {text!r}") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"must be an integer >= {low}, got {value}")
        return value
    parse.__name__ = f"integer >= {low}"
    return parse


def build_parser():
    p = argparse.ArgumentParser(prog="train", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    problem = p.add_mutually_exclusive_group()
    # No default here (pendulum, set after parsing): argparse then sees any --benchmark next to --gym.
    problem.add_argument("--benchmark", type=plugins.benchmark_name, metavar="NAME",
                         help=f"{', '.join(sorted(PROBLEMS))} or an installed plug-in plant (docs/own_plant.md); "
                              f"default pendulum")
    problem.add_argument("--gym", metavar="ENV_ID",
                         help="search a policy on this Gymnasium environment instead of a benchmark (a Box "
                              "observation, Discrete or Box actions; needs the gym extra; docs/gym.md)")
    p.add_argument("--gym-policy", choices=FAMILIES,
                   help="--gym: linear (default: a linear score per action, or tanh of a linear map for Box "
                        "actions) or rbf (the same on Gaussian RBF features of the scaled observation)")
    p.add_argument("--gym-centres", type=at_least(1), metavar="K",
                   help=f"--gym-policy rbf: centres per observation dimension, K^d in all (default {DEFAULT_CENTRES})")
    p.add_argument("--iterations", type=at_least(0), help="swarm sweeps (paper: 200 / 50 / 4000)")
    p.add_argument("--trajectories", type=at_least(1),
                   help="M, trajectories per fitness estimate (paper: 1 / 30 / 1)")
    p.add_argument("--retest", type=at_least(1),
                   help="fresh trajectories for re-testing the best (paper: 500 / 1000 / 1)")
    p.add_argument("--seed", type=at_least(0), default=0)
    p.add_argument("--swarm-size", type=at_least(1), help="particles (default 25, or the plug-in's)")
    p.add_argument("--topology", default="von_neumann", choices=("von_neumann", "ring", "global"))
    p.add_argument("--update", default="asynchronous", choices=UPDATES)
    p.add_argument("--personal-best", default="reestimate", choices=PERSONAL_BEST_MODES)
    p.add_argument("--every", type=at_least(1), default=10, help="print every N iterations")
    p.add_argument("--final-selection", action=argparse.BooleanOptionalAction, default=True,
                   help="after the run, re-test the personal bests tied with (or close to) the best on fresh "
                        "re-test trajectories and return the one that does best (default: on)")
    p.add_argument("--checkpoint", metavar="PATH",
                   help="write the run's state to PATH (JSON, atomically) every --checkpoint-every iterations, at "
                        "the end and on Ctrl-C; if PATH exists, continue the run it holds (same configuration "
                        "required) instead of starting over")
    p.add_argument("--checkpoint-every", type=at_least(1), default=10, metavar="N",
                   help="iterations between checkpoints (default 10)")
    return p


def gym_options(parser, args):
    """The :class:`~mcsps_ros.core.gym_problem.GymProblem` options of ``--gym``, ``--gym-policy`` and
    ``--gym-centres`` (``None`` without ``--gym``); a misplaced option is an argparse error (exit 2)."""
    if args.gym is None:
        for name in ("gym_policy", "gym_centres"):
            if getattr(args, name) is not None:
                parser.error(f"--{name.replace('_', '-')} applies to --gym only")
        return None
    family = args.gym_policy or "linear"
    if args.gym_centres is not None and family != "rbf":
        parser.error("--gym-centres applies to --gym-policy rbf only")
    return {"env_id": args.gym, "family": family,
            "centres": DEFAULT_CENTRES if args.gym_centres is None else args.gym_centres}


def main(argv=None):
    parser = build_parser()
    args = parser.parse_args(argv)
    gym = gym_options(parser, args)
    if args.benchmark is None:
        args.benchmark = "pendulum"
    iterations, m, retest, size = plugins.protocol(args.benchmark) if gym is None else (*GYM_PROTOCOL, 25)
    args.swarm_size = size if args.swarm_size is None else args.swarm_size
    iterations = iterations if args.iterations is None else args.iterations
    m = m if args.trajectories is None else args.trajectories
    retest = retest if args.retest is None else args.retest
    try:
        problem = make_problem(args.benchmark) if gym is None else GymProblem(**gym)
        search = MonteCarloSwarmPolicySearch(problem, seed=args.seed, trajectories=m, retest_trajectories=retest,
                                             size=args.swarm_size, topology=args.topology, update=args.update,
                                             personal_best=args.personal_best)
    except ValueError as exc:  # a GymError too: the environment and what is wrong with it, in one line
        print(f"train: {exc}", file=sys.stderr)
        return 2
    checkpointer, resumed = None, None
    if args.checkpoint:
        try:
            if os.path.exists(args.checkpoint):
                resumed = checkpoint.load_into(args.checkpoint, search)
                if resumed > iterations:
                    raise checkpoint.CheckpointError(f"checkpoint {args.checkpoint} is at iteration {resumed}, "
                                                     f"beyond --iterations {iterations}")
            checkpointer = checkpoint.Checkpointer(args.checkpoint, args.checkpoint_every, search, last=iterations)
        except checkpoint.CheckpointError as exc:
            print(f"train: {exc}", file=sys.stderr)
            return 2
    print(f"MCSPS on {args.benchmark if gym is None else problem.describe()}: {args.swarm_size} particles, "
          f"{iterations} iterations, M = {m}, best re-tested on {retest} trajectories, seed {args.seed}")
    if resumed is not None:
        print(f"resuming from {args.checkpoint} at iteration {resumed}", flush=True)

    if gym is None:  # a gym run compiles only the swarm's small kernels (about a second), on first use
        with stopping.prompt_exit("compiling the kernels"):  # one line first if they have to be compiled
            warmup.compile_kernels(args.benchmark, trajectories=m, retest_trajectories=retest,
                                   log=lambda line: print(f"train: {line}", flush=True))

    selecting = False

    def report(r):
        # Snapshot first: once a line is printed, Ctrl-C keeps that iteration.
        if checkpointer is not None:
            try:
                checkpointer.after_iteration(r)
            except OSError as exc:  # the previous checkpoint stays whole; the next due write tries again
                print(f"train: cannot write checkpoint {args.checkpoint}: {exc}", file=sys.stderr)
        if r.iteration % args.every == 0 or r.iteration == iterations:
            print(f"iteration {r.iteration:5d}  best estimate {r.best_estimate:10.4f}  "
                  f"{problem.metric_name} {r.best_metric:8.1f}  trajectories {r.trajectories_used}")

    # SIGINT or SIGTERM (a supervisor, `timeout`, `kill`) raises KeyboardInterrupt in the search loop (the
    # checkpoint is written atomically either way); a second one exits at once (mcsps_ros.stopping).
    restore_signals = stopping.install("train")
    try:
        with stopping.raising():
            history = search.run(iterations, report)
            total = sum(r.seconds for r in history)
            print(f"final best: {problem.metric_name} {history[-1].best_metric:.1f} (mean over {retest} fresh "
                  f"trajectories), {history[-1].trajectories_used} trajectories, {total:.1f} s")
            if args.final_selection:
                selecting = True
                sel = search.final_selection()
                print(f"final selection: {sel.choice()}, {problem.metric_name} "
                      f"{sel.metric:.1f} (mean over {retest} further fresh trajectories), {sel.trajectories_used} "
                      f"selection trajectories")
    except KeyboardInterrupt:
        # The file stays whole whenever the interruption came; write the last whole iteration if it is not yet
        # (a second signal waits for that write).
        with stopping.deferred_exit():
            saved = checkpointer.flush() if checkpointer is not None else None
        where = ("" if checkpointer is None else "; no checkpoint written" if checkpointer.written is None
                 else f"; {args.checkpoint} holds iteration {checkpointer.written}")
        done = (f"after iteration {search.history[-1].iteration}" if search.history else "before iteration 0")
        if selecting:
            done = "during the final selection"
        name = stopping.signal_name(stopping.received() or signal.SIGINT)
        print(f"train: interrupted by {name} {done}{where}{' (written now)' if saved is not None else ''}",
              file=sys.stderr)
        return 130
    finally:
        restore_signals()
        if gym is not None:
            problem.close()
    return 0

