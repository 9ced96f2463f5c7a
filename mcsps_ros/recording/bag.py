"""MCAP recordings of policy rollouts: writing (:class:`McapRecorder`) and reading (:func:`read_recording`).

A recording is one ``.mcap`` file in the ``ros2`` profile: ``cdr`` messages of
standard types whose schemas carry the full message definitions, so
``ros2 bag play``, Foxglove and ``rosbags`` read it as it is. No ROS import:
the core and scripts record without rclpy.

Timeline (``log_time`` = ``publish_time`` = simulated time in ns, also used for
header stamps and ``/clock``): step ``t`` of an episode is at
``start + t * dt``. At that time the recorder writes ``/clock``, the state
``s_t`` and, except after the last step, the command chosen in ``s_t``, the
force/torque applied during the step ``s_t -> s_{t+1}`` and the reward of that
step. Each episode is framed by ``start``/``end`` events at the times of its
first and last state; the next episode starts one ``dt`` after the last state.

Topics under the namespace (default ``/mcsps``), see :mod:`mcsps_ros.topics`:
``state`` (JointState), ``command``, ``applied``, ``reward`` (Float64),
``episode`` (String, JSON), ``best_policy`` (Float64MultiArray, latched), and
the global ``/clock``. The ``mcsps`` metadata record holds the benchmark,
namespace, time step, the state's names and units, package version and the
caller's metadata (seed, key, configuration); JSON-encoded values are listed
under ``json_keys``.

Plants: the built-in benchmarks' JointState has one joint per
position/velocity pair (:data:`mcsps_ros.topics.JOINTS`); a plug-in plant's
(:mod:`mcsps_ros.core.plugins`) has one joint per state component, named as
the plug-in names it, its position the component, no velocities. The reader
takes that layout from the file's metadata alone (``state_names``) and never
looks a plug-in up, so a plug-in's recording reads, replays and renders where
the plug-in is not installed, and a file never makes the reader import code.

Stopping: a file is written under a temporary name of its own beside it,
``.<name>.<random>.part`` (:class:`mcsps_ros.files.AtomicFile`: two recorders
of one path never share it), and only appears under its name once closed:
fsync'ed, renamed, the folder fsync'ed. So a file under its final name is
always whole. A recorder given ``stop`` (a callable) raises
:class:`RecordingInterrupted` at the first write after ``stop()`` turns true;
:func:`record_best_policy` then removes its temporary (nothing is left under
the final name). The nodes stop on signals
that way (:mod:`mcsps_ros.nodes.signals`: a handler that only records).
Programs without rclpy can call :func:`install_signal_close` on a recorder,
so SIGINT/SIGTERM close the file between two writes and then stop the process
as before (a bare ``KeyboardInterrupt`` could land inside a write).
"""

import json
import re
import signal
import threading
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .. import __version__
from ..core.plants import PLANTS
from ..files import AtomicFile, leftovers
from ..topics import (APPLIED, BEST_POLICY, CLOCK, COMMAND, DEFAULT_NAMESPACE, EPISODE, JOINTS, POLICY_PARAMETER,
                     REWARD, STATE, command_joint, joints_to_state, state_tag, state_to_joints)

FORMAT = "mcsps_ros/recording/2"   # 2: commands are tagged JointStates (effort[0]), states carry their tags
FORMATS_READ = ("mcsps_ros/recording/1", FORMAT)
LEGACY_COMMAND = ("command", "std_msgs/msg/Float64")  # format 1
MCAP_MAGIC = b"\x89MCAP0\r\n"
METADATA_NAME = "mcsps"
RESERVED_METADATA = ("format", "benchmark", "namespace", "package_version", "dt", "state_names", "state_units",
                     "json_keys")

_SEPARATOR = "\n" + "=" * 80 + "\n"
_TIME = "int32 sec\nuint32 nanosec\n"
_HEADER = "builtin_interfaces/Time stamp\nstring frame_id\n"
_DIMENSION = "string label\nuint32 size\nuint32 stride\n"
_LAYOUT = "MultiArrayDimension[] dim\nuint32 data_offset\n"


def _definition(main, *dependencies):
    """Full definition text as rosbag2 writes it: the type, then each dependency after a separator."""
    return main + "".join(f"{_SEPARATOR}MSG: {name}\n{text}" for name, text in dependencies)


