"""Episode-steps per second of the compiled batch rollouts, policy included.

For each plant with its policy, at batch sizes 1, 25, 256 and 10,000
episodes per call, on one core and on all cores (numba threads), prints
steps/s of each kernel measured in this run:

* ``scalar``: one episode at a time per thread (the kernel of every release
  before the lane kernels; still the path of batches below 8 episodes (acrobot:
  6 policies) and of recorded acrobot rollouts), libm maths;
* ``lanes``: episodes side by side in structure-of-arrays lanes
  (:func:`mcsps_ros.core.rollout.gibbs_lanes`, :func:`mcsps_ros.core.rollout.acrobot_lanes`),
  with ``libm`` maths (the default: the same bits as ``scalar``) and with
  ``vector`` maths (:mod:`mcsps_ros.core.vmath`, SIMD);

with the ratio to ``scalar`` measured in the same run, the ratio to the
project's targets (one core, batch >= 256: pendulum and mountain car
30 M/s, acrobot 12 M/s) and the peak resident memory of the process so far.
Below those sizes the lanes are not used (``lanes`` then measures the
default path, the scalar kernel). Every figure is measured in this
run; there is no comparison with the authors' C++ code, which is not
available here.

Policies: the pendulum uses a policy from a short seeded search, so
episodes last 3000 steps instead of falling in ~10; the mountain car
and acrobot use random parameters (episodes run 1500 and 2000 steps).

Plug-in plants (``--plants cartpole``, ``docs/own_plant.md``): the kernels
built from the plug-in's functions, ``scalar`` (one episode at a time) and
``lanes`` (libm maths; plug-ins have no vector maths), with a policy from a
short seeded search as for the pendulum (cart-pole episodes: 500 steps),
and no target (``vs pendulum``: the ratio to the pendulum's libm lanes at the
same batch and cores, when both are measured in the run). ``cartpole`` is
taken from ``examples/cartpole`` when it is not installed.

    python benchmarks/rollout.py            # table
    python benchmarks/rollout.py --json docs/data/rollout.json   # the run as one JSON document
    python benchmarks/rollout.py --clock cpu --cores 1   # steps per CPU-second (a loaded machine)
    python benchmarks/rollout.py --record --plants pendulum --batches 640   # recorded, as the gradient runs them
    python benchmarks/rollout.py --plants pendulum cartpole --batches 256 --cores 1 --kernels lanes

``--record`` measures recorded rollouts (every step's state, action, force
and reward kept, as the policy gradient and the bags use them; the acrobot
records through the scalar kernel only), buffers allocated per call as
:meth:`Problem.rollout` does.

``--clock cpu`` divides by the process's CPU time instead of the wall-clock
time: on a machine shared with other jobs, a one-thread figure then
approximates what the thread does while it runs (caches and memory are
still shared); with more threads it is steps per CPU-second, not per second.
"""

import argparse
import os
import resource
import sys
import time

import run_info
from mcsps_ros.core.cpu import wide_vector_environ


def _vector_width_parser():
    p = argparse.ArgumentParser(add_help=False)
    p.add_argument("--vector-width", choices=("default", "512"), default="default",
                   help="default: numba's CPU settings (LLVM prefers 256-bit vectors on AVX-512 CPUs); 512: the "
                        "setting experiment --maths vector gives its workers (mcsps_ros.core.cpu)")
    return p


# numba reads the CPU settings when it starts, so --vector-width acts before numba is imported.
if _vector_width_parser().parse_known_args()[0].vector_width == "512":
    os.environ.update(wide_vector_environ())

import numba  # noqa: E402
import numpy as np  # noqa: E402

from mcsps_ros.core.problems import make_problem  # noqa: E402
from mcsps_ros.core.rollout import acrobot_batch, gibbs_batch  # noqa: E402
from mcsps_ros.core.search import MonteCarloSwarmPolicySearch  # noqa: E402

TARGET = {"pendulum": 30e6, "mountain_car": 30e6, "acrobot": 12e6}
KERNELS = {name: ("scalar", "lanes", "lanes-vector") for name in ("pendulum", "mountain_car", "acrobot")}
PLUGIN_KERNELS = ("scalar", "lanes")  # a plug-in plant's (libm maths only)


