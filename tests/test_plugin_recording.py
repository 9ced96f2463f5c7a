"""Recordings of a plug-in plant (the cart-pole of examples/cartpole), as the built-ins get them: the
optimizer's MCAP of its best policy, the simulator's ``record_path``, ``replay`` on the topics and ``--png``,
read from the file's metadata alone (the reader never looks the plug-in up).

The plug-in is registered in this process for the in-process tests; the optimizer's process finds it through
an entry point (a ``dist-info`` folder on its PYTHONPATH, beside the example's module). The ``replay`` process
runs without it (the test environment installs no plug-in).
"""

import os
import struct
import subprocess
import sys
import time
import uuid
from pathlib import Path

import numpy as np
import pytest

from mcsps_ros import topics
from mcsps_ros.core import plugins
from mcsps_ros.core.plugins import register_plant, unregister_plant
from mcsps_ros.core.problems import make_problem
from mcsps_ros.core.search import MonteCarloSwarmPolicySearch
from mcsps_ros.recording import replay
from mcsps_ros.recording.bag import METADATA_NAME, RecordingError, read_recording, record_best_policy
from ros_helpers import assert_best_policy_recording, assert_bits_equal

REPO = Path(__file__).resolve().parents[1]
EXAMPLE = REPO / "examples" / "cartpole"
sys.path.insert(0, str(EXAMPLE))
import mcsps_cartpole  # noqa: E402

NAMES = ["x", "x_dot", "theta", "theta_dot"]
UNITS = ["m", "m/s", "rad", "rad/s"]
KEY = 0x5EED_C0DE_77     # any 63-bit rollout key
TINY = {"seed": 3, "iterations": 3, "swarm.size": 4, "retest_trajectories": 5, "log_every": 1}


@pytest.fixture(scope="module")
def cartpole():
    register_plant(mcsps_cartpole.PLANT, replace=True)
    yield make_problem("cartpole")
    unregister_plant("cartpole")


@pytest.fixture(scope="module")
def search(cartpole):
    """The optimizer's run of :data:`TINY` in-process (batch evaluator): its history, swarm and final choice."""
    search = MonteCarloSwarmPolicySearch(cartpole, seed=TINY["seed"], trajectories=1,
                                         retest_trajectories=TINY["retest_trajectories"], size=TINY["swarm.size"])
    search.run(TINY["iterations"])
    search.final_selection()
    return search


@pytest.fixture(scope="module")
def recorded(cartpole, search, tmp_path_factory):
    """A best-policy recording of the cart-pole written in-process: (path, params)."""
    params = search.selection.position
    path = tmp_path_factory.mktemp("plugin_recording") / "cartpole.mcap"
    record_best_policy(cartpole, params, path, key=KEY, episodes=4, metadata={"seed": 3})
    return path, params


@pytest.fixture
def plug_in_unknown(monkeypatch):
    """Reading a recording must not look any plug-in up: a lookup fails the test."""
    def lookup(name):
        raise AssertionError(f"the reader looked the plug-in {name!r} up")
    monkeypatch.setattr(plugins, "find_plant", lookup)
    monkeypatch.setattr(plugins, "_entry_points", lambda: [])