# Message definitions (the fields of the Jazzy .msg files), so recording needs no ROS install.
DEFINITIONS = {
    "sensor_msgs/msg/JointState": _definition(
        "std_msgs/Header header\nstring[] name\nfloat64[] position\nfloat64[] velocity\nfloat64[] effort\n",
        ("std_msgs/Header", _HEADER), ("builtin_interfaces/Time", _TIME)),
    "std_msgs/msg/Float64": "float64 data\n",
    "std_msgs/msg/String": "string data\n",
    "std_msgs/msg/Float64MultiArray": _definition(
        "MultiArrayLayout layout\nfloat64[] data\n",
        ("std_msgs/MultiArrayLayout", _LAYOUT), ("std_msgs/MultiArrayDimension", _DIMENSION)),
    "rosgraph_msgs/msg/Clock": _definition("builtin_interfaces/Time clock\n", ("builtin_interfaces/Time", _TIME)),
}


def _qos_yaml(depth, durability):
    """rosbag2's ``offered_qos_profiles`` text with integer enums (read by every distro since Humble).

    ``durability``: 1 transient_local, 2 volatile; history keep_last (1), reliable (1),
    liveliness automatic (1), durations 0 = unspecified.
    """
    zero = "\n    sec: 0\n    nsec: 0"
    return (f"- history: 1\n  depth: {depth}\n  reliability: 1\n  durability: {durability}\n"
            f"  deadline:{zero}\n  lifespan:{zero}\n  liveliness: 1\n  liveliness_lease_duration:{zero}\n"
            "  avoid_ros_namespace_conventions: false")


# As the nodes offer them (mcsps_ros.nodes.common): per-step streams, /clock, latched best policy.
STREAM_QOS = _qos_yaml(100, 2)
CLOCK_QOS = _qos_yaml(1, 2)
LATCHED_QOS = _qos_yaml(1, 1)

# Relative topic name -> (type, offered QoS).
CHANNELS = {
    CLOCK: ("rosgraph_msgs/msg/Clock", CLOCK_QOS),
    STATE: ("sensor_msgs/msg/JointState", STREAM_QOS),
    COMMAND: ("sensor_msgs/msg/JointState", STREAM_QOS),   # effort[0]; files of format 1 hold a Float64
    APPLIED: ("std_msgs/msg/Float64", STREAM_QOS),
    REWARD: ("std_msgs/msg/Float64", STREAM_QOS),
    EPISODE: ("std_msgs/msg/String", STREAM_QOS),
    BEST_POLICY: ("std_msgs/msg/Float64MultiArray", LATCHED_QOS),
}


class RecordingInterrupted(Exception):
    """A recorder's ``stop()`` turned true: the write stopped before it was finished.

    :func:`record_best_policy` fills in ``episodes`` (whole episodes written
    before the stop) and ``left`` (the temporary file left behind, or ``None``:
    removed or never created).
    """

    def __init__(self, path):
        super().__init__(f"{path}: write interrupted")
        self.path = Path(path)
        self.episodes = 0
        self.left = None


class RecordingError(ValueError):
    """A file that is missing, incomplete, corrupt or not an mcsps_ros recording (the message names it)."""


def normalise_namespace(namespace):
    """``"mcsps"``, ``"/mcsps/"`` -> ``"/mcsps"``; ``""`` or ``"/"`` -> ``""`` (the root)."""
    parts = [p for p in str(namespace).split("/") if p]
    return "/" + "/".join(parts) if parts else ""


def topic_name(namespace, name):
    """Absolute topic of the relative ``name`` under ``namespace``; absolute names stay as they are."""
    return name if name.startswith("/") else f"{normalise_namespace(namespace)}/{name}"