def plugin_ready(name):
    """Whether ``name`` is a plug-in, registering the repository's ``examples/cartpole`` if it is asked for
    and not installed."""
    if name in KERNELS:
        return False
    from mcsps_ros.core import plugins

    if name == "cartpole" and plugins.find_plant(name) is None:
        sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "examples", "cartpole"))
        import mcsps_cartpole

        plugins.register_plant(mcsps_cartpole.PLANT)
    if plugins.find_plant(name) is None:
        raise SystemExit(f"rollout.py: {plugins.unknown_benchmark(name)}")
    return True


def benchmark_policy(problem, seed=0):
    if problem.name not in KERNELS:
        # A plug-in: search until the best's re-test reaches 99 % of an episode's cap.
        search = MonteCarloSwarmPolicySearch(problem, seed=seed, retest_trajectories=100)
        search.run(50, callback=lambda record: record.best_metric < 0.99 * problem.max_steps)
        return search.best()[0]
    if problem.name == "pendulum":
        # Search until the best balances on 100 fresh trajectories (seed 0: 88 iterations, 0.3 s).
        search = MonteCarloSwarmPolicySearch(problem, seed=seed, retest_trajectories=100)
        search.run(200, callback=lambda record: record.best_metric < 2990)
        return search.best()[0]
    lo, hi = problem.bounds
    return np.random.default_rng(seed).uniform(lo, hi, problem.n_parameters)


def peak_rss_mb():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: kB


def scalar_rollout(problem, record=False):
    """The one-episode-at-a-time kernel whatever the batch size; returns the steps of each episode."""
    pol = problem.policy
    # Problem.rollout's per-step arrays (1-row placeholders of the same ranks when not recording).
    buffers = problem._buffers
    if problem.name == "acrobot":
        def acrobot_rollout(params, episodes, key):
            # Deterministic: one episode per policy (M = 1 here).
            totals = np.zeros(params.shape[0])
            steps = np.zeros(params.shape[0], dtype=np.int64)
            acrobot_batch(params, *pol.kernel_grid(), pol.inv_two_s_sq, pol.gain, problem.max_steps, record,
                          totals, steps, *buffers(params.shape[0], record), np.full(params.shape[0], -np.inf),
                          False)
            return steps

        return acrobot_rollout

    def rollout(params, episodes, key):
        totals = np.zeros(episodes.shape)
        steps = np.zeros(episodes.shape, dtype=np.int64)
        gibbs_batch(problem.plant_id, params, episodes, np.zeros((0, 2)), pol.centres[0], pol.centres[1],
                    pol.inv_two_sigma_sq, pol.state_low, pol.state_span, np.full(params.shape[0], key, dtype=np.uint64),
                    problem.max_steps, record,
                    totals, steps, *buffers(episodes.size, record), False)
        return steps

    return rollout


def make_rollout(name, kernel, record=False):
    if name not in KERNELS:  # a plug-in plant: its own kernels (recorded rollouts run in its scalar kernel)
        problem = make_problem(name)
        if kernel == "scalar" and not record:
            return problem, lambda p, e, k: problem.run_scalar(p, e, k)[1]
        return problem, lambda p, e, k: problem.rollout(p, e, k, record=record).steps
    if kernel == "scalar":
        problem = make_problem(name)
        return problem, scalar_rollout(problem, record)
    problem = make_problem(name, maths="vector" if kernel == "lanes-vector" else "libm")
    return problem, lambda p, e, k: problem.rollout(p, e, k, record=record).steps


