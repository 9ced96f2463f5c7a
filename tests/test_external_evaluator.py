"""The optimizer's ``external`` evaluator against ROS systems it knows nothing about.

In this process (the session's rclpy context): a toy simulator and controller of this file's own, to check
each way an episode can start, be scored and end, and each failure the evaluator survives or reports. As
processes: the examples/pid_tuning package (a DC motor simulator and a PID controller that import nothing of
mcsps_ros) tuned by the ``optimizer`` executable, its history held bit for bit to the same search run offline
on the example's own episode function.
"""

import math
import os
import signal
import subprocess
import sys

import numpy as np
import pytest
import yaml
from rcl_interfaces.msg import FloatingPointRange, ParameterDescriptor
from rcl_interfaces.srv import GetParameters
from rclpy.node import Node
from rosgraph_msgs.msg import Clock
from std_msgs.msg import Bool, Float64, Float64MultiArray
from std_srvs.srv import Empty, Trigger

from mcsps_ros import topics
from mcsps_ros.core.external import FAILED_RETURN, ExternalProblem, ExternalTask, episode_seed
from mcsps_ros.core.search import MonteCarloSwarmPolicySearch
from mcsps_ros.nodes import external_evaluator
from mcsps_ros.nodes.common import PROGRESS_QOS
from mcsps_ros.nodes.external_evaluator import ExternalEvaluationError, ExternalRollouts
from ros_helpers import (Probe, assert_checkpoint_matches, call_service, die_with_parent, output, run_node_cmd,
                         start_example_module, start_node, stop, unique_namespace)

pytestmark = pytest.mark.ros  # rclpy nodes in this process, and node processes

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
EXAMPLE = os.path.join(ROOT, "examples", "pid_tuning")


# -- a toy system of this file's own ----------------------------------------------------------------------------

TOY_STEPS = 12
TOY_DT = 0.1  # s of simulated time per step (its /clock)


def toy_rewards(gain, offset, seed, steps=TOY_STEPS):
    """The toy's rewards, offline: x' = x + u + 0.1 n, u = -gain x + offset, r = -x'^2, n ~ N(0, 1) from the
    seed (the nodes do the same float operations in the same order)."""
    rng = np.random.default_rng(seed)
    x = float(rng.normal())
    rewards = []
    for _ in range(steps):
        u = -(gain * x) + offset
        x = x + u + 0.1 * float(rng.normal())
        rewards.append(-(x * x))
    return rewards


def toy_return(gain, offset, seed, steps=TOY_STEPS):
    total = 0.0
    for r in toy_rewards(gain, offset, seed, steps):
        total += r
    return total