def _stamp(t_ns):
    return {"sec": int(t_ns) // 1_000_000_000, "nanosec": int(t_ns) % 1_000_000_000}


def _plain(value):
    """JSON fallback for numpy scalars and arrays."""
    if hasattr(value, "tolist"):
        return value.tolist()
    raise TypeError(f"metadata value {value!r} is not JSON-serialisable")


# A plug-in's name as mcsps_ros.core.plugins accepts it (lower-case letters, digits, _): what the reader takes as
# a plug-in's benchmark name in a file's metadata, so the name in a message or a figure title is one plain word.
_PLUGIN_NAME = re.compile(r"[a-z][a-z0-9_]{0,99}\Z")


def recorded_plant(benchmark):
    """The plant a recorder records: ``benchmark`` itself if it is a plant object (anything with the
    interface of the built-in plant classes: ``name``, ``dt`` in s, ``state_names``, ``state_units``, such
    as ``problem.plant`` or a plug-in's :class:`~mcsps_ros.core.plugins.PluginPlant`), else the built-in
    plant of that name or the plug-in of that name (registered, or installed: its entry point is loaded).
    ``ValueError`` naming the fault for an unknown name or a plant object without those attributes."""
    if isinstance(benchmark, str):
        if benchmark in PLANTS:
            return PLANTS[benchmark]
        from ..core import plugins  # looked up only for a name that is not built in

        spec = plugins.find_plant(benchmark)  # PluginError (a ValueError) for a plug-in that fails to load
        if spec is None:
            raise ValueError(plugins.unknown_benchmark(benchmark))
        return plugins.PluginPlant(spec)
    plant = benchmark
    try:
        name, dt = plant.name, float(plant.dt)
        names, units = [str(v) for v in plant.state_names], [str(v) for v in plant.state_units]
    except (AttributeError, TypeError, ValueError) as exc:
        raise ValueError(f"a recorder needs a benchmark name or a plant with name, dt, state_names and "
                         f"state_units; a {type(plant).__name__} lacks them ({exc})") from None
    if not isinstance(name, str) or not (name in JOINTS or _PLUGIN_NAME.match(name)):
        raise ValueError(f"plant name {name!r} is neither a built-in benchmark's nor a plug-in's "
                         f"(lower-case letters, digits and _)")
    if not names or len(units) != len(names):
        raise ValueError(f"plant {name!r}: {len(names)} state names and {len(units)} units; one unit per name, "
                         f"at least one")
    if name in JOINTS and len(names) != 2 * len(JOINTS[name]):
        raise ValueError(f"plant {name!r} has {len(names)} state components; the {name} recording layout holds "
                         f"{2 * len(JOINTS[name])}")
    if not 0 < dt < float("inf"):
        raise ValueError(f"plant {name!r}: dt must be a positive number of seconds, got {plant.dt!r}")
    return plant


def state_layout(metadata):
    """``(positions, velocities)`` per recorded JointState for a recording's (decoded) ``metadata``: a
    built-in benchmark's joints each carry one of each; a plug-in's state is one position per state name."""
    benchmark = metadata["benchmark"]
    if benchmark in JOINTS:
        return len(JOINTS[benchmark]), len(JOINTS[benchmark])
    return len(metadata["state_names"]), 0


def dt_ns(dt):
    """A time step in seconds as whole nanoseconds (step times are then exact integers)."""
    return int(round(float(dt) * 1e9))


class McapRecorder:
    """Writes one recording; use as a context manager.

    ``path``: the ``.mcap`` file (parent folders are created); ``benchmark``:
    a built-in benchmark's or a plug-in's name, or a plant object (see
    :func:`recorded_plant`: ``problem.plant`` records a plug-in without a
    registry lookup); it sets the JointState layout and the metadata's
    ``dt``, ``state_names`` and ``state_units``;
    ``metadata``: extra entries for the ``mcsps`` record (strings as they are,
    anything else JSON-encoded). ``compression``: ``"zstd"``, ``"lz4"`` or
    ``"none"`` for the chunks. ``stop``: a callable asked before every
    write; once it returns true, writes raise :class:`RecordingInterrupted`
    (the file stays under its temporary name: :meth:`close` or :meth:`abort` it).
    """

    def __init__(self, path, benchmark, namespace=DEFAULT_NAMESPACE, metadata=None, dt=None,
                 compression="zstd", chunk_size=1 << 20, stop=None):
        from mcap.writer import CompressionType, Writer
        from mcap_ros2._dynamic import serialize_dynamic

        plant = recorded_plant(benchmark)
        try:
            compression = CompressionType[compression.upper()]
        except KeyError:
            raise ValueError(f"unknown compression {compression!r}; choose zstd, lz4 or none") from None
        clash = sorted(set(metadata or {}) & set(RESERVED_METADATA))
        if clash:
            raise ValueError(f"metadata keys {clash} are reserved for the recorder")
        self.path = Path(path)
        self.plant = plant
        self.benchmark = plant.name
        self.namespace = normalise_namespace(namespace)
        # A built-in's joints hold position/velocity pairs; a plug-in's one state component each (positions only).
        self.joint_names = list(JOINTS[plant.name]) if plant.name in JOINTS else [str(v) for v in plant.state_names]
        self.state_size = len(plant.state_names)
        self.command_joint = command_joint(plant.name)
        self.closed = False
        self.stopped_by_signal = False
        self.counts = {name: 0 for name in CHANNELS}  # messages written per relative topic
        self._stop = stop
        self._lock = threading.Lock()
        self._local = threading.local()   # per thread: writes in progress, signal action deferred
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._target = AtomicFile(self.path, "wb")
        try:
            self._writer = Writer(self._target.file, chunk_size=chunk_size, compression=compression,
                                  enable_data_crcs=True)
            self._writer.start(profile="ros2", library=f"mcsps_ros/{__version__}")
            self._channels = {}
            schemas = {}  # one schema record per message type: state and command share JointState, ...
            for name, (type_name, qos) in CHANNELS.items():
                text = DEFINITIONS[type_name]
                if type_name not in schemas:
                    schemas[type_name] = self._writer.register_schema(type_name, "ros2msg", text.encode())
                topic = topic_name(self.namespace, name)
                channel_id = self._writer.register_channel(topic, "cdr", schemas[type_name],
                                                           {"offered_qos_profiles": qos})
                self._channels[name] = (channel_id, serialize_dynamic(type_name, text)[type_name])
            # A 'rosbag2' record without serialized_metadata makes rosbag2 read the integer QoS enums.
            self._writer.add_metadata("rosbag2", {"ROS_DISTRO": "jazzy"})
            self._writer.add_metadata(METADATA_NAME, self._metadata_record(metadata or {}, dt))
        except BaseException:
            self._target.discard()  # e.g. metadata that is not JSON: no temporary left behind
            raise

    def _metadata_record(self, extra, dt):
        plant = self.plant
        values = {"format": FORMAT, "benchmark": self.benchmark, "namespace": self.namespace,
                  "package_version": __version__, "dt": plant.dt if dt is None else float(dt),
                  "state_names": [str(v) for v in plant.state_names],
                  "state_units": [str(v) for v in plant.state_units], **extra}
        record = {k: v if isinstance(v, str) else json.dumps(v, sort_keys=True, default=_plain)
                  for k, v in values.items()}
        record["json_keys"] = json.dumps(sorted(k for k, v in values.items() if not isinstance(v, str)))
        return record

    # -- writing ---------------------------------------------------------------------------------------------
    def _acquire(self):
        # Count this thread in before taking the lock: a signal handler running in between defers to _release.
        self._local.depth = getattr(self._local, "depth", 0) + 1
        self._lock.acquire()

    def _release(self):
        self._lock.release()
        self._local.depth -= 1
        pending = getattr(self._local, "pending", None)
        if self._local.depth == 0 and pending is not None:
            self._local.pending = None
            pending()

    def _write(self, items):
        """Write ``(relative topic, t_ns, message dict)`` items as one step no signal handler can split."""
        if self._stop is not None and self._stop():
            raise RecordingInterrupted(self.path)
        encoded = [(name, self._channels[name][0], int(t_ns), self._channels[name][1](message))
                   for name, t_ns, message in items]
        self._acquire()
        try:
            if self.closed:
                if self.stopped_by_signal:
                    return  # stopping: the file is already whole, later writes are dropped
                raise ValueError(f"{self.path}: recorder is closed")
            for name, channel_id, t_ns, data in encoded:
                self._writer.add_message(channel_id=channel_id, log_time=t_ns, publish_time=t_ns, data=data)
                self.counts[name] += 1
        finally:
            self._release()

    def write_step(self, t_ns, state, command=None, applied=None, reward=None, tag=""):
        """Write ``/clock`` and the state at ``t_ns`` (ns), then the step's command, applied force/torque
        (N or N m) and reward, each if given (leave them out for an episode's last state). ``tag`` is the
        state's ``frame_id`` (:func:`mcsps_ros.topics.state_tag`); the command carries it too, as live.
        ``state=None`` writes only the step's outcome, for a state written (and published) before."""
        stamp = _stamp(t_ns)
        items = []
        if state is not None:
            if len(state) != self.state_size:
                raise ValueError(f"{self.path}: a {self.benchmark} state has {self.state_size} components, got "
                                 f"{len(state)}")
            positions, velocities = state_to_joints(self.benchmark, state)
            items += [(CLOCK, t_ns, {"clock": stamp}),
                      (STATE, t_ns, {"header": {"stamp": stamp, "frame_id": tag}, "name": self.joint_names,
                                     "position": positions, "velocity": velocities, "effort": []})]
        if command is not None:
            items.append((COMMAND, t_ns, {"header": {"stamp": stamp, "frame_id": tag}, "name": [self.command_joint],
                                          "position": [], "velocity": [], "effort": [float(command)]}))
        items += [(name, t_ns, {"data": float(value)})
                  for name, value in ((APPLIED, applied), (REWARD, reward)) if value is not None]
        self._write(items)

    def write_episode_event(self, t_ns, event):
        """Write an episode event (a dict with ``event`` = ``"start"``/``"end"``, ``episode``, ``key``, ...) as JSON."""
        self._write([(EPISODE, t_ns, {"data": json.dumps(event, sort_keys=True)})])

    def write_policy(self, t_ns, params):
        """Write the policy parameters (latched ``best_policy``); episodes that follow use them."""
        data = [float(v) for v in np.ravel(params)]
        self._write([(BEST_POLICY, t_ns, {"layout": {"dim": [{"label": POLICY_PARAMETER, "size": len(data),
                                                               "stride": len(data)}], "data_offset": 0},
                                          "data": data})])

    def write_episode(self, start_ns, dt, episode, key, states, commands, applied, rewards, total=None,
                      terminated=False, **extra):
        """Write a whole episode (arrays as in :class:`~mcsps_ros.core.problems.Rollouts`, ``T = len(rewards)``)
        framed by its events, from ``start_ns`` with step ``dt`` (s). Returns the start time of the next one.

        The events carry the fields the simulator's live ones do (``mode`` is ``"batch"``: the compiled
        engine ran the episode, so no command was ever dropped)."""
        step = dt_ns(dt)
        n = len(rewards)
        common = {"benchmark": self.benchmark, "mode": "batch", "episode": int(episode), "key": int(key)}
        self.write_episode_event(start_ns, {"event": "start", **common, "state": [float(v) for v in states[0]]})
        for t in range(n):
            self.write_step(start_ns + t * step, states[t], commands[t], applied[t], rewards[t],
                            state_tag(key, episode, t))
        end_ns = start_ns + n * step
        self.write_step(end_ns, states[n], tag=state_tag(key, episode, n, final=True))
        total = float(np.sum(rewards[:n])) if total is None else float(total)
        self.write_episode_event(end_ns, {"event": "end", **common, "steps": n, "return": total,
                                          "terminated": bool(terminated), "commands_dropped": 0, **extra})
        return end_ns + step

    @property
    def temporary(self):
        """The file being written (``.<name>.<random>.part`` beside :attr:`path`), until :meth:`close`."""
        return Path(self._target.temporary)

    def close(self):
        """Finish the file (summary, statistics, footer), fsync it and move it to its name; idempotent.

        If finishing fails, the temporary is removed and the final name keeps what it held.
        """
        self._acquire()
        try:
            if self.closed:
                return
            self.closed = True
            try:
                self._writer.finish()
            except BaseException:
                self._target.discard()
                raise
            self._target.commit()
        finally:
            self._release()

    def abort(self):
        """Stop without finishing: close and remove the temporary (nothing appears under the name).

        Returns the temporary's path if it could not be removed, else ``None``;
        does nothing once closed.
        """
        self._acquire()
        try:
            if self.closed:
                return None
            self.closed = True
            left = self._target.discard()
            return None if left is None else Path(left)
        finally:
            self._release()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # -- signals ---------------------------------------------------------------------------------------------
    def _on_signal(self, action):
        """Run ``action`` (close, then pass the signal on) now, or right after the write it interrupted."""
        if getattr(self._local, "depth", 0):
            self._local.pending = action  # this thread is inside a write or close: finish it first
        else:
            action()


def install_signal_close(recorder, signals=(signal.SIGINT, signal.SIGTERM)):
    """Make ``signals`` close ``recorder`` between two writes (the file stays whole), then stop as usual.

    A plain ``KeyboardInterrupt`` can land in the middle of a write and leave
    a torn step or a corrupt file; this handler waits for the write to finish,
    closes the file, then runs the previous Python handler (SIGINT:
    ``KeyboardInterrupt``) or, where there was none, raises
    ``SystemExit(128 + signum)`` so ``finally`` blocks and rclpy shutdown still
    run. Ignored signals stay ignored. Call from the main thread of a program
    without rclpy: in a node it would replace the node's handlers
    (:mod:`mcsps_ros.nodes.signals`) and raise inside rclpy's callbacks; a
    node closes its recorder after its spin loop instead. Returns a function
    that restores the previous handlers.
    """
    previous = {}

    def handler(signum, frame):
        def action():
            recorder.stopped_by_signal = True
            recorder.close()
            before = previous[signum]
            signal.signal(signum, before)
            if callable(before):
                before(signum, frame)
            raise SystemExit(128 + signum)
        recorder._on_signal(action)

    for sig in signals:
        before = signal.getsignal(sig)
        if before in (signal.SIG_IGN, None):  # ignored, or a handler Python cannot call again
            continue
        previous[sig] = before
        signal.signal(sig, handler)

    def restore():
        for sig, before in previous.items():
            signal.signal(sig, before)
    return restore


def record_best_policy(problem, params, path, key, episodes=3, metadata=None, namespace=DEFAULT_NAMESPACE,
                       stop=None):
    """Record ``episodes`` fresh rollouts (indices 0..n-1 under rollout ``key``) of policy ``params``.

    The file holds the policy, then the episodes one after another (a
    deterministic problem such as the acrobot records its single trajectory
    once). ``metadata`` is added to the ``mcsps`` record with ``key`` and
    ``episodes``. Returns ``path``.

    The file appears under ``path`` only when every episode is written: if
    ``stop()`` (asked before every write) turns true, this raises
    :class:`RecordingInterrupted`, and on that or any other exception the
    temporary file is removed (``left`` on the exception says if it could not
    be).
    """
    params = problem.check_parameters(params)[0]
    if int(episodes) < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes!r}")
    result = problem.rollout(params[None, :], np.arange(int(episodes))[None, :], key, record=True)
    if stop is not None and stop():
        raise RecordingInterrupted(path)  # before the temporary file exists
    recorded = result.states.shape[1]
    info = {"key": int(key), "episodes": recorded, **(metadata or {})}
    # The problem's own plant: a plug-in's is recorded as it is, without a registry lookup.
    rec = McapRecorder(path, problem.plant, namespace=namespace, metadata=info, dt=problem.plant.dt, stop=stop)
    m = 0
    try:
        rec.write_policy(0, params)
        t_ns = 0
        for m in range(recorded):
            n = int(result.steps[0, m])
            # Whether the episode ended by itself (fall, goal) or at the cap: the last step again, through the
            # plant's own step function.
            done = problem.plant.step(result.states[0, m, n - 1], result.commands[0, m, n - 1], key, m, n - 1)[2]
            t_ns = rec.write_episode(t_ns, problem.plant.dt, m, key, result.states[0, m, :n + 1],
                                     result.commands[0, m, :n], result.applied[0, m, :n],
                                     result.rewards[0, m, :n], total=result.totals[0, m], terminated=done)
        m = recorded
    except RecordingInterrupted as exc:
        exc.episodes, exc.left = m, rec.abort()
        raise
    except BaseException:
        rec.abort()  # a partial file must never appear under the final name
        raise
    rec.close()
    return path


