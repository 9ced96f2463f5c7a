"""The optimizer as a process: training through the ros evaluator, the monitor, failures, the default run."""

import json
import signal
import time

import numpy as np
import pytest
from rcl_interfaces.srv import GetParameters
from rclpy.node import Node
from std_msgs.msg import Float64, Float64MultiArray

from mcsps_ros import topics
from mcsps_ros.core.problems import make_problem
from mcsps_ros.core.search import MonteCarloSwarmPolicySearch
from mcsps_ros.nodes.common import LATCHED_QOS
from ros_helpers import (Probe, assert_best_policy_recording, assert_checkpoint_matches, call_service, output,
                         run_node_cmd, spin_until, start_node, stop, unique_namespace)

pytestmark = pytest.mark.ros  # starts ROS node processes or servers

TINY = {"seed": 3, "iterations": 3, "swarm.size": 4, "retest_trajectories": 5, "log_every": 1}


def ros_args(values):
    args = []
    for k, v in values.items():
        args += ["-p", f"{k}:={v}"]
    return args


def wait_exit(proc, timeout):
    """The exit code, or ``None`` if the process is still running after ``timeout`` seconds."""
    try:
        return proc.wait(timeout=timeout)
    except Exception:
        return None


def test_three_processes_train_through_the_ros_evaluator(tmp_path):
    ns = unique_namespace()
    bag = tmp_path / "tiny.mcap"
    state = tmp_path / "state.json"
    logs = str(tmp_path)
    pair = [start_node("simulator", ns, "-p", "mode:=lockstep", log_dir=logs),
            start_node("controller", ns, log_dir=logs)]
    # The checkpoint holds the history and the swarm at full precision (the log lines round them).
    opt = start_node("optimizer", ns, *ros_args({**TINY, "evaluator": "ros", "bag_path": str(bag),
                                                 "checkpoint_path": str(state), "checkpoint_every": 1}), log_dir=logs)
    try:
        status = wait_exit(opt, 90)
    finally:
        stop(opt)
        codes = stop(*pair)
    _, err = output(opt)
    assert status == 0, err
    assert "ros evaluator" in err
    # The same run in-process with the batch evaluator: the identical history and swarm, bit for bit.
    problem = make_problem("pendulum")
    search = MonteCarloSwarmPolicySearch(problem, seed=3, trajectories=1, retest_trajectories=5, size=4)
    for r in search.run(3):
        assert (f"iteration {r.iteration:5d}  best estimate {r.best_estimate:10.4f}  balancing_steps "
                f"{r.best_metric:8.1f}  trajectories {r.trajectories_used}  ") in err, err
    assert_checkpoint_matches(state, search)
    # The MCAP of the final selection's choice, its episodes those of the batch kernels.
    selection = search.final_selection()
    last = search.history[-1]
    assert_best_policy_recording(bag, problem, selection.position, {
        "seed": 3, "best_estimate": selection.estimate, "best_metric": selection.metric, "iterations": 3,
        "trajectories_used": last.trajectories_used, "episodes": 3})
    assert codes == [0, 0], [output(p) for p in pair]


# The paper's pendulum search with M = 3 (long enough to outlast discovery), 100 re-test trajectories, no
# final selection and no MCAP.
SEARCH_OUTLASTING_DISCOVERY = ["-p", "bag_path:=none", "-p", "trajectories:=3", "-p", "retest_trajectories:=100",
                               "-p", "final_selection:=false"]


