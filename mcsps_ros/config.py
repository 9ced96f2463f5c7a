"""Node parameters: one schema for the YAML files in ``config/`` and for the nodes (no ROS import).

Each node (``optimizer``, ``simulator``, ``controller``) declares exactly the
parameters listed in :data:`SCHEMA` under its name, plus the shared ones in
:data:`SHARED`. Params files use the standard ROS 2 layout::

    /**:                      # every node; each reads its own keys
      ros__parameters:
        benchmark: pendulum
        iterations: 200
    /**/optimizer:            # one node, in any namespace (such a block beats a -p override)
      ros__parameters:
        seed: 3

The shipped files use one ``/**`` block, so a later ``-p key:=value`` wins.

:func:`check_params_file` validates such a file before rclpy reads it, so a
malformed file, an unknown key or an out-of-range value stops the node with a
message that names the file, the key and the value; :func:`check_value`
applies the same rules to the values the node finally holds (``-p`` overrides
included). Nodes call :func:`params_files` on their command line to find the
files.
"""

import math
from dataclasses import dataclass
from typing import Any, Optional

import yaml

from .core.external import RESET_TYPES
from .core import plugins
from .core.problems import PROBLEMS
from .core.swarm import PERSONAL_BEST_MODES, UPDATES

TOPOLOGIES = ("von_neumann", "ring", "global")
EVALUATORS = ("batch", "ros", "external")
SIMULATOR_MODES = ("realtime", "lockstep")
# Parameters rclpy itself declares on every node (``ros2 param dump`` writes them), allowed in any block and
# on any command line: their values are rclpy's business. ``qos_overrides.<topic>.<entity>.<policy>`` names
# too (rclpy reads them when a publisher or subscription allows overrides).
ROS_BUILTIN = ("use_sim_time", "start_type_description_service")
ROS_BUILTIN_PREFIXES = ("qos_overrides.",)


def is_ros_builtin(name):
    """True for a parameter rclpy handles itself (:data:`ROS_BUILTIN`, ``qos_overrides.*``)."""
    return name in ROS_BUILTIN or name.startswith(ROS_BUILTIN_PREFIXES)
INT64_MAX = 2 ** 63 - 1


class ConfigError(ValueError):
    """A params file or parameter value the nodes refuse; the message names file, key and value."""


@dataclass(frozen=True)
class Param:
    """One parameter: ``kind`` in int/float/str/bool/float_list/str_list, a check, a default and its meaning.

    ``default`` may be a callable of the benchmark name (protocol values differ per benchmark).
    ``dynamic`` parameters may change while the node runs; the others are read-only.
    """

    kind: str
    default: Any
    doc: str
    low: Optional[float] = None
    high: Optional[float] = None
    choices: Optional[tuple] = None
    dynamic: bool = False
    # A value outside ``choices`` for which this returns True is good too, one for which it returns a string
    # is bad for that reason (the benchmark: an installed plug-in plant's name, or why its entry point fails).
    accept: Optional[Any] = None

    def default_for(self, benchmark):
        return self.default(benchmark) if callable(self.default) else self.default

    def problem(self, value):
        """Why ``value`` is not acceptable, or ``None``."""
        if self.kind == "int":
            if isinstance(value, bool) or not isinstance(value, int):
                return "must be an integer"
        elif self.kind == "float":
            if isinstance(value, bool) or not isinstance(value, float):
                # rclpy types the value from the YAML text: 1 is an integer, 1.0 a double.
                return "must be a floating-point number (write 1.0, not 1)"
            if not math.isfinite(value):
                return "must be finite"
        elif self.kind == "str":
            if not isinstance(value, str):
                return "must be a string"
        elif self.kind == "bool":
            if not isinstance(value, bool):
                return "must be true or false"
        elif self.kind == "str_list":
            if not isinstance(value, (list, tuple)) or not all(isinstance(v, str) and v for v in value):
                return "must be a list of non-empty strings"
            if len(set(value)) != len(value):
                return "must not name the same one twice"
        elif self.kind == "float_list":
            if not isinstance(value, (list, tuple)) or not value:
                return "must be a non-empty list of floating-point numbers"
            for i, v in enumerate(value):
                if isinstance(v, bool) or not isinstance(v, float):
                    return f"must be a list of floating-point numbers (entry {i} is {v!r}; write 1.0, not 1)"
                if not math.isfinite(v):
                    return f"must be finite (entry {i} is {v!r})"
        if self.choices is not None and value not in self.choices:
            accepted = self.accept(value) if self.accept is not None else False
            if accepted is True:
                return None
            if isinstance(accepted, str):  # why the value is not good after all
                return accepted
            more = " or an installed plug-in plant" if self.accept is not None else ""
            return f"must be one of {', '.join(self.choices)}{more}"
        if self.low is not None and value < self.low:
            return f"must be >= {self.low}"
        if self.high is not None and value > self.high:
            return f"must be <= {self.high}"
        return None


