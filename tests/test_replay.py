"""The ``replay`` executable: republishes a recording over ROS at its recorded rate (with /clock and the
latched policy), renders it to PNG, and refuses missing, truncated and foreign files cleanly."""

import json
import os
import signal
import struct
import subprocess
import sys
import time
import uuid
from pathlib import Path

import numpy as np
import pytest

from mcsps_ros.core.problems import make_problem
from mcsps_ros.recording.bag import CHANNELS, DEFINITIONS, FORMAT, read_recording, record_best_policy
from mcsps_ros.recording import replay
from mcsps_ros.recording.replay import PUBLISHABLE, png_size

pytestmark = pytest.mark.ros  # starts ROS node processes or servers

SPEED = 4.0


def replay_command(*args):
    """The installed ``replay`` entry point next to this interpreter, else ``python -m``."""
    script = Path(sys.executable).parent / "replay"
    return ([str(script)] if script.exists() else [sys.executable, "-m", "mcsps_ros.recording.replay"]) + list(args)


@pytest.fixture(scope="module")
def short_recording(tmp_path_factory):
    """A pendulum recording of 3 short episodes (a random policy falls within a few seconds)."""
    problem = make_problem("pendulum")
    params = np.random.default_rng(1).uniform(-2.0, 2.0, problem.n_parameters)
    path = tmp_path_factory.mktemp("replay") / "short.mcap"
    record_best_policy(problem, params, path, key=99, episodes=3, metadata={"seed": 1})
    return path, read_recording(path)


def test_replay_republishes_states_clock_and_policy_at_the_recorded_rate(ros, short_recording):
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64, Float64MultiArray

    path, recording = short_recording
    namespace = f"/replay_{uuid.uuid4().hex[:8]}"   # remapped, so parallel runs never mix
    executor = ros.executor
    node = ros.node(f"replay_probe_{uuid.uuid4().hex[:6]}", "/")
    got = {"state": [], "clock": [], "policy": [], "reward": []}
    reliable = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
    node.create_subscription(JointState, f"{namespace}/state",
                             lambda m: got["state"].append((time.monotonic(), list(m.position) + list(m.velocity))),
                             reliable)
    node.create_subscription(Float64, f"{namespace}/reward", lambda m: got["reward"].append(m.data), reliable)
    node.create_subscription(Clock, "/clock", lambda m: got["clock"].append(m.clock.sec * 10**9 + m.clock.nanosec),
                             reliable)
    node.create_subscription(Float64MultiArray, f"{namespace}/best_policy", lambda m: got["policy"].append(m.data),
                             QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL))
    started = time.monotonic()
    child = subprocess.Popen(replay_command(str(path), "--speed", str(SPEED), "--namespace", namespace,
                                            "--wait-for-subscribers", "20"),
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        deadline = time.monotonic() + 120   # a hang guard
        while child.poll() is None and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.02)
        ran = time.monotonic() - started
        # The tail may still be in flight: spin until every recorded state is in (replay waited for the
        # acknowledgements of reliable subscribers before exiting), or give up after a generous deadline.
        expected_states = sum(len(e.states) for e in recording.episodes)
        end = time.monotonic() + 20.0
        while len(got["state"]) < expected_states and time.monotonic() < end:
            executor.spin_once(timeout_sec=0.02)
    finally:
        if child.poll() is None:
            child.kill()
        _, stderr = child.communicate(timeout=10)
        ros.drop(node)
    assert child.returncode == 0, stderr

    recorded = np.concatenate([e.states for e in recording.episodes])
    received = np.array([s for _, s in got["state"]])
    assert received.shape == recorded.shape and np.array_equal(received, recorded)
    assert np.array_equal(got["reward"], np.concatenate([e.rewards for e in recording.episodes]))
    assert len(got["policy"]) == 1 and np.array_equal(got["policy"][0], recording.policies[0])
    # /clock: published, in order, ending at the last recorded time (the first ones may precede matching).
    times = np.concatenate([e.times_ns for e in recording.episodes])
    assert got["clock"] and got["clock"] == sorted(got["clock"]) and got["clock"][-1] == times[-1]
    assert set(got["clock"]) <= set(times.tolist())
    # Paced, not dumped: replay cannot finish before the recorded span / speed has passed (a lower
    # bound no load can break; the rate itself is measured in benchmarks/realtime_rate.py --replay).
    assert ran >= (times[-1] - times[0]) / 1e9 / SPEED, ran