def measure(rollout, params, batch, min_seconds, clock=time.perf_counter):
    """Steps/s over repeated calls of ``batch`` episodes until ``min_seconds`` of ``clock`` have passed."""
    rows = np.repeat(params[None, :], batch, axis=0)
    next_episode = 0
    rollout(rows[:1], np.zeros((1, 1), dtype=np.int64), 1)  # compile / load from cache outside the timing
    rollout(rows, np.arange(batch).reshape(batch, 1), 1)
    steps = 0
    start = clock()
    while True:
        episodes = np.arange(next_episode, next_episode + batch).reshape(batch, 1)
        next_episode += batch
        steps += int(rollout(rows, episodes, 12345).sum())
        elapsed = clock() - start
        if elapsed >= min_seconds:
            return steps / elapsed


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter,
                                     parents=[_vector_width_parser()])
    parser.add_argument("--plants", nargs="+", default=["pendulum", "mountain_car", "acrobot"])
    parser.add_argument("--batches", nargs="+", type=int, default=[1, 25, 256, 10000])
    parser.add_argument("--kernels", nargs="+", default=["scalar", "lanes", "lanes-vector"],
                        help="scalar, lanes (libm maths), lanes-vector (vector maths)")
    parser.add_argument("--cores", nargs="+", type=int, help="numba threads to measure (default: 1 and all)")
    parser.add_argument("--min-seconds", type=float, default=1.0, help="time per measurement")
    parser.add_argument("--clock", choices=("wall", "cpu"), default="wall",
                        help="wall: steps per second (default); cpu: steps per CPU-second of this process")
    parser.add_argument("--record", action="store_true", help="recorded rollouts (per-step arrays kept)")
    run_info.add_json_argument(parser)
    args = parser.parse_args(argv)
    # With --json the table goes to stderr (progress), the document to stdout or the file.
    out = sys.stderr if args.json else sys.stdout
    rows = []

    all_cores = numba.config.NUMBA_NUM_THREADS
    cores_list = args.cores or sorted({1, all_cores})
    clock = time.process_time if args.clock == "cpu" else time.perf_counter
    features = os.environ.get("NUMBA_CPU_FEATURES", "")
    width = "512-bit vectors preferred" if "-prefer-256-bit" in features.split(",") else "numba's CPU defaults"
    print(f"numba {numba.__version__}, {all_cores} threads available, float64, {args.clock} clock, {width}"
          + (", recorded" if args.record else ""), file=out)
    print(f"{'plant':13s} {'kernel':13s} {'batch':>6s} {'cores':>5s} {'steps/s':>12s} {'vs scalar':>9s} "
          f"{'vs target':>9s} {'peak MB':>8s}", file=out)
    pendulum_lanes = {}  # (batch, cores) -> steps/s of the pendulum's libm lanes in this run
    for name in args.plants:
        plugin = plugin_ready(name)
        params = benchmark_policy(make_problem(name))
        kernels = [k for k in KERNELS.get(name, PLUGIN_KERNELS) if k in args.kernels]
        runs = {k: make_rollout(name, k, args.record)[1] for k in kernels}
        for batch in args.batches:
            for cores in cores_list:
                numba.set_num_threads(cores)
                scalar = None
                for kernel in kernels:
                    rate = measure(runs[kernel], params, batch, args.min_seconds, clock)
                    scalar = rate if kernel == "scalar" else scalar
                    row = {"plant": name, "kernel": kernel, "batch": batch, "cores": cores,
                           "steps_per_s": round(rate), "peak_rss_mb": round(peak_rss_mb(), 1)}
                    if args.clock == "cpu":
                        row["clock"] = "cpu"
                    if args.vector_width != "default":
                        row["vector_width"] = args.vector_width
                    if args.record:
                        row["record"] = True
                    if scalar is not None:
                        row["vs_scalar"] = round(rate / scalar, 3)
                    if name == "pendulum" and kernel == "lanes":
                        pendulum_lanes[batch, cores] = rate
                    if plugin:
                        row["plugin"] = True
                        if kernel == "lanes" and (batch, cores) in pendulum_lanes:
                            row["vs_pendulum_lanes"] = round(rate / pendulum_lanes[batch, cores], 3)
                        target = (f"{row['vs_pendulum_lanes']:7.2f}xP" if "vs_pendulum_lanes" in row
                                  else f"{'-':>9s}")
                    else:
                        row["vs_target"] = round(rate / TARGET[name], 3)
                        target = f"{rate / TARGET[name]:8.2f}x"
                    rows.append(row)
                    ratio = f"{rate / scalar:8.2f}x" if scalar else f"{'-':>9s}"
                    print(f"{name:13s} {kernel:13s} {batch:6d} {cores:5d} {rate:12,.0f} {ratio} "
                          f"{target} {row['peak_rss_mb']:8.1f}", file=out, flush=True)
    if args.json:
        run_info.write(run_info.document("rollout", rows, argv, numba=numba.__version__,
                                         targets_steps_per_s=TARGET, clock=args.clock,
                                         vector_width=args.vector_width, record=args.record), args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
