"""Results files of ``experiment``: JSON Lines, self-describing, written one trial at a time.

A results file is a text file of JSON objects, one per line:

1. ``{"kind": "header", ...}``: format name and version, package version,
   creation time, the full configuration (benchmark, method, trials,
   iterations, M, re-test trajectories, swarm, gradient or baseline options,
   problem options), the run seed and a description of every per-trial field.
2. ``{"kind": "trial", ...}`` per finished trial, in the order they finish
   (``trial`` gives the index): its seed, and per history row ``iteration``,
   ``estimate`` (stored fitness estimate of the best particle, equation 4, or
   the gradient policy's batch fitness), ``metric`` (mean re-test metric of
   that policy: balancing steps, steps to goal or steps in the goal box),
   ``trajectories`` (cumulative training trajectories, re-tests excluded) and
   ``seconds``; plus the initial and final best parameter vectors (for the
   heat maps of Fig. 2b/2c and the trajectory of Fig. 3c). Runs with
   ``--final-selection`` add ``final_selection`` per trial (the chosen
   personal best, its re-test metrics and the trajectories it used; see
   :class:`mcsps_ros.core.search.FinalSelection`); older files simply lack it.
   A baseline's trials (``cmaes``, ``nevergrad:NAME``, ``random``) add
   ``method_settings``, the method's settings as in force (library defaults
   resolved, library version); their rows are at the swarm's trajectory counts.
3. ``{"kind": "footer", ...}`` when the run ends: completed or interrupted,
   trials finished (and of those, kept from before a resume), wall time.

Each line is appended whole, with one ``os.write`` to a file opened with
``O_APPEND``, then fsync'ed (:func:`mcsps_ros.files.append_line`), so the
file is valid after every finished trial, including after Ctrl-C; a reader
ignores a torn last line (only a hard kill mid-write leaves one: the file then
does not end with a newline) and a missing footer.

Reading checks every line: JSON, its ``kind``, every field the package uses
(types, lengths, ranges, each trial index once). A fault is a
:class:`ResultsFileError` of one line naming the file, the line and the field;
``report`` and ``experiment --resume`` print it and exit 2.

``experiment --resume`` continues such a file: :func:`read_for_resume` checks
the configuration against the header and keeps the trial lines, and
:class:`ResultsWriter` rewrites the file from them (header with a ``resumed``
list of times, the kept lines verbatim, no torn tail, no old footer; written
atomically, :mod:`mcsps_ros.files`) before appending the missing trials and a
new footer (``trials_kept`` of ``trials_finished``; ``wall_seconds`` of the
last session).
"""

import json
import math
import os
import re
import time
from dataclasses import dataclass, field

import numpy as np

from ..files import append_line, atomic_write, open_append

FORMAT = "mcsps_ros.results"
FORMAT_VERSION = 1
FILENAME = "results.jsonl"

FIELDS = {
    "iteration": "swarm sweep (0 = initial swarm) or gradient step (0 = initial policy)",
    "estimate": "stored fitness estimate of the best (equation 4; gradient: latest batch fitness; baselines: the best "
                "estimate so far of any candidate)",
    "metric": "mean metric of that policy over the re-test trajectories (units: steps)",
    "trajectories": "cumulative training trajectories (re-tests excluded)",
    "seconds": "wall time of the history row in s",
    "initial_best": "parameter vector of the best after initialisation",
    "final_best": "parameter vector of the best at the end",
    "method_settings": "baselines only: the method's settings as in force (library defaults resolved)",
    "final_selection": "only with --final-selection: the personal best chosen after the run among those close "
                       "to the best (index, position, estimate, fitness and selection_metric on the selection "
                       "trajectories, metric on further fresh confirmation trajectories, candidates, "
                       "trajectories_used); the history above stays the paper's pick",
}

