"""Black-box baselines on MCSPS's accounting: CMA-ES (pycma), any nevergrad optimiser, random search.

Each method here searches the same policy parameters as the swarm, on the same
problem objects, and is written as a request generator in the shape of
:class:`~mcsps_ros.core.search.MonteCarloSwarmPolicySearch` and
:class:`~mcsps_ros.core.gradient.PolicyGradient` (``requests(iterations,
callback)``, ``best()``, ``final_selection()``), so the ``experiment`` runner,
``--stop-at``, lockstep groups, Dask and ``--resume`` treat every method alike.

Accounting (the swarm's, ``docs/algorithm.md``):

* every fitness estimate is the mean of equation (4) over M fresh trajectories
  of the trial's training stream (a :class:`MonteCarloEvaluator` with the
  trial's training key; one trajectory on the deterministic acrobot), and
  every one is counted, a candidate asked again included;
* the budget is the swarm's: ``iterations`` is a number of swarm sweeps, and
  the method may use the training trajectories the swarm uses for them
  (:func:`swarm_checkpoints`: S M for the initial swarm, then 2 S M per sweep
  on a noisy problem with re-estimated personal bests, S M otherwise);
* the history has one row per swarm iteration, at the swarm's trajectory
  count for it: row k holds the policy the method reports after its first
  ``checkpoint(k)`` training trajectories (candidates are scored in the order
  asked, so a row may fall inside a batch), re-tested on the re-test stream
  as the swarm's best is, the re-test of an unchanged policy reused.

Which policy a method reports (``pick``): ``"recommendation"`` (the default,
see docs/baselines.md for the measurement that chose it) is the method's own
answer, as the swarm reports its best personal best and the gradient its
current policy: CMA-ES the mean of its search distribution (pycma's
``xfavorite``, "may be better than xbest for noisy functions"), a nevergrad
optimiser what ``recommend()`` returns, random search (no model) its best
estimate. ``"estimate"``: for every method, the candidate with the best
estimate so far (a tie keeps the earlier one). With M = 1 on the pendulum a
single lucky 3000-step trajectory gives the maximal estimate, so that pick
freezes on the first lucky candidate, as the swarm does when it never
re-estimates its personal bests.

Randomness: the trial seed's ``SeedSequence`` spawns, as for the swarm, the
method's stream (first child), the training key and the re-test key. pycma's
``seed`` option s comes from that stream; pycma would seed NumPy's global
generator with it and sample from that, so it is given ``randn`` of a
``RandomState(s)`` of its own instead: the same numbers, shared with nobody.
nevergrad draws from the parametrization's ``random_state`` (seeded from the
stream) and, in a few optimisers, from NumPy's global generator, so a
nevergrad method keeps a global-generator state of its own, swapped in around
every call into the library (under a lock). So the trials of a lockstep group
or of a threaded process never share a generator: same seed, same history, in
any company, and the caller's global generator is left as it was.

The libraries are imported when a method is built: without them
(``pip install 'mcsps_ros[baselines]'``) :class:`MissingExtra` says which extra
to install.
"""

import contextlib
import difflib
import threading
import time
import warnings

import numpy as np

from .search import (SELECTION_CANDIDATES, SELECTION_ROUNDS, FinalSelection, IterationRecord, MonteCarloEvaluator,
                     _at_least_one, _Race, drive, seed_streams)

CMAES = "cmaes"
RANDOM = "random"
NEVERGRAD = "nevergrad:"   # prefix of nevergrad:NAME, NAME a key of nevergrad.optimizers.registry
# What the error for an unknown method lists, and the nevergrad optimisers the comparison uses.
NEVERGRAD_EXAMPLES = ("NGOpt", "CMA", "PSO", "TwoPointsDE", "OnePlusOne")
PICKS = ("recommendation", "estimate")
DEFAULT_PICK = "recommendation"
# CMA-ES: the initial step size as a fraction of the box's width, and the population (None: pycma's
# 4 + floor(3 ln n), 14 for the 30-parameter Gibbs policies, 20 for the acrobot's 257). Chosen on the
# tuning seed by benchmarks/tune_baselines.py, as the pick (grid, figures and choice: docs/baselines.md).
DEFAULT_SIGMA = 0.1
DEFAULT_CMA_POPULATION = None
# Random search draws this many candidates per request (the swarm's size; the draws, so the result, do
# not depend on it).
RANDOM_BATCH = 25
EXTRA = "pip install 'mcsps_ros[baselines]'"


