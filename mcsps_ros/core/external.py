"""Tuning someone else's system: the ROS-free part of the optimizer's ``external`` evaluator.

The ``external`` evaluator tunes named double parameters of any ROS node (the
*target*, e.g. a PID controller's ``kp``, ``ki``, ``kd``) against any episodic
simulator: the swarm's position is the vector of those parameters, and a
position's fitness is the mean return of M episodes run with the parameters set
on the target. This module holds what does not need ROS, so it can be tested
and reused alone:

* :class:`ExternalTask`: the ``external.*`` parameters, checked together
  (one :class:`ValueError` line naming the problem);
* :func:`parse_parameter`: ``kp`` (a double parameter) or ``gains[2]`` (element 2
  of a double-array parameter);
* :func:`episode_seed`: the integer each episode's seed parameter is set to, a
  pure function of the stream's rollout key and the episode's index;
* :class:`ExternalProblem`: the search box as a problem of the core's search
  (:class:`~mcsps_ros.core.search.MonteCarloSwarmPolicySearch`), whose rollouts
  a runner supplies (through ROS in the node, any Python function in a test);
* :func:`target_values` and :func:`params_file_block`: the values a position sets
  on the target, and the params-file text a user pastes to keep them.
"""

import math
import re
from dataclasses import dataclass
from typing import Optional

import numpy as np

from .problems import Problem, Rollouts

# The score of an episode that could not be run with its parameters: the target refused them (its own
# validation, e.g. a FloatingPointRange) or the simulator published a non-finite reward or return. Finite,
# because the swarm takes finite estimates only, and far below any real return; a mean over up to 10**6
# such episodes (M) is still finite (-1e306), so a failed particle simply ranks last.
FAILED_RETURN = -1.0e300

RESET_TYPES = ("std_srvs/srv/Trigger", "std_srvs/srv/Empty")

# A ROS name: tokens of letters, digits and underscores (not starting with a digit), separated by '/', an
# optional leading '/' (absolute). A parameter name: the same tokens separated by '.'.
_TOKEN = r"[A-Za-z_][A-Za-z0-9_]*"
_ROS_NAME = re.compile(rf"/?{_TOKEN}(?:/{_TOKEN})*")
_PARAMETER = re.compile(rf"({_TOKEN}(?:\.{_TOKEN})*)(?:\[([0-9]+)\])?")

# The seed derivation: the core generator's counter hash (mcsps_ros.core.rng.stream_base) with a purpose of
# its own, so a seed never coincides with a draw of the built-in plants' streams.
PURPOSE_EXTERNAL_SEED = 32
SEED_BITS = 31  # seeds in [0, 2**31 - 1]: what a C int, numpy's default_rng and an IntegerRange all take
_MASK = (1 << 64) - 1
_GOLDEN = 0x9E3779B97F4A7C15
_MIX1 = 0xBF58476D1CE4E5B9
_MIX2 = 0x94D049BB133111EB
_EPISODE_STRIDE = 0xD1B54A32D192ED03


def _mix64(z):
    z = ((z ^ (z >> 30)) * _MIX1) & _MASK
    z = ((z ^ (z >> 27)) * _MIX2) & _MASK
    return z ^ (z >> 31)


def episode_seed(key, episode):
    """The seed of episode ``episode`` of the stream with rollout key ``key``: an int in [0, 2**31 - 1].

    The run seed gives one rollout key per stream (training, re-test; the final selection draws further
    episodes of the re-test stream), as for the built-in plants
    (:func:`~mcsps_ros.core.search.seed_streams`), and episodes are numbered in each stream in the order
    the search asks for them. So a seeded simulator replays the same history for the same run seed, on
    any number of copies. The value is the top 31 bits of
    ``stream_base(key, episode, PURPOSE_EXTERNAL_SEED)`` (SplitMix64, :mod:`mcsps_ros.core.rng`).
    """
    key, episode = int(key), int(episode)
    if not (0 <= key < 2 ** 64 and 0 <= episode < 2 ** 63):
        raise ValueError(f"episode seeds need a key in [0, 2**64) and an episode in [0, 2**63), got {key}, "
                         f"{episode}")
    z = _mix64(key ^ ((PURPOSE_EXTERNAL_SEED * _GOLDEN) & _MASK))
    z = _mix64((z + episode * _EPISODE_STRIDE) & _MASK)
    return z >> (64 - SEED_BITS)