class ToySimulator(Node):
    """Lockstep toy plant: on ``reset`` (Trigger or Empty) it re-seeds from ``seed``, answers, then publishes
    ``obs``; each ``cmd`` steps it and publishes ``reward`` (and the ``clock``, t = k TOY_DT); after ``steps``
    steps ``episode_return`` and ``done``. ``nan_at``: the reward of that step is NaN. ``answer_resets``:
    resets it answers before it goes silent (-1: all)."""

    def __init__(self, namespace, context, reset_type=Trigger, steps=TOY_STEPS, nan_at=-1, answer_resets=-1):
        super().__init__("toy_sim", namespace=namespace, context=context)
        self.declare_parameter("seed", 0)
        self.steps, self.nan_at, self.answer_resets = steps, nan_at, answer_resets
        self.reward_pub = self.create_publisher(Float64, "reward", 100)
        self.return_pub = self.create_publisher(Float64, "episode_return", 10)
        self.done_pub = self.create_publisher(Bool, "done", 10)
        self.clock_pub = self.create_publisher(Clock, "clock", 10)
        self.obs_pub = self.create_publisher(Float64, "obs", 10)
        self.create_subscription(Float64, "cmd", self.on_cmd, 10)
        self.reset_type = reset_type
        self.create_service(reset_type, "reset", self.on_reset)
        self.start_timer = self.create_timer(0.0, self.start)
        self.start_timer.cancel()
        self.k = None
        self.resets = 0
        self.closed = False
        self.awaiting = False  # an observation is out, its command not yet in
        self.stale = False     # a reset came while awaiting: that command belongs to the abandoned episode

    def on_reset(self, request, response):
        if self.closed:
            return response
        self.resets += 1
        if 0 <= self.answer_resets < self.resets:
            self.k = None  # answers, but never starts the episode: a simulator gone silent
            if self.reset_type is Trigger:
                response.success = True
            return response
        self.rng = np.random.default_rng(self.get_parameter("seed").value)
        self.x = float(self.rng.normal())
        self.k, self.total = 0, 0.0
        if self.awaiting:
            self.stale = True  # start once the abandoned step's command is in (a Float64 names no step)
        else:
            self.start_timer.reset()  # the first observation after the answer has gone out
        if self.reset_type is Trigger:
            response.success, response.message = True, "started"
        return response

    def publish_clock(self):
        msg = Clock()
        ns = round(self.k * TOY_DT * 1e9)
        msg.clock.sec, msg.clock.nanosec = ns // 10 ** 9, ns % 10 ** 9
        self.clock_pub.publish(msg)

    def start(self):
        self.start_timer.cancel()
        if self.closed:
            return
        self.publish_clock()
        self.observe()

    def observe(self):
        self.awaiting = True
        self.obs_pub.publish(Float64(data=self.x))

    def on_cmd(self, msg):
        if self.closed:
            return  # a queued message can still be handed over after the node is gone
        self.awaiting = False
        if self.stale:
            self.stale = False
            self.start()
            return
        if self.k is None:
            return
        self.x = self.x + msg.data + 0.1 * float(self.rng.normal())
        r = -(self.x * self.x) if self.k != self.nan_at else math.nan
        self.total += r
        self.k += 1
        self.reward_pub.publish(Float64(data=r))
        self.publish_clock()
        if self.k == self.steps:
            self.k = None
            self.return_pub.publish(Float64(data=self.total))
            self.done_pub.publish(Bool(data=True))
        else:
            self.observe()


class ToyController(Node):
    """u = -gain x + more[1]: ``gain`` a double in [0, 2] (rclpy refuses others), ``more`` a double array."""

    def __init__(self, namespace, context):
        super().__init__("toy_ctl", namespace=namespace, context=context)
        self.declare_parameter("gain", 0.0, ParameterDescriptor(
            floating_point_range=[FloatingPointRange(from_value=0.0, to_value=2.0, step=0.0)]))
        self.declare_parameter("more", [0.5, 0.0, -0.5])
        self.declare_parameter("steps", 3)
        self.pub = self.create_publisher(Float64, "cmd", 10)
        self.create_subscription(Float64, "obs", self.on_obs, 10)
        self.closed = False

    def on_obs(self, msg):
        if self.closed:
            return  # a queued message can still be handed over after the node is gone
        gain, offset = self.get_parameter("gain").value, self.get_parameter("more").value[1]
        self.pub.publish(Float64(data=-(gain * msg.data) + offset))


TOY_TASK = {"external.target_node": "toy_ctl", "external.parameters": ["gain", "more[1]"],
            "external.lower": [0.0, -0.5], "external.upper": [2.5, 0.5], "external.reset_service": "reset",
            "external.seed_parameter": "toy_sim:seed", "external.return_topic": "episode_return",
            "external.done_topic": "done"}


class Toy:
    """Toy copies in namespaces of their own, and an evaluator over them (in the session's context)."""

    def __init__(self, ros, copies=1, task=None, sim=None, use_sim_time=False, episode_timeout=5.0):
        self.ros = ros
        self.root = unique_namespace()
        self.namespaces = [f"{self.root}/c{i}" for i in range(copies)]
        self.nodes = []
        for i, ns in enumerate(self.namespaces):
            options = (sim or {}) if i == 0 else {}  # the first copy's simulator gets the options
            self.nodes += [ToySimulator(ns, ros.context, **options), ToyController(ns, ros.context)]
        self.client = Node("toy_optimizer", namespace=self.root, context=ros.context)
        self.client.closed = True
        self.nodes.append(self.client)
        for n in self.nodes:
            ros.executor.add_node(n)
        self.task = ExternalTask.from_values({**TOY_TASK, **(task or {})})
        self.warnings = []
        self.rollouts = ExternalRollouts(self.client, ros.executor, self.task, self.namespaces,
                                         use_sim_time=use_sim_time, episode_timeout=episode_timeout,
                                         first_timeout=30.0)
        self.rollouts.failures = lambda kind, text: self.warnings.append((kind, text))

    def simulator(self, i=0):
        return self.nodes[2 * i]

    def controller(self, i=0):
        return self.nodes[2 * i + 1]

    def close(self):
        for c in self.rollouts.copies:
            c.close()
        for n in self.nodes:
            n.closed = True
        for n in self.nodes:
            self.ros.drop(n)


