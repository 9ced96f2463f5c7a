"""Any Gymnasium environment with a ``Box`` observation as an MCSPS problem (``train --gym ENV_ID``).

:class:`GymProblem` plays the episodes of a swarm request through
``gymnasium.make_vec`` and offers the :class:`~mcsps_ros.core.problems.Problem`
interface the search uses (``rollout`` -> :class:`Rollouts`, ``fitness``,
``metric``, ``check_parameters``), so the swarm, its re-tests, the final
selection, checkpoints and ``experiment``'s trials, lockstep groups and
resume work as on the built-in benchmarks. gymnasium is imported when a
problem is built, never at import: without it, :func:`import_gymnasium` raises
a :class:`GymError` naming the ``gym`` extra.

Episodes. Episode ``e`` of rollout key ``k`` starts with ``reset(seed=S)``,
``S = reset_seed(k, e)`` (:func:`reset_seed`: the 64-bit SplitMix64 hash of
the two integers that :mod:`mcsps_ros.core.rng` uses for its draws, under the
purpose :data:`PURPOSE_GYM_RESET`). A request of P policies x M episodes
runs ``n = P M`` sub-environments side by side (chunks of at most
:attr:`GymProblem.max_envs`), each reset from its own seed; an episode ends
at ``terminated`` or ``truncated`` (gymnasium's time limit).
``Rollouts.totals`` is the return (the sum of rewards, in float64, in step
order) and ``Rollouts.steps`` the episode's length, as the same seed and the
same actions give in a plain ``gymnasium.make(ENV_ID)`` loop. Fitness
(equation 4) = the mean return over the M episodes; the metric = the mean
return (on the re-test stream, for the reports).

Vectorisation. ``vector_entry_point`` when the environment registers one and
it resets each sub-environment from its own seed, as ``gymnasium.make`` does
(checked once, on two sub-environments; its next-step autoreset is masked: the
batch steps on until every episode has ended); else ``sync``: the problem
keeps one ``gymnasium.make(ENV_ID)`` per sub-environment of its largest batch
and steps them itself, the observations batched in the observation space's
dtype as gymnasium's ``SyncVectorEnv`` batches them (so the policy sees the
same bits), without its per-step copies and autoresets: an episode that ended
costs nothing more. An episode must not depend on the batch it runs in (the
swarm's look-ahead and ``experiment``'s lockstep groups batch episodes
differently and promise the same history): CartPole-v1's vector entry point
takes one seed for the whole batch and draws every start from one generator,
so CartPole runs ``sync``.

Policies, on the observation scaled to [-1, 1] per component: ``(x - mid) /
half`` from the Box bounds where both are finite, ``tanh(x /``
:data:`UNBOUNDED_SCALE` ``)`` where one is infinite, then clipped to [-1, 1].

* ``linear``: features ``phi = (x, 1)``.
* ``rbf``: ``phi = (exp(-|x - c_j|^2 / (2 sigma^2)) for the K^d centres c_j of a
  grid with K points per dimension on [-1, 1], 1)``; sigma =
  :data:`RBF_WIDTH` x the grid spacing 2 / (K - 1) (K = 1: one centre at 0, sigma 1).

Then one weight row per output, ``z = W phi`` (parameters: ``W`` row-major, one
row per action or action component). ``Discrete(n, start)``: the action is
``start + argmax z`` (deterministic; the first of equal scores), so a policy's
return depends on its start state only. ``Box`` actions (finite bounds):
``low + (tanh(z) + 1) / 2 (high - low)``, in the Box's dtype. Parameters lie
in ``[-bound, bound]`` (default :data:`DEFAULT_BOUND`).

The policy is numpy maths applied row by row (element-wise functions and
sums along each row), so an episode has the same bits in a batch of any size
on one machine (tested); gymnasium's own environment code is not ours, and its
bits are those of the installed gymnasium and numpy.
"""

import math
from collections import OrderedDict

import numpy as np

from .problems import Problem, Rollouts
from .rng import stream_base