def png_dimensions(path):
    data = Path(path).read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    return struct.unpack(">II", data[16:24])


@pytest.mark.parametrize("benchmark, panels", [("pendulum", 5), ("acrobot", 7)])
def test_png_has_one_panel_per_quantity(tmp_path, benchmark, panels):
    problem = make_problem(benchmark)
    path = record_best_policy(problem, np.zeros(problem.n_parameters), tmp_path / "r.mcap", key=3, episodes=2)
    out = tmp_path / "r.png"
    result = subprocess.run(replay_command(str(path), "--png", str(out)), capture_output=True, text=True,
                            timeout=60)
    assert result.returncode == 0, result.stderr
    assert f"{panels} panels" in result.stdout
    assert png_dimensions(out) == png_size(panels)


def test_example_bags_render(tmp_path):
    bags = sorted((Path(__file__).resolve().parent.parent / "bags").glob("example_*.mcap"))
    assert {p.name for p in bags} == {"example_pendulum.mcap", "example_mountain_car.mcap", "example_acrobot.mcap"}
    for bag in bags:
        assert bag.stat().st_size < 1_000_000
        rec = read_recording(bag)
        assert rec.episodes and all(e.complete for e in rec.episodes) and rec.policies
        assert {"seed", "key", "configuration"} <= set(rec.metadata)


