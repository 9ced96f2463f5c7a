"""SIGINT / SIGTERM at random moments, several times in a row, to every node and to a whole process group.

Each stop must be clean: the documented exit status (simulator and
controller 0, optimizer 130), a log line saying what was interrupted, no
traceback, no abort, and every file under its final name whole (read back by
our reader and by rosbags), never a ``.part`` left behind. Random delays only
choose *when* the signal goes; every wait is for an event (signal handlers in
place, a log line, a process exit), with a generous deadline.
"""

import os
import random
import re
import signal
import subprocess
import sys
import time

import pytest

from sensor_msgs.msg import JointState

from mcsps_ros import topics
from mcsps_ros.recording.bag import read_recording
from ros_helpers import Probe, node_command, through_clean_up_bound, unique_namespace

DEADLINE = 60.0  # for any single event; only reached if something hangs
SIGNALS = (signal.SIGINT, signal.SIGTERM)
BROKEN = ("Traceback", "terminate called", "FATAL", "Fatal Python error")


def start(name, log_dir, *ros_args, namespace=None, group=None):
    """Start node ``name`` in a session of its own, or in process group ``group`` (0: a new one to put others
    in, as ``ros2 launch`` does; a group in another session cannot be joined)."""
    tag = f"{name}_{time.monotonic_ns()}"
    out = open(os.path.join(log_dir, f"{tag}.out"), "w")
    err = open(os.path.join(log_dir, f"{tag}.err"), "w")
    kwargs = {"start_new_session": True} if group is None else {"process_group": group}
    proc = subprocess.Popen(node_command(name, namespace, *ros_args), env=os.environ.copy(), stdout=out,
                            stderr=err, **kwargs)
    proc.files = (out.name, err.name)
    return proc


def text(proc):
    """stdout and stderr of ``proc`` so far, as one string."""
    parts = []
    for path in proc.files:
        with open(path) as f:
            parts.append(f.read())
    return "\n".join(parts)


def wait_for(condition, what, procs=()):
    """Wait until ``condition()``; fail naming ``what`` at the deadline or if one of ``procs`` exits first."""
    deadline = time.monotonic() + DEADLINE
    while not condition():
        for p in procs:
            assert p.poll() is None, f"{what}: the process exited with {p.returncode}:\n{text(p)}"
        assert time.monotonic() < deadline, f"no {what} within {DEADLINE} s"
        time.sleep(0.01)


def handlers_installed(proc):
    """True once ``proc`` catches SIGTERM: its ``main`` has put in the nodes' signal handlers."""
    try:
        with open(f"/proc/{proc.pid}/status") as f:
            caught = int(next(line.split()[1] for line in f if line.startswith("SigCgt:")), 16)
    except (FileNotFoundError, ProcessLookupError):
        return False
    return bool(caught & (1 << (signal.SIGTERM - 1)))


def wait_exit(proc):
    try:
        return proc.wait(timeout=DEADLINE)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
        pytest.fail(f"still running {DEADLINE} s after the signal:\n{text(proc)}")


def assert_clean(proc, code, line):
    """Exit status ``code``, the interruption line (regex ``line``) logged, nothing broken in the output."""
    got = wait_exit(proc)
    output = text(proc)
    assert got == code, output
    for bad in BROKEN:
        assert bad not in output, output
    assert re.search(line, output), (line, output)
    return output


def assert_whole_or_absent(path):
    """A file under ``path`` reads back in full with both readers; no ``.part`` is ever left behind.

    Returns the number of episodes (``None``: no file, stopped before anything was recorded).
    """
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore

    assert not os.path.exists(f"{path}.part")
    if not os.path.exists(path):
        return None
    recording = read_recording(path)
    jazzy = get_typestore(Stores.ROS2_JAZZY)
    count = 0
    with Reader(path) as reader:
        for connection, _, raw in reader.messages():
            jazzy.deserialize_cdr(raw, connection.msgtype)
            count += 1
    assert count == len(recording.messages)
    return len(recording.episodes)  # the last may be cut short, and so may one the ros evaluator restarted


def sig_line(sig, what):
    return rf"{signal.Signals(sig).name}{what}"


NODE_CASES = {
    # name, extra ros args, (seconds after the handlers are in: a random point in start-up or in service)
    "simulator_realtime_recording": ("simulator", ["-p", "mode:=realtime", "-p", "speed:=20.0"], 2.0),
    "simulator_lockstep": ("simulator", ["-p", "mode:=lockstep"], 1.5),
    "controller": ("controller", [], 1.5),
}