@dataclass(frozen=True)
class TargetParameter:
    """One tuned value: the double parameter ``name``, or element ``index`` of the double-array ``name``."""

    name: str
    index: Optional[int] = None

    def __str__(self):
        return self.name if self.index is None else f"{self.name}[{self.index}]"


def parse_parameter(text):
    """``"kp"`` -> ``TargetParameter("kp")``; ``"gains[2]"`` -> ``TargetParameter("gains", 2)``.

    Parameter names are ROS's (letters, digits, underscores, dots between tokens); a ``ValueError``
    names anything else.
    """
    match = _PARAMETER.fullmatch(text) if isinstance(text, str) else None
    if match is None:
        raise ValueError(f"external.parameters: {text!r} is not a parameter name ('kp', 'pid.kp') or an "
                         f"element of a double-array parameter ('gains[0]')")
    return TargetParameter(match.group(1), None if match.group(2) is None else int(match.group(2)))


def parse_parameters(texts):
    """The :class:`TargetParameter` list of ``external.parameters``: at least one, none twice, and a name
    either a double (``kp``) or a double array (``gains[i]``), not both."""
    if not texts:
        raise ValueError("external.parameters is not set: name the target's double parameters to tune "
                         "(e.g. [kp, ki, kd], or gains[0] for an element of a double-array parameter)")
    parsed = [parse_parameter(t) for t in texts]
    seen = set()
    for p in parsed:
        if p in seen:
            raise ValueError(f"external.parameters names {p} twice")
        seen.add(p)
    scalars = {p.name for p in parsed if p.index is None}
    arrays = {p.name for p in parsed if p.index is not None}
    both = sorted(scalars & arrays)
    if both:
        raise ValueError(f"external.parameters uses {both[0]!r} both as a double and as a double array")
    return parsed


def check_box(n_parameters, lower, upper):
    """``(lower, upper)`` of the search box as float64 arrays: one entry per tuned parameter, finite,
    lower < upper in every entry; a ``ValueError`` line naming the first problem."""
    for what, values in (("external.lower", lower), ("external.upper", upper)):
        if values is None or len(values) == 0:
            raise ValueError(f"{what} is not set: give one bound per entry of external.parameters "
                             f"({n_parameters})")
        if len(values) != n_parameters:
            raise ValueError(f"{what} has {len(values)} entries, external.parameters has {n_parameters}")
        for i, v in enumerate(values):
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f"{what}[{i}] = {v!r} is not a finite number")
    lo, hi = np.array(lower, dtype=np.float64), np.array(upper, dtype=np.float64)
    bad = np.flatnonzero(~(lo < hi))
    if bad.size:
        i = int(bad[0])
        raise ValueError(f"external.lower[{i}] = {float(lo[i])!r} is not below external.upper[{i}] = "
                         f"{float(hi[i])!r}")
    return lo, hi


def check_ros_name(name, what):
    """``name`` if it is a ROS node, topic or service name (relative or absolute), else a ``ValueError``."""
    if not isinstance(name, str) or not _ROS_NAME.fullmatch(name):
        raise ValueError(f"{what} = {name!r} is not a ROS name (tokens of letters, digits and underscores "
                         f"separated by '/', e.g. /pid_controller)")
    return name


def parse_seed_parameter(text):
    """``"/motor_simulator:seed"`` -> ``("/motor_simulator", "seed")``; ``("", "")`` for an empty text."""
    if not text:
        return "", ""
    node, sep, name = text.rpartition(":")
    if not sep:
        raise ValueError(f"external.seed_parameter = {text!r} must be NODE:PARAMETER, e.g. /motor_simulator:seed")
    check_ros_name(node, "external.seed_parameter's node")
    parameter = parse_parameter(name)
    if parameter.index is not None:
        raise ValueError(f"external.seed_parameter = {text!r}: the seed is an integer parameter, not an array "
                         f"element")
    return node, name