@pytest.fixture
def toys(ros, monkeypatch):
    """``make(**options)`` -> a ready :class:`Toy`; every toy made is closed after the test."""
    monkeypatch.setattr(external_evaluator, "DISCOVERY_SETTLE", 0.2)  # one process: discovery is quick
    made = []

    def make(ready=True, **options):
        toy = Toy(ros, **options)
        made.append(toy)
        if ready:
            toy.rollouts.wait_ready(30.0)
        return toy

    yield make
    for toy in made:
        toy.close()


def parameter_values(toy, node, names):
    client = toy.client.create_client(GetParameters, f"{node.get_fully_qualified_name()}/get_parameters")
    try:
        return [v for v in call_service(toy.ros, client, GetParameters.Request(names=names)).values]
    finally:
        toy.client.destroy_client(client)


PARAMS = np.array([[0.5, 0.1], [1.5, -0.2], [2.4, 0.0], [1.0, 0.3]])  # row 2: gain above the toy's 2.0


# -- in this process: the ways an episode starts, is scored and ends -------------------------------------------

def test_returns_are_the_simulators_bit_for_bit_and_refused_values_score_failed(toys):
    toy = toys(copies=2)
    episodes = np.arange(8).reshape(4, 2)
    totals, _ = toy.rollouts(PARAMS, episodes, 77)
    for p in range(4):
        for m in range(2):
            want = FAILED_RETURN if p == 2 else toy_return(*PARAMS[p], episode_seed(77, episodes[p, m]))
            assert totals[p, m] == want, (p, m)
    assert [k for k, _ in toy.warnings] == ["refused", "refused"]  # once per episode of the refused row
    assert "refused gain = 2.4, more[1] = 0.0" in toy.warnings[0][1] and "out of range" in toy.warnings[0][1]
    # Refused atomically: each target holds the values it last accepted; the array's other entries kept.
    for i in range(2):
        gain, more = parameter_values(toy, toy.controller(i), ["gain", "more"])
        assert gain.double_value in (0.5, 1.5, 1.0) and list(more.double_array_value)[::2] == [0.5, -0.5]
    assert len(toy.rollouts.copies) == 2


def test_summed_rewards_with_an_empty_reset(toys):
    toy = toys(task={"external.return_topic": "", "external.reward_topic": "reward",
                     "external.reset_type": "std_srvs/srv/Empty"}, sim={"reset_type": Empty})
    totals, steps = toy.rollouts(PARAMS[[0, 1, 3]], np.array([[3], [4], [5]]), 5)
    for row, p in enumerate([0, 1, 3]):
        assert totals[row, 0] == toy_return(*PARAMS[p], episode_seed(5, 3 + row))
    assert np.all(steps == TOY_STEPS)


def test_an_episode_of_a_duration_in_simulated_time(toys):
    # 0.5 s of /clock time is 5 toy steps: the rewards of the 5 steps before the clock reads 0.5 s count.
    toy = toys(task={"external.return_topic": "", "external.reward_topic": "reward", "external.done_topic": "",
                     "external.episode_duration": 5 * TOY_DT}, use_sim_time=True)
    totals, steps = toy.rollouts(PARAMS[[0, 3]], np.array([[1], [2]]), 9)
    assert np.all(steps == 5)
    for row, p in enumerate([0, 3]):
        want = 0.0
        for r in toy_rewards(*PARAMS[p], episode_seed(9, 1 + row))[:5]:
            want += r
        assert totals[row, 0] == want


def test_an_episode_of_a_duration_in_wall_time(toys):
    # Wall time decides how many steps count, not the seed: what counted is a prefix of the episode.
    toy = toys(task={"external.return_topic": "", "external.reward_topic": "reward", "external.done_topic": "",
                     "external.episode_duration": 0.3}, sim={"steps": 10 ** 6})
    totals, steps = toy.rollouts(PARAMS[[0]], np.array([[4]]), 3)
    n = int(steps[0, 0])
    assert n >= 1
    want = 0.0
    for r in toy_rewards(*PARAMS[0], episode_seed(3, 4), steps=n):
        want += r
    assert totals[0, 0] == want