# Headline threshold: a pendulum policy "at 3000 steps" balances for the whole
# episode on every one of its re-test trajectories.
PENDULUM_TARGET = 3000.0
# Benchmarks whose metric (steps to goal) is better when smaller.
LOWER_IS_BETTER = ("mountain_car",)
# A softer line, 99 % of the cap, for policies that drop one re-test trajectory in a hundred.
PENDULUM_NEAR = 2970.0
# The final selection's line: >= 2990 balancing steps (99.7 % of the cap).
PENDULUM_SELECTION_LINE = 2990.0


def _clean(value):
    """JSON-safe copy: numpy scalars/arrays to Python, non-finite floats to None (strict JSON)."""
    if isinstance(value, dict):
        return {k: _clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple, np.ndarray)):
        return [_clean(v) for v in value]
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        value = float(value)
        return value if math.isfinite(value) else None
    return value


class ResultsWriter:
    """Append-only writer of one results file (header now, trials as they come, footer at the end).

    ``resume`` (from :func:`read_for_resume`) starts the new file with the
    earlier file's trial lines, byte for byte, instead of an empty one.
    """

    def __init__(self, path, config, seed, resume=None):
        from .. import __version__

        self.path = os.fspath(path)
        self.started = time.time()
        now = time.strftime("%Y-%m-%dT%H:%M:%S%z")
        header = {"kind": "header", "format": FORMAT, "format_version": FORMAT_VERSION,
                  "package_version": __version__, "created": now, "seed": seed, "config": config,
                  "fields": FIELDS}
        kept = {}
        if resume is not None:
            header["created"] = resume.header.get("created")
            header["resumed"] = resume.header.get("resumed", []) + [now]
            kept = resume.trial_lines
        self.indices = set(kept)  # trial indices in the file: each is written once
        self.kept = len(kept)
        # The whole new file (header, kept trials) goes to a temporary file and replaces the old one in
        # one rename: a crash leaves either the old file or the new one, never a mix.
        with atomic_write(self.path, "w", newline="\n") as f:
            f.write(json.dumps(_clean(header)) + "\n")
            f.writelines(line + "\n" for line in kept.values())
        self._fd = open_append(self.path)

    @property
    def trials(self):
        """Trials in the file (kept from an earlier run and new)."""
        return len(self.indices)

    def _append(self, obj):
        append_line(self._fd, json.dumps(_clean(obj), separators=(",", ":")))

    def add_trial(self, trial):
        """Append one finished trial (a dict as made by ``experiment.run_trial``); False if its index is in already.

        (A trial can arrive twice, e.g. re-run by Dask after its worker was lost; the first one stays.)
        """
        if trial["trial"] in self.indices:
            return False
        self._append({"kind": "trial", **trial})
        self.indices.add(trial["trial"])
        return True

    def close(self, interrupted=False):
        """Append the footer and close the file."""
        if self._fd is None:
            return
        try:
            self._append({"kind": "footer", "interrupted": bool(interrupted), "trials_finished": self.trials,
                          "trials_kept": self.kept, "wall_seconds": time.time() - self.started})
        finally:
            fd, self._fd = self._fd, None
            os.close(fd)


