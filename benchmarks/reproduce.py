"""Reproduce the paper's experiments: reduced by default (minutes on 2 cores), paper scale with ``--full``.

    python benchmarks/reproduce.py                      # reduced: minutes on 2 cores (docs/results.md)
    python benchmarks/reproduce.py --full               # paper scale: about 1.5 h on 2 AVX-512 cores (docs/results.md)
    python benchmarks/reproduce.py --only pendulum acrobot
    python benchmarks/reproduce.py --report-only        # redraw from the results already there
    python benchmarks/reproduce.py --quiet --json docs/data/reproduce.json   # headlines and times as JSON
    python benchmarks/reproduce.py --full --scheduler tcp://HOST:8786 --resume   # on a Dask cluster; continue

Each run is one ``experiment`` invocation (the equivalent command is printed; ``--maths vector``
unless ``--maths libm`` is given) writing ``OUT/<run>/results.jsonl``; then ``report`` draws every figure into
``OUT/figures`` (or ``--figures``) and this script prints the headline
numbers: share of pendulum trials at 3000 balancing steps and the mean
iteration at which they got there (and, for the pendulum run, the same shares
for the final selection's choice), mean steps to goal at epoch 50 for the
mountain car, mean and best steps in the goal box for the acrobot, wall time
and training trajectories, the swarm-vs-gradient table and the
personal-best ablation table. ``--json [PATH]`` also writes the run as one JSON document
(``benchmarks/run_info.py``: machine, date, command, commit; a row per run with its experiment
arguments, wall time and headline), from which ``scripts/write_tables.py`` writes docs/results.md.

The comparison (docs/baselines.md): on each benchmark, CMA-ES, nevergrad's NGOpt and PSO and random
search (``experiment --method ...``, the baselines extra) with the swarm's trajectory budget, and the
policy gradient on the mountain car (the pendulum's gradient run above serves the pendulum); ``report``
draws ``comparison_<benchmark>.png`` and the JSON gets a ``comparison`` list: every method's re-test
metric at the swarm's budget (and, on the pendulum, the trials at 3000 steps within it and their
trajectories to it). The reduced run gives each of these :data:`COMPARISON_TRIALS` trials (nevergrad's
own work per candidate is most of their cost) and leaves NGOpt out on the acrobot; ``--comparison-trials N``
sets every comparison run's trials, ``--no-comparison`` leaves them out.
"""

import argparse
import contextlib
import os
import sys
import time

import run_info
from mcsps_ros.reproduction import experiment, report
from mcsps_ros.reproduction.results import FILENAME, comparison_row, format_headline, headline, load_results

# (run name, experiment arguments). Reduced sizes run in minutes on 2 cores; the
# gradient gets a 20,000-trajectory budget (the swarm's 200 iterations use 10,025) and a re-test every
# 50 steps (500 trajectories: its 500-trajectory re-tests would otherwise cost more than its training).
# The pendulum run also records the final selection (docs/algorithm.md): it runs after each trial's search, so the
# history (the paper's pick) is the same as without it, and the headline and summary get an extra row.
REDUCED = [
    ("pendulum", ["--benchmark", "pendulum", "--trials", "20", "--final-selection"]),
    ("pendulum_keep", ["--benchmark", "pendulum", "--trials", "20", "--personal-best", "keep"]),
    ("pendulum_average", ["--benchmark", "pendulum", "--trials", "20", "--personal-best", "average"]),
    ("pendulum_gradient", ["--benchmark", "pendulum", "--method", "gradient", "--trials", "20",
                           "--iterations", "2000", "--retest-every", "50", "--stop-at", "3000"]),
    ("mountain_car", ["--benchmark", "mountain_car", "--trials", "20"]),
    ("acrobot", ["--benchmark", "acrobot", "--trials", "4", "--iterations", "500"]),
]
# The comparison's runs: the baselines on every benchmark with the swarm's budget, the gradient on the mountain car
# (the pendulum_gradient run above is the pendulum's). Reduced: few trials, the acrobot at the reduced run's 500
# iterations and without NGOpt (which picks COBYLA for that budget: minutes per trial); paper scale: 100 trials,
# 20 on the acrobot (100,025 trajectories per trial: minutes each), 5 of NGOpt there (a metamodel for that budget:
# the slowest of all), 20 of the mountain car's gradient.
BASELINES = [("cmaes", "cmaes"), ("ngopt", "nevergrad:NGOpt"), ("pso", "nevergrad:PSO"), ("random", "random")]
COMPARISON_TRIALS = 2
# The mountain car's gradient: the swarm's 75,750 trajectories in steps of N = 10, re-tested (on 1000 trajectories
# of up to 1500 steps, which cost more than its training) every 250 steps.
CAR_GRADIENT = ["--benchmark", "mountain_car", "--method", "gradient", "--iterations", "7575", "--retest-every", "250"]


