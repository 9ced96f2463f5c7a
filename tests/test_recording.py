"""MCAP recordings: exact round trips through two independent readers, the format ros2 bag play needs,
clear errors for bad files, and files left whole by SIGINT / SIGTERM."""

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from mcsps_ros import __version__
from mcsps_ros import topics as topics_module
from mcsps_ros.core.problems import make_problem
from mcsps_ros.recording.bag import (DEFINITIONS, FORMAT, McapRecorder, RecordingError, read_recording,
                                 record_best_policy)

KEY = 12345


def params_for(problem, seed=0):
    return np.random.default_rng(seed).uniform(-2.0, 2.0, problem.n_parameters)


def expected_episodes(problem, params, episodes):
    """What the recording must hold: the core's recorded rollouts, valid rows only."""
    r = problem.rollout(params[None, :], np.arange(episodes)[None, :], KEY, record=True)
    out = []
    for m in range(r.states.shape[1]):
        n = int(r.steps[0, m])
        out.append((r.states[0, m, :n + 1], r.commands[0, m, :n], r.applied[0, m, :n], r.rewards[0, m, :n],
                    float(r.totals[0, m])))
    return out


@pytest.fixture(scope="module", params=["pendulum", "acrobot"])
def recorded(request, tmp_path_factory):
    """(problem, params, path, expected) for a 3-episode recording (the acrobot keeps its single trajectory)."""
    problem = make_problem(request.param)
    params = params_for(problem)
    path = tmp_path_factory.mktemp("rec") / f"{request.param}.mcap"
    record_best_policy(problem, params, path, KEY, episodes=3,
                       metadata={"seed": 7, "configuration": {"swarm": 25, "M": 1}, "note": "test"},
                       namespace="/robot1")
    return problem, params, path, expected_episodes(problem, params, 3)


def test_read_recording_returns_exactly_what_was_recorded(recorded):
    problem, params, path, expected = recorded
    rec = read_recording(path)
    assert rec.metadata == {"format": FORMAT, "benchmark": problem.name, "namespace": "/robot1",
                            "package_version": __version__, "dt": problem.plant.dt,
                            "state_names": list(problem.plant.state_names),
                            "state_units": list(problem.plant.state_units), "key": KEY, "episodes": len(expected),
                            "seed": 7, "configuration": {"swarm": 25, "M": 1}, "note": "test"}
    assert len(rec.episodes) == len(expected) == (1 if problem.name == "acrobot" else 3)
    assert len(rec.policies) == 1 and np.array_equal(rec.policies[0], params)
    step_ns = round(problem.plant.dt * 1e9)
    start = 0
    for i, (episode, (states, commands, applied, rewards, total)) in enumerate(zip(rec.episodes, expected)):
        assert (episode.episode, episode.key, episode.complete) == (i, KEY, True)
        assert np.array_equal(episode.params, params)
        assert np.array_equal(episode.states, states)
        assert np.array_equal(episode.commands, commands)
        assert np.array_equal(episode.applied, applied)
        assert np.array_equal(episode.rewards, rewards)
        assert episode.steps == len(rewards) and episode.total == total
        # Sim-time stamps: one dt per step, the next episode one dt after the last state.
        assert np.array_equal(episode.times_ns, start + step_ns * np.arange(len(states)))
        start = int(episode.times_ns[-1]) + step_ns


