"""Test-run isolation and hygiene.

Isolation (set before any test imports rclpy or starts a node process, so every process a test starts
inherits them): a ROS domain of this pytest process's own, locked for its whole life (``domain_lock``:
no concurrent run, and no other xdist worker, can get the same one), localhost-only discovery, and ROS
logs in a temporary folder of its own. ``MCSPS_TEST_DOMAIN_ID`` asks for a given id (locked too; with
xdist, where every worker needs an id of its own, it is ignored).

Clean-up: every process a test starts carries this run's token in its environment (``reaper``); a
process started at the run's start waits for it to end, however it ends (SIGKILL included), and then
kills each of them. ``ros_helpers`` also makes the nodes it starts die with their parent.

Markers (setup.cfg): ``ros`` is set on every test that starts ROS node processes, rclpy contexts or
servers: by its module's ``pytestmark``, or here, for a test that uses the ``ros`` fixture or reaches a
``ros_helpers`` process starter. A test without it that starts a node process, an rclpy context or a
listening socket fails, naming what it started. ``pytest -m "not ros"`` runs the unit tests.

Random draws: every test seeds its own generators; Python's and numpy's global generators are seeded
per test as well (from the test's id, or ``MCSPS_TEST_SEED``), and a failing test's report shows the
seed. Hypothesis runs derandomized, without an example database.

With xdist, the controller compiles the numba kernels once before the workers start
(``warm_kernels``): a fresh clone's workers would otherwise all compile them at once.
"""

import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import types
import uuid
import zlib

import pytest

import domain_lock
import reaper

TESTS_DIR = os.path.dirname(os.path.abspath(__file__))
XDIST_WORKER = os.environ.get("PYTEST_XDIST_WORKER")   # "gw0", "gw1", ... in an xdist worker

try:
    _wanted = None if XDIST_WORKER else os.environ.get("MCSPS_TEST_DOMAIN_ID")
    # The descriptor stays open (the lock held) until this process exits.
    DOMAIN_ID, _DOMAIN_LOCK_FD = domain_lock.acquire(wanted=None if _wanted is None else int(_wanted))
except (domain_lock.NoFreeDomain, ValueError) as exc:
    raise pytest.UsageError(f"tests/conftest.py: {exc}") from None
os.environ["ROS_DOMAIN_ID"] = str(DOMAIN_ID)
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"

# ROS logs: a folder of this process's own (an xdist worker inherits its controller's variables, so the
# controller's folder must not be taken for a user's choice).
_LOG_DIR_OWNER = "MCSPS_TEST_ROS_LOG_DIR"   # set when the folder in ROS_LOG_DIR is a test run's own
if "ROS_LOG_DIR" not in os.environ or os.environ.get(_LOG_DIR_OWNER) == os.environ["ROS_LOG_DIR"]:
    _OWN_LOG_DIR = tempfile.mkdtemp(prefix=f"mcsps_ros_log_{XDIST_WORKER or 'main'}_")
    os.environ["ROS_LOG_DIR"] = os.environ[_LOG_DIR_OWNER] = _OWN_LOG_DIR
else:
    _OWN_LOG_DIR = None

# This run's token, inherited by everything it starts; the reaper process kills them all when it ends.
RUN_TOKEN = f"{os.getpid()}-{uuid.uuid4().hex[:12]}"
os.environ[reaper.RUN_TOKENS] = ":".join(filter(None, [os.environ.get(reaper.RUN_TOKENS), RUN_TOKEN]))
_reaper_env = {k: v for k, v in os.environ.items() if k != reaper.RUN_TOKENS}
_REAPER = subprocess.Popen([sys.executable, os.path.join(TESTS_DIR, "reaper.py"), RUN_TOKEN, str(os.getpid())],
                           env=_reaper_env, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                           stderr=subprocess.DEVNULL, start_new_session=True)

# Started as a background job of a non-interactive shell, pytest has SIGINT ignored and every child
# would inherit that (a new session does not undo it). The tests stop children with SIGINT, as a
# terminal's Ctrl-C would: a handler of our own is reset to the default in each child at exec.
if signal.getsignal(signal.SIGINT) == signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)