@pytest.mark.parametrize("kind", ["missing", "truncated", "foreign", "text"])
def test_bad_files_give_one_clear_error(tmp_path, short_recording, kind):
    path = tmp_path / f"{kind}.mcap"
    if kind == "truncated":
        data = short_recording[0].read_bytes()
        path.write_bytes(data[:len(data) // 2])
    elif kind == "foreign":
        from mcap_ros2.writer import Writer
        with open(path, "wb") as f:
            writer = Writer(f)
            writer.write_message("/chatter", writer.register_msgdef("std_msgs/msg/String", "string data\n"),
                                 {"data": "hi"}, log_time=1)
            writer.finish()
    elif kind == "text":
        path.write_text("hello\n")
    expected = {"missing": "no such recording", "truncated": "truncated or corrupt", "foreign": "not an mcsps_ros",
                "text": "not an MCAP file"}[kind]
    for extra in ([], ["--png", str(tmp_path / "out.png")]):
        result = subprocess.run(replay_command(str(path), *extra), capture_output=True, text=True, timeout=60)
        assert result.returncode == 2
        assert result.stderr.startswith("replay: error: ") and str(path) in result.stderr
        assert expected in result.stderr and "Traceback" not in result.stderr
        assert result.stderr.count("\n") == 1
    assert not (tmp_path / "out.png").exists()


def test_bad_speed_is_refused(short_recording):
    result = subprocess.run(replay_command(str(short_recording[0]), "--speed", "0"), capture_output=True,
                            text=True, timeout=60)
    assert result.returncode == 2 and "--speed must be a positive number" in result.stderr


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_replay_stops_cleanly_on_a_signal(signum):
    bag = Path(__file__).resolve().parent.parent / "bags" / "example_acrobot.mcap"   # 20 s of messages
    child = subprocess.Popen(replay_command(str(bag), "--wait-for-subscribers", "0"), stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True, start_new_session=True,
                             env={**os.environ, "RCUTILS_LOGGING_BUFFERED_STREAM": "0"})
    try:
        # Signal once it says it is publishing (logged just before the first message).
        seen = []
        for line in child.stderr:
            seen.append(line)
            if "replaying" in line:
                break
        assert child.poll() is None, seen
        child.send_signal(signum)
        _, stderr = child.communicate(timeout=30)
        stderr = "".join(seen) + stderr
    finally:
        if child.poll() is None:
            child.kill()
    assert child.returncode == 130 and "Traceback" not in stderr, stderr


# -- crafted files: every malformed content is one error line and exit 2, publishing or rendering ----------
JOINT_STATE, FLOAT64, STRING = "sensor_msgs/msg/JointState", "std_msgs/msg/Float64", "std_msgs/msg/String"
STEP_NS = 100_000_000


def good_metadata():
    """The ``mcsps`` metadata record of a pendulum recording, as the recorder writes it (strings)."""
    return {"format": FORMAT, "benchmark": "pendulum", "namespace": "/mcsps", "package_version": "test",
            "dt": "0.1", "state_names": '["theta", "theta_dot"]', "state_units": '["rad", "rad/s"]',
            "json_keys": '["dt", "state_names", "state_units"]'}


def event(body):
    return ("/mcsps/episode", STRING, {"data": body if isinstance(body, str) else json.dumps(body)})


def state(theta, theta_dot, topic="/mcsps/state"):
    return (topic, JOINT_STATE, {"header": {"stamp": {"sec": 0, "nanosec": 0}, "frame_id": ""}, "name": ["pole"],
                                 "position": [theta], "velocity": [theta_dot], "effort": []})


def command(value, efforts=1):
    """A format-2 command: a JointState whose effort carries the value, tagged as the state it answers."""
    return ("/mcsps/command", JOINT_STATE, {"header": {"stamp": {"sec": 0, "nanosec": 0}, "frame_id": "mcsps:1:0:0"},
                                            "name": ["pole"], "position": [], "velocity": [],
                                            "effort": [value] * efforts})


def good_messages():
    """(log_time, (topic, type, message)) of a whole one-step pendulum episode."""
    return [(0, event({"event": "start", "episode": 0, "key": 1})), (0, state(0.0, 0.0)),
            (0, command(1.0)), (0, ("/mcsps/applied", FLOAT64, {"data": 50.0})),
            (0, ("/mcsps/reward", FLOAT64, {"data": 0.0})), (STEP_NS, state(0.0, 0.5)),
            (STEP_NS, event({"event": "end", "episode": 0, "key": 1, "steps": 1, "return": 0.0}))]


def craft(path, messages, metadata, definitions=None):
    """Write an MCAP with mcap's own Writer: ``messages`` as (log_time, (topic, type, dict or raw bytes)).

    ``definitions``: schema texts by type (default: the package's); dict payloads are serialised with them.
    """
    from mcap.writer import Writer
    from mcap_ros2._dynamic import serialize_dynamic

    definitions = {**DEFINITIONS, **(definitions or {})}
    with open(path, "wb") as f:
        writer = Writer(f)
        writer.start(profile="ros2", library="test")
        schemas, channels = {}, {}
        for t_ns, (topic, type_name, payload) in messages:
            if type_name not in schemas:
                schemas[type_name] = writer.register_schema(type_name, "ros2msg", definitions[type_name].encode())
            if topic not in channels:
                channels[topic] = writer.register_channel(topic, "cdr", schemas[type_name])
            if not isinstance(payload, bytes):
                payload = serialize_dynamic(type_name, definitions[type_name])[type_name](payload)
            writer.add_message(channels[topic], log_time=t_ns, data=payload, publish_time=t_ns)
        writer.add_metadata("mcsps", metadata)
        writer.finish()
    return path


def replay_modes(tmp_path):
    """The two things replay does with a file: publish it, render it."""
    return (["--wait-for-subscribers", "0"], ["--png", str(tmp_path / "out.png")])


def run_replay(path, tmp_path):
    """(publishing, rendering) results of the ``replay`` executable on ``path``."""
    return [subprocess.run(replay_command(str(path), *extra), capture_output=True, text=True, timeout=60)
            for extra in replay_modes(tmp_path)]


def with_event(index, body):
    messages = good_messages()
    messages[index] = (messages[index][0], event(body))
    return messages


def with_metadata(**changes):
    metadata = good_metadata()
    metadata.update(changes)
    return {k: v for k, v in metadata.items() if v is not None}


MALFORMED = {
    # name: (messages, metadata, what the error line must say)
    "event not JSON": (with_event(0, '{"event": "start", "episode": 0'), None, "episode event on /mcsps/episode "
                       "at 0 ns is not JSON"),
    "event a list": (with_event(0, "[1, 2]"), None, "must be a JSON object, got [1, 2]"),
    "event without a name": (with_event(0, {"episode": 0, "key": 1}), None, "has no 'event' name"),
    "episode a string": (with_event(0, {"event": "start", "episode": "zero", "key": 1}), None,
                         "start event on /mcsps/episode at 0 ns: 'episode' must be a non-negative integer, got 'zero'"),
    "key negative": (with_event(0, {"event": "start", "episode": 0, "key": -1}), None, "'key' must be a non-negative"),
    "steps a string": (with_event(6, {"event": "end", "episode": 0, "key": 1, "steps": "1"}), None,
                       "end event on /mcsps/episode at 100000000 ns: 'steps' must be a non-negative integer"),
    "return a list": (with_event(6, {"event": "end", "episode": 0, "key": 1, "return": [0]}), None,
                      "'return' must be a number, got [0]"),
    "end of another episode": (with_event(6, {"event": "end", "episode": 4, "key": 1}), None,
                               "end event on /mcsps/episode at 100000000 ns is for episode 4"),
    "metadata value not JSON": (good_messages(), with_metadata(dt="0.1.2"), "metadata 'dt' is not JSON"),
    "json_keys not JSON": (good_messages(), with_metadata(json_keys="[dt"), "metadata 'json_keys' is not JSON"),
    "json_keys not a list": (good_messages(), with_metadata(json_keys='{"dt": 1}'), "'json_keys' must be a list"),
    "dt negative": (good_messages(), with_metadata(dt="-0.1"), "metadata 'dt' must be a positive number"),
    "benchmark unknown": (good_messages(), with_metadata(benchmark="cartpole", state_names=None, state_units=None),
                          "metadata 'benchmark' must be one of"),   # a plug-in's file carries its state names
    "namespace missing": (good_messages(), with_metadata(namespace=None), "metadata 'namespace' must be a string"),
    "state_names not strings": (good_messages(), with_metadata(state_names="[1, 2]"),
                                "metadata 'state_names' must be a list of strings"),
    "reward bytes cut short": (good_messages()[:4] + [(0, ("/mcsps/reward", FLOAT64, b"\x00\x01\x00\x00\x00"))]
                               + good_messages()[5:], None,
                               "message on /mcsps/reward at 0 ns is not a valid std_msgs/msg/Float64"),
    "state of two joints": (good_messages()[:5] + [(STEP_NS, (*state(0.0, 0.5)[:2], {
        **state(0.0, 0.5)[2], "position": [0.0, 1.0], "velocity": [0.5, 0.5]}))] + good_messages()[6:], None,
        "state on /mcsps/state at 100000000 ns has 2 positions and 2 velocities; a pendulum state has 1 of each"),
    "command of two efforts": (good_messages()[:2] + [(0, command(1.0, efforts=2))] + good_messages()[3:], None,
                               "has 2 efforts, not 1"),
    "foreign-topic bytes undecodable": (good_messages() + [(0, ("/other/chatter", STRING, b"\x00\x00"))], None,
                                        "message on /other/chatter at 0 ns is not a valid std_msgs/msg/String"),
}


def test_crafted_well_formed_file_is_accepted(tmp_path):
    """The control for the malformed cases: the same builder without a defect gives a file replay plays."""
    path = craft(tmp_path / "good.mcap", good_messages(), good_metadata())
    published, rendered = run_replay(path, tmp_path)
    assert published.returncode == 0, published.stderr
    assert rendered.returncode == 0 and "5 panels, 1 episodes" in rendered.stdout, rendered.stderr
    [episode] = read_recording(path).episodes
    assert episode.complete and episode.states.tolist() == [[0.0, 0.0], [0.0, 0.5]]
    assert (episode.commands.tolist(), episode.applied.tolist()) == ([1.0], [50.0])


@pytest.mark.parametrize("case", sorted(MALFORMED))
def test_malformed_content_gives_one_error_line_and_exit_2(tmp_path, case, capsys):
    # replay's main() in this process, publishing and rendering (the file is refused before either starts);
    # the executable itself is run on one of the cases below.
    messages, metadata, expected = MALFORMED[case]
    path = craft(tmp_path / "bad.mcap", messages, metadata or good_metadata())
    for extra in replay_modes(tmp_path):
        assert replay.main([str(path), *extra]) == 2, extra
        err = capsys.readouterr().err
        assert err.startswith(f"replay: error: {path}: ") and expected in err, err
        assert "Traceback" not in err and err.count("\n") == 1, err
    assert not (tmp_path / "out.png").exists()


def test_the_executable_says_the_same_line_of_malformed_content(tmp_path):
    messages, metadata, expected = MALFORMED["reward bytes cut short"]
    path = craft(tmp_path / "bad.mcap", messages, metadata or good_metadata())
    for result in run_replay(path, tmp_path):
        assert result.returncode == 2, (result.args, result.stderr)
        assert result.stderr.startswith(f"replay: error: {path}: "), result.stderr
        assert expected in result.stderr and "Traceback" not in result.stderr, result.stderr
        assert result.stderr.count("\n") == 1, result.stderr
    assert not (tmp_path / "out.png").exists()


PROBE_PACKAGE = "mcsps_zen_probe"


def test_schema_never_chooses_a_module_to_import(tmp_path):
    """A channel typed ``<pkg>/msg/Zen``, with ``<pkg>`` importable by replay: importing it would leave a file."""
    marker = tmp_path / "imported"
    package = tmp_path / "site" / PROBE_PACKAGE
    (package / "msg").mkdir(parents=True)
    (package / "__init__.py").write_text(f"open({str(marker)!r}, 'w').write('package')\n")
    (package / "msg" / "__init__.py").write_text(f"open({str(marker)!r}, 'w').write('msg')\nclass Zen: pass\n")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path / "site"), os.environ.get("PYTHONPATH", "")])}
    # The probe works: the replay interpreter, with this environment, would run it on import.
    subprocess.run([sys.executable, "-c", f"import {PROBE_PACKAGE}.msg"], env=env, check=True, timeout=60)
    assert marker.read_text() == "msg"
    marker.unlink()

    zen = f"{PROBE_PACKAGE}/msg/Zen"
    path = craft(tmp_path / "zen.mcap", good_messages() + [(0, ("/mcsps/zen", zen, {"data": "hi"}))],
                 good_metadata(), definitions={zen: "string data\n"})
    published = subprocess.run(replay_command(str(path), "--wait-for-subscribers", "0"), capture_output=True,
                               text=True, timeout=60, env=env)
    assert not marker.exists()
    assert published.returncode == 2 and published.stderr.count("\n") == 1, published.stderr
    assert published.stderr.startswith(f"replay: error: {path}: /mcsps/zen has type '{zen}', which replay does "
                                       "not publish")
    # Rendering reads only the package's own types: the Zen channel is left alone, and not imported.
    rendered = subprocess.run(replay_command(str(path), "--png", str(tmp_path / "zen.png")), capture_output=True,
                              text=True, timeout=60, env=env)
    assert rendered.returncode == 0, rendered.stderr
    assert not marker.exists()


