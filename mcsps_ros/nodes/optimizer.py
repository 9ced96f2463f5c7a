"""``optimizer`` node: runs the Monte-Carlo swarm policy search and publishes its progress.

With no arguments it runs the paper's pendulum protocol (25 particles, 200
iterations, M = 1, the best re-tested on 500 fresh trajectories) with the
in-process ``batch`` evaluator, logs progress, writes an MCAP of the final
best policy to ``bags/<benchmark>_best_<seed>.mcap`` and exits 0. With
``evaluator: ros`` every fitness estimate runs through a lockstep
simulator/controller pair in its namespace (:mod:`.ros_evaluator`). With
``evaluator: external`` it tunes the ``external.parameters`` of any node
against any episodic simulator (:mod:`.external_evaluator`, ``docs/tuning.md``):
the fitness is the episode's return, no MCAP is written, and at the end the best
values are set on the target node (``external.apply_best``) and printed on
stdout as a params-file block.

Published (see ``msg_docs/optimizer.md``): ``progress`` after every iteration,
``swarm_fitness`` (the stored estimate of every personal best) and
``best_policy`` (latched) whenever the best changes, and at the end the final
selection's choice. Each new best is also pushed into ``display_controller``
when one is running, without waiting for it, so a realtime simulator shows the
current best. Before it exits, the node waits (at most :data:`SETTLE_SECONDS`)
until ``best_policy``'s subscribers have the last best and the display
controller holds it: what a process leaves behind would otherwise go with it.

Exit status: 0 done, 1 the ros or external evaluator failed or the MCAP could not be
written (message logged), 2 bad configuration, 130 interrupted by SIGINT or
SIGTERM at any moment (a line logged saying what was interrupted: start-up,
the iteration, the final selection, setting the best values, the wait for
the last best to be taken, or the MCAP write, whose unfinished file is removed).
"""

if __name__ == "__main__":  # python -m: the signal handler goes in before the imports below
    from mcsps_ros.entry import optimizer as _entry

    raise SystemExit(_entry())


import json
import os
import time

import numpy as np
from rcl_interfaces.msg import ParameterDescriptor
from rcl_interfaces.srv import SetParameters
from rclpy.duration import Duration
from rclpy.node import Node
from rclpy.parameter import Parameter
from std_msgs.msg import Float64MultiArray, MultiArrayDimension

from .. import config, topics
from .. import stopping
from ..core import warmup
from ..core.external import ExternalProblem, ExternalTask, params_file_block, target_values
from ..core.problems import make_problem
from ..core.search import MonteCarloSwarmPolicySearch
from ..recording import checkpoint
from . import signals
from .common import LATCHED_QOS, PROGRESS_QOS, UPDATE_QOS, declare_parameters, policy_request, resolve, run_node
from .external_evaluator import ExternalRollouts
from .ros_evaluator import ResentCall, RosEvaluationError, RosRollouts, make_ros_evaluator

EVALUATION_CONTROLLER = "controller"  # the ros evaluator's controller, in the optimizer's namespace
SETTLE_SECONDS = 10.0  # at most this long at the end for the last best to reach its subscribers and the display
# external: re-tests of more episodes than this get a warning (the protocol defaults are for the built-in plants)
EXTERNAL_RETEST_WARNING = 50


def array_msg(values, label):
    """A Float64MultiArray with one labelled dimension (``label`` says what the entries are)."""
    data = [float(v) for v in values]
    msg = Float64MultiArray(data=data)
    msg.layout.dim = [MultiArrayDimension(label=label, size=len(data), stride=len(data))]
    return msg


