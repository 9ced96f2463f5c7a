"""``bridge``: the ``/mcsps/*`` topics live in Foxglove, over the Foxglove WebSocket protocol, no ROS install needed.

Subscribes to the namespace's topics (and ``/clock``) with the QoS the nodes
offer and forwards each message's CDR bytes unchanged on a foxglove-sdk
channel of the same topic name, message encoding ``cdr`` and a ``ros2msg``
schema holding the type's full definition (``recording.DEFINITIONS``, the
text the MCAP recordings carry), so Foxglove decodes them natively and one
layout (``share/foxglove/mcsps_layout.json``) serves the live view and the
recordings. The latched topics (``progress``, ``best_policy``) stay latched
through the bridge: a client that subscribes gets the last message at once.
Usage::

    bridge                                   # /mcsps on ws://127.0.0.1:8765, until Ctrl-C
    bridge --port 0                          # any free port (printed)
    bridge --host 0.0.0.0                    # reachable from other machines (no authentication!)
    bridge --ros-args -r __ns:=/other        # another namespace

Needs foxglove-sdk (``pip install 'mcsps_ros[foxglove]'``). See ``msg_docs/bridge.md``.
"""

if __name__ == "__main__":  # python -m: the signal handler goes in before the imports below
    from mcsps_ros.entry import bridge as _entry

    raise SystemExit(_entry())


import argparse
import sys
import threading

from rclpy.node import Node
from rclpy.utilities import remove_ros_args
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, Float64MultiArray, String

from .. import config, topics
from ..recording.bag import DEFINITIONS
from .common import CLOCK_QOS, LATCHED_QOS, PROGRESS_QOS, STREAM_QOS, UPDATE_QOS, run_node

INSTALL_HINT = "pip install 'mcsps_ros[foxglove]'"
DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765
# Messages queued per WebSocket client before the oldest is dropped (the SDK's default is 1024): a lockstep
# episode sends five messages per step, and a 3000-step one must fit while a viewer catches up.
BACKLOG = 16384

# Forwarded topics: name (relative to the namespace unless absolute) -> (message class, type name, QoS).
FORWARDED = {
    topics.STATE: (JointState, "sensor_msgs/msg/JointState", STREAM_QOS),
    topics.COMMAND: (JointState, "sensor_msgs/msg/JointState", STREAM_QOS),
    topics.APPLIED: (Float64, "std_msgs/msg/Float64", STREAM_QOS),
    topics.REWARD: (Float64, "std_msgs/msg/Float64", STREAM_QOS),
    topics.EPISODE: (String, "std_msgs/msg/String", STREAM_QOS),
    # The optimizer keeps every iteration for late joiners: a bridge that matches it late gets them all.
    topics.PROGRESS: (Float64MultiArray, "std_msgs/msg/Float64MultiArray", PROGRESS_QOS),
    topics.SWARM_FITNESS: (Float64MultiArray, "std_msgs/msg/Float64MultiArray", UPDATE_QOS),
    topics.BEST_POLICY: (Float64MultiArray, "std_msgs/msg/Float64MultiArray", LATCHED_QOS),
    topics.CLOCK: (Clock, "rosgraph_msgs/msg/Clock", CLOCK_QOS),
}
LATCHED = (topics.PROGRESS, topics.BEST_POLICY)


class LatchedReplay:
    """Keeps the last message of each latched channel and logs it again when a client subscribes to it.

    A ``foxglove.websocket.ServerListener``. The replay goes to every
    subscriber of the channel: the SDK's Python ``Client`` gives no sink id to
    address one client (its ``id`` is a different counter), so a client already
    subscribed sees the latest message once more, which changes nothing it
    shows. The server calls ``on_subscribe`` from its own thread; storing and
    replaying share a lock, so an older message never follows a newer one.
    Each subscription is reported on ``logger`` (info), once its replay is sent.
    """

    def __init__(self, logger):
        self._logger = logger  # says when a subscription starts: what it gets comes after that line
        self._lock = threading.Lock()
        self._channels = {}    # channel id -> foxglove Channel
        self._last = {}        # channel id -> CDR bytes

    def watch(self, channel):
        self._channels[channel.id()] = channel

    def forward(self, channel, data):
        """Log ``data`` on ``channel`` for every subscriber, keeping it for later ones."""
        with self._lock:
            self._last[channel.id()] = data
            channel.log(data)

    def on_subscribe(self, client, channel_view):
        with self._lock:
            data = self._last.get(channel_view.id)
            if data is not None:
                self._channels[channel_view.id].log(data)
        self._logger.info(f"a client subscribed to {channel_view.topic}")

    def on_unsubscribe(self, client, channel_view):
        pass