@pytest.mark.parametrize("case", list(NODE_CASES))
def test_a_node_stops_cleanly_at_any_moment(tmp_path, case):
    name, args, window = NODE_CASES[case]
    rng = random.Random()
    for round_ in range(4):
        sig = rng.choice(SIGNALS)
        path = tmp_path / f"live_{round_}.mcap"
        extra = ["-p", f"record_path:={path}"] if name == "simulator" else []
        proc = start(name, str(tmp_path), *args, *extra, namespace=unique_namespace())
        try:
            wait_for(lambda: handlers_installed(proc), "signal handlers", [proc])
            time.sleep(rng.uniform(0.0, window))  # when to signal: anywhere from start-up to serving
            proc.send_signal(sig)
            assert_clean(proc, 0, sig_line(sig, " while (starting|running): stopping"))
        finally:
            if proc.poll() is None:
                proc.kill()
        if name == "simulator":
            assert_whole_or_absent(path)


def test_every_step_published_before_the_signal_is_in_the_live_recording(ros, tmp_path):
    """A state at step s goes out after step s - 1 is written: whatever a subscriber saw is in the file."""
    rng = random.Random()
    ns = unique_namespace()
    path = tmp_path / "live.mcap"
    sig = rng.choice(SIGNALS)
    probe = Probe(ros, ns, {topics.STATE: JointState})
    seen = probe.messages[topics.STATE]
    proc = start("simulator", str(tmp_path), "-p", "mode:=realtime", "-p", "speed:=20.0", "-p",
                 f"record_path:={path}", namespace=ns)
    try:
        assert probe.wait(lambda: len(seen) >= 5 or proc.poll() is not None, DEADLINE), text(proc)
        probe.wait(lambda: False, rng.uniform(0.0, 0.5))  # keeps receiving while the signal is chosen
        proc.send_signal(sig)
        assert_clean(proc, 0, sig_line(sig, " while running: stopping"))
    finally:
        probe.close()
        if proc.poll() is None:
            proc.kill()
    assert assert_whole_or_absent(path)
    recorded = {e.episode: e for e in read_recording(path).episodes}
    checked = 0
    for msg in seen:
        _, episode, step, final = topics.parse_state_tag(msg.header.frame_id)
        state = topics.joints_to_state(msg.position, msg.velocity)
        if episode not in recorded:
            assert step == 0, (episode, step)  # only an initial state can go out before its episode is written
            continue
        e = recorded[episode]
        # Step s - 1 is written before state s goes out; a final state is written before it goes out.
        assert e.steps >= step and (not final or e.steps == step), (episode, step, e.steps)
        if step < len(e.states):
            assert list(e.states[step]) == state, (episode, step)
            checked += 1
        else:
            assert step == len(e.states) and not final  # the signal came before step s was taken
    assert checked >= 4, seen


def test_optimizer_stops_cleanly_during_the_iterations(tmp_path):
    rng = random.Random()
    for _ in range(3):
        sig = rng.choice(SIGNALS)
        proc = start("optimizer", str(tmp_path), "-p", "iterations:=100000", "-p", "bag_path:=none",
                     namespace=unique_namespace())
        try:
            wait_for(lambda: "MCSPS on" in text(proc), "start line", [proc])
            time.sleep(rng.uniform(0.0, 1.0))
            proc.send_signal(sig)
            out = assert_clean(proc, 130, sig_line(sig, r": interrupted at iteration \d+ of 100000; stopping "
                                                        "without writing the MCAP"))
        finally:
            if proc.poll() is None:
                proc.kill()
        assert "wrote" not in out


def test_optimizer_interrupted_in_its_final_mcap_write_leaves_no_file(tmp_path):
    # Mountain-car episodes of a barely trained policy last 1500 steps: the write takes seconds.
    rng = random.Random()
    for round_ in range(3):
        sig = rng.choice(SIGNALS)
        path = tmp_path / f"best_{round_}.mcap"
        proc = start("optimizer", str(tmp_path), "-p", "benchmark:=mountain_car", "-p", "iterations:=1",
                     "-p", "swarm.size:=4", "-p", "retest_trajectories:=5", "-p", "bag_episodes:=50",
                     "-p", f"bag_path:={path}", namespace=unique_namespace())
        try:
            wait_for(lambda: f"writing {path}" in text(proc), "writing line", [proc])
            time.sleep(rng.uniform(0.0, 1.5))
            proc.send_signal(sig)
            assert_clean(proc, 130, sig_line(sig, rf": interrupted while writing {re.escape(str(path))} after "
                                                  rf"\d+ of 50 episodes; no file left under"))
        finally:
            if proc.poll() is None:
                proc.kill()
        assert not path.exists() and not os.path.exists(f"{path}.part")