def test_monitor_shows_live_progress(ros, tmp_path):
    # The run must outlast discovery (about 2 s): latched data goes with its publisher's process. The
    # default run takes about 4 s on a quiet machine, too close; M = 3 makes its search about three times
    # longer. The re-tests (100 trajectories) and no final selection keep the rest of its work small.
    # A controller in the namespace gets each new best pushed (the display pair of a realtime simulator).
    ns = unique_namespace()
    monitor = start_node("monitor", ns, log_dir=str(tmp_path))
    ctl = start_node("controller", ns, log_dir=str(tmp_path))
    probe = Probe(ros, ns, {topics.BEST_POLICY: Float64MultiArray}, qos=LATCHED_QOS)
    getter = probe.node.create_client(GetParameters, f"{ns}/controller/get_parameters")
    assert probe.wait(getter.service_is_ready, 30.0)
    opt = start_node("optimizer", ns, *SEARCH_OUTLASTING_DISCOVERY, log_dir=str(tmp_path))
    try:
        assert probe.wait(lambda: probe.messages[topics.BEST_POLICY] or opt.poll() is not None, 60.0)
        # How many bests the probe sees depends on when discovery completes (the best may have settled
        # by then); the latched final one always arrives, and the controller must hold it.
        assert probe.wait(lambda: opt.poll() is not None, 300.0)  # a hang guard (about 15 s on a quiet machine)
        assert opt.returncode == 0, output(opt)
        reply = call_service(ros, getter, GetParameters.Request(names=[topics.POLICY_PARAMETER]))
        held = reply.values[0].double_array_value
        # The last best the probe saw is the final one (latched) and the one the controller holds.
        np.testing.assert_array_equal(held, probe.messages[topics.BEST_POLICY][-1].data)
        assert np.any(np.asarray(held) != 0.0)
    finally:
        probe.close()
        stop(opt)
        stop(monitor, ctl)
    out, _ = output(monitor)
    assert "re-test metric" in out and "s/iteration" in out, out
    lines = [line.split() for line in out.splitlines() if line.strip() and line.split()[0].isdigit()]
    assert lines, out
    for fields in lines:
        iteration, used = int(fields[0]), int(fields[3])
        assert used == 3 * (25 + iteration * 2 * 25)  # init, then 2 estimates per particle per sweep, M = 3
        assert -1.0 <= float(fields[1]) <= 0.0 and 1.0 <= float(fields[2]) <= 3000.0
    assert [int(f[0]) for f in lines] == sorted(int(f[0]) for f in lines)
    assert len(probe.messages[topics.BEST_POLICY][-1].data) == 30


def test_a_display_controller_that_never_answers_delays_the_exit_a_bounded_time(ros, tmp_path):
    # A node nobody spins: the optimizer sees its set_parameters service, and no request is ever answered.
    # As in the monitor test, M = 3 makes the run outlast discovery.
    ns = unique_namespace()
    mute = Node("controller", namespace=ns, context=ros.context)
    args = SEARCH_OUTLASTING_DISCOVERY
    found = f"found {ns}/controller/set_parameters"
    procs = []
    try:
        (tmp_path / "waits").mkdir()
        first = start_node("optimizer", ns, *args, log_dir=str(tmp_path / "waits"))
        procs.append(first)
        assert wait_exit(first, 300) == 0, output(first)  # a hang guard
        _, err = output(first)
        assert found in err, err
        assert f"{ns}/controller/set_parameters did not answer for the last best in 10 s" in err, err
        # A signal during that wait stops the node at once, saying so.
        (tmp_path / "stopped").mkdir()
        second = start_node("optimizer", ns, *args, log_dir=str(tmp_path / "stopped"))
        procs.append(second)
        assert spin_until(ros.executor, lambda: "final best:" in output(second)[1] or second.poll() is not None, 300)
        assert found in output(second)[1], output(second)
        second.send_signal(signal.SIGINT)
        assert wait_exit(second, 60) == 130, output(second)
        _, err = output(second)
        assert "SIGINT: interrupted before the last best reached its subscribers" in err, err
        assert "did not answer" not in err and "Traceback" not in err, err
    finally:
        stop(*procs)
        mute.destroy_node()


def test_killing_the_controller_mid_episode_stops_the_optimizer_cleanly(ros, tmp_path):
    # The acrobot's episodes last 2000 steps, so the kill lands inside one.
    ns = unique_namespace()
    logs = str(tmp_path)
    bench = ["-p", "benchmark:=acrobot"]
    sim = start_node("simulator", ns, "-p", "mode:=lockstep", *bench, log_dir=logs)
    ctl = start_node("controller", ns, *bench, log_dir=logs)
    opt = start_node("optimizer", ns, *bench, *ros_args({"evaluator": "ros", "iterations": 50, "swarm.size": 4,
                                                         "episode_timeout": 2.0, "bag_path": "none"}),
                     log_dir=logs)
    probe = Probe(ros, ns, {topics.REWARD: Float64})
    rewards = probe.messages[topics.REWARD]
    try:
        # Well inside the run and inside an episode: 300 steps into the 2000 of one.
        assert probe.wait(lambda: len(rewards) >= 4 * 2000 + 300 or opt.poll() is not None, 90.0)
        assert opt.poll() is None, output(opt)
        stop(ctl, sig=signal.SIGKILL)
        assert len(rewards) % 2000 not in (0, 1999)
        status = wait_exit(opt, 120)   # a hang guard; how soon it stops: benchmarks/realtime_rate.py --stall
    finally:
        probe.close()
        stop(opt, sim, ctl)
    _, err = output(opt)
    assert status == 1, err
    assert "ros evaluator failed" in err and "stalled" in err and "stopping" in err, err


