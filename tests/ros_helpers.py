"""Shared helpers for the node tests: node processes, a probe node, spinning with deadlines.

Processes inherit ``os.environ`` unchanged (conftest.py has set the ROS
domain, localhost-only discovery and the log folder) and run in their own
session so a signal reaches only them. Every wait has a deadline.
"""

import os
import signal
import subprocess
import sys
import time
import uuid
import warnings

import rclpy
from rclpy.experimental import EventsExecutor
from rclpy.node import Node

from mcsps_ros.nodes.common import STREAM_QOS, spin_until
from mcsps_ros.nodes.ros_evaluator import ResentCall

__all__ = ["unique_namespace", "start_node", "stop", "through_clean_up_bound", "Probe", "spin_until", "STREAM_QOS",
           "run_node_cmd", "output", "RosEnv", "call_service"]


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
    proc = subprocess.Popen(cmd, env=os.environ.copy(), stdout=out, stderr=err, cwd=cwd, start_new_session=True)
    proc.log_dir = log_dir
    proc.node_name = name
    proc.log_stem = stem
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
                          text=True, timeout=timeout, cwd=cwd)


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
