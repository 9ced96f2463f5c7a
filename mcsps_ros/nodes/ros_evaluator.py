"""The ``ros`` evaluator: fitness estimates from episodes run through a simulator/controller pair.

:class:`RosRollouts` has the core problem's ``rollout`` signature, but runs
each episode through ROS: it swaps the policy into the controller
(SetParameters on ``policy_parameters``), starts the seeded episode on the
simulator's ``reset`` topic, lets the pair run in lockstep and takes the
episode's step count and return from the simulator's ``end`` event, once
that event agrees with what the evaluator saw of the episode itself (see
below).
Everything else (fitness, metric, parameter checks) is the core problem's,
and :func:`make_ros_evaluator` wraps it in the core's
:class:`~mcsps_ros.core.search.MonteCarloEvaluator`, so episodes are numbered,
keyed and counted exactly as in the batch evaluator: the same run gives the
same estimates through either.

One episode is the small state machine of :class:`EpisodeRun`. Each reset
carries a request number that the simulator echoes in the episode's events,
so an event of an earlier, abandoned start is never taken for the current
one; commands carry the tag of the state they answer, so the simulator never
applies a stale one. A seeded episode can therefore simply be started again
whenever it is lost (a reset dropped right after discovery, another node
resetting the simulator), and the result is the same.

An end event is a claim, not a result: key, episode and request numbers are
public (every reset carries them), so any node on the domain can publish an
end event for the live episode. The evaluator takes ``steps`` and ``return``
only from an end event that its own view of the episode confirms
(:meth:`Pair._confirms`): the final state of the episode, tagged at step
``steps``, has arrived on the ``state`` topic, and the last ``steps`` rewards
received on the ``reward`` topic add up, in order and in float64 from 0.0
(the simulator's own running sum), to ``return`` bit for bit. End events that
no such view confirms are dropped with a warning listing the topic's
publishers (rclpy does not say which one sent a message) and the evaluator
keeps waiting for the true end; if none comes, the episode is run again as
after any lost message. docs/ros.md ("Trust model") says what this does and
does not defend against.
"""

import time

import numpy as np
from rcl_interfaces.srv import GetParameters, SetParameters
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, String, UInt64MultiArray

from .. import topics
from ..core.problems import Rollouts
from ..core.search import MonteCarloEvaluator
from . import cdr, inbound
from .common import STREAM_QOS, policy_request, spin_until


RESTART_AFTER = 1.0  # s without progress before the reset is sent again (a healthy pair steps in under 1 ms)
# s without a reply before a parameter request is sent again. service_is_ready() says the request can reach
# the server, not that the server's reply writer has matched this client yet: on a loaded machine the first
# reply can be lost. Both requests are idempotent (read a parameter; set the same policy), so resending is safe.
RESEND_AFTER = 2.0


class ResentCall:
    """A service request sent again every :data:`RESEND_AFTER` s until one of its copies is answered."""

    def __init__(self, client, request, now):
        self.client, self.request = client, request
        self.futures = [client.call_async(request)]
        self.sent = self.last_sent = now
        self.response = None

    def poll(self, now):
        """The response once a copy is answered, else ``None`` (after resending if it is time)."""
        if self.response is not None:
            return self.response
        for future in self.futures:
            if future.done():
                self.cancel()
                self.response = future.result()
                return self.response
        if now - self.last_sent >= RESEND_AFTER:
            self.futures.append(self.client.call_async(self.request))
            self.last_sent = now
        return None

    def cancel(self):
        for future in self.futures:
            if not future.done():
                self.client.remove_pending_request(future)
        self.futures = []


class RosEvaluationError(RuntimeError):
    """An episode through ROS could not be run (a node is missing, refused the policy, or went silent)."""


