"""Benchmarks as optimisation problems: plant + policy + fitness + metric.

``make_problem(name, **options)`` builds one of ``"pendulum"``,
``"mountain_car"`` and ``"acrobot"``. A :class:`Problem` runs batches of
episodes through the compiled kernels (:meth:`Problem.rollout`), turns them
into the Monte-Carlo fitness of equation (4) (:meth:`Problem.fitness`) and
into the paper's reported metric (:meth:`Problem.metric`), and can replay
one episode step by step in plain Python (:meth:`Problem.reference_episode`),
which is how the tests check the kernels.
"""

import functools
import sys
import threading
from dataclasses import dataclass
from typing import Optional

import numba
import numpy as np

from . import plants, policies
from .rng import PURPOSE_ACTION, PURPOSE_NOISE, uniform01
from .rollout import ACRO_LANES, LANE_BLOCK, LANES, MOUNTAIN_CAR_ID, PENDULUM_ID, acrobot_batch, gibbs_batch
from .rollout import gibbs_lanes_batch
from .rollout import acrobot_rollout_lanes

PENDULUM_FITNESS_MODES = ("per_step", "sum")
# "libm": exp/sin/cos from the C library (the results of every release so far, bit for bit);
# "vector": mcsps_ros.core.vmath's branch-free versions, which let the lane kernels run in SIMD
# (all three plants). Within one mode an episode has the same bits on every path.
MATHS = ("libm", "vector")
# Batches of at least this many episodes (3 x 3 RBF grid, recorded or not) run in the lane kernel;
# smaller ones in the one-episode-at-a-time kernel. Both give the same bits. One block of lanes: below it
# the padded lanes cost more than they gain (benchmarks/rollout.py, docs/kernels.md).
LANE_MIN_EPISODES = LANE_BLOCK
# Acrobot batches of at least this many unrecorded policies run in its lane kernel, whose blocks of
# ACRO_LANES pad the rest with zero policies: from 6 policies the lanes beat one policy at a time, at 4
# they lose (docs/kernels.md, "Small batches and lanes that end early", has the figures).
ACRO_LANE_MIN_POLICIES = 6
# Recorded Gibbs batches whose per-step arrays take at most this many bytes record into memory reused from
# call to call (RecordingPool), in at most this many slabs per problem; larger ones get fresh arrays.
RECORDING_POOL_MAX_BYTES = 256 * 2**20
RECORDING_POOL_SLABS = 2


@dataclass
class Rollouts:
    """Result of a batch: arrays of shape (P, M) and, if recorded, per-step arrays.

    ``states[p, m, t]`` for t = 0..steps[p, m] (start first; rows past the
    end are zero); ``commands[p, m, t]`` (the policy's action or torque),
    ``applied[p, m, t]`` (force in N with noise, thrust, or torque in N m)
    and ``rewards[p, m, t]`` for t < steps[p, m]. The per-step arrays of the
    pendulum and the mountain car are read-only (:class:`RecordingPool`:
    their memory is reused once nothing refers to them); copy one to change it.
    """

    totals: np.ndarray
    steps: np.ndarray
    states: Optional[np.ndarray] = None
    commands: Optional[np.ndarray] = None
    applied: Optional[np.ndarray] = None
    rewards: Optional[np.ndarray] = None