def test_ctrl_c_to_a_process_group_of_simulator_controller_and_optimizer(tmp_path):
    """As ``ros2 launch`` on Ctrl-C: one SIGINT to every process of the group at once (last round: SIGTERM)."""
    rng = random.Random()
    for round_, sig in enumerate((signal.SIGINT, signal.SIGINT, signal.SIGTERM)):
        ns = unique_namespace()
        live = tmp_path / f"live_{round_}.mcap"
        best = tmp_path / f"best_{round_}.mcap"
        logs = str(tmp_path)
        procs = []
        try:
            sim = start("simulator", logs, "-p", "mode:=lockstep", "-p", f"record_path:={live}", namespace=ns,
                        group=0)
            procs.append(sim)
            ctl = start("controller", logs, namespace=ns, group=sim.pid)
            procs.append(ctl)
            opt = start("optimizer", logs, "-p", "evaluator:=ros", "-p", "iterations:=100000", "-p",
                        "swarm.size:=4", "-p", f"bag_path:={best}", namespace=ns, group=sim.pid)
            procs.append(opt)
            for p in procs:
                wait_for(lambda: handlers_installed(p), "signal handlers", procs)
            # Anywhere from start-up and discovery to training; the later rounds well inside training.
            if round_ > 0:
                wait_for(lambda: re.search(r"iteration +\d", text(opt)), "training", procs)
            time.sleep(rng.uniform(0.0, 1.0))
            os.killpg(sim.pid, sig)
            sim_out = assert_clean(sim, 0, sig_line(sig, " while (starting|running): stopping"))
            assert_clean(ctl, 0, sig_line(sig, " while (starting|running): stopping"))
            assert_clean(opt, 130, sig_line(sig, r"( while starting: stopping|: interrupted at iteration \d+ of 100000"
                                                 r"| while waiting for the simulator)"))
        finally:
            for p in procs:
                if p.poll() is None:
                    p.kill()
        episodes = assert_whole_or_absent(live)
        if round_ > 0:
            assert episodes, sim_out  # training had run: the simulator recorded its episodes
        assert not best.exists()


STUCK_NODE = r"""
import sys, threading
from rclpy.node import Node
from mcsps_ros.nodes import common

common.SHUTDOWN_LIMIT = 2.0


class StuckOnDestroy(Node):
    def __init__(self):
        super().__init__("stuck")
        self.get_logger().info("serving")

    def destroy_node(self):
        threading.Event().wait()  # as a middleware call that never returns


class FailingClose(StuckOnDestroy):
    def close(self):
        raise RuntimeError("a bug in close()")


sys.exit(common.run_node("stuck", {"stuck": StuckOnDestroy, "failing": FailingClose}[sys.argv[1]], argv=["stuck"]))
"""


def stopped_node(tmp_path, kind):
    """STUCK_NODE's ``kind`` node after a SIGINT: its exit status, whole output and stderr."""
    script = tmp_path / "stuck.py"
    script.write_text(STUCK_NODE)
    out, err = open(tmp_path / "stuck.out", "w"), open(tmp_path / "stuck.err", "w")
    proc = subprocess.Popen([sys.executable, str(script), kind], stdout=out, stderr=err, start_new_session=True,
                            env=os.environ.copy())
    proc.files = (out.name, err.name)
    wait_for(lambda: "serving" in text(proc) and handlers_installed(proc), "the node serving", [proc])
    proc.send_signal(signal.SIGINT)
    code = wait_exit(proc)
    with open(err.name) as f:
        return code, text(proc), f.read()


def test_a_stop_that_hangs_in_clean_up_ends_with_the_stacks(tmp_path):
    # After the node's files are written, clean-up is bounded: a hang there ends the process (status 1)
    # with every thread's stack on stderr, instead of waiting for a SIGKILL.
    code, output, err = stopped_node(tmp_path, "stuck")
    assert code == 1, output
    assert "SIGINT while running: stopping" in output
    assert "destroy_node" in output and "wait" in output  # where it was stuck
    assert through_clean_up_bound(code, err)  # what ros_helpers.stop counts as a clean stop


def test_an_error_in_close_is_not_taken_for_the_clean_up_bound(tmp_path):
    # Also status 1, but a bug of the node's own: the test helpers must not count it as a clean stop.
    code, output, err = stopped_node(tmp_path, "failing")
    assert code == 1, output
    assert "RuntimeError: a bug in close()" in err
    assert not through_clean_up_bound(code, err)
