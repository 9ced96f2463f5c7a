"""Any node on the domain may publish anything well-formed: training must go on, and give the same history.

A simulator, a controller and an optimizer with the ros evaluator train as
three processes while this test publishes on every topic one of them
subscribes to: first the messages that used to stop a node (an earlier release), then
at least 1,000 random well-formed messages of each type from hypothesis,
edge values included. No node may exit or print a traceback, each must log
what it dropped, and every progress message of the run must equal the batch
evaluator's history for the same seed.
"""

import json
import math

from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, String, UInt64MultiArray

from mcsps_ros import topics
from mcsps_ros.core.problems import make_problem
from mcsps_ros.core.search import MonteCarloSwarmPolicySearch
from mcsps_ros.nodes.common import PROGRESS_QOS, STREAM_QOS
from ros_helpers import Probe, output, start_node, stop, unique_namespace

TIMEOUT = 60.0
MESSAGES = 1000  # random messages per topic
RUN = {"seed": 11, "iterations": 100000, "swarm.size": 4, "trajectories": 1, "retest_trajectories": 5,
       "log_every": 1, "evaluator": "ros", "bag_path": "none", "episode_timeout": 60.0}

TEXT = st.text(st.characters(blacklist_categories=("Cs",), blacklist_characters="\x00"), max_size=40)
FLOATS = st.floats(width=64)  # NaN, infinities, subnormals, -0.0 included
BIG = st.integers(0, 2 ** 70)
TAGS = st.one_of(TEXT, st.builds(lambda k, e, s, final: f"mcsps:{k}:{e}:{s}" + (":final" if final else ""),
                                 BIG, BIG, st.integers(0, 4000), st.booleans()))


def joint_state(sec, nanosec, frame_id, names, position, velocity, effort):
    msg = JointState(name=names, position=position, velocity=velocity, effort=effort)
    msg.header.stamp.sec, msg.header.stamp.nanosec, msg.header.frame_id = sec, nanosec, frame_id
    return msg


JOINT_STATES = st.builds(
    joint_state, st.integers(-2 ** 31, 2 ** 31 - 1), st.integers(0, 2 ** 32 - 1), TAGS,
    st.lists(TEXT, max_size=3), st.lists(FLOATS, max_size=3), st.lists(FLOATS, max_size=3),
    st.lists(st.one_of(st.sampled_from([-2.0, -1.0, 0.0, 1.0, 2.0]), FLOATS), max_size=2))
RESETS = st.builds(lambda data: UInt64MultiArray(data=data), st.lists(st.integers(0, 2 ** 64 - 1), max_size=4))
EVENT_FIELDS = st.fixed_dictionaries(
    {"event": st.sampled_from(["start", "end", "pause"]),
     "benchmark": st.sampled_from(["pendulum", "acrobot", ""]), "mode": st.sampled_from(["lockstep", "realtime"]),
     "key": st.integers(-1, 2 ** 64), "episode": st.integers(-1, 2 ** 64)},
    optional={"request": st.integers(-1, 2 ** 64), "steps": st.integers(-1, 4000), "return": FLOATS,
              "terminated": st.booleans(), "state": st.lists(FLOATS, max_size=4)})
EVENTS = st.builds(lambda text: String(data=text), st.one_of(TEXT, st.builds(json.dumps, EVENT_FIELDS)))


def earlier_breaking_cases():
    """The messages that stopped a node in an earlier release, per topic."""
    empty = JointState()
    no_positions = joint_state(0, 0, "mcsps:1:2:3", ["pole"], [], [0.0], [])
    no_velocities = joint_state(0, 0, "mcsps:1:2:3", ["pole"], [0.0], [], [])
    overflow = joint_state(0, 0, "mcsps:99999999999999999999:0:0", ["pole"], [0.0], [0.0], [])
    return {topics.STATE: [overflow, empty, no_positions, no_velocities],
            topics.COMMAND: [empty, joint_state(0, 0, "", [], [], [], [math.nan]),
                             joint_state(0, 0, "", [], [], [], [50.0])],
            topics.RESET: [UInt64MultiArray(), UInt64MultiArray(data=[2 ** 64 - 1, 0])],
            topics.EPISODE: [String(data="not json"), String(data="[]"), String(data='{"event": "end"}')]}


