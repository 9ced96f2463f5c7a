"""Shared helpers for the node tests: node processes, a probe node, spinning with deadlines, exact comparisons.

Processes inherit ``os.environ`` unchanged (conftest.py has set the ROS
domain, localhost-only discovery, the log folder and the run's token) and run in
their own session so a signal reaches only them; they die with the process that
started them (:func:`die_with_parent`), even when that one is SIGKILLed. Every
wait has a deadline.
"""

import ctypes
import json
import os
import signal
import subprocess
import sys
import time
import uuid
import warnings

import numpy as np
import rclpy
from rclpy.experimental import EventsExecutor
from rclpy.node import Node

from mcsps_ros.nodes.common import STREAM_QOS, spin_until
from mcsps_ros.nodes.ros_evaluator import ResentCall

__all__ = ["unique_namespace", "start_node", "stop", "through_clean_up_bound", "Probe", "spin_until", "STREAM_QOS",
           "run_node_cmd", "output", "RosEnv", "call_service", "assert_bits_equal", "assert_checkpoint_matches",
           "assert_best_policy_recording"]


_PR_SET_PDEATHSIG = 1   # linux/prctl.h
try:
    _prctl = ctypes.CDLL(None, use_errno=True).prctl
except (OSError, AttributeError):  # not Linux: conftest's reaper still ends the run's processes
    _prctl = None


def die_with_parent():
    """A ``preexec_fn`` for :class:`subprocess.Popen`: the child gets SIGKILL when the thread that started it
    ends (``PR_SET_PDEATHSIG``, kept across ``exec``), in a session of its own too. A test run killed with
    SIGKILL (or an xdist worker) leaves no node behind for the next run to share its domain with.

    Start processes from the test's own thread: the signal follows the starting thread, not its process.
    """
    parent = os.getpid()

    def preexec():
        if _prctl is not None:
            _prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
        if os.getppid() != parent:  # the parent died before the prctl took: die now, as it would have made us
            os._exit(137)

    return preexec


class RosEnv:
    """An rclpy context of the test's own and the EventsExecutor that spins its nodes."""

    def __init__(self):
        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.executor = EventsExecutor(context=self.context)

    def node(self, name, namespace, **kwargs):
        node = Node(name, namespace=namespace, context=self.context, **kwargs)
        self.executor.add_node(node)
        return node

    def drop(self, node):
        self.executor.remove_node(node)
        node.destroy_node()


def unique_namespace():
    """A fresh namespace, so tests sharing a ROS domain never see each other's nodes."""
    return f"/t{uuid.uuid4().hex[:10]}"


def call_service(env, client, request, timeout=120.0):
    """The response to ``request`` (resent until answered: a loaded machine can lose the first reply;
    every request the tests send is idempotent). The timeout only bounds a hang."""
    assert spin_until(env.executor, client.service_is_ready, timeout), f"no service {client.srv_name}"
    call = ResentCall(client, request, time.monotonic())
    if not spin_until(env.executor, lambda: call.poll(time.monotonic()) is not None, timeout):
        call.cancel()
        raise AssertionError(f"no answer from {client.srv_name} in {timeout:.0f} s")
    return call.response


def node_command(name, namespace=None, *ros_args):
    """Command line of node executable ``name`` (``python -m mcsps_ros.nodes.<name>``)."""
    cmd = [sys.executable, "-m", f"mcsps_ros.nodes.{name}"]
    args = (["-r", f"__ns:={namespace}"] if namespace else []) + list(ros_args)
    return cmd + (["--ros-args", *args] if args else [])


def start_node(name, namespace=None, *ros_args, log_dir=None, cwd=None):
    """Start node ``name`` as its own process; stdout/stderr go to files in ``log_dir`` (or nowhere), one
    pair per process (two simulators of one test must not write into one file)."""
    cmd = node_command(name, namespace, *ros_args)
    stem = f"{name}-{uuid.uuid4().hex[:6]}"
    if log_dir is not None:
        out = open(os.path.join(log_dir, f"{stem}.out"), "w")
        err = open(os.path.join(log_dir, f"{stem}.err"), "w")
    else:
        out = err = subprocess.DEVNULL
    proc = subprocess.Popen(cmd, env=os.environ.copy(), stdout=out, stderr=err, cwd=cwd, start_new_session=True,
                            preexec_fn=die_with_parent())
    proc.log_dir = log_dir
    proc.node_name = name
    proc.log_stem = stem
    return proc