class EpisodeRun:
    """One seeded episode through the pair, as a state machine a reader can follow::

        WAITING --start event of this request--> RUNNING --confirmed end event of this request--> DONE
           ^                                                  |
           +---- restart: new request number, reset sent -----+   (from WAITING or RUNNING)

    End events of this request are candidates (``ends``), from either phase;
    the pair moves the run to DONE with the first one its view of the episode
    confirms (:meth:`Pair._confirms`, :meth:`confirm`). A restart drops the
    candidates left unconfirmed through ``drop_end``.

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
    MAX_CANDIDATES = 16  # unconfirmed end events kept per request (a flood of forged ones is dropped oldest first)

    def __init__(self, key, episode, first_request, send_reset, timeout, now, drop_end=None):
        self.key, self.episode = key, episode
        self.first_request = self.request = first_request
        self.send_reset = send_reset
        self.drop_end = drop_end or (lambda run, end, why: None)
        self.timeout = timeout
        self.phase = self.WAITING
        self.end = None
        self.ends = []               # end events of the current request, not yet confirmed
        self.finals = set()          # steps at which a final state of this episode arrived
        self.restarts = 0
        self.steps_seen = 0          # states of this episode after a step (for the error message)
        self.progress_at = self.sent_at = now
        self.send_reset(self.key, self.episode, self.request)

    def _restart(self, now):
        for end in self.ends:
            self.drop_end(self, end, "the episode's state and reward streams never confirmed it before the "
                                     "episode was started again")
        self.ends = []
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
        elif ours and request == self.request and self.phase != self.DONE:
            if len(self.ends) == self.MAX_CANDIDATES:
                self.drop_end(self, self.ends.pop(0), f"more than {self.MAX_CANDIDATES} end events of one request "
                                                      f"arrived unconfirmed")
            self.ends.append(event)
        return False

    def confirm(self, end, now):
        """``end`` (one of :attr:`ends`) is the episode's result: DONE; the other candidates are dropped."""
        for other in self.ends:
            if other is not end:
                self.drop_end(self, other, f"the episode's state and reward streams confirm another end event: "
                                           f"{end['steps']} steps, return {end['return']!r}")
        self.ends = []
        self.phase, self.end, self.progress_at = self.DONE, end, now

    def on_reward(self, received, now):
        """The ``received``-th reward since the reset arrived. While an end event waits for the rewards that
        confirm it, each one short of its step count is progress: the reward stream can lag the state stream
        by more than :data:`RESTART_AFTER` on a loaded machine, and restarting then would throw the episode
        away. Bounded: past the largest candidate's step count (a flood of forged rewards) nothing counts."""
        if self.phase != self.DONE and self.ends and received <= max(end["steps"] for end in self.ends):
            self.progress_at = now

    def on_state(self, tag, now):
        if tag is not None and (tag[0], tag[1]) == (self.key, self.episode) and tag[2] > 0:
            self.steps_seen += 1
            self.progress_at = now
            if tag[3]:
                self.finals.add(tag[2])

    def tick(self, now):
        """Time passes: restart after RESTART_AFTER without progress; True once ``timeout`` has passed."""
        if self.phase == self.DONE:
            return False
        if now - self.progress_at > self.timeout:
            return True
        if now - max(self.progress_at, self.sent_at) > RESTART_AFTER:
            self._restart(now)
        return False


class PairFailed(RuntimeError):
    """A pair stopped answering (dead or silent): the evaluator drops it and gives its episode to another."""


