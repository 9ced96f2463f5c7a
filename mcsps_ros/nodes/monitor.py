"""``monitor``: live training progress from the optimizer's topics, without the ``ros2`` command.

Prints one line per ``progress`` message (iteration, best stored estimate,
best re-test metric, trajectories used, seconds per iteration), plus the
spread of the swarm's fitnesses and the size of the best policy when they
arrive. Usage::

    monitor                                  # /mcsps, until Ctrl-C or SIGTERM (exit 0)
    monitor --count 5 --timeout 60           # stop after 5 progress lines (exit 1 on timeout)
    monitor --ros-args -r __ns:=/other       # another optimizer's namespace
"""

if __name__ == "__main__":  # python -m: the signal handler goes in before the imports below
    from mcsps_ros.entry import monitor as _entry

    raise SystemExit(_entry())


import argparse
import math
import sys
import time

import rclpy
from rclpy.node import Node
from rclpy.utilities import remove_ros_args
from std_msgs.msg import Float64MultiArray

from .. import topics
from . import inbound
from .common import LATCHED_QOS, PROGRESS_QOS, UPDATE_QOS, run_node

HEADER = f"{'iteration':>9}  {'best estimate':>13}  {'re-test metric':>14}  {'trajectories':>12}  {'s/iteration':>11}"


def format_progress(values):
    """One monitor line for the data of a ``progress`` message (fields in PROGRESS_FIELDS order)."""
    iteration, estimate, metric, used, seconds = values[:len(topics.PROGRESS_FIELDS)]
    return f"{int(iteration):9d}  {estimate:13.5f}  {metric:14.1f}  {int(used):12d}  {seconds:11.3f}"


class MonitorNode(Node):
    """Subscribes to progress, swarm_fitness and best_policy; prints to ``out``."""

    def __init__(self, out=sys.stdout, **kwargs):
        kwargs.setdefault("namespace", topics.DEFAULT_NAMESPACE)
        super().__init__("monitor", **kwargs)
        self.out = out
        self.lines = 0
        self.fitness = None
        self.drops = inbound.DropLog(self.get_logger())
        for name, callback, qos in ((topics.PROGRESS, self._on_progress, PROGRESS_QOS),
                                    (topics.SWARM_FITNESS, self._on_fitness, UPDATE_QOS),
                                    (topics.BEST_POLICY, self._on_best, LATCHED_QOS)):
            self.create_subscription(Float64MultiArray, name, inbound.guarded(self.drops, name, callback), qos)

    def _print(self, text):
        print(text, file=self.out, flush=True)

    def _on_progress(self, msg):
        n = len(topics.PROGRESS_FIELDS)
        if len(msg.data) < n or not all(math.isfinite(v) for v in msg.data[:n]) or not (
                0 <= msg.data[0] < 2 ** 53 and 0 <= msg.data[3] < 2 ** 53):
            raise inbound.Rejected(f"a progress message has {n} finite fields ({', '.join(topics.PROGRESS_FIELDS)}), "
                                   f"iteration and trajectories non-negative; got {list(msg.data[:n + 1])}")
        if self.lines == 0:
            self._print(HEADER)
        line = format_progress(msg.data)
        if self.fitness is not None and len(self.fitness):
            line += f"  swarm {min(self.fitness):.4f} .. {max(self.fitness):.4f}"
        self._print(line)
        self.lines += 1

    def _on_fitness(self, msg):
        self.fitness = list(msg.data)

    def _on_best(self, msg):
        self._print(f"best policy: {len(msg.data)} parameters")


def main(argv=None):
    argv = sys.argv if argv is None else argv
    parser = argparse.ArgumentParser(prog="monitor", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--count", type=int, default=0, help="stop after this many progress lines (0: never)")
    parser.add_argument("--timeout", type=float, default=0.0, help="give up after this many seconds (0: never)")
    args = parser.parse_args(remove_ros_args(argv)[1:])

    def watch(node, executor):
        deadline = time.monotonic() + args.timeout if args.timeout > 0 else None
        while rclpy.ok() and not (args.count and node.lines >= args.count):
            if deadline is not None and time.monotonic() > deadline:
                print(f"monitor: {node.lines} progress messages in {args.timeout:.0f} s, stopping", file=sys.stderr)
                return 1
            executor.spin_once(timeout_sec=0.1)
        return 0

    status = run_node("monitor", MonitorNode, argv, body=watch, own_arguments=True)
    return 0 if status == 130 else status