# -- reading ---------------------------------------------------------------------------------------------------
@dataclass
class RawMessage:
    """One message as stored: absolute ``topic``, schema ``type_name``, ``log_time`` (ns), cdr ``data``."""

    topic: str
    type_name: str
    log_time: int
    data: bytes
    qos: str = ""


@dataclass
class Episode:
    """One recorded episode: ``states`` (T+1, dim) or (T, dim) if cut short, per-step ``commands``,
    ``applied`` (N / N m), ``rewards`` (T,), state times ``times_ns``, the policy ``params`` in force."""

    episode: int
    key: int
    params: np.ndarray
    states: np.ndarray
    commands: np.ndarray
    applied: np.ndarray
    rewards: np.ndarray
    times_ns: np.ndarray
    steps: int
    total: float
    complete: bool
    end_event: dict = field(default_factory=dict)


@dataclass
class Recording:
    """A read recording: ``metadata`` (decoded ``mcsps`` record), ``episodes``, the ``policies`` written
    (in order) and every message in file order (``messages``, for replay)."""

    path: Path
    metadata: dict
    episodes: list
    policies: list
    messages: list

    @property
    def benchmark(self):
        return self.metadata["benchmark"]

    @property
    def namespace(self):
        return self.metadata["namespace"]


def _records(path):
    """All records of a whole, CRC-checked MCAP file, in file order; :class:`RecordingError` otherwise."""
    from mcap.stream_reader import StreamReader

    if not path.is_file():
        left = leftovers(path)
        hint = (f" (an unfinished {Path(left[-1]).name} exists beside it: its recorder was killed)" if left
                else "")
        raise RecordingError(f"{path}: no such recording{hint}")
    with open(path, "rb") as f:
        if f.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
            raise RecordingError(f"{path}: not an MCAP file")
        f.seek(0)
        try:
            return list(StreamReader(f, validate_crcs=True).records)
        except Exception as exc:  # any decoding failure means the file is not whole
            detail = f"{type(exc).__name__}: {exc}" if str(exc) else f"{type(exc).__name__}: ends early"
            raise RecordingError(f"{path}: truncated or corrupt MCAP file ({detail})") from None


