"""Controller parameter swaps (accepted and refused) and node start-up with bad parameters (real processes)."""

import math
import os
import re

import numpy as np
import pytest
from rcl_interfaces.srv import GetParameters, SetParameters
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState

from mcsps_ros import topics
from mcsps_ros.core.problems import make_problem
from ros_helpers import Probe, call_service, output, run_node_cmd, spin_until, start_node, stop, unique_namespace

pytestmark = pytest.mark.ros  # starts ROS node processes or servers

TIMEOUT = 20.0


def call(env, client, request):
    return call_service(env, client, request)


def set_request(value, kind=Parameter.Type.DOUBLE_ARRAY):
    request = SetParameters.Request()
    request.parameters = [Parameter(topics.POLICY_PARAMETER, kind, value).to_parameter_msg()]
    return request


def documented_refusals():
    """The ``reason="..."`` texts msg_docs/controller.md quotes for a swap refused (wrong length, non-finite)."""
    path = os.path.join(os.path.dirname(__file__), os.pardir, "msg_docs", "controller.md")
    with open(path) as f:
        text = " ".join(f.read().split())  # the quotes are wrapped across lines
    reasons = re.findall(r'reason="([^"]*)"', text)
    assert len(reasons) == 2, reasons
    return reasons


def test_controller_refuses_bad_swaps_and_keeps_the_old_policy(ros, tmp_path):
    ns = unique_namespace()
    problem = make_problem("pendulum")
    proc = start_node("controller", ns, log_dir=str(tmp_path))
    probe = Probe(ros, ns, {topics.COMMAND: JointState})
    node = probe.node
    try:
        setter = node.create_client(SetParameters, f"{ns}/controller/set_parameters")
        getter = node.create_client(GetParameters, f"{ns}/controller/get_parameters")
        state_pub = node.create_publisher(JointState, topics.STATE, probe.subs[0].qos_profile)
        assert probe.wait(lambda: setter.service_is_ready() and getter.service_is_ready()
                          and state_pub.get_subscription_count() > 0, TIMEOUT), output(proc)

        good = np.random.default_rng(3).uniform(-3.0, 3.0, problem.n_parameters)
        assert call(ros, setter, set_request(good.tolist())).results[0].successful

        # The reasons, word for word as msg_docs/controller.md quotes them (read from it, so they cannot drift).
        wrong_length, non_finite = documented_refusals()
        refusals = {
            wrong_length: set_request([1.0] * 29),
            non_finite: set_request([1.0] * 10 + [math.inf] + [0.0] * 19),
        }
        for why, request in refusals.items():
            result = call(ros, setter, request).results[0]
            assert not result.successful and result.reason == why, (result.reason, why)
        # A different type is refused by rclpy itself (the parameter stays a double array).
        wrong_type = call(ros, setter, set_request("fast", Parameter.Type.STRING)).results[0]
        assert not wrong_type.successful

        # Both outcomes are logged by the controller.
        assert probe.wait(lambda: "policy swapped (1 swaps so far)" in output(proc)[1]
                          and "policy swap refused, the old policy keeps running" in output(proc)[1]
                          and wrong_length in output(proc)[1], TIMEOUT), output(proc)

        request = GetParameters.Request(names=[topics.POLICY_PARAMETER])
        held = np.array(call(ros, getter, request).values[0].double_array_value)
        np.testing.assert_array_equal(held, good)

        # The policy that runs is still `good`: commands for tagged states match the core's.
        key, episode = 77, 5
        states = [(0.05 * k - 0.4, 0.3 - 0.07 * k) for k in range(12)]
        for step, s in enumerate(states):
            msg = JointState(name=["pole"], position=[s[0]], velocity=[s[1]])
            msg.header.frame_id = topics.state_tag(key, episode, step)
            state_pub.publish(msg)
        assert probe.wait(lambda: len(probe.messages[topics.COMMAND]) >= len(states), TIMEOUT)
        got = [m.effort.tolist() for m in probe.messages[topics.COMMAND]]
        want = [[problem.command(good, s, key, episode, t)] for t, s in enumerate(states)]
        assert got == want
        # Each command carries the tag of the state it answers, and names the joint it acts on.
        assert [m.header.frame_id for m in probe.messages[topics.COMMAND]] == [
            topics.state_tag(key, episode, t) for t in range(len(states))]
        assert {tuple(m.name) for m in probe.messages[topics.COMMAND]} == {("pole",)}
        # The check can tell policies apart: the start-up policy (zeros) would answer differently.
        zeros = np.zeros(problem.n_parameters)
        assert want != [[problem.command(zeros, s, key, episode, t)] for t, s in enumerate(states)]
        # The final state of an episode gets no command: the next command answers the state after it
        # (one writer's messages arrive in order).
        for frame_id in (topics.state_tag(key, episode, 12, final=True), topics.state_tag(key, episode + 1, 0)):
            msg = JointState(name=["pole"], position=[0.0], velocity=[0.0])
            msg.header.frame_id = frame_id
            state_pub.publish(msg)
        assert probe.wait(lambda: len(probe.messages[topics.COMMAND]) > len(states), TIMEOUT)
        assert [m.header.frame_id for m in probe.messages[topics.COMMAND][len(states):]] == [
            topics.state_tag(key, episode + 1, 0)]
    finally:
        probe.close()
        stop(proc)


