"""Wall-clock checks the tests leave out (they depend on machine load): rates, latencies, run times.

* ``--rate``: a realtime simulator publishes at its plant's ``dt`` (acrobot, 0.01 s) and at
  ``dt / speed`` (pendulum at speed 5, 0.02 s): the least-squares period of the receive times over
  200 ticks, and the mean period of the header stamps, each within 5 % of the target.
* ``--replay``: ``replay --speed 4`` spreads a recording's states over its recorded span / 4 (the
  states' arrival span between 0.8 and 1.5 times that).
* ``--protocol``: ``optimizer`` with no arguments (the paper's pendulum protocol) ends within 45 s.
* ``--stall``: with the ros evaluator, the optimizer stops within 20 s of its controller being killed
  mid-episode (``episode_timeout`` 2 s).

Run on a quiet machine (``ROS_DOMAIN_ID`` as you like; every run uses its own namespace)::

    python benchmarks/realtime_rate.py            # all four
    python benchmarks/realtime_rate.py --rate
    python benchmarks/realtime_rate.py --json docs/data/realtime_rate.json   # also as one JSON document

Prints each measurement with its ratio to the target and exits 1 if any is outside its bound.
"""

import argparse
import contextlib
import os
import signal
import subprocess
import sys
import tempfile
import time
import uuid

import numpy as np

import run_info

# Every measurement of this run, for --json.
MEASURED = []

TOLERANCE = 0.05


def node_command(name, namespace, *params):
    args = ["-r", f"__ns:={namespace}"]
    for p in params:
        args += ["-p", p]
    return [sys.executable, "-m", f"mcsps_ros.nodes.{name}", "--ros-args", *args]


def start(cmd, log):
    return subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)


def stop(*procs):
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGINT)
    for p in procs:
        try:
            p.wait(timeout=10)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


class Receiver:
    """A node of this process that records (receive time, message) on one topic."""

    def __init__(self, topic, msg_type):
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.qos import QoSProfile, ReliabilityPolicy

        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node(f"rate_probe_{uuid.uuid4().hex[:6]}", context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.received = []
        self.node.create_subscription(msg_type, topic, lambda m: self.received.append((time.monotonic(), m)),
                                      QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE))

    def spin_until(self, done, timeout):
        deadline = time.monotonic() + timeout
        while not done() and time.monotonic() < deadline:
            self.executor.spin_once(timeout_sec=0.01)
        return done()

    def close(self):
        import rclpy

        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)


def report(what, measured, target, low, high, unit=""):
    ratio = measured / target
    ok = low <= ratio <= high
    MEASURED.append({"check": what, "measured": round(measured, 4), "target": target, "unit": unit.strip(),
                     "bounds": [low, high], "ratio": round(ratio, 4), "ok": ok})
    print(f"{what}: {measured:.4g}{unit} (target {target:.4g}{unit}, ratio {ratio:.3f}, bound "
          f"[{low:g}, {high:g}]) {'ok' if ok else 'OUT OF BOUNDS'}")
    return ok


def check_rate(log):
    from sensor_msgs.msg import JointState

    ok = True
    for benchmark, dt, speed in (("acrobot", 0.01, 1.0), ("pendulum", 0.1, 5.0)):
        ns = f"/rate_{uuid.uuid4().hex[:8]}"
        sim = start(node_command("simulator", ns, f"benchmark:={benchmark}", "mode:=realtime", f"speed:={speed}"),
                    log)
        receiver = Receiver(f"{ns}/state", JointState)
        try:
            n = 200
            if not receiver.spin_until(lambda: len(receiver.received) >= 20, 30.0):
                print(f"realtime {benchmark}: no states within 30 s")
                ok = False
                continue
            first = len(receiver.received)
            receiver.spin_until(lambda: len(receiver.received) > first + n, 60.0)
            window = receiver.received[first:first + n + 1]
        finally:
            receiver.close()
            stop(sim)
        target = dt / speed
        times = np.array([t for t, _ in window])
        # Least squares against the tick index: one late delivery at an end would skew a two-point mean.
        period = np.polyfit(np.arange(len(times)), times - times[0], 1)[0]
        stamps = np.array([m.header.stamp.sec + 1e-9 * m.header.stamp.nanosec for _, m in window])
        ok &= report(f"realtime {benchmark} at speed {speed:g}, receive period", period * 1e3, target * 1e3,
                     1 - TOLERANCE, 1 + TOLERANCE, " ms")
        ok &= report(f"realtime {benchmark} at speed {speed:g}, stamp period", (stamps[-1] - stamps[0]) /
                     (len(stamps) - 1) * 1e3, target * 1e3, 1 - TOLERANCE, 1 + TOLERANCE, " ms")
    return ok


