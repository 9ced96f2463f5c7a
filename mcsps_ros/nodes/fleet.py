"""``fleet``: start N lockstep simulator/controller pairs for the ros evaluator, each in its own namespace.

    fleet --pairs 4 [--benchmark pendulum] [--prefix /mcsps/p] [--cpus 0,1]

Pair i runs in ``<prefix><i>`` with its ``/clock`` remapped to ``<prefix><i>/clock`` (so the pairs keep
their own simulated time), optionally pinned to ``cpus[i % len(cpus)]`` (``-p cpu:=``). The line to train
on them is printed, e.g.::

    optimizer --ros-args -p evaluator:=ros -p "pairs:=[/mcsps/p0, /mcsps/p1]"

The pairs may run on other hosts of the same ROS domain: start a fleet on each with different prefixes
and list all namespaces in ``pairs``. SIGINT or SIGTERM stops every pair (exit 0); a pair whose node
exits on its own is reported and the others keep running; when none is left the fleet exits 1.
"""

if __name__ == "__main__":  # python -m: the signal handler goes in before the imports below
    from mcsps_ros.entry import fleet as _entry

    raise SystemExit(_entry())


import argparse
import os
import signal
import subprocess
import sys
import time

from .. import stopping
from ..core.problems import PROBLEMS

NODES = ("simulator", "controller")


def pair_commands(index, benchmark, prefix, cpu=None, python=sys.executable):
    """The two command lines of pair ``index`` (its namespace is ``prefix + str(index)``)."""
    ns = f"{prefix}{index}"
    commands = []
    for node in NODES:
        ros = ["-r", f"__ns:={ns}", "-r", f"/clock:={ns}/clock", "-p", f"benchmark:={benchmark}"]
        if node == "simulator":
            ros += ["-p", "mode:=lockstep"]
        if cpu is not None:
            ros += ["-p", f"cpu:={cpu}"]
        commands.append([python, "-m", f"mcsps_ros.nodes.{node}", "--ros-args", *ros])
    return ns, commands


def build_parser():
    parser = argparse.ArgumentParser(prog="fleet", description=__doc__.split("\n\n")[0],
                                     epilog="Each pair is `simulator --ros-args -r __ns:=NS -r /clock:=NS/clock -p "
                                            "mode:=lockstep` and `controller --ros-args -r __ns:=NS`.")
    parser.add_argument("--pairs", type=int, required=True, help="how many pairs (1 .. 64)")
    parser.add_argument("--benchmark", default="pendulum", choices=sorted(PROBLEMS))
    parser.add_argument("--prefix", default="/mcsps/p", help="namespace prefix; pair i is PREFIX<i> (default /mcsps/p)")
    parser.add_argument("--first", type=int, default=0, help="index of the first pair (default 0), for several "
                                                             "fleets on several hosts")
    parser.add_argument("--cpus", default="", help="comma-separated CPUs; pair i is pinned to the (i mod n)-th")
    return parser


def main(argv=None):
    parser = build_parser()
    args = parser.parse_args(argv)
    if not 1 <= args.pairs <= 64:
        parser.error(f"--pairs must be in 1 .. 64, got {args.pairs}")
    if args.first < 0:
        parser.error(f"--first must be >= 0, got {args.first}")
    if not args.prefix.startswith("/") or args.prefix.endswith("/") or " " in args.prefix:
        parser.error(f"--prefix must be an absolute name such as /mcsps/p, got {args.prefix!r}")
    try:
        cpus = [int(c) for c in args.cpus.split(",")] if args.cpus else []
    except ValueError:
        parser.error(f"--cpus must be comma-separated integers, got {args.cpus!r}")
    allowed = os.sched_getaffinity(0)
    if any(c not in allowed for c in cpus):
        parser.error(f"--cpus {args.cpus}: this process may only use CPUs {sorted(allowed)}")

    # In before any child exists: a signal from now on stops the children instead of killing us mid-start; a
    # second one exits at once (mcsps_ros.stopping).
    restore_signals = stopping.install("fleet")
    try:
        return _supervise(args, cpus)
    finally:
        restore_signals()


def _supervise(args, cpus):
    pairs = {}
    for i in range(args.first, args.first + args.pairs):
        ns, commands = pair_commands(i, args.benchmark, args.prefix, cpus[i % len(cpus)] if cpus else None)
        pairs[ns] = [subprocess.Popen(c, env=os.environ.copy()) for c in commands]
    names = ", ".join(pairs)
    print(f"fleet: {args.pairs} {args.benchmark} pair(s) in {names}; train on them with:\n"
          f"  optimizer --ros-args -p evaluator:=ros -p benchmark:={args.benchmark} -p \"pairs:=[{names}]\"",
          flush=True)
    alive = dict(pairs)
    while alive and stopping.received() is None:
        for ns, procs in list(alive.items()):
            codes = [p.poll() for p in procs]
            if any(c is not None for c in codes):
                print(f"fleet: pair {ns} lost a node (exit codes {codes}); the other pairs keep running",
                      file=sys.stderr, flush=True)
                _interrupt(procs)
                del alive[ns]
        time.sleep(0.2)  # a supervisor's poll; signals are handled by stop() meanwhile
    for procs in pairs.values():
        _interrupt(procs)
    for procs in pairs.values():
        for p in procs:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
    if stopping.received() is not None:
        print(f"fleet: stopped {len(pairs)} pair(s) ({stopping.signal_name(stopping.received())})", file=sys.stderr)
        return 0
    print("fleet: no pair is left", file=sys.stderr)
    return 1


def _interrupt(procs):
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGINT)

