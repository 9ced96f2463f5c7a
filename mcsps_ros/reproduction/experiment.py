"""``experiment``: N independent trials of the paper's protocol, in parallel, into one results file.

Protocol (``docs/algorithm.md``, "Protocol of the paper's
figures"): each trial runs MCSPS (or the policy gradient of
:mod:`mcsps_ros.core.gradient`) from its own seed for a number of iterations and
re-tests the best on fresh trajectories after every iteration. Defaults are
the paper's, per benchmark:

=============  ======  ==========  ===  =======
benchmark      trials  iterations  M    re-test
=============  ======  ==========  ===  =======
pendulum       1000    200         1    500     (Fig. 1)
mountain_car   1000    50          30   1000    (Fig. 2a)
acrobot        300     4000        1    1       (Fig. 3b; deterministic)
=============  ======  ==========  ===  =======

The gradient method's defaults: 20,000 steps of N = 10 trajectories (the
paper's 200,000-trajectory budget), re-tested every 10 steps.

The baselines (``--method cmaes``, ``nevergrad:NAME``, ``random``;
:mod:`mcsps_ros.core.baselines`, ``docs/baselines.md``; the baselines extra)
get the swarm's budget: ``--iterations`` and ``--trajectories`` are the
swarm's (defaults as above), the method may use the training trajectories the
swarm uses for them, and each history row is the policy the method reports at
the swarm's trajectory count of that iteration, re-tested as the swarm's best.

``--gym ENV_ID`` (instead of ``--benchmark``) runs the swarm on a Gymnasium
environment (:mod:`mcsps_ros.core.gym_problem`, ``docs/gym.md``): 10 trials
of 50 iterations, M = 1, re-tests on 100 episodes unless told otherwise; the
results file's benchmark is ``gym``, its ``problem`` the environment and policy.

``--benchmark NAME`` of a plug-in plant (:mod:`mcsps_ros.core.plugins`,
``docs/own_plant.md``): 10 trials, the iterations, M, re-test and swarm size
of the plug-in's protocol; workers find it through its entry point (an
installed package), and its kernels compile in this process first.

Seeds: trial k uses the k-th child of ``SeedSequence(seed)``, so a trial's
result does not depend on how many trials run, in which order, or where.

Lockstep (``--lockstep K``): a worker advances a group of up to K trials
together (:mod:`mcsps_ros.core.lockstep`). Each round, the rollouts every live
trial waits on (a swarm particle and its personal best, a gradient batch, a
re-test) go to the kernels in one call, each row with its own trial's
rollout key; each trial gets its own rows back. Alone, the asynchronous
swarm's calls hold 1-2 episodes; in a group of K they hold K-2K and run in
the lane kernels (``docs/kernels.md``). A trial gives the same record in any
group (wall times aside): :func:`trial_requests` is the one definition of a
trial, which :func:`run_trial_at` runs alone. Trials leave their group when
they end (``--stop-at``); the group's records are written when its last
trial ends. ``--lockstep 1`` runs every trial alone; the default gives every
worker at least 2 groups (so the end of a run stays balanced and an
interrupt loses little) of at most 64 trials.

Looking ahead (``--ahead D``): each swarm asks for up to D particles of
its sweep at once and keeps those whose move would have been the same one
at a time (:meth:`mcsps_ros.core.swarm.ParticleSwarm.ask`); the history is the
same for any D, the rounds hold up to D times more episodes. Default
(:func:`default_ahead`): the whole sweep on the deterministic acrobot, up to
4 particles on noisy problems when the round would be small.

Trials run in worker processes (one numba thread each), or with
``--scheduler tcp://HOST:8786`` on the workers of a running Dask cluster
(``pip install 'mcsps_ros[cluster]'`` on every machine; one task per lockstep
group); Ctrl-C stops the run, keeps every finished trial (every finished
group's trials) in the results file and exits with status 130.
``--resume OUT`` continues an interrupted results file: same options as
the run that made it (``--trials`` may grow), finished trials kept, missing
ones run.
"""

if __name__ == "__main__":  # python -m: the signal handler goes in before the imports below
    from mcsps_ros.entry import experiment as _entry

    raise SystemExit(_entry())


import argparse
import contextlib
import multiprocessing
import multiprocessing.synchronize
import os
import signal
import sys
import threading
import time
import uuid

import numpy as np

from .. import stopping
from ..core import baselines, warmup
from ..core.cpu import wide_vector_environ
from ..core.gradient import DEFAULT_BATCH, DEFAULT_DISCOUNT, DEFAULT_LEARNING_RATE, DEFAULT_RETEST_EVERY, PolicyGradient
from ..core.gym_problem import DEFAULT_BOUND, DEFAULT_CENTRES, FAMILIES, GYM_PROTOCOL, GymError, GymProblem
from ..core.lockstep import run_lockstep
from ..core import plugins
from ..core.problems import MATHS, PENDULUM_FITNESS_MODES, PROBLEMS, make_problem
from ..core.search import MonteCarloSwarmPolicySearch, default_ahead as search_default_ahead
from ..core.swarm import PERSONAL_BEST_MODES, UPDATES
from .results import FILENAME, ResultsWriter, format_headline, headline, load_results, read_for_resume, torn_note

