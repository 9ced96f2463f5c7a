"""The simulator/controller loop as separate processes: lockstep equals the batch engine; realtime keeps dt."""

import json
import signal
import time

import numpy as np
import pytest
from rosgraph_msgs.msg import Clock
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, Float64MultiArray, String, UInt64MultiArray

from mcsps_ros import topics
from mcsps_ros.core.problems import make_problem
from mcsps_ros.core.search import MonteCarloSwarmPolicySearch
from mcsps_ros.nodes import inbound
from mcsps_ros.nodes.common import LATCHED_QOS
from mcsps_ros.nodes.controller import ControllerNode
from mcsps_ros.nodes.ros_evaluator import RosEvaluationError, RosRollouts
from mcsps_ros.nodes.simulator import SimulatorNode
from ros_helpers import (STREAM_QOS, Probe, assert_bits_equal, output, spin_until, start_node, stop,
                         unique_namespace)

pytestmark = pytest.mark.ros  # starts ROS node processes or servers

TIMEOUT = 30.0
KEY = 0x5EED_1234_ABCD  # any 63-bit rollout key


def assert_same_episodes(got, want):
    """Recorded rollouts through ROS equal the batch engine's bit for bit: lengths, returns and every per-step
    array (the simulator and controller nodes run the kernels' own scalar functions, one step per message)."""
    np.testing.assert_array_equal(got.steps, want.steps)
    for name in ("totals", "states", "commands", "applied", "rewards"):
        assert_bits_equal(getattr(got, name), getattr(want, name), name)


def policy(problem):
    """A policy with varied episodes: a short batch search on the noisy problems, random for the acrobot."""
    if problem.noisy:
        search = MonteCarloSwarmPolicySearch(problem, seed=0, retest_trajectories=20)
        # Middling policies: the pendulum falls after 30 to 300 steps, the car parks after 80 to 750.
        search.run(30 if problem.name == "pendulum" else 5)
        return search.best()[0]
    return np.random.default_rng(1).uniform(*problem.bounds, problem.n_parameters) * 0.05


@pytest.mark.parametrize("benchmark", ["pendulum", "mountain_car", "acrobot"])
def test_seeded_episodes_through_ros_equal_the_batch_engine(ros, tmp_path, benchmark):
    ns = unique_namespace()
    problem = make_problem(benchmark)
    params = policy(problem)
    bench = ["-p", f"benchmark:={benchmark}"]
    procs = [start_node("simulator", ns, "-p", "mode:=lockstep", *bench, log_dir=str(tmp_path)),
             start_node("controller", ns, *bench, log_dir=str(tmp_path))]
    probe = Probe(ros, ns, {topics.CLOCK: Clock})
    try:
        rollouts = RosRollouts(problem, probe.node, ros.executor, episode_timeout=10.0, record=True)
        rollouts.wait_ready(TIMEOUT)
        if problem.noisy:
            # The shortest, a middle and the longest of 40 seeded episodes (by the batch engine).
            steps = problem.rollout(params[None, :], np.arange(40)[None, :], KEY).steps[0]
            order = np.argsort(steps, kind="stable")
            episodes = order[[0, 20, 39]][None, :]
        else:
            episodes = np.array([[0]])
        via_ros = rollouts.rollout(params[None, :], episodes, KEY, record=True)
        batch = problem.rollout(params[None, :], episodes, KEY, record=True)
        assert_same_episodes(via_ros, batch)
        assert_bits_equal(problem.trajectory_fitness(via_ros), problem.trajectory_fitness(batch), "fitness")
        assert via_ros.steps.min() > 5, via_ros.steps  # long enough episodes to mean something
        if problem.noisy:
            assert len(set(via_ros.steps.ravel())) > 1  # different seeds, different episodes
        # Lockstep drives /clock: one dt per step, never backwards.
        assert probe.wait(lambda: len(probe.messages[topics.CLOCK]) > 0, TIMEOUT)
        ns_times = [m.clock.sec * 10 ** 9 + m.clock.nanosec for m in probe.messages[topics.CLOCK]]
        dt_ns = round(problem.plant.dt * 1e9)
        assert all(b > a for a, b in zip(ns_times, ns_times[1:]))
        assert all(t % dt_ns == 0 for t in ns_times)
    finally:
        probe.close()
        codes = stop(*procs)
    assert codes == [0, 0], [output(p) for p in procs]