def test_publishable_types_are_exactly_the_recorded_ones():
    assert set(PUBLISHABLE) == set(DEFINITIONS) == {type_name for type_name, _ in CHANNELS.values()}


def test_a_topic_ros_refuses_is_one_error_line_when_publishing(tmp_path):
    path = craft(tmp_path / "name.mcap", good_messages() + [(0, ("/mcsps/not a name!", STRING, {"data": "x"}))],
                 good_metadata())
    published, rendered = run_replay(path, tmp_path)
    assert published.returncode == 2 and "Traceback" not in published.stderr, published.stderr
    assert published.stderr.startswith(f"replay: error: {path}: cannot publish on topic '/mcsps/not a name!'")
    assert published.stderr.count("\n") == 1, published.stderr
    assert rendered.returncode == 0, rendered.stderr   # rendering reads only the recording's own topics


def test_the_plot_shows_the_acrobots_angles_as_published_without_lines_across_the_wraps(tmp_path):
    # Hanging at rest th1 sits exactly on the dynamics' wrap (3 pi/2 == -pi/2): the smallest swing makes the
    # state jump by 2 pi. The plot shows every recorded value (the convention of docs/benchmarks.md, as
    # report's Fig. 3c), with the line broken (NaN) at each wrap instead of drawn across the panel.
    import matplotlib.pyplot as plt

    from mcsps_ros.core.problems import make_problem
    from mcsps_ros.recording.bag import read_recording, record_best_policy
    from mcsps_ros.recording.replay import draw

    problem = make_problem("acrobot")
    path = tmp_path / "swing.mcap"
    record_best_policy(problem, np.full(problem.n_parameters, 0.3), path, key=1, episodes=1)
    recording = read_recording(path)
    th1 = recording.episodes[0].states[:, 0]
    wraps = int(np.sum(np.abs(np.diff(th1)) > np.pi))
    assert wraps > 0  # the recorded state does wrap
    fig, _ = draw(recording)
    plotted = fig.axes[0].lines[0].get_ydata()
    goal = [p for p in fig.axes[0].patches if p.get_label() == "goal box"]
    plt.close(fig)
    assert np.sum(np.isnan(plotted)) == wraps
    np.testing.assert_array_equal(plotted[np.isfinite(plotted)], th1)
    finite_steps = np.diff(plotted)[np.isfinite(np.diff(plotted))]
    assert np.max(np.abs(finite_steps)) < 1.0  # one 0.01 s step never turns the arm by a radian
    assert len(goal) == 1


