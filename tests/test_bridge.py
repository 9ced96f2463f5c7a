"""The Foxglove bridge as a process, seen through a real WebSocket client, and its layout file.

The client speaks the Foxglove WebSocket protocol (JSON control messages,
binary message frames: opcode 0x01, subscription id, log time, payload) and
decodes each payload with rclpy, so what it sees is what the Foxglove app
would decode; a probe subscriber in the test gets the same topics straight
from the nodes, and the two must agree message for message.
"""

import contextlib
import json
import os
import queue
import re
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import pytest
from rclpy.serialization import deserialize_message
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, Float64MultiArray, String, UInt64MultiArray

from mcsps_ros import topics
from mcsps_ros.nodes.bridge import FORWARDED, INSTALL_HINT
from mcsps_ros.nodes.common import CLOCK_QOS, PROGRESS_QOS, STREAM_QOS, UPDATE_QOS
from mcsps_ros.recording.bag import CHANNELS, DEFINITIONS
from ros_helpers import Probe, output, start_example_module, start_node, stop, unique_namespace

pytestmark = pytest.mark.ros  # starts ROS node processes or servers

websockets_sync = pytest.importorskip("websockets.sync.client")
pytest.importorskip("foxglove")

ROOT = Path(__file__).resolve().parents[1]
LAYOUT = ROOT / "share" / "foxglove" / "mcsps_layout.json"
# The Foxglove app offers both; the foxglove-sdk server (0.30) accepts only the first, older servers the second.
SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]
MESSAGE_DATA = 0x01
STEP_TOPICS = {topics.STATE: JointState, topics.COMMAND: JointState, topics.APPLIED: Float64,
               topics.REWARD: Float64, topics.EPISODE: String}


def start_bridge(namespace, log_dir, *ros_args):
    """The bridge on a free port (``--port 0``) as its own process; returns (process, port).

    The port comes from the one line the bridge prints once it serves, read
    by a thread so the wait has a deadline.
    """
    cmd = [sys.executable, "-m", "mcsps_ros.nodes.bridge", "--port", "0",
           "--ros-args", "-r", f"__ns:={namespace}", *ros_args]
    err = open(os.path.join(log_dir, "bridge.err"), "w")
    proc = subprocess.Popen(cmd, env=os.environ.copy(), stdout=subprocess.PIPE, stderr=err, text=True,
                            start_new_session=True)
    lines = queue.Queue()
    threading.Thread(target=lambda: [lines.put(line) for line in proc.stdout], daemon=True).start()
    try:
        line = lines.get(timeout=60.0)
    except queue.Empty:
        stop(proc)
        pytest.fail(f"the bridge printed nothing in 60 s: {Path(log_dir, 'bridge.err').read_text()}")
    found = re.search(r"on ws://127\.0\.0\.1:(\d+)$", line.strip())
    assert found, line
    return proc, int(found.group(1))


class FoxgloveClient:
    """A Foxglove WebSocket client: records advertised channels and the payloads of subscribed ones.

    A reader thread fills ``channels`` (topic -> advertised channel) and
    ``payloads`` (topic -> message payloads in arrival order); ``closed`` is set
    when the server ends the connection.
    """

    def __init__(self, port, timeout=30.0):
        self._connection = contextlib.ExitStack()  # connect() as a context manager: websockets 12 .. 17+
        self.ws = self._connection.enter_context(websockets_sync.connect(
            f"ws://127.0.0.1:{port}", subprotocols=SUBPROTOCOLS, open_timeout=timeout, max_size=None))
        self.server_info = None
        self.channels = {}
        self.payloads = {}
        self.log_times = {}
        self._topic_of_subscription = {}
        self.closed = threading.Event()
        self.thread = threading.Thread(target=self._read, daemon=True)
        self.thread.start()

    def _read(self):
        try:
            for frame in self.ws:
                if isinstance(frame, str):
                    message = json.loads(frame)
                    if message["op"] == "serverInfo":
                        self.server_info = message
                    elif message["op"] == "advertise":
                        for channel in message["channels"]:
                            self.channels[channel["topic"]] = channel
                elif frame[0] == MESSAGE_DATA:
                    subscription, log_time = struct.unpack_from("<IQ", frame, 1)
                    topic = self._topic_of_subscription[subscription]
                    self.log_times[topic].append(log_time)
                    self.payloads[topic].append(frame[13:])
        except Exception:
            pass  # the connection closed (the bridge stopped): the waits see it through ``closed``
        finally:
            self.closed.set()

    def subscribe(self, topic_names):
        """Subscribe to the advertised channels of ``topic_names`` (subscription ids 1, 2, ...)."""
        subscriptions = []
        for topic in topic_names:
            subscription = len(self._topic_of_subscription) + 1
            self.payloads[topic] = []
            self.log_times[topic] = []
            self._topic_of_subscription[subscription] = topic
            subscriptions.append({"id": subscription, "channelId": self.channels[topic]["id"]})
        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subscriptions}))

    def decoded(self, topic, msg_class):
        """The payloads received on ``topic`` so far, deserialised as ``msg_class``."""
        return [deserialize_message(bytes(p), msg_class) for p in list(self.payloads.get(topic, []))]

    def close(self):
        self._connection.close()
        self.thread.join(timeout=10.0)


