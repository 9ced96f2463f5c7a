"""examples/pid_tuning, a user's own ROS 2 package whose PID gains the optimizer tunes: the plant, the PID law
and the offline episode (unit tests), and the two nodes through ROS against the offline episode, bit for bit.

The package imports nothing from mcsps_ros. Its offline ``run_episode`` is the reference the optimizer's
``external`` evaluator is tested against, so the tests here hold it to what the nodes do together, and check
that tuning is worth it: gains found by scipy cost at least 30 % less than the controller's defaults.
"""

import ast
import math
import os
import re
import signal
import subprocess
import sys
import time
import uuid
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
import yaml

from ros_helpers import (assert_bits_equal, call_service, die_with_parent, output, start_example_module, stop,
                         unique_namespace)

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "pid_tuning"
sys.path.insert(0, str(EXAMPLE))

from pid_tuning import motor  # noqa: E402
from pid_tuning.episode import DEFAULT_GAINS, OUTPUT_LIMIT, run_episode  # noqa: E402
from pid_tuning.pid import PID  # noqa: E402

TIMEOUT = 120.0   # bounds a hang only: every wait is for an event
SEEDS = range(8)  # the episodes the offline tuning averages over


def bits(x):
    return np.float64(x).view(np.uint64)


def mean_cost(gains, seeds=SEEDS):
    """The mean over ``seeds`` of minus the episode return (lower is better)."""
    return -math.fsum(run_episode(*gains, seed)[0] for seed in seeds) / len(seeds)


# --- the plant, the PID law and the offline episode --------------------------------------------------------

def test_an_episode_is_a_pure_function_of_seed_and_gains():
    first = run_episode(*DEFAULT_GAINS, 5)
    assert first[1] == motor.EPISODE_STEPS and first[0] < 0.0
    assert bits(run_episode(*DEFAULT_GAINS, 5)[0]) == bits(first[0])
    assert len({bits(run_episode(*DEFAULT_GAINS, seed)[0]) for seed in range(6)}) == 6
    assert bits(run_episode(0.3, 2.0, 0.0, 5)[0]) != bits(first[0])
    # The load is drawn segment by segment: a longer episode of a seed starts with the shorter one's loads.
    short, long = motor.load_torque_profile(5, 40), motor.load_torque_profile(5, 300)
    assert [bits(x) for x in long[:40]] == [bits(x) for x in short] and len(long) == 300
    assert motor.load_torque_profile(6, 40) != short


