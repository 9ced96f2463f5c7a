"""SIGINT / SIGTERM at random moments, several times in a row, to every node and to a whole process group.

Each stop must be clean: the documented exit status (simulator and
controller 0, optimizer 130), a log line saying what was interrupted, no
traceback, no abort, and every file under its final name whole (read back by
our reader and by rosbags), never a ``.part`` left behind. Random delays only
choose *when* the signal goes; every wait is for an event (signal handlers in
place, a log line, a process exit), with a generous deadline.
"""

import json
import os
import random
import re
import signal
import subprocess
import sys
import time
import zlib

import pytest

from sensor_msgs.msg import JointState

from mcsps_ros import files, topics
from mcsps_ros.recording.bag import read_recording
from ros_helpers import Probe, node_command, through_clean_up_bound, unique_namespace

pytestmark = pytest.mark.ros  # every test here starts node processes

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


COMPILING = r"SIG(INT|TERM) while compiling the kernels: exiting"


def assert_clean(proc, code, line):
    """Exit status ``code``, the interruption line (regex ``line``) logged, nothing broken in the output.

    A signal while the kernels compile or load (mcsps_ros.core.warmup) ends any executable at once with its
    documented status, saying so: that line is accepted instead.
    """
    got = wait_exit(proc)
    output = text(proc)
    if re.search(COMPILING, output):
        line = COMPILING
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

    assert files.leftovers(path) == [], files.leftovers(path)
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


def seeded(request):
    """A ``random.Random`` for the test ``request`` runs, seeded from the test's id or from ``MCSPS_TEST_SEED``;
    the seed is printed with a failure (a report section) and kept as ``rng.seed_used``."""
    given = os.environ.get("MCSPS_TEST_SEED")
    seed = int(given) if given else zlib.crc32(request.node.nodeid.encode())
    request.node.add_report_section("call", "random seed", f"signal instants drawn from random.Random({seed}) "
                                                           f"(rerun with MCSPS_TEST_SEED={seed})")
    rng = random.Random(seed)
    rng.seed_used = seed
    return rng


# A node's stop line: logged by the node, or printed by mcsps_ros.entry for a signal during the imports.
STOPPED = " while (starting|running): stopping| while starting: exiting"


def sig_line(sig, what):
    return rf"{signal.Signals(sig).name}({what})"


NODE_CASES = {
    # name, extra ros args, (seconds after the handlers are in: a random point in start-up or in service)
    "simulator_realtime_recording": ("simulator", ["-p", "mode:=realtime", "-p", "speed:=20.0"], 2.0),
    "simulator_lockstep": ("simulator", ["-p", "mode:=lockstep"], 1.5),
    "controller": ("controller", [], 1.5),
}


@pytest.mark.parametrize("case", list(NODE_CASES))
def test_a_node_stops_cleanly_at_any_moment(request, tmp_path, case):
    name, args, window = NODE_CASES[case]
    rng = seeded(request)
    for round_ in range(4):
        sig = rng.choice(SIGNALS)
        path = tmp_path / f"live_{round_}.mcap"
        extra = ["-p", f"record_path:={path}"] if name == "simulator" else []
        proc = start(name, str(tmp_path), *args, *extra, namespace=unique_namespace())
        try:
            wait_for(lambda: handlers_installed(proc), "signal handlers", [proc])
            time.sleep(rng.uniform(0.0, window))  # when to signal: anywhere from start-up to serving
            proc.send_signal(sig)
            assert_clean(proc, 0, sig_line(sig, STOPPED))
        finally:
            if proc.poll() is None:
                proc.kill()
        if name == "simulator":
            assert_whole_or_absent(path)


def test_every_step_published_before_the_signal_is_in_the_live_recording(request, ros, tmp_path):
    """A state at step s goes out after step s - 1 is written: whatever a subscriber saw is in the file."""
    rng = seeded(request)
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


def test_optimizer_stops_cleanly_during_the_iterations(request, tmp_path):
    rng = seeded(request)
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


def test_optimizer_interrupted_in_its_final_mcap_write_leaves_no_file(request, tmp_path):
    # Mountain-car episodes of a barely trained policy last 1500 steps: the write takes seconds.
    rng = seeded(request)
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
        assert not path.exists() and files.leftovers(path) == []