FAMILIES = ("linear", "rbf")
DEFAULT_BOUND = 10.0        # parameters in [-10, 10]: tanh and argmax saturate well inside it
DEFAULT_CENTRES = 3         # rbf: centres per observation dimension
RBF_WIDTH = 0.5             # rbf: sigma as a fraction of the grid spacing
UNBOUNDED_SCALE = 1.0       # a component with an infinite Box bound is seen as tanh(x / 1.0)
MAX_PARAMETERS = 100_000    # beyond this the swarm's arrays and the policy's products are not worth it
MAX_ENVS = 256              # sub-environments per vector environment: larger requests run in chunks
STEP_CAP = 100_000          # an environment registered without a time limit: episodes end here
VECTOR_CACHE = 8            # vector environments kept (one per batch size), least recently used closed
# The purpose of the reset seed's hash, next to mcsps_ros.core.rng's (0.. initial state, 16 action, 17 noise).
PURPOSE_GYM_RESET = 18
# train/experiment --gym defaults, as PROTOCOL's per benchmark: (iterations, M, re-test episodes).
GYM_PROTOCOL = (50, 1, 100)
INSTALL_GYM = "pip install 'mcsps_ros[gym]'"


class GymError(ValueError):
    """An environment MCSPS cannot use, or gymnasium missing; the message is one line naming the env."""


def import_gymnasium():
    """The ``gymnasium`` module; :class:`GymError` naming the ``gym`` extra if it is not installed."""
    try:
        import gymnasium
    except ImportError:
        raise GymError(f"--gym needs gymnasium, which is not installed: {INSTALL_GYM}") from None
    return gymnasium


def reset_seed(key, episode):
    """The ``reset(seed=...)`` integer of episode ``episode`` under rollout key ``key``: a 64-bit integer.

    ``mcsps_ros.core.rng.stream_base(key, episode, PURPOSE_GYM_RESET)``: with ``mix`` SplitMix64's
    finaliser and all arithmetic modulo 2**64, ``mix(mix(key ^ 18 * 0x9E3779B97F4A7C15) + episode *
    0xD1B54A32D192ED03)``. Distinct (key, episode) pairs give distinct seeds (``mix`` is a bijection).
    """
    return int(stream_base(int(key), int(episode), PURPOSE_GYM_RESET))


def _one_line(exc):
    text = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