def test_the_exact_step_is_the_matrix_exponential():
    """motor.discretize (plain Python) against scipy's expm of the augmented matrix: the exact zero-order-hold
    step of the motor's linear equations."""
    from scipy.linalg import expm

    R, L, K, J, b = motor.RESISTANCE, motor.INDUCTANCE, motor.TORQUE_CONSTANT, motor.INERTIA, motor.FRICTION
    for dt in (0.01, 0.002):
        m = np.zeros((5, 5))
        m[:3, :3] = [[-R / L, -K / L, 0.0], [K / J, -b / J, 0.0], [0.0, 1.0, 0.0]]
        m[:3, 3:] = [[1.0 / L, 0.0], [0.0, -1.0 / J], [0.0, 0.0]]
        want = expm(m * dt)
        ad, bd = motor.discretize(dt)
        np.testing.assert_allclose(np.array(ad), want[:3, :3], rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(np.array(bd), want[:3, 3:], rtol=1e-12, atol=1e-15)
        assert ad[2][2] == 1.0 and ad[0][2] == ad[1][2] == 0.0   # the angle drives nothing


def settled_error(kp, ki, load, steps=600):
    """Set-point minus speed after ``steps`` steps of the PI(D) loop under a constant ``load`` [N m]."""
    m = motor.Motor()
    m.reset(0, steps, load=[load] * steps)
    pid = PID(kp, ki, 0.0, OUTPUT_LIMIT)
    while not m.done:
        m.step(pid.command(m.setpoint_speed, m.speed, 0.0 if m.k == 0 else m.dt))
    return motor.SETPOINTS[1] - m.speed


def test_p_only_leaves_a_steady_state_error_under_load_and_the_integral_removes_it():
    K, R, b = motor.TORQUE_CONSTANT, motor.RESISTANCE, motor.FRICTION
    kp, w_ref = DEFAULT_GAINS[0], motor.SETPOINTS[1]
    errors = []
    for load in (0.0, 0.02, 0.04):
        # Steady state of the equations with V = kp e: e (kp + K + R b / K) = w_ref (K + R b / K) + R load / K
        predicted = (w_ref * (K + R * b / K) + R * load / K) / (kp + K + R * b / K)
        error = settled_error(kp, 0.0, load)
        assert error == pytest.approx(predicted, rel=1e-9)
        errors.append(error)
        assert abs(settled_error(kp, DEFAULT_GAINS[1], load)) < 1e-9
    assert errors[0] > 20.0 and errors[2] - errors[0] > 5.0   # rad/s: far from the set-point, more so under load


def test_pid_holds_its_integral_while_saturated_and_has_no_derivative_kick():
    pid = PID(0.1, 1.0, 0.0, 1.0)
    assert pid.command(100.0, 0.0, 0.0) == 1.0 and pid.integral == 0.0      # first sample: P only, clamped
    assert pid.command(100.0, 0.0, 0.1) == 1.0 and pid.integral == 0.0      # saturated: the integral holds
    # The error changes sign: the integral takes it at once, and the output leaves the limit.
    assert pid.command(100.0, 101.0, 0.1) == 0.1 * -1.0 + 1.0 * (-1.0 * 0.1) and pid.integral == -1.0 * 0.1
    # The derivative acts on the measurement: a set-point step with a steady measurement gives no kick.
    pid = PID(0.0, 0.0, 0.05, 12.0)
    pid.command(100.0, 50.0, 0.0)
    assert pid.command(120.0, 50.0, 0.01) == 0.0
    assert pid.command(120.0, 52.0, 0.01) == 0.05 * (-(52.0 - 50.0) / 0.01)
    pid.reset()
    assert pid.command(120.0, 60.0, 0.01) == 0.0 and pid.integral == 0.0   # no past: no derivative, no area


def test_tuned_gains_cost_at_least_30_percent_less_than_the_defaults():
    """scipy's Nelder-Mead (from the defaults, then restarted where it stopped; in the controller's ranges) on
    the mean cost of 8 seeded episodes: the example is worth tuning, and the best gains lie inside the task
    file's search box."""
    from scipy.optimize import minimize

    task = yaml.safe_load((EXAMPLE / "config" / "task.yaml").read_text())["/mcsps/optimizer"]["ros__parameters"]
    box = task["external"]
    assert box["parameters"] == ["kp", "ki", "kd"]
    ranges = [(0.0, 10.0), (0.0, 100.0), (0.0, 0.1)]                  # the controller's own ranges
    assert all(lo <= low < high <= hi for (lo, hi), low, high in zip(ranges, box["lower"], box["upper"]))
    start = DEFAULT_GAINS
    for _ in range(2):
        best = minimize(mean_cost, start, method="Nelder-Mead", bounds=ranges,
                        options={"xatol": 1e-3, "fatol": 0.5, "maxfev": 300})
        start = best.x
    default = mean_cost(DEFAULT_GAINS)
    assert best.fun <= 0.7 * default, (best.x, best.fun, default)
    assert all(low <= x <= high for x, low, high in zip(best.x, box["lower"], box["upper"])), best.x


def test_the_package_is_an_ament_python_package():
    root = ET.parse(EXAMPLE / "package.xml").getroot()
    assert root.get("format") == "3" and root.findtext("name") == "pid_tuning"
    assert root.findtext("export/build_type") == "ament_python"
    depends = {e.text for e in root.iter("exec_depend")}
    assert {"rclpy", "std_msgs", "std_srvs", "sensor_msgs", "rosgraph_msgs"} <= depends
    assert (EXAMPLE / "resource" / "pid_tuning").is_file()
    assert "install_scripts=$base/lib/pid_tuning" in (EXAMPLE / "setup.cfg").read_text()
    scripts = [node.value for node in ast.walk(ast.parse((EXAMPLE / "setup.py").read_text()))
               if isinstance(node, ast.Constant) and isinstance(node.value, str) and " = pid_tuning." in node.value]
    assert sorted(scripts) == ["motor_simulator = pid_tuning.simulator_node:main",
                               "pid_controller = pid_tuning.controller_node:main"]
    for folder in ("launch", "config"):
        assert any((EXAMPLE / folder).iterdir())
    for path in EXAMPLE.rglob("*.py"):   # a user's package: rclpy and standard messages, no mcsps_ros
        assert "mcsps_ros" not in {alias.name.split(".")[0] for node in ast.walk(ast.parse(path.read_text()))
                                   if isinstance(node, (ast.Import, ast.ImportFrom))
                                   for alias in (node.names if isinstance(node, ast.Import)
                                                 else [ast.alias(node.module or "")])}, path


# --- the two nodes through ROS -------------------------------------------------------------------------------

def start(module, namespace, log_dir, *ros_args):
    """``python -m pid_tuning.<module>`` as its own process, with the example on its PYTHONPATH."""
    return start_example_module(EXAMPLE, f"pid_tuning.{module}", log_dir, "--ros-args", "-r", f"__ns:={namespace}",
                                *ros_args)


class Pair:
    """The test's view of one motor_simulator / pid_controller pair: parameter and reset clients, and
    everything the simulator publishes at the end of a step or an episode."""

    TOPICS = ("reward", "episode_return", "done", "clock")

    def __init__(self, ros, namespace):
        from rcl_interfaces.srv import GetParameters, SetParameters
        from rosgraph_msgs.msg import Clock
        from std_msgs.msg import Bool, Float64
        from std_srvs.srv import Trigger

        from mcsps_ros.nodes.common import STREAM_QOS

        self.ros = ros
        self.node = ros.node(f"pid_probe_{uuid.uuid4().hex[:6]}", namespace)
        self.set_controller = self.node.create_client(SetParameters, "pid_controller/set_parameters")
        self.get_controller = self.node.create_client(GetParameters, "pid_controller/get_parameters")
        self.set_simulator = self.node.create_client(SetParameters, "motor_simulator/set_parameters")
        self.reset = self.node.create_client(Trigger, "reset")
        self.received = {topic: [] for topic in self.TOPICS}
        self.rewards, self.returns, self.dones, self.clock = (self.received[t] for t in self.TOPICS)
        self.subscriptions = []
        for topic, kind in zip(self.TOPICS, (Float64, Float64, Bool, Clock)):
            into = self.received[topic]
            take = ((lambda msg, into=into: into.append(msg.clock.sec * 1_000_000_000 + msg.clock.nanosec))
                    if kind is Clock else (lambda msg, into=into: into.append(msg.data)))
            self.subscriptions.append(self.node.create_subscription(kind, topic, take, STREAM_QOS))

    def wait(self, done, timeout=TIMEOUT):
        from mcsps_ros.nodes.common import spin_until

        return spin_until(self.ros.executor, done, timeout)

    def set(self, client, **values):
        from rcl_interfaces.srv import SetParameters
        from rclpy.parameter import Parameter

        parameters = [Parameter(name, value=value).to_parameter_msg() for name, value in values.items()]
        request = SetParameters.Request(parameters=parameters)
        return call_service(self.ros, client, request, TIMEOUT).results

    def gains(self):
        from rcl_interfaces.srv import GetParameters

        values = call_service(self.ros, self.get_controller, GetParameters.Request(names=["kp", "ki", "kd"])).values
        return tuple(v.double_value for v in values)

    def warm_up(self):
        """One-step episodes until each of the four topics has brought a message: a writer can learn of a
        reader after the reader has seen it, and it sends nothing to it until then. Every later message then
        arrives; a warm-up episode's may still come, before the next episode's on each topic."""
        from std_srvs.srv import Trigger

        assert self.wait(lambda: all(s.get_publisher_count() == 1 for s in self.subscriptions))
        assert all(r.successful for r in self.set(self.set_simulator, episode_steps=1))
        deadline = time.monotonic() + TIMEOUT
        while not all(self.received.values()):
            assert time.monotonic() < deadline, {topic: len(got) for topic, got in self.received.items()}
            self.reset.call_async(Trigger.Request())    # replies are not needed (the first can be lost)
            self.wait(lambda: all(self.received.values()), 1.0)   # the pace of the retries, not a limit
        assert all(r.successful for r in self.set(self.set_simulator, episode_steps=motor.EPISODE_STEPS))

    def episode(self, trace):
        """Reset once and wait for the episode whose steps ``trace`` (run_episode's) holds: its last reward,
        its return, done and the clock at its end. Returns (the reply or None, seconds from the reset's request
        to the last reward). Waits on what the episode's own messages hold, so a message of an earlier
        abandoned episode still on its way (it comes first on its topic) cannot be taken for them."""
        from std_srvs.srv import Trigger

        for got in self.received.values():
            got.clear()
        last_reward, end = bits(trace[-1][4]), len(trace) * round(motor.DT * 1e9)
        started = time.monotonic()
        future = self.reset.call_async(Trigger.Request())
        assert self.wait(lambda: len(self.rewards) >= len(trace) and bits(self.rewards[-1]) == last_reward), (
            f"episode not complete: {len(self.rewards)} rewards, the last {self.rewards[-1:]}")
        took = time.monotonic() - started
        # /clock: the episode's time at each step and at its end (keep-last: the end's is never lost).
        assert self.wait(lambda: self.returns and self.dones and self.clock and self.clock[-1] == end), (
            self.returns, self.dones, self.clock[-3:], end)
        assert all(t % round(motor.DT * 1e9) == 0 for t in self.clock) and all(self.dones)
        self.wait(future.done, 5.0)   # bounds the wait for a reply that was lost; its absence is not failed
        if not future.done():
            self.reset.remove_pending_request(future)
        return (future.result() if future.done() else None), took


@pytest.mark.ros
def test_the_nodes_run_the_offline_episode_bit_for_bit(ros, tmp_path):
    """Through ROS, two seeds x two gain sets: every reward and the return equal run_episode's bit for bit,
    and /clock follows the episode's time; a reset in the middle of an episode abandons it and the next
    episode is exact too; rclpy refuses a gain outside its range and the gains stay; SIGINT and SIGTERM stop
    the nodes with status 0, no traceback."""
    namespace = unique_namespace()
    simulator = start("simulator_node", namespace, tmp_path, "-p", "publish_clock:=true",
                      "-r", f"/clock:={namespace}/clock")   # /clock is global: into the test's namespace
    controller = start("controller_node", namespace, tmp_path)
    try:
        pair = Pair(ros, namespace)
        clients = (pair.set_controller, pair.get_controller, pair.set_simulator, pair.reset)
        assert pair.wait(lambda: all(c.service_is_ready() for c in clients)), "the pair's services never appeared"
        pair.warm_up()
        replies, rates = [], []
        for gains in (DEFAULT_GAINS, (1.0, 6.5, 0.001)):
            assert all(r.successful for r in pair.set(pair.set_controller, kp=gains[0], ki=gains[1], kd=gains[2]))
            for seed in (3, 2 ** 31 - 1):
                assert all(r.successful for r in pair.set(pair.set_simulator, seed=seed))
                trace = []
                want, steps = run_episode(*gains, seed, trace=trace)
                reply, took = pair.episode(trace)
                assert_bits_equal(pair.rewards[-steps:], [row[4] for row in trace],
                                  f"rewards, seed {seed}, gains {gains}")
                assert_bits_equal(pair.returns[-1], want, f"return, seed {seed}, gains {gains}")
                replies.append((seed, reply))
                rates.append(steps / took)
        answered = [(seed, reply) for seed, reply in replies if reply is not None]
        assert answered, "no reset was answered"
        for seed, reply in answered:
            assert reply.success and f"seed {seed}" in reply.message, reply
        print(f"lockstep rate: {', '.join(f'{r:.0f}' for r in rates)} steps/s")

        # A reset while an episode runs: the long episode is abandoned (it would end only after 10**6
        # steps), and the next one is exact.
        assert all(r.successful for r in pair.set(pair.set_simulator, seed=11, episode_steps=10 ** 6))
        pair.rewards.clear()
        pair.reset.call_async(pair.reset.srv_type.Request())
        assert pair.wait(lambda: len(pair.rewards) >= 20)
        assert all(r.successful for r in pair.set(pair.set_simulator, seed=12, episode_steps=motor.EPISODE_STEPS))
        trace = []
        want, steps = run_episode(*gains, 12, trace=trace)
        pair.episode(trace)
        assert_bits_equal(pair.rewards[-steps:], [row[4] for row in trace], "rewards after a reset mid-episode")
        assert_bits_equal(pair.returns, [want], "the return after a reset mid-episode")

        # The target's own validation: out of range (and of the wrong type) is refused, the gains stay.
        before = pair.gains()
        assert before == gains
        refused = pair.set(pair.set_controller, kp=50.0) + pair.set(pair.set_controller, ki=-1.0) \
            + pair.set(pair.set_controller, kd=1)
        assert [r.successful for r in refused] == [False, False, False], refused
        assert "kp" in refused[0].reason and "range" in refused[0].reason
        assert pair.gains() == before
    finally:
        codes = stop(simulator, sig=signal.SIGINT) + stop(controller, sig=signal.SIGTERM)
    assert codes == [0, 0]
    for proc in (simulator, controller):
        assert "Traceback" not in output(proc)[1], output(proc)[1]


@pytest.mark.ros
def test_a_gain_outside_its_range_on_the_command_line_stops_the_controller_with_one_line():
    env = os.environ.copy()
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(EXAMPLE), env.get("PYTHONPATH")]))
    done = subprocess.run([sys.executable, "-m", "pid_tuning.controller_node", "--ros-args", "-p", "kp:=50.0"],
                          env=env, capture_output=True, text=True, timeout=TIMEOUT, preexec_fn=die_with_parent())
    assert done.returncode == 2, done
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("pid_controller: ") and "kp" in lines[0], done.stderr