def test_realtime_mode_publishes_one_state_per_tick(ros, tmp_path):
    # The acrobot never terminates, so every tick is one state. The rate itself is load-dependent and
    # measured in benchmarks/realtime_rate.py; here only what no load can change.
    ns = unique_namespace()
    problem = make_problem("acrobot")
    sim = start_node("simulator", ns, "-p", "benchmark:=acrobot", "-p", "mode:=realtime", log_dir=str(tmp_path))
    probe = Probe(ros, ns, {topics.STATE: JointState})
    try:
        n = 200
        assert probe.wait(lambda: len(probe.messages[topics.STATE]) >= 20, TIMEOUT), output(sim)
        first = len(probe.messages[topics.STATE])
        assert probe.wait(lambda: len(probe.messages[topics.STATE]) > first + n, TIMEOUT)
        msgs = probe.messages[topics.STATE][first:first + n + 1]
    finally:
        probe.close()
        code, = stop(sim)
    # Consecutive steps of one episode, one state per tick, each stamped later than the one before.
    tags = [topics.parse_state_tag(m.header.frame_id) for m in msgs]
    assert [t[2] for t in tags] == list(range(tags[0][2], tags[0][2] + n + 1))
    stamps = [m.header.stamp.sec * 10 ** 9 + m.header.stamp.nanosec for m in msgs]
    assert all(b > a for a, b in zip(stamps, stamps[1:]))
    # With no controller the plant holds the last command (none yet: zero torque), as a real one would.
    start = problem.plant.initial_state()
    state = start
    for step in range(tags[0][2]):
        state = problem.plant.step(state, 0.0, 0, 0, step)[0]
    got = topics.joints_to_state(msgs[0].position, msgs[0].velocity)
    assert_bits_equal(got, state, "state")
    assert code == 0


def test_a_realtime_pair_of_two_benchmarks_says_so(tmp_path):
    # The car simulator's states name the joint `car`, the pendulum controller's commands `pole`: each
    # node refuses the other's messages and says why, instead of driving the wrong plant silently.
    ns = unique_namespace()
    sim = start_node("simulator", ns, "-p", "benchmark:=mountain_car", "-p", "speed:=10.0", log_dir=str(tmp_path))
    ctl = start_node("controller", ns, "-p", "benchmark:=pendulum", log_dir=str(tmp_path))
    says = "a state of joints ['car'] is not for this node's benchmark (joints ['pole'])"
    try:
        deadline = time.monotonic() + TIMEOUT
        while says not in output(ctl)[1]:
            assert time.monotonic() < deadline and ctl.poll() is None, output(ctl)
            time.sleep(0.1)  # polling a log file: the wait ends on the event, the deadline only bounds it
    finally:
        codes = stop(sim, ctl)
    assert codes == [0, 0]


