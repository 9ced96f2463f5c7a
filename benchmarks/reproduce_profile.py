"""Where the reduced reproduction's time goes, and the reproduction's cost before and after a change.

    python benchmarks/reproduce_profile.py --json docs/data/reproduce_profile.json
    python benchmarks/reproduce_profile.py --runs pendulum_gradient --repeat 2
    python benchmarks/reproduce_profile.py --compare BEFORE AFTER --paths mcsps_ros/core/gradient.py \\
        mcsps_ros/core/problems.py --rounds 2 --json docs/data/reproduce_compare.json

Phases (the default): each run of ``benchmarks/reproduce.py``'s reduced list (or ``--runs``) runs its first
lockstep group here, as a worker of ``reproduce.py`` runs it: the group ``experiment`` makes for the run's
trials on ``--workers`` workers (default 2), one numba thread, the worker's vector setting
(``--maths vector``, ``mcsps_ros.core.cpu``). CPU time is split by what it was spent on:

- ``training``: the rollouts of the training estimates (a lockstep round serves training and re-test rows
  in one call: its time is shared between them by their episode-steps); ``training_recorded`` is the
  part in recorded rollouts (the gradient's batches);
- ``retest``: the re-tests of the best, for the history;
- ``selection``: the final selection's race and confirmation (``--final-selection``);
- ``gradient``: the gradient's weights and scores (``PolicyGradient.batch_gradient``);
- ``other``: the rest: Python (swarm updates, requests, lockstep plumbing, fitness means).

A gradient run is profiled twice, ``current`` (:class:`~mcsps_ros.core.gradient.PolicyGradient`, recording
pool) and ``reference`` (:class:`~mcsps_ros.core.gradient.ReferencePolicyGradient`, fresh recording
arrays: the route before), alternately with ``--repeat``, and the two histories are compared.

Compare (``--compare BEFORE AFTER``): ``git archive`` extracts both commits into a work folder
(``--workdir``, default a new temporary one, removed at the end; given, its trees and their numba caches
are kept and reused). With ``--paths``, both trees are one commit (``--base``, default AFTER) with those
paths as BEFORE and as AFTER have them, so that only that change is measured, on the code of today.
Small ``experiment`` runs first compile each tree's kernels (untimed); then ``reproduce.py --quiet``
(``--only`` passed on) runs in each tree in turn, ``--rounds`` times (before, after; after, before; ...),
and the results files of every run are compared with the first BEFORE run's, wall times aside.
``--json`` writes either mode's document (``benchmarks/run_info.py``).
"""

import argparse
import contextlib
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time

import run_info

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
PHASES = ("training", "training_recorded", "retest", "selection", "gradient", "other")


# -- phases ----------------------------------------------------------------------------------------------------

class PhaseClock:
    """CPU seconds and episode-steps by phase, from wrappers around the rollouts and the gradient."""

    def __init__(self, retest_keys):
        self.retest_keys = retest_keys
        self.seconds = dict.fromkeys(PHASES, 0.0)
        self.steps = dict.fromkeys(("training", "training_recorded", "retest", "selection"), 0)
        self.in_selection = False

    def rollout(self, original):
        import numpy as np

        def timed(problem, params, episodes, key=0, record=False, starts=None, cutoffs=None):
            start = time.process_time()
            result = original(problem, params, episodes, key, record, starts, cutoffs)
            seconds = time.process_time() - start
            steps = result.steps.reshape(result.steps.shape[0], -1).sum(axis=1)
            if self.in_selection:
                self.seconds["selection"] += seconds
                self.steps["selection"] += int(steps.sum())
                return result
            keys = np.broadcast_to(np.asarray(key, dtype=np.uint64), steps.shape)
            retest = np.array([int(k) in self.retest_keys for k in keys])
            total = max(1, int(steps.sum()))
            for phase, rows in (("retest", retest), ("training", ~retest)):
                share = int(steps[rows].sum())
                self.seconds[phase] += seconds * share / total
                self.steps[phase] += share
                if phase == "training" and record:
                    self.seconds["training_recorded"] += seconds * share / total
                    self.steps["training_recorded"] += share
            return result

        return timed

    def selection(self, original):
        def timed(search, *args, **kwargs):
            self.in_selection = True
            try:
                return original(search, *args, **kwargs)
            finally:
                self.in_selection = False

        return timed

    def gradient(self, original):
        def timed(method, rollouts):
            start = time.process_time()
            try:
                return original(method, rollouts)
            finally:
                self.seconds["gradient"] += time.process_time() - start

        return timed