def _decode_metadata(path, record):
    """The ``mcsps`` metadata record with its JSON values decoded and its reserved entries checked."""
    try:
        json_keys = json.loads(record.get("json_keys", "[]"))
    except json.JSONDecodeError as exc:
        raise RecordingError(f"{path}: metadata 'json_keys' is not JSON ({exc})") from None
    if not isinstance(json_keys, list) or not all(isinstance(k, str) for k in json_keys):
        raise RecordingError(f"{path}: metadata 'json_keys' must be a list of names, got {json_keys!r}")
    metadata = {}
    for k, v in record.items():
        if k == "json_keys":
            continue
        if k in json_keys:
            try:
                v = json.loads(v)
            except json.JSONDecodeError as exc:
                raise RecordingError(f"{path}: metadata {k!r} is not JSON ({exc})") from None
        metadata[k] = v
    for k in ("state_names", "state_units"):
        v = metadata.get(k, [])
        if not isinstance(v, list) or not all(isinstance(x, str) for x in v):
            raise RecordingError(f"{path}: metadata {k!r} must be a list of strings, got {v!r}")
    benchmark = metadata.get("benchmark")
    if benchmark not in JOINTS:
        # A plug-in's recording: its layout is the metadata's, one position per state name (the plug-in itself
        # is never looked up, so a file cannot make the reader import an entry point).
        names = metadata.get("state_names") or []
        if not (isinstance(benchmark, str) and _PLUGIN_NAME.match(benchmark) and names):
            raise RecordingError(f"{path}: metadata 'benchmark' must be one of {', '.join(sorted(JOINTS))} or a "
                                 f"plug-in plant's name with its 'state_names', got {benchmark!r}"
                                 + ("" if names else " and no state names"))
        units = metadata.get("state_units", [])
        if units and len(units) != len(names):
            raise RecordingError(f"{path}: metadata 'state_units' has {len(units)} entries, 'state_names' has "
                                 f"{len(names)}")
    if not isinstance(metadata.get("namespace"), str):
        raise RecordingError(f"{path}: metadata 'namespace' must be a string, got {metadata.get('namespace')!r}")
    dt = metadata.get("dt")
    if isinstance(dt, bool) or not isinstance(dt, (int, float)) or not 0 < dt < float("inf"):
        raise RecordingError(f"{path}: metadata 'dt' must be a positive number of seconds, got {dt!r}")
    return metadata