@dataclass(frozen=True)
class ExternalTask:
    """The ``external.*`` parameters of the optimizer, checked (:meth:`from_values`)."""

    target_node: str
    parameters: tuple          # TargetParameter, in the order of the swarm's position
    lower: np.ndarray
    upper: np.ndarray
    reset_service: str
    reset_type: str
    seed_node: str             # "" if no seed parameter
    seed_name: str
    reward_topic: str          # exactly one of reward_topic, return_topic is set
    return_topic: str
    episode_duration: float    # exactly one of episode_duration (> 0), done_topic is set
    done_topic: str
    apply_best: bool

    @classmethod
    def from_values(cls, values):
        """From ``{"external.target_node": ..., ...}`` (the optimizer's parameters; missing keys: unset).
        A ``ValueError`` line names the first problem."""
        get = values.get
        target = get("external.target_node") or ""
        if not target:
            raise ValueError("external.target_node is not set: name the node whose parameters are tuned "
                             "(e.g. /pid_controller)")
        check_ros_name(target, "external.target_node")
        parameters = parse_parameters(list(get("external.parameters") or []))
        lower, upper = check_box(len(parameters), get("external.lower"), get("external.upper"))
        reset = get("external.reset_service") or ""
        if not reset:
            raise ValueError("external.reset_service is not set: name the service that starts an episode "
                             "(e.g. /reset)")
        check_ros_name(reset, "external.reset_service")
        reset_type = get("external.reset_type") or RESET_TYPES[0]
        if reset_type not in RESET_TYPES:
            raise ValueError(f"external.reset_type = {reset_type!r} must be one of {', '.join(RESET_TYPES)}")
        seed_node, seed_name = parse_seed_parameter(get("external.seed_parameter") or "")
        reward, ret = get("external.reward_topic") or "", get("external.return_topic") or ""
        if bool(reward) == bool(ret):
            raise ValueError("set exactly one of external.reward_topic (std_msgs/msg/Float64 per step, summed) and "
                             "external.return_topic (one std_msgs/msg/Float64 per episode)"
                             + (f"; both are set ({reward}, {ret})" if reward else "; neither is set"))
        for name, topic in (("external.reward_topic", reward), ("external.return_topic", ret)):
            if topic:
                check_ros_name(topic, name)
        duration, done = float(get("external.episode_duration") or 0.0), get("external.done_topic") or ""
        if not (math.isfinite(duration) and duration >= 0.0):
            raise ValueError(f"external.episode_duration = {duration!r} must be a finite number of seconds >= 0")
        if (duration > 0.0) == bool(done):
            raise ValueError("set exactly one of external.episode_duration (seconds per episode) and "
                             "external.done_topic (std_msgs/msg/Bool, true at the episode's end)"
                             + (f"; both are set ({duration!r} s, {done})" if done else "; neither is set"))
        if done:
            check_ros_name(done, "external.done_topic")
        apply_best = get("external.apply_best")
        return cls(target, tuple(parameters), lower, upper, reset, reset_type, seed_node, seed_name, reward, ret,
                   duration, done, True if apply_best is None else bool(apply_best))

    @property
    def names(self):
        """The tuned values' names as the swarm orders them: ``("kp", "ki", "gains[0]")``."""
        return tuple(str(p) for p in self.parameters)


def target_values(parameters, position, arrays=None):
    """``{parameter name: value}`` that ``position`` sets on the target, in first-use order.

    A double parameter gets its entry of ``position``; a double-array parameter gets its current value
    (``arrays[name]``, read from the target) with the tuned elements replaced, since ROS sets a whole
    parameter at once. A ``ValueError`` names an index beyond the array's length.
    """
    out = {}
    for p, value in zip(parameters, position):
        if p.index is None:
            out[p.name] = float(value)
            continue
        if p.name not in out:
            base = (arrays or {}).get(p.name)
            if base is None:
                raise ValueError(f"the current value of the array parameter {p.name!r} is not known")
            out[p.name] = [float(v) for v in base]
        if p.index >= len(out[p.name]):
            raise ValueError(f"{p} is beyond the array parameter {p.name!r} of {len(out[p.name])} entries")
        out[p.name][p.index] = float(value)
    return out


def yaml_float(value):
    """``value`` as the shortest text that reads back as the same double in YAML 1.1 and 1.2 parsers:
    Python's ``repr``, with ``.0`` before an exponent that lacks a point (``1e-05`` reads as a string in
    PyYAML)."""
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"{value!r} has no params-file form")
    text = repr(value)
    if "e" in text and "." not in text:
        mantissa, exponent = text.split("e")
        text = f"{mantissa}.0e{exponent if exponent[0] in '+-' else '+' + exponent}"
    return text


