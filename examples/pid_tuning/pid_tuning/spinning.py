"""How both nodes run: rclpy's EventsExecutor, in ``spin_once`` steps so that Ctrl-C and SIGTERM end it.

A tuning run is nothing but lockstep round trips between the two nodes, and the EventsExecutor
(rclpy.experimental, Jazzy) turns them several times faster than ``rclpy.spin``'s SingleThreadedExecutor
(README.md, "The nodes"). Its own ``spin()`` does not return on a signal, so the loop asks ``rclpy.ok()``
between short ``spin_once`` calls instead.
"""

import sys

import rclpy
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException
from rclpy.experimental import EventsExecutor


def run(make_node, program, args=None):
    """Start rclpy, build the node (``make_node()``) and serve it until Ctrl-C or SIGTERM; the exit status:
    0, or 2 with one line on stderr for a parameter value the node refuses (a bad ``-p`` or params file)."""
    try:
        rclpy.init(args=args)
        try:
            node = make_node()
        except (ParameterException, ValueError) as exc:
            print(f"{program}: {exc}", file=sys.stderr)
            return 2
        executor = EventsExecutor()
        executor.add_node(node)
        while rclpy.ok():
            executor.spin_once(timeout_sec=0.5)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        rclpy.try_shutdown()
    return 0
