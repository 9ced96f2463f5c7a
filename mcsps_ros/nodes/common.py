"""What the nodes share: QoS profiles, validated parameters, the spin loop and ``main``.

rclpy from the PyPI wheels (``docs/install.md``): the
``EventsExecutor`` driven by ``spin_once(timeout)`` loops is the fast and
interruptible option; ``spin()``, ``spin_until_future_complete`` in loops and
the ``MultiThreadedExecutor`` are not used anywhere.
"""

import faulthandler
import os
import sys
import time

import rclpy
import rclpy.logging
import yaml
from rcl_interfaces.msg import ParameterDescriptor
from rcl_interfaces.srv import SetParameters
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions

from .. import config, topics
from ..core import plugins
from . import signals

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
# Progress: one message per iteration, every one kept for the run (up to the paper's 4000 acrobot iterations and
# more), so a watcher started late gets the history so far and a slow one loses nothing.
PROGRESS_DEPTH = 10000
PROGRESS_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=PROGRESS_DEPTH, reliability=ReliabilityPolicy.RELIABLE,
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
    applies ``cpu`` (:func:`pin_to_cpu`) again: :func:`run_node` pinned the
    process before ``rclpy.init`` with the value read from the command line,
    and rclpy's own matching of params-file blocks has the last word.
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
    """Spin ``executor`` until ``done()`` or ``timeout`` seconds pass; return ``done()``.

    With a :class:`~.signals.StoppingExecutor`, a SIGINT / SIGTERM ends it by
    raising :class:`~.signals.Interrupted`.
    """
    deadline = time.monotonic() + timeout
    while not done():
        left = deadline - time.monotonic()
        if left <= 0:
            return False
        executor.spin_once(timeout_sec=min(step, left))
    return True


def spin_forever(executor):
    """Serve callbacks until a SIGINT / SIGTERM (:class:`~.signals.Interrupted`) or the context's shutdown."""
    while rclpy.ok():
        executor.spin_once(timeout_sec=0.1)


def command_line_cpu(kind, argv):
    """``(cpu, source)``: the ``cpu`` parameter a ``kind`` node gets from ``argv`` (params files in order,
    then ``-p`` overrides; -1 if neither sets it), checked; :class:`~mcsps_ros.config.ConfigError` if bad."""
    value, source = config.SHARED["cpu"].default, "default"
    for path in config.params_files(argv):
        found = config.check_params_file(path)[kind]
        if "cpu" in found:
            value, source = found["cpu"], f"{path}"
    for override in config._ros_arg_values(argv, ("-p", "--param")):  # the parser config uses for names
        name, _, text = override.partition(":=")
        if name == "cpu":
            try:
                value = yaml.safe_load(text)  # rcl reads -p values as YAML
            except yaml.YAMLError:
                value = text
            source = "command line"
    config.check_value(kind, "cpu", value, source)
    return value, source


def _log(node, prog, text):
    (node.get_logger() if node is not None else rclpy.logging.get_logger(prog)).info(text)


def usage(prog, summary):
    """``prog --help``: what the node is, how to pass parameters, and every parameter from the schema."""
    params = (config.describe(prog) if prog in config.SCHEMA else "  (none of its own)")
    return (f"usage: {prog} [--help] [--ros-args [-r __ns:=NAMESPACE] [--params-file FILE] [-p NAME:=VALUE] ...]\n\n"
            f"{summary}\n\nROS parameters (set them after --ros-args with -p NAME:=VALUE or in a params file "
            f"under ros__parameters):\n{params}\n  and rclpy's own: {', '.join(config.ROS_BUILTIN)}, qos_overrides.*\n\n"
            f"Topics, services and parameters in detail: share/mcsps_ros/msg_docs/{prog}.md")


def check_arguments(prog, argv, summary):
    """``None`` to go on, or the exit status: 0 after ``--help``, 2 (message on stderr) for any argument
    outside ``--ros-args`` sections, which rclpy would silently ignore."""
    extra = config.non_ros_args(argv)
    if any(a in ("-h", "--help") for a in extra):
        print(usage(prog, summary))
        return 0
    if extra:
        hint = ""
        if extra[0] in ("-p", "--param", "-r", "--remap", "--params-file"):
            hint = f"; ROS arguments go after --ros-args: {prog} --ros-args {' '.join(extra)}"
        print(f"{prog}: unexpected argument(s) {' '.join(extra)}{hint} (see {prog} --help)", file=sys.stderr)
        return 2
    return None


