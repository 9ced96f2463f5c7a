"""``simulator`` node: steps one plant of the core and publishes its state, reward and episode events.

Modes (parameter ``mode``):

* ``realtime``: a wall-clock timer at the plant's dt (divided by ``speed``)
  steps the plant with the last command received, like a real plant; episodes
  follow one another from ``first_episode`` under rollout ``key``.
* ``lockstep``: nothing moves until a seeded episode is requested on the
  ``reset`` topic; then every command that answers the current state (its
  ``frame_id`` carries that state's tag) advances the plant by exactly one
  step and ``/clock`` advances by dt, so the graph can run on simulated time.
  Any other command (untagged, stale, for another episode) is dropped and
  counted in the episode's end event.

The physics is the core's (``problem.plant.step``); this node only carries
messages (the per-step ones as CDR bytes, :mod:`.cdr`: much cheaper than
rclpy's message objects). Every state says which ``(key, episode, step)`` it
is in its ``header.frame_id`` (:func:`mcsps_ros.topics.state_tag`), which is
what lets the controller draw the same action toss as the batch engine.
Everything read from the wire goes through :mod:`.inbound` first.

Recording (``record_path``): each step and event is written to the file
before it is published, so whatever a subscriber has seen is in the file.
"""

if __name__ == "__main__":  # python -m: the signal handler goes in before the imports below
    from mcsps_ros.entry import simulator as _entry

    raise SystemExit(_entry())


import json

from rclpy.node import Node
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, Float64MultiArray, String, UInt64MultiArray

from .. import topics
from .. import stopping
from ..core import warmup
from ..core.problems import make_problem
from . import cdr, inbound
from .common import CLOCK_QOS, LATCHED_QOS, STREAM_QOS, declare_parameters, run_node


