"""Compile (or load from numba's cache) the kernels a run needs before it starts, saying so when it compiles.

numba compiles each ``@njit`` kernel on its first call and caches the machine
code on disk (``__pycache__`` beside the module, or ``NUMBA_CACHE_DIR``); a
later process loads it in a fraction of a second. On a fresh install the
first run would otherwise sit silent while it compiles. :func:`compile_kernels`
calls, on tiny inputs, every kernel the run will call (the same Python entry
points, so the same argument types and the same compiled signatures), and
logs one line when the first of them has to be compiled rather than loaded:
numba reports each compilation as a ``numba:compile`` event, raised only on
a cache miss, so the line comes exactly when compiling starts, and never
when everything loads. After it, the run compiles nothing
(``tests/test_warmup.py`` checks it with :func:`compilations`).

Which kernels a run calls depends on the benchmark, the maths, and the sizes
of its batches: a batch of at least
:data:`~mcsps_ros.core.problems.LANE_MIN_EPISODES` Gibbs episodes (or
:data:`~mcsps_ros.core.problems.ACRO_LANE_MIN_POLICIES` unrecorded acrobot
policies) runs in the lane kernel, a smaller one in the one-episode kernel;
recording is a kernel of its own in lanes. :func:`kernel_calls` lists the calls
for a run's settings, erring on the side of one kernel too many.
"""

import contextlib
import time

import numpy as np
from numba.core import event

from .problems import ACRO_LANE_MIN_POLICIES, LANE_MIN_EPISODES, make_problem

# What the one line says the compile takes, per benchmark's search (the optimizer, train): the cold
# CPU seconds that benchmarks/compile_time.py measures on a 2-core machine, rounded up (the compile runs
# on one core, so an otherwise idle machine takes about as many seconds of wall time).
COLD_SECONDS = {"pendulum": 25, "mountain_car": 15, "acrobot": 20}
NODE_COLD_SECONDS = 5  # a simulator's or a controller's scalar kernels
PLUGIN_COLD_SECONDS = 20  # a plug-in plant's kernels (the cart-pole example's: about 15 s of CPU)
ROLES = ("search", "simulator", "controller")
METHODS = ("swarm", "gradient")


def _episodes(n_policies, per_policy):
    return np.arange(n_policies * per_policy, dtype=np.int64).reshape(n_policies, per_policy)


def kernel_calls(problem, role="search", trajectories=1, retest_trajectories=500, record_episodes=0,
                 method="swarm", gradient_batch=None):
    """The calls that compile what a run of ``role`` on ``problem`` uses: a list of ``(name, function)``.

    ``search`` (the optimizer's batch evaluator, ``train``, an ``experiment``
    trial): rollouts of ``trajectories`` episodes per policy (M) and of
    ``retest_trajectories``, the swarm's moves (``method`` ``swarm``) or the
    policy gradient's scores (``gradient``, batches of ``gradient_batch``
    episodes), and a recording of ``record_episodes`` episodes (0: none).
    ``simulator``: the plant's step; ``controller``: the policy's command.
    Each function runs its kernel on tiny inputs and returns nothing.
    """
    if role not in ROLES:
        raise ValueError(f"unknown role {role!r}; choose one of {ROLES}")
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; choose one of {METHODS}")
    calls = []
    zeros = np.zeros((1, problem.n_parameters))
    if role == "simulator":
        plant = problem.plant
        calls.append(("plant step", lambda: plant.step(plant.initial_state(0, 0), 0.0, 0, 0, 0)))
        return calls
    if role == "controller":
        state = problem.plant.initial_state(0, 0)
        calls.append(("policy command", lambda: problem.command(zeros[0], state, 0, 0, 0)))
        return calls

    def rollout(n_policies, per_policy, record=False):
        params = np.zeros((n_policies, problem.n_parameters))
        return lambda: problem.rollout(params, _episodes(n_policies, per_policy), 0, record=record,
                                       cutoffs=np.full(n_policies, -np.inf))

    if problem.name == "acrobot":
        # Deterministic: one episode per policy, whatever M. The swarm asks for one or two policies at a time
        # (asynchronous updates) and for the whole swarm at its start; the re-test is one policy.
        calls.append(("acrobot episodes one by one", rollout(1, 1)))
        calls.append(("acrobot episodes in lanes", rollout(ACRO_LANE_MIN_POLICIES, 1)))
        # Recorded acrobot episodes run in the one-by-one kernel, whose recording flag is a run-time one.
    else:
        sizes = {trajectories, retest_trajectories}
        if method == "gradient":
            sizes.add(gradient_batch or 1)
        if method == "swarm" or retest_trajectories >= LANE_MIN_EPISODES:
            calls.append(("episodes in lanes", rollout(1, LANE_MIN_EPISODES)))
        if min(sizes) < LANE_MIN_EPISODES or 0 < record_episodes < LANE_MIN_EPISODES:
            calls.append(("episodes one by one", rollout(1, 1)))
        if record_episodes >= LANE_MIN_EPISODES or (method == "gradient" and gradient_batch >= LANE_MIN_EPISODES):
            calls.append(("recorded episodes in lanes", rollout(1, LANE_MIN_EPISODES, record=True)))
    if record_episodes:  # a recording checks how each episode ended with the plant's own step
        plant = problem.plant
        calls.append(("plant step", lambda: plant.step(np.zeros(len(plant.state_names)), 0.0, 0, 0, 0)))
    if method == "swarm":
        calls.append(("swarm moves", lambda: _swarm_moves(problem)))
    else:
        calls.append(("policy gradient", lambda: _gradient_step(problem, gradient_batch or 1, retest_trajectories)))
    return calls