def test_optimizer_without_a_simulator_says_so(tmp_path):
    res = run_node_cmd("optimizer", "-r", f"__ns:={unique_namespace()}", "-p", "evaluator:=ros", "-p",
                       "startup_timeout:=1.0", "-p", "bag_path:=none", timeout=60)
    assert res.returncode == 1, res.stderr
    assert "no simulator/controller pair answered" in res.stderr and "simulator" in res.stderr


def test_optimizer_with_no_arguments_runs_the_paper_protocol(tmp_path):
    # timeout: a hang guard only; the run's wall time is measured in benchmarks/realtime_rate.py --protocol.
    res = run_node_cmd("optimizer", "-r", f"__ns:={unique_namespace()}", timeout=300, cwd=str(tmp_path))
    assert res.returncode == 0, res.stderr
    assert "25 particles, 200 iterations, M = 1, best re-tested on 500 trajectories" in res.stderr
    assert "iteration   200" in res.stderr and "final best: balancing_steps" in res.stderr
    # The policy chosen, and three episodes of it that are the batch kernels' for the recorded re-test key.
    recording = assert_best_policy_recording(tmp_path / "bags" / "pendulum_best_0.mcap", make_problem("pendulum"),
                                             metadata={"seed": 0, "iterations": 200, "episodes": 3})
    assert json.loads(recording.metadata["configuration"])["benchmark"] == "pendulum"


@pytest.mark.parametrize("simulated, mode, controlled, says", [
    ("mountain_car", "lockstep", "mountain_car", "controller {ns}/controller controls 'mountain_car', the optimizer "
                                                 "optimises 'pendulum'"),
    ("mountain_car", "lockstep", "pendulum", "the simulator of {ns} runs 'mountain_car', the optimizer optimises 'pendulum'"),
    # A realtime simulator would play the episode at wall-clock speed, holding commands: refused, not slow.
    ("pendulum", "realtime", "pendulum", "the simulator of {ns} runs in 'realtime' mode; the ros evaluator needs"),
])
def test_a_pair_that_cannot_serve_the_evaluator_is_refused(tmp_path, simulated, mode, controlled, says):
    # Pendulum and mountain car policies have the same size: only the benchmark names tell them apart.
    ns = unique_namespace()
    logs = str(tmp_path)
    pair = [start_node("simulator", ns, "-p", f"mode:={mode}", "-p", f"benchmark:={simulated}", log_dir=logs),
            start_node("controller", ns, "-p", f"benchmark:={controlled}", log_dir=logs)]
    opt = start_node("optimizer", ns, *ros_args({**TINY, "evaluator": "ros", "bag_path": "none"}), log_dir=logs)
    try:
        status = wait_exit(opt, 60)
    finally:
        stop(opt, *pair)
    _, err = output(opt)
    assert status == 1, err
    assert says.format(ns=ns) in err, err


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_optimizer_stops_cleanly_on_a_signal(tmp_path, sig):
    opt = start_node("optimizer", unique_namespace(), "-p", "iterations:=100000", "-p", "bag_path:=none",
                     log_dir=str(tmp_path))
    try:
        deadline = time.monotonic() + 60
        while "iteration    10" not in output(opt)[1] and time.monotonic() < deadline and opt.poll() is None:
            time.sleep(0.1)
        opt.send_signal(sig)
        status = wait_exit(opt, 20)
    finally:
        stop(opt)
    _, err = output(opt)
    assert status == 130, err
    assert "Traceback" not in err, err