class SimulatorNode(Node):
    """One plant under ``/mcsps`` (remap ``__ns`` for more); see ``msg_docs/simulator.md``."""

    def __init__(self, **kwargs):
        kwargs.setdefault("namespace", topics.DEFAULT_NAMESPACE)
        super().__init__("simulator", **kwargs)
        p = declare_parameters(self, "simulator")
        self.benchmark = p["benchmark"]
        self.problem = make_problem(self.benchmark)
        self.plant = self.problem.plant
        self.mode = p["mode"]
        self.lockstep = self.mode == "lockstep"
        self.loop = p["loop"]
        self.dt_ns = int(round(self.plant.dt * 1e9))
        self.state_encoder = cdr.JointStateEncoder(topics.joints(self.benchmark))
        # Compile (or load) the plant kernels now, not on the first command of an episode.
        with stopping.prompt_exit("compiling the kernels", status=0):  # a serving node stops with 0
            warmup.compile_kernels(self.benchmark, role="simulator", log=self.get_logger().info)

        self.state_pub = self.create_publisher(JointState, topics.STATE, STREAM_QOS)
        self.reward_pub = self.create_publisher(Float64, topics.REWARD, STREAM_QOS)
        self.applied_pub = self.create_publisher(Float64, topics.APPLIED, STREAM_QOS)
        self.episode_pub = self.create_publisher(String, topics.EPISODE, STREAM_QOS)
        self.clock_pub = self.create_publisher(Clock, topics.CLOCK, CLOCK_QOS) if self.lockstep else None
        self.drops = inbound.DropLog(self.get_logger())
        self.create_subscription(JointState, topics.COMMAND,
                                 inbound.guarded(self.drops, topics.COMMAND, self._on_command), STREAM_QOS, raw=True)
        self.create_subscription(UInt64MultiArray, topics.RESET,
                                 inbound.guarded(self.drops, topics.RESET, self._on_reset), STREAM_QOS, raw=True)

        self.recorder = self._open_recorder(p["record_path"])
        if self.recorder is not None:
            # The recording's policy channel holds what the optimizer publishes as its best (latched): the
            # policy a display pair plays.
            self.create_subscription(Float64MultiArray, topics.BEST_POLICY,
                                     inbound.guarded(self.drops, topics.BEST_POLICY, self._on_best_policy),
                                     LATCHED_QOS, raw=True)
        self.sim_ns = 0           # simulated time since start (lockstep: advanced by dt per step)
        self.running = False      # an episode is in progress
        self.command = 0.0        # realtime: the command held until the next one arrives
        self.key = self.episode = self.step_index = 0
        self.request = None       # the reset's request number, echoed in the episode's events
        self.commands_dropped = 0  # in the current episode: commands that answered no waiting state
        self.state = None
        self.total = 0.0
        if not self.lockstep:
            self.create_timer(self.plant.dt / p["speed"], self._tick)
            self.start_episode(p["key"], p["first_episode"])
        self.get_logger().info(f"{self.benchmark} simulator in {p['mode']} mode, dt {self.plant.dt} s")

    # -- episodes -------------------------------------------------------------
    def start_episode(self, key, episode, request=None):
        """Start episode ``episode`` of rollout ``key`` (any episode in progress is abandoned)."""
        if self.state is not None:
            self.sim_ns += self.dt_ns  # one dt after the last state published, as in the recordings
        self.key, self.episode, self.step_index, self.total = int(key), int(episode), 0, 0.0
        self.request, self.commands_dropped = request, 0
        self.state = self.plant.initial_state(self.key, self.episode)
        self.running = True
        self._publish_event("start", state=[float(v) for v in self.state])
        self._publish_state(final=False)
        if self.clock_pub is not None:
            self.clock_pub.publish(cdr.clock(self.sim_ns))  # the time of the initial state

    def _advance(self, command):
        """One plant step under ``command`` (the action or torque) at the current (key, episode, step)."""
        before_ns = self.sim_ns
        self.state, reward, done, applied = self.plant.step(self.state, command, self.key, self.episode,
                                                            self.step_index)
        self.step_index += 1
        self.total += reward
        self.sim_ns += self.dt_ns
        final = done or self.step_index >= self.problem.max_steps
        if self.recorder is not None:  # the state before was recorded when it was published
            self.recorder.write_step(before_ns, None, command, applied, reward,
                                     topics.state_tag(self.key, self.episode, self.step_index - 1))
        # The state first: it is the controller's cue, the rest is off the round trip's critical path.
        self._publish_state(final)
        if self.clock_pub is not None:
            self.clock_pub.publish(cdr.clock(self.sim_ns))
        self.applied_pub.publish(cdr.float64(applied))
        self.reward_pub.publish(cdr.float64(reward))
        if final:
            self.running = False
            self._publish_event("end", steps=self.step_index, terminated=bool(done),
                                commands_dropped=self.commands_dropped, **{"return": self.total})

    # -- ROS side ---------------------------------------------------------------
    def _publish_state(self, final):
        stamp = self.sim_ns if self.lockstep else self.get_clock().now().nanoseconds
        tag = topics.state_tag(self.key, self.episode, self.step_index, final)
        if self.recorder is not None:  # every state a subscriber sees is in the file, an abandoned start's too
            self.recorder.write_step(self.sim_ns, self.state, tag=tag)
        self.state_pub.publish(self.state_encoder.encode(stamp, tag, *topics.state_to_joints(self.benchmark,
                                                                                             self.state)))

    def _publish_event(self, event, **fields):
        body = {"event": event, "benchmark": self.benchmark, "mode": self.mode, "key": self.key,
                "episode": self.episode, **fields}
        if self.request is not None:
            body["request"] = self.request
        if self.recorder is not None:
            self.recorder.write_episode_event(self.sim_ns, body)
        self.episode_pub.publish(String(data=json.dumps(body)))

    def _on_command(self, serialized):
        command = inbound.command(serialized, self.plant)
        if not self.lockstep:
            self.command = command.value  # a real plant holds whatever it was told last
            return
        waiting = (self.key, self.episode, self.step_index) if self.running else None
        if command.tag is None or command.tag != waiting:
            # Stale (an abandoned start of this episode, an earlier episode) or foreign: applying it
            # would shift the episode by a step, so only the answer to the waiting state counts.
            self.commands_dropped += self.running
            raise inbound.Rejected(f"lockstep applies only the command that answers the waiting state "
                                   f"{'none' if waiting is None else topics.state_tag(*waiting)}, this one "
                                   f"answers {'no state' if command.tag is None else topics.state_tag(*command.tag)}")
        self._advance(command.value)

    def _on_best_policy(self, serialized):
        params = inbound.policy(inbound.message(serialized, Float64MultiArray).data, self.problem.n_parameters)
        self.recorder.write_policy(self.sim_ns, params)

    def _on_reset(self, serialized):
        self.start_episode(*inbound.reset(inbound.message(serialized, UInt64MultiArray).data))

    def _tick(self):
        if self.running:
            self._advance(self.command)
        elif self.loop:
            # The next episode's first state one tick after the last one: one state per tick.
            self.start_episode(self.key, self.episode + 1)

    def _open_recorder(self, path):
        if not path:
            return None
        try:
            from ..recording.bag import McapRecorder
        except ImportError as exc:
            self.get_logger().error(f"cannot record to {path}: {exc}")
            return None
        self.get_logger().info(f"recording every step to {path}")
        # Writes run in callbacks, which a signal never cuts (.signals): close() after the spin loop is enough.
        # The plant itself (a plug-in's too): its name, dt, state names and units go into the file's metadata.
        return McapRecorder(path, self.plant, namespace=self.get_namespace(),
                            metadata={"recorded_by": self.get_fully_qualified_name()}, dt=self.plant.dt)

    def close(self):
        """Close the live recording, if any (called on shutdown, SIGINT and SIGTERM included); one that
        holds no state yet is removed instead (readers refuse a recording without states)."""
        if self.recorder is not None:
            if self.recorder.counts[topics.STATE]:
                self.recorder.close()
                self.get_logger().info(f"closed the recording {self.recorder.path}")
            else:
                left = self.recorder.abort()
                self.get_logger().info(f"no step recorded: {self.recorder.path} not written"
                                       + (f" ({left} is left)" if left else ""))
            self.recorder = None


def main(argv=None):
    return run_node("simulator", SimulatorNode, argv)

