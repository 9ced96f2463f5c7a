"""The ``external`` evaluator: episodes of any ROS system, scored by its own reward or return.

:class:`ExternalRollouts` is the runner of an
:class:`~mcsps_ros.core.external.ExternalProblem`: it runs each episode the
search asks for on one copy of the user's system (:class:`Copy`, one per
namespace of ``pairs``, one episode per free copy) and returns its score. One
episode on one copy:

1. set the tuned values on the target node, in one
   ``SetParametersAtomically`` request (all or none: a refused request leaves
   the target as it was), if the target does not hold them already; a refusal
   (the target's own validation, e.g. a ``FloatingPointRange``) scores every
   episode of that particle :data:`~mcsps_ros.core.external.FAILED_RETURN`;
2. set the seed parameter, if there is one, to the episode's seed
   (:func:`~mcsps_ros.core.external.episode_seed`);
3. call the reset service; from its answer on, the episode is in progress;
4. score it: the float64 sum, from 0.0 in arrival order, of the rewards
   received while it is in progress (``reward_topic``), or its return message
   (``return_topic``); it ends at a ``done`` message that is true
   (``done_topic``) or ``episode_duration`` seconds after the answer (of
   ``/clock`` time with ``use_sim_time``, else wall time).

ROS orders messages within one topic only. So what arrives before the reset's
answer or after the end is not counted: with ``reward_topic`` and
``done_topic``, a reward that arrives after the done message is lost, and a
simulator should publish its last reward before ``done`` (better: publish the
return, one message that is the episode's result). With ``return_topic`` the
result is the last return received before the end or, if none has come yet,
the first after it (a return that races the done message is waited for).

Failures: a copy that does not answer a request, or whose episode does not end,
within ``episode_timeout`` (``startup_timeout`` for its first episode: discovery
may still be settling) is dropped with a warning naming it, and its episode runs
again on another copy (seeded: the same result); with none left the run fails
(:class:`ExternalEvaluationError`). A non-finite reward or return scores the
episode as failed, with a log line naming the topic's publishers.
"""

import math
import time

import numpy as np
from rcl_interfaces.msg import ParameterType, ParameterValue
from rcl_interfaces.srv import GetParameters, SetParameters, SetParametersAtomically
from rclpy.parameter import Parameter
from rclpy.qos import ReliabilityPolicy
from rosgraph_msgs.msg import Clock
from std_msgs.msg import Bool, Float64
from std_srvs.srv import Empty, Trigger

from ..core.external import FAILED_RETURN, episode_seed, target_values
from . import cdr, inbound
from .common import STREAM_QOS, resolve, spin_until
from .ros_evaluator import RESEND_AFTER, PairFailed, ResentCall, RosEvaluationError

RESET_TYPES = {"std_srvs/srv/Trigger": Trigger, "std_srvs/srv/Empty": Empty}
FLOAT64, BOOL, CLOCK = "std_msgs/msg/Float64", "std_msgs/msg/Bool", "rosgraph_msgs/msg/Clock"
# After every copy looks ready, this long before the first episode: a publisher can learn of our
# subscription after we see it, and a reward it sends before that is lost (as the ros evaluator does).
DISCOVERY_SETTLE = 1.0
UNKNOWN_NODE = "_NODE_NAME_UNKNOWN_"  # what the graph says of an endpoint before its node's name is discovered
LOG_PERIOD = 5.0  # s between two log lines about the same kind of failed episode (with the count)


class ExternalEvaluationError(RosEvaluationError):
    """The user's system cannot run the task (a parameter or service missing, every copy gone)."""


class RateLimitedLog:
    """A warning per kind at most every :data:`LOG_PERIOD` s, with how many were held back meanwhile."""

    def __init__(self, logger):
        self.logger = logger
        self.last, self.held = {}, {}

    def __call__(self, kind, text):
        now = time.monotonic()
        if now - self.last.get(kind, -math.inf) >= LOG_PERIOD:
            held = self.held.pop(kind, 0)
            self.last[kind] = now
            self.logger.warning(text + (f" ({held} more like it since the last such line)" if held else ""))
        else:
            self.held[kind] = self.held.get(kind, 0) + 1


def _parameters_request(request_type, values):
    request = request_type.Request()
    msgs = []
    for name, value in values.items():
        if isinstance(value, list):
            msgs.append(Parameter(name, Parameter.Type.DOUBLE_ARRAY, value).to_parameter_msg())
        elif isinstance(value, int):
            msgs.append(Parameter(name, Parameter.Type.INTEGER, value).to_parameter_msg())
        else:
            msgs.append(Parameter(name, Parameter.Type.DOUBLE, value).to_parameter_msg())
    request.parameters = msgs
    return request