def test_rosbags_reads_the_same_with_the_jazzy_types(recorded):
    """Second, independent reader: rosbags' MCAP storage, decoding with its own ROS 2 Jazzy type store."""
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore

    problem, params, path, expected = recorded
    jazzy = get_typestore(Stores.ROS2_JAZZY)
    topics = {}
    with Reader(path) as reader:
        types = {c.topic: c.msgtype for c in reader.connections}
        qos = {c.topic: c.ext.offered_qos_profiles[0] for c in reader.connections}
        for connection, t_ns, raw in reader.messages():
            topics.setdefault(connection.topic, []).append((t_ns, jazzy.deserialize_cdr(raw, connection.msgtype)))
    assert types == {"/clock": "rosgraph_msgs/msg/Clock", "/robot1/state": "sensor_msgs/msg/JointState",
                     "/robot1/command": "sensor_msgs/msg/JointState", "/robot1/applied": "std_msgs/msg/Float64",
                     "/robot1/reward": "std_msgs/msg/Float64", "/robot1/episode": "std_msgs/msg/String",
                     "/robot1/best_policy": "std_msgs/msg/Float64MultiArray"}
    assert qos["/robot1/best_policy"].durability.name == "TRANSIENT_LOCAL"
    assert qos["/robot1/state"].durability.name == "VOLATILE" and qos["/robot1/state"].reliability.name == "RELIABLE"

    [(_, policy)] = topics["/robot1/best_policy"]
    assert np.array_equal(policy.data, params)
    states = np.array([np.concatenate([m.position, m.velocity]) for _, m in topics["/robot1/state"]])
    assert np.array_equal(states, np.concatenate([e[0] for e in expected]))
    commands = [m for _, m in topics["/robot1/command"]]
    assert np.array_equal([m.effort[0] for m in commands], np.concatenate([e[1] for e in expected]))
    assert all(len(m.effort) == 1 for m in commands)
    # States carry their tags and each command the tag of the state it answers, as live.
    tags = [m.header.frame_id for _, m in topics["/robot1/state"]]
    assert tags == [topics_module.state_tag(KEY, i, t, final=t == len(e[1]))
                    for i, e in enumerate(expected) for t in range(len(e[1]) + 1)]
    assert [m.header.frame_id for m in commands] == [tag for tag in tags if not tag.endswith(":final")]
    for name, column in (("applied", 2), ("reward", 3)):
        got = np.array([m.data for _, m in topics[f"/robot1/{name}"]])
        assert np.array_equal(got, np.concatenate([e[column] for e in expected])), name
    # Header stamps and /clock carry the log time (simulated ns).
    for t_ns, m in topics["/robot1/state"]:
        assert m.header.stamp.sec * 10**9 + m.header.stamp.nanosec == t_ns
        assert list(m.name) == ["pole"] if problem.name == "pendulum" else ["shoulder", "elbow"]
    assert [t for t, _ in topics["/clock"]] == [m.clock.sec * 10**9 + m.clock.nanosec for _, m in topics["/clock"]]
    events = [json.loads(m.data) for _, m in topics["/robot1/episode"]]
    assert [(e["event"], e["episode"]) for e in events] == [(k, i) for i in range(len(expected))
                                                           for k in ("start", "end")]
    assert [e["steps"] for e in events if e["event"] == "end"] == [len(e[3]) for e in expected]
    # The fields of the simulator's live events, and the live best-policy label.
    starts, ends = events[0::2], events[1::2]
    assert all(e["benchmark"] == problem.name and e["mode"] == "batch" for e in events)
    assert [e["state"] for e in starts] == [list(e[0][0]) for e in expected]
    # Terminated: the pendulum fell (its last reward is -1) before the 3000-step cap; the acrobot never ends.
    assert [e["terminated"] for e in ends] == [problem.name == "pendulum" and e[3][-1] == -1.0 for e in expected]
    assert all(e["commands_dropped"] == 0 for e in ends)
    assert policy.layout.dim[0].label == "policy_parameters"


def test_file_has_what_ros2_bag_play_needs(recorded):
    """ros2 profile, cdr, full definitions, Statistics in the summary, rosbag2-readable QoS metadata."""
    from mcap.reader import make_reader

    path = recorded[2]
    with open(path, "rb") as f:
        reader = make_reader(f)
        header, summary = reader.get_header(), reader.get_summary()
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
    assert header.profile == "ros2"
    assert summary.statistics is not None and summary.statistics.message_count > 0
    assert summary.statistics.channel_count == 7 and summary.chunk_indexes
    assert {c.message_encoding for c in summary.channels.values()} == {"cdr"}
    assert all("offered_qos_profiles" in c.metadata for c in summary.channels.values())
    schemas = {s.name: s for s in summary.schemas.values()}
    assert set(schemas) == set(DEFINITIONS)
    # One schema record per type: state and command share JointState's, applied and reward Float64's.
    assert sorted(s.name for s in summary.schemas.values()) == sorted(DEFINITIONS)
    by_topic = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
    assert by_topic["/robot1/state"] == by_topic["/robot1/command"] == "sensor_msgs/msg/JointState"
    assert by_topic["/robot1/applied"] == by_topic["/robot1/reward"] == "std_msgs/msg/Float64"
    assert {s.encoding for s in schemas.values()} == {"ros2msg"}
    joint_state = schemas["sensor_msgs/msg/JointState"].data.decode()
    assert "=" * 80 + "\nMSG: std_msgs/Header\n" in joint_state and "MSG: builtin_interfaces/Time" in joint_state
    assert metadata["rosbag2"] == {"ROS_DISTRO": "jazzy"}
    assert json.loads(metadata["mcsps"]["configuration"]) == {"swarm": 25, "M": 1}