@dataclass
class Results:
    """A loaded results file: ``header``, ``trials`` (sorted by index) and ``footer`` (None if missing)."""

    path: str
    header: dict
    trials: list
    footer: dict = None
    torn_lines: int = 0
    torn_line: int = None      # the torn last line's number (1-based), if there is one
    _cache: dict = field(default_factory=dict, repr=False)

    @property
    def config(self):
        return self.header["config"]

    @property
    def benchmark(self):
        return self.config["benchmark"]

    @property
    def method(self):
        return self.config["method"]

    @property
    def label(self):
        """Short name of the run for legends: method, and the personal-best mode of a swarm, a baseline's settings."""
        if self.method == "swarm":
            return f"swarm ({self.config['swarm']['personal_best']})"
        if self.method != "gradient":
            settings = dict(self.config["baseline"])
            resolved = self.trials[0].get("method_settings") if self.trials else None
            if isinstance(resolved, dict) and isinstance(resolved.get("population"), int):
                settings["population"] = resolved["population"]  # the library's default, resolved
            return baseline_label(self.method, settings)
        g = self.config["gradient"]
        return f"gradient (alpha={g['learning_rate']:g}, gamma={g['discount']:g}, N={self.config['trajectories']})"

    def matrix(self, name):
        """Per-trial field ``name`` as a (trials, rows) float array on the longest trial's rows.

        A trial that stopped early (``--stop-at``) keeps its last value on the
        remaining rows: its policy no longer changes and it uses no more trajectories.
        """
        if name not in self._cache:
            rows = max(len(t["iteration"]) for t in self.trials)
            out = np.empty((len(self.trials), rows))
            for k, t in enumerate(self.trials):
                v = np.array([np.nan if x is None else x for x in t[name]], dtype=np.float64)
                out[k, :v.size] = v
                out[k, v.size:] = v[-1]
            self._cache[name] = out
        return self._cache[name]

    @property
    def iterations(self):
        """The iteration axis of :meth:`matrix` (from the longest trial)."""
        return np.array(max((t["iteration"] for t in self.trials), key=len), dtype=np.float64)

    def first_reaching(self, target):
        """Per trial: (iteration, trajectories) of the first row with metric >= target, NaN if never."""
        it = np.full(len(self.trials), np.nan)
        traj = np.full(len(self.trials), np.nan)
        for k, t in enumerate(self.trials):
            hits = [i for i, m in enumerate(t["metric"]) if m is not None and m >= target]
            if hits:
                it[k], traj[k] = t["iteration"][hits[0]], t["trajectories"][hits[0]]
        return it, traj


def baseline_label(method, settings):
    """A baseline's name with its settings as given, for legends and tables: ``CMA-ES (sigma 0.3 of the box,
    population 14)``, ``nevergrad PSO``, ``random search``; the pick when it is not the recommendation."""
    population = settings.get("population")
    if method == "cmaes":
        label = f"CMA-ES (sigma {settings['sigma']:g} of the box, population {population or 'default'})"
    elif method == "random":
        label = "random search"
    else:
        label = f"nevergrad {method[len(NEVERGRAD):]}" + (f" (population {population})" if population else "")
    return label + (", best estimate" if settings.get("pick") == "estimate" and method != "random" else "")


class ResultsFileError(ValueError):
    """A results file that cannot be read; the message is one line naming the file, the line and the field."""


# What the reader accepts; the names of the benchmarks (tested to be mcsps_ros.core.problems.PROBLEMS), so
# reading a file needs no compiled kernel.
BENCHMARKS = ("acrobot", "mountain_car", "pendulum")
# ``experiment --gym``'s runs: the problem options name the Gymnasium environment (metric: mean return).
GYM = "gym"
# A plug-in plant's name (mcsps_ros.core.plugins): its config also names its metric ("steps" or "return").
PLUGIN_NAME = re.compile(r"[a-z][a-z0-9_]*\Z")
METHODS = ("swarm", "gradient")
# The baselines (mcsps_ros.core.baselines), named here so that reading a file needs neither library.
BASELINES = ("cmaes", "random")
NEVERGRAD = "nevergrad:"
PERSONAL_BEST_MODES = ("reestimate", "keep", "average")
KINDS = ("header", "trial", "footer")
# Per-row lists of a trial: name -> what each entry is ("int": integer >= 0, "number": finite number or null).
TRIAL_ROWS = {"iteration": "int", "estimate": "number", "metric": "number", "trajectories": "int",
              "seconds": "number"}


def _kind_of(value):
    return "null" if value is None else {bool: "true/false", int: "integer", float: "number", str: "string",
                                         list: "list", dict: "object"}.get(type(value), type(value).__name__)


