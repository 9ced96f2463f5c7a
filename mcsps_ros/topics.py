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
COMMAND = "command"             # sensor_msgs/msg/JointState: effort[0] = action in {-1, 0, 1} or torque (N m),
                                # header.frame_id = the tag of the state it answers (see COMMAND_JOINT)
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


def joints(benchmark):
    """The joint names of ``benchmark``'s JointState: :data:`JOINTS`'s, or for a plug-in plant
    (:mod:`mcsps_ros.core.plugins`) one joint per state component, named as the plug-in names it, whose
    position carries the component (no velocities). ``KeyError`` for a name that is neither."""
    if benchmark in JOINTS:
        return JOINTS[benchmark]
    from .core import plugins  # the plug-ins are looked up only for a name that is not built in

    plant = plugins.find_plant(benchmark)
    if plant is None:
        raise KeyError(benchmark)
    return tuple(plant.state_names)


def velocity_count(benchmark):
    """How many velocities ``benchmark``'s JointState carries: one per joint for the built-ins, none for a plug-in."""
    return len(JOINTS[benchmark]) if benchmark in JOINTS else 0


def state_to_joints(benchmark, state):
    """Split a plant state into (positions, velocities) for a JointState."""
    if benchmark not in JOINTS:  # a plug-in plant: every component a position
        return [float(v) for v in state], []
    n = len(JOINTS[benchmark])
    return [float(v) for v in state[:n]], [float(v) for v in state[n:2 * n]]


def joints_to_state(positions, velocities):
    """Inverse of :func:`state_to_joints`: the plant state as a flat list."""
    return [float(v) for v in positions] + [float(v) for v in velocities]


# The joint a command acts on (its only name entry): the pendulum's cart pushes the pole, the car's engine
# drives the car, the acrobot's motor sits at the elbow.
COMMAND_JOINT = {"pendulum": "pole", "mountain_car": "car", "acrobot": "elbow"}
PLUGIN_COMMAND_JOINT = "command"  # a plug-in plant's command joint


def command_joint(benchmark):
    """The name of ``benchmark``'s command joint (:data:`COMMAND_JOINT`, or :data:`PLUGIN_COMMAND_JOINT`)."""
    return COMMAND_JOINT.get(benchmark, PLUGIN_COMMAND_JOINT)

# Anyone -> simulator: start a seeded episode (std_msgs/msg/UInt64MultiArray, data = [key, episode] or
# [key, episode, request]; the simulator echoes ``request`` in that episode's events).
RESET = "reset"
# Parameter of the controller that holds the policy (double array); set it with SetParameters.
POLICY_PARAMETER = "policy_parameters"

# A state carries the seed and step it belongs to in its header.frame_id, so a
# controller in another process draws its action toss for exactly that
# (key, episode, step) whatever the delivery timing: "mcsps:<key>:<episode>:<step>"
# with ":final" appended on the last state of an episode (no command is expected).
# A command carries the tag of the state it answers (never ":final"), so the
# simulator applies it to that step only.
STATE_TAG_PREFIX = "mcsps"
TAG_MAX = 2 ** 63 - 1   # keys and episode indices are 63-bit (the generator's counters); steps too


def state_tag(key, episode, step, final=False):
    """The ``header.frame_id`` of the state at ``step`` of ``episode`` under rollout ``key``."""
    tag = f"{STATE_TAG_PREFIX}:{int(key)}:{int(episode)}:{int(step)}"
    return tag + ":final" if final else tag


def parse_state_tag(frame_id):
    """``(key, episode, step, final)`` of a :func:`state_tag`; ``None`` for a foreign (untagged) frame_id.

    A frame_id that starts with ``mcsps:`` but is not a valid tag (missing or
    extra fields, signs, numbers above :data:`TAG_MAX`) raises ``ValueError``
    naming the problem: it claims to be a tag, so it is never read as none.
    """
    if not frame_id.startswith(STATE_TAG_PREFIX + ":"):
        return None
    parts = frame_id.split(":")
    final = len(parts) == 5 and parts[4] == "final"
    if len(parts) != 4 and not final:
        raise ValueError(f"state tag {frame_id[:80]!r} is not mcsps:<key>:<episode>:<step>[:final]")
    numbers = parts[1:4]
    # isdigit() alone accepts other scripts' digits; int() of those too. Plain ASCII only.
    if not all(n.isascii() and n.isdigit() for n in numbers):
        raise ValueError(f"state tag {frame_id[:80]!r}: key, episode and step must be non-negative integers")
    values = [int(n) if len(n) <= 19 else TAG_MAX + 1 for n in numbers]  # 19 digits hold 2**63
    if max(values) > TAG_MAX:
        raise ValueError(f"state tag {frame_id[:80]!r}: numbers must be below 2**63")
    return values[0], values[1], values[2], final
