"""The kernels' warm-up (mcsps_ros.core.warmup): one line before a cold compile and none when the kernels are
cached; after it a run compiles and loads nothing more; a signal during the compile stops the process at once.

The cold runs use an empty ``NUMBA_CACHE_DIR`` of their own (the repository's cache is not touched); the
other checks run in fresh processes on the repository's cache, so what they find compiled is what the
warm-up did.
"""

import json
import os
import re
import selectors
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from mcsps_ros.core import warmup
from mcsps_ros.core.problems import make_problem

pytestmark = pytest.mark.slow  # a cold compile of the mountain car's kernels: tens of seconds of CPU

# The mountain car: its kernels compile in the least time (the line and the cache work alike for every plant).
TRAIN_ARGS = ["--benchmark", "mountain_car", "--iterations", "2", "--retest", "20", "--every", "1"]
COMPILE_LINE = re.compile(r"^train: compiling the mountain_car kernels \(libm maths\): this happens once, later runs "
                          r"load them from numba's cache; about \d+ s on a 2-core machine$")
LIMIT = 1800  # s: only against a hang; a cold compile on a loaded 2-core machine can take minutes


def train_command():
    script = Path(sys.executable).parent / "train"
    return ([str(script)] if script.exists() else [sys.executable, "-m", "mcsps_ros.train"]) + TRAIN_ARGS


def cache_env(cache_dir):
    return {**os.environ, "NUMBA_CACHE_DIR": str(cache_dir)}


def test_a_cold_train_says_once_that_it_compiles_and_a_warm_one_says_nothing(tmp_path):
    cache = tmp_path / "numba_cache"
    cache.mkdir()
    cold = subprocess.run(train_command(), env=cache_env(cache), cwd=tmp_path, capture_output=True, text=True,
                          timeout=LIMIT)
    assert cold.returncode == 0, cold.stderr
    lines = cold.stdout.splitlines()
    said = [i for i, line in enumerate(lines) if "compiling" in line]
    first_result = next(i for i, line in enumerate(lines) if line.startswith("iteration"))
    assert len(said) == 1 and said[0] < first_result, cold.stdout
    assert COMPILE_LINE.match(lines[said[0]]), lines[said[0]]
    assert "compiling" not in cold.stderr
    assert any(name.endswith(".nbi") for _, _, names in os.walk(cache) for name in names)  # cached there

    warm = subprocess.run(train_command(), env=cache_env(cache), cwd=tmp_path, capture_output=True, text=True,
                          timeout=LIMIT)
    assert warm.returncode == 0, warm.stderr
    assert "compiling" not in warm.stdout + warm.stderr
    # The same run: the iterations' lines (they hold no timings) are the cold run's.
    iterations = [line for line in lines if line.startswith("iteration")]
    assert len(iterations) == 3
    assert [line for line in warm.stdout.splitlines() if line.startswith("iteration")] == iterations


def test_sigint_while_compiling_exits_130_at_once_without_a_traceback(tmp_path):
    cache = tmp_path / "numba_cache"
    cache.mkdir()
    proc = subprocess.Popen(train_command(), env=cache_env(cache), cwd=tmp_path, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        seen = []
        with selectors.DefaultSelector() as sel:
            sel.register(proc.stdout, selectors.EVENT_READ)
            while not any("compiling" in line for line in seen):  # the event: the warm-up's line
                assert sel.select(timeout=LIMIT), f"no compile line; stdout so far: {seen}"
                line = proc.stdout.readline()
                assert line, f"train ended before its compile line: {seen}, {proc.stderr.read()}"
                seen.append(line)
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=LIMIT)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 130, err
    assert err.strip().splitlines()[-1] == "train: SIGINT while compiling the kernels: exiting", err
    assert "Traceback" not in err
    assert not [line for line in ("".join(seen) + out).splitlines() if line.startswith("iteration")]