# --- the launch file -------------------------------------------------------------------------------------------

sys.path.insert(0, str(Path(__file__).parent / "launch_standin"))
import standin  # noqa: E402  (launch and launch_ros as Jazzy has them where the file uses them: tests/launch_standin)

LAUNCH_FILE = EXAMPLE / "launch" / "pid_tuning.launch.py"
SHARES = {"pid_tuning": str(EXAMPLE), "mcsps_ros": str(Path(__file__).resolve().parents[1])}


def launch(params_dir=None, **arguments):
    """The commands the launch file starts with ``arguments`` (as ``name:=value``), and the launch's context."""
    description = standin.load(LAUNCH_FILE)
    context = standin.Context(description, arguments, SHARES)
    return [standin.command(node, context, params_dir) for node in standin.nodes(description, context)], context


def test_the_launch_file_starts_the_pair_and_with_tune_the_optimizer_whose_end_ends_the_launch():
    from launch.actions import EmitEvent
    from launch.events import Shutdown

    commands, context = launch()
    assert commands == [["motor_simulator", "--ros-args", "-r", "__ns:=/"],
                        ["pid_controller", "--ros-args", "-r", "__ns:=/"]]
    assert context.event_handlers == []   # without the optimizer nothing ends the launch but Ctrl-C
    commands, context = launch(tune="true", namespace="/bench")
    assert commands == [["motor_simulator", "--ros-args", "-r", "__ns:=/bench"],
                        ["pid_controller", "--ros-args", "-r", "__ns:=/bench"],
                        ["optimizer", "--ros-args", "-r", "__ns:=/mcsps", "--params-file",
                         str(EXAMPLE / "config" / "task.yaml")]]
    [handler] = context.event_handlers    # the optimizer's exit ends the launch
    assert [s.text for s in handler.target_action.executable] == ["optimizer"]
    [emit] = handler.on_exit
    assert isinstance(emit, EmitEvent) and isinstance(emit.event, Shutdown)
    # The argument's choices are checked before its condition is (IfCondition alone would take 'True', '1').
    for tune in ("yes", "True", "1"):
        with pytest.raises(RuntimeError, match=f'Argument "tune" provided value "{tune}" is not valid'):
            launch(tune=tune)
    # The task file's block is the launched optimizer's full name.
    assert list(yaml.safe_load((EXAMPLE / "config" / "task.yaml").read_text())) == ["/mcsps/optimizer"]


