"""The ros evaluator over a fleet of pairs: the batch history whatever the number of pairs, a dead pair dropped
and its episode run again elsewhere, and the `fleet` executable that starts the pairs."""

import os
import re
import signal
import subprocess
import sys
import time

import pytest

from mcsps_ros.core.problems import make_problem
from mcsps_ros.core.search import MonteCarloSwarmPolicySearch
from ros_helpers import (assert_best_policy_recording, assert_checkpoint_matches, die_with_parent, output, start_node,
                         stop, unique_namespace)

pytestmark = pytest.mark.ros  # starts ROS node processes or servers

RUN = {"seed": 7, "swarm.size": 4, "retest_trajectories": 5, "log_every": 1, "evaluator": "ros",
       "episode_timeout": 3.0, "checkpoint_every": 1}
TIMEOUT = 180.0


def optimizer(ns, pairs, log_dir, **values):
    args = [a for k, v in {**RUN, **values}.items() for a in ("-p", f"{k}:={v}")]
    return start_node("optimizer", ns, *args, "-p", f"pairs:=[{', '.join(pairs)}]", log_dir=log_dir)


def batch_history(iterations):
    search = MonteCarloSwarmPolicySearch(make_problem("pendulum"), seed=RUN["seed"], trajectories=1,
                                         retest_trajectories=RUN["retest_trajectories"], size=RUN["swarm.size"])
    search.run(iterations)
    return search


def assert_batch_history(err, checkpoint_path, search):
    """The optimizer's run is the batch run ``search``: its checkpoint holds the same history and swarm bit for
    bit, and its log has a line for every iteration (rounded: the exact figures are in the checkpoint)."""
    assert_checkpoint_matches(checkpoint_path, search)
    for r in search.history:
        assert (f"iteration {r.iteration:5d}  best estimate {r.best_estimate:10.4f}  balancing_steps "
                f"{r.best_metric:8.1f}  trajectories {r.trajectories_used}  ") in err, err


def wait_for(proc, text, timeout=TIMEOUT):
    """Wait until ``proc``'s stderr shows ``text`` (polling its log file; the deadline only bounds a hang)."""
    deadline = time.monotonic() + timeout
    while text not in output(proc)[1]:
        assert proc.poll() is None and time.monotonic() < deadline, output(proc)
        time.sleep(0.1)


@pytest.mark.parametrize("n_pairs", [1, 3])
def test_a_fleet_trains_exactly_like_the_batch_engine(tmp_path, n_pairs):
    prefix = f"{unique_namespace()}/p"
    logs = str(tmp_path)
    fleet = subprocess.Popen([sys.executable, "-m", "mcsps_ros.nodes.fleet", "--pairs", str(n_pairs), "--prefix",
                              prefix], env=os.environ.copy(), start_new_session=True, text=True,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, preexec_fn=die_with_parent())
    bag = tmp_path / "best.mcap"
    state = tmp_path / "state.json"
    try:
        announced = fleet.stdout.readline() + fleet.stdout.readline()
        pairs = [f"{prefix}{i}" for i in range(n_pairs)]
        assert f'"pairs:=[{", ".join(pairs)}]"' in announced, announced
        opt = optimizer(unique_namespace(), pairs, logs, iterations=3, bag_path=str(bag), checkpoint_path=str(state))
        try:
            status = opt.wait(timeout=TIMEOUT)
        finally:
            stop(opt)
    finally:
        fleet.send_signal(signal.SIGINT)
        out, err = fleet.communicate(timeout=60)
    _, opt_err = output(opt)
    assert status == 0, opt_err
    assert f"pair{'s' if n_pairs > 1 else ''} in {', '.join(pairs)}" in opt_err
    search = batch_history(3)
    assert_batch_history(opt_err, state, search)
    # The final selection's choice and its figures are the batch run's; its episodes the batch kernels'.
    selection = search.final_selection()
    assert_best_policy_recording(bag, search.problem, selection.position, {
        "seed": RUN["seed"], "best_estimate": selection.estimate, "best_metric": selection.metric, "iterations": 3,
        "trajectories_used": search.history[-1].trajectories_used})
    assert fleet.returncode == 0 and f"stopped {n_pairs} pair(s)" in err, err
    assert "Traceback" not in err


def start_pairs(prefix, n, logs):
    procs = {}
    for i in range(n):
        ns = f"{prefix}{i}"
        remap = ("-r", f"/clock:={ns}/clock")
        procs[ns] = [start_node("simulator", ns, "-p", "mode:=lockstep", *remap, log_dir=logs),
                     start_node("controller", ns, *remap, log_dir=logs)]
        for p in procs[ns]:
            p.node_name += f"_{i}"  # distinct log files per pair
    return procs


def test_a_pair_killed_mid_run_is_dropped_and_the_history_stays_the_batch_one(tmp_path):
    prefix = f"{unique_namespace()}/p"
    logs = str(tmp_path)
    procs = start_pairs(prefix, 2, logs)
    state = tmp_path / "state.json"
    opt = optimizer(unique_namespace(), list(procs), logs, iterations=12, bag_path="none", checkpoint_path=str(state))
    try:
        wait_for(opt, "iteration     2")
        stop(*procs[f"{prefix}1"], sig=signal.SIGKILL)
        status = opt.wait(timeout=TIMEOUT)
    finally:
        stop(opt, *(p for ps in procs.values() for p in ps))
    _, err = output(opt)
    assert status == 0, err
    assert re.search(rf"dropping the pair {re.escape(prefix)}1: .*its episode runs again on another pair", err), err
    assert_batch_history(err, state, batch_history(12))


def test_with_every_pair_gone_the_optimizer_exits_1_naming_them(tmp_path):
    prefix = f"{unique_namespace()}/p"
    logs = str(tmp_path)
    procs = start_pairs(prefix, 2, logs)
    opt = optimizer(unique_namespace(), list(procs), logs, iterations=100000, bag_path="none")
    try:
        wait_for(opt, "iteration     1")
        stop(*(p for ps in procs.values() for p in ps), sig=signal.SIGKILL)
        status = opt.wait(timeout=TIMEOUT)
    finally:
        stop(opt)
    _, err = output(opt)
    assert status == 1, err
    assert f"no simulator/controller pair is left: {prefix}" in err, err
    assert f"{prefix}0: " in err and f"{prefix}1: " in err, err


def test_fleet_refuses_bad_arguments():
    for args, says in ((["--pairs", "0"], "--pairs must be in 1 .. 64"), (["--pairs", "2", "--prefix", "p"],
                                                                          "--prefix must be an absolute name"),
                       (["--pairs", "2", "--cpus", "x"], "--cpus must be comma-separated integers"),
                       (["--pairs", "2", "--cpus", "4095"], "may only use CPUs")):
        res = subprocess.run([sys.executable, "-m", "mcsps_ros.nodes.fleet", *args], capture_output=True, text=True,
                             timeout=60, preexec_fn=die_with_parent())
        assert res.returncode == 2 and says in res.stderr, (args, res.stderr)