class Pair:
    """One simulator/controller pair in ``namespace``: its topics and services, and the episode it runs.

    Life of a job (one seeded episode of one policy): swap the policy into the
    controller if it holds another (SetParameters, answered asynchronously),
    then run the episode (:class:`EpisodeRun`). :meth:`poll` reports the
    result once complete, raises :class:`PairFailed` when the pair goes silent
    and :class:`RosEvaluationError` when it can never serve (wrong benchmark or
    mode, a refused policy).

    Until the pair has served one episode, its silences may be discovery still
    settling (a node can see a peer's endpoint before the peer sees its own,
    and messages sent meanwhile are lost): the first swap and episode get
    ``first_timeout`` instead of ``episode_timeout``.
    """

    def __init__(self, problem, node, namespace, controller, episode_timeout, record, drops, first_timeout):
        self.problem, self.node, self.record = problem, node, record
        self.namespace = namespace.rstrip("/") or ""
        self.name = self.namespace or "/"
        self.episode_timeout = episode_timeout
        self.first_timeout = first_timeout
        self.served = False          # has completed an episode
        self.controller = controller if controller.startswith("/") else f"{self.namespace}/{controller}"
        self.reset_pub = node.create_publisher(UInt64MultiArray, self.topic(topics.RESET), STREAM_QOS)
        self.param_client = node.create_client(SetParameters, f"{self.controller}/set_parameters")

        def subscribe(msg_type, name, callback):
            return node.create_subscription(msg_type, self.topic(name), inbound.guarded(drops, self.topic(name),
                                                                                      callback), STREAM_QOS, raw=True)

        # States arrive serialized and only their tag is read: while an episode runs, the evaluator's
        # process (often on the same cores as the pair) does as little as possible.
        # Rewards are read in every mode: they are what an end event is checked against (_confirms).
        self.subs = [subscribe(JointState, topics.STATE, self._on_state),
                     subscribe(String, topics.EPISODE, self._on_episode),
                     subscribe(Float64, topics.REWARD, self._on_reward)]
        if record:
            self.subs += [subscribe(JointState, topics.COMMAND, self._on_command),
                          subscribe(Float64, topics.APPLIED, self._on_applied)]
        # Unconfirmed end events: logged like other drops, at most once per period, with the count.
        self.unconfirmed = inbound.DropLog(node.get_logger())
        self.loaded = None           # parameters the controller holds (as far as we set them)
        self.mismatch = None         # why the simulator cannot serve this evaluator (benchmark, mode)
        self.restarts = 0            # episodes started again (lost resets, other nodes' resets)
        self.next_request = 1        # request numbers of resets, never reused
        self.job = None              # (index, key, episode, params) being run
        self.swap = None             # the pending SetParameters (a ResentCall)
        self.run = None              # the EpisodeRun in progress
        self.collected = None        # record=True: per-step values of the current start
        self.rewards = []            # rewards received since the current job's first reset, in arrival order
        self.rewards_received = 0    # how many, trimmed ones included
        self._checked = None         # (candidates, rewards, finals) counts at the last _confirm_end, to skip repeats

    def topic(self, name):
        return f"{self.namespace}/{name}"

    # -- callbacks: everything from the wire is checked by inbound first -----------------------------
    def _on_episode(self, serialized):
        event = inbound.episode_event(inbound.message(serialized, String).data, self.problem.max_steps)
        run = self.run
        if run is None:
            return
        if (event["key"], event["episode"], event.get("request")) == (run.key, run.episode, run.request):
            if event["benchmark"] != self.problem.name:
                self.mismatch = (f"the simulator of {self.name} runs {event['benchmark']!r}, the optimizer "
                                 f"optimises {self.problem.name!r}: give both the same benchmark")
                return
            if event["mode"] != "lockstep":
                # A realtime simulator plays at wall-clock speed and holds commands: not the batch episode.
                self.mismatch = (f"the simulator of {self.name} runs in {event['mode']!r} mode; the ros evaluator "
                                 f"needs `simulator --ros-args -p mode:=lockstep`")
                return
        run.on_event(event, time.monotonic())

    def _on_state(self, serialized):
        if self.run is None:
            return
        if self.record:
            state = inbound.state(serialized, self.problem.name)
            tag = state.tag
            if tag is not None and tag[:2] == (self.run.key, self.run.episode):
                self.collected["states"][tag[2]] = state.values
        else:
            try:
                tag = topics.parse_state_tag(cdr.read_frame_id(serialized))
            except ValueError as exc:
                raise inbound.Rejected(str(exc)) from None
        self.run.on_state(tag, time.monotonic())

    def _on_command(self, serialized):
        command = inbound.command(serialized, self.problem.plant)
        if self.run is not None and command.tag is not None and command.tag[:2] == (self.run.key, self.run.episode):
            self.collected["commands"][command.tag[2]] = command.value

    # Topics are not ordered with one another (under load hundreds of rewards were seen before the start event),
    # so every per-step value is kept from the moment the reset goes out; see _complete for the untagged ones.
    def _on_applied(self, serialized):
        if self.run is not None:
            self.collected["applied"].append(inbound.float64(serialized, "applied force/torque"))

    def _on_reward(self, serialized):
        if self.run is not None:
            self.rewards.append(inbound.float64(serialized, "reward"))
            self.rewards_received += 1
            self.run.on_reward(len(self.rewards), time.monotonic())
            if len(self.rewards) > 2 * self.problem.max_steps:
                # Only the last max_steps can belong to an end event: a flood of foreign rewards stays bounded.
                del self.rewards[:-self.problem.max_steps]

    # -- readiness --------------------------------------------------------------------------------------
    def ready(self):
        return (self.reset_pub.get_subscription_count() > 0 and self.param_client.service_is_ready()
                and all(s.get_publisher_count() > 0 for s in self.subs))

    def missing(self):
        """Which node of the pair the graph no longer shows (for error messages)."""
        gone = []
        if self.node.count_subscribers(self.topic(topics.RESET)) == 0:
            gone.append(f"the simulator (nobody subscribes to {self.topic(topics.RESET)})")
        if self.node.count_publishers(self.topic(topics.COMMAND)) == 0:
            gone.append(f"the controller {self.controller} (nobody publishes {self.topic(topics.COMMAND)})")
        return " and ".join(gone) or "no node is missing from the graph, but none answered"

    def check_benchmark(self, executor, timeout):
        """Ask the controller what it controls: pendulum and mountain car policies both take 30 parameters,
        so a mixed-up controller would accept every swap."""
        getter = self.node.create_client(GetParameters, f"{self.controller}/get_parameters")
        try:
            # A request sent before the client has matched the service is lost: wait for it first.
            if not spin_until(executor, getter.service_is_ready, timeout):
                raise RosEvaluationError(f"controller {self.controller} offers no GetParameters service")
            call = ResentCall(getter, GetParameters.Request(names=["benchmark"]), time.monotonic())
            if not spin_until(executor, lambda: call.poll(time.monotonic()) is not None, timeout):
                call.cancel()
                raise RosEvaluationError(f"controller {self.controller} did not answer GetParameters within "
                                         f"{timeout:.1f} s")
            benchmark = call.response.values[0].string_value
        finally:
            self.node.destroy_client(getter)
        if benchmark != self.problem.name:
            raise RosEvaluationError(f"controller {self.controller} controls {benchmark!r}, the optimizer "
                                     f"optimises {self.problem.name!r}: give both the same benchmark")

    # -- one job ----------------------------------------------------------------------------------------
    def start(self, job, now):
        """Take ``job`` = ``(index, key, episode, params)``: swap the policy in if needed, then run it."""
        self.job = job
        params = job[3]
        if self.loaded is not None and np.array_equal(self.loaded, params):
            self._begin(now)
        else:
            self.swap = ResentCall(self.param_client, policy_request(params), now)

    def _patience(self):
        """Seconds of silence before this pair counts as failed (see the class docstring)."""
        return self.episode_timeout if self.served else self.first_timeout

    def _begin(self, now):
        _, key, episode, _ = self.job
        self.rewards = []
        self.rewards_received = 0
        self._checked = None
        self.collected = ({"states": {}, "commands": {}, "applied": [], "rewards": self.rewards} if self.record
                          else None)
        self.run = EpisodeRun(int(key), int(episode), self.next_request, self._send_reset, self._patience(), now,
                              self._drop_end)

    # -- end events are checked against what this evaluator saw of the episode --------------------------
    def _confirms(self, run, end):
        """Whether this evaluator's own view of ``run`` confirms the end event ``end``.

        The simulator publishes, per step, the new state and then the step's reward, and ends the episode
        after the last one with ``steps`` and ``return`` = its running sum of the rewards (0.0, then
        ``+= reward`` per step, in float64). So a true end event has: a final state of this key and
        episode tagged at step ``steps`` on the state topic, and at least ``steps`` rewards on the reward
        topic whose last ``steps``, summed the same way, equal ``return`` bit for bit (one writer's
        messages arrive in order: rewards of an abandoned start come first, nothing of the simulator comes
        after its end until the next reset). Until all of the run's rewards have arrived the check fails
        and is tried again as they come.
        """
        steps = end["steps"]
        if steps not in run.finals or len(self.rewards) < steps:
            return False
        return inbound.episode_return(self.rewards[-steps:]) == end["return"]

    def _confirm_end(self, now):
        """Move the run to DONE with the first candidate end event that :meth:`_confirms` (if any)."""
        run = self.run
        if run.phase == EpisodeRun.DONE or not run.ends:
            return
        seen = (len(run.ends), self.rewards_received, len(run.finals))
        if seen == self._checked:
            return  # nothing new since the last check (each one sums up to max_steps rewards)
        self._checked = seen
        for end in run.ends:
            if self._confirms(run, end):
                run.confirm(end, now)
                return

    def _drop_end(self, run, end, why):
        """Log an end event of ``run`` that was not taken (forged, or not confirmed in time), naming the
        topic's publishers: rclpy hands a subscription no sender, so the culprit is one of them."""
        topic = self.topic(topics.EPISODE)

        def reason():
            publishers = sorted({f"{i.node_namespace.rstrip('/')}/{i.node_name}"
                                 for i in self.node.get_publishers_info_by_topic(topic)})
            return (f"end event of episode {run.episode} (key {run.key}, request {end.get('request')}) says "
                    f"{end['steps']} steps, return {end['return']!r}, and is not the episode's result: {why}; "
                    f"publishers of {topic}: {', '.join(publishers) or 'none'}")

        self.unconfirmed(topic, reason)

    def _send_reset(self, key, episode, request):
        self.reset_pub.publish(UInt64MultiArray(data=[key, episode, request]))

    def _complete(self):
        """The episode has ended and, when recording, every per-step value of it has arrived.

        States and commands are tagged, kept by step. Applied forces and rewards are not: after a restart
        their lists begin with what an abandoned start of the episode sent (one writer's messages keep their
        order), so this run's are the last ``steps`` once all have arrived, which the plant's own step
        (the one definition the simulator ran) confirms value for value.
        """
        run = self.run
        if run.phase != EpisodeRun.DONE:
            return False
        if not self.record:
            return True
        steps, c = run.end["steps"], self.collected
        if not (len(c["states"]) >= steps + 1 and len(c["commands"]) >= steps and len(c["applied"]) >= steps
                and len(c["rewards"]) >= steps):
            return False
        if not all(t in c["states"] for t in range(steps + 1)) or not all(t in c["commands"] for t in range(steps)):
            return False
        applied, rewards = c["applied"][-steps:], c["rewards"][-steps:]
        plant = self.problem.plant
        for t in range(steps):
            _, reward, _, force = plant.step(np.asarray(c["states"][t]), c["commands"][t], run.key, run.episode, t)
            if reward != rewards[t] or force != applied[t]:
                return False  # not all of this run's have arrived yet
        c["applied"], c["rewards"] = applied, rewards
        return True

    def poll(self, now):
        """``(index, total, steps, collected)`` once the job is done, else ``None``."""
        if self.swap is not None:
            response = self.swap.poll(now)
            if response is not None:
                self.swap = None
                result = response.results[0]
                if not result.successful:
                    raise RosEvaluationError(f"controller {self.controller} refused the policy: {result.reason}")
                self.loaded = np.array(self.job[3], dtype=np.float64)
                self._begin(now)
            elif now - self.swap.sent > self._patience():
                self.swap.cancel()
                self.swap = None
                raise PairFailed(f"controller {self.controller} did not answer SetParameters within "
                                 f"{self._patience():.1f} s: {self.missing()}")
            return None
        run = self.run
        if self.mismatch is not None:
            raise RosEvaluationError(self.mismatch)
        self._confirm_end(now)
        if run.phase == EpisodeRun.DONE and not self._complete() and now - run.progress_at > self.episode_timeout:
            c = self.collected
            raise RosEvaluationError(f"episode {run.episode} (key {run.key}) on {self.name} ended after "
                                     f"{run.end['steps']} steps, but only {len(c['states'])} states, "
                                     f"{len(c['commands'])} commands, {len(c['applied'])} applied and "
                                     f"{len(c['rewards'])} rewards arrived within {self.episode_timeout:.1f} s")
        if not self._complete():
            if run.tick(now):
                self.restarts += run.restarts
                self.next_request = run.request + 1
                self.run = None
                raise PairFailed(f"episode {run.episode} (key {run.key}) stalled ({run.phase}, {run.steps_seen} "
                                 f"states seen): no progress for {run.timeout:.1f} s ({run.restarts + 1} "
                                 f"reset(s) sent); {self.missing()}")
            return None
        self.restarts += run.restarts
        self.next_request = run.request + 1
        if run.restarts:
            self.node.get_logger().warning(f"episode {run.episode} (key {run.key}) on {self.name} was started "
                                           f"{run.restarts + 1} times (a reset or start event was lost, or another "
                                           f"node reset the simulator)")
        # Confirmed (_confirms): the rewards received sum to this return bit for bit.
        steps, total = int(run.end["steps"]), float(run.end["return"])
        index, self.job, self.run = self.job[0], None, None
        self.served = True
        return index, total, steps, self.collected

    def close(self):
        for sub in self.subs:
            self.node.destroy_subscription(sub)
        self.subs = []


