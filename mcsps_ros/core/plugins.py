"""Your own plant as a plug-in: its spec (:class:`Plant`), its check, the registry and its problem.

A plug-in is a :class:`Plant`: two ``@numba.njit`` functions, ``start(key,
episode, state)`` (writes the start state, float64[:]) and ``step(state,
action, key, episode, t, out) -> (reward, terminated)`` (writes the next state
into ``out``), the state's names, units and scaling box, the actions (discrete
values, or a continuous range), the policy family (:class:`GibbsRBF`,
:class:`TanhRBF` with an optional :class:`LQRRegion`, :class:`Linear`), the
reported metric, the fitness and the protocol's defaults. Random draws come
from :func:`mcsps_ros.core.rng.uniform01` with the counters the step gets
(``PURPOSE_INIT + i`` for the start, ``PURPOSE_NOISE`` and up for the plant's
own noise; ``PURPOSE_ACTION`` is the policy's toss), so an episode depends on
its key and index only, in any batch.

Registry: :func:`register_plant` at run time, or an entry point of the group
``mcsps_ros.plants`` (``name = "module:PLANT"``) in an installed package,
loaded the first time a name that is not a built-in benchmark is asked for
(:func:`find_plant`). ``make_problem(name)`` falls back to it and builds a
:class:`PluginProblem`: the Problem interface of the built-in benchmarks
(rollouts through :mod:`mcsps_ros.core.plugin_rollout`, fitness = the mean
return over the M trajectories, the declared metric), so the swarm search,
``train`` and ``experiment`` run on it unchanged.

The paper's three plants are specs of the same kind
(:mod:`mcsps_ros.core.paper_plants`): :func:`find_plant` returns them for the
built-in names and ``PluginProblem(name)`` runs them through the generic
kernels (the built-in kernels' bits), while ``make_problem(name)`` keeps
their specialised kernels. Guide: ``docs/own_plant.md``.
"""

import math
import re
from dataclasses import dataclass, field
from importlib.metadata import entry_points

import numpy as np
from numba.core.dispatcher import Dispatcher

from . import plugin_rollout
from .problems import LANE_MIN_EPISODES, PROBLEMS, PROTOCOL, Problem, Rollouts, _result, _row_means
from .rng import PURPOSE_ACTION, uniform01

ENTRY_POINT_GROUP = "mcsps_ros.plants"
RESERVED = ("gym",)  # benchmark names the package uses for something else
METRICS = ("steps", "return")
# A trajectory's fitness: its return (sum of rewards), or its return divided by its steps (the pendulum's).
FITNESSES = ("return", "return_per_step")
PROTOCOL_KEYS = ("iterations", "trajectories", "retest", "swarm_size")
DEFAULT_PROTOCOL = {"iterations": 50, "trajectories": 1, "retest": 100, "swarm_size": 25}
PROBE_STEPS = 20  # steps of the probe episode run when a plug-in's problem is first built
LANES = 256       # episodes side by side per thread in the lane kernel
_NAME = re.compile(r"[a-z][a-z0-9_]*\Z")


class PluginError(ValueError):
    """A plug-in that cannot be used; the message is one line naming the plug-in."""


@dataclass(frozen=True)
class GibbsRBF:
    """Softmax over the discrete actions of linear scores on Gaussian RBF features.

    ``centres_per_dim`` centres K per state dimension on the scaled state's [0, 1] (K^d features), or
    ``centres``: one sequence of centres per dimension (any number each, in the units the features see);
    ``sigma``: the common width, or one per dimension (same units); parameters ``n_actions (1 + features)``
    in ``bounds``. ``scaled=False``: the features see the state itself (state units: centres and widths
    in them, the box unused), as the paper's pendulum policy does. ``periodic``: indices of dimensions that
    are angles in rad (with ``scaled=False``): their distance to a centre is ``sin(s_k - c)``, not
    ``s_k - c`` (a feature of period pi in ``s_k``, as the paper's acrobot policy's angle features).
    """

    centres_per_dim: int = 3
    sigma: object = 0.3
    bounds: tuple = (-100.0, 100.0)
    centres: tuple = None
    scaled: bool = True
    periodic: tuple = ()


