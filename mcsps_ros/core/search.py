"""Monte-Carlo Swarm Policy Search: a swarm, an evaluator and the re-test of the best.

:class:`MonteCarloEvaluator` estimates equation (4) with M fresh
trajectories per parameter vector through the compiled kernels and counts
the trajectories it uses. :class:`MonteCarloSwarmPolicySearch` drives a
:class:`~mcsps_ros.core.swarm.ParticleSwarm` with any evaluator of that shape
(``evaluate(positions) -> fitness`` plus ``trajectories_used``) and, after
each sweep, re-tests the swarm's best on fresh trajectories of its own
stream, for reporting only. :meth:`MonteCarloSwarmPolicySearch.final_selection`
optionally picks, after the run, the best of the personal bests that tie with
(or are close to) the swarm's best, on fresh trajectories of the re-test stream.

Seeds: the run seed feeds a ``numpy.random.SeedSequence`` whose three
children give the swarm's generator, the training rollout key and the
re-test rollout key.
"""

import inspect
import time
from dataclasses import asdict, dataclass
from typing import Optional

import numpy as np

from .rng import rollout_key
from .swarm import ParticleSwarm, StateError, _describe, _StateFields


def seed_streams(seed):
    """``(swarm SeedSequence, training rollout key, re-test rollout key)`` of a run seed.

    ``seed`` is an int (or anything ``numpy.random.SeedSequence`` takes) or a
    ``SeedSequence`` itself, e.g. one child of a multi-trial run's sequence.
    """
    root = seed if isinstance(seed, np.random.SeedSequence) else np.random.SeedSequence(seed)
    swarm_seq, train_seq, retest_seq = root.spawn(3)
    return swarm_seq, rollout_key(train_seq), rollout_key(retest_seq)


# Look-ahead rule (default_ahead): episodes a round should reach, and the most particles asked at once, on noisy
# problems.
AHEAD_EPISODES = 32
AHEAD_MAX_NOISY = 4


