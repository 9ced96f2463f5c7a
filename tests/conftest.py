"""Test-run isolation: a ROS domain of its own, localhost-only discovery, logs in a temp dir.

Set before any test imports rclpy or starts a node process, so every
process a test starts inherits them (tests may run side by side).
"""

import os
import tempfile

os.environ["ROS_DOMAIN_ID"] = os.environ.get("MCSPS_TEST_DOMAIN_ID", str(1 + os.getpid() % 100))
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
os.environ.setdefault("ROS_LOG_DIR", tempfile.mkdtemp(prefix="mcsps_ros_log_"))
