"""The console scripts' entry points: the signal handler goes in before anything heavy is imported.

``optimizer`` and the other executables start here, not in their modules:
importing numpy, numba, rclpy and the node module takes one to two seconds,
and a Ctrl-C there used to print a ``KeyboardInterrupt`` traceback from
inside ``import numpy``. This module imports only the standard library and
:mod:`mcsps_ros.stopping` (the package's ``__init__`` imports nothing), puts
in the handler that only records SIGINT / SIGTERM, and only then imports the
executable's module and calls its ``main``, which finds the signal recorded
and stops with its documented status (see ``docs/ros.md``, "Stopping").

Without ROS 2 (the pip route without the ``ros`` extra, or a shell where
ROS is not sourced), a ROS executable prints one line naming what is missing
and how to install it, and exits 2.
"""

import faulthandler
import gc
import importlib
import signal
import sys

from . import stopping

EXIT_NO_ROS = 2
# The modules of the `ros` extra (and of a ROS 2 install) that the package imports.
ROS_MODULES = ("rclpy", "rcl_interfaces", "std_msgs", "sensor_msgs", "rosgraph_msgs", "builtin_interfaces",
               "rpyutils", "rosidl_parser", "rosidl_runtime_py")
INSTALL_ROS = "pip install 'mcsps_ros[ros]', or source the setup script of a ROS 2 Jazzy install"
# Exit status after SIGINT / SIGTERM of the executables that have work to finish (docs/ros.md, "Stopping");
# the others (nodes that serve: simulator, controller, monitor, bridge; fleet) exit 0.
INTERRUPTED = {"optimizer": 130, "train": 130, "experiment": 130, "replay": 130, "report": 130}


def ros_problem(exc, importing_rclpy=False):
    """What an ``ImportError`` says about ROS 2 (one phrase), or ``None`` if it is not about ROS.

    ``importing_rclpy``: ``exc`` came from ``import rclpy`` itself, where any failure is ROS's.
    """
    name = (getattr(exc, "name", None) or "").split(".")[0]
    if isinstance(exc, ModuleNotFoundError) and name == "rclpy":
        return "ROS 2 is not installed"
    if isinstance(exc, ModuleNotFoundError) and name in ROS_MODULES:
        return f"ROS 2 is not installed whole (no module {name})"
    if importing_rclpy:  # rclpy found, but not what it loads (a ROS install not sourced, a broken wheel)
        return f"ROS 2 cannot be loaded ({' '.join(str(exc).split())})"
    return None


def _run(prog, module, ros=False, raising=False):
    stopping.install(prog)  # first: from here on SIGINT / SIGTERM are only recorded
    # The site hook (share/site/00-mcsps_ros-signals.pth) blocked them from the interpreter's start: one that
    # came since is delivered now, to the handler above.
    signal.pthread_sigmask(signal.SIG_UNBLOCK, stopping.SIGNALS)
    # Importing writes nothing of ours (Python's own .pyc writes are atomic): a signal while numpy, numba and
    # rclpy load ends the process at once, with the status the executable documents for a stop.
    try:
        with stopping.prompt_exit("starting", INTERRUPTED.get(prog, 0)):
            if ros:
                try:
                    importlib.import_module("rclpy")
                except ImportError as exc:
                    print(f"{prog}: {ros_problem(exc, importing_rclpy=True)}: {INSTALL_ROS}", file=sys.stderr)
                    return EXIT_NO_ROS
            main = importlib.import_module(module).main
    except ImportError as exc:
        problem = ros_problem(exc) if ros else None
        if problem is None:
            raise
        print(f"{prog}: {problem}: {INSTALL_ROS}", file=sys.stderr)
        return EXIT_NO_ROS
    if not raising:
        status = main()
    else:
        try:
            with stopping.raising():
                status = main()
        except KeyboardInterrupt:
            print(f"{prog}: interrupted by {stopping.signal_name(stopping.received() or signal.SIGINT)}",
                  file=sys.stderr)
            status = INTERRUPTED[prog]
    _before_exit(ros)
    return status


def _before_exit(ros):
    """Ready the process for the interpreter's exit, which follows ``main``."""
    # main's status stands: Python's finalization puts SIG_DFL back for the handlers it ran, so a SIGTERM then
    # would end the process with -15 after all its work is done. Ignored signals are left as they are.
    for sig in stopping.SIGNALS:
        if signal.getsignal(sig) is stopping.record:
            signal.signal(sig, signal.SIG_IGN)
    # The interpreter's last garbage collections go through every object numba, scipy and rclpy made (well over
    # a second of a stop on a loaded machine, seen as gc_collect_main in the exiting process): the process ends
    # now, so nothing left is worth a collection. Files are closed explicitly before this; atexit handlers,
    # stdio flushing and reference-count deallocation all still run.
    gc.freeze()
    if ros:
        # The nodes' clean-up bound (mcsps_ros.nodes.common) once more, for the interpreter's exit: the
        # middleware's own teardown at exit must not hang either.
        limit = getattr(sys.modules.get("mcsps_ros.nodes.common"), "SHUTDOWN_LIMIT", None)
        if limit is not None:
            faulthandler.dump_traceback_later(limit, exit=True)


def optimizer():
    return _run("optimizer", "mcsps_ros.nodes.optimizer", ros=True)


def simulator():
    return _run("simulator", "mcsps_ros.nodes.simulator", ros=True)


def controller():
    return _run("controller", "mcsps_ros.nodes.controller", ros=True)


def monitor():
    return _run("monitor", "mcsps_ros.nodes.monitor", ros=True)


def fleet():
    return _run("fleet", "mcsps_ros.nodes.fleet", ros=True)


def bridge():
    return _run("bridge", "mcsps_ros.nodes.bridge", ros=True)


def replay():
    return _run("replay", "mcsps_ros.recording.replay")  # --png needs no ROS; publishing says what is missing


def experiment():
    return _run("experiment", "mcsps_ros.reproduction.experiment")


def report():
    return _run("report", "mcsps_ros.reproduction.report", raising=True)  # polls nothing; its files are atomic


def train():
    return _run("train", "mcsps_ros.train")


__all__ = ["optimizer", "simulator", "controller", "monitor", "fleet", "bridge", "replay", "experiment", "report",
           "train", "ros_problem", "ROS_MODULES"]
