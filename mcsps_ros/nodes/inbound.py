"""Where messages from the wire enter the nodes: decoded, checked, or dropped with a logged reason.

Any node on the ROS domain can publish anything well-formed on the package's
topics (``ros2 topic pub``, a stray script, a replay). Every subscription of
the nodes therefore hands its message to one decoder here and acts only on
what comes back; a decoder raises :class:`Rejected` naming what is wrong, and
the node's :class:`DropLog` counts it and logs it (at most once per period and
topic, with the count), so nothing a peer sends can raise out of a callback,
and a flood cannot flood the log. :func:`guarded` is the last line: it turns
any other exception of a callback into a logged drop as well.

No rclpy import: the decoders work on CDR bytes (:mod:`.cdr`), plain values
and JSON text, and are tested alone.
"""

import functools
import json
import math
import time
from typing import NamedTuple, Optional

from .. import topics
from . import cdr

LOG_PERIOD = 5.0  # s between two warnings about the same topic


class Rejected(ValueError):
    """A message that is well-formed on the wire but not acceptable here; the text says why."""


# Named tuples, not dataclasses: one is built per lockstep step, and a frozen dataclass costs a microsecond.
class State(NamedTuple):
    """A plant state from the ``state`` topic: ``tag`` is ``(key, episode, step, final)`` or ``None``."""

    stamp_ns: int
    frame_id: str
    tag: Optional[tuple]
    values: list


class Command(NamedTuple):
    """A command from the ``command`` topic: ``tag`` is the ``(key, episode, step)`` it answers, or ``None``."""

    stamp_ns: int
    tag: Optional[tuple]
    value: float


def _tag(frame_id):
    try:
        return topics.parse_state_tag(frame_id)
    except ValueError as exc:
        raise Rejected(str(exc)) from None


def _finite(values, what):
    if not all(map(math.isfinite, values)):
        raise Rejected(f"{what} has a non-finite entry {next(v for v in values if not math.isfinite(v))!r}")


def _names(names, want, what):
    # Names are optional (a hand-written message may leave them out); given, they must be ours, which
    # is how a pair of two different benchmarks shows up instead of running silently.
    if names and tuple(names) != tuple(want):
        raise Rejected(f"{what} of joints {list(names)[:4]} is not for this node's benchmark (joints {list(want)}): "
                       f"do the simulator and the controller run the same benchmark?")


def state(data, benchmark):
    """A :class:`State` of ``benchmark`` from the serialized ``JointState`` bytes ``data``."""
    try:
        stamp, frame_id, names, positions, velocities, _ = cdr.read_joint_state(data)
    except ValueError as exc:
        raise Rejected(str(exc)) from None
    joint_names = topics.joints(benchmark)
    _names(names, joint_names, "a state")
    n, n_v = len(joint_names), topics.velocity_count(benchmark)
    if len(positions) != n or len(velocities) != n_v:
        raise Rejected(f"a {benchmark} state has {n} position(s) and {n_v} velocit{'y' if n_v == 1 else 'ies'}, "
                       f"got {len(positions)} and {len(velocities)}")
    _finite(positions + velocities, "the state")
    return State(stamp, frame_id, _tag(frame_id), topics.joints_to_state(positions, velocities))


def command_problem(plant, value):
    """Why ``value`` is not a command ``plant`` takes, or ``None``.

    Pendulum and mountain car: an action of ``plant.actions`` (-1, 0, 1);
    acrobot: a torque within +-``plant.max_torque`` N m (what the policy's
    clamp can send).
    """
    if not math.isfinite(value):
        return f"command {value!r} is not finite"
    actions = getattr(plant, "actions", None)
    command_range = getattr(plant, "command_range", None)  # a plug-in plant's continuous command
    if command_range is not None:
        if not command_range[0] <= value <= command_range[1]:
            return f"command {value!r} is outside [{command_range[0]:g}, {command_range[1]:g}]"
    elif actions is not None:
        if value not in actions:
            return f"command {value!r} is not an action of {{{', '.join(str(a) for a in actions)}}}"
    elif abs(value) > plant.max_torque:
        return f"torque {value!r} N m is outside [-{plant.max_torque:g}, {plant.max_torque:g}]"
    return None


def command(data, plant):
    """A :class:`Command` for ``plant`` from serialized ``JointState`` bytes (``effort = [command]``)."""
    try:
        stamp, frame_id, names, _, _, efforts = cdr.read_joint_state(data)
    except ValueError as exc:
        raise Rejected(str(exc)) from None
    _names(names, (topics.command_joint(plant.name),), "a command")
    if len(efforts) != 1:
        raise Rejected(f"a command has exactly one effort (the action or torque), got {len(efforts)}")
    why = command_problem(plant, efforts[0])
    if why:
        raise Rejected(why)
    tag = _tag(frame_id)
    if tag is not None and tag[3]:
        raise Rejected(f"a command answers a state that expects one, not the final state {frame_id!r}")
    return Command(stamp, None if tag is None else tag[:3], efforts[0])