def test_ctrl_c_to_a_process_group_of_simulator_controller_and_optimizer(request, tmp_path):
    """As ``ros2 launch`` on Ctrl-C: one SIGINT to every process of the group at once (last round: SIGTERM)."""
    rng = seeded(request)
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
            sim_out = assert_clean(sim, 0, sig_line(sig, STOPPED))
            assert_clean(ctl, 0, sig_line(sig, STOPPED))
            assert_clean(opt, 130, sig_line(sig, r"( while starting: (stopping|exiting)|: interrupted at iteration \d+ of 100000"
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
    assert re.search("SIGINT while (starting|running): stopping", output), output
    assert "destroy_node" in output and "wait" in output  # where it was stuck
    assert through_clean_up_bound(code, err)  # what ros_helpers.stop counts as a clean stop


def test_an_error_in_close_is_not_taken_for_the_clean_up_bound(tmp_path):
    # Also status 1, but a bug of the node's own: the test helpers must not count it as a clean stop.
    code, output, err = stopped_node(tmp_path, "failing")
    assert code == 1, output
    assert "RuntimeError: a bug in close()" in err
    assert not through_clean_up_bound(code, err)


# --- a signal at any instant of an executable's life, from its first instruction --------------------------------

def console_script(name):
    """The installed console script ``name`` (what a user runs), beside this interpreter."""
    path = os.path.join(os.path.dirname(sys.executable), name)
    assert os.path.exists(path), f"{path}: the package's console scripts are not installed (pip install -e .)"
    return path


INT_BIT, TERM_BIT = 1 << (signal.SIGINT - 1), 1 << (signal.SIGTERM - 1)


def startup_stage(pid):
    """Where process ``pid`` is with its signals: ``"python"`` before the site hook (the interpreter's own
    start: no handler, or Python's SIGINT handler), ``"held"`` (blocked by the hook until mcsps_ros.entry),
    ``"ours"`` (mcsps_ros.stopping's handler), ``None`` if it has exited."""
    try:
        with open(f"/proc/{pid}/status") as f:
            fields = dict(line.rstrip("\n").split(":\t", 1) for line in f if ":\t" in line)
    except (FileNotFoundError, ProcessLookupError):
        return None
    if int(fields["SigCgt"], 16) & TERM_BIT:  # Python itself never catches SIGTERM
        return "ours"
    return "held" if int(fields["SigBlk"], 16) & INT_BIT else "python"


def before_the_hook(sig, code, output):
    """What a signal does before the site hook runs (docs/ros.md, "Stopping"): the interpreter is killed by
    it without a word, or, for SIGINT once Python has put in its own handler, Python reports the
    KeyboardInterrupt in its start-up (``init_import_site``, status 1). Nothing of ours has run."""
    if code == -sig and not output.strip():
        return True
    return (sig == signal.SIGINT and code == 1 and "Fatal Python error: init_import_site" in output
            and "KeyboardInterrupt" in output and "mcsps_ros" not in output)


ANYTIME_CASES = {
    # name: (command-line arguments with {path} for its file, life to draw the instants from (s), statuses
    #        after a signal, status when the run ended first, the file it writes)
    "simulator": (["--ros-args", "-p", "mode:=realtime", "-p", "speed:=20.0", "-p", "record_path:={path}"],
                  4.0, (0,), None, "live.mcap"),
    "controller": ([], 3.5, (0,), None, None),
    "optimizer": (["--ros-args", "-p", "iterations:=15", "-p", "swarm.size:=4", "-p", "retest_trajectories:=20",
                   "-p", "bag_episodes:=3", "-p", "bag_path:={path}"], 6.0, (130,), 0, "best.mcap"),
    "train": (["--iterations", "15", "--swarm-size", "4", "--retest", "20", "--every", "1", "--checkpoint",
               "{path}", "--checkpoint-every", "3"], 5.0, (130,), 0, "run.json"),
}


def check_written(name, path):
    """The file ``name`` writes is whole under its final name, or absent."""
    if not os.path.exists(path):
        return
    if path.endswith(".mcap"):
        read_recording(path)  # raises on a torn file
    else:
        with open(path) as f:
            assert json.load(f)["format"] == "mcsps_ros.checkpoint"


@pytest.mark.parametrize("name", list(ANYTIME_CASES))
def test_a_signal_at_any_instant_from_the_first_instruction(request, tmp_path, name):
    """SIGINT or SIGTERM at seeded random instants after spawn, a third of them in the first 100 ms (the
    interpreter's start, the ROS wheels' re-exec, the imports): the documented status, no traceback, and
    nothing but whole files under their final names left in the folder."""
    args, life, interrupted, finished, filename = ANYTIME_CASES[name]
    rng = seeded(request)
    for round_ in range(7):
        sig = rng.choice(SIGNALS)
        delay = rng.uniform(0.0, 0.1) if round_ % 3 == 0 else rng.uniform(0.1, life)
        folder = tmp_path / f"r{round_}"
        folder.mkdir()
        path = str(folder / filename) if filename else ""
        out_path, err_path = tmp_path / f"r{round_}.out", tmp_path / f"r{round_}.err"
        with open(out_path, "w") as out, open(err_path, "w") as err:
            proc = subprocess.Popen([console_script(name), *(a.format(path=path) for a in args)], cwd=folder,
                                    env=os.environ.copy(), stdout=out, stderr=err, start_new_session=True)
        what = f"{name}, seed {rng.seed_used}, round {round_}: {signal.Signals(sig).name} {delay * 1000:.0f} ms after spawn"
        try:
            time.sleep(delay)  # when to signal (the draw); every outcome below waits on the process's exit
            stage = startup_stage(proc.pid)
            proc.send_signal(sig)
            code = wait_exit(proc)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        output = out_path.read_text() + err_path.read_text()
        if stage == "python" and before_the_hook(sig, code, output):
            assert not os.listdir(folder), what  # nothing of ours ran
            continue
        # While the kernels compile or load from numba's cache (mcsps_ros.core.warmup), every executable exits at
        # once (nothing is written then), with the status it has for any other stop.
        expected = interrupted
        assert code in expected or code == finished, f"{what}: status {code}\n{output}"
        for bad in BROKEN + ("KeyboardInterrupt",):
            assert bad not in output, f"{what}:\n{output}"
        if code != finished:  # interrupted: it said so
            assert re.search(rf"{signal.Signals(sig).name}(:| while| before)| interrupted by "
                             rf"{signal.Signals(sig).name}", output), f"{what}:\n{output}"
        left = sorted(os.listdir(folder))
        assert left in ([], [filename] if filename else []), f"{what}: left {left}\n{output}"
        if path:
            check_written(name, path)
        if code == finished and name == "optimizer":
            assert left == [filename], f"{what}: finished without its MCAP\n{output}"


SLOW_NODE = r"""
import sys, threading
from rclpy.node import Node
from mcsps_ros.nodes import common


class Blocking(Node):
    def __init__(self):
        super().__init__("blocking")
        print("blocking", flush=True)
        threading.Event().wait()  # a call that never returns: the first signal is only recorded here


sys.exit(common.run_node("blocking", Blocking, argv=["blocking"]))
"""


def test_a_second_sigint_exits_a_node_stuck_in_a_blocking_call(tmp_path):
    """The first SIGINT is recorded and the node keeps waiting; a later one (not the same Ctrl-C relayed:
    at least stopping.SAME_REQUEST_SECONDS on) ends it with status 130 and one line saying so."""
    from mcsps_ros import stopping

    script = tmp_path / "blocking.py"
    script.write_text(SLOW_NODE)
    out, err = open(tmp_path / "blocking.out", "w"), open(tmp_path / "blocking.err", "w")
    proc = subprocess.Popen([sys.executable, str(script)], stdout=out, stderr=err, start_new_session=True,
                            env=os.environ.copy())
    proc.files = (out.name, err.name)
    try:
        wait_for(lambda: "blocking" in text(proc) and handlers_installed(proc), "the node blocking", [proc])
        proc.send_signal(signal.SIGINT)
        first = time.monotonic()
        # The first is only recorded: the node is still there well after it. Then SIGINT again, until it goes.
        sent = 1
        deadline = first + DEADLINE
        while proc.poll() is None and time.monotonic() < deadline:
            if time.monotonic() - first > stopping.SAME_REQUEST_SECONDS:
                proc.send_signal(signal.SIGINT)
                sent += 1
            time.sleep(0.2)
        code = wait_exit(proc)
    finally:
        if proc.poll() is None:
            proc.kill()
    with open(err.name) as f:
        lines = f.read().splitlines()
    assert code == stopping.EXIT_FORCED, (code, lines)
    assert sent >= 2
    assert lines == ["blocking: second SIGINT: exiting now"], lines
