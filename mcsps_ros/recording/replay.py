"""``replay``: republish an mcsps_ros MCAP recording on its ROS topics, or render it to a PNG.

    replay FILE [--speed X] [--namespace NS] [--wait-for-subscribers S | --subscribers N]
    replay FILE --png OUT.png

Publishing sends every recorded message (the stored cdr bytes, unchanged) at
its recorded time divided by ``--speed``, ``/clock`` included, on the
recorded topics (or under ``--namespace``), with the recorded QoS (so
``best_policy`` stays latched while replay runs), then exits 0. A message
sent before a subscription has matched never reaches it, so replay first
waits up to S s (default 5) for a state subscriber, or with ``--subscribers
N`` until N have matched, however long discovery takes. ``--png``
draws one panel per quantity (state components, command, applied
force/torque, reward) against simulated time, without ROS. A missing,
truncated, foreign or malformed file prints one error line and exits 2;
SIGINT or SIGTERM stops publishing and exits 130.

The file never chooses what code runs: replay publishes only the standard
types the package records (:data:`PUBLISHABLE`, each imported from a module
named here), checks every message decodes as its type first, and refuses a
file with any other type.
"""

if __name__ == "__main__":  # python -m: the signal handler goes in before the imports below
    from mcsps_ros.entry import replay as _entry

    raise SystemExit(_entry())


import argparse
import importlib
import sys
import time

import numpy as np

from .. import files
from ..topics import CLOCK, STATE
from .bag import RecordingError, normalise_namespace, read_recording, topic_name

# Schema name -> (module, class) of the rclpy message replay publishes it as: the types of
# recording.CHANNELS, written out so that no module name ever comes from a file.
PUBLISHABLE = {
    "sensor_msgs/msg/JointState": ("sensor_msgs.msg", "JointState"),
    "std_msgs/msg/Float64": ("std_msgs.msg", "Float64"),
    "std_msgs/msg/String": ("std_msgs.msg", "String"),
    "std_msgs/msg/Float64MultiArray": ("std_msgs.msg", "Float64MultiArray"),
    "rosgraph_msgs/msg/Clock": ("rosgraph_msgs.msg", "Clock"),
}

EXIT_BAD_FILE = 2
EXIT_MISSING_EXTRA = 2  # as every executable whose extra is not installed
EXIT_INTERRUPTED = 130
FIGURE_WIDTH_PX = 1200     # PNG width, pixels
PANEL_HEIGHT_PX = 200      # PNG height per panel, pixels
DPI = 100


def png_size(n_panels):
    """(width, height) in pixels of the PNG for ``n_panels`` panels."""
    return FIGURE_WIDTH_PX, PANEL_HEIGHT_PX * n_panels


def render_png(recording, out):
    """Plot ``recording`` (a :class:`~mcsps_ros.recording.bag.Recording`) to the PNG ``out``; returns the panel count."""
    import matplotlib.pyplot as plt

    fig, n_panels = draw(recording)
    files.save_figure(fig, out, dpi=DPI)  # atomic; no tight bbox: the size stays png_size(n_panels)
    plt.close(fig)
    return n_panels


def wrap_breaks(t, values):
    """``(t, values)`` with a NaN point inserted between two samples whose values differ by more than pi: a
    wrapped angle, plotted as published (the acrobot's th1 in [-pi/2, 3pi/2], th2 in [-pi, pi],
    docs/benchmarks.md), without a vertical line drawn across each wrap. Both figures (replay --png, report
    Fig. 3c) plot angles through this."""
    t, values = np.asarray(t, dtype=float), np.asarray(values, dtype=float)
    jumps = np.nonzero(np.abs(np.diff(values)) > np.pi)[0] + 1
    return np.insert(t, jumps, (t[jumps - 1] + t[jumps]) / 2), np.insert(values, jumps, np.nan)


def mark_acrobot_goal(th1_axis, th2_axis=None):
    """Shade the goal box's th1 range [pi/4, 3pi/4] (and on ``th2_axis``, if given, |th2| <= pi/4; not on a
    shared axis, where the two bands would read as one) and th1's upright pi/2."""
    from ..core.plants import ACRO_GOAL_TH1, ACRO_GOAL_TH2

    th1_axis.axhspan(*ACRO_GOAL_TH1, color="C2", alpha=0.15, lw=0, label="goal box")
    th1_axis.axhline(np.pi / 2, color="grey", lw=0.6, ls=":")
    if th2_axis is not None:
        th2_axis.axhspan(-ACRO_GOAL_TH2, ACRO_GOAL_TH2, color="C2", alpha=0.15, lw=0)