def _swarm_moves(problem):
    # The swarm's own kernels (velocity update, best informant), on a swarm of 4 that scores every position 0.
    from .swarm import ParticleSwarm

    swarm = ParticleSwarm(problem.n_parameters, problem.bounds, seed=0, size=4)
    for _ in range(2):  # initialisation, then one sweep of moves
        swarm.run_iteration(lambda positions: np.zeros(len(positions)))


def _gradient_step(problem, batch, retest_trajectories):
    # One step: a recorded batch, its scores and weights, and the re-test.
    from .gradient import PolicyGradient

    PolicyGradient(problem, seed=0, batch=batch, retest_trajectories=retest_trajectories).run(1)


class _FirstCompile(event.Listener):
    """Calls ``announce`` once, when numba starts the first compilation (a cache miss) while installed."""

    def __init__(self, announce):
        self.announce = announce
        self.started = None  # time.monotonic() of the first compilation

    def on_start(self, ev):
        if self.started is None:
            self.started = time.monotonic()
            self.announce()

    def on_end(self, ev):
        pass


def compile_kernels(benchmark, maths="libm", role="search", trajectories=1, retest_trajectories=500,
                    record_episodes=0, method="swarm", gradient_batch=None, log=print):
    """Compile, or load from numba's cache, every kernel a run needs (see :func:`kernel_calls`).

    If one has to be compiled, ``log`` gets one line first, saying that the
    kernels are being compiled, that this happens once, and about how long
    it takes; when all load from the cache it gets nothing. Returns the
    seconds spent compiling and loading if something was compiled, else
    ``None``. ``benchmark`` and ``maths`` as in
    :func:`~mcsps_ros.core.problems.make_problem` (``ValueError`` if unknown).
    Run it inside :func:`mcsps_ros.stopping.prompt_exit`: a signal then stops
    the process at once, where the compile would not poll for a minute.
    """
    problem = make_problem(benchmark, maths=maths)
    calls = kernel_calls(problem, role=role, trajectories=trajectories, retest_trajectories=retest_trajectories,
                         record_episodes=record_episodes, method=method, gradient_batch=gradient_batch)
    seconds = COLD_SECONDS.get(benchmark, PLUGIN_COLD_SECONDS) if role == "search" else NODE_COLD_SECONDS

    def announce():
        log(f"compiling the {benchmark} kernels ({maths} maths): this happens once, later runs load them from "
            f"numba's cache; about {seconds} s on a 2-core machine")

    first = _FirstCompile(announce)
    started = time.monotonic()
    with event.install_listener("numba:compile", first), np.errstate(all="ignore"):
        for _, call in calls:
            call()
    return None if first.started is None else time.monotonic() - started


class Compilations:
    """What numba did while :func:`compilations` was open.

    ``compiled``: ``name(arg types)`` of each outermost kernel compiled (a cache miss). ``requests``: how
    many times a kernel was asked for a signature it did not hold yet, compiled or loaded from the cache:
    every such request takes numba's compiler lock (``numba:compiler_lock`` events), a call of a kernel
    already holding the signature does not.
    """

    def __init__(self):
        self.compiled = []
        self.requests = 0


class _Listener(event.Listener):
    def __init__(self, on_outer):
        self.on_outer = on_outer
        self.depth = 0

    def on_start(self, ev):
        if self.depth == 0:
            self.on_outer(ev)
        self.depth += 1

    def on_end(self, ev):
        self.depth -= 1


@contextlib.contextmanager
def compilations():
    """A :class:`Compilations` that records, while inside, what numba compiles or loads."""
    seen = Compilations()

    def compiled(ev):
        dispatcher = ev.data["dispatcher"]
        name = getattr(dispatcher, "py_func", dispatcher).__qualname__
        seen.compiled.append(f"{name}({', '.join(str(a) for a in ev.data['args'])})")

    def requested(ev):
        seen.requests += 1

    with event.install_listener("numba:compile", _Listener(compiled)), \
            event.install_listener("numba:compiler_lock", _Listener(requested)):
        yield seen