def default_ahead(problem, trajectories=1, size=25, update="asynchronous", personal_best="reestimate", runs=1):
    """Particles a swarm search asks for at once (:meth:`ParticleSwarm.ask`'s ``ahead``) when not told.

    ``runs``: searches whose requests share one rollout call (a lockstep group). The history is the
    same for any value; this picks a batch worth its waste. Deterministic problems (the acrobot): the
    whole sweep, since a chain breaks only when a particle's neighbourhood gets a new best (1-6 % of rows
    wasted). Noisy ones: enough particles per run to give the call :data:`AHEAD_EPISODES` episodes, at
    most :data:`AHEAD_MAX_NOISY`, since each re-estimate of a personal best can move the neighbourhood's
    best (8 % of rows wasted at 4 on the pendulum, 25 % at 8). Synchronous sweeps ask for all at once: 1.
    """
    if update != "asynchronous":
        return 1
    if not problem.noisy:
        return int(size)
    episodes = runs * trajectories * (1 if personal_best == "keep" else 2)
    return max(1, min(AHEAD_MAX_NOISY, -(-AHEAD_EPISODES // episodes)))


def _at_least_one(value, name):
    if int(value) != value or int(value) < 1:
        raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
    return int(value)


@dataclass
class RolloutRequest:
    """Episodes a run needs next: ``episodes[p, m]`` with policy ``params[p]`` under rollout ``key``.

    What :meth:`Problem.rollout` takes, as data, so that the run that asks
    need not be the one that runs it: a lockstep driver
    (:mod:`mcsps_ros.core.lockstep`) serves the requests of many runs in one call.
    """

    params: np.ndarray     # (P, D) float64, checked
    episodes: np.ndarray   # (P, M) int64, global episode indices
    key: int               # the asking run's rollout key
    record: bool = False   # whether per-step arrays are wanted
    cutoffs: Optional[np.ndarray] = None  # (P,): the fitness a row must exceed to matter (Problem.rollout)


def serve(problem, request):
    """The :class:`~mcsps_ros.core.problems.Rollouts` of ``request``, run in this process by ``problem``."""
    return problem.rollout(request.params, request.episodes, request.key, record=request.record,
                           cutoffs=request.cutoffs)


def drive(requests, problem):
    """Run a request generator to its end, serving each request alone; return the generator's value.

    ``requests`` yields :class:`RolloutRequest` objects and is sent their
    rollouts (the protocol of :meth:`MonteCarloSwarmPolicySearch.requests`).
    """
    try:
        request = next(requests)
        while True:
            request = requests.send(serve(problem, request))
    except StopIteration as stop:
        return stop.value


# Constructor options that an object keeps under another name (``fitness`` is the problem's method).
OPTION_ATTRIBUTES = {"fitness": "fitness_mode"}


def _json_value(value):
    """``value`` (numbers, strings, numpy arrays, tuples of them) as plain JSON data."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (tuple, list)):
        return [_json_value(v) for v in value]
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.floating):
        return float(value)
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    raise TypeError(f"option value {value!r} has no JSON form")


def problem_options(problem):
    """Every constructor option of ``problem`` and of its policy, as in force: ``{"problem.<option>": value}``.

    The option names come from the two constructors' signatures and the values from the objects (the
    problem first, then its policy; :data:`OPTION_ATTRIBUTES` maps the few kept under another name), so a
    new option is covered as soon as it exists: one that neither object keeps is an ``AttributeError``
    here (a test builds every benchmark's configuration), never a checkpoint that cannot tell it apart.
    """
    out = {}
    sources = (problem, problem.policy)
    for owner in sources:
        for name, parameter in inspect.signature(type(owner).__init__).parameters.items():
            if name == "self" or parameter.kind in (parameter.VAR_POSITIONAL, parameter.VAR_KEYWORD):
                continue
            key = f"problem.{name}"
            if key in out:
                continue
            attribute = OPTION_ATTRIBUTES.get(name, name)
            for source in sources:
                value = getattr(source, attribute, None)
                if value is not None and not callable(value):
                    out[key] = _json_value(value)
                    break
            else:
                raise AttributeError(f"{type(owner).__name__} option {name!r} is kept neither on the problem nor "
                                     f"on its policy, so a checkpoint cannot check it")
    return dict(sorted(out.items()))


class MonteCarloEvaluator:
    """Fitness of parameter vectors as the mean over ``trajectories`` fresh episodes (equation 4).

    Episodes are numbered globally from ``first_episode`` in the order they
    are requested, so the same sequence of requests with the same ``key``
    gives the same estimates however it is batched.
    """

    def __init__(self, problem, trajectories=1, key=0, first_episode=0):
        self.problem = problem
        self.trajectories = _at_least_one(trajectories, "trajectories per estimate (M)")
        self.key = int(key)
        self.next_episode = int(first_episode)
        self.trajectories_used = 0
        self._last_per_row = self.trajectories if problem.noisy else 1  # episodes per row of the latest request

    def _next_episodes(self, n_policies, per_policy):
        count = n_policies * per_policy
        episodes = np.arange(self.next_episode, self.next_episode + count, dtype=np.int64)
        self.next_episode += count
        return episodes.reshape(n_policies, per_policy)

    def request(self, positions, per_policy=None, record=False, cutoffs=None):
        """The :class:`RolloutRequest` of ``per_policy`` (default M) fresh episodes per row of ``positions``.

        Allocates the episodes and counts them in ``trajectories_used``, as
        running them would: whoever serves the request, the numbering and
        the count are this evaluator's (an episode stopped at its cutoff
        counts as one trajectory too).
        """
        params = self.problem.check_parameters(positions)
        per_policy = self.trajectories if per_policy is None else per_policy
        # A deterministic problem needs one trajectory whatever M says.
        used = per_policy if self.problem.noisy else 1
        episodes = self._next_episodes(params.shape[0], used)
        self.trajectories_used += params.shape[0] * used
        self._last_per_row = used
        return RolloutRequest(params, episodes, self.key, record, cutoffs)

    def release(self, rows):
        """Hand back the episodes of the last ``rows`` rows of the latest request, unused (a swarm's look-ahead).

        The next request gets them, and they leave ``trajectories_used``: as if they had never been asked for.
        """
        count = int(rows) * self._last_per_row
        self.next_episode -= count
        self.trajectories_used -= count

    def rollouts(self, positions, per_policy=None, record=False):
        """Rollouts of ``per_policy`` (default M) fresh episodes for each row of ``positions``."""
        return serve(self.problem, self.request(positions, per_policy, record))

    def __call__(self, positions):
        return self.problem.fitness(self.rollouts(positions))


@dataclass
class IterationRecord:
    """One line of a run's history (``iteration`` 0 is the initial swarm)."""

    iteration: int
    best_estimate: float      # stored fitness estimate of the swarm's best
    best_metric: float        # mean metric of the best over the re-test trajectories
    trajectories_used: int    # cumulative, training only (re-tests not counted)
    best_index: int
    seconds: float            # wall time of this iteration, re-test included

    def as_dict(self):
        return asdict(self)


RECORD_FIELDS = ("iteration", "best_estimate", "best_metric", "trajectories_used", "best_index", "seconds")


def record_dict(record):
    """``record.as_dict()``, without ``dataclasses.asdict``'s deep copy (checkpoints convert whole histories)."""
    return {name: getattr(record, name) for name in RECORD_FIELDS}


# Final selection: at most this many personal bests are re-tested (ranked by stored estimate), in at
# most this many rounds of fresh re-test trajectories each.
SELECTION_CANDIDATES = 8
SELECTION_ROUNDS = 4


@dataclass
class FinalSelection:
    """The outcome of :meth:`MonteCarloSwarmPolicySearch.final_selection`.

    ``fitness`` and ``selection_metric`` are the chosen candidate's means over
    all its selection trajectories (equation 4 and the reported metric); being
    the best of several noisy means, they are optimistic. ``metric`` is its mean
    metric over ``confirm_trajectories`` further fresh trajectories, an
    unbiased figure comparable with the per-iteration re-test.
    """

    index: int                # particle whose personal best was chosen
    position: np.ndarray
    estimate: float           # its stored estimate (what the swarm believed)
    fitness: float            # mean fitness over the selection trajectories
    selection_metric: float   # mean metric over the same trajectories
    metric: float             # mean metric over the confirmation trajectories
    candidates: list          # particle indices re-tested, best stored estimate first
    candidate_fitness: list   # their mean fitness over the first round's trajectories
    rounds: int               # rounds of the race run
    trajectories_used: int    # selection + confirmation trajectories run (not training, not re-test)

    def as_dict(self):
        d = asdict(self)
        d["position"] = self.position.tolist()
        return d

    def choice(self):
        """Which particle won and how many tied personal bests raced, as the log lines say it:
        ``particle 17, the only candidate`` or ``particle 17 of 3 candidates``."""
        n = len(self.candidates)
        return f"particle {self.index}, the only candidate" if n == 1 else f"particle {self.index} of {n} candidates"


class _Race:
    """The rounds of :meth:`MonteCarloSwarmPolicySearch.final_selection`, running only the episodes that decide them.

    The rule: after round r, of the candidates left, those whose mean fitness over rounds 1..r equals
    the best such mean stay; the race ends with one left or after ``rounds`` rounds; the first left wins.
    Every candidate runs round 1 (its fitness is reported). If one then reaches the problem's
    ``max_fitness`` (the pendulum's 0: every episode balanced), the candidates left after round r are
    exactly those at that mean in every round so far, in their order. So only the first of them and
    whether there is a second decide the race: candidates are run in order, each only until it falls
    behind, until two are found (one in the last round). Those not yet run in a round run it later, on
    the same episodes, if the ones ahead fall behind; once nobody is left at ``max_fitness``, every
    candidate left runs every round. The winner, its sums and the rounds are those of running every
    candidate every round, bit for bit (an episode's result does not depend on its batch); fewer
    trajectories run.
    """

    def __init__(self, search, candidates, per, rounds):
        self.problem, self.retester = search.problem, search.retester
        self.positions = search.swarm.best_positions[candidates]
        self.per, self.rounds = per, rounds
        n = len(candidates)
        self.fitness_sum = np.zeros(n)
        self.metric_sum = np.zeros(n)
        self.done = np.zeros(n, dtype=np.int64)  # rounds run, per candidate
        self.fell = np.zeros(n, dtype=np.int64)  # the round a candidate fell below max_fitness (0: not yet)
        self.episodes = []  # each round's (1, per) re-test episodes, drawn when the round starts
        self.used = 0
        self.first_round = None

    def _run_to(self, ks, r):
        # Candidates ks up to round r, one round at a time: their sums add in round order.
        ks = np.asarray(ks, dtype=np.int64)
        for q in range(int(self.done[ks].min()), r):
            behind = ks[self.done[ks] == q]
            rollouts = self.problem.rollout(self.positions[behind], np.repeat(self.episodes[q], behind.size, axis=0),
                                            self.retester.key)
            self.fitness_sum[behind] += self.problem.fitness(rollouts) * self.per
            self.metric_sum[behind] += self.problem.metric(rollouts) * self.per
            self.done[behind] = q + 1
            self.used += behind.size * self.per

    def _mean(self, ks, r):
        return self.fitness_sum[ks] / (r * self.per)

    def _at_top(self, pool, r, top, wanted):
        """The first ``wanted`` of ``pool`` at mean ``top`` in every round up to ``r``, and ``pool`` without
        those that fell below it (each run only until it does)."""
        found = []
        for i, k in enumerate(pool):
            if len(found) == wanted:
                return found, np.concatenate((found, pool[i:])).astype(np.int64)
            while self.done[k] < r:
                self._run_to([k], self.done[k] + 1)
                mean = self._mean(k, self.done[k])
                if mean > top:
                    raise RuntimeError(f"{self.problem.name}: a mean fitness {mean} above max_fitness {top}")
                if mean != top:
                    self.fell[k] = self.done[k]
                    break
            else:
                found.append(k)
        return found, np.array(found, dtype=np.int64)

    def run(self):
        """``(winner's index in candidates, rounds run, fitness sums, metric sums)``."""
        everyone = np.arange(len(self.positions))
        self.episodes.append(self.retester._next_episodes(1, self.per))
        self._run_to(everyone, 1)
        self.first_round = [float(v) for v in self.fitness_sum / self.per]
        mean = self._mean(everyone, 1)
        alive = everyone[mean == mean.max()]  # order kept: ties stay in stored-estimate order
        top = self.problem.max_fitness
        lazy = top is not None and mean.max() == top
        r = 1
        while alive.size > 1 and r < self.rounds:
            r += 1
            self.episodes.append(self.retester._next_episodes(1, self.per))
            if lazy:
                start = alive
                found, alive = self._at_top(start, r, top, 1 if r == self.rounds else 2)
                if found:
                    continue  # alive[0] leads; one found (all of the pool run) ends the race
                # Nobody at top after round r: those left after round r - 1 fell in round r, so have run it.
                alive = start[self.fell[start] == r]
                lazy = False
            else:
                self._run_to(alive, r)
            mean = self._mean(alive, r)
            alive = alive[mean == mean.max()]
        return int(alive[0]), r, self.fitness_sum, self.metric_sum


class MonteCarloSwarmPolicySearch:
    """MCSPS on one problem: ``run(iterations)`` returns the history.

    ``seed`` as for :func:`seed_streams`. ``swarm_options`` go to :class:`ParticleSwarm` (size, topology, update,
    personal_best, ...). ``evaluator`` replaces the in-process
    :class:`MonteCarloEvaluator` (the ROS evaluator uses this). ``ahead``: particles asked for at once
    (:meth:`ParticleSwarm.ask`; the in-process evaluator only, the ROS one is asked one at a time): the
    same history for any value, larger rollout batches and fewer of them for more (a round of
    :mod:`mcsps_ros.core.lockstep` then holds up to ``ahead`` particles of each trial), at the price of
    the rows a broken chain wastes; default :func:`default_ahead` of this one search. ``prune`` (in-process
    evaluator, problems with ``uses_cutoffs``: the acrobot): each new position's episode stops once it can no
    longer beat the personal best it competes with (:meth:`ParticleSwarm.cutoffs`); the same history, fewer
    steps.
    """

    def __init__(self, problem, seed=0, trajectories=1, retest_trajectories=500, evaluator=None, ahead=None,
                 prune=True, **swarm_options):
        self.problem = problem
        self.seed = seed
        self.retest_trajectories = _at_least_one(retest_trajectories, "retest trajectories")
        swarm_seq, train_key, retest_key = seed_streams(seed)
        self.evaluator = evaluator or MonteCarloEvaluator(problem, trajectories, train_key)
        self.retester = MonteCarloEvaluator(problem, self.retest_trajectories, retest_key)
        self.swarm = ParticleSwarm(problem.n_parameters, problem.bounds, seed=np.random.default_rng(swarm_seq),
                                   noisy=problem.noisy, **swarm_options)
        sw = self.swarm
        if ahead is None:
            ahead = default_ahead(problem, trajectories, sw.size, sw.update, sw.personal_best)
        self.ahead = _at_least_one(ahead, "ahead (particles asked at once)")
        self.prune = bool(prune) and problem.uses_cutoffs
        self.history = []
        self.selection = None  # the FinalSelection, once final_selection() has run
        self.selection_trajectories_used = 0
        self._retested = None  # (position, metric) of the last re-test, reused while the best is unchanged

    def best(self):
        """``(position, stored estimate)`` of the swarm's best."""
        _, position, estimate = self.swarm.best()
        return position, estimate

    def retest(self, position):
        """Mean metric of ``position`` over the re-test trajectories (a separate random stream)."""
        return drive(self._retest_requests(position), self.problem)

    def _retest_requests(self, position):
        # Request generator of retest(): no request while the best is the one re-tested last.
        if self._retested is not None and np.array_equal(self._retested[0], position):
            return self._retested[1]
        rollouts = yield self.retester.request(position)
        metric = float(self.problem.metric(rollouts)[0])
        self._retested = (position.copy(), metric)
        return metric

    @property
    def _in_process(self):
        # Training rollouts can be handed out as requests only when this process's problem runs them
        # (the ROS evaluator is a MonteCarloEvaluator over the nodes: it evaluates itself).
        return isinstance(self.evaluator, MonteCarloEvaluator) and self.evaluator.problem is self.problem

    def step_requests(self):
        """:meth:`step` as a request generator: yields each :class:`RolloutRequest`, is sent its rollouts.

        Yields the swarm's asks in order (asynchronous: one particle, with its
        personal best when re-estimated, per request), then the re-test of
        the best unless it is the one re-tested last; returns the record.
        With an evaluator of its own (not the in-process one) the training
        estimates come from it directly and only the re-test is yielded.
        ``drive(search.step_requests(), search.problem)`` is :meth:`step`.
        """
        start = time.perf_counter()
        swarm = self.swarm
        target = swarm.iteration + 1 if swarm.initialised else 0
        in_process = self._in_process
        while not swarm.initialised or swarm.iteration < target:  # ParticleSwarm.run_iteration's loop
            if in_process:
                positions = swarm.ask(self.ahead)
                cutoffs = swarm.cutoffs() if self.prune else None
                fitness = self.problem.fitness((yield self.evaluator.request(positions, cutoffs=cutoffs)))
                self.evaluator.release(len(positions) - swarm.tell(fitness))
            else:
                swarm.tell(self.evaluator(swarm.ask()))
        index, position, estimate = swarm.best()
        metric = yield from self._retest_requests(position)
        record = IterationRecord(swarm.iteration, estimate, metric, self.evaluator.trajectories_used, index,
                                 time.perf_counter() - start)
        self.history.append(record)
        return record

    def step(self):
        """Initialise (first call) or run one sweep; re-test the best; return its record."""
        return drive(self.step_requests(), self.problem)

    def selection_candidates(self, tolerance=None, max_candidates=SELECTION_CANDIDATES):
        """Particles whose personal best is "close to" the swarm's best, best stored estimate first.

        Close to: stored estimate >= (best stored estimate) - ``tolerance``, in
        fitness units (default: the problem's ``selection_tolerance``: pendulum
        per-step fitness 1e-3, i.e. one trajectory falling at step 1000 or later
        counts as a tie with 0; pendulum sum fitness and acrobot 0, ties only;
        mountain car 2 steps). At most ``max_candidates``, ranked by stored
        estimate, ties by particle index, so the swarm's best comes first.
        """
        tolerance = self.problem.selection_tolerance if tolerance is None else float(tolerance)
        if not (np.isfinite(tolerance) and tolerance >= 0):
            raise ValueError(f"selection tolerance must be a finite number >= 0, got {tolerance!r}")
        max_candidates = _at_least_one(max_candidates, "selection candidates")
        f = self.swarm.best_fitness
        order = np.lexsort((np.arange(f.size), -f))  # descending estimate, then ascending index
        close = order[f[order] >= f[order[0]] - tolerance]
        return [int(k) for k in close[:max_candidates]]

    def final_selection(self, tolerance=None, max_candidates=SELECTION_CANDIDATES, trajectories=None,
                        confirm_trajectories=None, rounds=SELECTION_ROUNDS):
        """Re-test the personal bests close to the swarm's best and return the best of them.

        With M = 1 many personal bests store the maximal estimate (a single
        3000-step pendulum trajectory scores 0), so the swarm's best is one of
        several ties. The candidates of :meth:`selection_candidates` race: each
        round gives every remaining candidate the same ``trajectories``
        (default: the re-test count) fresh episodes of the re-test stream
        (common random numbers: no candidate wins on luckier start states);
        after it, only those whose mean fitness (equation 4) over all their
        rounds equals the best such mean stay. The race ends when one is left
        or after ``rounds`` rounds (default 4); the first remaining candidate
        (best stored estimate, then lowest index) wins. So perfect-looking
        policies are compared on up to ``rounds x trajectories`` episodes,
        while clearly worse ones drop out after the first round. After the
        first round only the episodes that decide the race run (:class:`_Race`:
        with the pendulum's known best fitness, mostly the leader and one
        runner-up); the outcome is that of running them all. The winner is
        then re-tested on ``confirm_trajectories`` (default: the re-test
        count) further fresh episodes, an unbiased figure. Episodes follow
        those the run's re-tests used, so the same seed and history give the
        same choice. Uses no training trajectory and changes neither the swarm
        nor its history; the trajectories are counted in
        ``selection_trajectories_used`` only. Deterministic problems need one
        trajectory per candidate. Returns a :class:`FinalSelection`.
        """
        if not self.swarm.initialised:
            raise RuntimeError("final_selection() needs an initialised swarm: run the search first")
        per = self.retest_trajectories if trajectories is None else _at_least_one(trajectories,
                                                                                   "selection trajectories")
        confirm = (self.retest_trajectories if confirm_trajectories is None
                   else _at_least_one(confirm_trajectories, "confirmation trajectories"))
        rounds = _at_least_one(rounds, "selection rounds")
        candidates = self.selection_candidates(tolerance, max_candidates)
        if not self.problem.noisy:
            per, confirm, rounds = 1, 1, 1  # deterministic: one trajectory is the exact value
        race = _Race(self, candidates, per, rounds)
        pick, done_rounds, fitness_sum, metric_sum = race.run()
        first_round, used = race.first_round, race.used
        chosen = candidates[pick]
        position = self.swarm.best_positions[chosen].copy()
        confirmed = self.problem.rollout(position, self.retester._next_episodes(1, confirm), self.retester.key)
        used += confirm
        self.selection_trajectories_used += used
        n = done_rounds * per
        self.selection = FinalSelection(
            chosen, position, float(self.swarm.best_fitness[chosen]), float(fitness_sum[pick] / n),
            float(metric_sum[pick] / n), float(self.problem.metric(confirmed)[0]), candidates, first_round,
            done_rounds, used)
        return self.selection

    def run(self, iterations, callback=None):
        """Initialise and run ``iterations`` sweeps; ``callback(record)`` after each (stop by returning False)."""
        return drive(self.requests(iterations, callback), self.problem)

    def requests(self, iterations, callback=None):
        """:meth:`run` as a request generator (see :meth:`step_requests`); returns the history.

        ``drive(search.requests(n, cb), search.problem)`` is ``search.run(n, cb)``;
        :func:`mcsps_ros.core.lockstep.run_lockstep` serves many such generators together.
        """
        if int(iterations) < 0:
            raise ValueError(f"iterations must be >= 0, got {iterations}")
        target = int(iterations)
        while not self.swarm.initialised or self.swarm.iteration < target:
            record = yield from self.step_requests()
            if callback is not None and callback(record) is False:
                break
        return self.history

    # -- checkpoints: a run stopped between iterations and continued bit for bit ------------------------
    def configuration(self):
        """What a checkpoint must share with this search to continue it (JSON-able, compared field by field).

        The benchmark, the seed, M, the re-test size, every swarm setting and every option of the problem
        and its policy (:func:`problem_options`: read from the objects, so none can be left out). The
        evaluator's kind is not in it: the batch and the ros evaluator give the same history by design,
        so a checkpoint of one may be continued on the other; nor are ``ahead`` and ``prune``, which change
        no result.
        """
        sw = self.swarm
        seed = self.seed
        if isinstance(seed, np.random.SeedSequence):
            entropy = seed.entropy
            seed = {"entropy": [int(e) for e in entropy] if isinstance(entropy, (list, tuple, np.ndarray))
                    else int(entropy), "spawn_key": [int(k) for k in seed.spawn_key]}
        elif isinstance(seed, (int, np.integer)):
            seed = int(seed)
        return {
            "benchmark": self.problem.name,
            "seed": seed,
            "trajectories": self.evaluator.trajectories,
            "retest_trajectories": self.retest_trajectories,
            **problem_options(self.problem),
            "swarm.size": sw.size,
            "swarm.topology": sw.topology.name,
            "swarm.update": sw.update,
            "swarm.personal_best": sw.personal_best,
            "swarm.noisy": sw.noisy,
            "swarm.inertia": sw.inertia,
            "swarm.cognitive": sw.cognitive,
            "swarm.social": sw.social,
            "swarm.lower": sw.lower.tolist(),
            "swarm.upper": sw.upper.tolist(),
        }

    def state(self, with_history=True):
        """Everything the next iteration depends on, as plain data; only between two iterations.

        The swarm (arrays, counters, generator), the training evaluator's next episode and trajectory
        count, the re-tester's, its cached last re-test (it decides whether the next re-test uses
        episodes) and the history. Restored with :meth:`restore` into a search built with the same
        :meth:`configuration`, the run continues with the bits an uninterrupted run has.
        ``with_history=False`` leaves the history out (``None``), for a snapshot taken every iteration.
        """
        sw = self.swarm
        if sw._pending is not None or sw._cursor != 0:
            raise RuntimeError("a search state is taken between iterations only (the swarm is mid-sweep)")
        return {
            "swarm": sw.state(),
            "evaluator": {"next_episode": self.evaluator.next_episode,
                          "trajectories_used": self.evaluator.trajectories_used},
            "retester": {"next_episode": self.retester.next_episode,
                         "trajectories_used": self.retester.trajectories_used},
            "retested": None if self._retested is None else {"position": self._retested[0].tolist(),
                                                             "metric": self._retested[1]},
            "history": [record_dict(r) for r in self.history] if with_history else None,
        }

    def restore(self, state):
        """Continue from a :meth:`state`; a ``ValueError`` (:class:`~.swarm.StateError`) naming the field
        (``state.history[3].best_metric``, ``state.swarm.pending[0]``...) if it does not fit this search.

        Every field is checked before anything changes, so a refused state leaves the search as it was.
        """
        top = _StateFields(state, "state")
        records = top.get("history")
        if not isinstance(records, list):
            raise StateError(f"state.history must be a list of iteration records, got {_describe(records)}")
        history = []
        for k, r in enumerate(records):
            f = _StateFields(r, f"state.history[{k}]")
            iteration = f.integer("iteration", k, k)  # the history of a run is whole, from iteration 0
            history.append(IterationRecord(iteration, f.number("best_estimate"), f.number("best_metric"),
                                           f.integer("trajectories_used", 0),
                                           f.integer("best_index", 0, self.swarm.size - 1),
                                           f.number("seconds", 0.0)))
        retested = top.get("retested")
        if retested is not None:
            f = _StateFields(retested, "state.retested")
            position = f.array("position", (self.swarm.dimension,), self.swarm.lower, self.swarm.upper)
            retested = (position, f.number("metric"))
        counters = []
        for name, evaluator in (("evaluator", self.evaluator), ("retester", self.retester)):
            f = _StateFields(top.get(name), f"state.{name}")
            counters.append((evaluator, f.integer("next_episode", 0), f.integer("trajectories_used", 0)))
        swarm = top.get("swarm")
        fields = _StateFields(swarm, "state.swarm")
        swarm_iteration, initialised = fields.integer("iteration", 0), fields.boolean("initialised")
        # One record per iteration done: 0 (the initial swarm) .. the swarm's iteration.
        if len(history) != (swarm_iteration + 1 if initialised else 0):
            raise StateError(f"state.history holds {len(history)} iterations, state.swarm is "
                             + (f"at iteration {swarm_iteration}" if initialised else "not initialised"))
        self.swarm.restore(swarm, "state.swarm")  # last check that can fail: nothing is changed before it
        for evaluator, next_episode, used in counters:
            evaluator.next_episode, evaluator.trajectories_used = next_episode, used
        self._retested = retested
        self.history = history