def draw(recording):
    """``(Figure, panel count)``: one panel per state component (angles as published, wrapped, see
    :func:`wrap_breaks`; the acrobot's goal box shaded), command, applied, reward."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(recording.metadata.get("state_names") or [])
    units = list(recording.metadata.get("state_units") or [])
    dim = max((e.states.shape[1] for e in recording.episodes if e.states.size), default=len(names))
    labels = [f"state[{i}]" for i in range(dim)]
    for i, name in enumerate(names[:dim]):
        labels[i] = f"{name} ({units[i]})" if i < len(units) else name
    panels = labels + ["command", "applied", "reward"]
    width, height = png_size(len(panels))
    fig, axes = plt.subplots(len(panels), 1, sharex=True, figsize=(width / DPI, height / DPI), dpi=DPI,
                             squeeze=False)
    axes = axes[:, 0]
    for e in recording.episodes:
        t = e.times_ns / 1e9                   # s of simulated time
        label = f"episode {e.episode} ({e.steps} steps, return {e.total:g})"
        for i in range(dim):
            x, values = t, e.states[:, i]
            if i < len(units) and units[i] == "rad" and len(values):
                x, values = wrap_breaks(t, values)
            axes[i].plot(x, values, lw=0.8, label=label)
        n = e.steps                            # per-step quantities are plotted at the start of their step
        for ax, values in zip(axes[dim:], (e.commands, e.applied, e.rewards)):
            ax.step(t[:n], values, where="post", lw=0.8)
    if recording.metadata.get("benchmark") == "acrobot" and dim >= 2:
        mark_acrobot_goal(axes[0], axes[1])
    for ax, name in zip(axes, panels):
        ax.set_ylabel(name)
        ax.grid(True, alpha=0.3)
    axes[-1].set_xlabel("simulated time (s)")
    if recording.episodes:
        axes[0].legend(loc="upper right", fontsize="small")
    fig.suptitle(f"{recording.metadata.get('benchmark')}: {recording.path.name}")
    fig.tight_layout()
    return fig, len(panels)


def check_publishable(recording):
    """Raise :class:`RecordingError` unless every message of ``recording`` has a :data:`PUBLISHABLE` type."""
    for m in recording.messages:
        if m.type_name not in PUBLISHABLE:
            raise RecordingError(f"{recording.path}: {m.topic} has type {m.type_name!r}, which replay does not "
                                 f"publish (known: {', '.join(sorted(PUBLISHABLE))})")


def _message_class(type_name):
    """The rclpy class of a :data:`PUBLISHABLE` type (``KeyError`` for any other)."""
    module, name = PUBLISHABLE[type_name]
    return getattr(importlib.import_module(module), name)


def _qos(profile_yaml):
    """An rclpy QoSProfile from recorded ``offered_qos_profiles`` (integer or string enums)."""
    import yaml
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

    try:
        offered = (yaml.safe_load(profile_yaml) or [{}])[0]
    except (yaml.YAMLError, IndexError, KeyError, TypeError):
        offered = {}
    if not isinstance(offered, dict):
        offered = {}  # not a QoS mapping: the defaults
    latched = offered.get("durability") in (1, "transient_local")
    best_effort = offered.get("reliability") in (2, "best_effort")
    depth = offered.get("depth")
    depth = depth if isinstance(depth, int) and not isinstance(depth, bool) and depth < 2 ** 31 else 10
    return QoSProfile(depth=max(depth, 10),
                      durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE,
                      reliability=ReliabilityPolicy.BEST_EFFORT if best_effort else ReliabilityPolicy.RELIABLE)


def remap(topic, recorded_namespace, namespace):
    """``topic`` moved from ``recorded_namespace`` to ``namespace`` (``None``: unchanged; global topics stay)."""
    if namespace is None or topic == CLOCK:
        return topic
    old = normalise_namespace(recorded_namespace)
    if old and not topic.startswith(old + "/"):
        return topic
    return topic_name(namespace, topic[len(old) + 1:])


# Fast DDS announces a new participant a few times in its first half second, then every 3 s: a subscriber
# that was running before replay is normally matched well within this, even on a loaded machine, but one lost
# announcement costs a whole period.
DEFAULT_WAIT_S = 5.0
# The subscription counts must hold this long: a listener's topics match one at a time, and the listener's own
# side of a match can complete later than ours (a best-effort reader drops what comes before).
SETTLE_S = 1.0
SETTLE_CAP_S = 2.0   # ... but a subscription the graph shows that never matches (other type, QoS) waits no longer


def _wait_for_listeners(node, publishers, state, timeout, subscribers=0):
    """Wait before the first publish, so that a subscriber started before replay misses nothing: a message
    sent before a subscription has matched never reaches it (a volatile reader, which is what
    ``ros2 topic echo`` started before the publisher asks for, gets no history).

    With ``subscribers`` = N > 0, wait (without a time limit; SIGINT / SIGTERM end it) until N subscriptions
    to the state topic have matched; otherwise wait up to ``timeout`` s for the first. Then wait until every
    subscription the ROS graph shows on each replayed topic has matched and no count has changed for
    :data:`SETTLE_S` (at most :data:`SETTLE_CAP_S`). Returns the number of matched state subscriptions, or
    ``None`` if a signal came."""
    from ..nodes import signals

    deadline = time.monotonic() + timeout
    while True:
        if signals.received() is not None:
            return None
        matched = state.get_subscription_count()
        if (matched >= subscribers > 0) or (subscribers <= 0 and (matched > 0 or time.monotonic() >= deadline)):
            break
        time.sleep(0.02)
    counts, stable_since = None, time.monotonic()
    cap = stable_since + SETTLE_CAP_S
    while time.monotonic() < cap and signals.received() is None:
        now = [(p.get_subscription_count(), node.count_subscribers(p.topic_name)) for p in publishers.values()]
        if now != counts:
            counts, stable_since = now, time.monotonic()
        elif time.monotonic() - stable_since >= SETTLE_S and all(m >= g for m, g in now):
            break
        time.sleep(0.02)
    return None if signals.received() is not None else state.get_subscription_count()


def publish(metadata, messages, speed=1.0, namespace=None, wait_for_subscribers=DEFAULT_WAIT_S, args=None,
            source="replay", subscribers=0):
    """Publish ``messages`` (:class:`~mcsps_ros.recording.bag.RawMessage`, file order, :data:`PUBLISHABLE`
    types) at ``speed`` x the recorded rate. First waits for listeners (:func:`_wait_for_listeners`): until
    ``subscribers`` state subscriptions have matched if > 0, else up to ``wait_for_subscribers`` s for one.
    Returns ``False`` if interrupted (SIGINT / SIGTERM), ``True`` once everything was sent;
    :class:`RecordingError` (naming ``source``) for a topic ROS refuses."""
    import rclpy
    from rclpy.duration import Duration
    from rclpy.exceptions import NameValidationException
    from rclpy.signals import SignalHandlerOptions

    from ..nodes import signals

    # As in the nodes (.nodes.signals): a signal is only recorded, and the loop stops between two publishes;
    # rclpy's own handler would shut the context down under a publish in progress.
    restore_signals = signals.install("replay")
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node("replay")
    try:
        publishers = {}
        for m in messages:
            if m.topic not in publishers:
                topic = remap(m.topic, metadata["namespace"], namespace)
                try:
                    publishers[m.topic] = node.create_publisher(_message_class(m.type_name), topic, _qos(m.qos))
                except (NameValidationException, ValueError) as exc:
                    raise RecordingError(f"{source}: cannot publish on topic {topic!r}: "
                                         f"{' '.join(str(exc).split())}") from None
        state = publishers[topic_name(metadata["namespace"], STATE)]
        if subscribers > 0:
            node.get_logger().info(f"waiting for {subscribers} subscriber(s) on {state.topic_name}")
        matched = _wait_for_listeners(node, publishers, state, wait_for_subscribers, subscribers)
        if matched is None:
            node.get_logger().info(f"{signals.signal_name(signals.received())}: stopping the replay")
            return False
        if matched == 0:
            node.get_logger().warning(
                f"no subscriber on {state.topic_name} within {wait_for_subscribers:g} s: replaying anyway (one "
                f"that matches later misses the first messages; --subscribers N waits for N)")
        # Stable sort: messages written at the same time keep their recorded order.
        ordered = sorted(messages, key=lambda m: m.log_time)
        first = ordered[0].log_time
        start = time.monotonic()
        node.get_logger().info(f"replaying {len(ordered)} messages over "
                               f"{(ordered[-1].log_time - first) / 1e9 / speed:.2f} s (speed {speed:g}) "
                               f"to {matched} state subscriber(s)")
        for m in ordered:
            due = start + (m.log_time - first) / 1e9 / speed
            while time.monotonic() < due and signals.received() is None:
                time.sleep(min(0.1, max(0.0, due - time.monotonic())))  # slices: a signal ends the wait soon
            if signals.received() is not None:
                node.get_logger().info(f"{signals.signal_name(signals.received())}: stopping the replay")
                return False
            publishers[m.topic].publish(m.data)
        # Give reliable subscribers the tail of the log before the publishers go away.
        for pub in publishers.values():
            pub.wait_for_all_acked(Duration(seconds=2.0))
        return signals.received() is None
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
        restore_signals()  # a publish() called in-process leaves its caller's handlers as they were


def build_parser():
    parser = argparse.ArgumentParser(prog="replay", description=__doc__.split("\n\n")[0])
    parser.add_argument("file", help="an mcsps_ros recording (.mcap)")
    parser.add_argument("--speed", type=float, default=1.0, help="playback rate, x recorded (default 1)")
    parser.add_argument("--namespace", default=None, help="publish under this namespace instead of the recorded one")
    parser.add_argument("--wait-for-subscribers", type=float, default=DEFAULT_WAIT_S, metavar="S",
                        help=f"wait up to S seconds for a state subscriber before starting (default {DEFAULT_WAIT_S:g})")
    parser.add_argument("--subscribers", type=int, default=0, metavar="N",
                        help="instead, wait (with no time limit) until N subscribers of the state topic have "
                             "matched, so that none of them misses the first messages (default 0: do not)")
    parser.add_argument("--png", metavar="OUT", help="render the trajectory to this PNG instead of publishing")
    return parser


def main(argv=None):
    argv = sys.argv[1:] if argv is None else list(argv)
    # ROS arguments (--ros-args ...) go to rclpy, the rest to argparse.
    ros_args = argv[argv.index("--ros-args"):] if "--ros-args" in argv else []
    parser = build_parser()
    opts = parser.parse_args(argv[:len(argv) - len(ros_args)])
    if not np.isfinite(opts.speed) or opts.speed <= 0:
        parser.error(f"--speed must be a positive number, got {opts.speed}")
    if not np.isfinite(opts.wait_for_subscribers) or opts.wait_for_subscribers < 0:
        parser.error(f"--wait-for-subscribers must be a number of seconds >= 0, got {opts.wait_for_subscribers}")
    if opts.subscribers < 0:
        parser.error(f"--subscribers must be >= 0, got {opts.subscribers}")
    try:
        if opts.png:
            recording = read_recording(opts.file)
            try:
                n = render_png(recording, opts.png)
            except OSError as exc:
                print(f"replay: error: cannot write {opts.png}: {exc}", file=sys.stderr)
                return 1
            print(f"replay: wrote {opts.png} ({n} panels, {len(recording.episodes)} episodes)")
            return 0
        # Read and check it all (every message decoded, every type known) before anything is published.
        recording = read_recording(opts.file)
        check_publishable(recording)
        if not publish(recording.metadata, recording.messages, opts.speed, opts.namespace,
                       opts.wait_for_subscribers, args=["replay"] + ros_args, source=opts.file,
                       subscribers=opts.subscribers):
            return EXIT_INTERRUPTED
    except RecordingError as exc:
        print(f"replay: error: {exc}", file=sys.stderr)
        return EXIT_BAD_FILE
    except ImportError as exc:  # the pip route without the `ros` / `plots` extras
        print(f"replay: error: {exc.name or exc} is not installed (pip install 'mcsps_ros[ros,plots]')",
              file=sys.stderr)
        return EXIT_MISSING_EXTRA
    return 0