@contextlib.contextmanager
def patched(owner, name, wrapper):
    original = owner.__dict__[name]
    setattr(owner, name, wrapper(original))
    try:
        yield
    finally:
        setattr(owner, name, original)


def profile_group(name, run_argv, seed, workers, variant):
    """One row: the first lockstep group of run ``name`` in this process, its CPU time by phase, and its records."""
    from mcsps_ros.core import gradient, problems
    from mcsps_ros.core.search import MonteCarloSwarmPolicySearch, seed_streams
    from mcsps_ros.reproduction import experiment

    with tempfile.TemporaryDirectory() as out:
        args = experiment.build_parser().parse_args(run_argv + ["--seed", str(seed), "--out", out])
        config = experiment.make_config(args)
    group = list(range(min(config["trials"], experiment.default_lockstep(config["trials"], workers))))
    retest_keys = {seed_streams(experiment.trial_seed(seed, k))[2] for k in group}
    clock = PhaseClock(retest_keys)
    reference = variant == "reference"
    with contextlib.ExitStack() as stack:
        for cls in (problems._GibbsProblem, problems.AcrobotProblem):
            stack.enter_context(patched(cls, "rollout", clock.rollout))
        stack.enter_context(patched(MonteCarloSwarmPolicySearch, "final_selection", clock.selection))
        for cls in (gradient.PolicyGradient, gradient.ReferencePolicyGradient):
            stack.enter_context(patched(cls, "batch_gradient", clock.gradient))
        # The reference route: the plain gradient, and fresh recording arrays on the group's serving problem.
        stack.enter_context(patched(experiment, "PolicyGradient",
                                    lambda current: gradient.ReferencePolicyGradient if reference else current))
        stack.enter_context(patched(problems._GibbsProblem, "reuse_recording_buffers",
                                    lambda current: False if reference else current))
        wall, cpu = time.perf_counter(), time.process_time()
        records = experiment.run_trials_at(config, seed, group)
        wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    clock.seconds["other"] = cpu - sum(v for k, v in clock.seconds.items() if k not in ("other", "training_recorded"))
    row = {"run": name, "variant": variant, "trials": group, "cpu_seconds": round(cpu, 2),
           "wall_seconds": round(wall, 2), "phases": {k: round(v, 2) for k, v in clock.seconds.items()},
           "episode_steps": clock.steps}
    return row, json.dumps([_without_times(r) for r in records], sort_keys=True)  # as text: NaN equals NaN


def _without_times(record):
    return {k: v for k, v in record.items() if "seconds" not in k}


def phases(args):
    from mcsps_ros.core.cpu import wide_vector_environ

    if args.maths == "vector":  # before numba starts: the setting experiment gives its vector-maths workers
        os.environ.update(wide_vector_environ())
    import numba

    numba.set_num_threads(1)
    import reproduce

    runs = [(n, a) for n, a in reproduce.REDUCED if not args.runs or n in args.runs]
    unknown = set(args.runs or ()) - {n for n, _ in reproduce.REDUCED}
    if unknown:
        raise SystemExit(f"reproduce_profile: unknown run(s) {sorted(unknown)}; choose from "
                         f"{[n for n, _ in reproduce.REDUCED]}")
    rows = []
    for name, run_argv in runs:
        run_argv = run_argv + ["--maths", args.maths]
        gradient = "gradient" in run_argv
        variants = ["current", "reference"] if gradient else ["current"]
        for variant in variants:  # a short trial first, untimed: the kernels load (or compile) outside the figures
            profile_group(name, run_argv + ["--trials", "1", "--iterations", "2"], args.seed, args.workers, variant)
        histories = {}
        for k in range(args.repeat):
            for variant in variants if k % 2 == 0 else variants[::-1]:
                row, records = profile_group(name, run_argv, args.seed, args.workers, variant)
                histories.setdefault(variant, records)
                row["repeat"] = k
                rows.append(row)
                p = row["phases"]
                print(f"{name:18s} {variant:9s} cpu {row['cpu_seconds']:6.1f} s  wall {row['wall_seconds']:6.1f} s  "
                      + "  ".join(f"{ph} {p[ph]:.1f}" for ph in PHASES), file=sys.stderr, flush=True)
        if gradient:
            same = histories["current"] == histories["reference"]
            for row in rows:
                if row["run"] == name:
                    row["same_history"] = same
            print(f"{name}: the current and the reference route give {'the same' if same else 'DIFFERENT'} "
                  f"histories", file=sys.stderr)
    return run_info.document("reproduce_profile", rows, seed=args.seed, workers=args.workers, maths=args.maths)


