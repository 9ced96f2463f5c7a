"""The ``replay`` executable: republishes a recording over ROS at its recorded rate (with /clock and the
latched policy), renders it to PNG, and refuses missing, truncated and foreign files cleanly."""

import signal
import struct
import subprocess
import sys
import time
import uuid
from pathlib import Path

import numpy as np
import pytest

from mcsps_ros.problems import make_problem
from mcsps_ros.recording import read_recording, record_best_policy
from mcsps_ros.replay import png_size

SPEED = 4.0


def replay_command(*args):
    """The installed ``replay`` entry point next to this interpreter, else ``python -m``."""
    script = Path(sys.executable).parent / "replay"
    return ([str(script)] if script.exists() else [sys.executable, "-m", "mcsps_ros.replay"]) + list(args)


@pytest.fixture(scope="module")
def short_recording(tmp_path_factory):
    """A pendulum recording of 3 short episodes (a random policy falls within a few seconds)."""
    problem = make_problem("pendulum")
    params = np.random.default_rng(1).uniform(-2.0, 2.0, problem.n_parameters)
    path = tmp_path_factory.mktemp("replay") / "short.mcap"
    record_best_policy(problem, params, path, key=99, episodes=3, metadata={"seed": 1})
    return path, read_recording(path)


def test_replay_republishes_states_clock_and_policy_at_the_recorded_rate(short_recording):
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64, Float64MultiArray

    path, recording = short_recording
    namespace = f"/replay_{uuid.uuid4().hex[:8]}"   # remapped, so parallel runs never mix
    context = rclpy.Context()
    rclpy.init(context=context)
    executor = SingleThreadedExecutor(context=context)
    node = rclpy.create_node("replay_probe", context=context)
    executor.add_node(node)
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
    child = subprocess.Popen(replay_command(str(path), "--speed", str(SPEED), "--namespace", namespace,
                                            "--wait-for-subscribers", "20"),
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        deadline = time.monotonic() + 40
        while child.poll() is None and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.02)
        end = time.monotonic() + 1.0     # the tail still in flight
        while time.monotonic() < end:
            executor.spin_once(timeout_sec=0.02)
    finally:
        if child.poll() is None:
            child.kill()
        _, stderr = child.communicate(timeout=10)
        node.destroy_node()
        rclpy.try_shutdown(context=context)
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
    # Rate: the states arrive spread over the recorded span / speed.
    span = (got["state"][-1][0] - got["state"][0][0]) * SPEED
    recorded_span = (times[-1] - times[0]) / 1e9
    assert 0.8 * recorded_span < span < 1.5 * recorded_span, (span, recorded_span)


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
                             stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        time.sleep(2.5)
        assert child.poll() is None
        child.send_signal(signum)
        _, stderr = child.communicate(timeout=10)
    finally:
        if child.poll() is None:
            child.kill()
    assert child.returncode == 130 and "Traceback" not in stderr, stderr