def test_random_well_formed_messages_never_stop_training_nor_change_its_history(ros, tmp_path):
    ns = unique_namespace()
    logs = str(tmp_path)
    procs = [start_node("simulator", ns, "-p", "mode:=lockstep", log_dir=logs),
             start_node("controller", ns, log_dir=logs),
             start_node("optimizer", ns, *[a for k, v in RUN.items() for a in ("-p", f"{k}:={v}")], log_dir=logs)]
    probe = Probe(ros, ns, {topics.PROGRESS: Float64MultiArray}, qos=PROGRESS_QOS)
    progress = probe.messages[topics.PROGRESS]
    types = {topics.STATE: JointState, topics.COMMAND: JointState, topics.RESET: UInt64MultiArray,
             topics.EPISODE: String}
    publishers = {name: probe.node.create_publisher(t, name, STREAM_QOS) for name, t in types.items()}
    sent = {name: 0 for name in types}

    def alive():
        return all(p.poll() is None for p in procs)

    def send(name, msg):
        publishers[name].publish(msg)
        sent[name] += 1

    @settings(max_examples=MESSAGES, deadline=None, database=None, derandomize=True, phases=[Phase.generate],
              suppress_health_check=list(HealthCheck))
    @given(state=JOINT_STATES, command=JOINT_STATES, reset=RESETS, event=EVENTS)
    def flood(state, command, reset, event):
        for name, msg in ((topics.STATE, state), (topics.COMMAND, command), (topics.RESET, reset),
                          (topics.EPISODE, event)):
            send(name, msg)
        probe.executor.spin_once(timeout_sec=0)
        assert alive(), [output(p) for p in procs]

    try:
        # Mid-training: the optimizer has reported, and every node reads our publishers.
        readers = {topics.STATE: 2, topics.COMMAND: 1, topics.RESET: 1, topics.EPISODE: 1}
        assert probe.wait(lambda: len(progress) >= 2 and all(publishers[n].get_subscription_count() >= c
                                                             for n, c in readers.items()) or not alive(),
                          TIMEOUT), [output(p) for p in procs]
        assert alive(), [output(p) for p in procs]
        for name, messages in earlier_breaking_cases().items():
            for msg in messages:
                send(name, msg)
        flood()
        assert min(sent.values()) >= MESSAGES, sent
        # Training goes on past the flood: wait for an iteration that started after it.
        last = int(progress[-1].data[0])
        assert probe.wait(lambda: int(progress[-1].data[0]) >= last + 2 or not alive(), TIMEOUT)
        assert alive(), [output(p) for p in procs]
    finally:
        probe.close()
        codes = stop(*reversed(procs))
    texts = {p.node_name: "".join(output(p)) for p in procs}
    for name, text in texts.items():
        assert "Traceback" not in text and "terminate called" not in text, (name, text)
    assert codes[1:] == [0, 0] and codes[0] in (0, 130), (codes, texts)
    # Each node read and refused what was not for it, and said so.
    assert "dropped" in texts["simulator"] and "on command" in texts["simulator"] and "on reset" in texts["simulator"]
    assert "dropped" in texts["controller"] and "on state" in texts["controller"]
    assert "dropped" in texts["optimizer"] and f"on {ns}/episode" in texts["optimizer"]
    # The same run with the batch evaluator: every progress message equals its history.
    search = MonteCarloSwarmPolicySearch(make_problem("pendulum"), seed=RUN["seed"], trajectories=1,
                                         retest_trajectories=RUN["retest_trajectories"], size=RUN["swarm.size"])
    history = search.run(int(progress[-1].data[0]))
    assert [int(m.data[0]) for m in progress] == list(range(len(history)))  # every iteration, in order
    for msg in progress:
        iteration, estimate, metric, used, _ = msg.data
        record = history[int(iteration)]
        assert (record.iteration, record.best_estimate, record.best_metric, record.trajectories_used) == (
            iteration, estimate, metric, used)