class BridgeNode(Node):
    """Forwards :data:`FORWARDED` to a Foxglove WebSocket server on ``host:port`` (0: any free port).

    Raises ``config.ConfigError`` if the server cannot start (port taken, bad host).
    ``port`` is the port actually served; ``channels`` maps each resolved topic
    name (remappings applied) to its foxglove channel.
    """

    def __init__(self, host=DEFAULT_HOST, port=DEFAULT_PORT, **kwargs):
        import foxglove

        kwargs.setdefault("namespace", topics.DEFAULT_NAMESPACE)
        super().__init__("bridge", **kwargs)
        # A context of our own: only these channels reach this server.
        self._context = foxglove.Context()
        self._replay = LatchedReplay(self.get_logger())
        self.channels = {}
        self.server = None
        for name, (msg_class, type_name, qos) in FORWARDED.items():
            topic = self.resolve_topic_name(name)  # namespace and remappings applied, as the graph sees it
            schema = foxglove.Schema(name=type_name, encoding="ros2msg", data=DEFINITIONS[type_name].encode())
            channel = foxglove.Channel(topic, schema=schema, message_encoding="cdr", context=self._context)
            if name in LATCHED:
                self._replay.watch(channel)
                forward = (lambda data, channel=channel: self._replay.forward(channel, data))
            else:
                forward = channel.log
            self.create_subscription(msg_class, name, forward, qos, raw=True)
            self.channels[topic] = channel
        try:
            self.server = foxglove.start_server(name=f"mcsps_ros bridge {self.get_namespace()}", host=host, port=port,
                                                context=self._context, server_listener=self._replay,
                                                message_backlog_size=BACKLOG)
        except Exception as exc:  # the SDK raises its own error types (address in use, bad host)
            raise config.ConfigError(f"cannot serve on ws://{host}:{port}: {exc}") from None
        self.port = self.server.port
        # stdout, one line: how a user (or a test) learns the port, ``--port 0`` included.
        print(f"bridge: serving {self.get_namespace()} ({len(self.channels)} topics) on ws://{host}:{self.port}",
              flush=True)

    def close(self):
        """Stop the server (clients see the connection close) and unadvertise the channels."""
        if self.server is not None:
            self.server.stop()
            self.server = None
        for channel in self.channels.values():
            channel.close()


def main(argv=None):
    argv = sys.argv if argv is None else argv
    parser = argparse.ArgumentParser(prog="bridge", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--port", type=int, default=DEFAULT_PORT,
                        help=f"TCP port of the WebSocket server (default {DEFAULT_PORT}; 0: any free port)")
    parser.add_argument("--host", default=DEFAULT_HOST,
                        help=f"address to listen on (default {DEFAULT_HOST}, this machine only; 0.0.0.0 exposes the "
                             "topics to every machine that can reach this one, without authentication)")
    args = parser.parse_args(remove_ros_args(argv)[1:])
    if not 0 <= args.port <= 65535:
        parser.error(f"--port {args.port}: must be in 0 .. 65535")
    try:
        import foxglove  # noqa: F401
    except ImportError:
        print(f"bridge: foxglove-sdk is not installed: {INSTALL_HINT}", file=sys.stderr)
        return 1
    return run_node("bridge", lambda: BridgeNode(args.host, args.port), argv, own_arguments=True)