def test_launch_conditions_are_evaluated_as_jazzy_evaluates_them():
    from launch.conditions import IfCondition, InvalidConditionExpressionError, UnlessCondition
    from launch.substitutions import LaunchConfiguration

    class Context:
        launch_configurations = {}

    context = Context()
    for text, holds in (("true", True), (" TRUE ", True), ("1", True), ("false", False), ("False", False),
                        ("0", False)):
        context.launch_configurations = {"tune": text}
        assert IfCondition(LaunchConfiguration("tune")).evaluate(context) is holds
        assert UnlessCondition(LaunchConfiguration("tune")).evaluate(context) is (not holds)
    for text in ("yes", "", "2"):
        context.launch_configurations = {"tune": text}
        with pytest.raises(InvalidConditionExpressionError,
                           match=re.escape(f"expected one of [true, 1, false, 0] but got '{text}'")):
            IfCondition(LaunchConfiguration("tune")).evaluate(context)
    with pytest.raises(TypeError, match="Failed to normalize given item"):
        IfCondition(["a", ["b"]])


def console_scripts():
    """setup.py's console scripts, ``name -> module``, as ``ros2 run pid_tuning NAME`` finds them."""
    entries = [node.value for node in ast.walk(ast.parse((EXAMPLE / "setup.py").read_text()))
               if isinstance(node, ast.Constant) and isinstance(node.value, str) and " = pid_tuning." in node.value]
    return {name.strip(): target.split(":")[0].strip() for name, target in (e.split("=") for e in entries)}