class RosRollouts:
    """A core problem whose ``rollout`` goes through simulator/controller pairs, one episode per free pair.

    ``node`` is the client node, ``executor`` the executor that spins it
    (and, for a single-process graph, the simulator and controller too).
    ``pairs``: the pairs' namespaces (default: the one pair in ``node``'s
    namespace); ``controller`` names each pair's controller node (relative
    names: in the pair's namespace). The episodes of one call are handed to
    the pairs as they become free; a pair that goes silent is dropped with a
    warning naming it and its episode is run again on another (seeded, so the
    result is the same), so the results do not depend on how many pairs there
    are or which ran what. ``record=True`` also subscribes to the command
    and applied topics so that rollouts can return the per-step arrays
    like ``problem.rollout(record=True)``. ``first_timeout`` (default
    ``episode_timeout``): the patience of a pair before its first episode is
    done (:class:`Pair`).
    """

    def __init__(self, problem, node, executor, controller="controller", episode_timeout=5.0, record=False,
                 pairs=None, first_timeout=None):
        self.problem = problem
        self.node = node
        self.executor = executor
        self.record = record
        self.drops = inbound.DropLog(node.get_logger())
        namespaces = list(pairs) if pairs else [node.get_namespace()]
        if len(set(namespaces)) != len(namespaces):
            raise ValueError(f"pairs must be distinct namespaces, got {namespaces}")
        episode_timeout = float(episode_timeout)
        # A pair is never less patient before its first episode than after it.
        first_timeout = episode_timeout if first_timeout is None else max(float(first_timeout), episode_timeout)
        self.pairs = [Pair(problem, node, ns, controller, episode_timeout, record, self.drops, first_timeout)
                      for ns in namespaces]
        self.dropped = []            # (pair, why) of pairs that went silent

    def __getattr__(self, name):
        # Fitness, metric, noisy, n_parameters, check_parameters...: the core problem's.
        return getattr(self.problem, name)

    @property
    def controller(self):
        """The (first) pair's controller node, for messages."""
        return self.pairs[0].controller if self.pairs else self.dropped[0][0].controller

    @property
    def restarts(self):
        """Episodes started again, over every pair (dropped ones included)."""
        return sum(p.restarts for p in self.pairs) + sum(p.restarts for p, _ in self.dropped)

    def wait_ready(self, timeout):
        """Wait until every pair's simulator and controller are matched; :class:`RosEvaluationError` if not."""
        if not spin_until(self.executor, lambda: all(p.ready() for p in self.pairs), timeout):
            missing = "; ".join(f"{p.name}: {p.missing()}" for p in self.pairs if not p.ready())
            raise RosEvaluationError(f"no simulator/controller pair answered within {timeout:.1f} s in {missing}; "
                                     f"start `simulator --ros-args -p mode:=lockstep` and `controller` with the "
                                     f"same benchmark and namespace")
        for pair in self.pairs:
            pair.check_benchmark(self.executor, timeout)

    def _drop(self, pair, why):
        self.node.get_logger().warning(f"dropping the pair {pair.name}: {why}; its episode runs again on another "
                                       f"pair" if len(self.pairs) > 1 else f"the pair {pair.name} failed: {why}")
        self.pairs.remove(pair)
        pair.close()
        self.dropped.append((pair, why))
        if not self.pairs:
            raise RosEvaluationError("no simulator/controller pair is left: " + "; ".join(
                f"{p.name}: {w}" for p, w in self.dropped))

    uses_cutoffs = False  # episodes through the nodes always run whole

    def rollout(self, params, episodes, key, record=False, cutoffs=None):
        """As ``problem.rollout``: episode ``episodes[p, m]`` with policy ``params[p]``, through ROS (whole:
        ``cutoffs`` are checked and not used)."""
        params = self.problem.check_parameters(params)
        self.problem.check_cutoffs(cutoffs, params.shape[0])
        episodes = np.asarray(episodes, dtype=np.int64).reshape(params.shape[0], -1)
        if record and not self.record:
            raise ValueError("construct RosRollouts with record=True to record per-step arrays")
        totals = np.zeros(episodes.shape)
        steps = np.zeros(episodes.shape, dtype=np.int64)
        per_step = [np.zeros(episodes.shape + shape) for shape in
                    ((self.problem.max_steps + 1, len(self.problem.plant.state_names)),
                     (self.problem.max_steps,), (self.problem.max_steps,), (self.problem.max_steps,))]
        pending = [((p, m), key, episodes[p, m], params[p]) for p in range(episodes.shape[0])
                   for m in range(episodes.shape[1])]
        busy = []
        while pending or busy:
            now = time.monotonic()
            for pair in [p for p in self.pairs if p.job is None]:
                if not pending:
                    break
                # A pair that holds a job's policy takes that job: no swap needed.
                take = next((j for j in pending if pair.loaded is not None and np.array_equal(pair.loaded, j[3])),
                            pending[0])
                pending.remove(take)
                pair.start(take, now)
                busy.append(pair)
            self.executor.spin_once(timeout_sec=0.05)
            now = time.monotonic()
            for pair in list(busy):
                job = pair.job
                try:
                    done = pair.poll(now)
                except PairFailed as exc:
                    busy.remove(pair)
                    pending.insert(0, job)
                    self._drop(pair, str(exc))
                    continue
                if done is None:
                    continue
                busy.remove(pair)
                (p, m), totals[p, m], steps[p, m], c = done
                if record:
                    t = steps[p, m]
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