def test_params_file_errors_stop_every_node_with_a_clear_message(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("/**:\n  ros__parameters:\n    benchmark: pendulum\n/**/optimizer:\n  ros__parameters:\n"
                   "    trajectories: 0\n")
    res = run_node_cmd("optimizer", "--params-file", str(bad), timeout=60)
    assert res.returncode == 2
    assert str(bad) in res.stderr and "'trajectories' = 0" in res.stderr and "must be >= 1" in res.stderr

    malformed = tmp_path / "malformed.yaml"
    malformed.write_text("/**:\n  ros__parameters:\n    benchmark: [pendulum\n")
    for name in ("optimizer", "simulator", "controller"):
        res = run_node_cmd(name, "--params-file", str(malformed), timeout=60)
        assert res.returncode == 2, (name, res.stderr)
        assert f"{malformed}: malformed YAML" in res.stderr, res.stderr

    unknown = tmp_path / "unknown.yaml"
    unknown.write_text("/**/simulator:\n  ros__parameters:\n    mode: lockstep\n    sped: 2.0\n")
    res = run_node_cmd("simulator", "--params-file", str(unknown), timeout=60)
    assert res.returncode == 2 and str(unknown) in res.stderr and "'sped' = 2.0" in res.stderr, res.stderr


def test_bad_override_on_the_command_line(tmp_path):
    res = run_node_cmd("simulator", "-p", "mode:=fast", timeout=60)
    assert res.returncode == 2 and "'mode' = 'fast' must be one of realtime, lockstep" in res.stderr, res.stderr
    res = run_node_cmd("optimizer", "-p", "iteratons:=5", timeout=60)
    assert res.returncode == 2 and "unknown parameter 'iteratons'" in res.stderr, res.stderr
    res = run_node_cmd("controller", "-p", "policy_parameters:=[1.0, 2.0]", timeout=60)
    assert res.returncode == 2 and "expects 30 parameters" in res.stderr, res.stderr


@pytest.mark.parametrize("name", ["optimizer", "simulator"])
def test_wrong_type_override_is_reported(name):
    key = "iterations:=2.5" if name == "optimizer" else "speed:=fast"
    res = run_node_cmd(name, "-p", key, timeout=60)
    assert res.returncode == 2 and key.split(":=")[0] in res.stderr, res.stderr


def test_shipped_params_file_with_command_line_overrides(tmp_path):
    config_file = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "config",
                               "mountain_car.yaml")
    res = run_node_cmd("optimizer", "--params-file", config_file, "-p", "iterations:=1", "-p", "trajectories:=2",
                       "-p", "retest_trajectories:=5", "-p", "swarm.size:=4", "-p", "bag_path:=none", timeout=60)
    assert res.returncode == 0, res.stderr
    assert "MCSPS on mountain_car: 4 particles, 1 iterations, M = 2, best re-tested on 5 trajectories" in res.stderr


def thread_cpus(pid):
    """Every thread of process ``pid`` -> the CPUs it may run on (Linux's Cpus_allowed_list)."""
    cpus = {}
    for tid in os.listdir(f"/proc/{pid}/task"):
        with open(f"/proc/{pid}/task/{tid}/status") as f:
            cpus[tid] = next(line.split(":")[1].strip() for line in f if line.startswith("Cpus_allowed_list"))
    return cpus


def test_cpu_pins_every_thread_of_the_node_and_a_missing_cpu_is_refused(ros, tmp_path):
    cpu = max(os.sched_getaffinity(0))  # a CPU this machine has; on one CPU the test still checks the mask
    ns = unique_namespace()
    proc = start_node("controller", ns, "-p", f"cpu:={cpu}", log_dir=str(tmp_path))
    probe = Probe(ros, ns, {})
    try:
        client = probe.node.create_client(GetParameters, f"{ns}/controller/get_parameters")
        # The service exists only after rclpy.init, and run_node pins the process before that.
        assert spin_until(ros.executor, client.service_is_ready, TIMEOUT), output(proc)
        cpus = thread_cpus(proc.pid)
        assert len(cpus) > 3  # rclpy's and the DDS middleware's threads, not just the main one
        assert set(cpus.values()) == {str(cpu)}, cpus
    finally:
        probe.close()
        assert stop(proc) == [0]
    res = run_node_cmd("simulator", "-p", "cpu:=4095", timeout=60)
    assert res.returncode == 2 and "parameter 'cpu' = 4095: this process may only run on CPUs" in res.stderr, res.stderr
    res = run_node_cmd("optimizer", "-p", "cpu:=-2", timeout=60)
    assert res.returncode == 2 and "'cpu' = -2 must be >= -1" in res.stderr, res.stderr


def test_cpu_is_read_from_the_command_line_before_the_node_starts(tmp_path):
    # run_node pins with this value before rclpy.init, so the middleware's threads inherit the mask.
    from mcsps_ros import config
    from mcsps_ros.nodes.common import command_line_cpu

    params = tmp_path / "cpu.yaml"
    params.write_text("/**:\n  ros__parameters:\n    cpu: 1\n/**/optimizer:\n  ros__parameters:\n    cpu: 0\n")
    args = ["prog", "--ros-args", "--params-file", str(params)]
    assert command_line_cpu("controller", ["prog"]) == (-1, "default")
    assert command_line_cpu("controller", args) == (1, str(params))
    assert command_line_cpu("optimizer", args) == (0, str(params))
    assert command_line_cpu("controller", args + ["-p", "cpu:=0"]) == (0, "command line")
    with pytest.raises(config.ConfigError, match="'cpu' = -2 must be >= -1"):
        command_line_cpu("simulator", ["prog", "--ros-args", "-p", "cpu:=-2"])