def start_example_module(example, module, log_dir, *args):
    """``python -m MODULE ARGS`` of an example package that is not installed (its folder ``example`` first on
    PYTHONPATH), as its own process with its stdout/stderr in files of ``log_dir`` (read by :func:`output`)."""
    env = os.environ.copy()
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(example), env.get("PYTHONPATH")]))
    name = module.rsplit(".", 1)[-1]
    stem = f"{name}-{uuid.uuid4().hex[:6]}"
    with open(os.path.join(log_dir, f"{stem}.out"), "w") as out, open(os.path.join(log_dir, f"{stem}.err"), "w") as err:
        proc = subprocess.Popen([sys.executable, "-m", module, *args], env=env, stdout=out, stderr=err,
                                start_new_session=True, preexec_fn=die_with_parent())
    proc.log_dir, proc.log_stem, proc.node_name = str(log_dir), stem, name
    return proc


def output(proc):
    """(stdout, stderr) text of a process started with ``log_dir``."""
    texts = []
    for ext in ("out", "err"):
        with open(os.path.join(proc.log_dir, f"{proc.log_stem}.{ext}")) as f:
            texts.append(f.read())
    return tuple(texts)


def through_clean_up_bound(code, err):
    """Whether a node's exit ``code`` and ``err`` (its stderr) are those of the clean-up bound
    (``nodes.common._bound_shutdown``, docs/ros.md "Stopping"): status 1 with faulthandler's timeout
    report, which it arms only after the node's ``close()`` has written its files, and no Python
    traceback (an uncaught error, which is also status 1)."""
    return (code == 1 and "Timeout (" in err and "(most recent call first)" in err
            and "Traceback (most recent call last)" not in err)


def stop(*procs, sig=signal.SIGINT, timeout=60.0):
    """Signal every process and wait for it (SIGKILL after ``timeout``, a hang guard: a node stops in well
    under a second on a quiet machine, but a loaded one can take many); returns their exit codes.

    A node whose middleware clean-up hung past the bound (:func:`through_clean_up_bound`) did all its
    own work; it counts as a clean stop (0), with a warning holding its stacks, so the run's summary
    shows where the middleware hung (seen in CI runs, never on a test machine; docs/ros.md).
    """
    for p in procs:
        if p.poll() is None:
            p.send_signal(sig)
    codes = []
    for p in procs:
        try:
            codes.append(p.wait(timeout=timeout))
        except subprocess.TimeoutExpired:
            p.kill()
            codes.append(p.wait(timeout=5))
    for k, (p, code) in enumerate(zip(procs, codes)):
        if code == 0 or getattr(p, "log_dir", None) is None:
            continue
        err = output(p)[1]
        if through_clean_up_bound(code, err):
            warnings.warn(f"{p.log_stem}: clean-up hung past the bound after close(); its stderr ends:\n{err[-6000:]}")
            codes[k] = 0
        else:
            # Shown with the test's captured output if it fails: a CI log then says why a node stopped so.
            print(f"--- {p.log_stem} exited {code}; its stderr ends:\n{err[-6000:]}")
    return codes


def run_node_cmd(name, *ros_args, timeout=60.0, cwd=None):
    """Run node ``name`` to completion; returns the CompletedProcess (text output)."""
    return subprocess.run(node_command(name, None, *ros_args), env=os.environ.copy(), capture_output=True,
                          text=True, timeout=timeout, cwd=cwd, preexec_fn=die_with_parent())