class RawProbe:
    """A node in the test process that keeps the CDR bytes of some topics, straight from the nodes.

    Raw subscriptions, decoded only when compared: a probe that deserialises in every callback falls
    behind a lockstep pair on a loaded machine by more than the stream depth and loses messages.
    ``topics`` maps a topic name to (message class, QoS); ``payloads`` maps it to the bytes received.
    """

    def __init__(self, env, namespace, topics):
        self.env = env
        self.node = env.node(f"raw_probe_{uuid.uuid4().hex[:6]}", namespace)
        self.payloads = {name: [] for name in topics}
        self.subscriptions = {name: self.node.create_subscription(msg_class, name, self.payloads[name].append, qos,
                                                                  raw=True)
                              for name, (msg_class, qos) in topics.items()}

    def take_waiting(self):
        """Take what waits in the subscriptions, as ``rclpy.wait_for_message`` takes (the thread and queue of
        the executor's callbacks, so the order holds). With the callbacks alone, a loaded run ended with
        1144 of a topic's 3088 messages here while the bridge had them all (2 of about 38 loaded runs;
        where the rest went is not known); with this, none of 16 loaded runs fell short."""
        for name, sub in self.subscriptions.items():
            while (taken := sub.handle.take_message(sub.msg_type, sub.raw)) is not None:
                self.payloads[name].append(taken[0])

    def decoded(self, name, msg_class):
        return [deserialize_message(bytes(p), msg_class) for p in self.payloads[name]]

    def wait(self, done, timeout, every=0.05):
        """Spin until ``done()`` or ``timeout`` s; ``done`` is checked every ``every`` s, not per message."""
        deadline = time.monotonic() + timeout
        check = 0.0
        while True:
            now = time.monotonic()
            if now >= check:
                self.take_waiting()
                if done():
                    return True
                check = now + every
            if now >= deadline:
                return False
            self.env.executor.spin_once(timeout_sec=min(every, deadline - now))

    def close(self):
        self.env.drop(self.node)


@contextlib.contextmanager
def pair_and_bridge(tmp_path, benchmark):
    """A lockstep simulator, a controller and the bridge in a fresh namespace (``/clock`` moved into it).

    Yields (namespace, bridge process, port); stops the processes afterwards (the pair must exit 0).
    """
    ns = unique_namespace()
    clock = ("-r", f"/clock:={ns}/clock")
    logs = str(tmp_path)
    bench = ("-p", f"benchmark:={benchmark}")
    pair = [start_node("simulator", ns, "-p", "mode:=lockstep", *bench, *clock, log_dir=logs),
            start_node("controller", ns, *bench, log_dir=logs)]
    bridge = None
    try:
        bridge, port = start_bridge(ns, logs, *clock)
        yield ns, bridge, port
    finally:
        stop(*([bridge] if bridge is not None else []))
        codes = stop(*pair)
        assert codes == [0, 0], [output(p) for p in pair]


