"""Compile (or load from numba's cache) the kernels the tests use, before the xdist workers start.

numba caches each compiled kernel in a file beside its module (``__pycache__``), written under a
temporary name and renamed into place, so processes may compile side by side safely; but on a fresh
clone every worker would compile the same kernels at once, each taking a core for a minute. The xdist
controller runs this once instead (conftest.py), one process per part so two cores compile at once;
the workers then load the cached code. Nothing here checks results: the tests do.

``python warm_kernels.py PART`` warms one part (:data:`PARTS`); :func:`warm_in_parallel` runs them all.
"""

import os
import subprocess
import sys

# One process each, all at once: both cores stay busy while two parts are left. The parts are not equal
# shares (gibbs_lanes and plugins compile about 2.5 times as long as wide_vectors).
PARTS = ("gibbs_single", "gibbs_lanes", "acrobot", "wide_vectors", "plugins")


def _as_the_nodes_do(benchmarks):
    """What the optimizer, simulator and controller compile at their start (mcsps_ros.core.warmup)."""
    from mcsps_ros.core import warmup

    for benchmark in benchmarks:
        for maths in ("libm", "vector"):
            for role in warmup.ROLES:
                warmup.compile_kernels(benchmark, maths=maths, role=role, record_episodes=3, log=lambda line: None)


def _gibbs(n_episodes, searches):
    import numpy as np

    from mcsps_ros.core.gradient import PolicyGradient
    from mcsps_ros.core.problems import make_problem
    from mcsps_ros.core.search import MonteCarloSwarmPolicySearch

    rng = np.random.default_rng(0)
    for name in ("pendulum", "mountain_car"):
        for maths in ("libm", "vector"):
            problem = make_problem(name, maths=maths)
            params = rng.uniform(-2.0, 2.0, (3, problem.n_parameters))
            episodes = np.arange(3 * n_episodes).reshape(3, n_episodes)
            for record in (False, True):
                problem.rollout(params, episodes, 5, record=record)
            problem.rollout(params, episodes, 5, starts=np.zeros((episodes.size, 2)))
            if searches:
                state = problem.plant.initial_state(5, 0)
                problem.plant.step(state, problem.command(params[0], state, 5, 0, 0), 5, 0, 0)
        if searches:
            MonteCarloSwarmPolicySearch(make_problem(name), seed=0, size=4, retest_trajectories=2).run(1)
            PolicyGradient(make_problem(name), seed=0, batch=2, retest_trajectories=2).run(1)


def _acrobot():
    import numpy as np

    from mcsps_ros.core.problems import make_problem
    from mcsps_ros.core.search import MonteCarloSwarmPolicySearch

    rng = np.random.default_rng(0)
    for maths in ("libm", "vector"):
        problem = make_problem("acrobot", maths=maths)
        for n_policies in (2, 40):   # one policy at a time and the lanes
            params = rng.uniform(-3.0, 3.0, (n_policies, problem.n_parameters))
            episodes = np.zeros((n_policies, 1), dtype=np.int64)
            problem.rollout(params, episodes, 0)
            problem.rollout(params, episodes, 0, cutoffs=np.full(n_policies, -100.0))
            problem.rollout(params[:2], episodes[:2], 0, record=True)
        state = problem.plant.initial_state()
        problem.plant.step(state, problem.command(params[0], state), 0, 0, 0)
    MonteCarloSwarmPolicySearch(make_problem("acrobot"), seed=0, size=4, retest_trajectories=1).run(1)


def _wide_vectors():
    """The vector-maths lane kernels compiled for 512-bit vectors (a target of their own in numba's cache), as
    tests/test_cpu.py runs them; nothing on a CPU without AVX-512."""
    import numpy as np

    from mcsps_ros.core.problems import make_problem

    rng = np.random.default_rng(0)
    for name in ("pendulum", "acrobot"):
        problem = make_problem(name, maths="vector")
        rows = rng.uniform(-3.0, 3.0, (40, problem.n_parameters))
        problem.rollout(rows, np.arange(80).reshape(40, 2), 77)
    problem = make_problem("pendulum", maths="vector")
    problem.rollout(rng.uniform(-3.0, 3.0, (12, 30)), np.arange(12).reshape(12, 1), 78, record=True)


def _plugins():
    """The generic plug-in kernels (one set per plug-in's functions and policy family) of the paper's plants'
    specs, the example cart-pole and test_plugins.py's mountain car (discrete and continuous), each kernel
    once: lanes, one episode at a time, recorded."""
    import dataclasses

    import numpy as np

    import test_plugins  # its mountain car's functions (and it puts examples/cartpole on sys.path)
    import mcsps_cartpole

    from mcsps_ros.core import paper_plants
    from mcsps_ros.core.plugins import PluginProblem, TanhRBF

    continuous_car = dataclasses.replace(test_plugins.CAR, actions=None, continuous=(-1.0, 1.0), policy=TanhRBF())
    rng = np.random.default_rng(0)
    for spec in (*paper_plants.PLANTS.values(), mcsps_cartpole.PLANT, test_plugins.CAR, continuous_car):
        problem = PluginProblem(spec)
        params = rng.uniform(-1.0, 1.0, (2, problem.n_parameters))
        episodes = np.arange(16).reshape(2, 8)
        problem.rollout(params, episodes, 5)
        problem.rollout(params[:1], episodes[:1, :2], 5, record=True)
        problem.run_scalar(params, episodes, 5)


def _environ(part):
    if part != "wide_vectors":
        return None
    from mcsps_ros.core.cpu import wide_vector_environ

    env = {k: v for k, v in os.environ.items() if k not in ("NUMBA_CPU_FEATURES", "NUMBA_CPU_NAME")}
    wide = wide_vector_environ()
    return {**env, **wide} if wide else False


def warm_in_parallel(parts=PARTS):
    """Warm every part, each in a process of its own, all at once; ``None`` or what failed."""
    here = os.path.dirname(os.path.abspath(__file__))
    environs = {part: _environ(part) for part in parts}
    procs = {part: subprocess.Popen([sys.executable, os.path.abspath(__file__), part], cwd=here, env=environs[part],
                                    stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
             for part in parts if environs[part] is not False}
    failed = []
    for part, proc in procs.items():
        _, err = proc.communicate()
        if proc.returncode != 0:
            last = err.strip().splitlines()[-1:] or [f"exit {proc.returncode}"]
            failed.append(f"{part}: {last[0]}")
    return "; ".join(failed) or None


if __name__ == "__main__":
    # One episode at a time (gibbs_batch), searches, gradient, and what the nodes compile at their start:
    {"gibbs_single": lambda: (_gibbs(2, True), _as_the_nodes_do(["pendulum", "mountain_car"])),
     "gibbs_lanes": lambda: _gibbs(40, False),   # batches of 8 and more episodes (gibbs_lanes_batch)
     "acrobot": lambda: (_acrobot(), _as_the_nodes_do(["acrobot"])), "wide_vectors": _wide_vectors,
     "plugins": _plugins}[sys.argv[1]]()
