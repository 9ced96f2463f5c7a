"""Test-run isolation: a ROS domain of its own, localhost-only discovery, logs in a temp dir.

Set before any test imports rclpy or starts a node process, so every
process a test starts inherits them (tests may run side by side).
"""

import os
import signal
import tempfile

import pytest

os.environ["ROS_DOMAIN_ID"] = os.environ.get("MCSPS_TEST_DOMAIN_ID", str(1 + os.getpid() % 100))
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
os.environ.setdefault("ROS_LOG_DIR", tempfile.mkdtemp(prefix="mcsps_ros_log_"))

# Started as a background job of a non-interactive shell, pytest has SIGINT ignored and every child
# would inherit that (a new session does not undo it). The tests stop children with SIGINT, as a
# terminal's Ctrl-C would: a handler of our own is reset to the default in each child at exec.
if signal.getsignal(signal.SIGINT) == signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)


@pytest.fixture(scope="session")
def balancing_policy():
    """Pendulum parameters that balance for thousands of steps, from a short seeded search."""
    from mcsps_ros.problems import make_problem
    from mcsps_ros.search import MonteCarloSwarmPolicySearch

    search = MonteCarloSwarmPolicySearch(make_problem("pendulum"), seed=0, retest_trajectories=100)
    search.run(200, callback=lambda record: record.best_metric < 2990)
    position, _ = search.best()
    return position
