"""Test runs side by side and killed: each xdist worker has a ROS domain, log folder and tmp_path of its own, and
a run killed with SIGKILL (pytest itself or one xdist worker) leaves none of the processes it started.

For the second, a small inner test run (this directory's conftest.py, as a plugin) starts what the suite's tests start: a
node through ros_helpers (in a session of its own), a process of the test's own, and an orphan (a grandchild
whose parent has exited, in a session of its own). It writes their pids and blocks; this test kills the
inner pytest (or its xdist worker) with SIGKILL and waits until every one of them is gone. Nothing can
catch SIGKILL: the node goes by its parent-death signal, the others by the run's reaper.
"""

import json
import os
import signal
import subprocess
import sys
import time

import pytest

from ros_helpers import die_with_parent

pytestmark = pytest.mark.ros  # starts ROS node processes

TESTS_DIR = os.path.dirname(os.path.abspath(__file__))
TIMEOUT = 120.0

INNER = '''
import json, os, subprocess, sys, threading

from ros_helpers import start_node, unique_namespace

SLEEPER = [sys.executable, "-c", "import threading; threading.Event().wait()"]
ORPHAN = [sys.executable, "-c", "import subprocess, sys; p = subprocess.Popen(%r, start_new_session=True); "
                               "print(p.pid, flush=True)" % (SLEEPER,)]


def test_starts_processes_then_blocks():
    node = start_node("simulator", unique_namespace(), "-p", "mode:=lockstep")
    own = subprocess.Popen(SLEEPER, start_new_session=True)
    parent = subprocess.Popen(ORPHAN, stdout=subprocess.PIPE, text=True)
    orphan = int(parent.stdout.readline())
    parent.wait()
    pids = {"pytest": os.getpid(), "node": node.pid, "own": own.pid, "orphan": orphan}
    with open(os.environ["INNER_PIDS"] + ".part", "w") as f:
        json.dump(pids, f)
    os.replace(os.environ["INNER_PIDS"] + ".part", os.environ["INNER_PIDS"])
    threading.Event().wait()   # until killed


def test_keeps_the_controller_busy():
    # With xdist: run by the worker that replaces the killed one, so the controller (whose own reaper
    # would end everything) outlives the check of what the killed worker left.
    threading.Event().wait()
'''


ISOLATION = '''
import json, os


def test_records_where_it_runs(tmp_path):
    record = {"worker": os.environ.get("PYTEST_XDIST_WORKER"), "pid": os.getpid(),
              "domain": os.environ["ROS_DOMAIN_ID"], "log_dir": os.environ["ROS_LOG_DIR"], "tmp_path": str(tmp_path),
              "log_dir_exists": os.path.isdir(os.environ["ROS_LOG_DIR"]),
              "tokens": os.environ["MCSPS_TEST_RUN_TOKENS"].split(":")}
    with open(os.path.join(os.environ["INNER_OUT"], f"{record['worker']}.json"), "w") as f:
        json.dump(record, f)
'''


def inner_run(tmp_path, source, *args, **env):
    """``(command, environment)`` of a pytest run of the test module ``source`` with this folder's conftest.py
    (as a plugin), none of this project's pytest settings, and ``env`` added to the environment."""
    (tmp_path / "test_inner.py").write_text(source)
    (tmp_path / "pytest.ini").write_text("[pytest]\n")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [TESTS_DIR, os.environ.get("PYTHONPATH")])),
           "MCSPS_TEST_WARM": "0", **env}
    cmd = [sys.executable, "-m", "pytest", "-q", "-p", "conftest", "-c", str(tmp_path / "pytest.ini"), "--rootdir",
           str(tmp_path), "-p", "no:cacheprovider", *args, str(tmp_path / "test_inner.py")]
    return cmd, env


def test_every_xdist_worker_has_its_own_domain_log_folder_and_tmp_path(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    cmd, env = inner_run(tmp_path, ISOLATION, "-n", "3", "--dist", "each", INNER_OUT=str(out))
    done = subprocess.run(cmd, env=env, cwd=tmp_path, capture_output=True, text=True, timeout=300,
                          preexec_fn=die_with_parent())
    assert done.returncode == 0, done.stdout + done.stderr
    records = [json.loads(p.read_text()) for p in sorted(out.iterdir())]
    assert sorted(r["worker"] for r in records) == ["gw0", "gw1", "gw2"], records
    for field in ("pid", "domain", "log_dir", "tmp_path"):
        assert len({r[field] for r in records}) == 3, (field, records)
    assert os.environ["ROS_DOMAIN_ID"] not in {r["domain"] for r in records}  # nor this run's
    assert all(r["log_dir_exists"] and r["log_dir"] != os.environ["ROS_LOG_DIR"] for r in records), records
    # Every worker's processes carry the controller's token and its own: killing either ends them.
    assert len({r["tokens"][-2] for r in records}) == 1 and len({r["tokens"][-1] for r in records}) == 3, records


def start_time(pid):
    """``(state, start time in clock ticks)`` of process ``pid``, or ``None`` if there is none."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None
    return fields[0], int(fields[19])


def alive(pid, started):
    """Whether ``pid`` is still the process that had start time ``started`` (a zombie counts as gone)."""
    now = start_time(pid)
    return now is not None and now[1] == started and now[0] not in "ZX"


def describe(pid):
    try:
        with open(f"/proc/{pid}/status") as f:
            status = dict(line.split(":", 1) for line in f.read().splitlines() if ":" in line)
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            cmdline = f.read().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return f"{pid}: gone"
    return f"{pid} ({status['State'].strip()}, parent {status['PPid'].strip()}): {cmdline[:120]}"


def wait_until(condition, timeout, what):
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, what() if callable(what) else what
        time.sleep(0.05)  # polling /proc and a file: the wait ends on the event, the deadline bounds a hang


@pytest.mark.parametrize("victim", ["pytest", "xdist worker"])
def test_a_killed_run_leaves_no_process_behind(tmp_path, victim):
    pids_file = tmp_path / "pids.json"
    workers = ["-n", "1", "--max-worker-restart", "1"] if victim == "xdist worker" else ["-n", "0"]
    cmd, env = inner_run(tmp_path, INNER, *workers, INNER_PIDS=str(pids_file))
    with open(tmp_path / "inner.log", "w") as log:
        inner = subprocess.Popen(cmd, env=env, cwd=tmp_path, stdout=log, stderr=subprocess.STDOUT,
                                 start_new_session=True, preexec_fn=die_with_parent())
    try:
        wait_until(lambda: pids_file.exists() or inner.poll() is not None, TIMEOUT, "no pids file")
        assert pids_file.exists(), (tmp_path / "inner.log").read_text()
        pids = json.loads(pids_file.read_text())
        started = {name: start_time(pid) for name, pid in pids.items()}
        assert all(s is not None for s in started.values()), started
        assert (pids["pytest"] == inner.pid) == (victim == "pytest")
        os.kill(pids["pytest"], signal.SIGKILL)
        left = lambda: [name for name in ("node", "own", "orphan") if alive(pids[name], started[name][1])]  # noqa: E731
        wait_until(lambda: not left(), TIMEOUT, lambda: f"still running {TIMEOUT:.0f} s after the SIGKILL: "
                                                        f"{[describe(pids[name]) for name in left()]}")
        if victim == "xdist worker":  # gone by the worker's own means, not by the end of the whole run
            assert inner.poll() is None, (tmp_path / "inner.log").read_text()
    finally:
        if inner.poll() is None:
            inner.kill()
        inner.wait(timeout=60)
