"""Particle swarm of the paper (section 2), separated from evaluation by ask/tell.

The swarm never runs an episode. ``ask()`` returns the parameter vectors
whose fitness it needs next and ``tell(fitness)`` hands the estimates back;
the caller decides how to estimate them (in-process compiled rollouts, or
through ROS nodes). Asynchronous sweeps ask for one particle at a time, so
every move sees the estimates told before it, as the paper requires.

Looking ahead (``ask(ahead=d)``, asynchronous sweeps): the next d particles
are moved at once, each as if the estimates before it in the chain change
nothing it reads (its neighbourhood's best and that best's position).
``tell`` then takes the chain in order and keeps a particle only while that
holds; the first that would have moved otherwise, and all after it, are
undone (positions and generator), to be asked again. So the swarm's history
is the one-at-a-time history bit for bit, whatever d; the rows told but not
kept are the price (``tell`` returns how many rows it used): few on the
deterministic acrobot, more on the pendulum, whose re-estimates move the
stored estimates at every step (docs/kernels.md, "Asking a sweep ahead").

Defaults (``docs/algorithm.md``): 25 particles on a 5 x 5 von
Neumann torus, Clerc-Kennedy constriction (w = 0.729844, c1 = c2 = 1.496180),
zero initial velocity, uniform initial positions, confinement to the box,
asynchronous updates, and re-estimation of the personal best on noisy
problems. Fitness is maximised.
"""

import math

import numpy as np
from numba import njit

INERTIA = 0.729844
ACCELERATION = 1.496180
UPDATES = ("asynchronous", "synchronous")
PERSONAL_BEST_MODES = ("reestimate", "keep", "average")


class Topology:
    """Informant sets: ``informants[k]`` is a sorted int array including k itself."""

    name = ""

    def __init__(self, informants):
        self.informants = [np.array(sorted(set(int(j) for j in s)), dtype=np.int64) for s in informants]
        self.size = len(self.informants)


