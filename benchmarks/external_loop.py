"""Episodes per second of the ``external`` evaluator, against the built-in ``ros`` route on comparable episodes.

What tuning someone else's system through ROS costs per episode. The same layout for both routes: the
simulator and the controller as processes of their own (one pair or copy per namespace), the evaluator in
this process, episodes handed to whichever copy is free:

* ``external``: the examples/pid_tuning package (``motor_simulator`` and ``pid_controller``, 150 steps an
  episode by default), driven by :class:`~mcsps_ros.nodes.external_evaluator.ExternalRollouts` as
  ``optimizer -p evaluator:=external`` drives it: per episode, the gains set on the controller
  (``SetParametersAtomically``), the seed on the simulator (``SetParameters``), a ``reset`` call, and the
  episode's ``episode_return`` and ``done`` awaited. A new set of gains for every episode (a swarm asks for a
  new position or a personal best each time);
* ``ros``: the built-in mountain car (``simulator -p mode:=lockstep`` and ``controller``) with a policy that
  reaches the goal in about 80 to 170 steps, driven by
  :class:`~mcsps_ros.nodes.ros_evaluator.RosRollouts` as ``optimizer -p evaluator:=ros`` drives it: a reset
  message per episode, a policy swap only when the policy changes (one policy for every episode here: the
  route's best case).

Each route runs with 1 and 2 copies. Every step is a round trip (measurement or state -> controller ->
command -> simulator); the built-in pair also publishes the applied force and /clock per step. The returns
are checked against each route's offline reference (``run_episode``, the batch engine). Run::

    python benchmarks/external_loop.py [--episodes 30] [--copies 1,2]
    python benchmarks/external_loop.py --json docs/data/external_loop.json   # also as one JSON document
"""

import argparse
import contextlib
import os
import subprocess
import sys
import time

import numpy as np
import rclpy
from rclpy.experimental import EventsExecutor
from rclpy.node import Node

import run_info

from mcsps_ros.core.external import ExternalTask, episode_seed
from mcsps_ros.core.problems import make_problem
from mcsps_ros.core.rng import rollout_key
from mcsps_ros.nodes import external_evaluator
from mcsps_ros.nodes.external_evaluator import ExternalRollouts
from mcsps_ros.nodes.fleet import pair_commands
from mcsps_ros.nodes.ros_evaluator import RosRollouts

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
EXAMPLE = os.path.join(ROOT, "examples", "pid_tuning")
sys.path.insert(0, EXAMPLE)
from pid_tuning.episode import run_episode  # noqa: E402

TASK = {"external.target_node": "pid_controller", "external.parameters": ["kp", "ki", "kd"],
        "external.lower": [0.0, 0.0, 0.0], "external.upper": [2.5, 20.0, 0.01], "external.reset_service": "reset",
        "external.seed_parameter": "motor_simulator:seed", "external.return_topic": "episode_return",
        "external.done_topic": "done"}


def pumping_policy():
    """Mountain-car parameters that push the way the car moves: the goal in 80-170 steps (as tests/conftest.py)."""
    q = np.zeros(30)
    for i0 in range(3):
        q[1 + 3 * i0] = 50.0
        q[21 + 3 * i0 + 2] = 50.0
    return q


@contextlib.contextmanager
def processes(commands, env):
    procs = [subprocess.Popen(c, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL) for c in commands]
    try:
        yield procs
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()


def timed(run, warm_up):
    """(seconds, result) of ``run()`` after ``warm_up()`` (first messages, first replies, every copy used once)."""
    warm_up()
    start = time.perf_counter()
    result = run()
    return time.perf_counter() - start, result