def comparison(trials, acrobot_trials, acrobot_ngopt_trials=None, gradient_trials=None, acrobot_iterations=()):
    """The comparison's ``(run name, experiment arguments)``; NGOpt on the acrobot only with ``acrobot_ngopt_trials``."""
    runs = []
    for bench, count, extra in (("pendulum", trials, []), ("mountain_car", trials, []),
                                ("acrobot", acrobot_trials, list(acrobot_iterations))):
        for name, method in BASELINES:
            n = count
            if bench == "acrobot" and name == "ngopt":
                if acrobot_ngopt_trials is None:
                    continue
                n = acrobot_ngopt_trials
            runs.append((f"{bench}_{name}", ["--benchmark", bench, "--method", method, "--trials", str(n)] + extra))
    runs.append(("mountain_car_gradient", CAR_GRADIENT + ["--trials", str(gradient_trials or trials)]))
    return runs


COMPARED = {name for name, _ in comparison(1, 1, 1)}  # run names of the comparison

REDUCED += comparison(COMPARISON_TRIALS, COMPARISON_TRIALS, acrobot_iterations=["--iterations", "500"])

# Paper scale (swarm.md, "Protocol of the paper's figures"); the gradient gets the paper's 200,000-trajectory
# budget and 200 trials. The paper reports no trial count for it (one sentence, "an order of 200.10^3
# trajectories"); 200 give the share that reaches 3000 to about +-2 % (one standard error at the 93 % of
# the 128-trial sample), while 1000 would take about 3650 s, 44 % of the whole run (docs/results.md, "How long the
# reproduction takes").
FULL = [
    ("pendulum", ["--benchmark", "pendulum", "--final-selection"]),
    ("pendulum_keep", ["--benchmark", "pendulum", "--personal-best", "keep"]),
    ("pendulum_average", ["--benchmark", "pendulum", "--personal-best", "average"]),
    ("pendulum_gradient", ["--benchmark", "pendulum", "--method", "gradient", "--trials", "200", "--iterations",
                           "20000", "--retest-every", "50", "--stop-at", "3000"]),
    ("mountain_car", ["--benchmark", "mountain_car"]),
    ("acrobot", ["--benchmark", "acrobot"]),
] + comparison(100, 20, acrobot_ngopt_trials=5, gradient_trials=20)


def with_trials(argv, trials):
    """``argv`` with its ``--trials`` value replaced."""
    argv = list(argv)
    argv[argv.index("--trials") + 1] = str(trials)
    return argv


def comparison_rows(named_paths):
    """The JSON's ``comparison``: per benchmark with a baseline run, every compared run's
    :func:`~mcsps_ros.reproduction.results.comparison_row` at the swarm's budget, with its run name."""
    loaded = {name: load_results(path) for name, path in named_paths if os.path.exists(path)}
    names = {id(res): name for name, res in loaded.items()}
    rows = []
    for _, budget, runs in report.compared_runs(list(loaded.values())):
        rows += [{"run": names[id(res)], **comparison_row(res, budget)} for res in runs]
    return rows


def run(name, argv, out_dir, seed, workers, progress, scheduler=None, resume=False, lockstep=None, maths="vector",
        pool=None):
    """One experiment (on ``pool``, an ``experiment.worker_pool``, if given); returns its results path, wall time (s)."""
    target = os.path.join(out_dir, name)
    if maths:
        argv = argv + ["--maths", maths]
    resume = resume and os.path.exists(os.path.join(target, FILENAME))
    argv = argv + ["--seed", str(seed), "--resume" if resume else "--out", target]
    if scheduler:
        argv += ["--scheduler", scheduler]
    if lockstep:
        argv += ["--lockstep", str(lockstep)]
    print(f"\n== {name}: experiment {' '.join(argv)}", flush=True)
    args = experiment.build_parser().parse_args(argv)
    config = experiment.make_config(args)
    start = time.perf_counter()
    path, interrupted = experiment.run_experiment(config, seed, target, workers, progress, overwrite=not resume,
                                                  scheduler=scheduler, resume=resume, lockstep=args.lockstep,
                                                  pool=pool)
    if interrupted:
        raise KeyboardInterrupt
    return path, time.perf_counter() - start


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--full", action="store_true", help="paper-scale trials (1000 / 1000 / 300; gradient 200)")
    p.add_argument("--out", default="results/reproduce", help="directory for the results files")
    p.add_argument("--figures", help="directory for the figures (default OUT/figures)")
    p.add_argument("--seed", type=int, default=2009)
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    p.add_argument("--only", nargs="+", help="run only these runs (names as in the list above)")
    p.add_argument("--scheduler", metavar="tcp://HOST:8786", help="run the trials on this Dask cluster")
    p.add_argument("--resume", action="store_true",
                   help="continue the results files already in OUT (complete ones are kept as they are)")
    p.add_argument("--lockstep", type=int, metavar="K",
                   help="trials advanced together per worker (experiment --lockstep; default: experiment's)")
    p.add_argument("--maths", choices=("libm", "vector"), default="vector",
                   help="experiment --maths of every run (default vector: the SIMD lane kernels, 2-3x faster; "
                        "libm: experiment's own default, the histories of the releases before the lane kernels; "
                        "the two are equally reproducible, and differ: docs/kernels.md)")
    p.add_argument("--comparison-trials", type=int, metavar="N",
                   help="trials of each comparison run (the baselines, the mountain car's gradient; default "
                        f"{COMPARISON_TRIALS} reduced, 100 with --full, the acrobot's 20)")
    p.add_argument("--no-comparison", action="store_true", help="leave out the comparison's runs")
    p.add_argument("--report-only", action="store_true", help="do not run; redraw from OUT")
    p.add_argument("--quiet", action="store_true")
    run_info.add_json_argument(p)
    args = p.parse_args(argv)
    if args.json == "-":  # the document alone on stdout; the usual output goes to stderr
        with contextlib.redirect_stdout(sys.stderr):
            return reproduce(p, args, argv)
    return reproduce(p, args, argv)