# In a fresh process on the repository's cache: the warm-up, then what the executable runs after it, counting
# numba's compiler-lock requests (every compile and every cache load takes it). Prints one JSON line.
RUN_AFTER_WARMUP = textwrap.dedent("""
    import json, sys
    import numpy as np
    from mcsps_ros.core import rollout, warmup
    from mcsps_ros.core.problems import PROTOCOL, make_problem
    from mcsps_ros.core.search import MonteCarloSwarmPolicySearch
    from mcsps_ros.recording.bag import record_best_policy

    (role, benchmark), out = sys.argv[1].split(":"), sys.argv[2]
    _, m, retest = PROTOCOL[benchmark]
    retest = min(retest, 40)
    warmup.compile_kernels(benchmark, role=role, trajectories=m, retest_trajectories=retest,
                           record_episodes=3 if role == "search" else 0, log=lambda line: None)
    problem = make_problem(benchmark)
    with warmup.compilations() as seen:
        if role == "search":  # the optimizer's run: iterations, final selection, the MCAP of 3 episodes
            search = MonteCarloSwarmPolicySearch(problem, seed=3, trajectories=m, retest_trajectories=retest)
            search.run(3)
            sel = search.final_selection()
            record_best_policy(problem, sel.position, out, search.retester.key, 3)
        elif role == "simulator":  # an episode stepped as the node steps it
            state = problem.plant.initial_state(5, 2)
            for step in range(20):
                state = problem.plant.step(state, 1.0, 5, 2, step)[0]
        else:  # the controller's answers to states
            params = np.random.default_rng(4).uniform(-1.0, 1.0, problem.n_parameters)
            for step in range(20):
                problem.command(params, problem.plant.initial_state(5, step), 5, 0, step)
    made = {name: getattr(rollout, name).cache_info().currsize
            for name in ("gibbs_batch_kernel", "gibbs_lanes_kernel", "acrobot_batch_kernel", "acrobot_lanes_kernel")}
    print(json.dumps({"compiled": seen.compiled, "requests": seen.requests, "kernels_made": made}))
""")

# The rollout kernels a default run of each benchmark makes (one per plant, maths and recording flag).
SEARCH_KERNELS = {
    "pendulum": {"gibbs_batch_kernel": 1, "gibbs_lanes_kernel": 1, "acrobot_batch_kernel": 0,
                 "acrobot_lanes_kernel": 0},
    "mountain_car": {"gibbs_batch_kernel": 1, "gibbs_lanes_kernel": 1, "acrobot_batch_kernel": 0,
                     "acrobot_lanes_kernel": 0},
    "acrobot": {"gibbs_batch_kernel": 0, "gibbs_lanes_kernel": 0, "acrobot_batch_kernel": 1,
                "acrobot_lanes_kernel": 1},
}


@pytest.mark.parametrize("role, benchmark", [("search", "pendulum"), ("search", "mountain_car"),
                                             ("search", "acrobot"), ("simulator", "pendulum"),
                                             ("controller", "acrobot")])
def test_after_the_warmup_a_run_compiles_and_loads_nothing(tmp_path, role, benchmark):
    # "simulator:pendulum", not "simulator": a word naming a ROS executable would mark it a node process.
    result = subprocess.run([sys.executable, "-c", RUN_AFTER_WARMUP, f"{role}:{benchmark}", str(tmp_path / "run.mcap")],
                            capture_output=True, text=True, timeout=LIMIT)
    assert result.returncode == 0, result.stderr
    found = json.loads(result.stdout.strip().splitlines()[-1])
    assert found["compiled"] == [] and found["requests"] == 0, found
    if role == "search":
        assert found["kernels_made"] == SEARCH_KERNELS[benchmark]
    else:
        assert set(found["kernels_made"].values()) == {0}


def test_kernel_calls_name_unknown_roles_and_methods():
    problem = make_problem("pendulum")
    with pytest.raises(ValueError, match="unknown role 'planner'"):
        warmup.kernel_calls(problem, role="planner")
    with pytest.raises(ValueError, match="unknown method 'annealing'"):
        warmup.kernel_calls(problem, method="annealing")
    with pytest.raises(ValueError, match="unknown benchmark 'cartpole'"):
        warmup.compile_kernels("cartpole", log=lambda line: None)