def read_messages(path):
    """``(metadata, [RawMessage])`` of an mcsps_ros recording, messages in file order.

    Raises :class:`RecordingError` naming the file if it is missing, not a
    whole MCAP file, or a foreign one (no ``mcsps`` metadata or no state topic),
    or if its metadata is malformed. The messages themselves are not decoded
    (:func:`read_recording` decodes and checks them).
    """
    from mcap.records import Channel, Message, Metadata, Schema, Statistics

    path = Path(path)
    records = _records(path)
    schemas, channels, messages, metadata, statistics = {}, {}, [], None, None
    for r in records:
        if isinstance(r, Schema):
            schemas[r.id] = r
        elif isinstance(r, Channel):
            channels[r.id] = r
        elif isinstance(r, Metadata) and r.name == METADATA_NAME and metadata is None:
            metadata = r.metadata
        elif isinstance(r, Statistics):
            statistics = r
        elif isinstance(r, Message):
            c = channels.get(r.channel_id)
            if c is None or c.schema_id not in schemas:
                raise RecordingError(f"{path}: message on unknown channel {r.channel_id}")
            messages.append(RawMessage(c.topic, schemas[c.schema_id].name, r.log_time, r.data,
                                       c.metadata.get("offered_qos_profiles", "")))
    if statistics is not None and statistics.message_count != len(messages):
        raise RecordingError(f"{path}: corrupt MCAP file ({len(messages)} messages, statistics say "
                             f"{statistics.message_count})")
    if metadata is None or metadata.get("format") not in FORMATS_READ:
        raise RecordingError(f"{path}: not an mcsps_ros recording (no '{METADATA_NAME}' metadata of format {FORMAT})")
    metadata = _decode_metadata(path, metadata)
    state_topic = topic_name(metadata["namespace"], STATE)
    if not any(m.topic == state_topic and m.type_name == CHANNELS[STATE][0] for m in messages):
        raise RecordingError(f"{path}: no messages on {state_topic}")
    return metadata, messages