def test_a_non_finite_reward_scores_the_episode_as_failed(toys):
    toy = toys(task={"external.return_topic": "", "external.reward_topic": "reward"}, sim={"nan_at": 3})
    totals, _ = toy.rollouts(PARAMS[[0]], np.array([[0]]), 1)
    assert totals[0, 0] == FAILED_RETURN
    (kind, text), = toy.warnings
    assert kind == "nonfinite" and "published a reward nan on" in text and "/toy_sim" in text


def test_a_silent_copy_is_dropped_and_its_episode_runs_on_another(toys):
    # The first copy answers 2 resets, then no more: its third episode runs again on the second copy.
    # The timeout also bounds every answer of the healthy copy: ample for a loaded machine.
    toy = toys(copies=2, sim={"answer_resets": 2}, episode_timeout=3.0)
    episodes = np.arange(6).reshape(6, 1)
    params = PARAMS[[0, 1, 3, 0, 1, 3]]
    totals, _ = toy.rollouts(params, episodes, 21)
    for p in range(6):
        assert totals[p, 0] == toy_return(*params[p], episode_seed(21, p))
    (copy, why), = toy.rollouts.dropped
    assert copy.name == toy.namespaces[0] and "never ended within 3.0 s of the reset's answer" in why
    # With no copy left, the evaluator gives up with one line naming each copy and why.
    toy.simulator(1).closed = True
    toy.ros.drop(toy.simulator(1))
    toy.nodes.remove(toy.simulator(1))
    with pytest.raises(ExternalEvaluationError, match="no copy of the system is left: .*/c0: .*; .*/c1: "):
        toy.rollouts(params[:1], episodes[:1], 21)


@pytest.mark.parametrize("task, says", [
    ({"external.target_node": "nobody"}, r"no copy of the system can run episodes: .*/c0: not there within 1.0 s: "
                                         r"missing the target node .*/c0/nobody \(no service "
                                         r".*/c0/nobody/set_parameters_atomically\)"),
    ({"external.parameters": ["gain", "gian"], "external.lower": [0.0, 0.0], "external.upper": [1.0, 1.0]},
     r"the target node .*/c0/toy_ctl has no parameter 'gian'"),
    ({"external.parameters": ["steps"], "external.lower": [0.0], "external.upper": [1.0]},
     r"toy_ctl's parameter 'steps' is not a double"),
    ({"external.parameters": ["more[3]"], "external.lower": [0.0], "external.upper": [1.0]},
     r"more\[3\] is beyond .*toy_ctl's parameter 'more', which has 3 entries"),
    ({"external.parameters": ["gain[0]"], "external.lower": [0.0], "external.upper": [1.0]},
     r"toy_ctl's parameter 'gain' is not a double array"),
    ({"external.seed_parameter": "toy_sim:sed"}, r"the seed parameter's node .*/c0/toy_sim has no parameter 'sed'"),
])
def test_what_the_graph_lacks_is_one_line(toys, task, says):
    # A missing node is only known once the wait is over (1 s); what a present node lacks is said as soon as
    # it is found, so that wait may be long (a loaded machine discovers slowly).
    toy = toys(ready=False, task=task)
    with pytest.raises(ExternalEvaluationError, match=says) as exc:
        toy.rollouts.wait_ready(1.0 if "nobody" in str(task) else 60.0)
    assert "\n" not in str(exc.value)


IMPOSTOR = """
import sys, rclpy
from std_msgs.msg import String
from std_srvs.srv import Empty
rclpy.init()
node = rclpy.create_node("impostor", namespace=sys.argv[1])
node.create_publisher(String, "reward", 10)
node.create_service(Empty, "reset_empty", lambda request, response: response)
try:
    rclpy.spin(node)
except (KeyboardInterrupt, rclpy.executors.ExternalShutdownException):
    pass
"""


