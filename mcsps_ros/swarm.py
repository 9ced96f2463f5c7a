"""Particle swarm of the paper (section 2), separated from evaluation by ask/tell.

The swarm never runs an episode. ``ask()`` returns the parameter vectors
whose fitness it needs next and ``tell(fitness)`` hands the estimates back;
the caller decides how to estimate them (in-process compiled rollouts, or
through ROS nodes). Asynchronous sweeps ask for one particle at a time, so
every move sees the estimates told before it, as the paper requires.

Defaults (``../shared/reference/swarm.md``): 25 particles on a 5 x 5 von
Neumann torus, Clerc-Kennedy constriction (w = 0.729844, c1 = c2 = 1.496180),
zero initial velocity, uniform initial positions, confinement to the box,
asynchronous updates, and re-estimation of the personal best on noisy
problems. Fitness is maximised.
"""

import math

import numpy as np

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
    leaves [lower, upper] is set to the bound and its velocity to 0.
    """
    v = inertia * v + c1 * r1 * (best - x) + c2 * r2 * (local_best - x)
    x = x + v
    out = (x < lower) | (x > upper)
    x = np.clip(x, lower, upper)
    v = np.where(out, 0.0, v)
    return x, v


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

    # -- ask/tell -----------------------------------------------------------
    @property
    def reestimates(self):
        """Whether scoring a particle also re-estimates its personal best."""
        return self.noisy and self.personal_best != "keep"

    def ask(self):
        """Positions (rows) whose fitness the swarm needs next.

        Before initialisation: all S initial positions. Asynchronous: the
        next particle's new position, followed by its personal best when that
        is re-estimated. Synchronous: all new positions, then all personal
        bests when re-estimated. Calling ask twice without tell returns the
        same request.
        """
        if self._pending is not None:
            return self._request
        if not self.initialised:
            particles = np.arange(self.size)
            self._request = self.positions.copy()
        else:
            particles = (np.array([self._cursor]) if self.update == "asynchronous"
                         else np.arange(self.size))
            for i in particles:
                self._move(i, self.rng.random(self.dimension), self.rng.random(self.dimension))
            rows = [self.positions[particles]]
            if self.reestimates:
                rows.append(self.best_positions[particles])
            self._request = np.concatenate(rows)
        self._pending = particles
        return self._request

    def tell(self, fitness):
        """Hand back one finite estimate per row of the last ``ask()``."""
        if self._pending is None:
            raise RuntimeError("tell() called without a pending ask()")
        f = np.asarray(fitness, dtype=np.float64).ravel()
        if f.size != len(self._request):
            raise ValueError(f"tell() expects {len(self._request)} fitness values, got {f.size}")
        if not np.all(np.isfinite(f)):
            raise ValueError(f"fitness values must be finite, got {f}")
        particles, self._pending = self._pending, None
        self.evaluations += f.size
        n = particles.size
        if not self.initialised:
            self.best_fitness[:] = f
            self.best_samples[:] = 1
            self.initialised = True
            return
        new = f[:n]
        if self.reestimates:
            fresh = f[n:]
            if self.personal_best == "average":
                k = self.best_samples[particles]
                self.best_fitness[particles] = (self.best_fitness[particles] * k + fresh) / (k + 1)
                self.best_samples[particles] = k + 1
            else:
                self.best_fitness[particles] = fresh
        better = new > self.best_fitness[particles]
        improved = particles[better]
        self.best_positions[improved] = self.positions[improved]
        self.best_fitness[improved] = new[better]
        self.best_samples[improved] = 1
        if self.update == "asynchronous":
            self._cursor += 1
            if self._cursor == self.size:
                self._cursor = 0
                self.iteration += 1
        else:
            self.iteration += 1

    # -- the algorithm ------------------------------------------------------
    def local_best(self, i):
        """Index of the best personal best among i's informants (stored estimates; ties: lowest index)."""
        informants = self.topology.informants[i]
        return int(informants[np.argmax(self.best_fitness[informants])])

    def _move(self, i, r1, r2):
        l = self.best_positions[self.local_best(i)]
        self.positions[i], self.velocities[i] = constricted_move(
            self.positions[i], self.velocities[i], self.best_positions[i], l, r1, r2, self.lower, self.upper,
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

    def restore(self, state):
        """Put back a :meth:`state` of a swarm built with the same arguments; ``ValueError`` if it cannot be."""
        s, d = self.size, self.dimension
        if (state["size"], state["dimension"]) != (s, d):
            raise ValueError(f"swarm state of {state['size']} particles x {state['dimension']} parameters, this "
                             f"swarm has {s} x {d}")
        if state["rng"].get("bit_generator") != self.rng.bit_generator.state["bit_generator"]:
            raise ValueError(f"swarm state's generator is {state['rng'].get('bit_generator')!r}, this swarm's "
                             f"{self.rng.bit_generator.state['bit_generator']!r}")

        def array(name, shape, dtype=np.float64):
            a = np.array(state[name], dtype=dtype)
            if a.shape != shape:
                raise ValueError(f"swarm state: {name} has shape {a.shape}, expected {shape}")
            return a

        positions, velocities = array("positions", (s, d)), array("velocities", (s, d))
        best_positions, best_fitness = array("best_positions", (s, d)), array("best_fitness", (s,))
        best_samples = array("best_samples", (s,), np.int64)
        cursor = int(state["cursor"])
        if not 0 <= cursor < s:
            raise ValueError(f"swarm state: cursor {cursor} outside 0 .. {s - 1}")
        pending = request = None
        if state["pending"] is not None:
            pending = np.array(state["pending"], dtype=np.int64)
            request = np.array(state["request"], dtype=np.float64).reshape(-1, d)
        iteration, initialised, evaluations = int(state["iteration"]), bool(state["initialised"]), int(
            state["evaluations"])
        self.rng.bit_generator.state = state["rng"]  # numpy checks the dict's keys and types; last that can fail
        self.positions, self.velocities = positions, velocities
        self.best_positions, self.best_fitness, self.best_samples = best_positions, best_fitness, best_samples
        self.iteration, self.initialised, self.evaluations = iteration, initialised, evaluations
        self._cursor, self._pending, self._request = cursor, pending, request