def run_node(prog, make_node, argv=None, body=None, own_arguments=False):
    """``main`` of a node executable: validate params files, init, build the node, spin, clean up.

    Arguments outside ``--ros-args`` are refused and ``--help`` prints the
    node's parameters (:func:`check_arguments`), unless ``own_arguments``
    says the executable parsed its own already (the monitor).

    ``body(node, executor) -> exit status`` replaces the plain spin loop
    (the optimizer runs its search there; it may stop on
    :class:`~.signals.Interrupted` itself and return 130). Returns the exit
    status: 0, 2 for a configuration error (message on stderr), and on
    SIGINT / SIGTERM at any moment after this starts (a line logged saying
    when): 130 with a ``body``, 0 without (a node that only serves stops so).
    ``node.close()``, if the node has one, runs before the node is destroyed.

    Called in-process, it leaves the process as it found it: the signal
    handlers of the caller are back and the clean-up bound
    (:func:`_bound_shutdown`) is off when it returns.
    """
    argv = sys.argv if argv is None else argv
    restore_signals = signals.install(prog)  # first: from here on a signal is only recorded (see .signals)
    try:
        return _run_node(prog, make_node, argv, body, own_arguments)
    finally:
        faulthandler.cancel_dump_traceback_later()  # the bound covers this call only (mcsps_ros.entry: the exit)
        restore_signals()


def _run_node(prog, make_node, argv, body, own_arguments):
    if not own_arguments:
        doc = sys.modules[make_node.__module__].__doc__ or prog  # the node module's docstring, first paragraph
        summary = " ".join(doc.strip().split("\n\n")[0].replace("``", "").split())
        status = check_arguments(prog, argv, summary)
        if status is not None:
            return status
    interrupted = 130 if body is not None else 0
    try:
        # Before rclpy.init: rclpy's own YAML errors name neither file nor key, and it
        # ignores unknown -p overrides.
        config.check_params_files(argv)
        config.check_overrides(prog, argv)
        if prog in config.SCHEMA:
            # Pinned before rclpy.init, so every thread rclpy and the middleware start inherits the mask.
            pin_to_cpu(*command_line_cpu(prog, argv))
    except config.ConfigError as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2
    try:
        rclpy.init(args=argv, signal_handler_options=SignalHandlerOptions.NO)
    except Exception as exc:  # rcl argument/params-file errors
        print(f"{prog}: cannot start: {exc}", file=sys.stderr)
        return 2
    node = executor = None
    status = 0
    stage = "starting"
    try:
        signals.check()
        node = make_node()
        executor = signals.StoppingExecutor()
        executor.add_node(node)
        signals.check()
        stage = "running"
        if body is None:
            spin_forever(executor)
        else:
            status = body(node, executor)
    except (config.ConfigError, plugins.PluginError) as exc:  # a plug-in plant's fault: one line naming it
        print(f"{prog}: {exc}", file=sys.stderr)
        status = 2
    except _rclpy.RCLError as exc:
        if stage != "starting":
            raise
        # rcl refused the node itself (e.g. ROS_SECURITY_ENABLE with a middleware built without security):
        # one line, as for rclpy.init's refusals above.
        print(f"{prog}: cannot start: {' '.join(str(exc).split())}", file=sys.stderr)
        status = 2
    except signals.Interrupted as exc:
        _log(node, prog, f"{exc.signal_name} while {stage}: stopping")
        status = interrupted
    finally:
        try:
            if node is not None:
                close = getattr(node, "close", None)
                if close is not None:
                    close()  # files are written here, unbounded; what follows only lets go
                _bound_shutdown()
                if executor is not None:
                    # As rclpy.spin does: the executor lets go of the node's entities (and unhooks their
                    # middleware callbacks) before they are destroyed.
                    executor.remove_node(node)
                    executor.shutdown(timeout_sec=1.0)
                node.destroy_node()
        finally:
            _bound_shutdown()
            rclpy.try_shutdown()
    return status


# Seconds each stage of letting go may take once a node's files are written (destroy; shutdown and exit).
SHUTDOWN_LIMIT = 20.0


def _bound_shutdown():
    """In :data:`SHUTDOWN_LIMIT` s, print every thread's stack on stderr and exit with status 1.

    A stop must not hang in node or middleware clean-up. faulthandler's watchdog is a C thread, so it
    fires even if the stuck call holds the GIL, and the stacks say where it was. A second call restarts
    the one timer; :func:`run_node` cancels it when it returns, and the console scripts
    (:mod:`mcsps_ros.entry`) arm it once more for the interpreter's exit.
    """
    faulthandler.dump_traceback_later(SHUTDOWN_LIMIT, exit=True)


__all__ = ["STREAM_QOS", "LATCHED_QOS", "PROGRESS_QOS", "UPDATE_QOS", "CLOCK_QOS", "declare_parameters", "pin_to_cpu", "policy_request",
           "resolve", "spin_until", "spin_forever", "command_line_cpu", "run_node"]