def test_best_policy_recording_is_the_batch_rollout_bit_for_bit(cartpole, recorded, plug_in_unknown):
    path, params = recorded
    recording = read_recording(path)
    # The layout a reader needs without the plug-in: the name, dt, the state's names and units.
    meta = recording.metadata
    assert (meta["benchmark"], meta["dt"], meta["state_names"], meta["state_units"]) == ("cartpole", 0.02, NAMES,
                                                                                          UNITS)
    assert (meta["key"], meta["episodes"], meta["seed"]) == (KEY, 4, 3)
    assert len(recording.policies) == 1
    assert_bits_equal(recording.policies[0], params, "policy")
    assert [(e.key, e.episode, e.complete) for e in recording.episodes] == [(KEY, m, True) for m in range(4)]
    # The recorded rollout (one-episode kernel) and the batch rollout of the same episodes among more (lanes).
    want = cartpole.rollout(params[None, :], np.arange(4)[None, :], KEY, record=True)
    lanes = cartpole.rollout(params[None, :], np.arange(32)[None, :], KEY)
    assert_bits_equal(lanes.totals[0, :4], want.totals[0], "lanes' returns")
    np.testing.assert_array_equal(lanes.steps[0, :4], want.steps[0])
    for m, e in enumerate(recording.episodes):
        t = int(want.steps[0, m])
        assert e.steps == t and t > 10, (m, e.steps, t)   # a trained policy: more than a few steps
        assert_bits_equal(e.total, want.totals[0, m], f"episode {m} return")
        assert_bits_equal(e.states, want.states[0, m, :t + 1], f"episode {m} states")
        for name in ("commands", "applied", "rewards"):
            assert_bits_equal(getattr(e, name), getattr(want, name)[0, m, :t], f"episode {m} {name}")
        # The plain-Python replay of the plug-in's own functions, as a third opinion.
        states, commands, rewards = cartpole.reference_episode(params, KEY, m)
        assert_bits_equal(e.states, states, f"episode {m} states (plain Python)")
        assert_bits_equal(e.commands, commands, f"episode {m} commands (plain Python)")
        # How it ended: the pole fell or the cart left (terminated), or the 500-step cap.
        assert e.end_event["terminated"] == (t < cartpole.max_steps)
    # The JointState: one joint per state component, the plug-in's names, positions only; the command joint.
    from mcap_ros2.decoder import DecoderFactory
    from mcap.records import Schema

    from mcsps_ros.recording.bag import DEFINITIONS

    joint_state = "sensor_msgs/msg/JointState"
    decode = DecoderFactory().decoder_for("cdr", Schema(id=1, name=joint_state, encoding="ros2msg",
                                                        data=DEFINITIONS[joint_state].encode()))
    first_state = next(decode(m.data) for m in recording.messages if m.topic == "/mcsps/state")
    assert (list(first_state.name), list(first_state.velocity)) == (NAMES, [])
    assert_bits_equal(list(first_state.position), recording.episodes[0].states[0], "first state")
    first_command = next(decode(m.data) for m in recording.messages if m.topic == "/mcsps/command")
    assert list(first_command.name) == [topics.PLUGIN_COMMAND_JOINT]


def test_the_recorder_takes_a_plug_in_by_name_or_as_a_plant_and_refuses_a_bad_plant(cartpole, tmp_path):
    from types import SimpleNamespace

    from mcsps_ros.recording.bag import McapRecorder

    for benchmark in ("cartpole", cartpole.plant):   # the registered name, or the problem's plant itself
        path = tmp_path / "one.mcap"
        with McapRecorder(path, benchmark) as rec:
            rec.write_step(0, [0.5, 0.0, -0.25, 0.0])
            with pytest.raises(ValueError, match="a cartpole state has 4 components, got 2"):
                rec.write_step(1, [0.0, 0.0])
        meta = read_recording(path).metadata
        assert (meta["benchmark"], meta["dt"], meta["state_names"], meta["state_units"]) == ("cartpole", 0.02,
                                                                                              NAMES, UNITS)
    good = dict(name="mine", dt=0.5, state_names=("a", "b"), state_units=("m", "m/s"))
    for change, message in [
            (dict(name=None), "a recorder needs a benchmark name or a plant with name, dt, state_names and "
                              "state_units; a SimpleNamespace lacks them"),
            (dict(name="Not a name"), "plant name 'Not a name' is neither a built-in benchmark's nor a plug-in's"),
            (dict(state_units=("m",)), "plant 'mine': 2 state names and 1 units; one unit per name"),
            (dict(dt=0.0), "plant 'mine': dt must be a positive number of seconds, got 0.0"),
            (dict(name="pendulum"), None)]:   # a built-in's name with its layout's 2 components: accepted
        fields = {k: v for k, v in {**good, **change}.items() if v is not None}
        if message is None:
            McapRecorder(tmp_path / "ok.mcap", SimpleNamespace(**fields)).abort()
            continue
        with pytest.raises(ValueError) as info:
            McapRecorder(tmp_path / "bad.mcap", SimpleNamespace(**fields))
        assert str(info.value).startswith(message) and "\n" not in str(info.value), str(info.value)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["one.mcap"]   # nothing left by the refused ones


