"""Lockstep steps per second through ROS, against the in-process batch engine.

What the ``ros`` evaluator costs: the same seeded episodes of one trained
pendulum policy (about 3000 steps each) run

* in the batch engine (``problem.rollout``, compiled, in-process);
* through ROS with the simulator, controller and evaluator nodes in one
  process on one EventsExecutor;
* through ROS with the simulator and the controller as separate processes
  (the evaluator in this one): the ``ros`` evaluator's real layout;
* the same, with all three processes pinned to one CPU (the nodes'
  ``cpu`` parameter): the pair works in turns, so nothing runs in parallel
  anyway, and every message then wakes a thread on a CPU that is awake.

Every step is a round trip (state -> controller -> command -> simulator) plus
the reward, applied force and /clock messages. Run::

    python benchmarks/ros_loop.py [--episodes 5] [--benchmark pendulum]

It checks that all give the same returns and step counts, and prints steps/s
and how many times faster the batch engine is. Target: >= 3000 steps/s
across processes on a quiet 2-core machine.
"""

import argparse
import os
import subprocess
import sys
import time

import numpy as np
import rclpy
from rclpy.node import Node
from rclpy.parameter import Parameter

from mcsps_ros.nodes.common import pin_to_cpu
from mcsps_ros.nodes.controller import ControllerNode
from mcsps_ros.nodes.ros_evaluator import RosRollouts
from mcsps_ros.nodes.simulator import SimulatorNode
from mcsps_ros.problems import make_problem
from mcsps_ros.rng import rollout_key
from mcsps_ros.search import MonteCarloSwarmPolicySearch


def trained_policy(problem, seed=0, iterations=150):
    """A policy that runs long episodes (pendulum: balances), from a quick batch search."""
    search = MonteCarloSwarmPolicySearch(problem, seed=seed, retest_trajectories=20)
    search.run(iterations, lambda r: r.best_metric < 0.99 * problem.max_steps)
    return search.best()[0]


def through_ros(rollouts, params, episodes, key):
    """(seconds, Rollouts) of the episodes through a ready RosRollouts."""
    rollouts.set_policy(params)
    rollouts.run_episode(key, episodes[0])  # warm-up: first messages, JIT dispatch
    start = time.perf_counter()
    result = rollouts.rollout(params[None, :], episodes[None, 1:], key)
    return time.perf_counter() - start, result


def one_process(problem, params, episodes, key, namespace):
    """All three nodes in this process, one EventsExecutor."""
    executor = rclpy.experimental.EventsExecutor()
    lockstep = [Parameter("mode", value="lockstep"), Parameter("benchmark", value=problem.name)]
    nodes = [SimulatorNode(namespace=namespace, parameter_overrides=lockstep),
             ControllerNode(namespace=namespace, parameter_overrides=lockstep[1:]),
             Node("ros_loop", namespace=namespace)]
    for n in nodes:
        executor.add_node(n)
    try:
        rollouts = RosRollouts(problem, nodes[2], executor)
        rollouts.wait_ready(20.0)
        return through_ros(rollouts, params, episodes, key)
    finally:
        for n in nodes:
            executor.remove_node(n)
            n.destroy_node()


def separate_processes(problem, params, episodes, key, namespace, cpu=-1):
    """Simulator and controller as their own processes (the environment passed through unchanged).

    ``cpu >= 0`` pins both and this process to that CPU (for good: run it last).
    """
    ros_args = ["--ros-args", "-r", f"__ns:={namespace}", "-p", f"benchmark:={problem.name}", "-p", f"cpu:={cpu}"]
    procs = [subprocess.Popen([sys.executable, "-m", f"mcsps_ros.nodes.{name}", *ros_args, *extra],
                              env=os.environ.copy(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
             for name, extra in (("simulator", ["-p", "mode:=lockstep"]), ("controller", []))]
    executor = rclpy.experimental.EventsExecutor()
    node = Node("ros_loop", namespace=namespace)
    executor.add_node(node)
    pin_to_cpu(cpu, "ros_loop")
    try:
        rollouts = RosRollouts(problem, node, executor)
        rollouts.wait_ready(30.0)
        return through_ros(rollouts, params, episodes, key)
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
        executor.remove_node(node)
        node.destroy_node()


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--benchmark", default="pendulum", choices=("pendulum", "mountain_car", "acrobot"))
    parser.add_argument("--episodes", type=int, default=5, help="timed episodes per setup")
    parser.add_argument("--cpu", type=int, default=0, help="CPU of the pinned setup")
    args = parser.parse_args(argv)

    problem = make_problem(args.benchmark)
    params = trained_policy(problem)
    key = rollout_key(np.random.SeedSequence(12345))
    episodes = np.arange(1000, 1000 + args.episodes + 1, dtype=np.int64)  # [0] is the ROS warm-up
    timed = episodes[1:]

    batch = problem.rollout(params[None, :], timed[None, :], key)  # the reference (and compilation)
    steps = int(batch.steps.sum())
    # The batch rate from 200 episodes (a few tenths of a second), best of 3: a 5-episode call is too short to
    # time. One row per episode, so the deterministic acrobot runs them all too (it runs one per row).
    rows_params = np.repeat(params[None, :], 200, axis=0)
    many = np.arange(10 ** 6, 10 ** 6 + 200)[:, None]
    batch_rate = 0.0
    for _ in range(3):
        start = time.perf_counter()
        big = problem.rollout(rows_params, many, key)
        batch_rate = max(batch_rate, big.steps.sum() / (time.perf_counter() - start))
    rows = [("batch engine (compiled, in-process)", steps / batch_rate, batch)]

    rclpy.init()
    try:
        rows.append(("ROS, 3 nodes in 1 process", *one_process(problem, params, episodes, key, "/ros_loop_one")))
        rows.append(("ROS, simulator + controller as 2 processes",
                     *separate_processes(problem, params, episodes, key, "/ros_loop_two")))
        rows.append((f"ROS, the same 3 processes on CPU {args.cpu} (cpu:={args.cpu})",
                     *separate_processes(problem, params, episodes, key, "/ros_loop_pinned", args.cpu)))
    finally:
        rclpy.try_shutdown()

    print(f"{args.benchmark}: {len(timed)} episodes, {steps} steps (lockstep: one round trip per step)")
    print(f"{'setup':50s} {'steps/s':>12s} {'batch / this':>13s}")
    for name, seconds, result in rows:
        same = np.array_equal(result.steps, batch.steps) and np.allclose(result.totals, batch.totals)
        rate = steps / seconds
        print(f"{name:50s} {rate:12,.0f} {batch_rate / rate:13,.0f}" + ("" if same else "  MISMATCH"))
        if not same:
            return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