def test_simulator_records_what_it_publishes_and_closes_on_sigterm(ros, tmp_path):
    from mcsps_ros.recording.bag import read_recording

    ns = unique_namespace()
    problem = make_problem("pendulum")
    params = policy(problem)
    path = tmp_path / "live.mcap"
    procs = [start_node("simulator", ns, "-p", "mode:=lockstep", "-p", f"record_path:={path}", log_dir=str(tmp_path)),
             start_node("controller", ns, log_dir=str(tmp_path))]
    probe = Probe(ros, ns, {topics.STATE: JointState, topics.EPISODE: String})
    try:
        # The optimizer's latched best policy goes into the recording too (a short one first: refused).
        best_pub = probe.node.create_publisher(Float64MultiArray, topics.BEST_POLICY, LATCHED_QOS)
        best_pub.publish(Float64MultiArray(data=[1.0, 2.0]))
        assert probe.wait(lambda: "a policy of this benchmark has 30 parameters, got 2" in output(procs[0])[1],
                          TIMEOUT), output(procs[0])
        best_pub.publish(Float64MultiArray(data=params.tolist()))
        rollouts = RosRollouts(problem, probe.node, ros.executor, episode_timeout=10.0, record=True)
        rollouts.wait_ready(TIMEOUT)
        published = rollouts.rollout(params[None, :], np.array([[4, 9]]), KEY, record=True)
        assert probe.wait(lambda: sum('"end"' in m.data for m in probe.messages[topics.EPISODE]) == 2, TIMEOUT)
    finally:
        probe.close()
        codes = stop(*procs, sig=signal.SIGTERM)
    assert codes[0] == 0, output(procs[0])
    recording = read_recording(path)
    # A start the evaluator had to repeat (a reset lost on a loaded machine) is recorded as begun, not ended.
    complete = [e for e in recording.episodes if e.complete]
    assert [(e.key, e.episode) for e in complete] == [(KEY, 4), (KEY, 9)]
    assert all((e.key, e.episode) in ((KEY, 4), (KEY, 9)) for e in recording.episodes)
    assert len(recording.episodes) - len(complete) <= rollouts.restarts  # a lost reset starts nothing
    assert len(recording.policies) == 1 and np.array_equal(recording.policies[0], params)
    # The same fields, stamps and tags as live.
    live_states = probe.messages[topics.STATE]
    recorded = [m for m in recording.messages if m.topic == f"{ns}/state"]
    assert len(recorded) == len(live_states) == sum(len(e.states) for e in recording.episodes)
    from rclpy.serialization import deserialize_message
    for live, raw in zip(live_states, recorded):
        rec = deserialize_message(raw.data, JointState)
        assert (rec.header, list(rec.name), list(rec.position), list(rec.velocity)) == (
            live.header, list(live.name), list(live.position), list(live.velocity))
    live_events = [json.loads(m.data) for m in probe.messages[topics.EPISODE]]
    assert [e.end_event for e in complete] == [e for e in live_events if e["event"] == "end"]
    step_ns = round(problem.plant.dt * 1e9)
    for before, after in zip(recording.episodes, recording.episodes[1:]):
        assert after.times_ns[0] == before.times_ns[-1] + step_ns
    for m, e in enumerate(complete):
        t = int(published.steps[0, m])
        assert e.complete and e.steps == t and e.total == published.totals[0, m]
        np.testing.assert_array_equal(e.states, published.states[0, m, :t + 1])
        np.testing.assert_array_equal(e.commands, published.commands[0, m, :t])
        np.testing.assert_array_equal(e.applied, published.applied[0, m, :t])
        np.testing.assert_array_equal(e.rewards, published.rewards[0, m, :t])


def test_malformed_bytes_on_the_loop_topics_are_ignored_with_a_warning(ros, tmp_path):
    # The pair reads state and command as raw CDR: foreign or cut-off bytes must not stop either node.
    from mcsps_ros.nodes import cdr

    ns = unique_namespace()
    problem = make_problem("pendulum")
    params = policy(problem)
    procs = [start_node("simulator", ns, "-p", "mode:=lockstep", log_dir=str(tmp_path)),
             start_node("controller", ns, log_dir=str(tmp_path))]
    probe = Probe(ros, ns, {})
    simulator, controller = procs

    def publish_until_logged(publisher, junk, proc, warning):
        # A reader drops what a writer sends before it has matched that writer: repeat until heard.
        deadline = time.monotonic() + TIMEOUT
        while warning not in " ".join(output(proc)):
            assert time.monotonic() < deadline, f"the {proc.node_name} never logged {warning!r}: {output(proc)}"
            publisher.publish(junk)
            probe.wait(lambda: False, 0.2)

    try:
        state_pub = probe.node.create_publisher(JointState, topics.STATE, STREAM_QOS)
        command_pub = probe.node.create_publisher(JointState, topics.COMMAND, STREAM_QOS)
        good_state = cdr.JointStateEncoder(["pole"]).encode(0, "mcsps:1:2:3", [0.0], [0.0])
        # (DDS pads payloads to 4 bytes: whole words keep the sizes in the warnings predictable.)
        publish_until_logged(state_pub, b"\x00\x07\x00\x00" + good_state[4:], controller,
                             "on state: JointState: not a classic CDR message (encapsulation 00070000)")
        publish_until_logged(state_pub, good_state[:28], controller, "on state: JointState: 28 bytes, truncated")
        publish_until_logged(command_pub, b"\x00\x01\x00\x00\x00\x00\xf0\x3f", simulator,  # half a stamp
                             "on command: JointState: 8 bytes, truncated")
        # Both still run, and run an episode exactly as before.
        rollouts = RosRollouts(problem, probe.node, ros.executor, episode_timeout=10.0)
        rollouts.wait_ready(TIMEOUT)
        got = rollouts.rollout(params[None, :], np.array([[3]]), KEY)
        want = problem.rollout(params[None, :], np.array([[3]]), KEY)
        assert got.steps[0, 0] == want.steps[0, 0] and got.totals[0, 0] == want.totals[0, 0]
    finally:
        probe.close()
        codes = stop(*procs)
    assert codes == [0, 0]