TRIALS = {"pendulum": 1000, "mountain_car": 1000, "acrobot": 300}
GYM = "gym"  # the benchmark name of a --gym run's configuration
GYM_TRIALS = 10
PLUGIN_TRIALS = 10  # a plug-in plant's default trials
GRADIENT_ITERATIONS = 20000
METHODS = ("swarm", "gradient")
LOCKSTEP_MAX = 64  # default cap on the trials of one lockstep group (see default_lockstep)
LOCKSTEP_GROUPS_PER_WORKER = 2  # default least number of lockstep groups per worker (see default_lockstep)


KNOWN_METHODS = METHODS + (baselines.CMAES, baselines.RANDOM, baselines.NEVERGRAD + "NAME")


def method_name(text):
    """``--method``'s value, checked (a nevergrad name against its registry); argparse's error if unknown."""
    if text in METHODS:
        return text
    if not baselines.is_baseline(text):
        raise argparse.ArgumentTypeError(f"unknown method {text!r}; choose one of {', '.join(KNOWN_METHODS)}")
    try:
        return baselines.check_method_name(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"{exc}; methods: {', '.join(KNOWN_METHODS)}") from None
    except baselines.MissingExtra:
        return text  # said in one line by main(), where the method is built


def build_parser():
    p = argparse.ArgumentParser(prog="experiment", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    problem = p.add_mutually_exclusive_group()
    # No default here (make_config sets pendulum): argparse then sees any --benchmark next to --gym.
    problem.add_argument("--benchmark", type=plugins.benchmark_name, metavar="NAME",
                         help=f"one of {sorted(PROBLEMS)} or an installed plug-in plant (docs/own_plant.md; "
                              f"default pendulum)")
    problem.add_argument("--gym", metavar="ENV_ID",
                         help="run the swarm on this Gymnasium environment instead of a benchmark (a Box "
                              "observation, Discrete or Box actions; needs the gym extra; docs/gym.md)")
    p.add_argument("--gym-policy", choices=FAMILIES, help="--gym: linear (default) or rbf policy")
    p.add_argument("--gym-centres", type=int, metavar="K",
                   help=f"--gym-policy rbf: centres per observation dimension (default {DEFAULT_CENTRES})")
    p.add_argument("--method", default="swarm", type=method_name, metavar="METHOD",
                   help=f"{', '.join(KNOWN_METHODS)} (NAME: an optimiser of nevergrad's registry, e.g. "
                        f"{', '.join(baselines.NEVERGRAD_EXAMPLES)}; the baselines need the baselines extra: "
                        f"{baselines.EXTRA})")
    p.add_argument("--trials", type=int, help="independent trials (paper: 1000 / 1000 / 300)")
    p.add_argument("--iterations", type=int,
                   help="swarm sweeps (paper: 200 / 50 / 4000) or gradient steps (default 20000)")
    p.add_argument("--trajectories", type=int,
                   help="M, trajectories per fitness estimate (paper: 1 / 30 / 1); gradient: batch N (10)")
    p.add_argument("--retest", type=int, help="fresh trajectories to re-test the best (paper: 500 / 1000 / 1)")
    p.add_argument("--seed", type=int, default=0, help="run seed; trial k uses SeedSequence(seed).spawn()[k]")
    p.add_argument("--out", help=f"output directory (gets {FILENAME})")
    p.add_argument("--overwrite", action="store_true", help="replace an existing results file")
    p.add_argument("--resume", metavar="OUT",
                   help="continue the interrupted results file in OUT: give the options of the run that made it "
                        "(--trials may grow); its finished trials are kept, the missing ones run")
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1,
                   help="parallel trials (default: all cores; 1 runs in this process; ignored with --scheduler)")
    p.add_argument("--lockstep", type=int, metavar="K",
                   help="advance up to K trials of a worker together, their rollouts in one kernel call per "
                        "round (same results as alone; 1: each trial alone; default: at least 2 groups per "
                        f"worker, at most {LOCKSTEP_MAX} trials each)")
    p.add_argument("--ahead", type=int, metavar="D",
                   help="swarm: ask for up to D particles of a sweep at once, each moved as if the ones before "
                        "it change nothing it reads, and redo those that would have moved otherwise (same results "
                        "for any D; larger rollout batches, fewer rounds; default: the whole sweep on "
                        "deterministic problems, a few particles on noisy ones)")
    p.add_argument("--scheduler", metavar="tcp://HOST:8786",
                   help="run the trials on the workers of this Dask scheduler instead of local processes "
                        "(needs the cluster extra: pip install 'mcsps_ros[cluster]', on every machine)")
    p.add_argument("--stop-at", type=float,
                   help="end a trial once its re-test metric reaches this value (e.g. 3000 for the pendulum)")
    p.add_argument("--fitness", choices=PENDULUM_FITNESS_MODES,
                   help="pendulum fitness: per_step (authors' code, default) or sum (paper's eq. 4)")
    p.add_argument("--maths", choices=MATHS,
                   help="exp/sin/cos of the rollouts: libm (default; the results of every release) or vector "
                        "(SIMD lane kernels, all three benchmarks; a different, equally reproducible history: "
                        "docs/kernels.md)")
    p.add_argument("--final-selection", action="store_true",
                   help="swarm: after each trial, re-test the personal bests tied with (or close to) the best on "
                        "fresh re-test trajectories and record the one that does best (the paper's pick stays "
                        "in the history; default off)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    s = p.add_argument_group("swarm")
    s.add_argument("--swarm-size", type=int, help="particles (default 25, or the plug-in's)")
    s.add_argument("--topology", default="von_neumann", choices=("von_neumann", "ring", "global"))
    s.add_argument("--update", default="asynchronous", choices=UPDATES)
    s.add_argument("--personal-best", default="reestimate", choices=PERSONAL_BEST_MODES)
    b = p.add_argument_group("baselines (cmaes, nevergrad:NAME, random)")
    b.add_argument("--population", type=int, metavar="P",
                   help="cmaes: the population (default pycma's, 4 + 3 ln n); nevergrad: the optimiser's popsize "
                        "(DE, PSO and other families that have one), asked P at a time (num_workers = P; default: "
                        "the registry's optimiser, one at a time)")
    b.add_argument("--sigma", type=float, default=baselines.DEFAULT_SIGMA,
                   help="cmaes: initial step size as a fraction of the parameter box's width (default %(default)s)")
    b.add_argument("--pick", choices=baselines.PICKS, default=baselines.DEFAULT_PICK,
                   help="the policy a baseline reports and re-tests: its own recommendation (CMA-ES's mean, "
                        "nevergrad's recommend(); random search: its best estimate) or the candidate with the "
                        "best estimate so far (default %(default)s)")
    g = p.add_argument_group("gradient")
    g.add_argument("--learning-rate", type=float, default=DEFAULT_LEARNING_RATE)
    g.add_argument("--discount", type=float, default=DEFAULT_DISCOUNT, help="forgetting factor gamma in (0, 1]")
    g.add_argument("--retest-every", type=int, default=DEFAULT_RETEST_EVERY, help="gradient steps per re-test")
    return p


def gym_config(args):
    """The problem options of ``--gym`` (``None`` without it); ``ValueError`` for a misplaced gym option."""
    if args.gym is None:
        for name in ("gym_policy", "gym_centres"):
            if getattr(args, name) is not None:
                raise ValueError(f"--{name.replace('_', '-')} applies to --gym only")
        return None
    family = args.gym_policy or "linear"
    if args.gym_centres is not None and family != "rbf":
        raise ValueError("--gym-centres applies to --gym-policy rbf only")
    if args.gym_centres is not None and args.gym_centres < 1:
        raise ValueError(f"--gym-centres must be >= 1, got {args.gym_centres}")
    if args.fitness is not None or args.maths is not None:
        raise ValueError(f"--{'fitness' if args.fitness is not None else 'maths'} applies to the built-in "
                         f"benchmarks only, not --gym")
    if args.method == "gradient":
        raise ValueError("the gradient method needs a Gibbs policy: --gym runs the swarm")
    return {"env_id": args.gym, "family": family,
            "centres": DEFAULT_CENTRES if args.gym_centres is None else args.gym_centres, "bound": DEFAULT_BOUND}


def make_config(args):
    """The full configuration dict of a run from parsed arguments; ``ValueError`` on bad input (a
    :class:`~mcsps_ros.core.gym_problem.GymError` for an environment that cannot be used)."""
    if args.benchmark is None:
        args.benchmark = "pendulum"
    gym = gym_config(args)
    if gym is None and not plugins.is_benchmark(args.benchmark):
        raise ValueError(plugins.unknown_benchmark(args.benchmark))
    plugin = gym is None and args.benchmark not in PROBLEMS
    iterations, m, retest, size = plugins.protocol(args.benchmark) if gym is None else (*GYM_PROTOCOL, 25)
    if args.swarm_size is None:
        args.swarm_size = size
    if args.method == "gradient":
        if args.benchmark == "acrobot" or plugin:
            raise ValueError("the gradient method needs a Gibbs policy: use pendulum or mountain_car")
        iterations, m = GRADIENT_ITERATIONS, DEFAULT_BATCH
    config = {
        "benchmark": args.benchmark if gym is None else GYM, "method": args.method,
        "trials": (TRIALS.get(args.benchmark, PLUGIN_TRIALS) if gym is None else GYM_TRIALS) if args.trials is None
        else args.trials,
        "iterations": iterations if args.iterations is None else args.iterations,
        "trajectories": m if args.trajectories is None else args.trajectories,
        "retest": retest if args.retest is None else args.retest,
        "stop_at": args.stop_at,
        "final_selection": bool(args.final_selection),
        "problem": gym if gym is not None else {**({} if args.fitness is None else {"fitness": args.fitness}),
                                                **({} if args.maths is None else {"maths": args.maths})},
        "swarm": {"size": args.swarm_size, "topology": args.topology, "update": args.update,
                  "personal_best": args.personal_best},
        "gradient": {"learning_rate": args.learning_rate, "discount": args.discount,
                     "retest_every": args.retest_every},
    }
    if plugin:  # what the headline calls the metric (the results file is read without the plug-in)
        config["metric"] = plugins.find_plant(args.benchmark).metric
    if baselines.is_baseline(args.method):
        config["baseline"] = {"population": args.population, "sigma": args.sigma, "pick": args.pick}
    elif args.population is not None:
        raise ValueError("--population applies to the baselines (cmaes, nevergrad:NAME) only")
    if args.final_selection and args.method == "gradient":
        raise ValueError("--final-selection applies to the swarm and the baselines only")
    if args.fitness is not None and args.benchmark != "pendulum":
        raise ValueError("--fitness applies to the pendulum only")
    for name in ("trials", "trajectories", "retest"):
        if config[name] < 1:
            raise ValueError(f"--{name} must be >= 1, got {config[name]}")
    if config["iterations"] < 0:
        raise ValueError(f"--iterations must be >= 0, got {config['iterations']}")
    if args.workers < 1:
        raise ValueError(f"--workers must be >= 1, got {args.workers}")
    if args.lockstep is not None and args.lockstep < 1:
        raise ValueError(f"--lockstep must be >= 1, got {args.lockstep}")
    if args.ahead is not None and args.ahead < 1:
        raise ValueError(f"--ahead must be >= 1, got {args.ahead}")
    # Build everything once here so that bad options fail before any worker starts.
    build_method(config, trial_seeds(args.seed, 1)[0])
    return config


def trial_seed(seed, index):
    """Seed of trial ``index``: 128 bits of the index-th child of ``SeedSequence(seed)``, as a list of ints.

    The child is built from (seed, index) alone (``spawn_key=(index,)`` is what
    ``spawn`` gives its index-th child), so any process on any machine gets it
    without the others. (``MonteCarloSwarmPolicySearch`` feeds its seed to
    ``SeedSequence``, which takes ints or lists of ints but not a ``SeedSequence``.)
    """
    return [int(x) for x in np.random.SeedSequence(seed, spawn_key=(index,)).generate_state(4)]


def trial_seeds(seed, n):
    """:func:`trial_seed` of trials 0 .. n-1."""
    return [trial_seed(seed, k) for k in range(n)]


def build_problem(config):
    """The problem of ``config``: its benchmark with its options, or (benchmark ``gym``) a :class:`GymProblem`."""
    if config["benchmark"] == GYM:
        return GymProblem(**config["problem"])
    return make_problem(config["benchmark"], **config["problem"])


def build_method(config, seed, ahead=None):
    """The search of one trial: a swarm search (asking ``ahead`` particles at once), a :class:`PolicyGradient`
    or a baseline (:func:`mcsps_ros.core.baselines.make_baseline`, on the swarm's budget and checkpoints)."""
    problem = build_problem(config)
    if baselines.is_baseline(config["method"]):
        b, sw = config["baseline"], config["swarm"]
        return baselines.make_baseline(config["method"], problem, seed=seed, trajectories=config["trajectories"],
                                       retest_trajectories=config["retest"], population=b["population"],
                                       sigma=b["sigma"], pick=b["pick"], swarm_size=sw["size"],
                                       personal_best=sw["personal_best"])
    if config["method"] == "gradient":
        g = config["gradient"]
        return PolicyGradient(problem, seed=seed, batch=config["trajectories"],
                              retest_trajectories=config["retest"], learning_rate=g["learning_rate"],
                              discount=g["discount"], retest_every=g["retest_every"])
    return MonteCarloSwarmPolicySearch(problem, seed=seed, trajectories=config["trajectories"],
                                       retest_trajectories=config["retest"], ahead=ahead, **config["swarm"])


def trial_requests(config, index, seed, ahead=None):
    """Trial ``index`` from ``seed`` as a request generator (:mod:`mcsps_ros.core.lockstep`); returns its record.

    The one definition of a trial: :func:`run_trial` drives it alone, :func:`run_trials` with others in
    lockstep, to the same record (wall times aside). See :mod:`mcsps_ros.reproduction.results` for the record.
    """
    start = time.perf_counter()
    method = build_method(config, seed, ahead)
    initial = []
    stop_at = config["stop_at"]

    def callback(record):
        if not initial:
            initial.append(method.best()[0])
        return not (stop_at is not None and record.best_metric >= stop_at)

    history = yield from method.requests(config["iterations"], callback)
    extra = {}
    if baselines.is_baseline(config["method"]):
        extra["method_settings"] = method.settings()  # as in force: the libraries' defaults resolved
    if config.get("final_selection"):
        # After the search and its re-tests: the history is the paper's pick, unchanged. (Its batches are
        # large already: it runs alone, in this trial's last round.)
        extra["final_selection"] = method.final_selection().as_dict()
    return {"trial": index, "seed": seed,
            "iteration": [r.iteration for r in history], "estimate": [r.best_estimate for r in history],
            "metric": [r.best_metric for r in history], "trajectories": [r.trajectories_used for r in history],
            "seconds": [r.seconds for r in history], "stopped_early": history[-1].iteration < config["iterations"],
            "initial_best": initial[0].tolist(), "final_best": method.best()[0].tolist(),
            **extra, "wall_seconds": time.perf_counter() - start}


def run_trials(config, trials, ahead=None):
    """Records of ``trials`` (a list of ``(index, seed)``) run in lockstep, in that order.

    One kernel call per round serves every live trial's next rollouts (:func:`mcsps_ros.core.lockstep.run_lockstep`);
    each record is the one the trial gives alone, for any ``ahead`` (swarm particles asked at once; default
    :func:`default_ahead`). A record's ``seconds`` and ``wall_seconds`` are the group's wall time over that
    trial's iterations.
    """
    problem = build_problem(config)
    if ahead is None:
        ahead = default_ahead(config, problem, len(trials))
    return run_lockstep([trial_requests(config, index, seed, ahead) for index, seed in trials], problem)


def run_trial(config, index, seed, ahead=None):
    """Run one trial alone; return its results-file record (see :mod:`mcsps_ros.reproduction.results`)."""
    return run_trials(config, [(index, seed)], ahead)[0]


class RequestError(ValueError):
    """A run that cannot start as asked (existing file, nothing to resume, other configuration, no cluster)."""


def _one_thread():
    import numba

    numba.set_num_threads(1)  # one trial per core: no oversubscription


_sigterm_seen = False  # a pool worker's first SIGTERM raises; the copy forwarded to the main thread does not
# multiprocessing's Lock.__enter__ and __exit__ are Python functions around the C acquire and release: raised
# inside them (at the acquire's return, or before the release), SystemExit leaves the with statement with the
# lock still taken. The result queue's lock is shared with the parent, whose Pool.terminate() then waits
# forever for its task thread (a whole-suite run hung so).
_LOCK_FRAMES = (multiprocessing.synchronize.SemLock.__enter__.__code__,
                multiprocessing.synchronize.SemLock.__exit__.__code__)


def _exit_on_sigterm(signum, frame):
    global _sigterm_seen
    if _sigterm_seen:
        return
    _sigterm_seen = True
    if frame is not None and frame.f_code in _LOCK_FRAMES:
        lock = frame.f_locals.get("self")
        if lock is not None and lock._semlock._is_mine():  # taken by this thread: the with will not release it
            lock._semlock.release()
    raise SystemExit(128 + signum)


def _forward_sigterm_to_main_thread():
    """Send the main thread a SIGTERM of its own whenever the process gets one.

    The kernel hands a process's signal to any thread that does not block it, numba's and the BLAS's
    included. Python runs its handler in the main thread only, once that thread is back in the interpreter:
    a main thread blocked in a semaphore (a pool worker waiting for the task queue's lock, which the parent
    holds while it ends the pool) is not woken, and Pool.terminate() waits for it forever. Whatever thread
    takes the signal, its C handler writes the signal's number to the wakeup fd; this thread reads it and
    signals the main thread itself, which interrupts the wait.
    """
    read_end, write_end = os.pipe()
    os.set_blocking(write_end, False)
    signal.set_wakeup_fd(write_end, warn_on_full_buffer=False)
    main = threading.main_thread().ident

    def forward():
        while True:
            if signal.SIGTERM in os.read(read_end, 64):
                signal.pthread_kill(main, signal.SIGTERM)

    threading.Thread(target=forward, name="sigterm-to-main-thread", daemon=True).start()


def _worker_init():
    # Ctrl-C reaches the whole process group; only the parent handles it, then ends the workers.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    # Pool.terminate() ends the workers with SIGTERM. Killed outright, a worker that was inside the result
    # queue's put (it holds the queue's lock, shared with the parent's task thread) never releases it, and
    # terminate() then waits forever for that thread (seen under a busy loop, where a worker is often
    # preempted holding the lock). As an exception, the signal unwinds the put, which releases the lock.
    signal.signal(signal.SIGTERM, _exit_on_sigterm)
    _forward_sigterm_to_main_thread()
    _one_thread()


def run_trial_at(config, seed, index, ahead=None):
    """Trial ``index`` of the run of ``config`` from ``seed``: the one function every route calls.

    Local pool, this process and Dask workers all run this (through :func:`run_trials_at`), so a
    trial's result cannot depend on the route.
    """
    return run_trials_at(config, seed, [index], ahead)[0]


def run_trials_at(config, seed, indices, ahead=None):
    """Records of the trials ``indices`` of the run of ``config`` from ``seed``, in lockstep, in that order.

    Each record is :func:`run_trial_at`'s for its index (the group changes only the batching).
    """
    _one_thread()  # a Dask worker runs no initializer of ours
    return run_trials(config, [(index, trial_seed(seed, index)) for index in indices], ahead)


def lockstep_groups(indices, size):
    """``indices`` in consecutive groups of at most ``size`` trials (the last may be smaller)."""
    indices = list(indices)
    return [indices[k:k + size] for k in range(0, len(indices), size)]


def default_lockstep(trials, workers):
    """K of ``--lockstep`` when not given: at least 2 groups per worker, at most :data:`LOCKSTEP_MAX` trials.

    Larger groups fill the lane kernels (a round of the asynchronous swarm asks 1-2 episodes per trial);
    more than one group per worker keeps the workers busy to the end of a run (a group ends with its
    slowest trial) and an interrupt loses less. On the reduced pendulum run groups of 3 (rounds of 3-6
    episodes, under the lane kernel's 8) took about 1.6 times as long as groups of 5 (this default), one
    group of 10 per worker a little less (docs/performance.md, "Lockstep groups").
    Runs of up to 2 trials per worker run one trial per group, as before lockstep.
    The number of groups is a multiple of the workers and the groups are as equal as they can be: 300
    trials on 2 workers make 6 groups of 50 (3 per worker), not 64, 64, 64, 64 and 44, which kept one
    worker busy for 172 trials' worth against 128 (the paper's acrobot run, whose trials all take as long).
    """
    workers = max(1, workers)
    groups = max(LOCKSTEP_GROUPS_PER_WORKER * workers, -(-trials // LOCKSTEP_MAX))
    groups = -(-groups // workers) * workers
    return max(1, -(-trials // groups))


def default_ahead(config, problem, group):
    """D of ``--ahead`` when not given, for a lockstep group of ``group`` trials of ``config`` on ``problem``.

    :func:`mcsps_ros.core.search.default_ahead` with the group's trials as its runs (1 for the gradient,
    which asks for no particles): the whole sweep on the acrobot, up to 4 particles on noisy problems.
    """
    if config["method"] != "swarm":
        return 1
    sw = config["swarm"]
    return search_default_ahead(problem, config["trajectories"], sw["size"], sw["update"], sw["personal_best"],
                                runs=group)


def _run_group(job):
    return run_trials_at(*job)


def worker_pool(workers, maths=None):
    """A pool of ``workers`` trial processes for ``maths`` (a problem's ``maths``), for :func:`run_experiment`.

    ``run_experiment(..., pool=...)`` runs its trials on it instead of starting a pool of its own, so that
    several runs of the same maths (``benchmarks/reproduce.py``) start their workers, import numba and
    load the compiled kernels once. Close it (it is a context manager) when done.
    """
    # spawn, not fork: a forked child of a process that has started numba's threads can hang.
    with _environ(wide_vector_environ() if maths == "vector" else {}):
        return multiprocessing.get_context("spawn").Pool(workers, initializer=_worker_init)  # workers start here


def _local_results(config, seed, indices, workers, lockstep=1, ahead=None, pool=None):
    """Results of the trials ``indices`` as their groups of ``lockstep`` finish, from local processes (or this one).

    On ``pool`` (:func:`worker_pool`) if given, else on a pool of ``workers`` of its own (none for 1
    worker). Closed before the end (an interrupt), it ends the pool: no group goes on running.
    """
    jobs = [(config, seed, group, ahead) for group in lockstep_groups(indices, lockstep)]
    if pool is None and workers == 1:
        for job in jobs:
            yield from _run_group(job)
        return
    own = pool is None
    if own:
        pool = worker_pool(workers, config["problem"].get("maths"))
    finished = False
    try:
        for group in pool.imap_unordered(_run_group, jobs):
            yield from group
        finished = True
    finally:
        if own or not finished:
            pool.terminate()


@contextlib.contextmanager
def _environ(extra):
    """``os.environ`` with ``extra`` added, for processes started inside; restored after."""
    saved = {name: os.environ.get(name) for name in extra}
    os.environ.update(extra)
    try:
        yield
    finally:
        for name, value in saved.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value


def connect(address):
    """A Dask client of the scheduler at ``address`` whose workers have this package; ``RequestError`` if not.

    The connection timeout is Dask's ``distributed.comm.timeouts.connect`` (30 s unless configured).
    """
    try:
        from distributed import Client
    except ImportError:
        raise RequestError("--scheduler needs Dask distributed: pip install 'mcsps_ros[cluster]'") from None
    from .. import __version__

    from distributed.comm.addressing import parse_address
    from distributed.comm.registry import get_backend

    try:
        scheme, location = parse_address(address)
        get_backend(scheme).resolve_address(location)  # a bad address fails here, not in a half-made client
        client = Client(address, set_as_default=False)
    except (OSError, TimeoutError, ValueError) as exc:
        raise RequestError(f"cannot reach the Dask scheduler at {address}: {exc}") from None
    def probe():  # nested, so pickled by value: it runs on a worker that cannot import this package
        import mcsps_ros

        return mcsps_ros.__version__

    # A worker without the package fails every trial sent to it: say so now. (Workers that join later
    # are not checked.)
    found = client.run(probe, on_error="return")
    wrong = {w: v for w, v in found.items() if v != __version__}
    if wrong:
        client.close()
        raise RequestError(f"Dask workers without mcsps_ros {__version__}: "
                           + ", ".join(f"{w} ({v!r})" for w, v in sorted(wrong.items()))
                           + "; pip install 'mcsps_ros[cluster]' on every worker machine")
    return client


def _dask_results(client, config, seed, indices, lockstep=1, ahead=None):
    """Results of the trials ``indices`` as their groups of ``lockstep`` finish, from the Dask cluster of ``client``.

    One task per group. Dask re-runs a task whose worker is lost (``distributed.scheduler.allowed-failures``
    times); closing this generator cancels every group not yet received (one already running finishes on its
    worker and is dropped).
    """
    from distributed import as_completed

    run = uuid.uuid4().hex[:12]  # keys of this run only: two runs on one cluster never share a task
    # Key: the group's trial indices joined by "_" (one index: mcsps-trial-K-RUN, as before lockstep).
    futures = {client.submit(run_trials_at, config, seed, group, ahead,
                             key=f"mcsps-trial-{'_'.join(map(str, group))}-{run}", pure=False): group
               for group in lockstep_groups(indices, lockstep)}
    try:
        for future, trials in as_completed(list(futures), loop=client.loop, with_results=True):
            del futures[future]  # the worker may free it
            yield from trials
    finally:
        if futures:
            client.cancel(list(futures))


class Progress:
    """Trials done, elapsed time and a linear estimate of the time left, on stderr."""

    def __init__(self, total, stream=None, enabled=True, initial=0):
        stream = sys.stderr if stream is None else stream  # at call time: tests capture sys.stderr
        self.total, self.stream, self.enabled = total, stream, enabled
        self.initial = initial  # trials done before this session (resume): not in the rate
        self.start = time.perf_counter()
        self.tty = hasattr(stream, "isatty") and stream.isatty()
        self.update(initial)

    @staticmethod
    def _clock(seconds):
        seconds = int(round(seconds))
        return f"{seconds // 3600:d}:{seconds // 60 % 60:02d}:{seconds % 60:02d}"

    def update(self, done):
        if not self.enabled:
            return
        elapsed = time.perf_counter() - self.start
        width = 30
        bar = "#" * (width * done // self.total) + "." * (width - width * done // self.total)
        new = done - self.initial
        left = self._clock(elapsed / new * (self.total - done)) if new else ("0:00:00" if done == self.total else "?")
        line = f"experiment [{bar}] {done}/{self.total} trials, {self._clock(elapsed)} elapsed, ~{left} left"
        self.stream.write(("\r" + line) if self.tty else (line + "\n"))
        if self.tty and done == self.total:
            self.stream.write("\n")
        self.stream.flush()


class _Interrupts:
    """SIGINT/SIGTERM as KeyboardInterrupt, except while a trial is being written (then right after it).

    Without this, an interrupt landing between writing a trial's line and
    counting it would leave a footer that disagrees with the file.
    """

    signals = (signal.SIGINT, signal.SIGTERM)

    def __init__(self):
        self.critical = self.pending = self.fired = False
        self.previous = {}

    def _handler(self, signum, frame):
        stopping.record(signum)  # counted as everywhere: a second Ctrl-C exits at once, after a write in progress
        if self.critical or self.fired:  # a first one does not cut the write in progress, nor the clean-up
            self.pending = True
        else:
            self.fired = True
            raise KeyboardInterrupt

    def __enter__(self):
        self.restore = stopping.install("experiment")  # counts from here, or since the start (mcsps_ros.entry)
        if stopping.received() is not None:  # nothing is written yet
            self.restore()
            raise KeyboardInterrupt
        self.previous = {s: signal.signal(s, self._handler) for s in self.signals}
        return self

    def __exit__(self, *exc):
        for s, h in self.previous.items():
            signal.signal(s, h)
        self.restore()

    @contextlib.contextmanager
    def deferred(self):
        self.critical = True
        try:
            with stopping.deferred_exit():
                yield
        finally:
            self.critical = False
            if self.pending and not self.fired:
                self.fired = True
                raise KeyboardInterrupt


def run_experiment(config, seed, out_dir, workers=None, progress=True, overwrite=False, scheduler=None,
                   resume=False, lockstep=None, ahead=None, pool=None):
    """Run all trials of ``config``; return ``(path, interrupted)``. The results file is valid at every moment.

    ``lockstep``: trials per lockstep group (:func:`run_trials_at`; default :func:`default_lockstep` of the
    trials to run and the workers, the Dask cluster's threads with ``scheduler``); it changes no result, nor
    does ``ahead`` (swarm particles asked at once, :func:`run_trials`). ``pool``: a :func:`worker_pool` to run
    the trials on (of the configuration's maths; ``workers`` is then its size), else one is started.
    ``scheduler``: address of a Dask scheduler to run the trials on (else local processes). ``resume``:
    continue the results file in ``out_dir`` (same configuration, ``trials`` may grow): its finished trials
    are kept, the others run; a complete file is left as it is. :class:`RequestError` (before anything is written) on a bad request.
    """
    path = os.path.join(out_dir, FILENAME)
    earlier = None
    if resume:
        if not os.path.exists(path):
            raise RequestError(f"nothing to resume: no {path}")
        try:
            earlier = read_for_resume(path, config, seed)
        except ValueError as exc:  # not a results file, or another configuration
            raise RequestError(str(exc)) from None
        if earlier.torn_line is not None:
            print(f"experiment: {torn_note(path, earlier.torn_line)}", file=sys.stderr)
        complete = earlier.footer is not None and not earlier.footer.get("interrupted")
        if complete and set(earlier.trial_lines) >= set(range(config["trials"])):
            return path, False  # nothing to run: the file (and its wall time) stays as it is
    elif os.path.exists(path) and not overwrite:
        raise RequestError(f"{path} exists; pass --overwrite to replace it, or --resume to continue it")
    interrupted = True  # until every trial is in
    client = writer = None
    with _Interrupts() as interrupts:
        try:
            if scheduler:
                client = connect(scheduler)  # before the file is touched
            os.makedirs(out_dir, exist_ok=True)
            with interrupts.deferred():
                writer = ResultsWriter(path, config, seed, resume=earlier)
            todo = [k for k in range(config["trials"]) if k not in writer.indices]
            bar = Progress(config["trials"], enabled=progress, initial=writer.trials)
            if not todo:
                results = iter(())
            elif client is not None:
                k = lockstep or default_lockstep(len(todo), sum(client.nthreads().values()))
                results = _dask_results(client, config, seed, todo, k, ahead)
            else:
                workers = min(workers or os.cpu_count() or 1, len(todo))
                k = lockstep or default_lockstep(len(todo), workers)
                results = _local_results(config, seed, todo, min(workers, -(-len(todo) // k)), k, ahead, pool)
            # closing: an interrupt stops the pool, or cancels the cluster's pending trials, right here.
            with contextlib.closing(results):
                for trial in results:
                    with interrupts.deferred():
                        writer.add_trial(trial)
                    bar.update(writer.trials)
            interrupted = writer.trials < config["trials"]
        except KeyboardInterrupt:
            if writer is None:
                raise  # nothing written (a file being resumed is untouched)
        finally:
            interrupts.critical = True  # the footer is written whatever arrives now
            if writer is not None:
                with stopping.deferred_exit():
                    writer.close(interrupted)
            if client is not None:
                client.close()
    return path, interrupted


def _compile_kernels(config, args):
    """The trials' kernels, compiled (or loaded) here before the workers start, which then load them; one line
    first if they have to be compiled. Not for a Dask cluster's workers, nor for workers whose CPU settings
    differ from this process's (vector maths on AVX-512, :func:`~mcsps_ros.core.cpu.wide_vector_environ`)."""
    maths = config["problem"].get("maths", "libm")
    if config["benchmark"] == GYM:  # no rollout kernel: the swarm's small ones compile on first use (~1 s)
        return
    if args.scheduler or (maths == "vector" and min(args.workers, config["trials"]) > 1 and wide_vector_environ()):
        return
    with stopping.prompt_exit("compiling the kernels"):
        # A baseline's rollouts are the swarm's kinds (batches of M episodes, re-tests): its kernels.
        warmup.compile_kernels(config["benchmark"], maths, trajectories=config["trajectories"],
                               retest_trajectories=config["retest"],
                               method="gradient" if config["method"] == "gradient" else "swarm",
                               gradient_batch=config["trajectories"],
                               log=lambda line: print(f"experiment: {line}", file=sys.stderr, flush=True))


def main(argv=None):
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.resume is not None:
        if args.out is not None and os.path.abspath(args.out) != os.path.abspath(args.resume):
            parser.error(f"--out {args.out} and --resume {args.resume} name different directories")
        if args.overwrite:
            parser.error("--resume keeps the results file, --overwrite replaces it: choose one")
        args.out = args.resume
    elif args.out is None:
        parser.error("--out is required (or --resume OUT)")
    try:
        config = make_config(args)
    except GymError as exc:  # one line (no usage): the environment and what is wrong with it
        parser.exit(2, f"{parser.prog}: error: {exc}\n")
    except baselines.MissingExtra as exc:  # one line (no usage): which extra to install
        parser.exit(2, f"{parser.prog}: error: {exc}\n")
    except ValueError as exc:
        parser.error(str(exc))
    if not args.quiet:
        cfg = config
        extra = (f"swarm {cfg['swarm']}" if cfg["method"] == "swarm" else f"gradient {cfg['gradient']}"
                 if cfg["method"] == "gradient" else f"baseline {cfg['baseline']} on the swarm's budget")
        where = (f"on the Dask cluster at {args.scheduler}" if args.scheduler
                 else f"{min(args.workers, cfg['trials'])} workers")
        name = cfg["benchmark"] if cfg["benchmark"] != GYM else f"gym {cfg['problem']['env_id']}"
        print(f"experiment: {name} / {cfg['method']}: {cfg['trials']} trials x {cfg['iterations']} "
              f"iterations, M = {cfg['trajectories']}, re-test {cfg['retest']}, seed {args.seed}, {extra}, "
              f"{where}{', resuming ' + args.out if args.resume else ''}", file=sys.stderr)
    _compile_kernels(config, args)
    try:
        path, interrupted = run_experiment(config, args.seed, args.out, args.workers, not args.quiet,
                                           args.overwrite, scheduler=args.scheduler,
                                           resume=args.resume is not None, lockstep=args.lockstep, ahead=args.ahead)
    except RequestError as exc:  # one line (no usage): the fault is in the files, not the command line
        parser.exit(2, f"{parser.prog}: error: {exc}\n")
    except KeyboardInterrupt:
        print("\nexperiment: interrupted before the results file was written", file=sys.stderr)
        return 130
    results = load_results(path)
    if interrupted:
        print(f"\nexperiment: interrupted; {len(results.trials)} finished trials kept in {path} "
              f"(the same options with --resume {args.out} run the rest)", file=sys.stderr)
    print(format_headline(headline(results)))
    print(f"results: {path}")
    return 130 if interrupted else 0