def test_definitions_match_the_installed_jazzy_messages():
    """Our embedded definitions list the same fields as the .msg files of the ROS install / wheels."""
    from rosbags.typesys import get_types_from_msg

    share = Path(sys.prefix) / "share"
    if not (share / "std_msgs" / "msg" / "Float64.msg").exists():
        pytest.skip("no ROS message files under sys.prefix/share")
    for type_name, text in DEFINITIONS.items():
        sections = text.split("\n" + "=" * 80 + "\n")
        ours = get_types_from_msg(sections[0], type_name)
        pkg, _, name = type_name.split("/")
        theirs = get_types_from_msg((share / pkg / "msg" / f"{name}.msg").read_text(), type_name)
        assert ours[type_name][1] == theirs[type_name][1], type_name


def test_missing_truncated_and_foreign_files_are_refused(recorded, tmp_path):
    path = recorded[2]
    with pytest.raises(RecordingError, match="no such recording") as err:
        read_recording(tmp_path / "absent.mcap")
    assert "absent.mcap" in str(err.value)
    data = path.read_bytes()
    for cut in (len(data) // 2, len(data) - 1, len(data) - 30, 100):
        cut_path = tmp_path / f"cut{cut}.mcap"
        cut_path.write_bytes(data[:cut])
        with pytest.raises(RecordingError, match="truncated or corrupt") as err:
            read_recording(cut_path)
        assert str(cut_path) in str(err.value)
    flipped = bytearray(data)
    flipped[len(data) // 3] ^= 0xFF    # inside a chunk: its CRC no longer matches
    (tmp_path / "flipped.mcap").write_bytes(bytes(flipped))
    with pytest.raises(RecordingError, match="flipped.mcap"):
        read_recording(tmp_path / "flipped.mcap")
    (tmp_path / "text.mcap").write_text("not an mcap at all\n")
    with pytest.raises(RecordingError, match="not an MCAP file"):
        read_recording(tmp_path / "text.mcap")


def test_a_missing_file_names_the_temporary_a_killed_recorder_left(tmp_path):
    rec = McapRecorder(tmp_path / "killed.mcap", "pendulum")  # never closed: as if SIGKILLed while writing
    rec.write_step(0, [0.0, 0.0])
    with pytest.raises(RecordingError, match=f"killed.mcap: no such recording \\(an unfinished "
                                             f"{rec.temporary.name} exists beside it: its recorder was killed\\)"):
        read_recording(tmp_path / "killed.mcap")
    rec.abort()
    assert list(tmp_path.iterdir()) == []


def test_a_recorder_that_fails_to_start_leaves_no_temporary(tmp_path):
    with pytest.raises(TypeError, match="not JSON-serialisable"):
        McapRecorder(tmp_path / "x.mcap", "pendulum", metadata={"bad": object()})
    assert list(tmp_path.iterdir()) == []


def test_two_recorders_of_one_path_never_share_a_file(tmp_path):
    # Each writes under its own temporary; whichever closes last is the file, whole, and the other's
    # episodes are not mixed into it.
    path = tmp_path / "both.mcap"
    first, second = McapRecorder(path, "mountain_car"), McapRecorder(path, "mountain_car")
    assert first.temporary != second.temporary
    first.write_episode(0, 0.05, 0, 1, np.array([[-0.5, 0.0], [-0.49, 0.001]]), [1.0], [0.001], [-1.0])
    second.write_episode(0, 0.05, 7, 2, np.array([[-0.4, 0.0], [-0.41, -0.001], [-0.42, -0.001]]), [-1.0, -1.0],
                         [-0.001, -0.001], [-1.0, -1.0])
    first.close()
    assert [(e.episode, e.steps) for e in read_recording(path).episodes] == [(0, 1)]
    second.close()
    assert [(e.episode, e.key, e.steps) for e in read_recording(path).episodes] == [(7, 2, 2)]
    assert [p.name for p in tmp_path.iterdir()] == ["both.mcap"]


def test_foreign_mcap_is_refused(tmp_path):
    from mcap_ros2.writer import Writer

    path = tmp_path / "foreign.mcap"
    with open(path, "wb") as f:
        writer = Writer(f)
        schema = writer.register_msgdef("std_msgs/msg/String", "string data\n")
        writer.write_message("/chatter", schema, {"data": "hello"}, log_time=1)
        writer.finish()
    with pytest.raises(RecordingError, match="foreign.mcap: not an mcsps_ros recording"):
        read_recording(path)


def test_inconsistent_episode_is_refused(tmp_path):
    path = tmp_path / "bad.mcap"
    with McapRecorder(path, "pendulum") as rec:
        rec.write_episode_event(0, {"event": "start", "episode": 0, "key": 1})
        rec.write_step(0, [0.0, 0.0], 1.0, 50.0, 0.0)
        rec.write_step(1, [0.1, 0.0])
        rec.write_episode_event(1, {"event": "end", "episode": 0, "key": 1, "steps": 5, "return": 0.0})
    with pytest.raises(RecordingError, match="episode 0 is inconsistent"):
        read_recording(path)


def test_recorder_refuses_misuse(tmp_path):
    with pytest.raises(ValueError, match="unknown benchmark"):
        McapRecorder(tmp_path / "a.mcap", "cartpole")
    with pytest.raises(ValueError, match="reserved"):
        McapRecorder(tmp_path / "b.mcap", "pendulum", metadata={"benchmark": "x"})
    assert list(tmp_path.iterdir()) == []  # refused before any file, temporary or not
    rec = McapRecorder(tmp_path / "c.mcap", "pendulum")
    # Written under a temporary name of its own beside the file: .c.mcap.<random>.part
    assert [p.name for p in tmp_path.iterdir()] == [rec.temporary.name]
    assert rec.temporary.name.startswith(".c.mcap.") and rec.temporary.name.endswith(".part")
    rec.close()
    rec.close()  # idempotent
    assert [p.name for p in tmp_path.iterdir()] == ["c.mcap"]
    with pytest.raises(ValueError, match="closed"):
        rec.write_step(0, [0.0, 0.0])


CHILD = textwrap.dedent("""
    import signal
    import sys
    import numpy as np
    from mcsps_ros.recording.bag import McapRecorder, install_signal_close
    path, mode = sys.argv[1], sys.argv[2]
    if mode == "chain":   # a handler of the program's own, which must still run after the file is closed
        signal.signal(signal.SIGTERM, lambda *_: sys.exit(99))
    rng = np.random.default_rng(0)
    try:
        with McapRecorder(path, "acrobot", metadata={"seed": 1}) as rec:
            install_signal_close(rec)
            rec.write_policy(0, rng.normal(size=257))
            t, episode = 0, 0
            while True:   # writes as fast as it can, so the signal lands mid-write most of the time
                rec.write_episode_event(t, {"event": "start", "episode": episode, "key": 3})
                for step in range(500):
                    rec.write_step(t, rng.normal(size=4), 0.5, 0.5, 0.0)
                    t += 10_000_000
                    if episode == 0 and step == 50:
                        print("ready", flush=True)
                rec.write_step(t, rng.normal(size=4))
                rec.write_episode_event(t, {"event": "end", "episode": episode, "key": 3, "steps": 500})
                t += 10_000_000
                episode += 1
    except KeyboardInterrupt:
        sys.exit(130)
""")


@pytest.mark.parametrize("signum, mode, returncode", [
    (signal.SIGTERM, "default", 128 + signal.SIGTERM),   # SystemExit, so finally blocks run
    (signal.SIGINT, "default", 130),                     # KeyboardInterrupt, caught by the child
    (signal.SIGTERM, "chain", 99),                       # the program's own handler runs afterwards
])
def test_recorder_stopped_by_a_signal_leaves_a_whole_file(tmp_path, signum, mode, returncode):
    path = tmp_path / "stopped.mcap"
    # Own session: the signal reaches only the child (conftest un-ignores SIGINT for children).
    child = subprocess.Popen([sys.executable, "-c", CHILD, str(path), mode], stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        assert child.stdout.readline().strip() == "ready"
        time.sleep(0.3)
        os.kill(child.pid, signum)
        _, stderr = child.communicate(timeout=10)  # a deadlocked close would hang here
    finally:
        if child.poll() is None:
            child.kill()
    assert child.returncode == returncode, stderr
    assert [p.name for p in tmp_path.iterdir()] == ["stopped.mcap"]  # no temporary left
    rec = read_recording(path)
    assert rec.metadata["seed"] == 1 and len(rec.policies) == 1
    assert rec.episodes and rec.episodes[0].steps >= 50
    assert all(e.complete for e in rec.episodes[:-1])
    last = rec.episodes[-1]
    assert len(last.commands) == len(last.applied) == len(last.rewards) == last.steps


def test_an_interrupted_best_policy_write_leaves_no_file(tmp_path):
    """``stop`` turning true mid-write, or an exception (Ctrl-C in a script), never leaves a file behind."""
    from mcsps_ros.recording.bag import RecordingInterrupted

    problem = make_problem("mountain_car")
    params = params_for(problem)
    steps = problem.rollout(params[None, :], np.arange(4)[None, :], KEY).steps[0]
    # stop() is asked once after the rollout, then before every write: the policy, then per episode its
    # start event, one write per step, the last state and the end event.
    third_episode = 2 + sum(int(n) + 3 for n in steps[:2])
    assert steps[2] > 5  # the stop below falls inside the third episode
    for turns_true_at, episodes in ((third_episode + 5, 2), (1, 0), (2, 0)):
        calls = []
        path = tmp_path / f"best_{turns_true_at}.mcap"
        with pytest.raises(RecordingInterrupted) as info:
            record_best_policy(problem, params, path, KEY, episodes=4,
                               stop=lambda: calls.append(1) or len(calls) >= turns_true_at)
        assert info.value.episodes == episodes and info.value.left is None
        assert len(calls) == turns_true_at  # it stopped at once
        assert list(tmp_path.iterdir()) == []

    asked = iter(range(1 << 30))

    def ctrl_c_mid_write():  # as Python's default SIGINT handler would, somewhere inside the write
        if next(asked) == 40:
            raise KeyboardInterrupt
        return False
    with pytest.raises(KeyboardInterrupt):
        record_best_policy(problem, params, tmp_path / "script.mcap", KEY, episodes=4, stop=ctrl_c_mid_write)
    assert list(tmp_path.iterdir()) == []
    record_best_policy(problem, params, tmp_path / "whole.mcap", KEY, episodes=4, stop=lambda: False)
    assert [e.steps for e in read_recording(tmp_path / "whole.mcap").episodes] == list(steps)


def test_numpy_metadata_and_lz4_chunks_round_trip(tmp_path):
    path = tmp_path / "lz4.mcap"
    with McapRecorder(path, "mountain_car", metadata={"n": np.int64(4), "ids": np.arange(3), "x": np.float64(0.5)},
                      compression="lz4") as rec:
        rec.write_episode(0, 0.05, 0, 1, np.array([[-0.5, 0.0], [-0.49, 0.001]]), [1.0], [0.001], [-1.0])
    rec = read_recording(path)
    assert (rec.metadata["n"], rec.metadata["ids"], rec.metadata["x"]) == (4, [0, 1, 2], 0.5)
    [episode] = rec.episodes
    assert episode.steps == 1 and episode.total == -1.0 and np.array_equal(episode.applied, [0.001])
    assert episode.params is None    # no policy was written
    with pytest.raises(ValueError, match="unknown compression"):
        McapRecorder(tmp_path / "x.mcap", "pendulum", compression="bz2")
    assert not list(tmp_path.glob("x.mcap*"))