# -- compare ---------------------------------------------------------------------------------------------------

def git(*argv, **kwargs):
    return subprocess.run(["git", *argv], cwd=ROOT, check=True, capture_output=True, **kwargs).stdout


def extract(commit, target, overlay=None, paths=()):
    """``commit``'s tree in ``target`` (kept if there already), with ``paths`` as commit ``overlay`` has them."""
    if os.path.isdir(target):
        return
    os.makedirs(target)
    subprocess.run(["tar", "-x", "-C", target], input=git("archive", "--format=tar", commit), check=True)
    for path in paths:
        with open(os.path.join(target, path), "wb") as f:
            f.write(git("show", f"{overlay}:{path}"))


def results_of(out):
    """``{run: its trial records without wall times, by trial}`` of a reproduce.py output folder."""
    found = {}
    for run in sorted(os.listdir(out)):
        path = os.path.join(out, run, "results.jsonl")
        if not os.path.exists(path):
            continue
        with open(path, encoding="utf-8") as f:
            trials = [json.loads(line) for line in f if line.strip()]
        found[run] = sorted((json.dumps(_without_times(t), sort_keys=True) for t in trials if t.get("kind") == "trial"))
    return found


def reproduce_in(tree, out, only):
    """Run the tree's ``benchmarks/reproduce.py --quiet --json`` into ``out``; its JSON document, its wall time
    and the CPU time of it and its worker processes (s)."""
    env = dict(os.environ, PYTHONPATH=tree)
    doc = os.path.join(out, "reproduce.json")
    argv = [sys.executable, os.path.join(tree, "benchmarks", "reproduce.py"), "--quiet", "--json", doc,
            "--out", out] + (["--only", *only] if only else [])
    start, cpu = time.perf_counter(), _children_cpu()
    done = subprocess.run(argv, cwd=tree, env=env, capture_output=True, text=True)
    seconds, cpu = time.perf_counter() - start, _children_cpu() - cpu
    if done.returncode != 0:
        raise SystemExit(f"reproduce_profile: reproduce.py in {tree} exited {done.returncode}: "
                         f"{done.stderr.strip().splitlines()[-1:]}")
    with open(doc, encoding="utf-8") as f:
        return json.load(f), seconds, cpu


