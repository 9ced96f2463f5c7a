"""Choose the baselines' settings on a tuning seed: CMA-ES's step size and population, a DE's population, the pick.

    python benchmarks/tune_baselines.py --json docs/data/tune_baselines.json    # about 10 min on 2 cores
    python benchmarks/tune_baselines.py --trials 2 --out /tmp/tune              # a quicker look

Each setting runs ``experiment`` on the pendulum and the mountain car with the swarm's budget (the paper's
200 iterations at M = 1, 50 epochs at M = 30), ``--trials`` trials from the tuning seed (default 77; the
reported runs use 2009, so no reported trial is a tuning trial), re-tested on ``--retest`` trajectories
(default 100: the settings are compared, not reported). A setting's score on a benchmark is the mean over
trials of the final re-test metric (balancing steps, higher is better; steps to goal, lower is better);
the choice is the setting with the best mean rank over the two benchmarks (ties: the earlier in the grid).

1. CMA-ES: ``--sigma`` in :data:`SIGMAS` x ``--population`` in pycma's default (14 for the 30 parameters)
   and twice it; ``nevergrad:TwoPointsDE``: the registry's optimiser (population 30, one candidate at a
   time) and ``--population`` 10 and 90 (a generation per request). Both with the best-estimate pick,
   which does not change what the optimiser does and re-tests less.
2. At the chosen CMA-ES and DE settings, the other pick (the optimiser's own recommendation): the pick
   with the better mean rank over the four (method, benchmark) pairs is the default.

The JSON (``benchmarks/run_info.py``) has one row per (stage, setting, benchmark) and the choice;
``scripts/write_tables.py`` writes docs/baselines.md's table from it. The chosen values are the defaults
of ``mcsps_ros.core.baselines`` (``DEFAULT_SIGMA``, ``DEFAULT_CMA_POPULATION``, ``DEFAULT_PICK``); this
script says so if they differ.
"""

import argparse
import contextlib
import os
import sys
import time

import numpy as np

import run_info
from mcsps_ros.core import baselines
from mcsps_ros.reproduction import experiment
from mcsps_ros.reproduction.results import LOWER_IS_BETTER, PENDULUM_TARGET, load_results

SIGMAS = (0.1, 0.3, 0.5)
CMA_POPULATIONS = (None, 28)          # pycma's default (14 for n = 30), twice it
DE_POPULATIONS = (None, 10, 90)       # the registry's TwoPointsDE (30, sequential), 10 and 90 (generational)
BENCHMARKS = ("pendulum", "mountain_car")
DE = "nevergrad:TwoPointsDE"


def grid():
    """Stage 1: ``(name, method, extra experiment arguments)`` of every setting, in grid order."""
    out = []
    for sigma in SIGMAS:
        for population in CMA_POPULATIONS:
            out.append((f"cmaes_s{sigma:g}_p{population or 'default'}", "cmaes",
                        ["--sigma", str(sigma)] + ([] if population is None else ["--population", str(population)])))
    for population in DE_POPULATIONS:
        out.append((f"de_p{population or 'default'}", DE, [] if population is None else ["--population", str(population)]))
    return out


def score(path):
    """The final re-test metric of every trial of a results file, and the pendulum trials at 3000 at some row."""
    res = load_results(path)
    final = res.matrix("metric")[:, -1]
    _, traj = res.first_reaching(PENDULUM_TARGET)
    return final, int(np.isfinite(traj).sum())


def ranks(rows, names):
    """Mean rank per setting name over the benchmarks (1 = best), from the rows' mean final metric."""
    total = {n: 0.0 for n in names}
    for bench in BENCHMARKS:
        these = [r for r in rows if r["benchmark"] == bench and r["setting"] in names]
        sign = 1.0 if bench in LOWER_IS_BETTER else -1.0
        order = sorted(these, key=lambda r: (sign * r["final_mean"], names.index(r["setting"])))
        for k, r in enumerate(order):
            total[r["setting"]] += (k + 1) / len(BENCHMARKS)
    return total


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--trials", type=int, default=4, help="trials per setting and benchmark (default 4)")
    p.add_argument("--seed", type=int, default=77, help="the tuning seed (default 77; the reported runs use 2009)")
    p.add_argument("--retest", type=int, default=100, help="re-test trajectories per row (default 100)")
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    p.add_argument("--maths", choices=("libm", "vector"), default="vector")
    p.add_argument("--out", default="results/tune_baselines", help="directory for the results files")
    run_info.add_json_argument(p)
    args = p.parse_args(argv)
    if args.json == "-":
        with contextlib.redirect_stdout(sys.stderr):
            return tune(args, argv)
    return tune(args, argv)