def _shown(value):
    """A JSON value as an error message shows it: lists by their length, other values by kind and text."""
    if isinstance(value, list):
        return f"a list of {len(value)}"
    if isinstance(value, dict):
        return "an object"
    text = json.dumps(value)
    return f"{_kind_of(value)} {text if len(text) <= 40 else text[:37] + '...'}"


class _Line:
    """Typed reads of one line's fields; every fault a :class:`ResultsFileError` naming file, line and field."""

    def __init__(self, path, line_number, obj, prefix=""):
        self.path, self.line_number, self.obj, self.prefix = path, line_number, obj, prefix

    def fault(self, text):
        return ResultsFileError(f"{self.path}, line {self.line_number}: {text}")

    def get(self, name, optional=False):
        if name not in self.obj:
            if optional:
                return None
            raise self.fault(f"field '{self.prefix}{name}' is missing")
        return self.obj[name]

    def wrong(self, name, want, value):
        return self.fault(f"field '{self.prefix}{name}' must be {want}, got {_shown(value)}")

    def integer(self, name, low=0, optional=False):
        value = self.get(name, optional)
        if value is None and optional:
            return None
        if isinstance(value, bool) or not isinstance(value, int) or value < low:
            raise self.wrong(name, f"an integer >= {low}", value)
        return value

    def number(self, name, optional=False):
        value = self.get(name, optional)
        if value is None and optional:
            return None
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise self.wrong(name, "a finite number", value)
        return value

    def boolean(self, name, optional=False):
        value = self.get(name, optional)
        if not (isinstance(value, bool) or (optional and value is None)):
            raise self.wrong(name, "true or false", value)
        return value

    def choice(self, name, choices):
        value = self.get(name)
        if value not in choices:
            raise self.wrong(name, "one of " + ", ".join(choices), value)
        return value

    def object(self, name, optional=False):
        value = self.get(name, optional)
        if value is None and optional:
            return None
        if not isinstance(value, dict):
            raise self.wrong(name, "an object", value)
        return _Line(self.path, self.line_number, value, f"{self.prefix}{name}.")

    def vector(self, name, entries, length=None):
        """A list of ``entries``: "int" (integers >= 0), "number" (finite numbers or null), "finite"."""
        value = self.get(name)
        if not isinstance(value, list) or not value or (length is not None and len(value) != length):
            raise self.wrong(name, f"a list of {length} entries" if length is not None else "a non-empty list",
                             value)
        for k, v in enumerate(value):
            if entries == "int":
                ok = isinstance(v, int) and not isinstance(v, bool) and v >= 0
            else:
                ok = (v is None and entries == "number") or (
                    isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v))
            if not ok:
                want = {"int": "an integer >= 0", "number": "a finite number or null", "finite": "a finite number"}
                raise self.fault(f"field '{self.prefix}{name}[{k}]' must be {want[entries]}, got {_shown(v)}")
        return value


def _check_header(line):
    line.choice("format", (FORMAT,))
    config = line.object("config")
    if not (isinstance(config.get("benchmark"), str) and PLUGIN_NAME.match(config.get("benchmark"))):
        config.choice("benchmark", BENCHMARKS + (GYM,))  # a plug-in's name otherwise (not imported here)
    method = config.get("method")
    if not (method in METHODS + BASELINES or (isinstance(method, str) and method.startswith(NEVERGRAD)
                                              and len(method) > len(NEVERGRAD))):
        raise config.wrong("method", "one of " + ", ".join(METHODS + BASELINES) + f", {NEVERGRAD}NAME", method)
    config.integer("trials", 1)
    config.integer("iterations", 0)
    config.integer("trajectories", 1)
    config.integer("retest", 1)
    config.object("problem")
    if method == "swarm":
        swarm = config.object("swarm")
        swarm.integer("size", 1)
        swarm.choice("personal_best", PERSONAL_BEST_MODES)
    elif method != "gradient":
        baseline = config.object("baseline")
        baseline.integer("population", 1, optional=True)
        baseline.number("sigma")
        baseline.choice("pick", ("recommendation", "estimate"))
    else:
        gradient = config.object("gradient")
        gradient.number("learning_rate")
        gradient.number("discount")