def png_dimensions(path):
    data = Path(path).read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    return struct.unpack(">II", data[16:24])


def test_png_plots_each_state_variable_with_its_name_and_unit(recorded, plug_in_unknown, tmp_path, capsys):
    path, _ = recorded
    out = tmp_path / "cartpole.png"
    assert replay.main([str(path), "--png", str(out)]) == 0
    assert capsys.readouterr().out.strip() == f"replay: wrote {out} (7 panels, 4 episodes)"
    assert png_dimensions(out) == replay.png_size(7) == (1200, 1400)
    assert out.stat().st_size > 20_000   # drawn: an empty 1200 x 1400 figure is a few kB
    recording = read_recording(path)
    fig, panels = replay.draw(recording)
    try:
        assert panels == 7
        assert [ax.get_ylabel() for ax in fig.axes] == ["x (m)", "x_dot (m/s)", "theta (rad)", "theta_dot (rad/s)",
                                                        "command", "applied", "reward"]
        assert fig.axes[-1].get_xlabel() == "simulated time (s)"
        # Each state panel draws every episode's component against its simulated time, as recorded.
        for i in range(4):
            for line, e in zip(fig.axes[i].lines, recording.episodes):
                np.testing.assert_array_equal(line.get_xdata(), e.times_ns / 1e9)
                np.testing.assert_array_equal(line.get_ydata(), e.states[:, i])
    finally:
        import matplotlib.pyplot as plt
        plt.close(fig)


def rewritten(source, target, **metadata_changes):
    """A copy of the recording ``source`` at ``target`` with its ``mcsps`` metadata changed (``None`` drops a key)."""
    from mcap.records import Channel, Message, Metadata, Schema
    from mcap.stream_reader import StreamReader
    from mcap.writer import Writer

    with open(source, "rb") as f:
        records = list(StreamReader(f).records)
    with open(target, "wb") as f:
        writer = Writer(f)
        writer.start(profile="ros2", library="test")
        schemas, channels = {}, {}   # the source's ids -> the copy's
        for r in records:
            if isinstance(r, Schema):
                schemas[r.id] = writer.register_schema(r.name, r.encoding, r.data)
            elif isinstance(r, Channel):
                channels[r.id] = writer.register_channel(r.topic, r.message_encoding, schemas[r.schema_id],
                                                         r.metadata)
            elif isinstance(r, Message):
                writer.add_message(channels[r.channel_id], r.log_time, r.data, r.publish_time)
            elif isinstance(r, Metadata) and r.name == METADATA_NAME:
                changed = {**r.metadata, **metadata_changes}
                writer.add_metadata(r.name, {k: v for k, v in changed.items() if v is not None})
        writer.finish()
    return target