def test_a_topic_or_service_of_another_type_is_named(ros, monkeypatch):
    # In another process: one participant cannot hold two types on one name.
    monkeypatch.setattr(external_evaluator, "DISCOVERY_SETTLE", 0.0)
    ns = unique_namespace()
    proc = subprocess.Popen([sys.executable, "-c", IMPOSTOR, ns], env=os.environ.copy(), start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, preexec_fn=die_with_parent())
    client = Node("toy_optimizer", namespace=ns, context=ros.context)
    ros.executor.add_node(client)
    try:
        for task, says in (
                ({"external.return_topic": "", "external.reward_topic": "reward"},
                 rf"{ns}/reward is published as std_msgs/msg/String by {ns}/impostor; the external evaluator "
                 rf"reads std_msgs/msg/Float64 there"),
                ({"external.reset_service": "reset_empty"},
                 rf"{ns}/reset_empty is a std_srvs/srv/Empty service; external.reset_type is std_srvs/srv/Trigger")):
            rollouts = ExternalRollouts(client, ros.executor, ExternalTask.from_values({**TOY_TASK, **task}), [ns])
            try:
                with pytest.raises(ExternalEvaluationError, match=says):
                    rollouts.wait_ready(60.0)  # a hang guard: it says so once discovery shows the impostor
            finally:
                for c in rollouts.copies:
                    c.close()
    finally:
        ros.drop(client)
        stop(proc, sig=signal.SIGKILL)


def test_a_search_through_the_toy_is_the_offline_search(toys):
    toy = toys(copies=2)
    problem = ExternalProblem(toy.task.names, toy.task.lower, toy.task.upper, toy.task.target_node)
    problem.runner = toy.rollouts

    def offline(params, episodes, key):
        totals = np.zeros(episodes.shape)
        for (p, m), e in np.ndenumerate(episodes):
            totals[p, m] = FAILED_RETURN if params[p, 0] > 2.0 else toy_return(*params[p], episode_seed(key, e))
        return totals, np.zeros(episodes.shape, dtype=np.int64)

    reference = ExternalProblem(toy.task.names, toy.task.lower, toy.task.upper, toy.task.target_node)
    reference.runner = offline
    runs = [MonteCarloSwarmPolicySearch(pr, seed=6, trajectories=1, retest_trajectories=2, size=4, ahead=1)
            for pr in (problem, reference)]
    for search in runs:
        search.run(3)
        search.final_selection()
    assert _same_but_seconds(runs[0].state(), runs[1].state())
    assert runs[0].selection.as_dict() == runs[1].selection.as_dict()


def _same_but_seconds(a, b):
    strip = [{k: v for k, v in r.items() if k != "seconds"} for r in a["history"]]
    return strip == [{k: v for k, v in r.items() if k != "seconds"} for r in b["history"]] and \
        {k: v for k, v in a.items() if k != "history"} == {k: v for k, v in b.items() if k != "history"}


# -- as processes: the optimizer tunes examples/pid_tuning ------------------------------------------------------

sys.path.insert(0, EXAMPLE)
from pid_tuning.controller_node import PARAMETERS as PID_PARAMETERS  # noqa: E402  (the example's own ranges)
from pid_tuning.episode import DEFAULT_GAINS, run_episode  # noqa: E402

STEPS = 100  # episode_steps of the example's simulator in these tests (its default is 150)
EVALUATION_SEEDS = range(10 ** 6, 10 ** 6 + 6)  # fresh episodes for the tuned gains (training seeds are hashes)
GAINS = ("kp", "ki", "kd")
GAIN_RANGES = (np.array([PID_PARAMETERS[g][1] for g in GAINS]), np.array([PID_PARAMETERS[g][2] for g in GAINS]))


def pid_node(module, namespace, log_dir, *ros_args):
    """Start one of the example's nodes (``simulator_node``, ``controller_node``) as its own process, as a user
    would, from the example's folder on PYTHONPATH (it is not installed in the test environment)."""
    return start_example_module(EXAMPLE, f"pid_tuning.{module}", log_dir, "--ros-args", "-r", f"__ns:={namespace}",
                                *ros_args)


def pid_copy(namespace, log_dir):
    """The example's simulator and controller in ``namespace``."""
    return [pid_node("simulator_node", namespace, log_dir, "-p", f"episode_steps:={STEPS}"),
            pid_node("controller_node", namespace, log_dir)]