@dataclass(frozen=True)
class LQRRegion:
    """A linear-quadratic regulator that takes over from a :class:`TanhRBF` inside a box of the state.

    In the box ``low[k] <= s_k <= high[k]`` (every component, inclusive, on the state itself) the command
    is ``clip(-sum_k gain[k] (s_k - target[k]), command low, command high)`` instead of the tanh; no angle
    is wrapped (give a box in which ``s - target`` is the deviation you mean). ``gain``: K, the command's
    units per state unit (e.g. from :func:`mcsps_ros.core.lqr.lqrd_gain`); ``target``: s*, ``low``,
    ``high``: state units, one entry per state component. The paper's acrobot: its LQR in its goal box.
    """

    gain: tuple
    target: tuple
    low: tuple
    high: tuple


@dataclass(frozen=True)
class TanhRBF:
    """A continuous command ``mid + half tanh(c + w . phi)`` on Gaussian RBF features (as :class:`GibbsRBF`:
    ``centres_per_dim`` or ``centres``, ``sigma``, ``scaled``, ``periodic``), with an optional
    :class:`LQRRegion` ``lqr`` inside which an LQR gives the command."""

    centres_per_dim: int = 3
    sigma: object = 0.3
    bounds: tuple = (-10.0, 10.0)
    centres: tuple = None
    scaled: bool = True
    periodic: tuple = ()
    lqr: LQRRegion = None


@dataclass(frozen=True)
class Linear:
    """Linear scores on the state mapped to [-1, 1]: a softmax over discrete actions, or tanh for a command."""

    bounds: tuple = (-100.0, 100.0)


FAMILIES = (GibbsRBF, TanhRBF, Linear)


@dataclass(frozen=True)
class Plant:
    """A plug-in plant (see the module docstring); checked by :func:`check_plant`.

    ``state_low``/``state_high``: the box the policy scales the state by (not a limit on it). ``actions``:
    the discrete actions' values passed to ``step``; or ``continuous=(low, high)``: the command's range.
    ``dt`` in s (the simulator's real-time pace), ``max_steps`` per episode. ``metric``: ``"steps"``
    (episode length) or ``"return"`` (sum of rewards) in the reports. ``protocol``: defaults of
    ``iterations``, ``trajectories`` (M), ``retest`` and ``swarm_size``. ``noisy``: whether episodes differ
    (False: one trajectory per estimate is exact).
    """

    name: str
    state_names: tuple
    state_units: tuple
    state_low: tuple
    state_high: tuple
    dt: float
    max_steps: int
    start: object
    step: object
    policy: object = field(default_factory=GibbsRBF)
    actions: tuple = None
    continuous: tuple = None
    metric: str = "steps"
    protocol: dict = field(default_factory=dict)
    noisy: bool = True
    description: str = ""
    fitness: str = "return"
    selection_tolerance: float = 0.0
    max_fitness: float = None

    def settings(self):
        """The protocol defaults: :data:`DEFAULT_PROTOCOL` updated with the plug-in's ``protocol``."""
        return {**DEFAULT_PROTOCOL, **self.protocol}


class PluginPlant:
    """A plug-in's plant with the interface of the built-in plants' classes (:mod:`mcsps_ros.core.plants`).

    ``spec`` is the :class:`Plant`; ``name``, ``state_names``, ``state_units``, ``dt``, ``max_steps``,
    ``noisy``, ``actions`` (the discrete values, or None) and ``command_range`` (the continuous command's
    range, or None) are its.
    """

    def __init__(self, spec):
        self.spec = spec
        self.name, self.dt, self.max_steps, self.noisy = spec.name, float(spec.dt), spec.max_steps, spec.noisy
        self.state_names, self.state_units = tuple(spec.state_names), tuple(spec.state_units)
        # Discrete action values, or (continuous command) None and the command's (low, high).
        self.actions = tuple(float(a) for a in spec.actions) if spec.actions is not None else None
        self.command_range = None if spec.continuous is None else tuple(float(v) for v in spec.continuous)

    def initial_state(self, key, episode):
        """The start state of ``episode`` under rollout ``key`` (a new float64 array)."""
        state = np.zeros(len(self.state_names))
        self.spec.start(np.uint64(key), np.int64(episode), state)
        return state

    def step(self, state, action, key, episode, step):
        """``(next_state, reward, terminated, applied)`` after ``action`` at ``step`` of ``episode``
        (``applied``: the action's value as the plug-in got it; its own noise is inside its step)."""
        out = np.zeros(len(self.state_names))
        action = float(action)
        reward, done = self.spec.step(np.ascontiguousarray(state, dtype=np.float64), action, np.uint64(key),
                                      np.int64(episode), np.int64(step), out)
        return out, float(reward), bool(done), action


def _fail(name, text):
    raise PluginError(f"plug-in {name!r}: {text}")


