"""The ``ros`` evaluator: fitness estimates from episodes run through a simulator/controller pair.

:class:`RosRollouts` has the core problem's ``rollout`` signature, but runs
each episode through ROS: it swaps the policy into the controller
(SetParameters on ``policy_parameters``), starts the seeded episode on the
simulator's ``reset`` topic, lets the pair run in lockstep and scores the
episode from the ``reward`` topic. Everything else (fitness, metric,
parameter checks) is the core problem's, and :func:`make_ros_evaluator` wraps
it in the core's :class:`~mcsps_ros.search.MonteCarloEvaluator`, so episodes
are numbered, keyed and counted exactly as in the batch evaluator: the same
run gives the same estimates through either.

If the episode makes no step (no reward arrives) for ``episode_timeout``
seconds, :class:`RosEvaluationError` says which node is missing. An episode
that has not made its first step after :data:`RESTART_AFTER` seconds is
started again: right after discovery a reader can still drop what a writer it
has not matched yet sends (the reset, the first state, the start event), and
a seeded episode can be replayed exactly.
"""

import json
import time

import numpy as np
from rcl_interfaces.srv import GetParameters, SetParameters
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, String, UInt64MultiArray

from .. import topics
from ..problems import Rollouts
from ..search import MonteCarloEvaluator
from . import cdr
from .common import STREAM_QOS, policy_request, resolve, spin_until


RESTART_AFTER = 1.0  # s without a first step before the reset is sent again (a healthy pair answers in ms)


class RosEvaluationError(RuntimeError):
    """An episode through ROS could not be run (a node is missing, refused the policy, or went silent)."""