def test_a_pair_has_the_first_timeout_until_it_has_served_an_episode(ros):
    # The endpoints of a pair on a node nobody spins: the evaluator sees them all, and nothing ever answers
    # (as a pair whose side of discovery lags). Its first swap gets first_timeout, not episode_timeout.
    ns = unique_namespace()
    mute = Node("controller", namespace=ns, context=ros.context)
    mute.create_subscription(UInt64MultiArray, topics.RESET, lambda msg: None, STREAM_QOS)
    mute.create_publisher(JointState, topics.STATE, STREAM_QOS)
    mute.create_publisher(String, topics.EPISODE, STREAM_QOS)
    mute.create_publisher(Float64, topics.REWARD, STREAM_QOS)
    probe = Probe(ros, ns, {})
    problem = make_problem("pendulum")
    try:
        for first, waited in ((None, "0.5 s"), (2.0, "2.0 s")):
            rollouts = RosRollouts(problem, probe.node, ros.executor, episode_timeout=0.5, first_timeout=first)
            assert spin_until(ros.executor, rollouts.pairs[0].ready, TIMEOUT)
            with pytest.raises(RosEvaluationError, match=f"did not answer SetParameters within {waited}"):
                rollouts.rollout(np.zeros((1, problem.n_parameters)), np.array([[0]]), KEY)
    finally:
        probe.close()
        mute.destroy_node()


class SimulatorMissingTheFirstReset(SimulatorNode):
    """Drops its first reset, as a simulator does whose reader has not matched the evaluator's writer yet."""

    dropped = False

    def _on_reset(self, msg):
        if not self.dropped:
            self.dropped = True
            return
        super()._on_reset(msg)


class SimulatorUnheardAtFirst(SimulatorNode):
    """Runs its first episode, but its start event and first 50 rewards go nowhere (writers not matched yet)."""

    runs = 0

    def start_episode(self, key, episode, request=None):
        self.runs += 1
        super().start_episode(key, episode, request)

    def _publish_event(self, event, **fields):
        if self.runs > 1 or event != "start":
            super()._publish_event(event, **fields)

    def _advance(self, command):
        if self.runs > 1 or self.step_index >= 50:
            return super()._advance(command)
        publish, self.reward_pub.publish = self.reward_pub.publish, lambda data: None
        try:
            return super()._advance(command)
        finally:
            self.reward_pub.publish = publish


@pytest.mark.parametrize("simulator", [SimulatorMissingTheFirstReset, SimulatorUnheardAtFirst])
def test_an_episode_whose_first_step_never_comes_is_started_again(ros, simulator):
    ns = unique_namespace()
    problem = make_problem("pendulum")
    params = policy(problem)
    lockstep = [Parameter("mode", value="lockstep")]
    nodes = [simulator(namespace=ns, context=ros.context, parameter_overrides=lockstep),
             ControllerNode(namespace=ns, context=ros.context)]
    for node in nodes:
        ros.executor.add_node(node)
    probe = Probe(ros, ns, {})
    try:
        rollouts = RosRollouts(problem, probe.node, ros.executor, episode_timeout=10.0, record=True)
        rollouts.wait_ready(TIMEOUT)
        episodes = np.array([[7, 8]])
        got = rollouts.rollout(params[None, :], episodes, KEY, record=True)
        want = problem.rollout(params[None, :], episodes, KEY, record=True)
        assert rollouts.restarts == 1  # the first episode, once
        assert_same_episodes(got, want)
    finally:
        probe.close()
        for node in nodes:
            ros.drop(node)


class SimulatorStallingItsFirstRun(SimulatorNode):
    """Its first run goes unannounced (start event lost) and stalls at step 50 with that step's command held
    back; when the evaluator starts the episode again, the held command arrives late, as an abandoned run's
    in-flight command does."""

    runs = 0
    held = []

    def start_episode(self, key, episode, request=None):
        self.runs += 1
        super().start_episode(key, episode, request)
        if self.runs == 2:
            late = inbound.guarded(self.drops, topics.COMMAND, self._on_command)
            for serialized in self.held:
                late(serialized)

    def _publish_event(self, event, **fields):
        if self.runs > 1 or event != "start":
            super()._publish_event(event, **fields)

    def _on_command(self, serialized):
        if self.runs == 1 and self.step_index >= 50:
            self.held.append(serialized)
            return
        super()._on_command(serialized)