def _check_trial(line, trials):
    index = line.integer("trial")
    if index >= trials:
        raise line.fault(f"field 'trial' = {index} is outside 0 .. {trials - 1} (the header's config.trials)")
    line.vector("seed", "int")
    rows = len(line.vector("iteration", "int"))
    for name, entries in TRIAL_ROWS.items():
        line.vector(name, entries, length=rows)
    iterations = line.obj["iteration"]
    if any(b <= a for a, b in zip(iterations, iterations[1:])):
        raise line.fault("field 'iteration' must increase row by row, got " + _shown(iterations))
    n = len(line.vector("initial_best", "finite"))
    line.vector("final_best", "finite", length=n)
    line.number("wall_seconds")
    line.boolean("stopped_early", optional=True)
    selection = line.object("final_selection", optional=True)
    if selection is not None:
        selection.number("metric")
        selection.vector("position", "finite", length=n)
        selection.integer("trajectories_used")
    return index


def _check_footer(line):
    line.boolean("interrupted")
    line.integer("trials_finished")
    line.integer("trials_kept", optional=True)
    line.number("wall_seconds")


def _parse(path):
    """``(path, header, trials, footer, torn, torn_line)`` of a results file; trials map index -> (line, object).

    :class:`ResultsFileError` (one line: the file, the line number and the field) for anything but a
    whole results file, whose last line alone may be torn by a hard kill (it then lacks its newline).
    """
    path = os.fspath(path)
    if os.path.isdir(path):
        path = os.path.join(path, FILENAME)
    try:
        with open(path, "rb") as f:
            data = f.read()
    except OSError as exc:
        raise ResultsFileError(f"cannot read results file {path}: {exc.strerror}") from None
    lines = data.split(b"\n")
    last = max((n for n, line in enumerate(lines) if line.strip()), default=-1)
    torn_possible = not data.endswith(b"\n")  # every line is written with its newline in one write
    header, trials, first_seen, footer, torn, torn_line = None, {}, {}, None, 0, None
    for number, raw in enumerate(lines):
        if not raw.strip():
            continue
        where = _Line(path, number + 1, None)
        try:
            text = raw.decode("utf-8")
            obj = json.loads(text, parse_constant=_refuse_constant)
        except (UnicodeDecodeError, ValueError) as exc:
            if number == last and torn_possible and header is not None:
                torn += 1  # cut short by a hard kill mid-write: the trial it held runs again on resume
                torn_line = number + 1
                continue
            what = "not UTF-8 text" if isinstance(exc, UnicodeDecodeError) else "not JSON"
            if isinstance(exc, ValueError) and str(exc).endswith("is not a finite number"):
                what = f"not strict JSON ({exc})"
            raise where.fault(f"{what}" + ("" if number else " (not an mcsps_ros results file?)")) from None
        if not isinstance(obj, dict):
            raise where.fault(f"must be a JSON object, got {_shown(obj)}")
        line = _Line(path, number + 1, obj)
        if header is None:
            if obj.get("kind") != "header" or obj.get("format") != FORMAT:
                raise ResultsFileError(f"{path}: not an mcsps_ros results file (line {number + 1} is not a "
                                       f"{FORMAT} header)")
            if obj.get("format_version") != FORMAT_VERSION:
                raise ResultsFileError(f"{path}: results format version {obj.get('format_version')} is not "
                                       f"supported (this package reads version {FORMAT_VERSION})")
            _check_header(line)
            header = obj
            continue
        kind = line.choice("kind", KINDS)
        if footer is not None:
            raise line.fault(f"a {kind} line after the footer (line {footer[0]})")
        if kind == "header":
            raise line.fault("a second header")
        if kind == "trial":
            index = _check_trial(line, header["config"]["trials"])
            if index in trials:
                raise line.fault(f"field 'trial' = {index} again (first on line {first_seen[index]})")
            trials[index] = (text, obj)
            first_seen[index] = number + 1
        else:
            _check_footer(line)
            footer = (number + 1, obj)
    if header is None:
        raise ResultsFileError(f"{path}: not an mcsps_ros results file (empty: no {FORMAT} header)")
    return path, header, trials, None if footer is None else footer[1], torn, torn_line