def _protocol(index):
    # (iterations, M, re-test, swarm size): the paper's per benchmark, or a plug-in plant's own.
    return lambda benchmark: plugins.protocol(benchmark)[index]


def _is_plugin(name):
    try:
        return plugins.find_plant(name) is not None
    except plugins.PluginError as exc:  # an entry point that fails to import, or a spec that is wrong
        return str(exc)


SHARED = {
    "benchmark": Param("str", "pendulum", "benchmark: pendulum, mountain_car, acrobot or an installed plug-in plant "
                       "(docs/own_plant.md)", choices=tuple(sorted(PROBLEMS)), accept=_is_plugin),
    "cpu": Param("int", -1, "pin the whole process (DDS threads included) to this CPU; -1: leave it to the OS. "
                 "A lockstep simulator, its controller and a ros-evaluator optimizer on one CPU run about 1.4x "
                 "faster: they work in turns, and on virtual machines waking a thread on an idle CPU is slow",
                 low=-1, high=4095),
}

SCHEMA = {
    "optimizer": {
        "seed": Param("int", 0, "run seed (swarm, training and re-test streams)", low=0, high=INT64_MAX),
        "iterations": Param("int", _protocol(0), "swarm sweeps (paper: pendulum 200, mountain car 50, acrobot 4000)",
                            low=0, high=10 ** 7),
        "trajectories": Param("int", _protocol(1), "M, fresh trajectories per fitness estimate (paper: 1 / 30 / 1)",
                              low=1, high=10 ** 6),
        "retest_trajectories": Param("int", _protocol(2), "fresh trajectories for re-testing the best, reporting "
                                     "only (paper: 500 / 1000 / 1)", low=1, high=10 ** 7),
        "swarm.size": Param("int", _protocol(3), "particles S (paper: 25 on a 5 x 5 grid)", low=1, high=10 ** 5),
        "swarm.topology": Param("str", "von_neumann", "informants: von_neumann (paper), ring or global",
                                choices=TOPOLOGIES),
        "swarm.update": Param("str", "asynchronous", "asynchronous (paper) or synchronous sweeps", choices=UPDATES),
        "swarm.personal_best": Param("str", "reestimate", "noisy problems: reestimate (paper), keep or average the "
                                     "personal best's estimate", choices=PERSONAL_BEST_MODES),
        "evaluator": Param("str", "batch", "batch: compiled rollouts in-process; ros: episodes through the "
                           "simulator and controller nodes in lockstep; external: tune the external.parameters "
                           "of any node against any episodic simulator (docs/tuning.md)", choices=EVALUATORS),
        "episode_timeout": Param("float", 5.0, "ros evaluator: seconds without a step (a reward) before the "
                                 "episode is declared failed; external: the longest an episode may take from the "
                                 "reset's answer to its end, and a service call to be answered (s)", low=0.01,
                                 high=3600.0),
        "pairs": Param("str_list", None, "ros evaluator: namespaces of the simulator/controller pairs to run "
                       "episodes on, one episode per free pair (e.g. [/mcsps/p0, /mcsps/p1], as `fleet` starts "
                       "them); unset: the one pair in the optimizer's namespace. external: the namespaces of the "
                       "copies of the user's system, every external name taken inside each"),
        "startup_timeout": Param("float", 30.0, "ros and external evaluators: seconds to wait for the simulator "
                                 "and controller (the external nodes, services and topics) to appear (s)",
                                 low=0.1, high=3600.0),
        # The external evaluator (mcsps_ros/core/external.py, mcsps_ros/nodes/external_evaluator.py).
        "external.target_node": Param("str", "", "external: the node whose parameters are tuned (e.g. "
                                      "/pid_controller; relative names resolve in the optimizer's namespace)"),
        "external.parameters": Param("str_list", None, "external: the target's double parameters to tune, in "
                                     "order (e.g. [kp, ki, kd]); name[i] tunes element i of a double-array "
                                     "parameter"),
        "external.lower": Param("float_list", None, "external: the search box's lower bound, one per entry of "
                                "external.parameters; nothing below it is ever set"),
        "external.upper": Param("float_list", None, "external: the search box's upper bound, one per entry of "
                                "external.parameters; nothing above it is ever set"),
        "external.reset_service": Param("str", "", "external: the service that starts an episode (e.g. /reset)"),
        "external.reset_type": Param("str", "std_srvs/srv/Trigger", "external: the reset service's type",
                                     choices=RESET_TYPES),
        "external.seed_parameter": Param("str", "", "external: NODE:NAME of an integer parameter set to each "
                                         "episode's seed before its reset (e.g. /motor_simulator:seed); empty: "
                                         "none"),
        "external.reward_topic": Param("str", "", "external: std_msgs/msg/Float64 reward per step, summed in "
                                       "float64 from 0.0 in arrival order (set this or external.return_topic)"),
        "external.return_topic": Param("str", "", "external: std_msgs/msg/Float64 return, one per episode (set "
                                       "this or external.reward_topic)"),
        "external.episode_duration": Param("float", 0.0, "external: an episode ends this many seconds after its "
                                           "reset's answer, of /clock time with use_sim_time, else wall time (s; "
                                           "0: unset, set this or external.done_topic)", low=0.0, high=1e6),
        "external.done_topic": Param("str", "", "external: std_msgs/msg/Bool, true when the episode ends (set "
                                     "this or external.episode_duration)"),
        "external.apply_best": Param("bool", True, "external: at the end, set the best values on the target "
                                     "node(s)"),
        "bag_path": Param("str", "", "MCAP of the final best policy; empty: bags/<benchmark>_best_<seed>.mcap; "
                          "'none': no file"),
        "bag_episodes": Param("int", 3, "episodes of the final best policy recorded in the MCAP", low=1,
                              high=10 ** 4),
        "display_controller": Param("str", "controller", "controller node that gets each new best (relative names "
                                    "resolve in this namespace; empty: none); skipped when it is the ros "
                                    "evaluator's own controller"),
        "log_every": Param("int", 10, "log progress every N iterations (every progress message is published)",
                           low=1, high=10 ** 7),
        "checkpoint_path": Param("str", "", "checkpoint file (JSON) written every checkpoint_every iterations, at "
                                 "the end and on SIGINT/SIGTERM; if it exists at start, the run it holds continues "
                                 "(same configuration required, else exit 2); empty: no checkpoints"),
        "checkpoint_every": Param("int", 10, "iterations between two checkpoints", low=1, high=10 ** 7),
        "final_selection": Param("bool", True, "after the run, re-test the personal bests tied with (or close to) "
                                 "the best on fresh re-test trajectories; the final log line and the MCAP use the "
                                 "one that does best (false: the swarm's best, the paper's pick)"),
    },
    "simulator": {
        "mode": Param("str", "realtime", "realtime: wall-clock timer at the plant's dt, holds the last command; "
                      "lockstep: one step per command, publishes /clock", choices=SIMULATOR_MODES),
        "key": Param("int", 0, "realtime: rollout key of the episodes it plays (lockstep episodes come from the "
                     "reset topic)", low=0, high=INT64_MAX),
        "first_episode": Param("int", 0, "realtime: index of the first episode", low=0, high=INT64_MAX),
        "speed": Param("float", 1.0, "realtime: simulated seconds per wall-clock second", low=1e-3, high=1e3),
        "loop": Param("bool", True, "realtime: start the next episode when one ends"),
        "record_path": Param("str", "", "MCAP file the simulator records every step to (empty: none)"),
    },
    "controller": {
        "policy_parameters": Param("float_list", None, "policy parameters (pendulum and mountain car: 30, "
                                   "acrobot: 257); default all zeros; may be swapped at any time", dynamic=True),
    },
}