def test_a_restart_while_the_abandoned_run_is_going_gives_the_batch_episode(ros):
    ns = unique_namespace()
    problem = make_problem("pendulum")
    params = policy(problem)
    episodes = np.array([[int(np.argmax(problem.rollout(params[None, :], np.arange(40)[None, :], KEY).steps[0]))]])
    want = problem.rollout(params[None, :], episodes, KEY, record=True)
    assert want.steps[0, 0] > 60  # the stall at step 50 is inside the episode
    simulator = SimulatorStallingItsFirstRun(namespace=ns, context=ros.context,
                                             parameter_overrides=[Parameter("mode", value="lockstep")])
    nodes = [simulator, ControllerNode(namespace=ns, context=ros.context)]
    for node in nodes:
        ros.executor.add_node(node)
    probe = Probe(ros, ns, {topics.EPISODE: String})
    try:
        rollouts = RosRollouts(problem, probe.node, ros.executor, episode_timeout=10.0, record=True)
        rollouts.wait_ready(TIMEOUT)
        got = rollouts.rollout(params[None, :], episodes, KEY, record=True)
        assert rollouts.restarts == 1 and len(simulator.held) == 1
        # The late command answered step 50 of the abandoned run: refused, and counted in the end event.
        assert simulator.drops.dropped == {topics.COMMAND: 1}
        assert probe.wait(lambda: any('"end"' in m.data for m in probe.messages[topics.EPISODE]), TIMEOUT)
        ends = [json.loads(m.data) for m in probe.messages[topics.EPISODE] if '"end"' in m.data]
        assert [e["commands_dropped"] for e in ends] == [1]
        assert_same_episodes(got, want)
    finally:
        probe.close()
        for node in nodes:
            ros.drop(node)


def test_lockstep_pairs_side_by_side_keep_their_own_simulated_time(ros, tmp_path):
    # /clock is global by convention; each pair remaps it into its namespace, as msg_docs/simulator.md says.
    pairs = {}
    for benchmark in ("acrobot", "pendulum"):
        ns = unique_namespace()
        remap = ["-p", f"benchmark:={benchmark}", "-r", f"/clock:={ns}/clock"]
        pairs[ns] = (make_problem(benchmark), [start_node("simulator", ns, "-p", "mode:=lockstep", *remap,
                                                          log_dir=str(tmp_path)),
                                               start_node("controller", ns, *remap, log_dir=str(tmp_path))])
    probes, loops = [], []
    try:
        for ns, (problem, _) in pairs.items():
            probe = Probe(ros, ns, {f"{ns}/clock": Clock})
            probes.append(probe)
            loops.append((problem, probe, RosRollouts(problem, probe.node, ros.executor, episode_timeout=10.0)))
        for _, _, rollouts in loops:
            rollouts.wait_ready(TIMEOUT)
        # Interleaved episodes: both simulators advance their time while the other one does.
        for episode in range(3):
            for problem, _, rollouts in loops:
                rollouts.rollout(np.zeros((1, problem.n_parameters)), np.array([[episode]]), KEY)
        for (problem, probe, _), ns in zip(loops, pairs):
            clocks = probe.messages[f"{ns}/clock"]
            assert probe.wait(lambda: len(clocks) > 10, TIMEOUT)
            times = [m.clock.sec * 10 ** 9 + m.clock.nanosec for m in clocks]
            dt_ns = round(problem.plant.dt * 1e9)
            assert all(b > a for a, b in zip(times, times[1:])), ns  # one simulator's time, never another's
            assert all(t % dt_ns == 0 for t in times)
    finally:
        for probe in probes:
            probe.close()
        codes = stop(*(p for _, procs in pairs.values() for p in procs))
    assert codes == [0, 0, 0, 0]