@pytest.mark.ros
def test_the_launched_tuning_runs_to_its_end_and_sets_the_gains(tmp_path):
    """The launch file's three commands started as launch_ros starts them (the executables as ``ros2 run``
    finds them), in a namespace of the test's, with the shipped task file's names moved into it and a short
    run: the optimizer ends with status 0, prints the tuned gains as a params-file block for the launched
    controller and sets them there; the launch's shutdown (SIGINT) then stops the pair with status 0."""
    namespace = unique_namespace()
    task = yaml.safe_load((EXAMPLE / "config" / "task.yaml").read_text())
    settings = task["/mcsps/optimizer"]["ros__parameters"]
    external = settings["external"]
    for key in ("target_node", "reset_service", "seed_parameter", "return_topic", "done_topic"):
        assert external[key].startswith("/"), (key, external[key])   # absolute names, in the root namespace
        external[key] = namespace + external[key]
    settings.update(iterations=2, retest_trajectories=2)
    task_path = tmp_path / "task.yaml"
    task_path.write_text(yaml.safe_dump(task))
    commands, _ = launch(params_dir=str(tmp_path), tune="true", namespace=namespace, task_file=str(task_path))
    modules = {**{name: f"pid_tuning.{module.split('.')[-1]}" for name, module in console_scripts().items()},
               "optimizer": "mcsps_ros.nodes.optimizer"}
    procs = {argv[0]: start_example_module(EXAMPLE, modules[argv[0]], tmp_path, *argv[1:]) for argv in commands}
    optimizer = procs.pop("optimizer")
    try:
        status = optimizer.wait(timeout=600.0)   # bounds a hang only
    finally:
        codes = stop(optimizer, *procs.values(), sig=signal.SIGINT)   # the launch's shutdown: SIGINT to each
    out, err = output(optimizer)
    assert status == 0, err
    values = yaml.safe_load(out)[f"{namespace}/pid_controller"]["ros__parameters"]
    assert sorted(values) == ["kd", "ki", "kp"] and f"set the best values on {namespace}/pid_controller" in err
    lower, upper = external["lower"], external["upper"]
    assert all(lo <= values[g] <= hi for g, lo, hi in zip(("kp", "ki", "kd"), lower, upper))
    assert codes[1:] == [0, 0], {name: output(p) for name, p in procs.items()}
    for proc in procs.values():
        assert "Traceback" not in output(proc)[1]