# -- listeners started before and during the wait get every message ----------------------------------------
# A subscriber as ``ros2 topic echo TOPIC TYPE`` makes one: with "sensor_data" its default profile when no
# publisher exists yet (best effort, volatile, keep last 5), with "reliable" the profile of the echo command
# docs/launch.md gives for a whole stream (--qos-reliability reliable --qos-history keep_all). It prints one
# JSON line per state.
ECHO_LIKE = r"""
import json, signal, sys
import rclpy
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from rclpy.signals import SignalHandlerOptions
from sensor_msgs.msg import JointState

rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
node = rclpy.create_node("echo_like")
stop = []
signal.signal(signal.SIGINT, lambda *_: stop.append(1))
node.create_subscription(JointState, sys.argv[1], lambda m: print(json.dumps(list(m.position) + list(m.velocity)),
                                                                   flush=True),
                         qos_profile_sensor_data if sys.argv[2] == "sensor_data" else
                         QoSProfile(depth=1, history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE))
print("subscribed", file=sys.stderr, flush=True)
while not stop:
    rclpy.spin_once(node, timeout_sec=0.05)
node.destroy_node()
rclpy.try_shutdown()
"""


def wait_for_line(stream, text, seen, proc):
    """Read ``stream`` until a line containing ``text`` (EOF first: the process ended, fail with its output)."""
    for line in stream:
        seen.append(line)
        if text in line:
            return
    raise AssertionError(f"{proc.args} ended before printing {text!r}: {''.join(seen)}")


