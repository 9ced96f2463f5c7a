"""Names and message types of the package's ROS interface (no ROS import here).

All names are relative, so they sit under the node's namespace (default
``/mcsps``) and can be remapped; several simulator/controller pairs run side
by side in different namespaces. ``msg_docs/`` documents each one.
"""

DEFAULT_NAMESPACE = "/mcsps"

# Simulator -> world
STATE = "state"                 # sensor_msgs/msg/JointState: one joint per state pair (see JOINTS)
APPLIED = "applied"             # std_msgs/msg/Float64: force (N) / thrust / torque (N m) actually applied
REWARD = "reward"               # std_msgs/msg/Float64: reward of the step just taken
EPISODE = "episode"             # std_msgs/msg/String: JSON {"event": "start"|"end", "episode", "key", ...}
CLOCK = "/clock"                # rosgraph_msgs/msg/Clock (lockstep mode), always global
# Controller -> simulator
COMMAND = "command"             # std_msgs/msg/Float64: action in {-1, 0, 1} or torque (N m)
# Optimizer -> world
PROGRESS = "progress"           # std_msgs/msg/Float64MultiArray: PROGRESS_FIELDS
SWARM_FITNESS = "swarm_fitness"  # std_msgs/msg/Float64MultiArray: stored estimate of each personal best
BEST_POLICY = "best_policy"     # std_msgs/msg/Float64MultiArray, transient_local (latched)

PROGRESS_FIELDS = ("iteration", "best_estimate", "best_metric", "trajectories_used", "seconds")

# JointState layout per benchmark: joint names; position and velocity carry the state.
JOINTS = {
    "pendulum": ("pole",),                     # position theta (rad), velocity theta_dot (rad/s)
    "mountain_car": ("car",),                  # position x, velocity x_dot (per step)
    "acrobot": ("shoulder", "elbow"),          # positions th1, th2 (rad), velocities (rad/s)
}


def state_to_joints(benchmark, state):
    """Split a plant state into (positions, velocities) for a JointState."""
    n = len(JOINTS[benchmark])
    return [float(v) for v in state[:n]], [float(v) for v in state[n:2 * n]]


def joints_to_state(positions, velocities):
    """Inverse of :func:`state_to_joints`: the plant state as a flat list."""
    return [float(v) for v in positions] + [float(v) for v in velocities]