def check_replay(log):
    from sensor_msgs.msg import JointState

    from mcsps_ros.core.problems import make_problem
    from mcsps_ros.recording.bag import read_recording, record_best_policy

    speed = 4.0
    # Three episodes of a random pendulum policy: it falls within seconds, so the replay is short.
    problem = make_problem("pendulum")
    bag = os.path.join(tempfile.mkdtemp(prefix="replay_rate_"), "short.mcap")
    record_best_policy(problem, np.random.default_rng(1).uniform(-2.0, 2.0, problem.n_parameters), bag, key=99,
                       episodes=3)
    times = np.concatenate([e.times_ns for e in read_recording(bag).episodes]) / 1e9
    ns = f"/replay_{uuid.uuid4().hex[:8]}"
    receiver = Receiver(f"{ns}/state", JointState)
    child = start([sys.executable, "-m", "mcsps_ros.recording.replay", bag, "--speed", str(speed), "--namespace", ns,
                   "--wait-for-subscribers", "20"], log)
    try:
        receiver.spin_until(lambda: child.poll() is not None and len(receiver.received) >= len(times), 600.0)
    finally:
        stop(child)
        receiver.close()
    arrival = receiver.received[-1][0] - receiver.received[0][0]
    return report("replay at speed 4, arrival span", arrival, (times[-1] - times[0]) / speed, 0.8, 1.5, " s")


def check_protocol(log):
    with tempfile.TemporaryDirectory() as cwd:
        start_time = time.monotonic()
        code = subprocess.call(node_command("optimizer", f"/protocol_{uuid.uuid4().hex[:8]}"), cwd=cwd, stdout=log,
                               stderr=subprocess.STDOUT)
        took = time.monotonic() - start_time
    if code != 0:
        print(f"optimizer with no arguments: exit {code}")
        return False
    return report("optimizer with no arguments (paper's pendulum protocol), wall time", took, 45.0, 0, 1, " s")


def check_stall(log):
    from std_msgs.msg import Float64

    ns = f"/stall_{uuid.uuid4().hex[:8]}"
    bench = "benchmark:=acrobot"
    sim = start(node_command("simulator", ns, "mode:=lockstep", bench), log)
    ctl = start(node_command("controller", ns, bench), log)
    opt = start(node_command("optimizer", ns, bench, "evaluator:=ros", "iterations:=50", "swarm.size:=4",
                             "episode_timeout:=2.0", "bag_path:=none"), log)
    receiver = Receiver(f"{ns}/reward", Float64)
    try:
        # 300 steps into the fifth 2000-step episode: inside an episode.
        if not receiver.spin_until(lambda: len(receiver.received) >= 4 * 2000 + 300 or opt.poll() is not None,
                                   300.0) or opt.poll() is not None:
            print("stall: the optimizer ended or never got going")
            return False
        ctl.kill()
        killed = time.monotonic()
        try:
            opt.wait(timeout=120)
        except subprocess.TimeoutExpired:
            print("stall: the optimizer did not stop within 120 s")
            return False
        took = time.monotonic() - killed
    finally:
        receiver.close()
        stop(opt, sim, ctl)
    return report("optimizer stop after its controller is killed (episode_timeout 2 s)", took, 20.0, 0, 1, " s")


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    checks = {"rate": check_rate, "replay": check_replay, "protocol": check_protocol, "stall": check_stall}
    for name in checks:
        p.add_argument(f"--{name}", action="store_true", help=f"run the {name} check only (combinable)")
    run_info.add_json_argument(p)
    args = p.parse_args(argv)
    if args.json == "-":  # the document alone on stdout
        with contextlib.redirect_stdout(sys.stderr):
            status = run_checks(checks, args)
    else:
        status = run_checks(checks, args)
    if args.json:
        run_info.write(run_info.document("realtime_rate", MEASURED, argv), args.json)
    return status


def run_checks(checks, args):
    chosen = [name for name in checks if getattr(args, name)] or list(checks)
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    ok = True
    with tempfile.TemporaryFile("w+") as log:   # the nodes' output, shown if a check fails
        for name in chosen:
            passed = checks[name](log)
            ok &= passed
            if not passed:
                log.seek(0)
                print(log.read()[-4000:], file=sys.stderr)
            log.seek(0)
            log.truncate()
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
