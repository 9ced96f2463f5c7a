"""``pid_controller``: the PID law of pid.py as a ROS 2 node, one command per measurement.

Parameters (doubles; rclpy itself refuses a value outside the range, so a tuner can never set one)
    kp (V s/rad, [0, 10], default 0.2)    proportional gain
    ki (V/rad, [0, 100], default 2.0)     integral gain
    kd (V s^2/rad, [0, 0.1], default 0)   derivative gain (on the measurement)
    output_limit (V, [0.1, 100], default 12)   the command is clamped to +-output_limit

Gains and limit take effect at the start of the next episode (a measurement stamped 0), so an episode runs
with one set of gains from start to end whenever they are changed.

Topics (reliable, keep-last 10, relative to the node's namespace)
    measurement (sensor_msgs/JointState, in)   entries "motor" (the speed, velocity [rad/s]) and
        "motor_setpoint" (the set-point, velocity [rad/s]); header.stamp the time since the episode's start
    command (std_msgs/Float64, out)            the voltage [V], one per accepted measurement

The sample interval is the difference of consecutive stamps (integer nanoseconds, so it is exact and the
controller needs no dt of its own); a measurement stamped 0 starts an episode: the PID forgets its past.
A measurement that is malformed (names, array lengths, non-finite values), not later than the previous one,
or of an episode whose start this node did not see is logged and not answered.
"""

import math
import sys

from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rcl_interfaces.msg import FloatingPointRange, ParameterDescriptor
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64

from .episode import DEFAULT_GAINS, OUTPUT_LIMIT
from .pid import PID, sample_interval
from .spinning import run

QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE,
                 durability=DurabilityPolicy.VOLATILE)
# name: (default, lowest, highest, description)
PARAMETERS = {
    "kp": (DEFAULT_GAINS[0], 0.0, 10.0, "proportional gain [V s/rad]"),
    "ki": (DEFAULT_GAINS[1], 0.0, 100.0, "integral gain [V/rad]"),
    "kd": (DEFAULT_GAINS[2], 0.0, 0.1, "derivative gain, on the measured speed [V s^2/rad]"),
    "output_limit": (OUTPUT_LIMIT, 0.1, 100.0, "the command is clamped to +-output_limit [V]"),
}
WARN_EVERY = 5.0   # s: the least time between two warnings about dropped measurements


class PidController(Node):
    """The node of the module docstring: one PID, answering each measurement with a command."""

    def __init__(self):
        super().__init__("pid_controller")
        for name, (default, low, high, doc) in PARAMETERS.items():
            self.declare_parameter(name, default, ParameterDescriptor(
                description=f"{doc}; takes effect at the next episode's start",
                floating_point_range=[FloatingPointRange(from_value=low, to_value=high, step=0.0)]))
        self.pid = PID(*(self.get_parameter(name).value for name in ("kp", "ki", "kd", "output_limit")))
        self.previous_stamp = None   # ns of the last answered measurement; None before an episode's start
        self.command_pub = self.create_publisher(Float64, "command", QOS)
        self.create_subscription(JointState, "measurement", self.on_measurement, QOS)
        self.get_logger().info(f"PID controller ready: kp {self.pid.kp}, ki {self.pid.ki}, kd {self.pid.kd}")

    def drop(self, why):
        self.get_logger().warning(f"measurement dropped: {why}", throttle_duration_sec=WARN_EVERY)

    def on_measurement(self, msg):
        names = list(msg.name)
        try:
            speed = msg.velocity[names.index("motor")]
            setpoint = msg.velocity[names.index("motor_setpoint")]
        except (ValueError, IndexError):
            return self.drop(f"expected velocity entries 'motor' and 'motor_setpoint', got names {names} "
                             f"with {len(msg.velocity)} velocities")
        if not (math.isfinite(speed) and math.isfinite(setpoint)):
            return self.drop(f"non-finite speed {speed!r} or set-point {setpoint!r}")
        stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        if stamp == 0:
            self.start_episode()
            interval = 0.0
        elif self.previous_stamp is None:
            return self.drop(f"t = {stamp / 1e9} s of an episode whose start (t = 0) this controller did not see")
        elif stamp <= self.previous_stamp:
            return self.drop(f"t = {stamp / 1e9} s is not after the previous measurement's "
                             f"{self.previous_stamp / 1e9} s")
        else:
            interval = sample_interval(self.previous_stamp, stamp)
        self.previous_stamp = stamp
        self.command_pub.publish(Float64(data=self.pid.command(setpoint, speed, interval)))

    def start_episode(self):
        """The gains and limit as the parameters hold them now, and a PID without a past."""
        self.pid.kp, self.pid.ki, self.pid.kd, self.pid.output_limit = (
            self.get_parameter(name).value for name in ("kp", "ki", "kd", "output_limit"))
        self.pid.reset()


def main(args=None):
    return run(PidController, "pid_controller", args)


if __name__ == "__main__":
    sys.exit(main())