class Probe:
    """A node in the test process that records every message of some topics (with arrival times)."""

    def __init__(self, env, namespace, topics, qos=STREAM_QOS):
        self.env = env
        self.executor = env.executor
        self.node = env.node(f"probe_{uuid.uuid4().hex[:6]}", namespace)
        self.messages = {name: [] for name in topics}
        self.times = {name: [] for name in topics}
        self.subs = [self.node.create_subscription(msg_type, name, self._callback(name), qos)
                     for name, msg_type in topics.items()]

    def _callback(self, name):
        def record(msg):
            self.times[name].append(time.monotonic())
            self.messages[name].append(msg)
        return record

    def wait(self, done, timeout):
        return spin_until(self.executor, done, timeout)

    def close(self):
        self.env.drop(self.node)


def assert_bits_equal(got, want, name):
    """``got`` and ``want`` hold the same float64 values bit for bit (so -0.0 is not 0.0, and shapes agree)."""
    got, want = np.ascontiguousarray(got, dtype=np.float64), np.ascontiguousarray(want, dtype=np.float64)
    assert got.shape == want.shape, (name, got.shape, want.shape)
    differ = np.flatnonzero(got.view(np.uint64) != want.view(np.uint64))
    assert differ.size == 0, (f"{name}: {differ.size} of {got.size} values differ, first at flat index {differ[0]}: "
                              f"{got.flat[differ[0]]!r} != {want.flat[differ[0]]!r}")


def _without_seconds(state):
    # Wall-clock time per iteration: the only field of a search's state that no seed decides.
    return dict(state, history=[{k: v for k, v in row.items() if k != "seconds"} for row in state["history"]])


def assert_checkpoint_matches(path, search):
    """The checkpoint an optimizer wrote at ``path`` at its end holds ``search``'s configuration and state
    (the swarm's arrays and generator, the evaluators' counters, the whole history) exactly: every float as
    the same double (JSON keeps them exact), ``seconds`` left out."""
    from mcsps_ros.recording import checkpoint

    doc = checkpoint.read(path)
    assert checkpoint.differences(doc["configuration"], search.configuration()) == []
    want = json.loads(json.dumps(search.state()))
    assert len(doc["state"]["history"]) == len(want["history"]), (doc["state"]["history"], want["history"])
    for got_row, want_row in zip(_without_seconds(doc["state"])["history"], _without_seconds(want)["history"]):
        assert got_row == want_row, (got_row, want_row)
    assert _without_seconds(doc["state"]) == _without_seconds(want)
    return doc


def assert_best_policy_recording(path, problem, position=None, metadata=None):
    """Read the optimizer's MCAP at ``path`` back and check what it holds: one policy (``position`` bit for bit
    if given), the ``metadata`` given (each value exactly), and episodes 0.. of that policy under the recorded
    key, each equal bit for bit to the batch kernels' rollout (steps, return, states, commands, rewards)."""
    from mcsps_ros.recording.bag import read_recording

    recording = read_recording(path)
    assert recording.metadata["benchmark"] == problem.name and recording.metadata["recorded_by"] == "optimizer"
    for name, value in (metadata or {}).items():
        assert recording.metadata[name] == value, (name, recording.metadata[name], value)
    assert len(recording.policies) == 1
    params = np.asarray(recording.policies[0])
    if position is not None:
        assert_bits_equal(params, position, "policy")
    key, n = recording.metadata["key"], recording.metadata["episodes"]
    assert n >= 1 and [(e.key, e.episode, e.complete) for e in recording.episodes] == [(key, m, True)
                                                                                        for m in range(n)]
    batch = problem.rollout(params[None, :], np.arange(n)[None, :], key, record=True)
    for m, e in enumerate(recording.episodes):
        t = int(batch.steps[0, m])
        assert e.steps == t, (m, e.steps, t)
        assert_bits_equal(e.params, params, f"episode {m} policy")
        assert_bits_equal(e.total, batch.totals[0, m], f"episode {m} return")
        assert_bits_equal(e.states, batch.states[0, m, :t + 1], f"episode {m} states")
        for name in ("commands", "applied", "rewards"):
            assert_bits_equal(getattr(e, name), getattr(batch, name)[0, m, :t], f"episode {m} {name}")
    return recording