def expected_channels(ns):
    """Topic -> type name of every channel the bridge must advertise for namespace ``ns`` (clock moved in)."""
    return {(f"{ns}/clock" if name == topics.CLOCK else f"{ns}/{name}"): type_name
            for name, (_, type_name, _) in FORWARDED.items()}


def check_advertised(client, ns):
    assert set(client.channels) == set(expected_channels(ns))
    for topic, type_name in expected_channels(ns).items():
        channel = client.channels[topic]
        assert channel["encoding"] == "cdr", channel
        assert channel["schemaEncoding"] == "ros2msg", channel
        assert channel["schemaName"] == type_name, channel
        assert channel["schema"] == DEFINITIONS[type_name], channel


def episode_events(messages, key, episodes):
    """The JSON events of ``episodes`` of rollout ``key`` among ``episode`` messages (std_msgs/String)."""
    events = [json.loads(m.data) for m in messages]
    return [e for e in events if e.get("key") == key and e.get("episode") in episodes]


def test_bridge_advertises_every_topic_and_forwards_the_loop_unchanged(ros, tmp_path):
    # The mountain car with the default (all-zero) policy runs every episode to the 1500-step cap: two
    # measured episodes are about 15,000 messages through the bridge, in a few seconds.
    with pair_and_bridge(tmp_path, "mountain_car") as (ns, bridge, port):
        check_loop_through_the_bridge(ros, tmp_path, ns, bridge, port)