class OptimizerNode(Node):
    """The search under ``/mcsps``; its parameters are listed in :data:`mcsps_ros.config.SCHEMA`."""

    def __init__(self, **kwargs):
        kwargs.setdefault("namespace", topics.DEFAULT_NAMESPACE)
        super().__init__("optimizer", **kwargs)
        self.p = p = declare_parameters(self, "optimizer")
        p["pairs"] = self._declare_pairs()
        external = self._declare_external()
        self.task = None
        options = {}
        try:
            if p["evaluator"] == "external":
                self.task = ExternalTask.from_values(external)
                self.problem = ExternalProblem(self.task.names, self.task.lower, self.task.upper,
                                               target=self.task.target_node)
                # One particle per request: a look-ahead's unused rows would be real episodes thrown away.
                options["ahead"] = 1
                if self.task.episode_duration > 0 and not self.get_parameter("use_sim_time").value \
                        and p["episode_timeout"] <= self.task.episode_duration:
                    raise ValueError(f"episode_timeout = {p['episode_timeout']!r} s must exceed "
                                     f"external.episode_duration = {self.task.episode_duration!r} s (wall time)")
            else:
                self.problem = make_problem(p["benchmark"])
            self.search = MonteCarloSwarmPolicySearch(
                self.problem, seed=p["seed"], trajectories=p["trajectories"],
                retest_trajectories=p["retest_trajectories"], size=p["swarm.size"], topology=p["swarm.topology"],
                update=p["swarm.update"], personal_best=p["swarm.personal_best"], **options)
        except ValueError as exc:
            raise config.ConfigError(f"node {self.get_fully_qualified_name()}: {exc}") from None
        # best_policy's layout label says what its entries are: the tuned values' names for external.
        self.best_label = ",".join(self.task.names) if self.task is not None else topics.POLICY_PARAMETER
        self.progress_pub = self.create_publisher(Float64MultiArray, topics.PROGRESS, PROGRESS_QOS)
        self.fitness_pub = self.create_publisher(Float64MultiArray, topics.SWARM_FITNESS, UPDATE_QOS)
        self.best_pub = self.create_publisher(Float64MultiArray, topics.BEST_POLICY, LATCHED_QOS)
        self.display = self._display_client(p["display_controller"])
        self.best_position = None
        self.pushed = None  # the best the display controller last answered for
        self.push = None  # (ResentCall, position) of the push not yet answered
        self.display_seen = False

    def _declare_pairs(self):
        """The ``pairs`` parameter (a string array without default: unset means this namespace's pair)."""
        spec = config.SCHEMA["optimizer"]["pairs"]
        value = self.declare_parameter("pairs", Parameter.Type.STRING_ARRAY,
                                       ParameterDescriptor(description=spec.doc, read_only=True)).value
        if value is None:
            return []
        config.check_value("optimizer", "pairs", list(value), f"node {self.get_fully_qualified_name()}")
        return [resolve(self, ns).rstrip("/") or "/" for ns in value]

    def _declare_external(self):
        """The external.* parameters (the arrays are declared typed, without default: unset is ``None``)."""
        values = {}
        typed = {"str_list": Parameter.Type.STRING_ARRAY, "float_list": Parameter.Type.DOUBLE_ARRAY}
        source = f"node {self.get_fully_qualified_name()}"
        for name, spec in config.SCHEMA["optimizer"].items():
            if not name.startswith("external."):
                continue
            if spec.kind not in typed:
                values[name] = self.p[name]
                continue
            try:
                value = self.declare_parameter(name, typed[spec.kind],
                                               ParameterDescriptor(description=spec.doc, read_only=True)).value
            except Exception as exc:  # rclpy's type errors name neither file nor key clearly
                raise config.ConfigError(f"{source}: parameter '{name}': {exc}") from None
            if value is not None:
                value = list(value)
                config.check_value("optimizer", name, value, source)
            values[name] = value
        return values

    def _evaluation_controllers(self):
        return [f"{ns.rstrip('/')}/{EVALUATION_CONTROLLER}" for ns in self.p["pairs"] or [self.get_namespace()]]

    def _display_client(self, name):
        if not name or self.p["evaluator"] == "external":  # external: no controller of ours to show the best
            return None
        target = resolve(self, name)
        if self.p["evaluator"] == "ros" and target in self._evaluation_controllers():
            # Pushing the best there would race with the evaluator's own swaps.
            self.get_logger().info(f"not pushing bests into {target}: the ros evaluator uses it")
            return None
        return self.create_client(SetParameters, f"{target}/set_parameters")

    # -- reporting ------------------------------------------------------------------------------
    def publish_progress(self, record):
        self.progress_pub.publish(array_msg(
            [record.iteration, record.best_estimate, record.best_metric, record.trajectories_used, record.seconds],
            ",".join(topics.PROGRESS_FIELDS)))

    def report(self, record):
        """Publish one iteration's progress, the swarm's fitnesses and (if changed) the best policy."""
        # Fitnesses first, so a monitor shows them on this iteration's progress line.
        self.fitness_pub.publish(array_msg(self.search.swarm.best_fitness, "personal_best_estimate"))
        self.publish_progress(record)
        self.publish_best(self.search.best()[0])
        if record.iteration % self.p["log_every"] == 0 or record.iteration == self.p["iterations"]:
            self.get_logger().info(
                f"iteration {record.iteration:5d}  best estimate {record.best_estimate:10.4f}  "
                f"{self.problem.metric_name} {self._metric(record.best_metric)}  trajectories "
                f"{record.trajectories_used}  {record.seconds:.3f} s")

    def _metric(self, value):
        # The built-in plants' metrics are step counts; an external return has any scale.
        return f"{value:{getattr(self.problem, 'metric_format', '8.1f')}}"

    def publish_best(self, position):
        """Publish ``position`` on ``best_policy`` unless it is the last one published; push it to the display."""
        if self.best_position is None or not np.array_equal(position, self.best_position):
            self.best_position = position
            self.best_pub.publish(array_msg(position, self.best_label))
        self._push(position)

    def _push(self, position):
        """Send ``position`` to the display controller until it answers; never wait for it.

        Called every iteration, so a controller discovered late still gets the current best. A request or
        reply can be lost while discovery is half done (the client sees the service before the service
        sees the client), so an unanswered push is resent (:class:`~.ros_evaluator.ResentCall`); a newer
        best, or the controller gone, replaces it.
        """
        if self.display is None:
            return
        ready = self.display.service_is_ready()
        if ready and not self.display_seen:
            self.display_seen = True
            self.get_logger().info(f"found {self.display.srv_name}: each new best goes there")
        if self.push is not None:
            call, sent = self.push
            response = call.poll(time.monotonic())
            if response is not None:
                self.push, self.pushed = None, sent
                results = response.results
                if not (results and results[0].successful):
                    reason = results[0].reason if results else "no result"
                    self.get_logger().warning(f"{self.display.srv_name} refused the best policy: {reason}",
                                              once=True)
            elif ready and np.array_equal(sent, position):
                return
            else:
                call.cancel()
                self.push = None
        if not ready or (self.pushed is not None and np.array_equal(self.pushed, position)):
            return
        self.push = (ResentCall(self.display, policy_request(position), time.monotonic()), position)

    def settle(self, executor, position):
        """Before exit: wait until ``best_policy``'s subscribers have acknowledged the last best and the
        display controller (if one is up) has answered for ``position``, at most :data:`SETTLE_SECONDS`
        (then a warning says which one did not). Raises :class:`~.signals.Interrupted` after a signal.
        """
        deadline = time.monotonic() + SETTLE_SECONDS
        while not self.best_pub.wait_for_all_acked(Duration(seconds=0.05)):
            executor.spin_once(timeout_sec=0)  # raises Interrupted after a signal
            if time.monotonic() > deadline:
                self.get_logger().warning(f"a subscriber of {self.best_pub.topic_name} did not acknowledge the "
                                          f"last best in {SETTLE_SECONDS:.0f} s")
                return
        while self.display is not None and self.display.service_is_ready():
            self._push(position)
            if self.push is None:
                return
            executor.spin_once(timeout_sec=0.05)
            if time.monotonic() > deadline:
                self.get_logger().warning(f"{self.display.srv_name} did not answer for the last best in "
                                          f"{SETTLE_SECONDS:.0f} s")
                return

    # -- the run ----------------------------------------------------------------------------------
    def run(self, executor):
        """Run the search to the end and write the MCAP; returns the exit status (130: interrupted)."""
        p = self.p
        checkpoints = self.open_checkpoint()  # before the pairs: a wrong checkpoint stops the node at once
        # A resumed run's progress starts from iteration 0 too (transient_local): a watcher sees one history.
        for record in self.search.history:
            self.publish_progress(record)
        if p["evaluator"] == "ros":
            rollouts = RosRollouts(self.problem, self, executor, EVALUATION_CONTROLLER, p["episode_timeout"],
                                   pairs=p["pairs"], first_timeout=p["startup_timeout"])
            names = ", ".join(pair.name for pair in rollouts.pairs)
            self.get_logger().info(f"ros evaluator: waiting up to {p['startup_timeout']:.0f} s for the "
                                   f"simulator/controller pair{'s' if len(rollouts.pairs) > 1 else ''} in {names}")
            if p["cpu"] < 0:
                self.get_logger().info("ros evaluator: lockstep runs about 1.4x faster with the simulator, the "
                                       "controller and this optimizer on one CPU: start all three with -p cpu:=0")
            try:
                rollouts.wait_ready(p["startup_timeout"])
            except signals.Interrupted as exc:
                self.get_logger().warning(f"{exc.signal_name} while waiting for the simulator and "
                                          f"{rollouts.controller}: stopping")
                return 130
            except RosEvaluationError as exc:
                self.get_logger().error(f"ros evaluator: {exc}; stopping")
                return 1
            batch = self.search.evaluator
            self.search.evaluator = make_ros_evaluator(rollouts, like=batch)
            self.search.evaluator.trajectories_used = batch.trajectories_used  # a resumed run's count
        if p["evaluator"] == "external":
            status = self.start_external(executor)
            if status is not None:
                return status
            subject = f"{self.task.target_node}'s {', '.join(self.task.names)}"
        else:
            subject = p["benchmark"]
        self.get_logger().info(
            f"MCSPS on {subject}: {p['swarm.size']} particles, {p['iterations']} iterations, "
            f"M = {p['trajectories']}, best re-tested on {p['retest_trajectories']} trajectories, seed {p['seed']}, "
            f"{p['evaluator']} evaluator")
        if p["evaluator"] != "external":
            # The kernels of this run, compiled (or loaded) now: one line first if they have to be compiled.
            with stopping.prompt_exit("compiling the kernels"):
                in_process = p["trajectories"] if p["evaluator"] == "batch" else p["retest_trajectories"]
                warmup.compile_kernels(p["benchmark"], trajectories=in_process,
                                       retest_trajectories=p["retest_trajectories"],
                                       record_episodes=p["bag_episodes"] if self.bag_path() else 0,
                                       log=self.get_logger().info)

        def after_iteration(record):
            self.report(record)
            if checkpoints is not None:
                self.write_checkpoint(checkpoints, record)
            executor.spin_once(timeout_sec=0)  # serve replies; raises Interrupted after a signal
            return True

        try:
            history = self.search.run(p["iterations"], after_iteration)
        except signals.Interrupted as exc:
            # Iterations 0 (the initial swarm) .. len - 1 are done and reported: the next one was stopped.
            self.get_logger().warning(f"{exc.signal_name}: interrupted at iteration {len(self.search.history)} "
                                      f"of {p['iterations']}; stopping without writing the MCAP")
            return 130
        except RosEvaluationError as exc:
            self.get_logger().error(f"{p['evaluator']} evaluator failed at iteration {self.search.swarm.iteration}: "
                                    f"{exc}; stopping")
            return 1
        finally:
            if checkpoints is not None:  # stopped (signal, failed pair): the last whole iteration, if not yet written
                self.write_checkpoint(checkpoints)
        last = history[-1]
        metric, chosen, position = last.best_metric, "", self.search.best()[0]
        if p["final_selection"]:
            try:  # external: the selection's episodes run on the user's system too
                sel = self.search.final_selection()
            except signals.Interrupted as exc:
                self.get_logger().warning(f"{exc.signal_name}: interrupted during the final selection; stopping")
                return 130
            except RosEvaluationError as exc:
                self.get_logger().error(f"{p['evaluator']} evaluator failed during the final selection: {exc}; "
                                        f"stopping")
                return 1
            metric, position = sel.metric, sel.position
            chosen = f", final selection: {sel.choice()}, {sel.trajectories_used} selection trajectories"
            self.publish_best(position)
        self.get_logger().info(
            f"final best: {self.problem.metric_name} {self._metric(metric).strip()} (mean over "
            f"{p['retest_trajectories']} fresh trajectories), {last.trajectories_used} trajectories, "
            f"{sum(r.seconds for r in history):.1f} s{chosen}")
        after = "writing the MCAP"
        if self.task is not None:
            after = "setting the best values"
            try:
                self.finish_external(executor, position)
            except signals.Interrupted as exc:
                self.get_logger().warning(f"{exc.signal_name}: interrupted while setting the best values on "
                                          f"the target; stopping")
                return 130
        try:
            self.settle(executor, position)
        except signals.Interrupted as exc:
            self.get_logger().warning(f"{exc.signal_name}: interrupted before the last best reached its "
                                      f"subscribers; stopping without {after}")
            return 130
        return self.write_bag() if self.task is None else 0

    # -- the external evaluator ---------------------------------------------------------------------
    def start_external(self, executor):
        """Find the copies of the user's system and make the problem's episodes run on them; ``None`` to go
        on, else the exit status (1: none can serve, 130: interrupted)."""
        p, task = self.p, self.task
        rollouts = ExternalRollouts(self, executor, task, p["pairs"], use_sim_time=self.get_parameter(
            "use_sim_time").value, episode_timeout=p["episode_timeout"], first_timeout=p["startup_timeout"])
        where = f" in each of the copies {rollouts.describe()}" if p["pairs"] else ""
        self.get_logger().info(f"external evaluator: waiting up to {p['startup_timeout']:.0f} s for "
                               f"{task.target_node}, {task.reset_service} and "
                               f"{task.reward_topic or task.return_topic}{where}")
        if p["retest_trajectories"] > EXTERNAL_RETEST_WARNING:
            self.get_logger().warning(f"retest_trajectories = {p['retest_trajectories']}: every new best is "
                                      f"re-tested on that many episodes of the system (and the final selection "
                                      f"runs as many per round); set it in the task file for a faster run")
        # The swarm's own kernels, loaded (or compiled) now, not in the middle of the first sweep's episodes.
        with stopping.prompt_exit("loading the swarm's kernels"):
            warmup._swarm_moves(self.problem)
        try:
            rollouts.wait_ready(p["startup_timeout"])
        except signals.Interrupted as exc:
            self.get_logger().warning(f"{exc.signal_name} while waiting for the system to tune: stopping")
            return 130
        except RosEvaluationError as exc:
            self.get_logger().error(f"external evaluator: {exc}; stopping")
            return 1
        self.external = rollouts
        self.problem.runner = rollouts
        return None

    def finish_external(self, executor, position):
        """Print the best values as a params-file block (stdout) and set them on the target(s) if asked."""
        task = self.task
        shown = ", ".join(f"{n} {float(v)!r}" for n, v in zip(task.names, position))
        # With copies in namespaces, the block names the target as it sits inside a copy.
        node_name = self.external.copies[0].target if not self.p["pairs"] else "/" + task.target_node.lstrip("/")
        block = params_file_block(node_name, target_values(task.parameters, position,
                                                           self.external.copies[0].arrays))
        self.get_logger().info(f"best values: {shown} (as a params-file block on stdout)")
        print(block, flush=True)
        if not task.apply_best:
            return
        for copy, why in self.external.apply(position, self.p["episode_timeout"]):
            if why is None:
                self.get_logger().info(f"set the best values on {copy.target}")
            else:
                self.get_logger().warning(f"could not set the best values on {copy.target}: {why}")

    def bag_path(self):
        """Where the final best policy's MCAP goes (``None``: not recorded)."""
        path = self.p["bag_path"]
        if path.lower() == "none":
            return None
        return path or os.path.join("bags", f"{self.p['benchmark']}_best_{self.p['seed']}.mcap")

    def write_bag(self):
        """Record ``bag_episodes`` re-test episodes of the final best policy to MCAP; returns the exit status.

        0 written (or not asked for), 1 failed, 130 interrupted by a signal:
        then no file is left under the name, and the log says so.
        """
        path = self.bag_path()
        if path is None:
            return 0
        try:
            from ..recording.bag import RecordingInterrupted, record_best_policy
        except ImportError as exc:
            self.get_logger().error(f"cannot write {path}: recording is not available ({exc})")
            return 1
        position, estimate = self.search.best()
        last = self.search.history[-1]
        metric, sel = last.best_metric, self.search.selection
        if sel is not None:  # final_selection ran: record its choice
            position, estimate, metric = sel.position, sel.estimate, sel.metric
        metadata = {"seed": self.p["seed"], "best_estimate": estimate, "best_metric": metric,
                    "iterations": last.iteration, "trajectories_used": last.trajectories_used,
                    "configuration": json.dumps(self.p, sort_keys=True), "recorded_by": "optimizer"}
        episodes = self.p["bag_episodes"]
        if os.path.exists(path):  # replaced whole once the new file is written, kept if the write fails
            self.get_logger().info(f"replacing existing {path}")
        self.get_logger().info(f"writing {path} ({episodes} episodes of the final best policy)")
        # Re-test stream: episodes the swarm never trained on.
        try:
            record_best_policy(self.problem, position, path, self.search.retester.key, episodes,
                               metadata, namespace=self.get_namespace(), stop=signals.received)
        except RecordingInterrupted as exc:
            left = (f"the unfinished {exc.left} is left" if exc.left is not None
                    else f"no file left under {path}")
            self.get_logger().warning(
                f"{signals.signal_name(signals.received())}: interrupted while writing {path} after "
                f"{exc.episodes} of {episodes} episodes; {left}")
            return 130
        except (OSError, ValueError) as exc:
            self.get_logger().error(f"cannot write {path}: {exc}")
            return 1
        self.get_logger().info(f"wrote {path} ({episodes} episodes of the final best policy)")
        return 0

    # -- checkpoints ------------------------------------------------------------------------------------
    def open_checkpoint(self):
        """The :class:`~mcsps_ros.recording.checkpoint.Checkpointer` of ``checkpoint_path`` (``None``: not asked for).

        If the file exists, its run is restored into the search first; a checkpoint of another
        configuration, or an unreadable one, is a configuration error (exit 2) naming the fields.
        """
        path, last = self.p["checkpoint_path"], self.p["iterations"]
        if not path:
            return None
        try:
            if os.path.exists(path):
                iteration = checkpoint.load_into(path, self.search)
                if iteration > last:
                    raise checkpoint.CheckpointError(f"checkpoint {path} is at iteration {iteration}, beyond "
                                                     f"iterations = {last}")
                self.get_logger().info(f"resuming from {path} at iteration {iteration}")
            return checkpoint.Checkpointer(path, self.p["checkpoint_every"], self.search, last=last)
        except checkpoint.CheckpointError as exc:
            raise config.ConfigError(f"node {self.get_fully_qualified_name()}: {exc}") from None

    def write_checkpoint(self, checkpoints, record=None):
        """After ``record``'s iteration: snapshot, and write when due; without a record: write the last snapshot
        if it is not yet (a run being stopped). A failed write is logged and the run goes on: the file stays whole."""
        try:
            if record is not None:
                checkpoints.after_iteration(record)
            elif checkpoints.flush() is not None:
                self.get_logger().info(f"wrote checkpoint {checkpoints.path} at iteration {checkpoints.written}, "
                                       f"the last whole one")
        except OSError as exc:
            self.get_logger().error(f"cannot write checkpoint {self.p['checkpoint_path']}: {exc}")


def main(argv=None):
    return run_node("optimizer", OptimizerNode, argv, body=lambda node, executor: node.run(executor))