def external_route(n_copies, episodes, prefix):
    """(seconds, totals, steps, the offline totals) of ``episodes`` episodes on ``n_copies`` copies of the example."""
    env = os.environ.copy()
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [EXAMPLE, env.get("PYTHONPATH")]))
    namespaces = [f"{prefix}{i}" for i in range(n_copies)]
    commands = [[sys.executable, "-m", f"pid_tuning.{module}", "--ros-args", "-r", f"__ns:={ns}"]
                for ns in namespaces for module in ("simulator_node", "controller_node")]
    rng = np.random.default_rng(1)
    gains = rng.uniform([0.5, 2.0, 0.0], [1.5, 10.0, 0.005], (episodes, 3))  # a new set for every episode
    warm = rng.uniform([0.5, 2.0, 0.0], [1.5, 10.0, 0.005], (n_copies, 3))
    key = 12345
    with processes(commands, env):
        executor = EventsExecutor()
        node = Node("external_loop", namespace=prefix.rstrip("/") + "_client")
        executor.add_node(node)
        try:
            rollouts = ExternalRollouts(node, executor, ExternalTask.from_values(TASK), namespaces,
                                        episode_timeout=10.0, first_timeout=30.0)
            rollouts.wait_ready(60.0)
            seconds, (totals, _) = timed(
                lambda: rollouts(gains, np.arange(episodes)[:, None], key),
                lambda: rollouts(warm, np.arange(10 ** 6, 10 ** 6 + n_copies)[:, None], key))
        finally:
            executor.remove_node(node)
            node.destroy_node()
    offline = [run_episode(*gains[e], episode_seed(key, e)) for e in range(episodes)]
    return seconds, totals[:, 0], np.array([s for _, s in offline]), np.array([r for r, _ in offline])


def ros_route(n_copies, episodes, prefix):
    """(seconds, totals, steps, the batch engine's totals) of ``episodes`` mountain-car episodes on ``n_copies``
    built-in pairs."""
    problem = make_problem("mountain_car")
    params = pumping_policy()
    key = rollout_key(np.random.SeedSequence(12345))
    commands, pairs = [], []
    for i in range(n_copies):
        ns, pair = pair_commands(i, problem.name, prefix)
        commands += pair
        pairs.append(ns)
    with processes(commands, os.environ.copy()):
        executor = EventsExecutor()
        node = Node("external_loop", namespace=prefix.rstrip("/") + "_client")
        executor.add_node(node)
        try:
            rollouts = RosRollouts(problem, node, executor, pairs=pairs, first_timeout=30.0)
            rollouts.wait_ready(60.0)
            seconds, result = timed(
                lambda: rollouts.rollout(params[None, :], np.arange(episodes)[None, :], key),
                lambda: rollouts.rollout(np.repeat(params[None, :], n_copies, axis=0),
                                         np.arange(10 ** 6, 10 ** 6 + n_copies)[:, None], key))
        finally:
            executor.remove_node(node)
            node.destroy_node()
    batch = problem.rollout(params[None, :], np.arange(episodes)[None, :], key)
    return seconds, result.totals[0], batch.steps[0], batch.totals[0]


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=30, help="timed episodes per setup")
    parser.add_argument("--copies", default="1,2", help="copies (pairs) to time, comma-separated")
    run_info.add_json_argument(parser)
    args = parser.parse_args(argv)
    if args.json == "-":  # the document alone on stdout
        with contextlib.redirect_stdout(sys.stderr):
            return measure(args, argv)
    return measure(args, argv)


def measure(args, argv):
    external_evaluator.DISCOVERY_SETTLE = 1.0  # as the optimizer: a settle before the first episode
    rows, status = [], 0
    copies = [int(n) for n in args.copies.split(",") if n]
    rclpy.init()
    try:
        for route, run, what in (("external", external_route, "examples/pid_tuning (motor_simulator, pid_controller)"),
                                 ("ros", ros_route, "built-in mountain car (simulator, controller)")):
            for n in copies:
                seconds, totals, steps, reference = run(n, args.episodes, f"/external_loop_{route}{n}/c")
                same = bool(np.array_equal(totals, reference))
                rows.append({"setup": f"{route}: {what}, {n} cop{'y' if n == 1 else 'ies'}", "route": route,
                             "copies": n, "episodes": args.episodes, "steps": int(steps.sum()),
                             "episodes_per_s": round(args.episodes / seconds, 1),
                             "steps_per_s": round(int(steps.sum()) / seconds),
                             "same_returns": same})
                status |= not same
    finally:
        rclpy.try_shutdown()
    print(f"{'setup':75s} {'episodes/s':>11s} {'steps/s':>9s} {'mean steps':>11s}")
    for r in rows:
        print(f"{r['setup']:75s} {r['episodes_per_s']:11.1f} {r['steps_per_s']:9,d} {r['steps'] / r['episodes']:11.1f}"
              + ("" if r["same_returns"] else "  MISMATCH"))
    print(f"(machine: {os.cpu_count()} CPUs)")
    if args.json:
        run_info.write(run_info.document("external_loop", rows, argv, episodes=args.episodes), args.json)
    return int(status)


if __name__ == "__main__":
    sys.exit(main())
