"""What the nodes share: QoS profiles, validated parameters, the spin loop and ``main``.

rclpy on these machines (``../shared/reference/ros-from-wheels.md``): the
``EventsExecutor`` driven by ``spin_once(timeout)`` loops is the fast and
interruptible option; ``spin()``, ``spin_until_future_complete`` in loops and
the ``MultiThreadedExecutor`` are not used anywhere.
"""

import os
import signal
import sys
import time

import rclpy
from rcl_interfaces.msg import ParameterDescriptor
from rcl_interfaces.srv import SetParameters
from rclpy.executors import ExternalShutdownException
from rclpy.experimental import EventsExecutor
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from .. import config, topics

# Per-step streams (state, command, reward, applied, episode, reset): reliable, and
# deep enough for a whole episode (3000 steps at most): the lockstep pair does not
# wait for a slower listener such as the ros evaluator, which reads the rewards of
# an episode before it starts the next one, so nothing is ever overwritten unread.
STREAM_DEPTH = 4096
STREAM_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=STREAM_DEPTH, reliability=ReliabilityPolicy.RELIABLE,
                        durability=DurabilityPolicy.VOLATILE)
# Latest value for late joiners (best policy, progress): "latched".
LATCHED_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
# Swarm fitnesses: one message per iteration, no history kept.
UPDATE_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE,
                        durability=DurabilityPolicy.VOLATILE)
# /clock: only the latest time matters (compatible with rclpy's best-effort time source).
CLOCK_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                       durability=DurabilityPolicy.VOLATILE)


def declare_parameters(node, kind):
    """Declare ``kind``'s parameters (:mod:`mcsps_ros.config`) on ``node``; return their checked values.

    ``benchmark`` comes first because the protocol defaults depend on it.
    Values from params files were checked before rclpy read them; this
    checks the final values (``-p`` overrides included) the same way, and
    applies ``cpu`` (:func:`pin_to_cpu`).
    """
    source = f"node {node.get_fully_qualified_name()}"
    values = {}
    for name, spec in {**config.SHARED, **config.SCHEMA[kind]}.items():
        default = spec.default_for(values.get("benchmark", "pendulum"))
        if default is None:
            continue  # the node declares it itself (its default needs the problem)
        descriptor = ParameterDescriptor(description=spec.doc, read_only=not spec.dynamic)
        try:
            value = node.declare_parameter(name, default, descriptor).value
        except Exception as exc:  # rclpy's type errors name neither file nor key clearly
            raise config.ConfigError(f"{source}: parameter '{name}': {exc}") from None
        config.check_value(kind, name, value, source)
        values[name] = value
    pin_to_cpu(values["cpu"], source)
    return values


def pin_to_cpu(cpu, source):
    """Run every thread of this process on CPU ``cpu`` (-1: leave placement to the OS).

    All threads, because the DDS middleware's receive threads, started with
    the node, carry each message; threads started later inherit the mask.
    """
    if cpu < 0:
        return
    allowed = sorted(os.sched_getaffinity(0))
    if cpu not in allowed:
        raise config.ConfigError(f"{source}: parameter 'cpu' = {cpu}: this process may only run on CPUs "
                                 f"{', '.join(map(str, allowed))}")
    for tid in os.listdir("/proc/self/task"):
        try:
            os.sched_setaffinity(int(tid), {cpu})
        except ProcessLookupError:
            pass  # the thread has ended since the listing


def policy_request(params):
    """A SetParameters request that puts ``params`` into a controller's ``policy_parameters``."""
    request = SetParameters.Request()
    request.parameters = [Parameter(topics.POLICY_PARAMETER, Parameter.Type.DOUBLE_ARRAY,
                                    [float(v) for v in params]).to_parameter_msg()]
    return request


def resolve(node, name):
    """A node or topic name as the graph sees it: relative names sit under ``node``'s namespace."""
    if name.startswith("/"):
        return name
    ns = node.get_namespace().rstrip("/")
    return f"{ns}/{name}"


def spin_until(executor, done, timeout, step=0.05):
    """Spin ``executor`` until ``done()`` or ``timeout`` seconds pass; return ``done()``."""
    deadline = time.monotonic() + timeout
    while not done():
        left = deadline - time.monotonic()
        if left <= 0:
            return False
        executor.spin_once(timeout_sec=min(step, left))
    return True


def spin_forever(executor):
    """Serve callbacks until the context shuts down (SIGINT / SIGTERM)."""
    while rclpy.ok():
        executor.spin_once(timeout_sec=0.1)


def run_node(prog, make_node, argv=None, body=None):
    """``main`` of a node executable: validate params files, init, build the node, spin, clean up.

    ``body(node, executor) -> exit status`` replaces the plain spin loop
    (the optimizer runs its search there). Returns the exit status: 0, 2 for
    a configuration error (message on stderr), 130 when interrupted.
    """
    argv = sys.argv if argv is None else argv
    try:
        # Before rclpy.init: rclpy's own YAML errors name neither file nor key, and it
        # ignores unknown -p overrides.
        config.check_params_files(argv)
        if prog in config.SCHEMA:
            config.check_overrides(prog, argv)
    except config.ConfigError as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2
    try:
        rclpy.init(args=argv)
    except Exception as exc:  # rcl argument/params-file errors
        print(f"{prog}: cannot start: {exc}", file=sys.stderr)
        return 2
    node = None
    status = 0
    try:
        node = make_node()
        executor = EventsExecutor()
        executor.add_node(node)
        if body is None:
            spin_forever(executor)
        else:
            status = body(node, executor)
    except config.ConfigError as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        status = 2
    except (KeyboardInterrupt, ExternalShutdownException):
        status = 130 if body is not None else 0
    except SystemExit as exc:
        if exc.code != 128 + signal.SIGTERM:
            raise
        # A recorder's signal handler closed its file, then stopped us: the same clean stop.
        status = 130 if body is not None else 0
    except Exception:
        if rclpy.ok():
            raise
        # A signal shut the context down between two calls (a publish then fails): interrupted.
        status = 130 if body is not None else 0
    finally:
        if node is not None:
            close = getattr(node, "close", None)
            if close is not None:
                close()
            node.destroy_node()
        rclpy.try_shutdown()
    return status


__all__ = ["STREAM_QOS", "LATCHED_QOS", "UPDATE_QOS", "CLOCK_QOS", "declare_parameters", "pin_to_cpu", "policy_request",
           "resolve", "spin_until", "spin_forever", "run_node"]