_FIELD = object()  # _floats: the values are the plant's field of that name


def _floats(plant, field_name, n, values=_FIELD):
    values = getattr(plant, field_name) if values is _FIELD else values
    try:
        out = tuple(float(v) for v in values)
    except (TypeError, ValueError):
        _fail(plant.name, f"{field_name} must be a sequence of numbers, got {values!r}")
    if len(out) != n:
        _fail(plant.name, f"{field_name} has {len(out)} entries, state_names has {n}")
    if not all(math.isfinite(v) for v in out):
        _fail(plant.name, f"{field_name} must be finite, got {values!r}")
    return out


def _positive_number(value):
    return (isinstance(value, (int, float, np.floating, np.integer)) and not isinstance(value, bool)
            and math.isfinite(value) and value > 0)


def _check_rbf(plant, names):
    """The RBF family's fields: centres (or centres_per_dim), sigma, scaled, periodic and a TanhRBF's lqr."""
    name, spec, d = plant.name, plant.policy, len(names)
    if not isinstance(spec.scaled, bool):
        _fail(name, f"policy scaled must be True or False, got {spec.scaled!r}")
    if spec.centres is None:
        k = spec.centres_per_dim
        if not isinstance(k, int) or isinstance(k, bool) or k < 1 or k ** d > 100_000:
            _fail(name, f"centres_per_dim must be an integer >= 1 with at most 100000 features, got {k!r}")
    else:
        try:
            axes = [tuple(float(c) for c in axis) for axis in spec.centres]
        except (TypeError, ValueError):
            _fail(name, f"policy centres must be one sequence of numbers per state component, got {spec.centres!r}")
        if len(axes) != d:
            _fail(name, f"policy centres has {len(axes)} entries, state_names has {d}")
        for k, axis in enumerate(axes):
            if not axis or not all(math.isfinite(c) for c in axis):
                _fail(name, f"policy centres for {names[k]!r} must be a non-empty sequence of finite numbers, "
                            f"got {spec.centres[k]!r}")
        if math.prod(len(a) for a in axes) > 100_000:
            _fail(name, f"policy centres give {math.prod(len(a) for a in axes)} features, at most 100000")
    sigma = spec.sigma
    if isinstance(sigma, (tuple, list)):
        if len(sigma) != d or not all(_positive_number(s) for s in sigma):
            _fail(name, f"sigma must be a positive number or {d} of them (one per state component), got {sigma!r}")
    elif not _positive_number(sigma):
        _fail(name, f"sigma must be a positive number, got {sigma!r}")
    try:
        periodic = tuple(spec.periodic)
    except TypeError:
        _fail(name, f"policy periodic must be a sequence of state indices, got {spec.periodic!r}")
    for k in periodic:
        if not isinstance(k, int) or isinstance(k, bool) or not 0 <= k < d or periodic.count(k) > 1:
            _fail(name, f"policy periodic must hold distinct state indices 0..{d - 1}, got {spec.periodic!r}")
    if periodic and spec.scaled:
        _fail(name, "periodic dimensions need scaled=False (the features see the angle itself, in rad)")
    lqr = getattr(spec, "lqr", None)
    if lqr is None:
        return
    if not isinstance(lqr, LQRRegion):
        _fail(name, f"policy lqr must be an LQRRegion or None, got {type(lqr).__name__}")
    values = {}
    for part in ("gain", "target", "low", "high"):
        values[part] = _floats(plant, f"policy lqr {part}", d, getattr(lqr, part))
    bad = [k for k in range(d) if not values["low"][k] <= values["high"][k]]
    if bad:
        _fail(name, f"policy lqr low must be at most high; not for {names[bad[0]]!r}")