def task_file(path, **values):
    """A params file for the optimizer's external evaluator on the example (relative names: in the optimizer's
    namespace, or in each copy's), with ``values`` on top."""
    external = {"target_node": "pid_controller", "parameters": list(GAINS), "lower": [0.0, 0.0, 0.0],
                "upper": [3.0, 20.0, 0.02], "reset_service": "reset", "seed_parameter": "motor_simulator:seed",
                "return_topic": "episode_return", "done_topic": "done"}
    external.update(values.pop("external", {}))
    path.write_text(yaml.safe_dump({"/**/optimizer": {"ros__parameters": {
        "evaluator": "external", "external": external, "trajectories": 1, "retest_trajectories": 4,
        "swarm": {"size": 9}, "log_every": 1, **values}}}))
    return str(path)


def offline_search(seed, iterations, upper, retest=4):
    """The search the optimizer runs, with every episode run offline by the example's ``run_episode``: gains
    outside the controller's ranges are refused there, so they score FAILED_RETURN here."""
    problem = ExternalProblem(GAINS, [0.0, 0.0, 0.0], upper, target="pid_controller")

    def runner(params, episodes, key):
        totals = np.zeros(episodes.shape)
        for (p, m), e in np.ndenumerate(episodes):
            inside = np.all((params[p] >= GAIN_RANGES[0]) & (params[p] <= GAIN_RANGES[1]))
            totals[p, m] = run_episode(*params[p], episode_seed(key, e), steps=STEPS)[0] if inside else FAILED_RETURN
        return totals, np.zeros(episodes.shape, dtype=np.int64)

    problem.runner = runner
    search = MonteCarloSwarmPolicySearch(problem, seed=seed, trajectories=1, retest_trajectories=retest, size=9,
                                         ahead=1)
    search.run(iterations)
    return search


def mean_cost(gains):
    """Minus the mean return of the gains on the evaluation episodes (lower is better)."""
    return -float(np.mean([run_episode(*gains, s, steps=STEPS)[0] for s in EVALUATION_SEEDS]))


def scipy_best_cost():
    """The lowest mean cost Nelder-Mead finds on the same episodes, from two starts (the hand-set defaults and
    the middle of a wide box), the gains clipped to the controller's ranges."""
    from scipy.optimize import minimize

    cost = lambda g: mean_cost(np.clip(g, *GAIN_RANGES))  # noqa: E731
    return min(minimize(cost, x0, method="Nelder-Mead", options={"xatol": 1e-3, "fatol": 0.5}).fun
               for x0 in (DEFAULT_GAINS, (1.0, 10.0, 0.01)))


def wait_for_iteration(ros, namespace, proc, iteration, timeout=300.0):
    """Wait until the optimizer in ``namespace`` has published the progress of ``iteration`` (True), or ``proc``
    has exited (False); the timeout bounds a hang."""
    probe = Probe(ros, namespace, {topics.PROGRESS: Float64MultiArray}, qos=PROGRESS_QOS)
    try:
        probe.wait(lambda: any(m.data[0] >= iteration for m in probe.messages[topics.PROGRESS])
                   or proc.poll() is not None, timeout)
        return any(m.data[0] >= iteration for m in probe.messages[topics.PROGRESS])
    finally:
        probe.close()


def wait_exit(proc, timeout=300.0):
    try:
        return proc.wait(timeout=timeout)  # a hang guard only
    except subprocess.TimeoutExpired:
        return None


def test_the_optimizer_tunes_the_pid_example_as_the_offline_search_does(ros, tmp_path):
    ns, logs = unique_namespace(), str(tmp_path)
    state = tmp_path / "run.json"
    system = pid_copy(ns, logs)
    opt = start_node("optimizer", ns, "--params-file", task_file(tmp_path / "task.yaml", seed=0, iterations=10,
                                                                  checkpoint_path=str(state)), log_dir=logs)
    try:
        status = wait_exit(opt)
        out, err = output(opt)
        assert status == 0, err
        # The history, the swarm and every counter are the offline search's, bit for bit.
        search = offline_search(0, 10, [3.0, 20.0, 0.02])
        assert_checkpoint_matches(state, search)
        best = search.final_selection().position
        assert "final best: mean_return" in err and "final selection: particle" in err
        # The tuned gains: printed as a params-file block that sets the same doubles, and set on the controller.
        values = yaml.safe_load(out)[f"{ns}/pid_controller"]["ros__parameters"]
        assert np.array_equal(np.array([values[g] for g in GAINS]).view(np.uint64), best.view(np.uint64))
        assert f"set the best values on {ns}/pid_controller" in err
        node = Node("checker", namespace=ns, context=ros.context)
        ros.executor.add_node(node)
        try:
            client = node.create_client(GetParameters, f"{ns}/pid_controller/get_parameters")
            held = call_service(ros, client, GetParameters.Request(names=list(GAINS))).values
        finally:
            ros.drop(node)
        assert [v.double_value for v in held] == [float(b) for b in best]
    finally:
        stop(opt)
        codes = stop(*system)
    assert codes == [0, 0]
    # Good gains: on fresh episodes within 5 % of the best scipy finds, and far better than the hand-set ones.
    tuned, reference = mean_cost(best), scipy_best_cost()
    assert tuned <= 1.05 * reference, (tuned, reference)
    assert tuned <= 0.7 * mean_cost(DEFAULT_GAINS), (tuned, mean_cost(DEFAULT_GAINS))