def _at(m):
    """Where message ``m`` is, for error messages."""
    return f"{m.topic} at {m.log_time} ns"


def _event(path, m, text):
    """A recorded episode event: a JSON object with the fields the reader uses, of the right types."""
    try:
        event = json.loads(text)
    except json.JSONDecodeError as exc:
        raise RecordingError(f"{path}: episode event on {_at(m)} is not JSON ({exc})") from None
    if not isinstance(event, dict):
        raise RecordingError(f"{path}: episode event on {_at(m)} must be a JSON object, got {event!r}")
    if not isinstance(event.get("event"), str):
        raise RecordingError(f"{path}: episode event on {_at(m)} has no 'event' name: {event!r}")
    if event["event"] in ("start", "end"):
        fields = {"episode": int, "key": int} if event["event"] == "start" else {
            "episode": int, "key": int, "steps": int, "return": float}
        for name, kind in fields.items():
            value = event.get(name)
            if event["event"] == "end" and name in ("steps", "return") and name not in event:
                continue   # optional: the reader counts the steps and sums the rewards itself
            ok = (isinstance(value, int) and value >= 0) if kind is int else isinstance(value, (int, float))
            if isinstance(value, bool) or not ok:
                want = "a non-negative integer" if kind is int else "a number"
                raise RecordingError(f"{path}: {event['event']} event on {_at(m)}: {name!r} must be {want}, got "
                                     f"{value!r}")
    return event