def check_plant(plant):
    """Check the spec of ``plant`` (no compilation); :class:`PluginError` naming the plug-in and the problem."""
    if not isinstance(plant, Plant):
        raise PluginError(f"a plug-in must be a mcsps_ros.core.plugins.Plant, got {type(plant).__name__}")
    name = plant.name
    if not isinstance(name, str) or not _NAME.match(name):
        raise PluginError(f"plug-in name {name!r} must be lower-case letters, digits and _, starting with a letter")
    if (name in PROBLEMS or name in RESERVED) and not _is_paper_plant(plant):
        _fail(name, f"the name is a built-in benchmark's; built-ins: {', '.join(sorted(PROBLEMS) + list(RESERVED))}")
    try:
        names = tuple(str(s) for s in plant.state_names)
    except TypeError:
        _fail(name, f"state_names must be a sequence of names, got {plant.state_names!r}")
    d = len(names)
    if d < 1:
        _fail(name, "state_names is empty")
    if len(tuple(plant.state_units)) != d:
        _fail(name, f"state_units has {len(tuple(plant.state_units))} entries, state_names has {d}")
    low, high = _floats(plant, "state_low", d), _floats(plant, "state_high", d)
    bad = [k for k in range(d) if not low[k] < high[k]]
    if bad:
        _fail(name, f"state_low must be below state_high; not for {names[bad[0]]!r}")
    for fn in ("start", "step"):
        if not isinstance(getattr(plant, fn), Dispatcher):
            _fail(name, f"{fn} must be a @numba.njit function, got {type(getattr(plant, fn)).__name__}")
    if (plant.actions is None) == (plant.continuous is None):
        _fail(name, "give either actions (discrete values) or continuous=(low, high)")
    if plant.actions is not None:
        try:
            actions = tuple(float(a) for a in plant.actions)
        except (TypeError, ValueError):
            _fail(name, f"actions must be a sequence of numbers, got {plant.actions!r}")
        if len(actions) < 2 or not all(math.isfinite(a) for a in actions):
            _fail(name, f"actions must be at least 2 finite values, got {plant.actions!r}")
    else:
        try:
            lo, hi = (float(v) for v in plant.continuous)
        except (TypeError, ValueError):
            _fail(name, f"continuous must be (low, high), got {plant.continuous!r}")
        if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
            _fail(name, f"continuous must be finite with low < high, got {plant.continuous!r}")
    if not isinstance(plant.policy, FAMILIES):
        _fail(name, f"unknown policy family {type(plant.policy).__name__}; choose one of "
                    f"{', '.join(f.__name__ for f in FAMILIES)}")
    if isinstance(plant.policy, GibbsRBF) and plant.actions is None:
        _fail(name, "GibbsRBF needs discrete actions; a continuous command takes TanhRBF or Linear")
    if isinstance(plant.policy, TanhRBF) and plant.actions is not None:
        _fail(name, "TanhRBF needs continuous=(low, high); discrete actions take GibbsRBF or Linear")
    if isinstance(plant.policy, (GibbsRBF, TanhRBF)):
        _check_rbf(plant, names)
    try:
        lo, hi = (float(v) for v in plant.policy.bounds)
    except (TypeError, ValueError):
        _fail(name, f"policy bounds must be (low, high), got {plant.policy.bounds!r}")
    if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
        _fail(name, f"policy bounds must be finite with low < high, got {plant.policy.bounds!r}")
    if not (isinstance(plant.dt, (int, float)) and math.isfinite(plant.dt) and plant.dt > 0):
        _fail(name, f"dt must be a positive number of seconds, got {plant.dt!r}")
    if not isinstance(plant.max_steps, int) or plant.max_steps < 1:
        _fail(name, f"max_steps must be an integer >= 1, got {plant.max_steps!r}")
    if plant.metric not in METRICS:
        _fail(name, f"unknown metric {plant.metric!r}; choose one of {METRICS}")
    if plant.fitness not in FITNESSES:
        _fail(name, f"unknown fitness {plant.fitness!r}; choose one of {FITNESSES}")
    tolerance = plant.selection_tolerance
    if not (isinstance(tolerance, (int, float)) and not isinstance(tolerance, bool) and math.isfinite(tolerance)
            and tolerance >= 0):
        _fail(name, f"selection_tolerance must be a finite number >= 0, got {tolerance!r}")
    top = plant.max_fitness
    if top is not None and not (isinstance(top, (int, float)) and not isinstance(top, bool) and math.isfinite(top)):
        _fail(name, f"max_fitness must be a finite number or None, got {top!r}")
    if not isinstance(plant.protocol, dict):
        _fail(name, f"protocol must be a dict, got {type(plant.protocol).__name__}")
    for key, value in plant.protocol.items():
        if key not in PROTOCOL_KEYS:
            _fail(name, f"unknown protocol key {key!r}; choose among {PROTOCOL_KEYS}")
        least = 0 if key == "iterations" else 1
        if not isinstance(value, int) or isinstance(value, bool) or value < least:
            _fail(name, f"protocol {key} must be an integer >= {least}, got {value!r}")
    return plant


# --------------------------------------------------------------------------
# Registry
# --------------------------------------------------------------------------
_REGISTRY = {}
_PROBED = {}  # name -> the plant whose probe episode passed in this process


def _paper_plants():
    from . import paper_plants  # imports this module: here, not at the top

    return paper_plants.PLANTS