def torn_note(path, line):
    """The one line that says a file's torn last line is ignored (``report`` and ``experiment --resume`` print it)."""
    return (f"{path}, line {line}: torn (cut short by a hard kill while it was written); ignored, the rest of the "
            f"file is read")


def _refuse_constant(name):
    raise ValueError(f"{name} is not a finite number")


def load_results(path):
    """Read a results file (or the ``results.jsonl`` inside a directory); ``ValueError`` if it is not one."""
    path, header, trials, footer, torn, torn_line = _parse(path)
    return Results(path, header, [trials[k][1] for k in sorted(trials)], footer, torn, torn_line)


def _flatten(config, prefix=""):
    out = {}
    for key, value in config.items():
        if isinstance(value, dict):
            out.update(_flatten(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def config_differences(header, config, seed):
    """What differs between a results file's header and a run of ``config`` from ``seed``, as readable lines.

    Every configuration field counts, plus the run seed and the package version; ``trials`` may grow
    (trial k depends on the seed and k only, so more trials extend the same run) but not shrink.
    """
    from .. import __version__

    def show(value):
        return "(not set)" if value is _MISSING else json.dumps(value)

    old = _flatten(header["config"])
    new = _flatten(json.loads(json.dumps(_clean(config))))  # as it would be stored
    old.update(seed=header.get("seed"), package_version=header.get("package_version"))
    new.update(seed=_clean(seed), package_version=__version__)
    out = []
    for name in sorted(set(old) | set(new)):
        a, b = old.get(name, _MISSING), new.get(name, _MISSING)
        if a == b or (name == "trials" and a is not _MISSING and b is not _MISSING and b > a):
            continue
        note = " (--trials may grow on resume, not shrink)" if name == "trials" else ""
        out.append(f"{name}: {show(a)} in the file, {show(b)} here{note}")
    return out


_MISSING = object()


@dataclass
class Resumable:
    """What :func:`read_for_resume` keeps of an interrupted file: its header and trial lines by index."""

    path: str
    header: dict
    trial_lines: dict   # index -> the line as stored (without its newline)
    torn_lines: int
    footer: dict = None
    torn_line: int = None


def read_for_resume(path, config, seed):
    """The finished trials of a results file that a run of ``config`` from ``seed`` can continue.

    A missing footer and a torn last line (a hard kill) are fine; a different configuration is a
    ``ValueError`` naming each differing field with both values. Nothing is written.
    """
    path, header, trials, footer, torn, torn_line = _parse(path)
    differences = config_differences(header, config, seed)
    if differences:
        raise ValueError(f"cannot resume {path}: it was made with a different configuration: "
                         + "; ".join(differences) + " (give the options of the run that made it)")
    return Resumable(path, header, {k: line for k, (line, _) in trials.items()}, torn, footer, torn_line)


def headline(results):
    """The paper's headline numbers for one results file, as a dict (see ``benchmarks/reproduce.py``)."""
    cfg = results.config
    out = {"benchmark": results.benchmark if results.benchmark != GYM
           else f"gym {cfg['problem'].get('env_id')}", "method": results.method, "label": results.label,
           "trials": len(results.trials), "trials_requested": cfg["trials"],
           "interrupted": bool(results.footer and results.footer["interrupted"]) or results.footer is None,
           "wall_seconds": results.footer["wall_seconds"] if results.footer else float("nan"),
           "trial_seconds_mean": float(np.mean([t["wall_seconds"] for t in results.trials]))
           if results.trials else float("nan")}
    if cfg.get("metric") in ("steps", "return"):  # a plug-in plant's
        out["metric"] = cfg["metric"]
    if not results.trials:
        return out
    metric = results.matrix("metric")
    trajectories = results.matrix("trajectories")
    final = metric[:, -1]
    best, worst = (np.min, np.max) if results.benchmark in LOWER_IS_BETTER else (np.max, np.min)
    out.update(final_metric_mean=float(np.mean(final)), final_metric_std=float(np.std(final)),
               final_metric_median=float(np.median(final)), final_metric_best=float(best(final)),
               final_metric_worst=float(worst(final)), trajectories_final_mean=float(np.mean(trajectories[:, -1])),
               iterations=int(results.iterations[-1]))
    selected = [t.get("final_selection") for t in results.trials]
    if selected and all(selected):
        chosen = np.array([s["metric"] for s in selected], dtype=np.float64)
        out.update(selected_metric_mean=float(np.mean(chosen)), selected_metric_std=float(np.std(chosen)),
                   selected_metric_worst=float(worst(chosen)),
                   selected_same_as_best=float(np.mean([np.array_equal(s["position"], t["final_best"])
                                                        for s, t in zip(selected, results.trials)])),
                   selection_trajectories_mean=float(np.mean([s["trajectories_used"] for s in selected])))
        if results.benchmark == "pendulum":
            out.update(share_selected_at_3000=float(np.mean(chosen >= PENDULUM_TARGET)),
                       share_selected_at_2990=float(np.mean(chosen >= PENDULUM_SELECTION_LINE)))
    if results.benchmark == "pendulum":
        it, traj = results.first_reaching(PENDULUM_TARGET)
        reached = np.isfinite(it)
        out.update(share_final_at_3000=float(np.mean(final >= PENDULUM_TARGET)),
                   share_final_at_2990=float(np.mean(final >= PENDULUM_SELECTION_LINE)),
                   share_final_near_3000=float(np.mean(final >= PENDULUM_NEAR)),
                   share_reached_3000=float(np.mean(reached)),
                   mean_iteration_to_3000=float(np.mean(it[reached])) if reached.any() else float("nan"),
                   median_iteration_to_3000=float(np.median(it[reached])) if reached.any() else float("nan"),
                   mean_trajectories_to_3000=float(np.mean(traj[reached])) if reached.any() else float("nan"),
                   median_trajectories_to_3000=float(np.median(traj[reached])) if reached.any() else float("nan"))
    return out


def metric_at(results, trajectories):
    """Per trial: the re-test metric of its last row with at most ``trajectories`` training trajectories (NaN
    if it has none): every method's policy at the same trajectory budget. A trial stopped early
    (``--stop-at``) keeps its last policy."""
    out = np.full(len(results.trials), np.nan)
    for k, t in enumerate(results.trials):
        rows = [i for i, used in enumerate(t["trajectories"]) if used <= trajectories]
        if rows and t["metric"][rows[-1]] is not None:
            out[k] = t["metric"][rows[-1]]
    return out


def budget_of(results):
    """The training trajectories a trial of ``results`` may use: the longest trial's last count."""
    return max(t["trajectories"][-1] for t in results.trials)


def comparison_row(results, budget):
    """One method's line of the comparison at ``budget`` training trajectories, as a dict of plain numbers.

    ``at_budget_*``: mean, std, median and quartiles over trials of :func:`metric_at`; on the pendulum,
    the trials whose re-test reached 3000 steps within the budget and their trajectories to it (mean,
    median; ``None`` when none got there).
    """
    at = metric_at(results, budget)
    q25, median, q75 = (float(v) for v in np.nanpercentile(at, (25, 50, 75))) if np.isfinite(at).any() else [None] * 3
    row = {"benchmark": results.benchmark, "method": results.method, "label": results.label,
           "trials": len(results.trials), "budget": int(budget), "trial_budget": int(budget_of(results)),
           "at_budget_mean": float(np.nanmean(at)) if np.isfinite(at).any() else None,
           "at_budget_std": float(np.nanstd(at)) if np.isfinite(at).any() else None,
           "at_budget_median": median, "at_budget_q25": q25, "at_budget_q75": q75}
    if results.benchmark == "pendulum":
        _, trajectories = results.first_reaching(PENDULUM_TARGET)
        reached = np.isfinite(trajectories) & (trajectories <= budget)
        row.update(reached_3000=int(reached.sum()),
                   trajectories_to_3000_mean=float(np.mean(trajectories[reached])) if reached.any() else None,
                   trajectories_to_3000_median=float(np.median(trajectories[reached])) if reached.any() else None)
    return row


def share_text(share, trials):
    """A share of ``trials`` as a count with one decimal of percent, "998 of 1000 (99.8 %)": a whole percent
    would print 998 of 1000 as "100 %"."""
    count = int(round(share * trials))   # the share is count / trials: exact back to the count
    return f"{count} of {trials} ({100 * count / trials:.1f} %)" if trials else "0 of 0"


def format_headline(h):
    """One or two lines of text for :func:`headline`'s dict."""
    head = (f"{h['benchmark']} / {h['label']}: {h['trials']} of {h['trials_requested']} trials"
            f"{' (interrupted)' if h['interrupted'] else ''}, wall {h['wall_seconds']:.0f} s")
    if h["trials"] == 0:
        return head
    name = {"pendulum": "balancing steps", "mountain_car": "steps to goal", "acrobot": "steps in goal box"}
    metric = name.get(h["benchmark"], h.get("metric", "return"))  # a plug-in's: "steps" or "return"
    body = (f"  final {metric} (iteration {h['iterations']}): mean {h['final_metric_mean']:.1f} "
            f"+- {h['final_metric_std']:.1f}, median {h['final_metric_median']:.1f}, best "
            f"{h['final_metric_best']:.1f}, worst {h['final_metric_worst']:.1f}; training trajectories per trial "
            f"{h['trajectories_final_mean']:.0f}")
    if h["benchmark"] == "pendulum":
        n = h["trials"]
        body += (f"\n  at 3000 steps: {share_text(h['share_final_at_3000'], n)} at the end "
                 f"({share_text(h['share_final_near_3000'], n)} at >= {PENDULUM_NEAR:.0f}), "
                 f"{share_text(h['share_reached_3000'], n)} at some point, first at iteration "
                 f"{h['mean_iteration_to_3000']:.1f} on average (median {h['median_iteration_to_3000']:.0f}) = "
                 f"{h['mean_trajectories_to_3000']:.0f} trajectories (median {h['median_trajectories_to_3000']:.0f})")
    if "selected_metric_mean" in h:
        body += (f"\n  final selection: mean {h['selected_metric_mean']:.1f} +- {h['selected_metric_std']:.1f}, "
                 f"worst {h['selected_metric_worst']:.1f} (confirmation re-test of the chosen personal best; "
                 f"{share_text(h['selected_same_as_best'], h['trials'])} chose the paper's pick), "
                 f"{h['selection_trajectories_mean']:.0f} selection trajectories per trial")
        if h["benchmark"] == "pendulum":
            n = h["trials"]
            body += (f"\n  at the end, paper's pick vs final selection: >= {PENDULUM_SELECTION_LINE:.0f} steps "
                     f"{share_text(h['share_final_at_2990'], n)} vs {share_text(h['share_selected_at_2990'], n)}, "
                     f"at 3000 {share_text(h['share_final_at_3000'], n)} vs "
                     f"{share_text(h['share_selected_at_3000'], n)}")
    return head + "\n" + body