def test_refused_gains_a_resumed_run_and_a_killed_copy_leave_the_history_unchanged(ros, tmp_path):
    # Two copies; the box reaches past the controller's ranges (kp <= 10, kd <= 0.1), so some particles are
    # refused; the run is stopped by SIGINT after iteration 1, continued from its checkpoint, and one copy's
    # simulator is killed during the continued run. The history is still the offline search's.
    root, logs = unique_namespace(), str(tmp_path)
    state = tmp_path / "run.json"
    copies = [f"{root}/p{i}" for i in range(2)]
    system = pid_copy(copies[0], logs) + pid_copy(copies[1], logs)
    upper = [12.0, 20.0, 0.2]
    task = task_file(tmp_path / "task.yaml", seed=3, iterations=4, retest_trajectories=2, episode_timeout=2.0,
                     checkpoint_path=str(state), checkpoint_every=1, external={"upper": upper})
    pairs = ["-p", f"pairs:=[{copies[0]}, {copies[1]}]"]
    first = second = None
    try:
        first = start_node("optimizer", root, "--params-file", task, *pairs, log_dir=logs)
        assert wait_for_iteration(ros, root, first, 1), output(first)[1]
        first.send_signal(signal.SIGINT)
        assert wait_exit(first) == 130, output(first)[1]
        err = output(first)[1]
        assert "interrupted at iteration" in err and "Traceback" not in err, err
        second = start_node("optimizer", root, "--params-file", task, *pairs, log_dir=logs)
        assert wait_for_iteration(ros, root, second, 2), output(second)[1]
        assert "resuming from" in output(second)[1]
        stop(system[2], sig=signal.SIGKILL)  # the second copy's simulator
        status = wait_exit(second)
        err = output(second)[1]
        assert status == 0, err
    finally:
        stop(*[p for p in (first, second) if p is not None])
        codes = stop(*system)
    search = offline_search(3, 4, upper, retest=2)
    assert_checkpoint_matches(state, search)
    assert f"dropping the copy in {copies[1]}" in err, err
    assert "refused" in output(first)[1] + err
    assert f"set the best values on {copies[0]}/pid_controller" in err
    assert codes[:2] + codes[3:] == [0, 0, 0], codes


def test_a_bad_task_or_a_missing_system_is_one_line(tmp_path):
    task = task_file(tmp_path / "task.yaml", external={"lower": [0.0, 0.0]}, startup_timeout=1.0)
    res = run_node_cmd("optimizer", "-r", f"__ns:={unique_namespace()}", "--params-file", task)
    assert res.returncode == 2, res.stderr
    assert res.stderr.strip().splitlines() == [
        f"optimizer: node {res.stderr.split('node ')[1].split(':')[0]}: external.lower has 2 entries, "
        f"external.parameters has 3"], res.stderr
    ns = unique_namespace()
    res = run_node_cmd("optimizer", "-r", f"__ns:={ns}", "--params-file", task_file(tmp_path / "ok.yaml",
                                                                                   startup_timeout=1.0))
    assert res.returncode == 1, res.stderr
    (line,) = [x for x in res.stderr.splitlines() if "ERROR" in x]
    assert f"external evaluator: no copy of the system can run episodes: {ns}: not there within 1.0 s: missing " \
           f"the target node {ns}/pid_controller" in line and "Traceback" not in res.stderr, res.stderr