def _is_paper_plant(plant):
    """Whether ``plant`` is the spec of a built-in benchmark (:mod:`mcsps_ros.core.paper_plants`)."""
    return _paper_plants().get(plant.name) is plant


def register_plant(plant, replace=False):
    """Register ``plant`` (a :class:`Plant`, checked) under its name; returns it.

    A second plant of the same name is a :class:`PluginError` unless ``replace``.
    """
    check_plant(plant)
    old = _REGISTRY.get(plant.name)
    if old is not None and old is not plant and not replace:
        _fail(plant.name, "a plug-in of this name is already registered (replace=True replaces it)")
    _REGISTRY[plant.name] = plant
    _PROBED.pop(plant.name, None)
    return plant


def unregister_plant(name):
    """Remove the plug-in ``name`` from the registry (no error if it is not there)."""
    _REGISTRY.pop(name, None)
    _PROBED.pop(name, None)


def _entry_points():
    return entry_points(group=ENTRY_POINT_GROUP)


def _load(ep):
    try:
        obj = ep.load()
    except Exception as exc:  # any failure of the plug-in's import is the plug-in's, in one line
        text = " ".join(str(exc).split())
        raise PluginError(f"plug-in {ep.name!r}: its entry point {ep.value!r} failed to import: "
                          f"{type(exc).__name__}: {text}") from None
    plant = obj() if callable(obj) and not isinstance(obj, Plant) else obj
    if not isinstance(plant, Plant):
        raise PluginError(f"plug-in {ep.name!r}: its entry point {ep.value!r} is a {type(plant).__name__}, "
                          f"not a mcsps_ros.core.plugins.Plant")
    if plant.name != ep.name:
        raise PluginError(f"plug-in {ep.name!r}: its entry point {ep.value!r} holds a plant named {plant.name!r}")
    return register_plant(plant, replace=True)


def find_plant(name):
    """The spec of benchmark ``name``: a built-in's (:mod:`mcsps_ros.core.paper_plants`), or the registered
    plug-in ``name``, loading its entry point if it has one; ``None`` if there is none."""
    if name in PROBLEMS:
        return _paper_plants()[name]
    plant = _REGISTRY.get(name)
    if plant is not None:
        return plant
    for ep in _entry_points():
        if ep.name == name:
            return _load(ep)
    return None


def plugin_names():
    """Names of the registered plug-ins and of the installed entry points (none of them loaded); not the
    built-ins (:func:`benchmark_names` lists them too)."""
    return sorted(set(_REGISTRY) | {ep.name for ep in _entry_points()})


def benchmark_names():
    """Every benchmark name ``make_problem`` takes: the built-ins, then the plug-ins."""
    return sorted(PROBLEMS) + [n for n in plugin_names() if n not in PROBLEMS]


def unknown_benchmark(name):
    """The one-line message for a benchmark name that is neither built in nor a plug-in."""
    plugins = [n for n in plugin_names() if n not in PROBLEMS]
    return (f"unknown benchmark {name!r}; built-in: {', '.join(sorted(PROBLEMS))}; plug-ins: "
            f"{', '.join(plugins) if plugins else 'none installed'}")


def benchmark_name(text):
    """An argparse ``type`` for ``--benchmark``: a built-in or plug-in name (the plug-in's entry point loaded
    and its spec checked), else argparse's error listing the built-ins and the plug-ins."""
    import argparse

    try:
        if is_benchmark(text):
            return text
    except PluginError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    raise argparse.ArgumentTypeError(unknown_benchmark(text))


def is_benchmark(name):
    """Whether ``name`` is a built-in benchmark or a plug-in (its entry point loaded and checked if needed)."""
    return name in PROBLEMS or find_plant(name) is not None


def protocol(name):
    """``(iterations, M, retest, swarm size)`` defaults of benchmark ``name``: a built-in's paper protocol
    (swarm of 25), or the plug-in's ``protocol``."""
    if name in PROBLEMS:
        return (*PROTOCOL[name], DEFAULT_PROTOCOL["swarm_size"])
    plant = find_plant(name)
    if plant is None:
        raise PluginError(unknown_benchmark(name))
    s = plant.settings()
    return s["iterations"], s["trajectories"], s["retest"], s["swarm_size"]


