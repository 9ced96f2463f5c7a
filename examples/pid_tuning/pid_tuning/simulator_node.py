"""``motor_simulator``: the DC motor of motor.py as a ROS 2 node, one step per command (lockstep).

Parameters
    seed (int, >= 0, default 0)            the episode's random load; read at each ``reset``
    episode_steps (int, >= 1, default 150) steps per episode; read at each ``reset``
    dt (double, s, default 0.01)           the step; read-only after start
    publish_clock (bool, default false)    publish /clock (rosgraph_msgs/Clock) with the episode's time

Service ``reset`` (std_srvs/srv/Trigger): starts an episode from the current ``seed`` at t = 0 and answers
success with a message naming the seed; then the first measurement is published. A reset while an episode
runs abandons it: no reward, return or done for the rest of it.

Topics (reliable, keep-last 10 (reward: 1000), relative to the node's namespace)
    measurement (sensor_msgs/JointState, out)  name ["motor", "motor_setpoint"], velocity [w, w_ref] [rad/s],
        position [theta, theta_ref] [rad], header.stamp = the time since the reset, k dt (0 at the reset).
        The set-point travels in the same message as the speed because ROS does not order messages of
        different topics: the controller gets each step's whole input at once.
    command (std_msgs/Float64, in)             the voltage for the step just measured [V]
    reward (std_msgs/Float64, out)             the step's reward (motor.py)
    episode_return (std_msgs/Float64, out)     at the end: the float64 sum of the rewards, from 0.0 in order
    done (std_msgs/Bool, out)                  at the end: true
    /clock (rosgraph_msgs/Clock, out)          with publish_clock: k dt with each measurement and at the end
        (a global name, remappable; it goes back to 0 at each reset)

Lockstep: after measurement k the node waits for exactly one command, applies it for one step, publishes
the reward and measurement k + 1; after the last step it publishes the last reward, then episode_return and
done, and no further measurement. A command that comes when none is awaited is ignored (logged at debug); a
non-finite one is logged and applied as 0 V.

After a reset that abandons an episode, the controller's answer to the abandoned step may still be on its
way, and a bare Float64 cannot say which measurement it answers: the node waits for that answer (up to
STALE_ANSWER_WAIT seconds), drops it, and only then publishes the new episode's first measurement.
"""

import math
import sys

from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Bool, Float64
from std_srvs.srv import Trigger

from .motor import DT, EPISODE_STEPS, Motor
from .spinning import run

QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE,
                 durability=DurabilityPolicy.VOLATILE)
# The rewards come at the lockstep's pace, far faster than a listener's pace when it lags for a moment, and a
# reliable writer drops what is older than its depth even if unread: deep enough for whole episodes.
REWARD_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000, reliability=ReliabilityPolicy.RELIABLE,
                        durability=DurabilityPolicy.VOLATILE)
JOINT_NAMES = ["motor", "motor_setpoint"]
STALE_ANSWER_WAIT = 1.0   # s: how long a reset that abandons an episode waits for the abandoned step's answer
SEED_MAX = 2 ** 63 - 1    # the largest ROS integer parameter


