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
  anyway, and every message then wakes a thread on a CPU that is awake;
* a fleet of 1, 2 and 4 pairs (``--pairs``), each pair its own two processes
  in its own namespace, the episodes handed to whichever pair is free
  (``RosRollouts(pairs=...)``, as ``optimizer -p pairs:=[...]`` does).

Every step is a round trip (state -> controller -> command -> simulator) plus
the reward, applied force and /clock messages. Run::

    python benchmarks/ros_loop.py [--episodes 5] [--benchmark pendulum] [--pairs 1,2,4]
    python benchmarks/ros_loop.py --json docs/data/ros_loop.json   # also as one JSON document

It checks that all give the same returns and step counts, and prints steps/s,
how many times faster the batch engine is and, for the fleet, the speed-up
over one pair. Target: >= 3000 steps/s across processes on a quiet 2-core
machine.
"""

import argparse
import contextlib
import os
import subprocess
import sys
import time

import numpy as np
import rclpy
from rclpy.node import Node
from rclpy.parameter import Parameter

import run_info

from mcsps_ros.core.problems import make_problem
from mcsps_ros.core.rng import rollout_key
from mcsps_ros.core.search import MonteCarloSwarmPolicySearch
from mcsps_ros.nodes.common import pin_to_cpu
from mcsps_ros.nodes.controller import ControllerNode
from mcsps_ros.nodes.fleet import pair_commands
from mcsps_ros.nodes.ros_evaluator import RosRollouts
from mcsps_ros.nodes.simulator import SimulatorNode


def trained_policy(problem, seed=0, iterations=150):
    """A policy that runs long episodes (pendulum: balances), from a quick batch search."""
    search = MonteCarloSwarmPolicySearch(problem, seed=seed, retest_trajectories=20)
    search.run(iterations, lambda r: r.best_metric < 0.99 * problem.max_steps)
    return search.best()[0]


def through_ros(rollouts, params, episodes, key):
    """(seconds, Rollouts) of ``episodes[1:]`` through a ready RosRollouts (``episodes[0]`` warms up every pair:
    first messages, JIT dispatch, the policy swapped in)."""
    rollouts.rollout(np.repeat(params[None, :], len(rollouts.pairs), axis=0),
                     np.full((len(rollouts.pairs), 1), episodes[0]), key)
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


def separate_processes(problem, params, episodes, key, namespace, cpu=-1, n_pairs=None):
    """Simulator and controller as their own processes (the environment passed through unchanged).

    ``cpu >= 0`` pins both and this process to that CPU (for good: run it last). ``n_pairs``: a fleet of that
    many pairs as ``fleet`` starts them (``<namespace>/p<i>``, /clock remapped), instead of one pair in
    ``namespace``.
    """
    if n_pairs is None:
        pairs = None
        commands = [[sys.executable, "-m", f"mcsps_ros.nodes.{name}", "--ros-args", "-r", f"__ns:={namespace}",
                     "-p", f"benchmark:={problem.name}", "-p", f"cpu:={cpu}", *extra]
                    for name, extra in (("simulator", ["-p", "mode:=lockstep"]), ("controller", []))]
    else:
        commands, pairs = [], []
        for i in range(n_pairs):
            ns, pair = pair_commands(i, problem.name, f"{namespace}/p")
            commands += pair
            pairs.append(ns)
    procs = [subprocess.Popen(c, env=os.environ.copy(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
             for c in commands]
    executor = rclpy.experimental.EventsExecutor()
    node = Node("ros_loop", namespace=namespace)
    executor.add_node(node)
    pin_to_cpu(cpu, "ros_loop")
    try:
        rollouts = RosRollouts(problem, node, executor, pairs=pairs)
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
    parser.add_argument("--pairs", default="1,2,4", help="fleet sizes to time (comma-separated; empty: none)")
    parser.add_argument("--fleet-episodes", type=int, default=8, help="timed episodes per fleet size")
    run_info.add_json_argument(parser)
    args = parser.parse_args(argv)
    if args.json == "-":  # the document alone on stdout
        with contextlib.redirect_stdout(sys.stderr):
            return measure(args, argv)
    return measure(args, argv)


def measure(args, argv):
    """Time every setup, print the tables (and write the --json document); returns the exit status."""
    measured = []  # --json rows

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

    sizes = [int(n) for n in args.pairs.split(",") if n]
    fleet_episodes = np.arange(2000, 2000 + args.fleet_episodes + 1, dtype=np.int64)
    fleet_batch = problem.rollout(params[None, :], fleet_episodes[None, 1:], key)
    fleet_rows = []
    rclpy.init()
    try:
        rows.append(("ROS, 3 nodes in 1 process", *one_process(problem, params, episodes, key, "/ros_loop_one")))
        rows.append(("ROS, simulator + controller as 2 processes",
                     *separate_processes(problem, params, episodes, key, "/ros_loop_two")))
        for n in sizes:
            fleet_rows.append((f"ROS, a fleet of {n} pair(s), {2 * n} processes",
                               *separate_processes(problem, params, fleet_episodes, key, f"/ros_loop_fleet{n}",
                                                   n_pairs=n)))
        rows.append((f"ROS, the same 3 processes on CPU {args.cpu} (cpu:={args.cpu})",
                     *separate_processes(problem, params, episodes, key, "/ros_loop_pinned", args.cpu)))
    finally:
        rclpy.try_shutdown()

    print(f"{args.benchmark}: {len(timed)} episodes, {steps} steps (lockstep: one round trip per step)")
    print(f"{'setup':50s} {'steps/s':>12s} {'batch / this':>13s}")
    status = 0
    for name, seconds, result in rows:
        same = np.array_equal(result.steps, batch.steps) and np.allclose(result.totals, batch.totals)
        rate = steps / seconds
        print(f"{name:50s} {rate:12,.0f} {batch_rate / rate:13,.0f}" + ("" if same else "  MISMATCH"))
        measured.append({"setup": name, "steps_per_s": round(rate), "batch_over_this": round(batch_rate / rate, 1),
                         "same_returns": bool(same)})
        status |= not same
    if fleet_rows:
        fleet_steps = int(fleet_batch.steps.sum())
        print(f"\nfleet: {len(fleet_episodes) - 1} episodes, {fleet_steps} steps, one episode per free pair")
        print(f"{'setup':50s} {'steps/s':>12s} {'vs 1 pair':>13s}")
        single = None
        for name, seconds, result in fleet_rows:
            same = np.array_equal(result.steps, fleet_batch.steps) and np.allclose(result.totals, fleet_batch.totals)
            rate = fleet_steps / seconds
            single = single or (rate if name.startswith("ROS, a fleet of 1 ") else None)
            ratio = f"{rate / single:13.2f}" if single else f"{'':13s}"
            print(f"{name:50s} {rate:12,.0f} {ratio}" + ("" if same else "  MISMATCH"))
            measured.append({"setup": name, "steps_per_s": round(rate), "fleet": True,
                             "vs_one_pair": round(rate / single, 3) if single else None, "same_returns": bool(same)})
            status |= not same
    print(f"(machine: {os.cpu_count()} CPUs)")
    if args.json:
        run_info.write(run_info.document("ros_loop", measured, argv, plant=args.benchmark, episodes=len(timed),
                                         steps=steps, fleet_episodes=args.fleet_episodes), args.json)
    return int(status)


if __name__ == "__main__":
    sys.exit(main())