# --------------------------------------------------------------------------
# The problem
# --------------------------------------------------------------------------
class PluginPolicy:
    """The policy of a plug-in problem, in arrays: its options (all kept, for checkpoints) and its maths.

    ``family``: ``"gibbs_rbf"``, ``"gibbs_linear"``, ``"tanh_rbf"`` or ``"tanh_linear"``;
    ``centres_per_dim`` and ``sigma`` 0 for the linear ones; ``actions`` empty for a continuous
    command, ``command_range`` empty for discrete actions. RBF options (:class:`GibbsRBF`): ``centres``
    (one tuple per dimension, or empty for ``centres_per_dim`` on [0, 1]), ``sigma`` (one or one per
    dimension), ``scaled``, ``periodic``; the LQR region's ``lqr_gain``, ``lqr_target``, ``lqr_low``,
    ``lqr_high`` (empty for none; :class:`LQRRegion`).
    """

    def __init__(self, family, centres_per_dim, sigma, bounds, state_low, state_high, actions, command_range,
                 centres=(), scaled=True, periodic=(), lqr_gain=(), lqr_target=(), lqr_low=(), lqr_high=()):
        self.family = family
        self.centres_per_dim = int(centres_per_dim)
        per_dim = isinstance(sigma, (tuple, list, np.ndarray))
        self.sigma = tuple(float(s) for s in sigma) if per_dim else float(sigma)
        self.bounds = tuple(float(b) for b in bounds)
        self.state_low = np.array(state_low, dtype=np.float64)
        self.state_high = np.array(state_high, dtype=np.float64)
        self.state_span = self.state_high - self.state_low
        self.actions = np.array(actions, dtype=np.float64)
        self.command_range = tuple(float(v) for v in command_range)
        self.centres = tuple(tuple(float(c) for c in axis) for axis in centres)
        self.scaled = bool(scaled)
        self.periodic = tuple(int(k) for k in periodic)
        self.lqr_gain, self.lqr_target, self.lqr_low, self.lqr_high = (
            tuple(float(v) for v in part) for part in (lqr_gain, lqr_target, lqr_low, lqr_high))
        d = self.state_low.size
        rbf = family.endswith("_rbf")
        if rbf:
            k = self.centres_per_dim
            axes = ([np.array(a) for a in self.centres] if self.centres
                    else [np.linspace(0.0, 1.0, k) if k > 1 else np.array([0.5])] * d)
            sigmas = self.sigma if per_dim else (self.sigma,) * d
            # Python floats, as the built-in policies compute 1 / (2 sigma^2).
            inv = [1.0 / (2.0 * s ** 2) for s in sigmas]
        else:
            axes, inv = [np.zeros(0)] * d, [0.0] * d
        self.centre_values = np.concatenate(axes) if rbf else np.zeros(1)  # every dimension's centres in turn
        self.centre_offsets = np.array([0] + [a.size for a in axes], dtype=np.int64).cumsum()
        self.inv_two_sigma_sq = np.array(inv, dtype=np.float64)
        self.periodic_mask = np.zeros(d, dtype=np.bool_)
        self.periodic_mask[list(self.periodic)] = True
        # cos and sin of the centres from libm (math's, not numpy's SIMD loops), as the acrobot's policy takes them.
        self.centre_cos = np.array([math.cos(c) for c in self.centre_values])
        self.centre_sin = np.array([math.sin(c) for c in self.centre_values])
        # The box the features see: the plant's, or the state itself ((s - 0) / 1 is s, bit for bit).
        self.policy_low = self.state_low.copy() if self.scaled or not rbf else np.zeros(d)
        self.policy_span = self.state_span.copy() if self.scaled or not rbf else np.ones(d)
        self.n_features = math.prod(a.size for a in axes) if rbf else d
        self.n_outputs = self.actions.size if family.startswith("gibbs") else 1
        self.n_parameters = self.n_outputs * (1 + self.n_features)
        self.kernel_family = {"gibbs_rbf": plugin_rollout.GIBBS_RBF, "gibbs_linear": plugin_rollout.GIBBS_LINEAR,
                              "tanh_rbf": plugin_rollout.TANH_RBF, "tanh_linear": plugin_rollout.TANH_LINEAR}[family]
        lo, hi = self.command_range if self.command_range else (0.0, 0.0)
        region = tuple(np.array(part, dtype=np.float64)
                       for part in (self.lqr_gain, self.lqr_target, self.lqr_low, self.lqr_high))
        # The policy's arguments after (params, state, u) in every kernel call (plugin_rollout's order).
        self.kernel_args = (self.policy_low, self.policy_span, self.centre_values, self.centre_offsets,
                            self.inv_two_sigma_sq, self.periodic_mask, self.centre_cos, self.centre_sin,
                            self.actions, lo, hi, *region)

    @classmethod
    def of(cls, plant):
        spec = plant.policy
        discrete = plant.actions is not None
        if isinstance(spec, Linear):
            family, k, sigma = ("gibbs_linear" if discrete else "tanh_linear"), 0, 0.0
            rbf = {}
        else:
            family, k, sigma = ("gibbs_rbf" if discrete else "tanh_rbf"), spec.centres_per_dim, spec.sigma
            rbf = dict(centres=spec.centres or (), scaled=spec.scaled, periodic=spec.periodic)
            lqr = getattr(spec, "lqr", None)
            if lqr is not None:
                rbf.update(lqr_gain=lqr.gain, lqr_target=lqr.target, lqr_low=lqr.low, lqr_high=lqr.high)
        return cls(family, k, sigma, spec.bounds, plant.state_low, plant.state_high,
                   plant.actions if discrete else (), () if discrete else plant.continuous, **rbf)