def reproduce(p, args, argv):
    """Run (or, with --report-only, only redraw) and report; returns the exit status."""
    runs = FULL if args.full else REDUCED
    if args.no_comparison:
        runs = [(n, a) for n, a in runs if n not in COMPARED]
    elif args.comparison_trials is not None:
        if args.comparison_trials < 1:
            p.error(f"--comparison-trials must be >= 1, got {args.comparison_trials}")
        runs = [(n, with_trials(a, args.comparison_trials) if n in COMPARED else a) for n, a in runs]
    if args.only:
        unknown = set(args.only) - {name for name, _ in runs}
        if unknown:
            p.error(f"unknown run(s) {sorted(unknown)}; choose from {[name for name, _ in runs]}")
        runs = [(n, a) for n, a in runs if n in args.only]
    total = time.perf_counter()
    paths = []
    names = []
    rows = []  # --json: one per run
    # One pool of workers for every run (they import numba and load the kernels once), unless the trials
    # run on a cluster or in this process.
    local = not (args.report_only or args.scheduler) and args.workers > 1
    try:
        with experiment.worker_pool(args.workers, args.maths) if local else contextlib.nullcontext() as pool:
            for name, run_argv in runs:
                names.append(name)
                if args.report_only:
                    paths.append(os.path.join(args.out, name, FILENAME))
                    continue
                path, seconds = run(name, run_argv, args.out, args.seed, args.workers, not args.quiet,
                                    args.scheduler, args.resume, args.lockstep, args.maths, pool)
                paths.append(path)
                summary = headline(load_results(path))
                rows.append({"run": name, "experiment": run_argv, "wall_seconds": round(seconds, 1),
                             "headline": summary})
                print(format_headline(summary), flush=True)
    except experiment.RequestError as exc:  # e.g. --resume on files of another configuration
        p.error(str(exc))
    except KeyboardInterrupt:
        print("\nreproduce: interrupted; the finished trials of the current run are kept (--resume continues)",
              file=sys.stderr)
        return 130
    total_seconds = time.perf_counter() - total
    if not args.report_only:
        where = f"the Dask cluster at {args.scheduler}" if args.scheduler else f"{args.workers} workers"
        print(f"\nall runs: {total_seconds:.0f} s wall on {where}")
    figures = args.figures or os.path.join(args.out, "figures")
    start = time.perf_counter()
    written = report.draw([p for p in paths if os.path.exists(p)], figures)
    print(f"\n== figures ({time.perf_counter() - start:.0f} s): {', '.join(os.path.basename(w) for w in written)}"
          f" in {figures}\n")
    figures_seconds = time.perf_counter() - start
    with open(written[-1], encoding="utf-8") as f:
        print(f.read())
    if args.json and not args.report_only:
        compared = comparison_rows(list(zip(names, paths)))
        comparison_seconds = sum(r["wall_seconds"] for r in rows if r["run"] in COMPARED)
        run_info.write(run_info.document("reproduce", rows, argv, scale="full" if args.full else "reduced",
                                         seed=args.seed, workers=args.workers, maths=args.maths,
                                         scheduler=args.scheduler, all_runs_seconds=round(total_seconds, 1),
                                         figures_seconds=round(figures_seconds, 1),
                                         comparison_seconds=round(comparison_seconds, 1), comparison=compared),
                       args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