def bad_files(path, tmp_path):
    """Plug-in recordings replay must refuse: (file, what the line says)."""
    data = Path(path).read_bytes()
    truncated = tmp_path / "truncated.mcap"
    truncated.write_bytes(data[:len(data) // 2])
    return [
        (truncated, "truncated or corrupt MCAP file"),
        (rewritten(path, tmp_path / "nameless.mcap", state_names=None),
         "metadata 'benchmark' must be one of acrobot, mountain_car, pendulum or a plug-in plant's name with its "
         "'state_names', got 'cartpole' and no state names"),
        (rewritten(path, tmp_path / "three.mcap", state_names='["x", "x_dot", "theta"]', state_units=None),
         "has 4 positions and 0 velocities; a cartpole state has 3 positions and no velocities"),
        (rewritten(path, tmp_path / "units.mcap", state_units='["m"]'),
         "metadata 'state_units' has 1 entries, 'state_names' has 4"),
    ]


def test_a_bad_plug_in_recording_is_one_line_and_exit_2(recorded, plug_in_unknown, tmp_path, capsys):
    path, _ = recorded
    out = tmp_path / "out.png"
    for bad, expected in bad_files(path, tmp_path):
        for extra in (["--wait-for-subscribers", "0"], ["--png", str(out)]):
            assert replay.main([str(bad), *extra]) == 2, (bad, extra)
            err = capsys.readouterr().err
            assert err.startswith(f"replay: error: {bad}: ") and expected in err, err
            assert "Traceback" not in err and err.count("\n") == 1, err
        with pytest.raises(RecordingError):
            read_recording(bad)
    assert not out.exists()


# -- the nodes and the replay executable -------------------------------------------------------------------------
@pytest.fixture(scope="module")
def plug_in_site(tmp_path_factory):
    """A PYTHONPATH on which processes find the cart-pole by its entry point, as after ``pip install``."""
    site = tmp_path_factory.mktemp("cartpole_entry_point")
    info = site / "mcsps_cartpole-0.1.0.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: mcsps-cartpole\nVersion: 0.1.0\n")
    (info / "entry_points.txt").write_text("[mcsps_ros.plants]\ncartpole = mcsps_cartpole:PLANT\n")
    return os.pathsep.join([str(site), str(EXAMPLE)])


@pytest.mark.ros
def test_optimizer_writes_the_best_policy_mcap_of_a_plug_in(cartpole, search, plug_in_site, tmp_path, monkeypatch):
    from ros_helpers import output, start_node, stop, unique_namespace

    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(filter(None, [plug_in_site, os.environ.get("PYTHONPATH")])))
    bag = tmp_path / "bags" / "cartpole_best_3.mcap"   # the default name, bags/<benchmark>_best_<seed>.mcap
    bag.parent.mkdir()
    bag.write_bytes(b"an older run's file")
    args = ["-p", "benchmark:=cartpole"] + [a for k, v in TINY.items() for a in ("-p", f"{k}:={v}")]
    opt = start_node("optimizer", unique_namespace(), *args, log_dir=str(tmp_path), cwd=str(tmp_path))
    try:
        status = opt.wait(timeout=300)  # a hang guard only
    finally:
        stop(opt)
    _, err = output(opt)
    assert status == 0, err
    assert "MCSPS on cartpole: 4 particles, 3 iterations" in err and "batch evaluator" in err, err
    assert f"replacing existing {Path('bags') / bag.name}" in err, err
    assert f"wrote {Path('bags') / bag.name} (3 episodes of the final best policy)" in err, err
    selection, last = search.selection, search.history[-1]
    recording = assert_best_policy_recording(bag, cartpole, selection.position, {
        "seed": 3, "best_estimate": selection.estimate, "best_metric": selection.metric, "iterations": 3,
        "trajectories_used": last.trajectories_used, "episodes": 3, "state_names": NAMES, "state_units": UNITS,
        "dt": 0.02})
    assert not [p.name for p in bag.parent.iterdir() if p.name != bag.name]   # no temporary left
    assert recording.episodes[0].states.shape[1] == 4