class VonNeumannTopology(Topology):
    """``rows x cols`` torus; particle k = cols r + c informs itself and its 4 grid neighbours."""

    name = "von_neumann"

    def __init__(self, rows=5, cols=5):
        if rows < 1 or cols < 1:
            raise ValueError(f"von Neumann grid needs rows, cols >= 1, got {rows} x {cols}")
        self.rows, self.cols = rows, cols
        super().__init__([
            {cols * r + c, cols * ((r - 1) % rows) + c, cols * ((r + 1) % rows) + c,
             cols * r + (c - 1) % cols, cols * r + (c + 1) % cols}
            for r in range(rows) for c in range(cols)])

    @classmethod
    def for_size(cls, size):
        """The most nearly square grid of ``size`` particles (5 x 5 for 25)."""
        rows = max(r for r in range(1, int(math.isqrt(size)) + 1) if size % r == 0)
        return cls(rows, size // rows)


class RingTopology(Topology):
    """Ring: particle k informs itself and the ``radius`` particles on each side."""

    name = "ring"

    def __init__(self, size, radius=1):
        super().__init__([{(k + d) % size for d in range(-radius, radius + 1)} for k in range(size)])


class GlobalBestTopology(Topology):
    """Every particle informs every other (gbest PSO)."""

    name = "global"

    def __init__(self, size):
        super().__init__([range(size)] * size)


def make_topology(name, size):
    """Topology ``name`` ("von_neumann", "ring", "global") for ``size`` particles."""
    if name == "von_neumann":
        return VonNeumannTopology.for_size(size)
    if name == "ring":
        return RingTopology(size)
    if name == "global":
        return GlobalBestTopology(size)
    raise ValueError(f"unknown topology {name!r}; choose von_neumann, ring or global")


def constricted_move(x, v, best, local_best, r1, r2, lower, upper, inertia=INERTIA, c1=ACCELERATION,
                     c2=ACCELERATION):
    """Equation (5) then confinement; returns the new ``(x, v)``.

    v <- w v + c1 r1 (b - x) + c2 r2 (l - x); x <- x + v; a component that
    leaves [lower, upper] is set to the bound and its velocity to 0. The
    swarm moves its particles with ``_move_row``, this function compiled and
    in place, the same bits (tested).
    """
    v = inertia * v + c1 * r1 * (best - x) + c2 * r2 * (local_best - x)
    x = x + v
    out = (x < lower) | (x > upper)
    x = np.clip(x, lower, upper)
    v = np.where(out, 0.0, v)
    return x, v


@njit(cache=True)
def _move_row(positions, velocities, best_positions, i, l, r1, r2, lower, upper, inertia, c1, c2):
    # constricted_move of particle i towards local best l, in place: the same operations in the same
    # order, one component at a time (the swarm moves one particle per ask: numpy's per-call overhead
    # on 30-257 components was most of the swarm's time).
    for k in range(positions.shape[1]):
        x = positions[i, k]
        v = (inertia * velocities[i, k] + c1 * r1[k] * (best_positions[i, k] - x)
             + c2 * r2[k] * (best_positions[l, k] - x))
        x = x + v
        if x < lower[k]:
            x = lower[k]
            v = 0.0
        elif x > upper[k]:
            x = upper[k]
            v = 0.0
        positions[i, k] = x
        velocities[i, k] = v


@njit(cache=True)
def _best_informant(best_fitness, informants):
    # np.argmax over the informants' estimates: the first maximum (informants are sorted: lowest index).
    k = informants[0]
    for j in range(1, informants.shape[0]):
        if best_fitness[informants[j]] > best_fitness[k]:
            k = informants[j]
    return k


class ParticleSwarm:
    """Monte-Carlo particle swarm with an ask/tell interface.

    Parameters
    ----------
    dimension : number of policy parameters D.
    bounds : (lower, upper) of the search box, scalars or length-D arrays.
    seed : int, ``numpy.random.SeedSequence`` or ``numpy.random.Generator``
        for the initial positions and the r1, r2 draws.
    size : number of particles S (25).
    topology : a :class:`Topology` or its name ("von_neumann", "ring", "global").
    update : "asynchronous" (paper) or "synchronous" (all move, then all are scored).
    personal_best : on noisy problems, what happens to the stored estimate of
        b_i when particle i is scored: "reestimate" (paper: replaced by a
        fresh estimate), "keep" (never re-estimated; the estimate it was
        accepted with stays) or "average" (each fresh estimate is pooled with
        all earlier ones of that position, after the authors' 2015 code, which
        reports the mean of a position's samples).
    noisy : False for deterministic problems (no re-estimation at all).
    """

    def __init__(self, dimension, bounds, seed=0, size=25, topology="von_neumann", update="asynchronous",
                 personal_best="reestimate", noisy=True, inertia=INERTIA, cognitive=ACCELERATION,
                 social=ACCELERATION):
        if int(dimension) < 1:
            raise ValueError(f"swarm dimension must be >= 1, got {dimension}")
        if int(size) < 1:
            raise ValueError(f"swarm size must be >= 1, got {size}")
        if update not in UPDATES:
            raise ValueError(f"unknown swarm update {update!r}; choose one of {UPDATES}")
        if personal_best not in PERSONAL_BEST_MODES:
            raise ValueError(f"unknown personal_best mode {personal_best!r}; choose one of {PERSONAL_BEST_MODES}")
        for name, value in (("inertia", inertia), ("cognitive", cognitive), ("social", social)):
            if not math.isfinite(value):
                raise ValueError(f"swarm {name} must be finite, got {value}")
        self.dimension, self.size = int(dimension), int(size)
        self.lower = np.broadcast_to(np.asarray(bounds[0], dtype=np.float64), (self.dimension,)).copy()
        self.upper = np.broadcast_to(np.asarray(bounds[1], dtype=np.float64), (self.dimension,)).copy()
        if not (np.all(np.isfinite(self.lower)) and np.all(np.isfinite(self.upper))
                and np.all(self.lower < self.upper)):
            raise ValueError(f"swarm bounds must be finite with lower < upper, got {bounds!r}")
        self.topology = make_topology(topology, self.size) if isinstance(topology, str) else topology
        if self.topology.size != self.size:
            raise ValueError(f"topology has {self.topology.size} particles, swarm has {self.size}")
        self.update, self.personal_best, self.noisy = update, personal_best, bool(noisy)
        self.inertia, self.cognitive, self.social = float(inertia), float(cognitive), float(social)
        self.rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)

        self.positions = self.rng.uniform(self.lower, self.upper, (self.size, self.dimension))
        self.velocities = np.zeros((self.size, self.dimension))
        self.best_positions = self.positions.copy()
        self.best_fitness = np.full(self.size, -np.inf)
        self.best_samples = np.zeros(self.size, dtype=np.int64)  # estimates pooled in best_fitness
        self.iteration = 0          # completed sweeps; 0 until initialised, then sweeps done
        self.initialised = False
        self.evaluations = 0        # fitness estimates told so far
        self._cursor = 0            # next particle of an asynchronous sweep
        self._pending = None        # particles whose rows the last ask() returned
        self._best_version = np.zeros(self.size, dtype=np.int64)  # bumped when a best position is replaced
        self._chain = None          # look-ahead of the pending ask: (rng state, [(l, version, x, v)] per particle)

    # -- ask/tell -----------------------------------------------------------
    @property
    def reestimates(self):
        """Whether scoring a particle also re-estimates its personal best."""
        return self.noisy and self.personal_best != "keep"

    def ask(self, ahead=1):
        """Positions (rows) whose fitness the swarm needs next.

        Before initialisation: all S initial positions. Asynchronous: the
        next particle's new position, followed by its personal best when that
        is re-estimated; with ``ahead`` = d > 1, the same rows for each of the
        next d particles of the sweep (fewer at its end), particle after
        particle, moved as described in the module's docstring. Synchronous:
        all new positions, then all personal bests when re-estimated.
        Calling ask twice without tell returns the same request.
        """
        if self._pending is not None:
            return self._request
        if not self.initialised:
            particles = np.arange(self.size)
            self._request = self.positions.copy()
        elif self.update == "asynchronous":
            ahead = int(ahead)
            if ahead < 1:
                raise ValueError(f"ahead must be >= 1, got {ahead}")
            particles = np.arange(self._cursor, min(self.size, self._cursor + ahead))
            # What undoing a broken chain needs; a single particle is never undone.
            chain = [] if particles.size > 1 else None
            rng_state = None if chain is None else self.rng.bit_generator.state
            for i in particles:
                l = self.local_best(i)
                if chain is not None:
                    chain.append((l, self._best_version[l], self.positions[i].copy(), self.velocities[i].copy()))
                self._move(i, self.rng.random(self.dimension), self.rng.random(self.dimension), l)
            self._chain = None if chain is None else (rng_state, chain)
            # Particle after particle ([x_i, b_i, x_i+1, ...]): the order one-at-a-time asks number them in.
            first, last = particles[0], particles[-1] + 1
            if self.reestimates:
                self._request = np.empty((2 * particles.size, self.dimension))
                self._request[0::2] = self.positions[first:last]
                self._request[1::2] = self.best_positions[first:last]
            else:
                self._request = self.positions[first:last].copy()
        else:
            particles = np.arange(self.size)
            for i in particles:
                self._move(i, self.rng.random(self.dimension), self.rng.random(self.dimension))
            rows = [self.positions[particles]]
            if self.reestimates:
                rows.append(self.best_positions[particles])
            self._request = np.concatenate(rows)
        self._pending = particles
        return self._request

    def cutoffs(self):
        """Per row of the pending ask, the estimate it must exceed to change the swarm; ``None``: every row counts.

        Without re-estimation a new position's estimate is kept only if it is
        strictly better than its particle's stored best, and otherwise
        discarded: so the row's value matters only above that best (read now;
        stored bests only rise then, so it stays a safe bound until ``tell``).
        Any value at most the cutoff gives the same history. ``None`` for the
        initial positions (all kept) and when personal bests are re-estimated
        (the new position competes with a fresh estimate of the same request).
        """
        if self._pending is None:
            raise RuntimeError("cutoffs() called without a pending ask()")
        if not self.initialised or self.reestimates:
            return None
        return self.best_fitness[self._pending].copy()

    def tell(self, fitness):
        """Hand back one finite estimate per row of the last ``ask()``; returns how many rows were used.

        All of them, except after a look-ahead ask whose chain broke (module docstring): then the rows of
        the particles kept, a prefix of the request; the rest are to be asked again.
        """
        if self._pending is None:
            raise RuntimeError("tell() called without a pending ask()")
        f = np.asarray(fitness, dtype=np.float64).ravel()
        if f.size != len(self._request):
            raise ValueError(f"tell() expects {len(self._request)} fitness values, got {f.size}")
        if not np.all(np.isfinite(f)):
            raise ValueError(f"fitness values must be finite, got {f}")
        particles, self._pending = self._pending, None
        chain, self._chain = self._chain, None
        if not self.initialised:
            self.evaluations += f.size
            self.best_fitness[:] = f
            self.best_samples[:] = 1
            self.initialised = True
            return f.size
        if self.update == "synchronous":
            self.evaluations += f.size
            n = particles.size
            for k, i in enumerate(particles):  # each particle's bests are its own: order does not matter
                self._update_best(i, f[k], f[n + k] if self.reestimates else None)
            self.iteration += 1
            return f.size
        per = 2 if self.reestimates else 1
        kept = particles.size
        for k, i in enumerate(particles):
            if k > 0 and chain is not None:
                l, version, _, _ = chain[1][k]
                if self.local_best(i) != l or self._best_version[l] != version:
                    kept = k
                    break
            self._update_best(i, f[k * per], f[k * per + 1] if self.reestimates else None)
            self._cursor += 1
            if self._cursor == self.size:
                self._cursor = 0
                self.iteration += 1
        if kept < particles.size:
            # Undo the moves from the first particle that read what the chain changed, and their draws.
            for i, (_, _, x, v) in zip(particles[kept:], chain[1][kept:]):
                self.positions[i], self.velocities[i] = x, v
            self.rng.bit_generator.state = chain[0]
            for _ in range(2 * kept):
                self.rng.random(self.dimension)
        self.evaluations += kept * per
        return kept * per

    def _update_best(self, i, new, fresh):
        # Equation (4)'s estimate of moved particle i (new) and, when re-estimated, of its best (fresh).
        if fresh is not None:
            if self.personal_best == "average":
                k = self.best_samples[i]
                self.best_fitness[i] = (self.best_fitness[i] * k + fresh) / (k + 1)
                self.best_samples[i] = k + 1
            else:
                self.best_fitness[i] = fresh
        if new > self.best_fitness[i]:
            self.best_positions[i] = self.positions[i]
            self.best_fitness[i] = new
            self.best_samples[i] = 1
            self._best_version[i] += 1

    # -- the algorithm ------------------------------------------------------
    def local_best(self, i):
        """Index of the best personal best among i's informants (stored estimates; ties: lowest index)."""
        return int(_best_informant(self.best_fitness, self.topology.informants[i]))

    def _move(self, i, r1, r2, local_best=None):
        l = self.local_best(i) if local_best is None else local_best
        _move_row(self.positions, self.velocities, self.best_positions, i, l, r1, r2, self.lower, self.upper,
                  self.inertia, self.cognitive, self.social)

    def best(self):
        """``(index, position, stored estimate)`` of the best personal best (ties: lowest index)."""
        k = int(np.argmax(self.best_fitness))
        return k, self.best_positions[k].copy(), float(self.best_fitness[k])

    def run_iteration(self, evaluate):
        """Initialise (first call) or run one full sweep, scoring with ``evaluate(positions) -> fitness``."""
        target = self.iteration + 1 if self.initialised else 0
        while not self.initialised or self.iteration < target:
            self.tell(evaluate(self.ask()))

    # -- checkpoints ----------------------------------------------------------
    def state(self):
        """Everything the swarm's next move depends on, as plain Python data (lists, ints, floats, str).

        Arrays become nested lists of Python floats (exact through JSON: ``repr`` round-trips), the
        generator its ``bit_generator.state`` dict of ints. A pending ``ask()`` (mid-request) is
        included, so a state can be taken between any two calls, mid-sweep too.
        """
        if self._chain is not None:
            raise RuntimeError("a swarm state is not taken while a look-ahead ask is pending: tell it first")
        return {
            "dimension": self.dimension, "size": self.size,
            "positions": self.positions.tolist(), "velocities": self.velocities.tolist(),
            "best_positions": self.best_positions.tolist(), "best_fitness": self.best_fitness.tolist(),
            "best_samples": self.best_samples.tolist(),
            "iteration": self.iteration, "initialised": self.initialised, "evaluations": self.evaluations,
            "cursor": self._cursor,
            "pending": None if self._pending is None else self._pending.tolist(),
            "request": None if self._pending is None else self._request.tolist(),
            "rng": self.rng.bit_generator.state,
        }

    def restore(self, state, where="swarm"):
        """Put back a :meth:`state` of a swarm built with the same arguments.

        Every field is checked before anything changes: its type (integers are JSON integers, not
        floats or booleans), its shape, finite values inside the search box, and the pending ask's
        particles (in range, no repeats, the ones this swarm's sweep would ask next). A
        :class:`StateError` (a ``ValueError``) names the field, as ``<where>.pending[3]``.
        """
        s, d = self.size, self.dimension
        field = _StateFields(state, where)
        size, dimension = field.integer("size", 1), field.integer("dimension", 1)
        if (size, dimension) != (s, d):
            raise StateError(f"{where} is of {size} particles x {dimension} parameters, this swarm has {s} x {d}")
        initialised = field.boolean("initialised")
        iteration = field.integer("iteration", 0)
        evaluations = field.integer("evaluations", 0)
        cursor = field.integer("cursor", 0, s - 1)
        if not initialised and (iteration, evaluations, cursor) != (0, 0, 0):
            raise StateError(f"{where}: an uninitialised swarm has iteration, evaluations and cursor 0, got "
                             f"{iteration}, {evaluations}, {cursor}")
        lower, upper = self.lower, self.upper
        positions = field.array("positions", (s, d), lower, upper)
        velocities = field.array("velocities", (s, d))
        best_positions = field.array("best_positions", (s, d), lower, upper)
        best_fitness = field.array("best_fitness", (s,), minus_infinity=not initialised)
        best_samples = field.array("best_samples", (s,), integer=True, low=1 if initialised else 0)
        pending = request = None
        if field.get("pending") is not None or field.get("request") is not None:
            pending = self._restored_pending(field, cursor, initialised)
            per = 2 if initialised and self.reestimates else 1
            request = field.array("request", (pending.size * per, d), lower, upper)
            if not initialised and not np.array_equal(request, positions):
                raise StateError(f"{where}.request: the initial ask is of the initial positions, this one is not")
        rng = field.get("rng")
        scratch = type(self.rng.bit_generator)()
        generator = scratch.state["bit_generator"]
        if not isinstance(rng, dict):
            raise StateError(f"{where}.rng must be a generator state object, got {_describe(rng)}")
        if rng.get("bit_generator") != generator:
            raise StateError(f"{where}.rng is of generator {rng.get('bit_generator')!r}, this swarm's is "
                             f"{generator!r}")
        try:
            scratch.state = rng  # numpy checks the dict's keys and types
        except (TypeError, ValueError, KeyError) as exc:
            raise StateError(f"{where}.rng is not a {generator} state ({type(exc).__name__}: {exc})") from None
        # Nothing above changed the swarm; nothing below can fail.
        self.rng.bit_generator.state = scratch.state
        self.positions, self.velocities = positions, velocities
        self.best_positions, self.best_fitness, self.best_samples = best_positions, best_fitness, best_samples
        self.iteration, self.initialised, self.evaluations = iteration, initialised, evaluations
        self._cursor, self._pending, self._request = cursor, pending, request
        self._best_version[:] = 0
        self._chain = None

    def _restored_pending(self, field, cursor, initialised):
        """The pending ask's particles of a state: what this swarm's own ``ask()`` could have left there."""
        where, s = field.where, self.size
        values = field.get("pending")
        if not isinstance(values, list):
            raise StateError(f"{where}.pending must be a list of particle indices (with its request), got "
                             f"{_describe(values)}")
        seen = set()
        for k, v in enumerate(values):
            if isinstance(v, bool) or not isinstance(v, int):
                raise StateError(f"{where}.pending[{k}] must be an integer particle index, got {_describe(v)}")
            if not 0 <= v < s:
                raise StateError(f"{where}.pending[{k}] = {v} is outside 0 .. {s - 1}")
            if v in seen:
                raise StateError(f"{where}.pending holds particle {v} twice")
            seen.add(v)
        if not initialised or self.update == "synchronous":
            expected, what = list(range(s)), "every particle, in order"
        else:
            # A look-ahead ask of several particles is never saved (state() refuses it): one particle.
            expected, what = [cursor], f"the particle at the cursor ({cursor})"
        if values != expected:
            raise StateError(f"{where}.pending is {values}; this swarm's pending ask would be {what}")
        return np.array(values, dtype=np.int64)