class MotorSimulator(Node):
    """The node of the module docstring: one Motor, stepped once per awaited command."""

    def __init__(self):
        super().__init__("motor_simulator")
        self.declare_parameter("seed", 0, ParameterDescriptor(
            description="seed of the episode's random load torque, read at each reset",
            integer_range=[IntegerRange(from_value=0, to_value=SEED_MAX, step=1)]))
        self.declare_parameter("episode_steps", EPISODE_STEPS, ParameterDescriptor(
            description="steps per episode, read at each reset",
            integer_range=[IntegerRange(from_value=1, to_value=1_000_000, step=1)]))
        self.declare_parameter("dt", DT, ParameterDescriptor(
            description="the step [s]", read_only=True,
            floating_point_range=[FloatingPointRange(from_value=1e-4, to_value=1.0, step=0.0)]))
        self.declare_parameter("publish_clock", False, ParameterDescriptor(
            description="publish /clock with the episode's time at every step"))
        self.motor = Motor(self.get_parameter("dt").value)
        self.awaiting_command = False     # measurement k published, its command not yet applied
        self.stale_answer_pending = False  # an abandoned step's command may still arrive
        self.start_pending = False         # reset answered, its first measurement not yet published
        self.total = 0.0

        self.measurement_pub = self.create_publisher(JointState, "measurement", QOS)
        self.reward_pub = self.create_publisher(Float64, "reward", REWARD_QOS)
        self.return_pub = self.create_publisher(Float64, "episode_return", QOS)
        self.done_pub = self.create_publisher(Bool, "done", QOS)
        self.clock_pub = self.create_publisher(Clock, "/clock", QOS)
        self.create_subscription(Float64, "command", self.on_command, QOS)
        self.create_service(Trigger, "reset", self.on_reset)
        # Publishes an episode's first measurement once the reset's answer has gone out (the executor runs it
        # after the service callback has returned and its response has been sent).
        self.start_timer = self.create_timer(0.0, self.start_episode)
        self.start_timer.cancel()
        self.stale_timer = self.create_timer(STALE_ANSWER_WAIT, self.stale_answer_missing)
        self.stale_timer.cancel()
        self.get_logger().info(f"motor simulator ready: dt {self.motor.dt} s, waiting for a reset")

    def on_reset(self, request, response):
        seed = self.get_parameter("seed").value
        steps = self.get_parameter("episode_steps").value
        if self.awaiting_command:
            self.get_logger().info(f"episode abandoned at step {self.motor.k} of {self.motor.steps}")
            self.awaiting_command = False
            self.stale_answer_pending = True
            self.stale_timer.reset()
        self.motor.reset(seed, steps)
        self.total = 0.0
        self.start_pending = True
        if not self.stale_answer_pending:
            self.start_timer.reset()
        response.success = True
        response.message = f"episode of {steps} steps started with seed {seed}"
        return response

    def start_episode(self):
        self.start_timer.cancel()
        if self.start_pending:          # once per reset, however often the timer fired
            self.publish_measurement()

    def stale_answer_missing(self):
        self.stale_timer.cancel()
        if self.stale_answer_pending:
            self.get_logger().warning(f"no answer to the abandoned episode's last measurement within "
                                      f"{STALE_ANSWER_WAIT} s: starting the new episode")
            self.stale_answer_pending = False
            self.publish_measurement()

    def publish_measurement(self):
        m = self.motor
        msg = JointState()
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(m.time_ns, 1_000_000_000)
        msg.name = JOINT_NAMES
        msg.position = [m.angle, m.setpoint_angle]
        msg.velocity = [m.speed, m.setpoint_speed]
        self.publish_clock()
        self.awaiting_command = True
        self.start_pending = False
        self.measurement_pub.publish(msg)

    def publish_clock(self):
        """/clock at the episode's present time, if ``publish_clock`` is set (it goes back to 0 at each reset)."""
        if self.get_parameter("publish_clock").value:
            clock = Clock()
            clock.clock.sec, clock.clock.nanosec = divmod(self.motor.time_ns, 1_000_000_000)
            self.clock_pub.publish(clock)

    def on_command(self, msg):
        if self.stale_answer_pending:
            self.get_logger().debug("dropped the answer to the abandoned episode's last measurement")
            self.stale_answer_pending = False
            self.stale_timer.cancel()
            self.publish_measurement()
            return
        if not self.awaiting_command:
            self.get_logger().debug(f"command {msg.data!r} when none is awaited: ignored")
            return
        voltage = msg.data
        if not math.isfinite(voltage):
            self.get_logger().warning(f"non-finite command {voltage!r} at step {self.motor.k}: applied as 0 V",
                                      throttle_duration_sec=5.0)
            voltage = 0.0
        reward = self.motor.step(voltage)
        self.total += reward
        self.reward_pub.publish(Float64(data=reward))
        if self.motor.done:
            self.awaiting_command = False
            self.return_pub.publish(Float64(data=self.total))
            self.done_pub.publish(Bool(data=True))
            self.publish_clock()
        else:
            self.publish_measurement()


def main(args=None):
    return run(MotorSimulator, "motor_simulator", args)


if __name__ == "__main__":
    sys.exit(main())