def check_loop_through_the_bridge(ros, tmp_path, ns, bridge, port):
    step_topics = {f"{ns}/{name}": (msg_class, STREAM_QOS) for name, msg_class in STEP_TOPICS.items()}
    clock = f"{ns}/clock"
    probe = RawProbe(ros, ns, {**step_topics, clock: (Clock, CLOCK_QOS)})
    reset = probe.node.create_publisher(UInt64MultiArray, topics.RESET, STREAM_QOS)
    client = FoxgloveClient(port)
    state, command, episode_topic = (f"{ns}/{name}" for name in (topics.STATE, topics.COMMAND, topics.EPISODE))
    try:
        assert probe.wait(lambda: len(client.channels) == len(FORWARDED) or client.closed.is_set(), 30.0), \
            client.channels
        assert client.ws.subprotocol in SUBPROTOCOLS
        assert client.server_info is not None
        check_advertised(client, ns)
        client.subscribe(list(client.channels))
        assert probe.wait(lambda: reset.get_subscription_count() >= 1, 30.0), "the simulator never subscribed"

        def ended(payloads, key, episode):
            events = episode_events([deserialize_message(bytes(p), String) for p in payloads], key, {episode})
            return any(e["event"] == "end" for e in events)

        # Warm-up until the bridge and the probe have each received something on every topic: their
        # subscriptions are matched with the simulator's and the controller's publishers from then on. A start
        # can stall at step 0 while the controller is still discovering the simulator: reset again. The
        # measured episode's reset abandons the warm-up episode wherever it is.
        key = 7
        warm_up = 1000
        for attempt in range(8):
            reset.publish(UInt64MultiArray(data=[key, warm_up + attempt]))
            done = probe.wait(lambda: all(client.payloads[topic] and probe.payloads[topic]
                                          for topic in [*step_topics, clock]), 15.0)
            if done:
                break
        assert done, {topic: (len(client.payloads[topic]), len(probe.payloads[topic])) for topic in step_topics}

        # The measured episodes, one after another, each reset once its predecessor has ended.
        measured = [0, 1]
        for episode in measured:
            reset.publish(UInt64MultiArray(data=[key, episode]))
            assert probe.wait(lambda: ended(probe.payloads[episode_topic], key, episode), 60.0), episode
        ends = [e for e in episode_events(probe.decoded(episode_topic, String), key, set(measured))
                if e["event"] == "end"]
        steps = sum(e["steps"] for e in ends)
        assert len(ends) == len(measured) and steps == 1500 * len(measured), ends
        # The tail of each topic is the measured episodes' (nothing follows them): two events per episode, its
        # initial state and one state per step, one command, force and reward per step.
        counts = {topic: steps for topic in step_topics}
        counts[state] = steps + len(measured)
        counts[episode_topic] = 2 * len(measured)
        state_tags = [(key, e["episode"], t) for e in ends for t in range(e["steps"] + 1)]
        command_tags = [(key, e["episode"], t) for e in ends for t in range(e["steps"])]  # no answer to a final

        def tags(payloads, n):
            return [topics.parse_state_tag(m.header.frame_id)[:3]
                    for m in (deserialize_message(bytes(p), JointState) for p in payloads[-n:])]

        def complete(payloads):
            # Topics travel independently: the end event can overtake the last states and commands. The whole
            # sequence is decoded only once the last one is there.
            return (tags(payloads[state], 1) == state_tags[-1:] and tags(payloads[command], 1) == command_tags[-1:]
                    and tags(payloads[state], len(state_tags)) == state_tags
                    and tags(payloads[command], len(command_tags)) == command_tags)

        def suffix(a, b):
            """One list of payloads ends with the whole other one (the later subscriber's)."""
            n = min(len(a), len(b))
            return n > 0 and a[len(a) - n:] == b[len(b) - n:]

        def bytes_through_the_bridge():
            # Every payload since the later of the two matched is the same bytes, in the same order, and both
            # hold the measured episodes; for the untagged topics (force, reward) the tails are compared.
            return (complete(probe.payloads) and complete(client.payloads)
                    and all(suffix(client.payloads[topic], probe.payloads[topic])
                            and min(len(client.payloads[topic]), len(probe.payloads[topic])) >= n
                            for topic, n in counts.items())
                    # /clock keeps only the latest value (depth 1): each side may skip others; the last agrees.
                    and client.payloads[clock][-1:] == probe.payloads[clock][-1:])

        assert probe.wait(bytes_through_the_bridge, 60.0, every=0.2), {
            topic: (len(client.payloads[topic]), len(probe.payloads[topic])) for topic in counts}
        probe_states = probe.decoded(state, JointState)[-counts[state]:]
        # What a Foxglove client decodes from the frames is what the nodes published, in the same order.
        for topic, n in counts.items():
            msg_class = step_topics[topic][0]
            assert client.decoded(topic, msg_class)[-n:] == probe.decoded(topic, msg_class)[-n:], topic
        assert client.decoded(state, JointState)[-counts[state]:] == probe_states
        assert (episode_events(client.decoded(episode_topic, String), key, set(measured))
                == episode_events(probe.decoded(episode_topic, String), key, set(measured)))
        # /clock keeps only the latest value (depth 1): what passes is increasing simulated time.
        times = [c.clock.sec * 10 ** 9 + c.clock.nanosec for c in client.decoded(clock, Clock)]
        assert times == sorted(times) and len(set(times)) == len(times)
        log_times = client.log_times[state]
        assert log_times == sorted(log_times)  # stamped when forwarded: the order Foxglove plots them in
    finally:
        probe.close()
    codes = stop(bridge, sig=signal.SIGINT)
    assert client.closed.wait(10.0), "the connection stayed open after the bridge stopped"
    client.close()
    err = Path(tmp_path, "bridge.err").read_text()
    assert codes == [0], err
    assert "Traceback" not in err, err


# A ros-evaluator training of the pendulum pair that outlasts discovery: M = 5 episodes per estimate keep it
# going for seconds once it has found the pair.
ROS_TRAINING = ("-p", "evaluator:=ros", "-p", "swarm.size:=4", "-p", "trajectories:=5", "-p", "retest_trajectories:=5")


def test_training_progress_reaches_the_client_and_stays_latched(ros, tmp_path):
    with pair_and_bridge(tmp_path, "pendulum") as (ns, bridge, port):
        best = check_training_through_the_bridge(ros, tmp_path, ns, bridge, port, ROS_TRAINING, swarm_size=4)
    assert best.layout.dim[0].label == topics.POLICY_PARAMETER and len(best.data) == 30


