"""The ``ros`` evaluator: fitness estimates from episodes run through a simulator/controller pair.

:class:`RosRollouts` has the core problem's ``rollout`` signature, but runs
each episode through ROS: it swaps the policy into the controller
(SetParameters on ``policy_parameters``), starts the seeded episode on the
simulator's ``reset`` topic, lets the pair run in lockstep and takes the
episode's step count and return from the simulator's ``end`` event.
Everything else (fitness, metric, parameter checks) is the core problem's,
and :func:`make_ros_evaluator` wraps it in the core's
:class:`~mcsps_ros.search.MonteCarloEvaluator`, so episodes are numbered,
keyed and counted exactly as in the batch evaluator: the same run gives the
same estimates through either.

One episode is the small state machine of :class:`EpisodeRun`. Each reset
carries a request number that the simulator echoes in the episode's events,
so an event of an earlier, abandoned start is never taken for the current
one; commands carry the tag of the state they answer, so the simulator never
applies a stale one. A seeded episode can therefore simply be started again
whenever it is lost (a reset dropped right after discovery, another node
resetting the simulator), and the result is the same.
"""

import time

import numpy as np
from rcl_interfaces.srv import GetParameters, SetParameters
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, String, UInt64MultiArray

from .. import topics
from ..problems import Rollouts
from ..search import MonteCarloEvaluator
from . import cdr, inbound
from .common import STREAM_QOS, policy_request, resolve, spin_until


RESTART_AFTER = 1.0  # s without progress before the reset is sent again (a healthy pair steps in under 1 ms)


class RosEvaluationError(RuntimeError):
    """An episode through ROS could not be run (a node is missing, refused the policy, or went silent)."""


class EpisodeRun:
    """One seeded episode through the pair, as a state machine a reader can follow::

        WAITING --start event of this request--> RUNNING --end event of this request--> DONE
           ^                                                  |
           +---- restart: new request number, reset sent -----+   (from WAITING or RUNNING)

    Restart when the simulator starts an episode nobody here asked for (someone
    else reset it) or after :data:`RESTART_AFTER` seconds without progress (a
    reset or the start event was lost). Progress is a step: a state of this
    episode after step 0 (the simulator publishes start event and initial state
    on its own, only a step needs the controller too), so restarts cannot keep
    a dead pair alive: it fails after ``timeout`` seconds without a step. Start
    events of this episode's earlier requests are late echoes of abandoned
    starts: ignored.
    """

    WAITING, RUNNING, DONE = "waiting for the start", "running", "done"

    def __init__(self, key, episode, first_request, send_reset, timeout, now):
        self.key, self.episode = key, episode
        self.first_request = self.request = first_request
        self.send_reset = send_reset
        self.timeout = timeout
        self.phase = self.WAITING
        self.end = None
        self.restarts = 0
        self.steps_seen = 0          # states of this episode after a step (for the error message)
        self.progress_at = self.sent_at = now
        self.send_reset(self.key, self.episode, self.request)

    def _restart(self, now):
        self.request += 1
        self.phase = self.WAITING
        self.restarts += 1
        self.sent_at = now
        self.send_reset(self.key, self.episode, self.request)

    def on_event(self, event, now):
        """A checked episode event from the simulator; returns True when it started this run (again)."""
        ours = (event["key"], event["episode"]) == (self.key, self.episode)
        request = event.get("request")
        if event["event"] == "start":
            if ours and request == self.request:
                self.phase = self.RUNNING
                return True
            if not (ours and request is not None and self.first_request <= request < self.request):
                if self.phase != self.DONE:
                    self._restart(now)   # the simulator now plays something else: ask again at once
        elif ours and request == self.request and self.phase == self.RUNNING:
            self.phase, self.end, self.progress_at = self.DONE, event, now
        return False

    def on_state(self, tag, now):
        if tag is not None and (tag[0], tag[1]) == (self.key, self.episode) and tag[2] > 0:
            self.steps_seen += 1
            self.progress_at = now

    def tick(self, now):
        """Time passes: restart after RESTART_AFTER without progress; True once ``timeout`` has passed."""
        if self.phase == self.DONE:
            return False
        if now - self.progress_at > self.timeout:
            return True
        if now - max(self.progress_at, self.sent_at) > RESTART_AFTER:
            self._restart(now)
        return False


