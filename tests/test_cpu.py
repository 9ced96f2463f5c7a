"""512-bit vectors for the vector-maths kernels (mcsps_ros.core.cpu): the setting takes, and changes no result."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from mcsps_ros.core.cpu import wide_vector_environ
from mcsps_ros.core.problems import make_problem
from mcsps_ros.reproduction import experiment
from mcsps_ros.reproduction.results import load_results

# Rollouts through every vector lane kernel (unrecorded and recorded Gibbs lanes, the acrobot's lanes);
# prints the code generator's features and the results.
ROLLOUTS = r"""
import json, sys
import numpy as np
from numba.core.registry import cpu_target
from mcsps_ros.core.problems import make_problem
params = json.loads(sys.stdin.read())
out = {"features": cpu_target.target_context.codegen()._tm_features}
for name in ("pendulum", "acrobot"):
    p = make_problem(name, maths="vector")
    rows = np.array(params[name])
    r = p.rollout(rows, np.arange(rows.shape[0] * 2).reshape(-1, 2), 77)
    out[name] = [r.totals.tolist(), r.steps.tolist()]
p = make_problem("pendulum", maths="vector")
rows = np.array(params["pendulum"][:12])
r = p.rollout(rows, np.arange(12).reshape(12, 1), 78, record=True)
out["recorded"] = [r.states.tolist(), r.commands.tolist()]
print(json.dumps(out))
"""


def _params(balancing_policy):
    rng = np.random.default_rng(8)
    pendulum = rng.uniform(-100, 100, (40, 30))
    pendulum[::3] = balancing_policy
    acrobot = make_problem("acrobot")
    lo, hi = acrobot.bounds
    return {"pendulum": pendulum.tolist(), "acrobot": rng.uniform(lo, hi, (40, acrobot.n_parameters)).tolist()}


def _run(params, extra_env):
    env = {k: v for k, v in os.environ.items() if k not in ("NUMBA_CPU_FEATURES", "NUMBA_CPU_NAME")}
    proc = subprocess.run([sys.executable, "-c", ROLLOUTS], input=json.dumps(params), env={**env, **extra_env},
                          capture_output=True, text=True, timeout=1200)
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout)


def test_wide_vectors_take_and_change_no_result(balancing_policy, monkeypatch):
    for name in ("NUMBA_CPU_FEATURES", "NUMBA_CPU_NAME"):
        monkeypatch.delenv(name, raising=False)
    wide = wide_vector_environ()
    if not wide:
        pytest.skip("this CPU has no AVX-512: the setting does not apply")
    params = _params(balancing_policy)
    default, widened = _run(params, {}), _run(params, wide)
    assert "-prefer-256-bit" not in default["features"].split(",")
    assert "-prefer-256-bit" in widened["features"].split(",")
    for key in ("pendulum", "acrobot", "recorded"):
        assert widened[key] == default[key]
    assert max(max(row) for row in default["pendulum"][1]) == 3000  # long episodes beside short ones


def test_a_users_cpu_setting_stands(monkeypatch):
    monkeypatch.setenv("NUMBA_CPU_NAME", "generic")
    assert wide_vector_environ() == {}
    monkeypatch.delenv("NUMBA_CPU_NAME")
    monkeypatch.setenv("NUMBA_CPU_FEATURES", "+avx2")
    assert wide_vector_environ() == {}


def test_vector_experiment_workers_give_the_in_process_results(tmp_path):
    # Pool workers of a vector run get the wide setting (where it applies); this process does not. The
    # pendulum: its wide kernels are among those tests/warm_kernels.py compiles before the workers start (the
    # car's would be compiled here, by both pool workers at once: a minute of both cores).
    argv = ["--benchmark", "pendulum", "--trials", "2", "--iterations", "2", "--trajectories", "3", "--retest",
            "40", "--maths", "vector", "--seed", "12", "--quiet"]
    assert experiment.main(argv + ["--workers", "2", "--lockstep", "1", "--out", str(tmp_path / "pool")]) == 0
    assert experiment.main(argv + ["--workers", "1", "--out", str(tmp_path / "here")]) == 0
    pool, here = load_results(tmp_path / "pool").trials, load_results(tmp_path / "here").trials
    assert [(t["trial"], t["metric"], t["final_best"]) for t in pool] == \
        [(t["trial"], t["metric"], t["final_best"]) for t in here]