def test_an_external_tuning_reaches_the_client_with_the_tuned_names(ros, tmp_path):
    """The optimizer tuning examples/pid_tuning's gains (``evaluator:=external``): the same topics reach a
    Foxglove client through the bridge as for a training of the package's own policies, and the best holds
    the three gains under their names."""
    ns, logs = unique_namespace(), str(tmp_path)
    pair = [start_example_module(ROOT / "examples" / "pid_tuning", f"pid_tuning.{module}", logs, "--ros-args", "-r",
                                 f"__ns:={ns}") for module in ("simulator_node", "controller_node")]
    task = Path(tmp_path, "task.yaml")   # the example's task with names relative to the optimizer's namespace
    task.write_text("/**/optimizer:\n  ros__parameters:\n    evaluator: external\n    external:\n"
                    "      target_node: pid_controller\n      parameters: [kp, ki, kd]\n"
                    "      lower: [0.0, 0.0, 0.0]\n      upper: [2.5, 20.0, 0.01]\n      reset_service: reset\n"
                    "      seed_parameter: 'motor_simulator:seed'\n      return_topic: episode_return\n"
                    "      done_topic: done\n    swarm:\n      size: 9\n    trajectories: 1\n"
                    "    retest_trajectories: 2\n    display_controller: ''\n")   # the protocol's 500 re-tests: minutes
    bridge = None
    try:
        bridge, port = start_bridge(ns, logs)
        best = check_training_through_the_bridge(ros, tmp_path, ns, bridge, port, ("--params-file", str(task)),
                                                 swarm_size=9)
    finally:
        stop(*([bridge] if bridge is not None else []))
        codes = stop(*pair)
    assert codes == [0, 0], [output(p) for p in pair]
    assert best.layout.dim[0].label == "kp,ki,kd" and len(best.data) == 3
    assert all(lo <= v <= hi for v, lo, hi in zip(best.data, (0.0, 0.0, 0.0), (2.5, 20.0, 0.01))), best.data