class RosRollouts:
    """A core problem whose ``rollout`` goes through the simulator and controller nodes.

    ``node`` is the client node, ``executor`` the executor that spins it
    (and, for a single-process graph, the simulator and controller too).
    Topic names resolve in ``node``'s namespace; ``controller`` names the
    controller node (relative: in that namespace). ``record=True`` also
    subscribes to the command, applied and reward topics so that rollouts can
    return the per-step arrays like ``problem.rollout(record=True)``.
    """

    def __init__(self, problem, node, executor, controller="controller", episode_timeout=5.0, record=False):
        self.problem = problem
        self.node = node
        self.executor = executor
        self.episode_timeout = float(episode_timeout)
        self.controller = resolve(node, controller)
        self.record = record
        self.drops = inbound.DropLog(node.get_logger())
        self.reset_pub = node.create_publisher(UInt64MultiArray, topics.RESET, STREAM_QOS)
        self.param_client = node.create_client(SetParameters, f"{self.controller}/set_parameters")

        def subscribe(msg_type, name, callback):
            return node.create_subscription(msg_type, name, inbound.guarded(self.drops, name, callback), STREAM_QOS,
                                            raw=True)

        # States arrive serialized and only their tag is read: while an episode runs, the evaluator's
        # process (often on the same cores as the pair) does as little as possible.
        self._subs = [subscribe(JointState, topics.STATE, self._on_state),
                      subscribe(String, topics.EPISODE, self._on_episode)]
        if record:
            self._subs += [subscribe(JointState, topics.COMMAND, self._on_command),
                           subscribe(Float64, topics.APPLIED, self._on_applied),
                           subscribe(Float64, topics.REWARD, self._on_reward)]
        self._loaded = None          # parameters the controller holds (as far as we set them)
        self.wrong_benchmark = None  # what the simulator says it simulates, if not our problem
        self.restarts = 0            # episodes started again (lost resets, other nodes' resets)
        self.next_request = 1        # request numbers of resets, never reused
        self.run = None              # the EpisodeRun in progress
        self._collected = None       # record=True: per-step values of the current start

    def __getattr__(self, name):
        # Fitness, metric, noisy, n_parameters, check_parameters...: the core problem's.
        return getattr(self.problem, name)

    # -- callbacks: everything from the wire is checked by inbound first -----------------------------
    def _on_episode(self, serialized):
        event = inbound.episode_event(inbound.message(serialized, String).data, self.problem.max_steps)
        run = self.run
        if run is None:
            return
        if (event["key"], event["episode"], event.get("request")) == (run.key, run.episode, run.request) \
                and event["benchmark"] != self.problem.name:
            self.wrong_benchmark = event["benchmark"]
            return
        if run.on_event(event, time.monotonic()) and self.record:
            self._collected = {"states": {}, "commands": {}, "applied": [], "rewards": []}

    def _on_state(self, serialized):
        if self.run is None:
            return
        if self.record:
            state = inbound.state(serialized, self.problem.name)
            tag = state.tag
            if self._collected is not None and tag is not None and tag[:2] == (self.run.key, self.run.episode):
                self._collected["states"][tag[2]] = state.values
        else:
            try:
                tag = topics.parse_state_tag(cdr.read_frame_id(serialized))
            except ValueError as exc:
                raise inbound.Rejected(str(exc)) from None
        self.run.on_state(tag, time.monotonic())

    def _on_command(self, serialized):
        command = inbound.command(serialized, self.problem.plant)
        if self._collected is not None and command.tag is not None and command.tag[:2] == (self.run.key,
                                                                                              self.run.episode):
            self._collected["commands"][command.tag[2]] = command.value

    def _on_applied(self, serialized):
        if self._collected is not None and self.run.phase == EpisodeRun.RUNNING:
            self._collected["applied"].append(inbound.float64(serialized, "applied force/torque"))

    def _on_reward(self, serialized):
        if self._collected is not None and self.run.phase == EpisodeRun.RUNNING:
            self._collected["rewards"].append(inbound.float64(serialized, "reward"))

    def _missing(self):
        """Which node of the pair the graph no longer shows (for error messages)."""
        gone = []
        if self.node.count_subscribers(resolve(self.node, topics.RESET)) == 0:
            gone.append(f"the simulator (nobody subscribes to {resolve(self.node, topics.RESET)})")
        if self.node.count_publishers(resolve(self.node, topics.COMMAND)) == 0:
            gone.append(f"the controller {self.controller} (nobody publishes {resolve(self.node, topics.COMMAND)})")
        return " and ".join(gone) or "no node is missing from the graph, but none answered"

    def wait_ready(self, timeout):
        """Wait until the simulator and the controller are matched; :class:`RosEvaluationError` if not."""
        ok = spin_until(self.executor, lambda: (self.reset_pub.get_subscription_count() > 0
                                                and self.param_client.service_is_ready()
                                                and all(s.get_publisher_count() > 0 for s in self._subs)),
                        timeout)
        if not ok:
            raise RosEvaluationError(f"no simulator/controller pair answered within {timeout:.1f} s: "
                                     f"{self._missing()}; start `simulator --ros-args -p mode:=lockstep` and "
                                     f"`controller` with the same benchmark and namespace")
        # Pendulum and mountain car policies both take 30 parameters: a mixed-up controller would
        # accept every swap, so ask it what it controls.
        getter = self.node.create_client(GetParameters, f"{self.controller}/get_parameters")
        try:
            future = getter.call_async(GetParameters.Request(names=["benchmark"]))
            if not (spin_until(self.executor, getter.service_is_ready, timeout)
                    and spin_until(self.executor, future.done, timeout)):
                raise RosEvaluationError(f"controller {self.controller} did not answer GetParameters")
            benchmark = future.result().values[0].string_value
        finally:
            self.node.destroy_client(getter)
        if benchmark != self.problem.name:
            raise RosEvaluationError(f"controller {self.controller} controls {benchmark!r}, the optimizer "
                                     f"optimises {self.problem.name!r}: give both the same benchmark")

    def set_policy(self, params):
        """Swap ``params`` into the controller and wait for its answer (refusals raise)."""
        if self._loaded is not None and np.array_equal(self._loaded, params):
            return
        future = self.param_client.call_async(policy_request(params))
        if not spin_until(self.executor, future.done, self.episode_timeout):
            self.param_client.remove_pending_request(future)
            raise RosEvaluationError(f"controller {self.controller} did not answer SetParameters within "
                                     f"{self.episode_timeout:.1f} s: {self._missing()}")
        result = future.result().results[0]
        if not result.successful:
            raise RosEvaluationError(f"controller {self.controller} refused the policy: {result.reason}")
        self._loaded = np.array(params, dtype=np.float64)

    def _send_reset(self, key, episode, request):
        self.reset_pub.publish(UInt64MultiArray(data=[key, episode, request]))

    def _complete(self):
        """The episode has ended and, when recording, every per-step value of it has arrived."""
        run = self.run
        if run.phase != EpisodeRun.DONE:
            return False
        if not self.record:
            return True
        steps, c = run.end["steps"], self._collected
        return (len(c["states"]) >= steps + 1 and len(c["commands"]) >= steps and len(c["applied"]) >= steps
                and len(c["rewards"]) >= steps)

    def run_episode(self, key, episode):
        """Run one seeded episode with the loaded policy; returns ``(total, steps)`` from its end event."""
        self._collected = None
        self.run = run = EpisodeRun(int(key), int(episode), self.next_request, self._send_reset,
                                    self.episode_timeout, time.monotonic())
        try:
            while not self._complete():
                self.executor.spin_once(timeout_sec=0.05)
                if self.wrong_benchmark is not None:
                    raise RosEvaluationError(f"the simulator runs {self.wrong_benchmark!r}, the optimizer optimises "
                                             f"{self.problem.name!r}: give both the same benchmark")
                if run.tick(time.monotonic()):
                    raise RosEvaluationError(
                        f"episode {episode} (key {key}) stalled ({run.phase}, {run.steps_seen} states seen): no "
                        f"progress for {self.episode_timeout:.1f} s ({run.restarts + 1} reset(s) sent); "
                        f"{self._missing()}")
        finally:
            self.next_request = run.request + 1
            self.restarts += run.restarts
        if run.restarts:
            self.node.get_logger().warning(f"episode {episode} (key {key}) was started {run.restarts + 1} times "
                                           f"(a reset or start event was lost, or another node reset the simulator)")
        steps, total = int(run.end["steps"]), float(run.end["return"])
        if self.record:
            rewards = self._collected["rewards"][:steps]
            if abs(sum(rewards) - total) > 1e-9 * max(1.0, abs(total)):
                raise RosEvaluationError(f"episode {episode}: rewards sum to {sum(rewards)}, the simulator says "
                                         f"{total}")
        return total, steps

    def rollout(self, params, episodes, key, record=False):
        """As ``problem.rollout``: episode ``episodes[p, m]`` with policy ``params[p]``, through ROS."""
        params = self.problem.check_parameters(params)
        episodes = np.asarray(episodes, dtype=np.int64).reshape(params.shape[0], -1)
        if record and not self.record:
            raise ValueError("construct RosRollouts with record=True to record per-step arrays")
        totals = np.zeros(episodes.shape)
        steps = np.zeros(episodes.shape, dtype=np.int64)
        per_step = [np.zeros(episodes.shape + shape) for shape in
                    ((self.problem.max_steps + 1, len(self.problem.plant.state_names)),
                     (self.problem.max_steps,), (self.problem.max_steps,), (self.problem.max_steps,))]
        for p, row in enumerate(params):
            self.set_policy(row)
            for m, episode in enumerate(episodes[p]):
                totals[p, m], steps[p, m] = self.run_episode(key, episode)
                if record:
                    t, c = steps[p, m], self._collected
                    per_step[0][p, m, :t + 1] = [c["states"][i] for i in range(t + 1)]
                    per_step[1][p, m, :t] = [c["commands"][i] for i in range(t)]
                    per_step[2][p, m, :t] = c["applied"][:t]
                    per_step[3][p, m, :t] = c["rewards"][:t]
        if record:
            return Rollouts(totals, steps, *per_step)
        return Rollouts(totals, steps)


def make_ros_evaluator(rollouts, like):
    """A :class:`MonteCarloEvaluator` over ``rollouts`` numbering episodes like the evaluator ``like``.

    ``like`` is the search's own batch evaluator: the ROS one takes over its
    key, M and next episode, so both give the same estimates.
    """
    return MonteCarloEvaluator(rollouts, like.trajectories, like.key, like.next_episode)