def _children_cpu():
    # User and system time of every finished descendant: reproduce.py, and its pool's workers, which it joins.
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def compare(args):
    before, after = (git("rev-parse", "--short", c, text=True).strip() for c in args.compare)
    workdir = args.workdir
    paths = tuple(args.paths or ())
    if paths:
        base = git("rev-parse", "--short", args.base or after, text=True).strip()
        labels = {"before": f"{base} with {before}'s {', '.join(paths)}", "after": f"{base} with {after}'s"}
        trees = {side: os.path.join(workdir, f"{base}+{commit}") for side, commit in (("before", before),
                                                                                     ("after", after))}
        extract(base, trees["before"], before, paths)
        extract(base, trees["after"], after, paths)
    else:
        labels = {"before": before, "after": after}
        trees = {"before": os.path.join(workdir, before), "after": os.path.join(workdir, after)}
        extract(before, trees["before"])
        extract(after, trees["after"])
    for side in ("before", "after"):
        warm_up(trees[side], os.path.join(workdir, f"warm_up_{side}"))
    rows, found = [], []
    for k in range(1, args.rounds + 1):
        for side in ("before", "after") if k % 2 else ("after", "before"):
            out = os.path.join(workdir, f"out_{side}_{k}")
            load = os.getloadavg()[0]
            doc, seconds, cpu = reproduce_in(trees[side], out, args.only)
            walls = ", ".join(f"{r['run']} {r['wall_seconds']:.1f}" for r in doc["rows"])
            print(f"round {k} {side:6s}: all runs {doc['all_runs_seconds']:.1f} s, process {seconds:.1f} s, CPU "
                  f"{cpu:.1f} s, load {load:.1f} ({walls})", file=sys.stderr, flush=True)
            found.append(results_of(out))
            rows.append({"round": k, "side": side, "code": labels[side],
                         "all_runs_seconds": doc["all_runs_seconds"], "process_seconds": round(seconds, 1),
                         "cpu_seconds": round(cpu, 1), "load_before": round(load, 1),
                         "runs": {r["run"]: r["wall_seconds"] for r in doc["rows"]}})
    reference = found[[r["side"] for r in rows].index("before")]
    for row, results in zip(rows, found):
        row["same_results"] = results == reference  # every trial record, wall times aside
    return run_info.document("reproduce_compare", rows, before=labels["before"], after=labels["after"],
                             only=args.only or None, rounds=args.rounds)


# Small runs that compile (into a tree's numba cache, with the workers' vector setting) the kernels of every
# kind reproduce.py's runs use, so that no timed run compiles: lanes and one episode at a time, recorded or not.
WARM_UP = (["--benchmark", "pendulum", "--final-selection"], ["--benchmark", "pendulum", "--method", "gradient"],
           ["--benchmark", "mountain_car"], ["--benchmark", "mountain_car", "--method", "gradient"],
           ["--benchmark", "acrobot"])


def warm_up(tree, out):
    env = dict(os.environ, PYTHONPATH=tree)
    for k, argv in enumerate(WARM_UP):
        small = ["--trials", "4", "--iterations", "3", "--retest", "20", "--maths", "vector", "--workers", "2"]
        done = subprocess.run([sys.executable, "-m", "mcsps_ros.reproduction.experiment", *argv, *small, "--quiet",
                               "--overwrite", "--out", os.path.join(out, str(k))], cwd=tree, env=env,
                              capture_output=True, text=True)
        if done.returncode != 0:
            raise SystemExit(f"reproduce_profile: the warm-up {' '.join(argv)} in {tree} exited {done.returncode}: "
                             f"{done.stderr.strip().splitlines()[-1:]}")


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--runs", nargs="+", help="phases: only these runs of reproduce.py's reduced list")
    p.add_argument("--repeat", type=int, default=1, help="phases: profile each run this many times (alternating "
                                                         "the gradient's two routes)")
    p.add_argument("--workers", type=int, default=2, help="phases: the workers whose lockstep group is profiled")
    p.add_argument("--seed", type=int, default=2009, help="phases: reproduce.py's run seed")
    p.add_argument("--maths", choices=("libm", "vector"), default="vector")
    p.add_argument("--compare", nargs=2, metavar=("BEFORE", "AFTER"), help="run reproduce.py at two commits")
    p.add_argument("--paths", nargs="+", help="compare: only these paths differ between the two trees")
    p.add_argument("--base", help="compare with --paths: the commit of every other file (default AFTER)")
    p.add_argument("--only", nargs="+", help="compare: reproduce.py --only")
    p.add_argument("--rounds", type=int, default=2, help="compare: timed runs per commit, interleaved")
    p.add_argument("--workdir", help="compare: where the trees and outputs go (reused if given)")
    run_info.add_json_argument(p)
    args = p.parse_args(argv)
    if args.repeat < 1 or args.rounds < 1:
        p.error("--repeat and --rounds must be >= 1")
    if args.compare:
        own = args.workdir is None
        args.workdir = None if own else os.path.abspath(args.workdir)
        if own:
            args.workdir = tempfile.mkdtemp(prefix="reproduce_compare_")
        try:
            doc = compare(args)
        finally:
            if own:
                shutil.rmtree(args.workdir, ignore_errors=True)
    else:
        doc = phases(args)
    if args.json:
        run_info.write(doc, args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