class Copy:
    """One copy of the user's system in ``namespace`` (``None``: the names as given, relative ones in the
    optimizer's namespace): the target node, the seed parameter's node, the reset service and the score,
    done and clock topics, and the episode it runs (a job: ``(index, key, episode, params)``).

    :meth:`poll` moves a job through setting the values, setting the seed, resetting and running, and
    returns ``(index, return, steps)`` once the episode is scored; it raises :class:`PairFailed` when the
    copy stays silent.
    """

    SETTING, SEEDING, RESETTING, RUNNING, ENDED = "setting the values", "setting the seed", "resetting", \
        "running", "waiting for the return"

    def __init__(self, node, task, namespace, use_sim_time, episode_timeout, first_timeout, drops, failures):
        self.node, self.task = node, task
        self.namespace = namespace
        self.name = namespace or node.get_namespace()
        self.episode_timeout, self.first_timeout = episode_timeout, first_timeout
        self.drops, self.failures = drops, failures
        self.target = self.full(task.target_node)
        self.seed_node = self.full(task.seed_node) if task.seed_node else ""
        self.reset_name = self.full(task.reset_service)
        self.score_topic = self.full(task.reward_topic or task.return_topic)
        self.summing = bool(task.reward_topic)
        self.done_topic = self.full(task.done_topic) if task.done_topic else ""
        self.sim_time = bool(use_sim_time and task.episode_duration > 0)
        # /clock is global by convention; copies side by side remap it into their namespaces (as `fleet` does).
        self.clock_topic = ("/clock" if namespace is None else f"{namespace.rstrip('/')}/clock") if self.sim_time \
            else ""
        self.set_target = node.create_client(SetParametersAtomically, f"{self.target}/set_parameters_atomically")
        self.get_target = node.create_client(GetParameters, f"{self.target}/get_parameters")
        self.set_seed = (node.create_client(SetParameters, f"{self.seed_node}/set_parameters") if self.seed_node
                         else None)
        self.get_seed = (node.create_client(GetParameters, f"{self.seed_node}/get_parameters") if self.seed_node
                         else None)
        self.reset_type = RESET_TYPES[task.reset_type]
        self.reset = node.create_client(self.reset_type, self.reset_name)
        self.topics = {self.score_topic: FLOAT64}  # topic -> the type its publishers must have
        self.subs = [self._subscribe(Float64, self.score_topic, self._on_score)]
        if self.done_topic:
            self.topics[self.done_topic] = BOOL
            self.subs.append(self._subscribe(Bool, self.done_topic, self._on_done))
        if self.clock_topic:
            self.topics[self.clock_topic] = CLOCK
            self.subs.append(self._subscribe(Clock, self.clock_topic, self._on_clock))
        self.arrays = {}             # current values of the array parameters tuned (read at start)
        self.loaded = None           # the tuned values the target holds, as far as we set them
        self.seeded = None           # the seed the seed parameter holds, as far as we set it
        self.served = False          # has completed an episode
        self.job = None
        self.phase = None
        self.call = None             # the pending ResentCall (values, seed) or reset future
        self.clock_seen = None       # the latest /clock time (the highest, while a reset is pending)

    def full(self, name):
        """An external name as this copy sees it: inside its namespace when there is one."""
        if self.namespace is None:
            return resolve(self.node, name)
        return f"{self.namespace.rstrip('/')}/{name.lstrip('/')}"

    def _subscribe(self, msg_type, topic, callback):
        return self.node.create_subscription(msg_type, topic, inbound.guarded(self.drops, topic, callback),
                                             STREAM_QOS, raw=True)

    # -- readiness --------------------------------------------------------------------------------------
    def graph_problem(self, final=False):
        """Why the graph shows this copy cannot serve (a topic or service of the wrong type, a best-effort
        publisher), or ``None``. Until ``final``, an endpoint whose node's name discovery has not brought
        yet is passed over (it is named in the next look)."""
        for topic, wanted in self.topics.items():
            for info in self.node.get_publishers_info_by_topic(topic):
                if info.node_name == UNKNOWN_NODE and not final:
                    continue
                who = ("a node not yet named by discovery" if info.node_name == UNKNOWN_NODE
                       else f"{info.node_namespace.rstrip('/')}/{info.node_name}")
                if info.topic_type != wanted:
                    return (f"{topic} is published as {info.topic_type} by {who}; the external evaluator reads "
                            f"{wanted} there")
                if info.qos_profile.reliability == ReliabilityPolicy.BEST_EFFORT:
                    return (f"{who} publishes {topic} best effort; the external evaluator subscribes reliably, "
                            f"so that no reward or end is lost: publish it with reliable QoS")
        for name, types in self.node.get_service_names_and_types():
            # Our own client is in the graph too: another type there and no server of ours is the mismatch.
            others = [t for t in types if t != self.task.reset_type]
            if name == self.reset_name and others and not self.reset.service_is_ready():
                return (f"{self.reset_name} is a {', '.join(others)} service; external.reset_type is "
                        f"{self.task.reset_type}")
        return None

    def ready(self):
        clients = [self.set_target, self.get_target, self.reset] + ([self.set_seed, self.get_seed]
                                                                    if self.seed_node else [])
        return all(c.service_is_ready() for c in clients) and all(s.get_publisher_count() > 0 for s in self.subs)

    def missing(self):
        """What the graph does not show of this copy (for messages)."""
        gone = []
        if not self.set_target.service_is_ready():
            gone.append(f"the target node {self.target} (no service {self.set_target.srv_name})")
        if self.seed_node and not self.set_seed.service_is_ready():
            gone.append(f"the seed parameter's node {self.seed_node} (no service {self.set_seed.srv_name})")
        if not self.reset.service_is_ready():
            gone.append(f"the reset service {self.reset_name} ({self.task.reset_type})")
        for sub in self.subs:
            if sub.get_publisher_count() == 0:
                gone.append(f"a publisher of {sub.topic_name} ({self.topics[sub.topic_name]})")
        return "nothing is missing from the graph, but no answer came" if not gone else \
            "missing " + ", ".join(gone)

    def read_parameters(self, executor, timeout):
        """Check the target's tuned parameters (doubles, or double arrays long enough) and the seed
        parameter (an integer), and keep the arrays' current values; :class:`ExternalEvaluationError` if not."""
        names = list(dict.fromkeys(p.name for p in self.task.parameters))
        values = self._get(executor, self.get_target, names, timeout)
        for name, value in zip(names, values):
            indexed = [p for p in self.task.parameters if p.name == name and p.index is not None]
            if value.type == ParameterType.PARAMETER_NOT_SET:
                raise ExternalEvaluationError(f"the target node {self.target} has no parameter {name!r}")
            if indexed:
                if value.type != ParameterType.PARAMETER_DOUBLE_ARRAY:
                    raise ExternalEvaluationError(f"{self.target}'s parameter {name!r} is not a double array "
                                                  f"({indexed[0]} tunes an element of one)")
                array = [float(v) for v in value.double_array_value]
                beyond = [p for p in indexed if p.index >= len(array)]
                if beyond:
                    raise ExternalEvaluationError(f"{beyond[0]} is beyond {self.target}'s parameter {name!r}, "
                                                  f"which has {len(array)} entries")
                self.arrays[name] = array
            elif value.type != ParameterType.PARAMETER_DOUBLE:
                raise ExternalEvaluationError(f"{self.target}'s parameter {name!r} is not a double (the external "
                                              f"evaluator tunes double parameters and elements of double arrays)")
        if self.seed_node:
            (value,) = self._get(executor, self.get_seed, [self.task.seed_name], timeout)
            if value.type != ParameterType.PARAMETER_INTEGER:
                what = "has no parameter" if value.type == ParameterType.PARAMETER_NOT_SET else \
                    "has a parameter that is not an integer:"
                raise ExternalEvaluationError(f"the seed parameter's node {self.seed_node} {what} "
                                              f"{self.task.seed_name!r}")

    def _get(self, executor, client, names, timeout):
        """The values of ``names`` on ``client``'s node (type NOT_SET for a parameter it does not have)."""
        call = ResentCall(client, GetParameters.Request(names=names), time.monotonic())
        if not spin_until(executor, lambda: call.poll(time.monotonic()) is not None, timeout):
            call.cancel()
            raise PairFailed(f"{client.srv_name} did not answer within {timeout:.1f} s")
        values = list(call.response.values)
        if len(values) == len(names):
            return values
        # rclpy answers nothing at all when one of the names is not declared: ask one by one to say which.
        if len(names) == 1:
            return [ParameterValue(type=ParameterType.PARAMETER_NOT_SET)]
        return [self._get(executor, client, [name], timeout)[0] for name in names]

    # -- callbacks: from the wire, checked first ---------------------------------------------------------
    def _publishers(self, topic):
        return ", ".join(sorted({f"{i.node_namespace.rstrip('/')}/{i.node_name}"
                                 for i in self.node.get_publishers_info_by_topic(topic)})) or "none"

    def _on_score(self, serialized):
        self._answered()
        try:
            value = cdr.read_float64(serialized)
        except ValueError as exc:
            raise inbound.Rejected(str(exc)) from None
        if self.phase == self.RUNNING and self.summing:
            self.total += value
            self.steps += 1
            if not math.isfinite(value) and self.nonfinite is None:
                self.nonfinite = f"a reward {value!r} on {self.score_topic}"
        elif self.phase in (self.RUNNING, self.ENDED) and not self.summing:
            if self.phase == self.ENDED and self.returned is not None:
                return  # the result is the last return before the end; later ones are not this episode's
            self.returned = value
            self.steps += 1
            if self.phase == self.ENDED:
                self._completed = True

    def _on_done(self, serialized):
        self._answered()
        done = inbound.message(serialized, Bool).data
        if done and self.phase == self.RUNNING:
            self._end()

    def _on_clock(self, serialized):
        self._answered()
        clock = inbound.message(serialized, Clock).clock
        t = clock.sec + clock.nanosec * 1e-9
        if self.phase == self.RESETTING and self.clock_seen is not None and t < self.clock_seen:
            # The simulator restarted its clock for the new episode, and this came before the reset's answer
            # (ROS does not order a service's answer with a topic): the episode's time starts here.
            self.clock_restart = t if self.clock_restart is None else min(self.clock_restart, t)
        self.clock_seen = t if self.clock_seen is None or self.phase != self.RESETTING else max(self.clock_seen, t)
        if self.phase != self.RUNNING:
            return
        if self.clock_start is None or t < self.clock_last:
            self.clock_start = t  # the first time after the reset's answer (or the clock was reset since)
        self.clock_last = t
        if t - self.clock_start >= self.task.episode_duration:
            self._end()

    def _end(self):
        self.phase = self.ENDED
        self._completed = self.summing or self.returned is not None

    # -- one job ----------------------------------------------------------------------------------------
    def _patience(self):
        return self.episode_timeout if self.served else self.first_timeout

    def start(self, job, now):
        """Take ``job`` = ``(index, key, episode, params)``: set the values if needed, then seed and reset."""
        self.job = job
        params = job[3]
        if self.loaded is not None and np.array_equal(self.loaded, params):
            self._seed(now)
            return
        values = target_values(self.task.parameters, params, self.arrays)
        self.phase = self.SETTING
        self.call = ResentCall(self.set_target, _parameters_request(SetParametersAtomically, values), now)

    def _seed(self, now):
        seed = episode_seed(self.job[1], self.job[2])
        if not self.seed_node or self.seeded == seed:
            self._reset(now)
            return
        self.phase = self.SEEDING
        self.call = ResentCall(self.set_seed, _parameters_request(SetParameters, {self.task.seed_name: seed}), now)
        self.call.seed = seed

    def _reset(self, now, again=False):
        """Send a reset (``again``: a resend of this job's); only the latest request's answer starts the
        episode."""
        self.phase = self.RESETTING
        if not again:
            self.reset_first = now
        self.reset_sent = now
        self.total, self.steps, self.returned, self.nonfinite = 0.0, 0, None, None
        self.clock_start = self.clock_last = self.clock_restart = None
        self._completed = False
        self.reset_refused = None
        self.call = self.reset.call_async(self.reset_type.Request())

    def _answered(self):
        """Move a reset whose answer is in to RUNNING. Called first in every message callback and poll: the
        answer's future is done as soon as its response has been handled, so a message handled after that
        belongs to the new episode. (Not a done callback: the executor runs those later, as tasks.)"""
        if self.phase != self.RESETTING or self.reset_refused is not None or not self.call.done():
            return
        response = self.call.result()
        if self.reset_type is Trigger and not response.success:
            self.reset_refused = response.message
            return
        self.phase = self.RUNNING
        self.started = time.monotonic()
        if self.clock_restart is not None:
            self.clock_start = self.clock_last = self.clock_restart

    def poll(self, now):
        """``(index, total, steps)`` once the job's episode is scored, else ``None``."""
        patience = self._patience()
        if self.phase in (self.SETTING, self.SEEDING):
            response = self.call.poll(now)
            if response is None:
                if now - self.call.sent > patience:
                    self.call.cancel()
                    raise PairFailed(f"{self.call.client.srv_name} did not answer within {patience:.1f} s: "
                                     f"{self.missing()}")
                return None
            results = list(response.results) if self.phase == self.SEEDING else [response.result]
            if self.phase == self.SEEDING:
                if not all(r.successful for r in results):
                    reason = next(r.reason for r in results if not r.successful)
                    raise ExternalEvaluationError(f"{self.seed_node} refused the seed {self.call.seed} for "
                                                  f"{self.task.seed_name!r}: {reason}")
                self.seeded = self.call.seed
                self._reset(now)
                return None
            if not results[0].successful:
                return self._refused(results[0].reason)
            self.loaded = np.array(self.job[3], dtype=np.float64)
            self._seed(now)
            return None
        self._answered()
        if self.phase == self.RESETTING:
            if self.reset_refused is not None:
                raise PairFailed(f"{self.reset_name} refused to reset: {self.reset_refused!r}")
            if now - self.reset_first > patience:
                self.reset.remove_pending_request(self.call)
                raise PairFailed(f"{self.reset_name} did not answer within {patience:.1f} s: {self.missing()}")
            if now - self.reset_sent > RESEND_AFTER and not self.call.done():
                # The first request or its answer can be lost while discovery settles: ask again (the
                # seeded episode replays exactly); an earlier answer is then ignored.
                self.reset.remove_pending_request(self.call)
                self._reset(now, again=True)
            return None
        if self.phase == self.RUNNING and not self.sim_time and self.task.episode_duration > 0 \
                and now - self.started >= self.task.episode_duration:
            self._end()
        if self.phase in (self.RUNNING, self.ENDED) and not self._completed:
            if now - self.started > patience:
                what = "never ended" if self.phase == self.RUNNING else "ended, but its return never came"
                raise PairFailed(f"episode {self.job[2]} (seed {episode_seed(self.job[1], self.job[2])}) "
                                 f"{what} within {patience:.1f} s of the reset's answer: {self.missing()}")
            return None
        # Scored.
        index, seed = self.job[0], episode_seed(self.job[1], self.job[2])
        total = self.total if self.summing else self.returned
        if self.nonfinite is None and not math.isfinite(total):
            self.nonfinite = f"a return {total!r} on {self.score_topic}"
        if self.nonfinite is not None:
            self.failures("nonfinite", f"episode {self.job[2]} (seed {seed}) on {self.name}: "
                          f"{self._publishers(self.score_topic)} published {self.nonfinite}: scored as failed "
                          f"({FAILED_RETURN:g})")
            total = FAILED_RETURN
        self.job, self.phase, self.call = None, None, None
        self.served = True
        return index, float(total), int(self.steps)

    def _refused(self, reason):
        params = self.job[3]
        shown = ", ".join(f"{n} = {float(v)!r}" for n, v in zip(self.task.names, params))
        self.failures("refused", f"the target node {self.target} refused {shown} ({reason or 'no reason given'}): "
                                 f"scored as failed ({FAILED_RETURN:g})")
        index = self.job[0]
        self.job, self.phase, self.call = None, None, None
        self.served = True
        return index, FAILED_RETURN, 0

    def abandon(self):
        """Forget the job (the copy is dropped): cancel what is pending."""
        if isinstance(self.call, ResentCall):
            self.call.cancel()
        elif self.call is not None:
            self.reset.remove_pending_request(self.call)
        self.job, self.phase, self.call = None, None, None

    def close(self):
        self.abandon()
        for sub in self.subs:
            self.node.destroy_subscription(sub)
        for client in (self.set_target, self.get_target, self.set_seed, self.get_seed, self.reset):
            if client is not None:
                self.node.destroy_client(client)
        self.subs = []
        self.set_target = self.get_target = self.set_seed = self.get_seed = self.reset = None