def check_training_through_the_bridge(ros, tmp_path, ns, bridge, port, optimizer_args, swarm_size):
    """Start an optimizer in ``ns`` with ``optimizer_args`` (a run that outlasts discovery), stop it after
    iteration 3 and check that its progress, swarm fitnesses (``swarm_size`` each) and best reached a client of
    the bridge as they reached a probe, and reach a client that connects after the run (latched). Returns
    the last best policy message; stops the bridge (status 0, no traceback)."""
    probe = Probe(ros, ns, {topics.PROGRESS: Float64MultiArray, topics.BEST_POLICY: Float64MultiArray},
                  qos=PROGRESS_QOS)
    fitness_probe = Probe(ros, ns, {topics.SWARM_FITNESS: Float64MultiArray}, qos=UPDATE_QOS)
    client = FoxgloveClient(port)
    training = [f"{ns}/{name}" for name in (topics.PROGRESS, topics.SWARM_FITNESS, topics.BEST_POLICY)]
    try:
        assert probe.wait(lambda: len(client.channels) == len(FORWARDED), 30.0), client.channels
        client.subscribe(training)
        # The server takes a subscription in its own time: the run starts once the bridge has logged all three.
        bridge_err = Path(tmp_path, "bridge.err")

        def all_subscribed():
            text = bridge_err.read_text()  # once per check, not once per topic
            return all(f"a client subscribed to {t}" in text for t in training)

        assert probe.wait(all_subscribed, 30.0), bridge_err.read_text()
        # Latched data goes with its publisher's process, and a batch run of this size can end before the
        # bridge has matched the optimizer: the runs here wait for their simulators (discovery) and run on.
        # The run outlasts discovery on a loaded machine too: it is stopped once iteration 3 has reached both the
        # probe and, through the bridge, the client (a loaded bridge can match the optimizer later than the probe;
        # a loaded run once ended with the client holding iteration 3 only).
        opt = start_node("optimizer", ns, *optimizer_args, "-p", "iterations:=100000", "-p", "bag_path:=none",
                         log_dir=str(tmp_path))
        progress = probe.messages[topics.PROGRESS]

        def bridged(name):
            return client.decoded(f"{ns}/{name}", Float64MultiArray)

        # swarm_fitness is volatile: a subscriber matched after a message never gets it, and under load the
        # bridge matched the optimizer's fitness publisher only after iteration 3 (a busy-loop run of the
        # suite), so the run also goes on until a fitness message has reached the probe and the client.
        assert probe.wait(lambda: (progress and progress[-1].data[0] >= 3
                                   and any(m.data[0] >= 3 for m in bridged(topics.PROGRESS))
                                   and fitness_probe.messages[topics.SWARM_FITNESS]
                                   and bridged(topics.SWARM_FITNESS))
                          or opt.poll() is not None, 300.0), output(opt)
        assert stop(opt) == [130], output(opt)
        # The last iteration's progress may still be queued in the probe's subscription when the process ends.

        def progress_agrees():
            # Both read the same publisher; the one message sent as the optimizer stopped may reach one only.
            seen = {m.data[0]: m for m in progress}
            through = bridged(topics.PROGRESS)
            iterations = [m.data[0] for m in through]
            return (iterations[:4] == [0.0, 1.0, 2.0, 3.0] and iterations == sorted(set(iterations))
                    and all(seen[i] == m for i, m in zip(iterations, through) if i in seen)
                    and len(set(seen) - set(iterations)) <= 1)

        assert probe.wait(progress_agrees, 30.0), (bridged(topics.PROGRESS), progress)
        assert probe.wait(lambda: bridged(topics.BEST_POLICY)[-1:] == probe.messages[topics.BEST_POLICY][-1:]
                          and probe.messages[topics.BEST_POLICY], 30.0)
        fitness = fitness_probe.messages[topics.SWARM_FITNESS]

        def fitness_agrees():
            # Volatile: whichever subscriber matched the optimizer first saw more; the ends agree.
            through = bridged(topics.SWARM_FITNESS)
            common = min(len(fitness), len(through))
            return common >= 1 and through[-common:] == fitness[-common:]

        assert fitness_probe.wait(fitness_agrees, 30.0), (bridged(topics.SWARM_FITNESS), fitness)
        assert all(len(m.data) == swarm_size for m in bridged(topics.SWARM_FITNESS))

        # A client that connects after the run still gets the last progress and best policy: the optimizer
        # has gone, the bridge replays what it kept.
        late = FoxgloveClient(port)
        assert probe.wait(lambda: len(late.channels) == len(FORWARDED), 30.0)
        late.subscribe([f"{ns}/{topics.PROGRESS}", f"{ns}/{topics.BEST_POLICY}"])
        assert probe.wait(lambda: late.payloads[f"{ns}/{topics.PROGRESS}"]
                          and late.payloads[f"{ns}/{topics.BEST_POLICY}"], 30.0)
        assert late.decoded(f"{ns}/{topics.PROGRESS}", Float64MultiArray) == bridged(topics.PROGRESS)[-1:]
        assert late.decoded(f"{ns}/{topics.BEST_POLICY}", Float64MultiArray) == probe.messages[topics.BEST_POLICY][-1:]
        late.close()
    finally:
        probe.close()
        fitness_probe.close()
    codes = stop(bridge, sig=signal.SIGTERM)
    client.close()
    err = Path(tmp_path, "bridge.err").read_text()
    assert codes == [0], err
    assert "Traceback" not in err, err
    return bridged(topics.BEST_POLICY)[-1]