def params_file_block(node_name, values):
    """The params-file text that sets ``values`` (``{name: float or list of floats}``) on ``node_name``::

        /pid_controller:
          ros__parameters:
            kp: 1.25
            gains: [0.5, 2.0]

    Dotted names nest as rclpy's params files do (``pid.kp`` -> ``pid:`` / ``kp:``). Every float is written
    so that it reads back as the same double (:func:`yaml_float`).
    """
    tree = {}
    for name, value in values.items():
        node = tree
        *parents, leaf = name.split(".")
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = value
    lines = [f"{node_name}:", "  ros__parameters:"]

    def emit(node, depth):
        for key, value in node.items():
            pad = "  " * depth
            if isinstance(value, dict):
                lines.append(f"{pad}{key}:")
                emit(value, depth + 1)
            elif isinstance(value, (list, tuple)):
                lines.append(f"{pad}{key}: [{', '.join(yaml_float(v) for v in value)}]")
            else:
                lines.append(f"{pad}{key}: {yaml_float(value)}")

    emit(tree, 2)
    return "\n".join(lines)


class ExternalProblem(Problem):
    """The search box of an external task as a problem of the core's search.

    A position is the vector of the tuned values (``names``, within ``[lower, upper]``); its per-episode
    fitness is the episode's return (higher is better), and the reported metric is the mean return. The
    episodes are run by ``runner(params (P, D), episodes (P, M), key) -> (totals (P, M), steps (P, M))``,
    set after construction (the ROS evaluator's, or any function in tests); each episode's seed is
    :func:`episode_seed` of ``key`` and its index. Treated as noisy (a simulator's episodes differ by
    seed), so personal bests are re-estimated as on the built-in noisy plants. ``target`` names the node
    tuned; with the box and the names it goes into a checkpoint's configuration (a run is continued only
    on the same task).
    """

    name = "external"
    metric_name = "mean_return"
    metric_format = "12.6g"  # returns are of any scale: significant digits, not decimals, in the log lines
    selection_tolerance = 1e308  # returns have no known resolution: the 8 best stored estimates race
    max_fitness = None
    uses_cutoffs = False

    def __init__(self, names, lower, upper, target=""):
        self.names = tuple(str(n) for n in names)
        self.lower, self.upper = check_box(len(self.names), list(lower), list(upper))
        self.target = str(target)
        self.plant = None
        self.policy = self  # the "policy" is the target's parameter vector: its options are the problem's
        self.max_steps = None
        self.noisy = True
        self.n_parameters = len(self.names)
        self.bounds = (self.lower.copy(), self.upper.copy())
        self.runner = None

    def check_in_box(self, params):
        """``params`` checked (:meth:`check_parameters`) and inside the box: nothing outside it is ever set."""
        p = self.check_parameters(params)
        outside = (p < self.lower) | (p > self.upper)
        if outside.any():
            r, c = (int(i) for i in np.argwhere(outside)[0])
            raise ValueError(f"{self.names[c]} = {float(p[r, c])!r} is outside the search box "
                             f"[{float(self.lower[c])!r}, {float(self.upper[c])!r}]")
        return p

    def rollout(self, params, episodes, key, record=False, starts=None, cutoffs=None):
        """Episode ``episodes[p, m]`` with the values ``params[p]``, through :attr:`runner` (whole episodes:
        ``cutoffs`` are checked, not used; nothing is recorded)."""
        if record or starts is not None:
            raise ValueError("external episodes are not recorded and have no start states")
        params = self.check_in_box(params)
        episodes = self._episodes(episodes, params.shape[0])
        self.check_cutoffs(cutoffs, params.shape[0])
        if self.runner is None:
            raise RuntimeError("ExternalProblem.runner is not set: nothing can run its episodes")
        totals, steps = self.runner(params, episodes, int(key))
        totals = np.asarray(totals, dtype=np.float64).reshape(episodes.shape)
        steps = np.asarray(steps, dtype=np.int64).reshape(episodes.shape)
        if not np.all(np.isfinite(totals)):
            raise ValueError("external episodes returned a non-finite return (a runner scores those "
                             f"{FAILED_RETURN!r})")
        return Rollouts(totals, steps)

    def trajectory_metric(self, rollouts):
        """The return of each episode: the metric is the mean return."""
        return rollouts.totals


__all__ = ["FAILED_RETURN", "RESET_TYPES", "PURPOSE_EXTERNAL_SEED", "episode_seed", "TargetParameter",
           "parse_parameter", "parse_parameters", "check_box", "check_ros_name", "parse_seed_parameter",
           "ExternalTask", "target_values", "yaml_float", "params_file_block", "ExternalProblem"]