class ExternalRollouts:
    """The runner of an :class:`~mcsps_ros.core.external.ExternalProblem`: its episodes on the copies.

    ``namespaces``: the copies' namespaces (``pairs``; empty: one copy, the names as given). Results are
    placed by (particle, episode), so they do not depend on how many copies there are or which ran what.
    """

    def __init__(self, node, executor, task, namespaces=None, use_sim_time=False, episode_timeout=5.0,
                 first_timeout=None):
        self.node, self.executor, self.task = node, executor, task
        self.drops = inbound.DropLog(node.get_logger())
        self.failures = RateLimitedLog(node.get_logger())
        namespaces = list(namespaces or []) or [None]
        episode_timeout = float(episode_timeout)
        first_timeout = episode_timeout if first_timeout is None else max(float(first_timeout), episode_timeout)
        failures = lambda kind, text: self.failures(kind, text)  # noqa: E731  (self.failures may be replaced)
        self.copies = [Copy(node, task, ns, use_sim_time, episode_timeout, first_timeout, self.drops, failures)
                       for ns in namespaces]
        self.dropped = []  # (copy, why)

    def describe(self):
        """The copies, for the start-up line."""
        return ", ".join(c.name for c in self.copies)

    def wait_ready(self, timeout):
        """Wait until the copies' nodes, services and topics are there (at most ``timeout`` s), check the
        target's parameters, and drop the copies that are not ready; :class:`ExternalEvaluationError` if
        none is."""
        deadline = time.monotonic() + timeout
        problems = {}

        def settled():
            for c in self.copies:
                if c not in problems:
                    why = c.graph_problem()
                    if why is not None:
                        problems[c] = why
            return all(c in problems or c.ready() for c in self.copies)

        spin_until(self.executor, settled, timeout)
        for c in self.copies:
            if c not in problems and not c.ready():
                problems[c] = c.graph_problem(final=True) or f"not there within {timeout:.1f} s: {c.missing()}"
        if len(problems) == len(self.copies):
            raise ExternalEvaluationError("no copy of the system can run episodes: " + "; ".join(
                f"{c.name}: {problems[c]}" for c in self.copies))
        for c, why in problems.items():
            self._drop(c, why)
        for c in list(self.copies):
            try:
                c.read_parameters(self.executor, max(RESEND_AFTER, deadline - time.monotonic()))
            except PairFailed as exc:
                self._drop(c, str(exc))
        spin_until(self.executor, lambda: False, DISCOVERY_SETTLE)

    def _drop(self, copy, why):
        self.copies.remove(copy)
        copy.close()
        self.dropped.append((copy, why))
        if not self.copies:
            raise ExternalEvaluationError("no copy of the system is left: " + "; ".join(
                f"{c.name}: {w}" for c, w in self.dropped))
        self.node.get_logger().warning(f"dropping the copy in {copy.name}: {why}; its episode runs again on "
                                       f"another copy")

    def __call__(self, params, episodes, key):
        """``(totals, steps)``: episode ``episodes[p, m]`` with the tuned values ``params[p]``, seeded by
        :func:`~mcsps_ros.core.external.episode_seed` of ``key`` and its index."""
        totals = np.zeros(episodes.shape)
        steps = np.zeros(episodes.shape, dtype=np.int64)
        pending = [((p, m), key, int(episodes[p, m]), params[p]) for p in range(episodes.shape[0])
                   for m in range(episodes.shape[1])]
        busy = []
        while pending or busy:
            now = time.monotonic()
            for copy in [c for c in self.copies if c.job is None]:
                if not pending:
                    break
                # A copy whose target holds a job's values takes that job: no set needed.
                take = next((j for j in pending if copy.loaded is not None and np.array_equal(copy.loaded, j[3])),
                            pending[0])
                pending.remove(take)
                copy.start(take, now)
                busy.append(copy)
            self.executor.spin_once(timeout_sec=0.05)
            now = time.monotonic()
            for copy in list(busy):
                job = copy.job
                try:
                    done = copy.poll(now)
                except PairFailed as exc:
                    busy.remove(copy)
                    copy.abandon()
                    pending.insert(0, job)
                    self._drop(copy, str(exc))
                    continue
                if done is None:
                    continue
                busy.remove(copy)
                (p, m), totals[p, m], steps[p, m] = done
        return totals, steps

    def apply(self, position, timeout):
        """Set ``position``'s values on every copy's target; ``[(copy, None or why not)]``."""
        calls = []
        for c in self.copies:
            values = target_values(self.task.parameters, position, c.arrays)
            calls.append((c, ResentCall(c.set_target, _parameters_request(SetParametersAtomically, values),
                                        time.monotonic())))
        spin_until(self.executor, lambda: all(call.poll(time.monotonic()) is not None for _, call in calls),
                   timeout)
        out = []
        for c, call in calls:
            if call.response is None:
                call.cancel()
                out.append((c, f"no answer within {timeout:.1f} s"))
            elif not call.response.result.successful:
                out.append((c, f"refused: {call.response.result.reason or 'no reason given'}"))
            else:
                out.append((c, None))
        return out