class StateError(ValueError):
    """A saved state that does not fit the object it is restored into; the message names the field."""


def _describe(value):
    """A short account of a JSON value for an error message."""
    text = repr(value)
    return f"{type(value).__name__} {text if len(text) <= 40 else text[:37] + '...'}"


class _StateFields:
    """Typed reads of the fields of a saved state (a JSON object), each failure a :class:`StateError` naming it."""

    def __init__(self, state, where):
        if not isinstance(state, dict):
            raise StateError(f"{where} must be an object, got {_describe(state)}")
        self.state, self.where = state, where

    def get(self, name):
        if name not in self.state:
            raise StateError(f"{self.where}.{name} is missing")
        return self.state[name]

    def integer(self, name, low=None, high=None):
        value = self.get(name)
        if isinstance(value, bool) or not isinstance(value, int):
            raise StateError(f"{self.where}.{name} must be an integer, got {_describe(value)}")
        if (low is not None and value < low) or (high is not None and value > high):
            if high is None:
                raise StateError(f"{self.where}.{name} must be >= {low}, got {value}")
            if low == high:
                raise StateError(f"{self.where}.{name} must be {low}, got {value}")
            raise StateError(f"{self.where}.{name} = {value} is outside {low} .. {high}")
        return value

    def number(self, name, low=None):
        value = self.get(name)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise StateError(f"{self.where}.{name} must be a finite number, got {_describe(value)}")
        if low is not None and value < low:
            raise StateError(f"{self.where}.{name} must be >= {low}, got {value!r}")
        return float(value)

    def boolean(self, name):
        value = self.get(name)
        if not isinstance(value, bool):
            raise StateError(f"{self.where}.{name} must be true or false, got {_describe(value)}")
        return value

    def array(self, name, shape, lower=None, upper=None, integer=False, low=None, minus_infinity=False):
        """Nested lists of ``shape`` as a float64 (``integer``: int64) array; finite (or -inf where
        ``minus_infinity``), inside ``[lower, upper]`` (per last axis entry) and ``>= low`` where given."""
        value = self.get(name)
        label = f"{self.where}.{name}"
        _check_nested(value, label, shape)
        flat = value if len(shape) == 1 else [v for row in value for v in row]
        for k, v in enumerate(flat):
            ok = not isinstance(v, bool) and (isinstance(v, int) if integer else isinstance(v, (int, float)))
            if not ok or not (math.isfinite(v) or (minus_infinity and v == -math.inf)):
                at = f"[{k}]" if len(shape) == 1 else f"[{k // shape[1]}][{k % shape[1]}]"
                want = "an integer" if integer else "a finite number"
                raise StateError(f"{label}{at} must be {want}, got {_describe(v)}")
        a = np.array(value, dtype=np.int64 if integer else np.float64).reshape(shape)
        if low is not None and a.size and a.min() < low:
            k = int(np.argmin(a.ravel()))
            raise StateError(f"{label}[{k}] must be >= {low}, got {a.ravel()[k]}")
        if lower is not None:
            outside = (a < lower) | (a > upper)
            if outside.any():
                r, c = (int(i) for i in np.argwhere(outside)[0])
                raise StateError(f"{label}[{r}][{c}] = {float(a[r, c])!r} is outside the search box "
                                 f"[{float(lower[c])!r}, {float(upper[c])!r}]")
        return a


def _check_nested(value, label, shape):
    """``value`` is nested lists of exactly ``shape`` (the leaves' types are checked by the caller)."""
    if not isinstance(value, list) or len(value) != shape[0]:
        got = f"a list of {len(value)}" if isinstance(value, list) else _describe(value)
        raise StateError(f"{label} must be a list of {shape[0]}{' rows' if len(shape) > 1 else ' values'}, "
                         f"got {got}")
    if len(shape) > 1:
        for k, row in enumerate(value):
            _check_nested(row, f"{label}[{k}]", shape[1:])