def test_pairs_side_by_side_in_their_own_namespaces(ros, tmp_path):
    # Two pairs with different plants at once; each answers only in its namespace.
    pairs = {}
    for benchmark in ("pendulum", "mountain_car"):
        ns = unique_namespace()
        bench = ["-p", f"benchmark:={benchmark}"]
        pairs[benchmark] = (ns, [start_node("simulator", ns, "-p", "mode:=lockstep", *bench, log_dir=str(tmp_path)),
                                 start_node("controller", ns, *bench, log_dir=str(tmp_path))])
    probes = []
    try:
        loops = {}
        for benchmark, (ns, _) in pairs.items():
            probe = Probe(ros, ns, {})
            probes.append(probe)
            problem = make_problem(benchmark)
            loops[benchmark] = (problem, policy(problem),
                                RosRollouts(problem, probe.node, ros.executor, episode_timeout=10.0))
        for _, _, rollouts in loops.values():
            rollouts.wait_ready(TIMEOUT)
        for episode in (0, 1):
            for problem, params, rollouts in loops.values():
                got = rollouts.rollout(params[None, :], np.array([[episode]]), KEY)
                want = problem.rollout(params[None, :], np.array([[episode]]), KEY)
                assert got.steps[0, 0] == want.steps[0, 0] and got.totals[0, 0] == want.totals[0, 0]
    finally:
        for probe in probes:
            probe.close()
        codes = stop(*(p for _, procs in pairs.values() for p in procs))
    assert codes == [0, 0, 0, 0]


def test_realtime_episodes_follow_one_another(ros, tmp_path):
    # Pendulum at 5x (the rate: benchmarks/realtime_rate.py); with no controller it falls within a few
    # dozen steps and the next episode starts one tick later.
    ns = unique_namespace()
    sim = start_node("simulator", ns, "-p", "speed:=5.0", "-p", "key:=42", "-p", "first_episode:=7",
                     log_dir=str(tmp_path))
    probe = Probe(ros, ns, {topics.STATE: JointState})
    states = probe.messages[topics.STATE]
    try:
        assert probe.wait(lambda: len(states) >= 10, TIMEOUT), output(sim)
        first = len(states)
        n = 150
        assert probe.wait(lambda: len(states) > first + n, TIMEOUT)
        tags = [topics.parse_state_tag(m.header.frame_id) for m in states[first:first + n + 1]]
    finally:
        probe.close()
        code, = stop(sim)
    assert code == 0
    episodes = sorted({t[1] for t in tags})
    assert len(episodes) >= 3 and all(t[0] == 42 for t in tags) and episodes[0] >= 7
    assert episodes == list(range(episodes[0], episodes[-1] + 1))
    for a, b in zip(tags, tags[1:]):
        if a[3]:   # after a final state, the next episode's start
            assert (b[1], b[2]) == (a[1] + 1, 0)
        else:
            assert (b[1], b[2]) == (a[1], a[2] + 1)


def test_lockstep_clock_drives_nodes_on_sim_time(ros, tmp_path):
    from rclpy.parameter import Parameter

    ns = unique_namespace()
    problem = make_problem("acrobot")
    bench = ["-p", "benchmark:=acrobot"]
    procs = [start_node("simulator", ns, "-p", "mode:=lockstep", *bench, log_dir=str(tmp_path)),
             start_node("controller", ns, *bench, log_dir=str(tmp_path))]
    node = ros.node("sim_time_user", ns, parameter_overrides=[Parameter("use_sim_time", value=True)])
    probe = Probe(ros, ns, {topics.CLOCK: Clock})
    try:
        rollouts = RosRollouts(problem, probe.node, ros.executor, episode_timeout=10.0)
        rollouts.wait_ready(TIMEOUT)
        assert node.get_clock().now().nanoseconds == 0  # no /clock yet: sim time stands at 0
        rollouts.rollout(np.zeros((1, problem.n_parameters)), np.array([[0]]), 0)
        clocks = probe.messages[topics.CLOCK]

        def last_tick():
            return clocks[-1].clock.sec * 10 ** 9 + clocks[-1].clock.nanosec if clocks else 0

        # The episode's 2000 steps of 0.01 s end at 20 s of simulated time, or later when RosRollouts started
        # it again (a loaded machine can take longer than episode_timeout): the simulator's time runs on
        # across episodes. rclpy's TimeSource takes /clock best effort, depth 1, so the node may miss the very
        # last ticks (the reliable probe gets them all): it follows to the episode's last half second.
        assert probe.wait(lambda: last_tick() >= 20 * 10 ** 9
                          and node.get_clock().now().nanoseconds >= last_tick() - 5 * 10 ** 8, TIMEOUT)
    finally:
        probe.close()
        ros.drop(node)
        stop(*procs)
