"""Test-run isolation: a ROS domain of its own, localhost-only discovery, logs in a temp dir.

Set before any test imports rclpy or starts a node process, so every
process a test starts inherits them (tests may run side by side). The domain
id is locked for the whole pytest process (``domain_lock``): no concurrent run
can get the same one. ``MCSPS_TEST_DOMAIN_ID`` asks for a given id (locked too).
"""

import os
import signal
import tempfile

import pytest

import domain_lock

try:
    _wanted = os.environ.get("MCSPS_TEST_DOMAIN_ID")
    # The descriptor stays open (the lock held) until this process exits.
    DOMAIN_ID, _DOMAIN_LOCK_FD = domain_lock.acquire(wanted=None if _wanted is None else int(_wanted))
except (domain_lock.NoFreeDomain, ValueError) as exc:
    raise pytest.UsageError(f"tests/conftest.py: {exc}") from None
os.environ["ROS_DOMAIN_ID"] = str(DOMAIN_ID)
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
os.environ.setdefault("ROS_LOG_DIR", tempfile.mkdtemp(prefix="mcsps_ros_log_"))

# Started as a background job of a non-interactive shell, pytest has SIGINT ignored and every child
# would inherit that (a new session does not undo it). The tests stop children with SIGINT, as a
# terminal's Ctrl-C would: a handler of our own is reset to the default in each child at exec.
if signal.getsignal(signal.SIGINT) == signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)


def _descendants(root):
    """Pids of every living descendant of ``root`` (from /proc; empty where there is none)."""
    children = {}
    for entry in os.listdir("/proc") if os.path.isdir("/proc") else ():
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat") as f:
                    ppid = int(f.read().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue  # gone meanwhile
            children.setdefault(ppid, []).append(int(entry))
    found, todo = [], [root]
    while todo:
        for pid in children.get(todo.pop(), ()):
            found.append(pid)
            todo.append(pid)
    return found


def _kill_descendants():
    # Nodes run in sessions of their own, so a signal to pytest does not reach them: a killed run would
    # leave them publishing on its domain (and /clock) for whichever run takes that domain id next.
    for pid in _descendants(os.getpid()):
        try:
            os.kill(pid, signal.SIGKILL)
        except OSError:
            pass


def _terminated(signum, frame):
    _kill_descendants()
    signal.signal(signum, signal.SIG_DFL)
    os.kill(os.getpid(), signum)


for _sig in (signal.SIGTERM, signal.SIGHUP):
    signal.signal(_sig, _terminated)


def pytest_unconfigure(config):
    """Whatever a test left running (it should not) ends with the run."""
    _kill_descendants()


@pytest.fixture(scope="session")
def ros():
    """rclpy for the whole run (a :class:`ros_helpers.RosEnv`): one context, so one DDS participant in this process.

    Fast DDS can deadlock when two participants of one process discover each other (its intraprocess
    path takes their locks in opposite orders: eProsima/Fast-DDS#1016, #6193); seen here as a test run
    hung inside ``Node()``. Per-module contexts left such participants alive side by side.
    """
    import rclpy
    from ros_helpers import RosEnv

    env = RosEnv()
    try:
        yield env
    finally:
        rclpy.try_shutdown(context=env.context)


@pytest.fixture(scope="session")
def pumping_policy():
    """Mountain-car parameters that push the way the car moves: the goal in 80-170 steps.

    (The features of the low / high velocity centre favour the actions -1 / +1.)
    """
    import numpy as np

    q = np.zeros(30)
    for i0 in range(3):
        q[1 + 3 * i0] = 50.0
        q[21 + 3 * i0 + 2] = 50.0
    return q


@pytest.fixture(scope="session")
def balancing_policy():
    """Pendulum parameters that balance for thousands of steps, from a short seeded search."""
    from mcsps_ros.core.problems import make_problem
    from mcsps_ros.core.search import MonteCarloSwarmPolicySearch

    search = MonteCarloSwarmPolicySearch(make_problem("pendulum"), seed=0, retest_trajectories=100)
    search.run(200, callback=lambda record: record.best_metric < 2990)
    position, _ = search.best()
    return position