class PluginProblem(Problem):
    """The plug-in plant ``benchmark`` with its policy: fitness = the mean over M of each trajectory's return
    (or return per step, as the spec's ``fitness`` says), metric as declared.

    ``benchmark``: a name (:func:`find_plant`: a plug-in, or a built-in's spec, so that
    ``PluginProblem("pendulum")`` runs the paper's pendulum through the generic kernels, to compare with
    ``make_problem("pendulum")``'s own), or a :class:`Plant` (checked, not registered).
    No early cutoffs; recorded batches run in the one-episode kernel (the lanes record nothing). ``maths``
    is accepted for the interface of the built-ins; plug-ins run libm maths only.
    """

    metric_name = "steps"
    selection_tolerance = 0.0

    def __init__(self, benchmark, maths="libm"):
        if isinstance(benchmark, Plant):
            plant = check_plant(benchmark)
            benchmark = plant.name
        else:
            plant = find_plant(benchmark)
        if plant is None:
            raise PluginError(unknown_benchmark(benchmark))
        if maths != "libm":
            _fail(benchmark, f"plug-ins run libm maths only, not {maths!r}")
        self.benchmark = self.name = benchmark
        self.maths = maths
        super().__init__(PluginPlant(plant), PluginPolicy.of(plant))
        self.spec = plant
        self.metric_name = plant.metric
        self.selection_tolerance = float(plant.selection_tolerance)
        self.max_fitness = None if plant.max_fitness is None else float(plant.max_fitness)
        self.kernels = plugin_rollout.plugin_kernels(plant.start, plant.step, self.policy.kernel_family)
        self.dim = len(plant.state_names)
        if _PROBED.get(benchmark) is not plant:
            self._probe()
            _PROBED[benchmark] = plant

    def _probe(self):
        # Probe episode 0 of key 0 with the zero policy through the plant's own compiled functions (the types
        # the kernels use), so that a step that does not compile, returns the wrong thing or gives NaN is one
        # line naming the plug-in instead of a failure deep in a kernel.
        plant, name = self.spec, self.name
        try:
            state = self.plant.initial_state(0, 0)
        except Exception as exc:
            _fail(name, f"start(key, episode, state) failed: {_one_line(exc)}")
        if not np.all(np.isfinite(state)):
            _fail(name, f"start gives a non-finite state {state.tolist()} on the probe episode")
        zeros = np.zeros(self.n_parameters)
        for t in range(min(PROBE_STEPS, self.max_steps)):
            try:
                action = self.command(zeros, state, 0, 0, t)
                out = np.zeros(self.dim)
                result = plant.step(state, float(action), np.uint64(0), np.int64(0), np.int64(t), out)
            except Exception as exc:
                _fail(name, f"step(state, action, key, episode, t, out) failed: {_one_line(exc)}")
            if not (isinstance(result, tuple) and len(result) == 2):
                _fail(name, f"step must return (reward, terminated), got {result!r}")
            reward, done = result
            if not math.isfinite(float(reward)):
                _fail(name, f"step returns reward {reward} at step {t} of the probe episode")
            if not np.all(np.isfinite(out)):
                _fail(name, f"step gives a non-finite state {out.tolist()} at step {t} of the probe episode")
            state = out
            if done:
                break

    def rollout(self, params, episodes, key, record=False, starts=None, cutoffs=None):
        params = self.check_parameters(params)
        episodes = self._episodes(episodes, params.shape[0])
        keys = self._keys(key, params.shape[0])
        self.check_cutoffs(cutoffs, params.shape[0])  # checked, then not used: every episode runs whole
        n = episodes.size
        if starts is None:
            given, starts = False, np.zeros((1, self.dim))
        else:
            starts = np.ascontiguousarray(starts, dtype=np.float64)
            if starts.shape != (n, self.dim) or not np.all(np.isfinite(starts)):
                raise ValueError(f"starts must be a finite ({n}, {self.dim}) array, got shape {starts.shape}")
            given = True
        totals = np.zeros(episodes.shape)
        steps = np.zeros(episodes.shape, dtype=np.int64)
        pol = self.policy
        if n >= LANE_MIN_EPISODES and not record:
            import numba

            chunks = max(1, min(numba.get_num_threads(), n // LANE_MIN_EPISODES))
            self.kernels.lanes_batch(params, episodes, starts, given, keys, self.max_steps, LANES, chunks, totals,
                                     steps, *pol.kernel_args, pol.n_features)
            return Rollouts(totals, steps)
        states, commands, applied, rewards = self._buffers(n, record)
        self.kernels.batch(params, episodes, starts, given, keys, self.max_steps, record, totals, steps, states,
                           commands, applied, rewards, *pol.kernel_args, pol.n_features)
        return _result(totals, steps, record, states, commands, applied, rewards)

    def run_scalar(self, params, episodes, key):
        """``(totals, steps)`` of the one-episode kernel whatever the batch size (tests, benchmarks)."""
        params = self.check_parameters(params)
        episodes = self._episodes(episodes, params.shape[0])
        keys = self._keys(key, params.shape[0])
        totals = np.zeros(episodes.shape)
        steps = np.zeros(episodes.shape, dtype=np.int64)
        pol = self.policy
        self.kernels.batch(params, episodes, np.zeros((1, self.dim)), False, keys, self.max_steps, False, totals,
                           steps, *self._buffers(episodes.size, False), *pol.kernel_args, pol.n_features)
        return totals, steps

    def command(self, params, state, key, episode, step):
        """The command in ``state``: an action's value (the toss ``uniform01(key, episode, step,
        PURPOSE_ACTION)``) or the continuous command."""
        pol = self.policy
        u = uniform01(np.uint64(key), np.int64(episode), np.int64(step), PURPOSE_ACTION)
        state = np.ascontiguousarray(state, dtype=np.float64)
        return float(self.kernels.command(np.ascontiguousarray(params, dtype=np.float64), state, u,
                                          *pol.kernel_args, pol.n_features))

    def trajectory_metric(self, rollouts):
        if self.spec.metric == "return":
            return rollouts.totals
        return rollouts.steps.astype(np.float64)

    def trajectory_fitness(self, rollouts):
        """A trajectory's return, or with the spec's ``fitness="return_per_step"`` its return / steps."""
        if self.spec.fitness == "return_per_step":
            return rollouts.totals / rollouts.steps
        return rollouts.totals

    def fitness(self, rollouts):
        """Equation (4): the mean over each policy's M trajectories of :meth:`trajectory_fitness`."""
        return _row_means(self.trajectory_fitness(rollouts))

    def reference_episode(self, params, key, episode):
        """Plain-Python replay of one episode (the ``.py_func`` of the policy and of the plant's functions).

        Returns ``(states (T+1, d), commands (T,), rewards (T,))``.
        """
        params = self.check_parameters(params)[0]
        pol, plant = self.policy, self.spec
        d = self.dim
        x, phi = np.empty(d), np.empty(pol.n_features)
        factors, e = np.empty(pol.centre_values.size), np.empty(max(pol.actions.size, 1))
        with np.errstate(over="ignore"):
            s = np.zeros(d)
            plant.start.py_func(np.uint64(key), np.int64(episode), s)
            states, commands, rewards = [s.copy()], [], []
            for t in range(self.max_steps):
                u = uniform01.py_func(np.uint64(key), np.int64(episode), np.int64(t), PURPOSE_ACTION)
                a = self.kernels.policy.py_func(params, s, u, *pol.kernel_args, x, phi, factors, e)
                out = np.zeros(d)
                r, done = plant.step.py_func(s, a, np.uint64(key), np.int64(episode), np.int64(t), out)
                s = out
                states.append(s.copy())
                commands.append(a)
                rewards.append(r)
                if done:
                    break
        return np.array(states), np.array(commands, dtype=np.float64), np.array(rewards, dtype=np.float64)


def _one_line(exc):
    text = " ".join(str(exc).split())
    if len(text) > 300:
        text = text[:300] + " ..."
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__