def tune(args, argv):
    rows = []
    start = time.perf_counter()
    with (experiment.worker_pool(args.workers, args.maths) if args.workers > 1
          else contextlib.nullcontext()) as pool:
        def run(stage, name, method, extra):
            for bench in BENCHMARKS:
                argv_run = ["--benchmark", bench, "--method", method, "--trials", str(args.trials), "--retest",
                            str(args.retest), "--maths", args.maths, "--seed", str(args.seed)] + extra
                target = os.path.join(args.out, f"{name}_{bench}")
                config = experiment.make_config(experiment.build_parser().parse_args(argv_run + ["--out", target]))
                began = time.perf_counter()
                path, interrupted = experiment.run_experiment(config, args.seed, target, args.workers, False,
                                                              overwrite=True, pool=pool)
                if interrupted:
                    raise KeyboardInterrupt
                final, reached = score(path)
                res = load_results(path)
                row = {"stage": stage, "setting": name, "method": method, "experiment": extra,
                       "label": res.label, "benchmark": bench, "trials": len(final),
                       "final_mean": float(np.mean(final)), "final_median": float(np.median(final)),
                       "final_std": float(np.std(final)), "final_min": float(np.min(final)),
                       "final_max": float(np.max(final)), "wall_seconds": round(time.perf_counter() - began, 1)}
                if bench == "pendulum":
                    row["reached_3000"] = reached
                rows.append(row)
                print(f"{stage} {name:>22} {bench:>12}: final {row['final_mean']:7.1f} (median "
                      f"{row['final_median']:7.1f}, {row['final_min']:.1f} to {row['final_max']:.1f}), "
                      f"{row['wall_seconds']:.0f} s", flush=True)

        settings = grid()
        for name, method, extra in settings:
            run(1, name, method, extra + ["--pick", "estimate"])
        cma_names = [n for n, m, _ in settings if m == "cmaes"]
        de_names = [n for n, m, _ in settings if m == DE]
        cma_rank, de_rank = ranks(rows, cma_names), ranks(rows, de_names)
        cma_choice = min(cma_names, key=lambda n: (cma_rank[n], cma_names.index(n)))
        de_choice = min(de_names, key=lambda n: (de_rank[n], de_names.index(n)))
        chosen = {n: (m, e) for n, m, e in settings}
        for name in (cma_choice, de_choice):
            method, extra = chosen[name]
            run(2, name, method, extra + ["--pick", "recommendation"])
    # Stage 2: the pick's mean rank over the (method, benchmark) pairs, 1 = better of the two.
    pick_rank = {"estimate": 0.0, "recommendation": 0.0}
    for name in (cma_choice, de_choice):
        for bench in BENCHMARKS:
            pair = [r for r in rows if r["setting"] == name and r["benchmark"] == bench]
            sign = 1.0 if bench in LOWER_IS_BETTER else -1.0
            best = min(pair, key=lambda r: (sign * r["final_mean"], r["stage"]))
            for r in pair:
                pick = "estimate" if r["stage"] == 1 else "recommendation"
                pick_rank[pick] += (1 if r is best else 2) / 4
    pick = min(pick_rank, key=lambda k: (pick_rank[k], k != baselines.DEFAULT_PICK))
    cma_row = next(r for r in rows if r["setting"] == cma_choice)
    sigma = float(cma_row["experiment"][cma_row["experiment"].index("--sigma") + 1])
    population = (int(cma_row["experiment"][cma_row["experiment"].index("--population") + 1])
                  if "--population" in cma_row["experiment"] else None)
    de_row = next(r for r in rows if r["setting"] == de_choice)
    de_population = (int(de_row["experiment"][de_row["experiment"].index("--population") + 1])
                     if "--population" in de_row["experiment"] else None)
    choice = {"cmaes": {"setting": cma_choice, "sigma": sigma, "population": population,
                        "mean_rank": cma_rank[cma_choice]},
              "de": {"setting": de_choice, "method": DE, "population": de_population, "mean_rank": de_rank[de_choice]},
              "pick": pick, "pick_mean_rank": pick_rank,
              "cma_mean_ranks": cma_rank, "de_mean_ranks": de_rank}
    total = time.perf_counter() - start
    print(f"\nchoice: CMA-ES {cma_choice} (mean rank {cma_rank[cma_choice]:.1f}), DE {de_choice} (mean rank "
          f"{de_rank[de_choice]:.1f}), pick {pick} (mean ranks {pick_rank}); {total:.0f} s")
    defaults = (baselines.DEFAULT_SIGMA, baselines.DEFAULT_CMA_POPULATION, baselines.DEFAULT_PICK)
    if defaults != (sigma, population, pick):
        print(f"tune_baselines: mcsps_ros.core.baselines' defaults (sigma, population, pick) = {defaults} differ "
              f"from this choice {(sigma, population, pick)}", file=sys.stderr)
    if args.json:
        run_info.write(run_info.document("tune_baselines", rows, argv, seed=args.seed, trials=args.trials,
                                         retest=args.retest, workers=args.workers, maths=args.maths,
                                         choice=choice, all_runs_seconds=round(total, 1)), args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