class RosRollouts:
    """A core problem whose ``rollout`` goes through the simulator and controller nodes.

    ``node`` is the client node, ``executor`` the executor that spins it
    (and, for a single-process graph, the simulator and controller too).
    Topic names resolve in ``node``'s namespace; ``controller`` names the
    controller node (relative: in that namespace). ``record=True`` also
    subscribes to the state, command and applied topics so that rollouts can
    return the per-step arrays like ``problem.rollout(record=True)``.
    """

    def __init__(self, problem, node, executor, controller="controller", episode_timeout=5.0, record=False):
        self.problem = problem
        self.node = node
        self.executor = executor
        self.episode_timeout = float(episode_timeout)
        self.controller = resolve(node, controller)
        self.record = record
        self.reset_pub = node.create_publisher(UInt64MultiArray, topics.RESET, STREAM_QOS)
        self.param_client = node.create_client(SetParameters, f"{self.controller}/set_parameters")
        # Rewards arrive serialized and are decoded once the episode is over: while it runs, the
        # evaluator's process (often on the same cores as the pair) does as little as possible.
        self._subs = [node.create_subscription(Float64, topics.REWARD, self._on_reward, STREAM_QOS, raw=True),
                      node.create_subscription(String, topics.EPISODE, self._on_episode, STREAM_QOS)]
        if record:
            self._subs += [node.create_subscription(JointState, topics.STATE, self._on_state, STREAM_QOS),
                           node.create_subscription(Float64, topics.COMMAND, self._on_command, STREAM_QOS),
                           node.create_subscription(Float64, topics.APPLIED, self._on_applied, STREAM_QOS)]
        self._loaded = None       # parameters the controller holds (as far as we set them)
        self.wrong_benchmark = None  # what the simulator says it simulates, if not our problem
        self.restarts = 0         # episodes started again because their first step never came
        self.last_step = time.monotonic()  # when the last reward (or the episode's first reset) came
        self._clear(None)

    def __getattr__(self, name):
        # Fitness, metric, noisy, n_parameters, check_parameters...: the core problem's.
        return getattr(self.problem, name)

    # -- callbacks: collect one episode ----------------------------------------------------
    # Per-step messages count only after the episode's start event: the simulator sends that first, so
    # whatever an abandoned earlier start of the same episode still had in flight is left out.
    def _clear(self, seed):
        self.seed = seed
        self.started = False
        self.end = None
        self.rewards, self.states, self.commands, self.applied = [], [], [], []

    def _on_reward(self, serialized):
        if self.started:
            self.last_step = time.monotonic()
            self.rewards.append(serialized)

    def _on_command(self, msg):
        if self.started:
            self.commands.append(msg.data)

    def _on_applied(self, msg):
        if self.started:
            self.applied.append(msg.data)

    def _on_state(self, msg):
        tag = topics.parse_state_tag(msg.header.frame_id)
        if self.started and tag is not None and tag[:2] == self.seed:
            self.states.append(topics.joints_to_state(msg.position, msg.velocity))

    def _on_episode(self, msg):
        event = json.loads(msg.data)
        if (event.get("key"), event.get("episode")) != self.seed:
            return
        if event.get("benchmark") != self.problem.name:
            self.wrong_benchmark = event.get("benchmark")
        if event.get("event") == "start":
            self.started = True
        elif event.get("event") == "end" and self.started:
            self.end = event

    # -- the loop ----------------------------------------------------------------------------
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

    def _episode_complete(self):
        if self.end is None or len(self.rewards) < self.end["steps"]:
            return False
        steps = self.end["steps"]
        return not self.record or (len(self.states) >= steps + 1 and len(self.applied) >= steps
                                   and len(self.commands) >= steps)

    def run_episode(self, key, episode):
        """Run one seeded episode with the loaded policy; returns ``(total, steps)``.

        Rewards on the reward topic are summed (the episode's ``end`` event
        gives its step count, and its total cross-checks the sum).
        """
        seed = (int(key), int(episode))
        self._clear(seed)
        self.last_step = sent = time.monotonic()  # restarts below do not move the stall clock
        resets = 1
        self.reset_pub.publish(UInt64MultiArray(data=list(seed)))
        while not self._episode_complete():
            self.executor.spin_once(timeout_sec=0.05)
            if self.wrong_benchmark is not None:
                raise RosEvaluationError(f"the simulator runs {self.wrong_benchmark!r}, the optimizer optimises "
                                         f"{self.problem.name!r}: give both the same benchmark")
            now = time.monotonic()
            silent = now - self.last_step
            if silent > self.episode_timeout:
                ended = ("" if self.end is None else
                         f"the simulator ended it after {self.end['steps']} steps but only {len(self.rewards)} "
                         f"rewards arrived; ")
                raise RosEvaluationError(
                    f"episode {episode} (key {key}) stalled at step {len(self.rewards)}: no step for "
                    f"{silent:.1f} s ({resets} reset(s) sent); {ended}{self._missing()}")
            if not self.rewards and now - sent > RESTART_AFTER:
                self.node.get_logger().warning(f"episode {episode} (key {key}): no first step after "
                                               f"{RESTART_AFTER:.1f} s, sending its reset again")
                self._clear(seed)
                sent = now
                resets += 1
                self.restarts += 1
                self.reset_pub.publish(UInt64MultiArray(data=list(seed)))
        try:
            self.rewards = [cdr.read_float64(b) for b in self.rewards[:self.end["steps"]]]
        except ValueError as exc:
            raise RosEvaluationError(f"episode {episode}: a message on the reward topic is not a Float64 "
                                     f"({exc})") from None
        total = float(sum(self.rewards))
        if abs(total - self.end["return"]) > 1e-9 * max(1.0, abs(total)):
            raise RosEvaluationError(f"episode {episode}: rewards sum to {total}, the simulator says "
                                     f"{self.end['return']}")
        return total, int(self.end["steps"])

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
                    t = steps[p, m]
                    for array, values, n in zip(per_step, (self.states, self.commands, self.applied,
                                                           self.rewards), (t + 1, t, t, t)):
                        array[p, m, :n] = np.asarray(values[:n])
        if record:
            return Rollouts(totals, steps, *per_step)
        return Rollouts(totals, steps)


def make_ros_evaluator(rollouts, like):
    """A :class:`MonteCarloEvaluator` over ``rollouts`` numbering episodes like the evaluator ``like``.

    ``like`` is the search's own batch evaluator: the ROS one takes over its
    key, M and next episode, so both give the same estimates.
    """
    return MonteCarloEvaluator(rollouts, like.trajectories, like.key, like.next_episode)