def _descendants(root):
    """Pids of every living descendant of ``root`` (from /proc; empty where there is none)."""
    children = {}
    for entry in os.listdir("/proc") if os.path.isdir("/proc") else ():
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat") as f:
                    ppid = int(f.read().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue  # gone meanwhile
            children.setdefault(ppid, []).append(int(entry))
    found, todo = [], [root]
    while todo:
        for pid in children.get(todo.pop(), ()):
            found.append(pid)
            todo.append(pid)
    return found


def _kill_descendants():
    # Nodes run in sessions of their own, so a signal to pytest does not reach them: a killed run would
    # leave them publishing on its domain (and /clock) for whichever run takes that domain id next. The
    # reaper stays: it makes a last sweep once this process has gone.
    reaper.kill_run(RUN_TOKEN)
    for pid in _descendants(os.getpid()):
        if pid != _REAPER.pid:
            try:
                os.kill(pid, signal.SIGKILL)
            except OSError:
                pass


def _terminated(signum, frame):
    _kill_descendants()
    signal.signal(signum, signal.SIG_DFL)
    os.kill(os.getpid(), signum)


for _sig in (signal.SIGTERM, signal.SIGHUP):
    signal.signal(_sig, _terminated)


# --- hypothesis: derandomized (the same examples every run), no example database on disk ---------------

try:
    from hypothesis import settings as _hypothesis_settings
except ImportError:  # the test extra brings it; a module that needs it says so when it imports it
    pass
else:
    _hypothesis_settings.register_profile("mcsps", derandomize=True, database=None, deadline=None,
                                          print_blob=True)
    _hypothesis_settings.load_profile("mcsps")


# --- test ids: the same in every process (xdist workers must collect identical ids) ---------------------

def pytest_make_parametrize_id(config, val, argname):
    """A bytes parameter is named by its length, not its content: rclpy's serializer leaves CDR padding
    bytes uninitialised, so a serialized message's bytes (and an id made of them) differ between processes."""
    if isinstance(val, (bytes, bytearray)):
        return f"{len(val)}B"
    return None


# --- markers: `ros` on every test that starts ROS processes, rclpy contexts or servers ------------------

# Names whose use makes a test a ROS test: ros_helpers' process starters, its rclpy context and probe.
ROS_STARTERS = frozenset({"start_node", "run_node_cmd", "node_command", "RosEnv", "Probe"})
# Executables and modules that run a ROS node (or a server): a test that starts one needs the marker.
ROS_EXECUTABLES = frozenset({"optimizer", "simulator", "controller", "monitor", "fleet", "bridge", "replay",
                             "ros2", "dask", "dask-scheduler", "dask-worker"})
ROS_MODULE_PREFIXES = ("mcsps_ros.nodes", "mcsps_ros.recording.replay", "distributed")


def _code_names(code):
    names = set(code.co_names)
    for const in code.co_consts:
        if isinstance(const, types.CodeType):
            names |= _code_names(const)
    return names


def _reaches_ros_starter(func, seen):
    """Whether ``func`` names a :data:`ROS_STARTERS` name, itself or through the functions and classes of
    its own module it names (followed transitively)."""
    func = getattr(func, "__func__", func)
    code = getattr(func, "__code__", None)
    if code is None or func in seen:
        return False
    seen.add(func)
    names = _code_names(code)
    if names & ROS_STARTERS:
        return True
    module_globals = getattr(func, "__globals__", {})
    for name in names:
        obj = module_globals.get(name)
        if getattr(obj, "__module__", None) != module_globals.get("__name__"):
            continue
        if isinstance(obj, types.FunctionType) and _reaches_ros_starter(obj, seen):
            return True
        if isinstance(obj, type) and obj not in seen:
            seen.add(obj)
            if any(_reaches_ros_starter(member, seen) for member in vars(obj).values()
                   if isinstance(member, (types.FunctionType, staticmethod, classmethod))):
                return True
    return False


def _needs_ros_marker(item):
    if not isinstance(item, pytest.Function):
        return False
    if "ros" in item.fixturenames:
        return True
    seen = set()
    if _reaches_ros_starter(getattr(item, "function", None), seen):
        return True
    fixture_defs = getattr(getattr(item, "_fixtureinfo", None), "name2fixturedefs", {})
    # Fixtures of the test's module too (conftest's own `ros` is caught by its name above).
    return any(_reaches_ros_starter(fixture_def.func, seen) for defs in fixture_defs.values()
               for fixture_def in defs if fixture_def.func.__module__ == getattr(item.module, "__name__", None))


def pytest_collection_modifyitems(config, items):
    for item in items:
        if item.get_closest_marker("ros") is None and _needs_ros_marker(item):
            item.add_marker(pytest.mark.ros)


def _argv(args):
    return [args] if isinstance(args, (str, bytes, os.PathLike)) else list(args)


def _runs_a_ros_executable(args, shell):
    """Whether a command runs a ROS node or server: an executable of :data:`ROS_EXECUTABLES`, or Python with
    ``-m`` one of :data:`ROS_MODULE_PREFIXES` or a script named like such an executable (``-c`` code is not
    looked into: a script that starts a node does so through one of these)."""
    argv = [os.fsdecode(a) for a in _argv(args)]
    if shell and argv:
        argv = argv[0].split() + argv[1:]
    if not argv:
        return False
    if os.path.basename(argv[0]) in ROS_EXECUTABLES:
        return True
    if not os.path.basename(argv[0]).startswith("python"):
        return False
    for i, arg in enumerate(argv[1:], 1):
        if arg == "-c":
            return False
        if arg == "-m":
            return i + 1 < len(argv) and argv[i + 1].startswith(ROS_MODULE_PREFIXES)
        if not arg.startswith("-"):   # the script
            return os.path.splitext(os.path.basename(arg))[0] in ROS_EXECUTABLES
    return False


class _Guard:
    """Records what an unmarked test starts that only a `ros` test may: node processes, rclpy contexts,
    listening sockets."""

    def __init__(self):
        self.item = None          # the running test when it has no `ros` marker, else None
        self.started = []
        self.patched_rclpy = False

    def note(self, what):
        if self.item is not None:
            self.started.append(what)

    def install(self):
        guard = self
        original_init = subprocess.Popen.__init__

        def popen_init(popen, args, *rest, **kwargs):
            if guard.item is not None and _runs_a_ros_executable(args, kwargs.get("shell", False)):
                guard.note(f"a process {' '.join(map(os.fsdecode, _argv(args)))[:200]!r}")
            original_init(popen, args, *rest, **kwargs)

        subprocess.Popen.__init__ = popen_init
        original_listen = socket.socket.listen

        def listen(sock, *args):
            guard.note(f"a listening socket {sock!r}")
            return original_listen(sock, *args)

        socket.socket.listen = listen

    def install_rclpy(self):
        """Once rclpy is imported: a context initialised by an unmarked test is noted."""
        if self.patched_rclpy or "rclpy.context" not in sys.modules:
            return
        self.patched_rclpy = True
        context_class = sys.modules["rclpy.context"].Context
        original = context_class.init
        guard = self

        def init(context, *args, **kwargs):
            guard.note("an rclpy context (rclpy.init)")
            return original(context, *args, **kwargs)

        context_class.init = init


_GUARD = _Guard()
_GUARD.install()


@pytest.fixture(autouse=True)
def _ros_marker_is_honest(request):
    """Fails an unmarked test that started what only a `ros` test may start (the marker would be a lie)."""
    _GUARD.install_rclpy()
    _GUARD.item = None if request.node.get_closest_marker("ros") else request.node
    _GUARD.started = []
    try:
        yield
    finally:
        _GUARD.install_rclpy()
        started, _GUARD.item, _GUARD.started = _GUARD.started, None, []
        if started:
            pytest.fail(f"{request.node.nodeid} started {'; '.join(started)} without the `ros` marker: add "
                        f"`pytestmark = pytest.mark.ros` to its module (or @pytest.mark.ros to it)", pytrace=False)


# --- seeds: Python's and numpy's global generators seeded per test, the seed shown on failure -----------

SEED_VARIABLE = "MCSPS_TEST_SEED"
_SEED_KEY = pytest.StashKey[int]()


def test_seed(nodeid):
    """The seed for test ``nodeid``'s random draws: ``MCSPS_TEST_SEED`` if set, else from the id (so each
    test has its own, the same every run). A test that draws from it gets it shown on failure."""
    given = os.environ.get(SEED_VARIABLE)
    return int(given) if given else zlib.crc32(nodeid.encode())


test_seed.__test__ = False  # a helper that test modules import, not a test


@pytest.fixture(autouse=True)
def _seeded_global_generators(request):
    import random

    import numpy as np

    seed = test_seed(request.node.nodeid)
    request.node.stash[_SEED_KEY] = seed
    random.seed(seed)
    np.random.seed(seed % 2 ** 32)
    yield


@pytest.hookimpl(wrapper=True)
def pytest_runtest_makereport(item, call):
    report = yield
    if report.failed and _SEED_KEY in item.stash:
        report.sections.append(("random seed", f"global generators seeded with {item.stash[_SEED_KEY]} "
                                               f"(rerun with {SEED_VARIABLE}={item.stash[_SEED_KEY]}); every "
                                               f"other draw comes from a seed in the test itself"))
    return report


def pytest_report_header(config):
    where = f"xdist worker {XDIST_WORKER}" if XDIST_WORKER else "this process"
    return [f"mcsps_ros: ROS_DOMAIN_ID {DOMAIN_ID} ({where}), ROS_LOG_DIR {os.environ['ROS_LOG_DIR']}, "
            f"global generators seeded per test ({SEED_VARIABLE} overrides), hypothesis derandomized"]


# --- xdist: how many workers, and the numba kernels compiled once before they start ---------------------

# Workers for the whole suite on the 2-core machine: the ROS tests mostly wait on events (discovery,
# messages, node exits), so more workers than cores keep both busy.
SUITE_WORKERS = 4


def pytest_xdist_auto_num_workers(config):
    """``-n auto`` (setup.cfg): :data:`SUITE_WORKERS` for the suite, one per test file for a few files, none
    (the tests run in this process) for one file; ``PYTEST_XDIST_AUTO_NUM_WORKERS`` overrides."""
    given = os.environ.get("PYTEST_XDIST_AUTO_NUM_WORKERS")
    if given:
        return int(given)
    files = set()
    for arg in config.args:
        path = os.path.abspath(arg.split("::")[0])
        if os.path.isdir(path):
            files |= {os.path.join(folder, name) for folder, _, names in os.walk(path)
                      for name in names if name.startswith("test_") and name.endswith(".py")}
        else:
            files.add(path)
    return 0 if len(files) <= 1 else min(len(files), SUITE_WORKERS)


def pytest_configure(config):
    if (XDIST_WORKER or not getattr(config.option, "numprocesses", None) or config.option.collectonly
            or os.environ.get("MCSPS_TEST_WARM") == "0"):   # 0: the workers compile what they need
        return
    import warm_kernels

    started = time.monotonic()
    failed = warm_kernels.warm_in_parallel()
    took = time.monotonic() - started
    if failed:  # the workers compile what is missing themselves; the tests say what is wrong
        print(f"tests/conftest.py: warming the numba kernels failed ({failed}); the workers compile them",
              file=sys.stderr)
    elif took > 20.0:
        print(f"tests/conftest.py: compiled the numba kernels in {took:.0f} s (once per checkout)", file=sys.stderr)


def pytest_unconfigure(config):
    """Whatever a test left running (it should not) ends with the run."""
    _kill_descendants()
    if _OWN_LOG_DIR is not None:
        shutil.rmtree(_OWN_LOG_DIR, ignore_errors=True)


@pytest.fixture(scope="session")
def ros():
    """rclpy for the whole run (a :class:`ros_helpers.RosEnv`): one context, so one DDS participant in this process.

    Fast DDS can deadlock when two participants of one process discover each other (its intraprocess
    path takes their locks in opposite orders: eProsima/Fast-DDS#1016, #6193); seen here as a test run
    hung inside ``Node()``. Per-module contexts left such participants alive side by side.
    """
    import rclpy
    from ros_helpers import RosEnv

    env = RosEnv()
    try:
        yield env
    finally:
        rclpy.try_shutdown(context=env.context)


@pytest.fixture(scope="session")
def pumping_policy():
    """Mountain-car parameters that push the way the car moves: the goal in 80-170 steps.

    (The features of the low / high velocity centre favour the actions -1 / +1.)
    """
    import numpy as np

    q = np.zeros(30)
    for i0 in range(3):
        q[1 + 3 * i0] = 50.0
        q[21 + 3 * i0 + 2] = 50.0
    return q


@pytest.fixture(scope="session")
def balancing_policy():
    """Pendulum parameters that balance for thousands of steps, from a short seeded search."""
    from mcsps_ros.core.problems import make_problem
    from mcsps_ros.core.search import MonteCarloSwarmPolicySearch

    search = MonteCarloSwarmPolicySearch(make_problem("pendulum"), seed=0, retest_trajectories=100)
    search.run(200, callback=lambda record: record.best_metric < 2990)
    position, _ = search.best()
    return position