class MissingExtra(RuntimeError):
    """A method whose library is not installed; the message is one line naming the extra to install."""


def _import(module, method):
    try:
        return __import__(module)
    except ImportError:
        raise MissingExtra(f"--method {method} needs the {module} package (the baselines extra): {EXTRA}") from None


def is_baseline(method):
    """Whether ``method`` (an ``experiment --method`` value) is one of this module's."""
    return method in (CMAES, RANDOM) or method.startswith(NEVERGRAD)


def nevergrad_registry(method=NEVERGRAD + "NAME"):
    """nevergrad's optimiser registry (name -> optimiser factory); :class:`MissingExtra` (naming ``method``)
    without nevergrad."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # nevergrad warns about optional packages it lacks when imported
        ng = _import("nevergrad", method)
    return ng.optimizers.registry


def check_method_name(method):
    """``method`` if it names a baseline that can run here; ``ValueError`` (one line) if not.

    A nevergrad name is looked up in the registry (close matches are named); a library that is not
    installed is a :class:`MissingExtra`.
    """
    if method == CMAES:
        _import("cma", method)
    elif method.startswith(NEVERGRAD):
        name = method[len(NEVERGRAD):]
        registry = nevergrad_registry(method)
        if name not in registry:
            close = difflib.get_close_matches(name, list(registry), n=4, cutoff=0.6)
            raise ValueError(f"unknown nevergrad optimiser {name!r}"
                             + (f" (close: {', '.join(close)})" if close else "")
                             + f"; nevergrad's registry has {len(registry)}, e.g. {', '.join(NEVERGRAD_EXAMPLES)}")
    elif method != RANDOM:
        raise ValueError(f"{method!r} is not a baseline")
    return method


def swarm_checkpoints(problem, trajectories=1, size=25, personal_best="reestimate"):
    """``(first, step)``: the swarm's training trajectories after iteration 0 and per sweep after it.

    Iteration k of a swarm search of ``size`` particles at M = ``trajectories`` has used
    ``first + k * step`` (:class:`~mcsps_ros.core.swarm.ParticleSwarm`'s cost: S M to start, then a
    new position and, on a noisy problem unless ``personal_best="keep"``, a re-estimated personal best
    per particle; one trajectory per estimate on a deterministic problem).
    """
    per = int(trajectories) if problem.noisy else 1
    first = int(size) * per
    return first, first * (2 if problem.noisy and personal_best != "keep" else 1)


def single_thread_blas():
    """Run BLAS on one thread in this process from now on (threadpoolctl, when installed; the baselines
    extra brings it, through nevergrad's dependencies).

    Why: pycma's eigendecompositions are of small D x D matrices (D = 30 or 257), for which OpenBLAS's
    threads, competing with the other trials' processes on a busy machine, cost far more than they save
    (docs/baselines.md, "Cost"). Trials already run one per core (numba on one thread), so this takes
    nothing from them.
    """
    global _BLAS_LIMITED
    if _BLAS_LIMITED:
        return
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        return
    threadpool_limits(1, user_api="blas")  # not as a context manager: the limit stays
    _BLAS_LIMITED = True


_BLAS_LIMITED = False
_GLOBAL_RNG = threading.Lock()  # NumPy's global generator is one per process: one method uses it at a time


class _Baseline:
    """What every baseline shares: the accounting, the rows at the swarm's checkpoints, the re-tests.

    A subclass says how to start (``_start``, with the budget in estimates), ask (``_ask``), take the
    estimates back (``_tell_one`` per candidate in order, ``_end_batch`` after a batch's last) and what
    it recommends (``_recommendation``; ``None``: the best estimate). Each is called with the method's
    own state of NumPy's global generator in place.
    """

    method = ""
    _tells = True  # whether the optimiser learns from the estimates (random search does not)
    _uses_global_rng = False  # whether the library may draw from NumPy's global generator

    def __init__(self, problem, seed=0, trajectories=1, retest_trajectories=500, swarm_size=25,
                 personal_best="reestimate", pick=DEFAULT_PICK):
        if pick not in PICKS:
            raise ValueError(f"unknown pick {pick!r}; choose one of {', '.join(PICKS)}")
        self.problem = problem
        self.seed = seed
        self.pick = pick
        self.lower, self.upper = (np.broadcast_to(np.asarray(b, dtype=np.float64), (problem.n_parameters,)).copy()
                                  for b in problem.bounds)
        method_seq, train_key, retest_key = seed_streams(seed)
        self._stream = method_seq
        self.trainer = MonteCarloEvaluator(problem, trajectories, train_key)
        self.retest_trajectories = _at_least_one(retest_trajectories, "retest trajectories")
        self.retester = MonteCarloEvaluator(problem, self.retest_trajectories, retest_key)
        self.per_estimate = self.trainer.trajectories if problem.noisy else 1
        self.first, self.step = swarm_checkpoints(problem, self.trainer.trajectories, swarm_size, personal_best)
        self.evaluations = 0       # estimates made (candidates scored), each of per_estimate trajectories
        self.budget = None         # estimates allowed: set by the first requests()
        self.history = []
        self.selection = None
        self.selection_trajectories_used = 0
        self._top = []             # the best few scored candidates: (estimate, evaluation index, position)
        self._reported = None      # (position, evaluation index or -1) of the latest row's pick
        self._retested = None      # (position, metric) of the last re-test
        self._global_state = None  # this method's own state of NumPy's global generator
        self._holding_global_rng = False  # inside _own_global_rng (an inner one then swaps nothing)

    # -- what a subclass provides ---------------------------------------------------------------------------
    def _start(self, budget):
        raise NotImplementedError

    def _ask(self, room):
        """At most ``room`` (>= 1) candidates to score next, a (k, D) array."""
        raise NotImplementedError

    def _tell_one(self, j, fitness):
        pass

    def _end_batch(self, fitness):
        pass

    def _recommendation(self):
        return None

    def settings(self):
        """The method's settings as in force (library defaults resolved), for the results file."""
        return {"method": self.method, "pick": self.pick}

    # -- NumPy's global generator, per method ------------------------------------------------------------------
    @contextlib.contextmanager
    def _own_global_rng(self):
        """Inside: calls into the library, NumPy's global generator in this method's own state (for
        libraries that draw from it, ``_uses_global_rng``) and the library's warnings silenced; the caller's
        state is back on leaving. Nested, the inner one changes nothing."""
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the libraries' notes (flat fitness, settings) are not ours to print
            if not self._uses_global_rng or self._holding_global_rng:  # nested: the outer one swaps
                yield
                return
            with _GLOBAL_RNG:
                outside = np.random.get_state()
                if self._global_state is not None:
                    np.random.set_state(self._global_state)
                self._holding_global_rng = True
                try:
                    yield
                finally:
                    self._holding_global_rng = False
                    self._global_state = np.random.get_state()
                    np.random.set_state(outside)

    def _seed_ints(self, n):
        """``n`` 32-bit seeds for the libraries, from this method's stream (the trial seed's first child)."""
        return [int(s) for s in self._stream.generate_state(n, np.uint32)]

    # -- the run ------------------------------------------------------------------------------------------------
    def checkpoint(self, iteration):
        """Training trajectories of swarm iteration ``iteration``: where row ``iteration`` is taken."""
        return self.first + int(iteration) * self.step

    def best(self):
        """``(position, estimate)``: the policy the latest row reports, and the best estimate so far."""
        if self._reported is None:
            raise RuntimeError("best() needs a row: run the method first")
        return self._reported[0].copy(), self._top[0][0]

    def best_estimate_position(self):
        """``(position, estimate, evaluation index)`` of the candidate with the best estimate so far."""
        estimate, index, position = self._top[0]
        return position.copy(), estimate, index

    def _keep(self, estimate, index, position):
        # The SELECTION_CANDIDATES best (estimate descending, earlier first among ties).
        top = self._top
        if len(top) == SELECTION_CANDIDATES and estimate <= top[-1][0]:
            return
        k = len(top)
        while k > 0 and top[k - 1][0] < estimate:
            k -= 1
        top.insert(k, (float(estimate), index, position.copy()))
        del top[SELECTION_CANDIDATES:]

    def _pick_now(self):
        """(position, evaluation index or -1) of what the method reports at this moment."""
        if self.pick == "recommendation":
            with self._own_global_rng():
                recommended = self._recommendation()
            if recommended is not None:
                return np.clip(np.asarray(recommended, dtype=np.float64), self.lower, self.upper), -1
        position, _, index = self.best_estimate_position()
        return position, index

    def _retest_requests(self, position):
        if self._retested is not None and np.array_equal(self._retested[0], position):
            return self._retested[1]
        rollouts = yield self.retester.request(position)
        metric = float(self.problem.metric(rollouts)[0])
        self._retested = (position.copy(), metric)
        return metric

    def requests(self, iterations, callback=None):
        """Score candidates up to swarm iteration ``iterations``'s trajectory count; a request generator.

        Yields each :class:`~mcsps_ros.core.search.RolloutRequest` (a batch of candidates x M training
        episodes, or a re-test) and is sent its rollouts; ``callback(record)`` after each row (stop by
        returning False); returns the history. The budget is fixed by the first call.
        """
        target = int(iterations)
        if target < 0:
            raise ValueError(f"iterations must be >= 0, got {iterations}")
        if self.budget is None:
            self.budget = self.checkpoint(target) // self.per_estimate
            with self._own_global_rng():
                self._start(self.budget)
        start = time.perf_counter()
        goal = min(self.checkpoint(target) // self.per_estimate, self.budget)
        batch = None
        while len(self.history) <= target and self.evaluations < goal:
            if batch is None:
                batch = self._ask_within(goal - self.evaluations)
            rollouts = yield self.trainer.request(np.clip(batch, self.lower, self.upper))
            fitness = self.problem.fitness(rollouts)
            rows, told = [], 0  # rows: (row, pick) of the checkpoints this batch reaches
            # One swap of the global generator for the batch's tells, picks and (no row to re-test and report
            # first) the next ask: nothing else runs between them, and a swap copies its state four times.
            with self._own_global_rng():
                for j, f in enumerate(fitness):
                    self._keep(float(f), self.evaluations, batch[j])
                    self.evaluations += 1
                    row = len(self.history) + len(rows)
                    if row <= target and self.evaluations * self.per_estimate == self.checkpoint(row):
                        # What the method reports after its first checkpoint(row) trajectories: told those only.
                        self._tell_through(told, j + 1, fitness)
                        told = j + 1
                        rows.append((row, self._pick_now()))
                self._tell_through(told, len(fitness), fitness)
                # With no row the history is unchanged, so the loop goes on exactly when evaluations < goal.
                batch = self._ask_within(goal - self.evaluations) if not rows and self.evaluations < goal else None
            for row, (position, index) in rows:
                metric = yield from self._retest_requests(position)
                self._reported = (position, index)
                now = time.perf_counter()
                record = IterationRecord(row, self._top[0][0], metric, self.checkpoint(row), max(index, 0),
                                         now - start)
                start = now
                self.history.append(record)
                if callback is not None and callback(record) is False:
                    return self.history
        return self.history

    def _tell_through(self, told, end, fitness):
        """Hand the estimates of candidates ``told`` .. ``end - 1`` of the batch to the optimiser, in order."""
        if end == told or not self._tells:
            return
        with self._own_global_rng():
            for j in range(told, end):
                self._tell_one(j, float(fitness[j]))
            if end == len(fitness):
                self._end_batch(fitness)

    def _ask_within(self, room):
        with self._own_global_rng():
            batch = np.asarray(self._ask(room), dtype=np.float64)
        if batch.ndim != 2 or not 1 <= batch.shape[0] <= room or batch.shape[1] != self.problem.n_parameters:
            raise RuntimeError(f"{self.method} asked for {batch.shape} candidates, room for {room}")
        return batch

    def run(self, iterations, callback=None):
        """:meth:`requests` served in this process."""
        return drive(self.requests(iterations, callback), self.problem)

    # -- the final selection ------------------------------------------------------------------------------------
    def selection_candidates(self, tolerance=None, max_candidates=SELECTION_CANDIDATES):
        """``(positions, evaluation indices, estimates)`` of the candidates the final selection races.

        The reported policy first (its index -1 and estimate NaN when it is a recommendation no estimate
        was made for), then the scored candidates whose estimate is within ``tolerance`` (default: the
        problem's ``selection_tolerance``) of the best estimate, best first, earlier first among ties,
        ``max_candidates`` in all: the swarm's rule, the scored candidates in the place of its personal bests.
        """
        tolerance = self.problem.selection_tolerance if tolerance is None else float(tolerance)
        if not (np.isfinite(tolerance) and tolerance >= 0):
            raise ValueError(f"selection tolerance must be a finite number >= 0, got {tolerance!r}")
        max_candidates = _at_least_one(max_candidates, "selection candidates")
        reported, reported_index = self._reported
        positions, indices, estimates = [reported], [reported_index], [np.nan]
        best = self._top[0][0]
        for estimate, index, position in self._top:
            if index == reported_index:
                estimates[0] = estimate
            elif estimate >= best - tolerance and not np.array_equal(position, reported):
                positions.append(position)
                indices.append(index)
                estimates.append(estimate)
        return np.array(positions[:max_candidates]), indices[:max_candidates], estimates[:max_candidates]

    def final_selection(self, tolerance=None, max_candidates=SELECTION_CANDIDATES, trajectories=None,
                        confirm_trajectories=None, rounds=SELECTION_ROUNDS):
        """The swarm's final selection (:meth:`MonteCarloSwarmPolicySearch.final_selection`: the same race
        on common fresh episodes of the re-test stream, then a confirmation re-test) over
        :meth:`selection_candidates`; a :class:`~mcsps_ros.core.search.FinalSelection` whose ``index`` and
        ``candidates`` are evaluation indices (-1: the recommendation). Uses no training trajectory."""
        if self._reported is None:
            raise RuntimeError("final_selection() needs a row: run the method first")
        per = self.retest_trajectories if trajectories is None else _at_least_one(trajectories,
                                                                                   "selection trajectories")
        confirm = (self.retest_trajectories if confirm_trajectories is None
                   else _at_least_one(confirm_trajectories, "confirmation trajectories"))
        rounds = _at_least_one(rounds, "selection rounds")
        positions, indices, estimates = self.selection_candidates(tolerance, max_candidates)
        if not self.problem.noisy:
            per, confirm, rounds = 1, 1, 1
        # _Race reads the search's problem, re-tester and swarm.best_positions[candidates].
        race = _Race(_RaceView(self.problem, self.retester, positions), list(range(len(positions))), per, rounds)
        pick, done_rounds, fitness_sum, metric_sum = race.run()
        position = positions[pick].copy()
        confirmed = self.problem.rollout(position, self.retester._next_episodes(1, confirm), self.retester.key)
        used = race.used + confirm
        self.selection_trajectories_used += used
        n = done_rounds * per
        self.selection = FinalSelection(
            indices[pick], position, float(estimates[pick]), float(fitness_sum[pick] / n),
            float(metric_sum[pick] / n), float(self.problem.metric(confirmed)[0]), list(indices), race.first_round,
            done_rounds, used)
        return self.selection


class _RaceView:
    """What :class:`~mcsps_ros.core.search._Race` reads of a search, for candidates that are not a swarm's."""

    def __init__(self, problem, retester, positions):
        self.problem, self.retester = problem, retester
        self.swarm = type("Candidates", (), {"best_positions": positions})()


class CMAESearch(_Baseline):
    """pycma's ``CMAEvolutionStrategy``, ask/tell: mean at the box's centre, step size ``sigma`` times the
    box's width, pycma's own boundary handling (its ``bounds`` option, ``BoundTransform``), population
    ``population`` (default pycma's). Runs to the budget: pycma's termination criteria are not consulted
    and there are no restarts. A last batch smaller than the population is scored, not told."""

    method = CMAES

    def __init__(self, problem, seed=0, trajectories=1, retest_trajectories=500, sigma=DEFAULT_SIGMA,
                 population=DEFAULT_CMA_POPULATION, **options):
        super().__init__(problem, seed, trajectories, retest_trajectories, **options)
        if not (np.isfinite(sigma) and 0 < sigma <= 1):
            raise ValueError(f"CMA-ES sigma (a fraction of the box's width) must be in (0, 1], got {sigma!r}")
        self.sigma = float(sigma)
        self.population = None if population is None else _at_least_one(population, "CMA-ES population")
        if self.population is not None and self.population < 2:
            raise ValueError(f"CMA-ES population must be >= 2, got {population}")
        self.cma = _import("cma", CMAES)
        self.es = None
        self._asked = None

    def _start(self, budget):
        single_thread_blas()
        width = self.upper - self.lower
        # pycma's seed option s seeds NumPy's global generator, np.random.seed(s), and samples with
        # np.random.randn. Its own generator, RandomState(s), gives the same numbers without sharing the
        # global one (tests/test_baselines.py checks the two against each other).
        self.pycma_seed = 1 + self._seed_ints(1)[0] % (2 ** 31 - 2)  # pycma reads 0 as "from the clock"
        options = {"bounds": [self.lower.tolist(), self.upper.tolist()], "verbose": -9,
                   "randn": np.random.RandomState(self.pycma_seed).randn, "seed": np.nan}
        if not np.all(width == width[0]):
            options["CMA_stds"] = (width / width.max()).tolist()  # the same fraction of each dimension's width
        if self.population is not None:
            options["popsize"] = self.population
        self.es = self.cma.CMAEvolutionStrategy(((self.lower + self.upper) / 2).tolist(),
                                                self.sigma * float(width.max()), options)

    def _ask(self, room):
        self._asked = self.es.ask(min(self.es.popsize, room))
        return self._asked

    def _end_batch(self, fitness):
        if len(self._asked) == self.es.popsize:  # pycma learns from whole populations only
            self.es.tell(self._asked, [-float(f) for f in fitness])  # pycma minimises

    def _recommendation(self):
        return self.es.result.xfavorite

    def settings(self):
        return {**super().settings(), "sigma": self.sigma,
                "sigma0": self.sigma * float((self.upper - self.lower).max()),
                "population": self.es.popsize if self.es is not None else self.population,
                "seed": getattr(self, "pycma_seed", None), "pycma": self.cma.__version__}


class NevergradSearch(_Baseline):
    """Any optimiser of ``nevergrad.optimizers.registry``, ask/tell on ``ng.p.Array(shape=(n,))`` with
    ``set_bounds(lower, upper)`` (nevergrad's bounds handling), budget = the trajectory budget / M
    estimates, the parametrization's ``function.deterministic`` set from the problem (so NGOpt can pick
    a noise-handling optimiser). Default: the registry's optimiser as it is, asked one candidate at a
    time (``num_workers=1``). ``population=P``: the optimiser's ``popsize`` option set to P (DE, PSO and
    other configured families that have one; an error for the others) and P candidates asked at a time
    (``num_workers=P``), i.e. a whole generation per request."""

    _uses_global_rng = True  # a few optimisers (metamodels, some mutations) draw from np.random

    def __init__(self, problem, seed=0, trajectories=1, retest_trajectories=500, name="NGOpt", population=None,
                 **options):
        super().__init__(problem, seed, trajectories, retest_trajectories, **options)
        self.method = NEVERGRAD + name
        registry = nevergrad_registry(self.method)
        check_method_name(self.method)
        self.name = name
        self.factory = registry[name]
        self.population = None if population is None else _at_least_one(population, "nevergrad population")
        if self.population is not None:
            config = getattr(self.factory, "_config", None)
            if not isinstance(config, dict) or "popsize" not in config:
                raise ValueError(f"nevergrad:{name} has no population option (popsize); leave --population out")
            self.factory = type(self.factory)(**{**config, "popsize": self.population})
        self.ng = __import__("nevergrad")
        self.optimizer = None
        self._asked = None

    def _start(self, budget):
        single_thread_blas()
        ng = self.ng
        parametrization = ng.p.Array(shape=(self.problem.n_parameters,)).set_bounds(self.lower, self.upper)
        state_seed, global_seed = self._seed_ints(2)
        parametrization.random_state = np.random.RandomState(state_seed)
        parametrization.function.deterministic = not self.problem.noisy
        np.random.seed(global_seed)  # this method's own global generator (inside _own_global_rng)
        self.optimizer = self.factory(parametrization=parametrization, budget=int(budget),
                                      num_workers=self.population or 1)

    def _ask(self, room):
        self._asked = [self.optimizer.ask() for _ in range(min(self.optimizer.num_workers, room))]
        return [c.value for c in self._asked]

    def _tell_one(self, j, fitness):
        self.optimizer.tell(self._asked[j], -fitness)  # nevergrad minimises

    def _recommendation(self):
        return self.optimizer.recommend().value

    def settings(self):
        return {**super().settings(), "optimizer": self.name, "population": self.population,
                "num_workers": self.population or 1, "deterministic": not self.problem.noisy,
                "nevergrad": self.ng.__version__}


class RandomSearch(_Baseline):
    """Candidates drawn uniformly in the box, from the method's stream (``numpy.random.default_rng``);
    reports the best estimate (it has no model to recommend from), whatever ``pick``."""

    method = RANDOM
    _tells = False

    def _start(self, budget):
        self.rng = np.random.default_rng(self._stream)

    def _ask(self, room):
        return self.rng.uniform(self.lower, self.upper, size=(min(RANDOM_BATCH, room), self.lower.size))


def make_baseline(method, problem, seed=0, trajectories=1, retest_trajectories=500, population=None,
                  sigma=DEFAULT_SIGMA, pick=DEFAULT_PICK, swarm_size=25, personal_best="reestimate"):
    """The baseline ``method`` (``cmaes``, ``random``, ``nevergrad:NAME``) on ``problem``; ``ValueError``
    on a bad name or setting, :class:`MissingExtra` if its library is not installed."""
    common = dict(seed=seed, trajectories=trajectories, retest_trajectories=retest_trajectories,
                  swarm_size=swarm_size, personal_best=personal_best, pick=pick)
    if method == CMAES:
        return CMAESearch(problem, sigma=sigma, population=population, **common)
    if method.startswith(NEVERGRAD):
        return NevergradSearch(problem, name=method[len(NEVERGRAD):], population=population, **common)
    if method == RANDOM:
        if population is not None:
            raise ValueError("random search has no population (--population applies to cmaes and nevergrad)")
        return RandomSearch(problem, **common)
    raise ValueError(f"{method!r} is not a baseline")