def test_bridge_without_foxglove_sdk_says_how_to_install_it(tmp_path):
    # A foxglove package that fails to import, ahead of the installed one on the path.
    fake = tmp_path / "foxglove"
    fake.mkdir()
    (fake / "__init__.py").write_text("raise ImportError('foxglove-sdk hidden by the test')\n")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(tmp_path), os.environ.get("PYTHONPATH", "")]))
    done = subprocess.run([sys.executable, "-m", "mcsps_ros.nodes.bridge"], env=env, capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 1
    assert done.stderr.strip().splitlines() == [f"bridge: foxglove-sdk is not installed: {INSTALL_HINT}"]


def test_bridge_on_a_taken_port_names_it_and_exits_2(tmp_path):
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        done = subprocess.run([sys.executable, "-m", "mcsps_ros.nodes.bridge", "--port", str(port), "--ros-args",
                               "-r", f"__ns:={unique_namespace()}"], env=os.environ.copy(), capture_output=True,
                              text=True, timeout=120)
    assert done.returncode == 2, done.stderr
    assert f"cannot serve on ws://127.0.0.1:{port}" in done.stderr
    assert "Traceback" not in done.stderr


# ---------- the layout ----------

def mosaic_leaves(node):
    if isinstance(node, str):
        return [node]
    assert set(node) <= {"first", "second", "direction", "splitPercentage"}, node
    assert node["direction"] in ("row", "column")
    return mosaic_leaves(node["first"]) + mosaic_leaves(node["second"])


def message_fields(type_name):
    """Field name -> field type of the main message of ``type_name``'s definition text."""
    main = DEFINITIONS[type_name].split("=" * 80)[0]
    return {line.split()[1]: line.split()[0] for line in main.splitlines() if line.strip()}


def sdk_keys(model):
    """The JSON keys foxglove-sdk's typed layout model ``model`` (``foxglove.layouts``) writes for its config."""
    return set(model()._to_dict())


def test_layout_panels_plot_what_the_bridge_and_the_recordings_carry():
    layouts = pytest.importorskip("foxglove.layouts")
    layout = json.loads(LAYOUT.read_text())
    # The app's exported/importable layout: panel configs by id, a mosaic tree of those ids.
    assert set(layout) == {"configById", "globalVariables", "userNodes", "playbackConfig", "layout"}
    panels = layout["configById"]
    leaves = mosaic_leaves(layout["layout"])
    assert sorted(leaves) == sorted(panels) and len(set(leaves)) == len(leaves)
    kinds = {panel_id: panel_id.split("!")[0] for panel_id in panels}
    assert set(kinds.values()) == {"Plot", "RawMessages"}

    # Config keys as foxglove-sdk's typed layout models name them (plus the exported title key).
    plot_keys = sdk_keys(layouts.PlotConfig) | {"foxglovePanelTitle"}
    series_keys = sdk_keys(layouts.PlotSeries)
    raw_keys = sdk_keys(layouts.RawMessagesConfig) | {"foxglovePanelTitle"}
    channels = {name: type_name for name, (_, type_name, _) in FORWARDED.items()}
    served = {(name if name.startswith("/") else f"{topics.DEFAULT_NAMESPACE}/{name}"): type_name
              for name, type_name in channels.items()}
    plotted = set()
    for panel_id, config in panels.items():
        if kinds[panel_id] == "RawMessages":
            assert set(config) <= raw_keys, set(config) - raw_keys
            shown = (topics.EPISODE, topics.STATE)   # the events; the latest state with its joint names
            assert config["topicPath"] in {f"{topics.DEFAULT_NAMESPACE}/{name}" for name in shown}
            continue
        assert set(config) <= plot_keys, set(config) - plot_keys
        assert config["xAxisVal"] in ("timestamp", "index", "custom")
        paths = config["paths"] + ([config["xAxisPath"]] if "xAxisPath" in config else [])
        for path in paths:
            assert set(path) <= series_keys, set(path) - series_keys
            topic, field = re.fullmatch(r"(/[\w/]+)\.(\w+)(\[\d+\]|\[:\])?", path["value"]).group(1, 2)
            assert topic in served, path
            assert field in message_fields(served[topic]), path
            plotted.add(path["value"])
    for wanted in ("state.position[0]", "state.velocity[0]", "reward.data", "progress.data[1]", "progress.data[2]",
                   "swarm_fitness.data[:]"):
        assert f"{topics.DEFAULT_NAMESPACE}/{wanted}" in plotted, wanted
    # A plug-in's JointState: one position per state variable (its own joint names), up to 8 of them plotted.
    assert {f"{topics.DEFAULT_NAMESPACE}/state.position[{k}]" for k in range(8)} <= plotted
    # The step panels read topics the MCAP recordings hold under the same names.
    for name in (topics.STATE, topics.COMMAND, topics.APPLIED, topics.REWARD, topics.EPISODE):
        assert CHANNELS[name][0] == channels[name]