NODES = tuple(SCHEMA)


def known(node):
    """All parameters of ``node`` (shared ones included) as ``{name: Param}``."""
    return {**SHARED, **SCHEMA[node]}


def check_value(node, name, value, source):
    """Raise :class:`ConfigError` unless ``value`` is acceptable for ``node``'s parameter ``name``."""
    if is_ros_builtin(name):
        return
    spec = known(node).get(name)
    if spec is None:
        raise ConfigError(f"{source}: unknown parameter '{name}' = {value!r} for the {node} node; known: "
                          f"{', '.join(sorted(known(node)))}")
    why = spec.problem(value)
    if why:
        raise ConfigError(f"{source}: parameter '{name}' = {value!r} {why} ({spec.doc})")


def _flatten(tree, prefix=""):
    """Nested YAML dicts to ROS's dotted names: {"swarm": {"size": 5}} -> {"swarm.size": 5}."""
    out = {}
    for k, v in tree.items():
        name = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_flatten(v, name + "."))
        else:
            out[name] = v
    return out


def _block_nodes(pattern):
    """The node kinds a params-file block applies to: all for ``/**`` (or ``/**/*``), else the last name."""
    name = pattern.rstrip("/").split("/")[-1]
    if name in ("**", "*"):
        return NODES
    return (name,) if name in SCHEMA else ()