@pytest.mark.ros
def test_simulator_records_a_plug_in_as_it_publishes_it(ros, cartpole, search, tmp_path):
    # The simulator and controller nodes in this process (the plug-in registered here), the ros evaluator's
    # rollouts through them; the live recording holds those episodes bit for bit.
    from rclpy.parameter import Parameter

    from mcsps_ros.nodes.controller import ControllerNode
    from mcsps_ros.nodes.ros_evaluator import RosRollouts
    from mcsps_ros.nodes.simulator import SimulatorNode
    from ros_helpers import Probe, unique_namespace

    ns, path = unique_namespace(), tmp_path / "live.mcap"
    params = search.selection.position
    benchmark = Parameter("benchmark", value="cartpole")
    sim = SimulatorNode(namespace=ns, context=ros.context, parameter_overrides=[
        benchmark, Parameter("mode", value="lockstep"), Parameter("record_path", value=str(path))])
    nodes = [sim, ControllerNode(namespace=ns, context=ros.context, parameter_overrides=[benchmark])]
    for node in nodes:
        ros.executor.add_node(node)
    probe = Probe(ros, ns, {})
    episodes = np.array([[4, 9]])
    try:
        rollouts = RosRollouts(cartpole, probe.node, ros.executor, episode_timeout=10.0, record=True)
        rollouts.wait_ready(30.0)
        published = rollouts.rollout(params[None, :], episodes, KEY, record=True)
    finally:
        probe.close()
        sim.close()   # as the node's shutdown does
        for node in nodes:
            ros.drop(node)
    recording = read_recording(path)
    meta = recording.metadata
    assert (meta["benchmark"], meta["dt"], meta["state_names"], meta["state_units"]) == ("cartpole", 0.02, NAMES,
                                                                                          UNITS)
    assert meta["recorded_by"] == f"{ns}/simulator"
    # A start the evaluator had to repeat (a reset lost on a loaded machine) is recorded as begun, not ended.
    complete = [e for e in recording.episodes if e.complete]
    assert [(e.key, e.episode) for e in complete] == [(KEY, 4), (KEY, 9)]
    want = cartpole.rollout(params[None, :], episodes, KEY, record=True)
    for m, e in enumerate(complete):
        t = int(want.steps[0, m])
        assert e.steps == t == published.steps[0, m]
        assert_bits_equal(e.total, want.totals[0, m], f"episode {m} return")
        assert_bits_equal(e.states, want.states[0, m, :t + 1], f"episode {m} states")
        for name in ("commands", "applied", "rewards"):
            assert_bits_equal(getattr(e, name), getattr(want, name)[0, m, :t], f"episode {m} {name}")


@pytest.mark.ros
def test_replay_publishes_a_plug_in_recording_without_the_plug_in(ros, recorded):
    # The replay process has no plug-in on its path (nothing registers or installs one for it): it publishes the
    # recorded JointStates as they are.
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState

    path, _ = recorded
    recording = read_recording(path)
    namespace = f"/replay_{uuid.uuid4().hex[:8]}"
    node = ros.node(f"replay_probe_{uuid.uuid4().hex[:6]}", "/")
    got = []
    node.create_subscription(JointState, f"{namespace}/state", got.append,
                             QoSProfile(depth=5000, reliability=ReliabilityPolicy.RELIABLE))
    script = Path(sys.executable).parent / "replay"
    command = [str(script)] if script.exists() else [sys.executable, "-m", "mcsps_ros.recording.replay"]
    child = subprocess.Popen(command + [str(path), "--speed", "50", "--namespace", namespace, "--subscribers", "1"],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    expected = sum(len(e.states) for e in recording.episodes)
    try:
        deadline = time.monotonic() + 120   # a hang guard
        while (child.poll() is None or len(got) < expected) and time.monotonic() < deadline:
            ros.executor.spin_once(timeout_sec=0.02)
    finally:
        if child.poll() is None:
            child.kill()
        _, stderr = child.communicate(timeout=10)
        ros.drop(node)
    assert child.returncode == 0, stderr
    assert len(got) == expected, (len(got), expected)
    assert all(list(m.name) == NAMES and len(m.velocity) == 0 for m in got)
    assert_bits_equal([list(m.position) for m in got], np.concatenate([e.states for e in recording.episodes]),
                      "replayed states")