class Problem:
    """Base class; see :func:`make_problem`."""

    name = ""
    metric_name = ""
    # Final selection (:meth:`MonteCarloSwarmPolicySearch.final_selection`): personal bests whose stored
    # estimate is within this many fitness units of the best's are "close to" it. Subclasses set it.
    selection_tolerance = 0.0
    # The largest fitness (equation 4) a trajectory can score, if there is one: a selection candidate
    # whose mean reaches it is among the best for sure, which spares the race episodes. None: unknown.
    max_fitness = None

    def __init__(self, plant, policy):
        self.plant = plant
        self.policy = policy
        self.max_steps = plant.max_steps
        self.noisy = plant.noisy
        self.n_parameters = policy.n_parameters
        self.bounds = policy.bounds

    def check_parameters(self, params):
        """``params`` as a (P, D) float64 array; ``ValueError`` on a wrong length or non-finite entry."""
        try:
            p = np.asarray(params, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{self.name} policy parameters are not numbers: {exc}") from None
        vector = p.ndim == 1
        if vector:
            p = p[None, :]
        if p.ndim != 2:
            raise ValueError(f"{self.name}: parameters must be a vector or a (P, D) array, got shape {p.shape}")
        if p.shape[1] != self.n_parameters or not np.all(np.isfinite(p)):
            # Name the first offending row with the policy's own message (a single vector has no rows).
            bad = 0 if p.shape[1] != self.n_parameters else int(np.flatnonzero(~np.isfinite(p).all(axis=1))[0])
            policies.check_parameters(p[bad], self.n_parameters,
                                      f"{self.name} policy" if vector else f"{self.name} policy (row {bad})")
        return np.ascontiguousarray(p)

    # Whether rollout() can stop an episode early on its row's cutoff (see rollout()).
    uses_cutoffs = False

    def rollout(self, params, episodes, key, record=False, starts=None, cutoffs=None):
        """Run episode ``episodes[p, m]`` with policy ``params[p]`` under rollout ``key``.

        ``key`` is one rollout key for every row, or an array of shape (P,)
        with the key of each row (one call for the requests of several runs,
        :mod:`mcsps_ros.core.lockstep`); an episode's trajectory depends on its
        row's key and index only, so both forms give the same bits.

        ``cutoffs``: optional (P,) fitness values; a row whose fitness cannot
        exceed its cutoff may stop early and then reports a fitness at most
        its cutoff (and the steps it ran), while a row that ends above its
        cutoff is exact. Problems with ``uses_cutoffs`` False (the noisy
        ones: no early bound on their fitness) run every row whole.
        """
        raise NotImplementedError

    @staticmethod
    def check_cutoffs(cutoffs, n_policies):
        """``cutoffs`` as a (P,) float64 array (``-inf`` for none); ``ValueError`` on a wrong shape or NaN."""
        if cutoffs is None:
            return np.full(n_policies, -np.inf)
        c = np.asarray(cutoffs, dtype=np.float64)
        if c.shape != (n_policies,):
            raise ValueError(f"cutoffs must have shape ({n_policies},), got {c.shape}")
        if np.isnan(c).any():
            raise ValueError("cutoffs must not be NaN")
        return np.ascontiguousarray(c)

    @staticmethod
    def _keys(key, n_policies):
        """``key`` as a (P,) uint64 array: a scalar repeated, or an array of one key per row checked."""
        k = np.asarray(key)
        if k.ndim == 0:
            return np.full(n_policies, k, dtype=np.uint64)
        if k.shape != (n_policies,):
            raise ValueError(f"keys must be a scalar or have shape ({n_policies},), got {k.shape}")
        if k.dtype.kind not in "iu" or (k.dtype.kind == "i" and np.any(k < 0)):
            raise ValueError("rollout keys must be non-negative integers")
        return np.ascontiguousarray(k, dtype=np.uint64)

    def command(self, params, state, key, episode, step):
        """The policy's command in ``state`` at ``step`` of ``episode``, as the kernels choose it."""
        raise NotImplementedError

    def trajectory_fitness(self, rollouts):
        """Per-trajectory fitness, shape (P, M)."""
        return rollouts.totals

    def fitness(self, rollouts):
        """Equation (4): the mean over the M trajectories of each policy, shape (P,)."""
        return _row_means(self.trajectory_fitness(rollouts))

    def trajectory_metric(self, rollouts):
        """The paper's reported quantity per trajectory, shape (P, M)."""
        return rollouts.steps.astype(np.float64)

    def metric(self, rollouts):
        """Mean reported metric per policy, shape (P,)."""
        return _row_means(self.trajectory_metric(rollouts))

    def _buffers(self, n_episodes, record):
        dim = len(self.plant.state_names)
        rows = n_episodes if record else 1
        steps = self.max_steps if record else 1
        return np.zeros((rows, steps + 1, dim)), np.zeros((rows, steps)), np.zeros((rows, steps)), np.zeros((rows, steps))

    @staticmethod
    def _episodes(episodes, n_policies):
        e = np.asarray(episodes)
        if e.ndim == 1:
            e = e[None, :]
        if e.ndim != 2 or e.shape[0] != n_policies or e.shape[1] < 1:
            raise ValueError(f"episodes must have shape ({n_policies}, M >= 1), got {e.shape}")
        if np.any(e < 0):
            raise ValueError("episode indices must be non-negative")
        return np.ascontiguousarray(e, dtype=np.int64)


class RecordingPool:
    """Memory for the per-step arrays of recorded rollouts, reused from call to call, never while in use.

    Why: a recorded batch's arrays hold episodes x max_steps floats each (a lockstep round of five
    pendulum gradient trials: 50 episodes, 6 MB in all). Fresh each call, every page of them is a page
    fault while the kernel records; in the reduced reproduction's gradient run that was about a third of
    the recorded rollouts' time (docs/performance.md, "The reproduction's cost").

    A slab is one float64 array that holds the four arrays of up to ``capacity`` episodes, each row at a
    fixed place. :meth:`take` hands out views of a slab only when nothing else refers to it: every array
    a caller got from it, and every view of one, holds a reference to the slab (numpy's ``base``), so the
    rollouts a caller still holds are never overwritten. The views are read-only, so no caller can leave
    anything in the slab but what the kernels wrote. :meth:`settle` restores the zeros past each
    episode's end (the contract of :class:`Rollouts`): only the entries a row's previous episode wrote
    beyond the new one's end. The arrays' values are those of fresh zeroed ones, bit for bit (tested).
    """

    def __init__(self, dim, max_steps, slabs=RECORDING_POOL_SLABS, max_bytes=RECORDING_POOL_MAX_BYTES):
        self.dim, self.max_steps = int(dim), int(max_steps)
        self.slabs, self.max_bytes = int(slabs), int(max_bytes)
        self._slabs = []
        self._lock = threading.Lock()  # two threads must not take the same free slab

    def __reduce__(self):  # a copy (pickle) starts empty: the slabs are scratch memory
        return (type(self), (self.dim, self.max_steps, self.slabs, self.max_bytes))

    def _sizes(self, capacity):
        return capacity * (self.max_steps + 1) * self.dim, capacity * self.max_steps

    def take(self, n_episodes):
        """``(slab, (states, commands, applied, rewards))`` for ``n_episodes``, or ``None`` if too large for the pool.

        The four arrays are writable views for the kernel; after the call, :meth:`settle` them.
        """
        n = int(n_episodes)
        state_size, step_size = self._sizes(n)
        if 8 * (state_size + 3 * step_size) > self.max_bytes:
            return None
        with self._lock:
            slab = next((s for s in self._slabs if s.capacity >= n and s.free()), None)
            if slab is None:
                if len(self._slabs) >= self.slabs:
                    # The smallest slab nobody uses goes, else the oldest (freed when its last user lets go).
                    free = [s for s in self._slabs if s.free()]
                    self._slabs.remove(min(free, key=lambda s: s.capacity) if free else self._slabs[0])
                slab = _Slab(state_size + 3 * step_size, n)
                self._slabs.append(slab)
            views = self._views(slab, n)  # from here on the slab is in use
        return slab, views

    def _views(self, slab, n):
        state_size, step_size = self._sizes(slab.capacity)
        memory = slab.memory
        states = memory[:state_size].reshape(slab.capacity, self.max_steps + 1, self.dim)[:n]
        per_step = [memory[state_size + k * step_size:state_size + (k + 1) * step_size].reshape(
            slab.capacity, self.max_steps)[:n] for k in range(3)]
        return (states, *per_step)

    def settle(self, slab, views, steps):
        """After the kernel filled ``views`` with episodes of ``steps`` (one per row): the zeros past their
        ends back, and the views made read-only. ``steps=None`` (the kernel failed): the rows' next use
        zeroes everything past its episodes' ends."""
        extent = slab.extent[:views[0].shape[0]]
        if steps is None:
            extent[:] = self.max_steps
            return
        steps = np.asarray(steps, dtype=np.int64).reshape(-1)
        states, commands, applied, rewards = views
        dirty = np.flatnonzero(extent > steps)
        for r, new, old in zip(dirty.tolist(), steps[dirty].tolist(), extent[dirty].tolist()):
            states[r, new + 1:old + 1] = 0.0
            commands[r, new:old] = 0.0
            applied[r, new:old] = 0.0
            rewards[r, new:old] = 0.0
        extent[:] = steps
        for a in views:
            a.flags.writeable = False


class _Slab:
    """One :class:`RecordingPool` slab: ``memory`` (float64), rows for ``capacity`` episodes, and ``extent[r]``,
    the steps row r's latest episode wrote."""

    __slots__ = ("memory", "capacity", "extent", "_unused")

    def __init__(self, size, capacity):
        self.memory = np.zeros(size)
        self.capacity = capacity
        self.extent = np.zeros(capacity, dtype=np.int64)
        self._unused = self._references()

    def _references(self):
        # Always called the same way, so the count of a slab no view refers to is the same every time.
        return sys.getrefcount(self.memory)

    def free(self):
        """Whether nothing but this slab refers to its memory (every view of it holds a reference)."""
        return self._references() == self._unused


def _row_means(a):
    # a.mean(axis=1) as numpy computes it (the row sums divided by the count), without np.mean's
    # per-call overhead, paid once per particle of an asynchronous sweep.
    return a.sum(axis=1) / a.shape[1]


def _check_maths(maths):
    if maths not in MATHS:
        raise ValueError(f"unknown maths {maths!r}; choose one of {MATHS}")
    return maths


class _GibbsProblem(Problem):
    plant_id = -1
    maths = "libm"
    # Whether recorded batches record into a RecordingPool of this problem (the same values as fresh
    # arrays, read-only); False: fresh writable arrays every call, the route before the pool.
    reuse_recording_buffers = True

    @property
    def vector(self):
        return self.maths == "vector"

    def _recording_pool(self):
        pool = self.__dict__.get("_pool")
        if pool is None:
            pool = self._pool = RecordingPool(len(self.plant.state_names), self.max_steps)
        return pool

    def rollout(self, params, episodes, key, record=False, starts=None, cutoffs=None):
        params = self.check_parameters(params)
        episodes = self._episodes(episodes, params.shape[0])
        keys = self._keys(key, params.shape[0])
        self.check_cutoffs(cutoffs, params.shape[0])  # checked, then not used: every episode runs whole
        n = episodes.size
        if starts is None:
            starts = np.zeros((0, 2))
        else:
            starts = np.ascontiguousarray(starts, dtype=np.float64)
            if starts.shape != (n, 2) or not np.all(np.isfinite(starts)):
                raise ValueError(f"starts must be a finite ({n}, 2) array, got shape {starts.shape}")
        totals = np.zeros(episodes.shape)
        steps = np.zeros(episodes.shape, dtype=np.int64)
        taken = self._recording_pool().take(n) if record and self.reuse_recording_buffers else None
        states, commands, applied, rewards = self._buffers(n, record) if taken is None else taken[1]
        try:
            self._run(params, episodes, starts, keys, record, totals, steps, states, commands, applied, rewards)
        except BaseException:
            if taken is not None:
                self._pool.settle(*taken, None)
            raise
        if taken is not None:
            self._pool.settle(*taken, steps)
        return _result(totals, steps, record, states, commands, applied, rewards)

    def _run(self, params, episodes, starts, keys, record, totals, steps, states, commands, applied, rewards):
        # The kernel of the batch's size: lanes from LANE_MIN_EPISODES episodes on (same bits either way).
        n = episodes.size
        pol = self.policy
        if n >= LANE_MIN_EPISODES and pol.centres[0].size == 3 and pol.centres[1].size == 3:
            chunks = max(1, min(numba.get_num_threads(), n // LANE_MIN_EPISODES))
            gibbs_lanes_batch(self.plant_id, params, episodes, starts, pol.centres[0], pol.centres[1],
                              pol.inv_two_sigma_sq, pol.state_low, pol.state_span, keys, self.max_steps,
                              LANES, chunks, totals, steps, self.vector, record, states, commands, applied,
                              rewards)
        else:
            gibbs_batch(self.plant_id, params, episodes, starts, pol.centres[0], pol.centres[1],
                        pol.inv_two_sigma_sq, pol.state_low, pol.state_span, keys, self.max_steps, record,
                        totals, steps, states, commands, applied, rewards, self.vector)

    def command(self, params, state, key, episode, step):
        """The action in {-1, 0, 1}; its toss is ``uniform01(key, episode, step, PURPOSE_ACTION)``."""
        return float(self.policy.action(params, state, uniform01(key, episode, step, PURPOSE_ACTION)))

    def reference_episode(self, params, key, episode, start=None):
        """Plain-Python replay of one episode with the ``.py_func`` of every compiled piece.

        Returns ``(states (T+1, 2), commands (T,), applied (T,), rewards (T,))``.
        """
        params = self.check_parameters(params)[0]
        pol = self.policy
        init = (plants.pendulum_initial_state if self.plant_id == PENDULUM_ID
                else plants.mountain_car_initial_state)
        with np.errstate(over="ignore"):
            s = init.py_func(key, episode) if start is None else tuple(start)
            states, commands, applied, rewards = [s], [], [], []
            scratch = np.empty(pol.n_features + pol.centres[1].size)
            for t in range(self.max_steps):
                u = uniform01.py_func(key, episode, t, PURPOSE_ACTION)
                a = _py_gibbs_action(params, s[0], s[1], pol, u, scratch, self.vector)
                if self.plant_id == PENDULUM_ID:
                    f = plants.pendulum_force.py_func(a, uniform01.py_func(key, episode, t, PURPOSE_NOISE))
                    *s, r, done = plants.pendulum_step.py_func(s[0], s[1], f, self.vector)
                else:
                    f = plants.CAR_THRUST * a
                    *s, r, done = plants.mountain_car_step.py_func(s[0], s[1], a, self.vector)
                states.append(tuple(s))
                commands.append(a)
                applied.append(f)
                rewards.append(r)
                if done:
                    break
        return np.array(states), np.array(commands, dtype=np.float64), np.array(applied), np.array(rewards)


class PendulumProblem(_GibbsProblem):
    """Inverted pendulum with the Gibbs RBF policy on the raw state (30 parameters).

    ``fitness="per_step"`` (default, the authors' code): a trajectory scores
    (sum of rewards) / (steps), -1/T for a fall at step T, 0 for surviving
    3000 steps. ``fitness="sum"``: the paper's equation (4), -1 or 0.
    Metric: balancing steps.
    """

    name = "pendulum"
    metric_name = "balancing_steps"
    plant_id = PENDULUM_ID
    # per_step: a single trajectory that falls at step T >= 1000 scores -1/T >= -1e-3, "close to" the
    # perfect 0; sum: -1 or 0, so only ties (set in __init__).
    selection_tolerance = 1e-3
    max_fitness = 0.0  # a balanced episode, in either fitness mode; a fall scores below it

    def __init__(self, fitness="per_step", centres=None, sigma=1.0, bounds=(-100.0, 100.0), maths="libm"):
        if fitness not in PENDULUM_FITNESS_MODES:
            raise ValueError(f"unknown pendulum fitness {fitness!r}; choose one of {PENDULUM_FITNESS_MODES}")
        kwargs = {} if centres is None else {"centres": centres}
        self.maths = _check_maths(maths)
        super().__init__(plants.InvertedPendulum(vector=self.vector),
                         policies.GibbsRBFPolicy.for_pendulum(sigma=sigma, bounds=bounds, vector=self.vector,
                                                              **kwargs))
        self.fitness_mode = fitness
        if fitness == "sum":
            self.selection_tolerance = 0.0

    def trajectory_fitness(self, rollouts):
        if self.fitness_mode == "per_step":
            return rollouts.totals / rollouts.steps
        return rollouts.totals


class MountainCarProblem(_GibbsProblem):
    """Mountain car with the Gibbs RBF policy on the state scaled to [0, 1] (30 parameters).

    Fitness: the sum of rewards, -(T - 1) for the goal at step T. Metric: steps to goal.
    """

    name = "mountain_car"
    metric_name = "steps_to_goal"
    plant_id = MOUNTAIN_CAR_ID
    # Fitness in steps (minus steps to goal, averaged over M): within 2 steps of the best's estimate,
    # well inside the noise of a 30-trajectory mean (its standard error is several steps).
    selection_tolerance = 2.0

    def __init__(self, centres=None, sigma=0.3, bounds=(-100.0, 100.0), maths="libm"):
        kwargs = {} if centres is None else {"centres": centres}
        self.maths = _check_maths(maths)
        super().__init__(plants.MountainCar(vector=self.vector),
                         policies.GibbsRBFPolicy.for_mountain_car(sigma=sigma, bounds=bounds, vector=self.vector,
                                                                  **kwargs))


class AcrobotProblem(Problem):
    """Swing-up acrobot with the RBF/LQR controller (257 parameters); deterministic.

    Fitness = metric = steps in the goal box (0..2000). ``episodes`` and
    ``key`` are accepted for a uniform interface and do not change anything.
    A row with a cutoff stops once it cannot end above it
    (:func:`~mcsps_ros.core.rollout.acrobot_hopeless`), in every kernel alike.
    """

    name = "acrobot"
    metric_name = "steps_in_goal"
    uses_cutoffs = True  # fitness = steps in the goal box: at most the steps so far plus the steps left
    selection_tolerance = 0.0  # deterministic: a stored estimate is exact, only ties are close

    def __init__(self, centres=None, widths=(0.25, 0.25, 2.25, 2.25), bounds=(-300.0, 300.0), maths="libm"):
        self.maths = _check_maths(maths)
        vector = self.maths == "vector"
        super().__init__(plants.Acrobot(vector=vector),
                         policies.AcrobotRBFLQRPolicy(centres=centres, widths=widths, bounds=bounds, vector=vector))

    @property
    def vector(self):
        return self.maths == "vector"

    def rollout(self, params, episodes, key=0, record=False, starts=None, cutoffs=None):
        if starts is not None:
            raise ValueError("acrobot episodes always start at (3pi/2, 0, 0, 0); starts are not supported")
        params = self.check_parameters(params)
        episodes = self._episodes(episodes, params.shape[0])
        n_pol = params.shape[0]
        cutoffs = self.check_cutoffs(cutoffs, n_pol)
        totals = np.zeros(n_pol)
        steps = np.zeros(n_pol, dtype=np.int64)
        states, commands, applied, rewards = self._buffers(n_pol, record)
        pol = self.policy
        c = pol.centres
        grid = pol.kernel_grid()
        if not record and n_pol >= ACRO_LANE_MIN_POLICIES and c[1].size == c[2].size == c[3].size == 4:
            # One episode per policy (deterministic): the lanes run over policies. The same bits.
            chunks = max(1, min(numba.get_num_threads(), n_pol // ACRO_LANES))
            acrobot_rollout_lanes(params, *grid, pol.inv_two_s_sq, pol.gain, self.max_steps, chunks, totals, steps,
                                  cutoffs, self.vector)
        else:
            acrobot_batch(params, *grid, pol.inv_two_s_sq, pol.gain, self.max_steps, record, totals, steps, states,
                          commands, applied, rewards, cutoffs, self.vector)
        # Deterministic: all M trajectories of a policy are the same one; recorded arrays keep M = 1.
        m = episodes.shape[1]
        result = _result(totals[:, None], steps[:, None], record, states, commands, applied, rewards)
        result.totals = np.repeat(result.totals, m, axis=1)
        result.steps = np.repeat(result.steps, m, axis=1)
        return result

    def trajectory_metric(self, rollouts):
        return rollouts.totals

    def command(self, params, state, key=0, episode=0, step=0):
        """The torque in N m (deterministic: the counters are not used)."""
        return self.policy.torque(params, state)

    def reference_episode(self, params, key=0, episode=0, start=None):
        """Plain-Python replay with ``.py_func``; returns ``(states, commands, applied, rewards)``."""
        params = self.check_parameters(params)[0]
        pol = self.policy
        c = pol.centres
        s = plants.ACRO_INITIAL_STATE
        states, applied, rewards = [s], [], []
        scratch = np.empty(sum(a.size for a in c[1:]))
        for _ in range(self.max_steps):
            tau = policies.acrobot_torque.py_func(params, *s, *pol.kernel_grid(), pol.inv_two_s_sq, pol.gain,
                                                  scratch, self.vector)
            *s, r, _done = plants.acrobot_step.py_func(*s, tau, self.vector)
            states.append(tuple(s))
            applied.append(tau)
            rewards.append(r)
        torques = np.array(applied)
        return np.array(states), torques, torques.copy(), np.array(rewards)


def _py_gibbs_action(params, s0, s1, pol, u, scratch, vector):
    # The .py_func of the policy; the maths it calls (libm, or vmath's compiled functions, whose own
    # .py_func give the same bits: tests/test_vector_kernels.py) are the only compiled pieces.
    return policies.gibbs_rbf_action.py_func(params, s0, s1, pol.centres[0], pol.centres[1], pol.inv_two_sigma_sq,
                                             pol.state_low, pol.state_span, u, scratch, vector)


def _result(totals, steps, record, *per_step):
    if not record:
        return Rollouts(totals, steps)
    shape = totals.shape
    return Rollouts(totals, steps, *(a.reshape(shape + a.shape[1:]) for a in per_step))


PROBLEMS = {cls.name: cls for cls in (PendulumProblem, MountainCarProblem, AcrobotProblem)}

# The paper's protocol per benchmark (figures 1, 2a, 3b): (iterations, M, re-test trajectories).
PROTOCOL = {"pendulum": (200, 1, 500), "mountain_car": (50, 30, 1000), "acrobot": (4000, 1, 1)}


def make_problem(name, **options):
    """The benchmark ``name`` with ``options`` passed to its class; ``ValueError`` if either is unknown.

    A name that is not built in is looked up among the plug-ins (:mod:`mcsps_ros.core.plugins`: the
    registered ones, then the installed entry points) and built as a ``PluginProblem``.
    """
    cls = PROBLEMS.get(name)
    if cls is None:
        from . import plugins  # imports this module: here, not at the top

        if plugins.find_plant(name) is None:
            raise ValueError(plugins.unknown_benchmark(name))
        cls = functools.partial(plugins.PluginProblem, name)
    try:
        return cls(**options)
    except TypeError as exc:
        raise ValueError(f"bad option for benchmark {name!r}: {exc}") from None
