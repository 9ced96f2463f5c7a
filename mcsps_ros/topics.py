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


# Anyone -> simulator: start a seeded episode (std_msgs/msg/UInt64MultiArray, data = [key, episode]).
RESET = "reset"
# Parameter of the controller that holds the policy (double array); set it with SetParameters.
POLICY_PARAMETER = "policy_parameters"

# A state carries the seed and step it belongs to in its header.frame_id, so a
# controller in another process draws its action toss for exactly that
# (key, episode, step) whatever the delivery timing: "mcsps:<key>:<episode>:<step>"
# with ":final" appended on the last state of an episode (no command is expected).
STATE_TAG_PREFIX = "mcsps"


def state_tag(key, episode, step, final=False):
    """The ``header.frame_id`` of the state at ``step`` of ``episode`` under rollout ``key``."""
    tag = f"{STATE_TAG_PREFIX}:{int(key)}:{int(episode)}:{int(step)}"
    return tag + ":final" if final else tag


def parse_state_tag(frame_id):
    """``(key, episode, step, final)`` from a :func:`state_tag`, or ``None`` for a foreign frame_id."""
    parts = frame_id.split(":")
    if len(parts) not in (4, 5) or parts[0] != STATE_TAG_PREFIX or (len(parts) == 5 and parts[4] != "final"):
        return None
    try:
        return int(parts[1]), int(parts[2]), int(parts[3]), len(parts) == 5
    except ValueError:
        return None