class GymProblem(Problem):
    """Environment ``env_id`` with the ``family`` policy (``linear`` or ``rbf`` with ``centres`` per dimension).

    Noisy (episodes differ by their reset seed), no early cutoffs, no recorded per-step arrays. The
    problem is its own ``policy`` (its options say everything a checkpoint must compare). Closes its
    environments on :meth:`close` (or as a context manager).
    """

    name = "gym"
    metric_name = "return"
    noisy = True
    uses_cutoffs = False
    selection_tolerance = 0.0   # returns are in the environment's units: only ties are "close"
    max_fitness = None

    def __init__(self, env_id, family="linear", centres=DEFAULT_CENTRES, bound=DEFAULT_BOUND):
        gym = import_gymnasium()
        if not isinstance(env_id, str) or not env_id:
            raise GymError(f"gym environment id must be a non-empty string, got {env_id!r}")
        if family not in FAMILIES:
            raise GymError(f"unknown gym policy {family!r}; choose one of {FAMILIES}")
        if isinstance(centres, bool) or not isinstance(centres, (int, np.integer)) or centres < 1:
            raise GymError(f"gym rbf centres per dimension must be an integer >= 1, got {centres!r}")
        bound = float(bound)
        if not (math.isfinite(bound) and bound > 0):
            raise GymError(f"gym parameter bound must be a positive finite number, got {bound!r}")
        self.env_id, self.family, self.centres, self.bound = env_id, family, int(centres), bound
        self.policy = self
        self.plant = None
        self._gym = gym
        self._vector_envs = OrderedDict()  # num_envs -> vector environment (vector_entry_point)
        self._single_envs = []  # the sync path's environments, one per sub-environment of the largest batch
        self.max_envs = MAX_ENVS
        try:
            env = gym.make(env_id)
        except Exception as exc:  # unregistered id, missing dependency (Box2D, MuJoCo ...), bad kwargs
            raise GymError(f"gym environment {env_id!r} cannot be made: {_one_line(exc)}") from None
        try:
            self._read_spaces(gym, env)
            spec = env.spec
        finally:
            env.close()
        self.max_steps = spec.max_episode_steps if spec is not None and spec.max_episode_steps else None
        self.vectorization = self._choose_vectorization(spec)

    # -- spaces and the policy's shape ------------------------------------------------------------------
    def _read_spaces(self, gym, env):
        Box, Discrete = gym.spaces.Box, gym.spaces.Discrete
        obs, act = env.observation_space, env.action_space
        if not isinstance(obs, Box):
            raise GymError(f"gym environment {self.env_id!r} has a {type(obs).__name__} observation space "
                           f"({obs}); MCSPS's policies need a Box")
        self.observation_space, self.action_space = obs, act
        low = np.asarray(obs.low, dtype=np.float64).ravel()
        high = np.asarray(obs.high, dtype=np.float64).ravel()
        bounded = np.isfinite(low) & np.isfinite(high)
        self.obs_dim = low.size
        self._bounded = bounded
        low, high = np.where(bounded, low, -1.0), np.where(bounded, high, 1.0)  # unbounded: tanh instead
        self._mid = (low + high) / 2
        half = (high - low) / 2
        self._inv_half = np.where(half > 0, 1.0 / np.where(half > 0, half, 1.0), 0.0)  # a fixed component: 0
        self._all_bounded = bool(bounded.all())
        if isinstance(act, Discrete):
            self.discrete = True
            self.n_outputs = int(act.n)
            self._action_start = int(act.start)
        elif isinstance(act, Box):
            a_low = np.asarray(act.low, dtype=np.float64).ravel()
            a_high = np.asarray(act.high, dtype=np.float64).ravel()
            if not (np.all(np.isfinite(a_low)) and np.all(np.isfinite(a_high))):
                raise GymError(f"gym environment {self.env_id!r} has a Box action space with an infinite bound "
                               f"({act}); MCSPS's policies scale tanh to finite bounds")
            self.discrete = False
            self.n_outputs = a_low.size
            self._action_low, self._action_span = a_low, a_high - a_low
            self._action_shape, self._action_dtype = act.shape, act.dtype
        else:
            raise GymError(f"gym environment {self.env_id!r} has a {type(act).__name__} action space ({act}); "
                           f"MCSPS's policies support Discrete and Box actions")
        if self.family == "rbf":
            k = self.centres
            n_centres = k ** self.obs_dim
            if n_centres * self.n_outputs > MAX_PARAMETERS:
                raise GymError(f"gym environment {self.env_id!r}: an rbf policy with {k} centres on each of its "
                               f"{self.obs_dim} observation dimensions has {n_centres} features per output, over "
                               f"{MAX_PARAMETERS} parameters; use fewer --gym-centres or the linear policy")
            axis = np.linspace(-1.0, 1.0, k) if k > 1 else np.zeros(1)
            grid = np.meshgrid(*([axis] * self.obs_dim), indexing="ij")  # first dimension outermost
            self._grid = np.ascontiguousarray(np.stack([g.ravel() for g in grid], axis=1))
            sigma = RBF_WIDTH * 2.0 / (k - 1) if k > 1 else 1.0
            self._inv_two_sigma_sq = 1.0 / (2.0 * sigma * sigma)
            self.n_features = n_centres + 1
        else:
            self.n_features = self.obs_dim + 1
        self.n_parameters = self.n_outputs * self.n_features
        if self.n_parameters > MAX_PARAMETERS:
            raise GymError(f"gym environment {self.env_id!r}: a {self.family} policy on its {self.obs_dim} "
                           f"observation components has {self.n_parameters} parameters, over {MAX_PARAMETERS}")
        self.bounds = (-self.bound, self.bound)

    def scaled_observations(self, obs):
        """Observations (n, ...) as the policy sees them: (n, d) float64 in [-1, 1] (module docstring)."""
        x = np.asarray(obs, dtype=np.float64).reshape(len(obs), self.obs_dim)
        scaled = (x - self._mid) * self._inv_half
        if not self._all_bounded:
            scaled = np.where(self._bounded, scaled, np.tanh(x * (1.0 / UNBOUNDED_SCALE)))
        return np.clip(scaled, -1.0, 1.0)

    def features(self, obs):
        """The policy's features (n, F - 1) of observations (n, ...), without the constant 1."""
        x = self.scaled_observations(obs)
        if self.family == "rbf":
            d = x[:, None, :] - self._grid[None, :, :]
            return np.exp(-(d * d).sum(axis=2) * self._inv_two_sigma_sq)
        return x

    def actions(self, weights, obs):
        """The action of each sub-environment i: policy ``weights[i]`` (n, outputs, F) in ``obs[i]``, as the env
        takes it.

        ``z = W[:, :-1] phi + W[:, -1]``: the last weight of each row multiplies the constant feature 1.
        """
        phi = self.features(obs)
        # Sums along each row only: the same bits in a batch of any size.
        z = (weights[:, :, :-1] * phi[:, None, :]).sum(axis=2) + weights[:, :, -1]
        if self.discrete:
            return (self._action_start + np.argmax(z, axis=1)).astype(np.int64)
        a = self._action_low + (np.tanh(z) + 1.0) * 0.5 * self._action_span
        return a.reshape((len(z),) + tuple(self._action_shape)).astype(self._action_dtype)

    def weights(self, params):
        """Parameter vectors (P, D) as weight matrices (P, outputs, F) (row-major: one row per output)."""
        params = self.check_parameters(params)
        return params.reshape(len(params), self.n_outputs, self.n_features)

    def command(self, params, state, key=0, episode=0, step=0):
        """The action of policy ``params`` for one observation ``state`` (the counters are not used)."""
        action = self.actions(self.weights(params), np.asarray(state)[None])[0]
        return int(action) if self.discrete else action

    # -- vector environments ----------------------------------------------------------------------------
    def _make_vec(self, n, mode):
        return self._gym.make_vec(self.env_id, num_envs=n, vectorization_mode=mode)

    def _choose_vectorization(self, spec):
        """``vector_entry_point`` if the env has one that seeds each sub-environment as gymnasium.make does."""
        if spec is None or getattr(spec, "vector_entry_point", None) is None:
            return "sync"
        seeds = [reset_seed(1, e) for e in range(3)]
        try:
            vec = self._make_vec(2, "vector_entry_point")
            try:
                first, _ = vec.reset(seed=seeds[:2])
                second, _ = vec.reset(seed=[seeds[0], seeds[2]])
            finally:
                vec.close()
            single = self._gym.make(self.env_id)
            try:
                alone, _ = single.reset(seed=seeds[0])
            finally:
                single.close()
            ok = np.array_equal(first[0], second[0]) and np.array_equal(first[0], np.asarray(alone))
        except Exception:  # a reset that takes one integer seed only (CartPole-v1's) refuses the list
            ok = False
        return "vector_entry_point" if ok else "sync"

    def _vector_env(self, n):
        env = self._vector_envs.pop(n, None)
        if env is None:
            env = self._make_vec(n, self.vectorization)
            while len(self._vector_envs) >= VECTOR_CACHE:
                self._vector_envs.popitem(last=False)[1].close()
        self._vector_envs[n] = env  # most recently used last
        return env

    def close(self):
        """Close every environment this problem holds."""
        while self._vector_envs:
            self._vector_envs.popitem()[1].close()
        while self._single_envs:
            self._single_envs.pop().close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # -- episodes ---------------------------------------------------------------------------------------
    def rollout(self, params, episodes, key, record=False, starts=None, cutoffs=None):
        """Episode ``episodes[p, m]`` with policy ``params[p]`` from ``reset(seed=reset_seed(key[p], episodes[p, m]))``.

        ``key``: one rollout key, or one per row. Returns :class:`Rollouts` with the returns and lengths.
        """
        if record:
            raise ValueError(f"gym environment {self.env_id!r}: per-step recordings are not supported")
        if starts is not None:
            raise ValueError(f"gym environment {self.env_id!r}: episodes start from their reset seed; starts "
                             f"are not supported")
        weights = self.weights(params)
        n_policies = len(weights)
        episodes = self._episodes(episodes, n_policies)
        keys = self._keys(key, n_policies)
        self.check_cutoffs(cutoffs, n_policies)  # checked, then not used: every episode runs whole
        rows = np.repeat(np.arange(n_policies), episodes.shape[1])
        seeds = [reset_seed(keys[p], e) for p, e in zip(rows, episodes.ravel())]
        totals = np.zeros(rows.size)
        steps = np.zeros(rows.size, dtype=np.int64)
        for start in range(0, rows.size, self.max_envs):
            part = slice(start, min(rows.size, start + self.max_envs))
            totals[part], steps[part] = self._play(weights[rows[part]], seeds[part])
        return Rollouts(totals.reshape(episodes.shape), steps.reshape(episodes.shape))

    def _play(self, weights, seeds):
        """Returns and lengths of ``len(seeds)`` episodes side by side, episode i from ``seeds[i]``."""
        if self.vectorization == "sync":
            return self._play_single_envs(weights, seeds)
        return self._play_vector_env(self._vector_env(len(seeds)), weights, seeds)

    def _play_vector_env(self, env, weights, seeds):
        """:meth:`_play` on ``env``, a gymnasium vector environment of ``len(seeds)`` sub-environments, its
        next-step autoreset masked (every sub-environment steps until the batch's longest episode has ended)."""
        n = len(seeds)
        obs, _ = env.reset(seed=list(seeds))
        alive = np.ones(n, dtype=bool)
        totals = np.zeros(n)
        steps = np.zeros(n, dtype=np.int64)
        cap = self.max_steps or STEP_CAP
        while alive.any():
            obs, rewards, terminated, truncated, _ = env.step(self.actions(weights, obs))
            # A sub-environment that ended is reset by its next step (autoreset): the mask keeps those steps out.
            totals[alive] += np.asarray(rewards, dtype=np.float64)[alive]
            steps[alive] += 1
            alive &= ~(np.asarray(terminated) | np.asarray(truncated)) & (steps < cap)
        return totals, steps

    def _play_single_envs(self, weights, seeds):
        """:meth:`_play` on this problem's own ``gymnasium.make`` environments, stepping the running ones only."""
        n = len(seeds)
        while len(self._single_envs) < n:
            self._single_envs.append(self._gym.make(self.env_id))
        envs = self._single_envs[:n]
        obs = [env.reset(seed=seed)[0] for env, seed in zip(envs, seeds)]
        # Python floats and ints: the same IEEE double sums as float64 arrays, cheaper one element at a time.
        totals = [0.0] * n
        steps = [0] * n
        cap = self.max_steps or STEP_CAP
        dtype = self.observation_space.dtype
        running = list(range(n))
        while running:
            # Batched in the space's dtype, as SyncVectorEnv batches them: the policy sees the same bits.
            batch = np.stack([obs[i] for i in running]).astype(dtype, copy=False)
            actions = self.actions(weights[running], batch)
            still = []
            for action, i in zip(actions, running):
                obs[i], reward, terminated, truncated, _ = envs[i].step(action)
                totals[i] += float(reward)
                steps[i] += 1
                if not (terminated or truncated) and steps[i] < cap:
                    still.append(i)
            running = still
        return np.array(totals, dtype=np.float64), np.array(steps, dtype=np.int64)

    def trajectory_metric(self, rollouts):
        """The return of each episode (the reports' metric is the mean return)."""
        return rollouts.totals

    def describe(self):
        """One phrase: the environment, the policy and its size, the vectorisation."""
        policy = f"rbf policy ({self.centres} centres per dimension)" if self.family == "rbf" else "linear policy"
        actions = (f"{self.n_outputs} discrete actions" if self.discrete
                   else f"{self.n_outputs} continuous action component{'s' * (self.n_outputs > 1)}")
        return (f"{self.env_id} ({self.obs_dim} observation components, {actions}), {policy} with "
                f"{self.n_parameters} parameters in [-{self.bound:g}, {self.bound:g}], {self.vectorization} "
                f"vector environments")