def read_recording(path):
    """Read an mcsps_ros recording back into arrays (:class:`Recording`); :class:`RecordingError` if it
    is missing, truncated, corrupt, foreign, malformed or inconsistent (the message names the file and
    the fault): every message of a type the package records is decoded with the package's own
    definition, every episode event must be a JSON object with integer ``episode``/``key`` (and
    ``steps``, numeric ``return`` on an end). Messages of other types are kept undecoded."""
    from mcap_ros2.decoder import DecoderFactory
    from mcap.records import Schema

    path = Path(path)
    metadata, messages = read_messages(path)
    factory = DecoderFactory()
    decoders = {}
    # Decoded with the package's own definitions of these standard types, never the file's text.
    for type_name in {m.type_name for m in messages}:
        if type_name not in DEFINITIONS:
            continue
        schema = Schema(id=len(decoders) + 1, name=type_name, encoding="ros2msg", data=DEFINITIONS[type_name].encode())
        decoders[type_name] = factory.decoder_for("cdr", schema)
    relative = {topic_name(metadata["namespace"], name): name for name in CHANNELS}
    n_positions, n_velocities = state_layout(metadata)

    episodes, policies, current, params = [], [], None, None
    for m in messages:
        if m.type_name not in decoders:
            continue  # a type the package never records: not decoded (replay will not publish it)
        try:
            # Every message of a known type, ours or not: replay publishes them all.
            msg = decoders[m.type_name](m.data)
        except Exception as exc:  # any failure of the cdr decoder means bytes that are not this type
            raise RecordingError(f"{path}: message on {_at(m)} is not a valid {m.type_name} "
                                 f"({type(exc).__name__}: {exc})") from None
        name = relative.get(m.topic)
        if name is None or m.type_name != CHANNELS[name][0] and (name, m.type_name) != LEGACY_COMMAND:
            continue  # someone else's topic: not part of the recording
        if name == STATE and (len(msg.position) != n_positions or len(msg.velocity) != n_velocities):
            has = (f"{n_positions} of each" if n_positions == n_velocities
                   else f"{n_positions} positions and no velocities")
            raise RecordingError(f"{path}: state on {_at(m)} has {len(msg.position)} positions and "
                                 f"{len(msg.velocity)} velocities; a {metadata['benchmark']} state has {has}")
        if name == BEST_POLICY:
            params = np.array(msg.data, dtype=np.float64)
            policies.append(params)
        elif name == EPISODE:
            event = _event(path, m, msg.data)
            if event.get("event") == "start":
                if current is not None:
                    episodes.append(_finish(path, current, None))
                current = {"event": event, "params": params, "states": [], "times": [], COMMAND: [],
                           APPLIED: [], REWARD: [], "dim": n_positions + n_velocities}
            elif event.get("event") == "end" and current is not None:
                begun = current["event"]
                if (event["episode"], event["key"]) != (begun["episode"], begun["key"]):
                    raise RecordingError(f"{path}: end event on {_at(m)} is for episode {event['episode']} "
                                         f"(key {event['key']}) but episode {begun['episode']} (key "
                                         f"{begun['key']}) is running")
                episodes.append(_finish(path, current, event))
                current = None
        elif current is None or name == CLOCK:
            continue
        elif name == STATE:
            current["states"].append(joints_to_state(msg.position, msg.velocity))
            current["times"].append(m.log_time)
        else:
            if name == COMMAND and m.type_name == CHANNELS[COMMAND][0]:
                if len(msg.effort) != 1:
                    raise RecordingError(f"{path}: a command at {m.log_time} ns has {len(msg.effort)} efforts, not 1")
                current[name].append(msg.effort[0])
            else:
                current[name].append(msg.data)
    if current is not None:
        episodes.append(_finish(path, current, None))
    return Recording(path, metadata, episodes, policies, messages)


def _finish(path, raw, end):
    """An :class:`Episode` from the collected lists; checks the step counts agree."""
    start = raw["event"]
    n = len(raw[REWARD])
    states = np.array(raw["states"], dtype=np.float64).reshape(-1, raw["dim"])  # (0, dim) if none
    counts = {len(raw[COMMAND]), len(raw[APPLIED]), n}
    complete = end is not None
    if len(counts) != 1 or len(states) not in ((n + 1,) if complete else (n, n + 1)) or (
            complete and end.get("steps", n) != n):
        raise RecordingError(f"{path}: episode {start.get('episode')} is inconsistent ({len(states)} states, "
                             f"{len(raw[COMMAND])} commands, {len(raw[APPLIED])} applied, {n} rewards, end event "
                             f"{end})")
    rewards = np.array(raw[REWARD], dtype=np.float64)
    total = float(end["return"]) if complete and "return" in end else float(rewards.sum())
    return Episode(int(start["episode"]), int(start["key"]), raw["params"], states,
                   np.array(raw[COMMAND], dtype=np.float64), np.array(raw[APPLIED], dtype=np.float64), rewards,
                   np.array(raw["times"], dtype=np.int64), n, total, complete, dict(end or {}))