def check_params_file(path):
    """Validate a params file; return ``{node_kind: {name: value}}`` (blocks merged in file order).

    Raises :class:`ConfigError` naming the file, and the key and value at fault.
    """
    try:
        with open(path, encoding="utf-8") as f:
            data = yaml.safe_load(f)
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read params file: {exc.strerror}") from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: malformed YAML: {' '.join(str(exc).split())}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: a params file maps node names to 'ros__parameters' blocks, got "
                          f"{type(data).__name__}")
    values = {node: {} for node in NODES}
    for pattern, block in data.items():
        pattern = str(pattern)
        nodes = _block_nodes(pattern)
        if not nodes:
            raise ConfigError(f"{path}: unknown node '{pattern}'; blocks are '/**' or '/**/<node>' with <node> one "
                              f"of {', '.join(NODES)}")
        if not isinstance(block, dict) or set(block) != {"ros__parameters"} or not isinstance(
                block["ros__parameters"], dict):
            raise ConfigError(f"{path}: block '{pattern}' must hold exactly one 'ros__parameters:' mapping, got "
                              f"{block!r}")
        for name, value in _flatten(block["ros__parameters"]).items():
            source = f"{path} [{pattern}]"
            if len(nodes) > 1:
                # A '/**' block reaches every node: each key must belong to one of them.
                owners = [n for n in nodes if name in known(n) or is_ros_builtin(name)]
                if not owners:
                    raise ConfigError(f"{source}: unknown parameter '{name}' = {value!r}; known: "
                                      f"{', '.join(sorted(set().union(*(known(n) for n in NODES))))}")
                nodes_here = owners
            else:
                nodes_here = nodes
            for node in nodes_here:
                check_value(node, name, value, source)
                values[node][name] = value
    return values


def _ros_arg_values(argv, flags):
    """The values following any of ``flags`` inside the ``--ros-args`` sections of ``argv``."""
    values, in_ros, i = [], False, 0
    while i < len(argv):
        arg = argv[i]
        if arg == "--ros-args":
            in_ros = True
        elif arg == "--":
            in_ros = False
        elif in_ros and arg in flags and i + 1 < len(argv):
            values.append(argv[i + 1])
            i += 1
        i += 1
    return values


def non_ros_args(argv):
    """The arguments of ``argv[1:]`` outside its ``--ros-args`` sections (each ends at ``--`` or the end), as
    rclpy's ``remove_ros_args`` returns them, without running rcl's parser (which fails on a bad params file)."""
    out, in_ros = [], False
    for arg in argv[1:]:
        if arg == "--ros-args":
            in_ros = True
        elif arg == "--" and in_ros:
            in_ros = False
        elif not in_ros:
            out.append(arg)
    return out


def params_files(argv):
    """The ``--params-file`` arguments inside the ``--ros-args`` sections of ``argv``."""
    return _ros_arg_values(argv, ("--params-file",))


def override_names(argv):
    """Names set with ``-p name:=value`` / ``--param name:=value`` inside ``--ros-args`` sections."""
    return [value.split(":=", 1)[0] for value in _ros_arg_values(argv, ("-p", "--param"))]


def check_overrides(node, argv):
    """Raise :class:`ConfigError` for a ``-p`` override that ``node`` does not know (rclpy ignores them).

    ``node`` may be a kind without parameters of its own (the monitor, the bridge): then only rclpy's are
    accepted.
    """
    names = known(node) if node in SCHEMA else {}
    for name in override_names(argv):
        if name not in names and not is_ros_builtin(name):
            listed = f"known: {', '.join(sorted(names))}" if names else "it has no parameters of its own"
            raise ConfigError(f"command line: unknown parameter '{name}' for the {node} node; {listed}")


def check_params_files(argv):
    """Validate every params file named on ``argv``; raise :class:`ConfigError` on the first fault."""
    for path in params_files(argv):
        check_params_file(path)


ROS_TYPES = {"int": "integer", "float": "double", "str": "string", "bool": "bool", "float_list": "double array",
             "str_list": "string array"}


def describe(node):
    """The ``--help`` text of ``node``'s parameters, from the schema the nodes declare and check."""
    lines = []
    for name, spec in known(node).items():
        if callable(spec.default):
            default = ", ".join(f"{b} {spec.default(b)}" for b in sorted(PROBLEMS))
        elif spec.default is None:
            default = "set by the node (see its msg_docs page)"
        else:
            default = repr(spec.default) if isinstance(spec.default, str) else str(spec.default).lower() \
                if isinstance(spec.default, bool) else str(spec.default)
        limits = "" if spec.low is None and spec.high is None else f", {spec.low} .. {spec.high}"
        lines.append(f"  {name} ({ROS_TYPES[spec.kind]}{limits}; default {default}"
                     f"{'; may change while running' if spec.dynamic else ''})\n      {spec.doc}")
    return "\n".join(lines)


def defaults(node, benchmark):
    """``{name: default}`` of ``node``'s own parameters for ``benchmark`` (``None``: the node computes it)."""
    return {name: spec.default_for(benchmark) for name, spec in SCHEMA[node].items()}