def reset(data):
    """``(key, episode, request)`` from a reset's ``data`` (``[key, episode]`` or ``[key, episode, request]``;
    ``request`` is ``None`` when left out)."""
    values = list(data)
    if len(values) not in (2, 3):
        raise Rejected(f"reset needs data = [key, episode] or [key, episode, request], got {len(values)} number(s)")
    if values[0] > topics.TAG_MAX or values[1] > topics.TAG_MAX:
        # The counter-based generator takes 63-bit keys and episode indices.
        raise Rejected(f"reset key and episode must be below 2**63, got {values[:2]}")
    return int(values[0]), int(values[1]), int(values[2]) if len(values) == 3 else None


def _integer(event, name, low, high):
    value = event.get(name)
    if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
        raise Rejected(f"episode event field {name!r} must be an integer in [{low}, {high}], got {value!r}")
    return value


def episode_event(text, max_steps):
    """A checked episode event (a dict) from the JSON ``text`` of the ``episode`` topic.

    Start and end events carry ``benchmark`` and ``mode`` (strings), ``key``
    and ``episode`` (63-bit) and optionally ``request``; an end event also
    ``steps`` (1 .. ``max_steps``), a finite ``return`` and ``terminated``.
    """
    if len(text) > 1 << 16:
        raise Rejected(f"episode event of {len(text)} characters is too long")
    try:
        event = json.loads(text)
    except (ValueError, RecursionError) as exc:
        raise Rejected(f"episode event is not JSON ({exc})") from None
    if not isinstance(event, dict):
        raise Rejected(f"episode event must be a JSON object, got {type(event).__name__}")
    if event.get("event") not in ("start", "end"):
        raise Rejected(f"episode event 'event' must be 'start' or 'end', got {event.get('event')!r}")
    for name in ("benchmark", "mode"):
        if not isinstance(event.get(name), str):
            raise Rejected(f"episode event {name!r} must be a string, got {event.get(name)!r}")
    _integer(event, "key", 0, topics.TAG_MAX)
    _integer(event, "episode", 0, topics.TAG_MAX)
    if "request" in event:
        _integer(event, "request", 0, 2 ** 64 - 1)
    if event["event"] == "end":
        _integer(event, "steps", 1, max_steps)
        total = event.get("return")
        if isinstance(total, bool) or not isinstance(total, (int, float)) or not math.isfinite(total):
            raise Rejected(f"episode event 'return' must be a finite number, got {total!r}")
        if not isinstance(event.get("terminated"), bool):
            raise Rejected(f"episode event 'terminated' must be true or false, got {event.get('terminated')!r}")
    return event


def message(data, msg_type):
    """A typed ROS message from serialized bytes (rclpy's own deserialisation), or :class:`Rejected`.

    Subscriptions take raw bytes and decode here, so bytes that are not of the
    topic's type are a logged drop instead of an exception inside the executor.
    """
    from rclpy.serialization import deserialize_message

    try:
        return deserialize_message(bytes(data), msg_type)
    except Exception as exc:  # rclpy raises its own C-level error types
        raise Rejected(f"not a {msg_type.__name__} message ({exc})") from None


def policy(values, n_parameters):
    """Policy parameters from a ``best_policy`` message's data: ``n_parameters`` finite numbers."""
    values = list(values)
    if len(values) != n_parameters:
        raise Rejected(f"a policy of this benchmark has {n_parameters} parameters, got {len(values)}")
    _finite(values, "the policy")
    return values


def float64(data, what):
    """A finite ``std_msgs/msg/Float64`` value from serialized bytes (``what`` names the topic's meaning)."""
    try:
        value = cdr.read_float64(data)
    except ValueError as exc:
        raise Rejected(str(exc)) from None
    if not math.isfinite(value):
        raise Rejected(f"{what} {value!r} is not finite")
    return value


def episode_return(rewards):
    """An episode's return from its per-step rewards as the simulator sums them: 0.0, then ``+= reward`` in
    step order, in float64 (not ``math.fsum`` nor a pairwise sum: the last bits must be the simulator's)."""
    total = 0.0
    for reward in rewards:
        total += reward
    return total


class DropLog:
    """Counts dropped messages per topic and logs them, at most once per ``period`` seconds and topic.

    ``dropped[topic]`` is the running total (tests and end-of-episode
    reports read it); each warning names the topic, the latest reason and how
    many were dropped since the previous warning. ``reason`` is the text, or
    a function returning it (called only when a warning is written: for
    reasons that cost a graph query).
    """

    def __init__(self, logger, period=LOG_PERIOD):
        self.logger = logger
        self.period = period
        self.dropped = {}
        self._unreported = {}
        self._last = {}

    def __call__(self, topic, reason):
        self.dropped[topic] = self.dropped.get(topic, 0) + 1
        self._unreported[topic] = self._unreported.get(topic, 0) + 1
        now = time.monotonic()
        if now - self._last.get(topic, -math.inf) >= self.period:
            count = self._unreported.pop(topic)
            self._last[topic] = now
            self.logger.warning(f"dropped {count} message(s) on {topic}: {reason() if callable(reason) else reason}")


def guarded(drops, topic, callback):
    """``callback`` that never raises: :class:`Rejected` and any other error become a logged drop on ``topic``."""

    @functools.wraps(callback)
    def wrapper(message):
        try:
            callback(message)
        except Rejected as exc:
            drops(topic, str(exc))
        except Exception as exc:  # a bug must not stop the node either; say it loudly
            drops(topic, f"{type(exc).__name__} while handling it: {exc}")

    return wrapper