def test_subscribers_started_before_and_while_replay_waits_get_every_state(tmp_path, short_recording):
    """``--subscribers 2``: one subscriber with echo's default QoS up before replay starts, one with the
    whole-stream echo QoS started only once replay says it is waiting (discovered seconds late, as a slow start
    or a lost discovery announcement makes it); replay publishes nothing until both have matched, so both get
    every recorded state, in order, bit for bit. (A best-effort subscriber that appears during the wait can
    still lose a message sent before its own side of the match completes: no retransmission, which is why
    the docs give the reliable echo for a whole stream.)"""
    path, recording = short_recording
    namespace = f"/replay_{uuid.uuid4().hex[:8]}"
    script = tmp_path / "echo_like.py"
    script.write_text(ECHO_LIKE)
    env = {**os.environ, "RCUTILS_LOGGING_BUFFERED_STREAM": "0"}
    expected = [list(row) for e in recording.episodes for row in e.states]
    echoes, replay, seen = [], None, []
    outputs = [tmp_path / f"echo{i}.jsonl" for i in range(2)]

    def start_echo(i):
        qos = ("sensor_data", "reliable")[i]
        proc = subprocess.Popen([sys.executable, str(script), f"{namespace}/state", qos], stdout=open(outputs[i], "w"),
                                stderr=subprocess.PIPE, text=True, env=env, start_new_session=True)
        echoes.append(proc)
        wait_for_line(proc.stderr, "subscribed", seen, proc)

    def received(i):
        return [json.loads(line) for line in outputs[i].read_text().splitlines()]

    try:
        start_echo(0)
        replay = subprocess.Popen(replay_command(str(path), "--speed", "2", "--namespace", namespace,
                                                 "--subscribers", "2"),
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                                  start_new_session=True)
        wait_for_line(replay.stderr, "waiting for 2 subscriber(s)", seen, replay)
        start_echo(1)
        wait_for_line(replay.stderr, "replaying", seen, replay)
        assert "to 2 state subscriber(s)" in seen[-1], seen
        _, rest = replay.communicate(timeout=120)   # a hang guard; replay exits once it has sent everything
        assert replay.returncode == 0, "".join(seen) + rest
        deadline = time.monotonic() + 60   # a hang guard: the last best-effort messages may still be in flight
        while any(len(received(i)) < len(expected) for i in range(2)) and time.monotonic() < deadline:
            time.sleep(0.05)
    finally:
        for proc in echoes + ([replay] if replay else []):
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
        for proc in echoes + ([replay] if replay else []):
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                proc.kill()
    for i in range(2):
        assert received(i) == expected, (i, len(received(i)), len(expected))


def test_bad_waiting_options_are_refused(short_recording):
    path, _ = short_recording
    for option, value, text in (("--subscribers", "-1", "--subscribers must be >= 0"),
                                ("--wait-for-subscribers", "nan", "--wait-for-subscribers must be a number")):
        result = subprocess.run(replay_command(str(path), option, value), capture_output=True, text=True,
                                timeout=60)
        assert result.returncode == 2 and text in result.stderr, result.stderr
