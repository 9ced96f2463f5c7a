"""Results files of ``experiment``: JSON Lines, self-describing, written one trial at a time.

A results file is a text file of JSON objects, one per line:

1. ``{"kind": "header", ...}``: format name and version, package version,
   creation time, the full configuration (benchmark, method, trials,
   iterations, M, re-test trajectories, swarm or gradient options, problem
   options), the run seed and a description of every per-trial field.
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
3. ``{"kind": "footer", ...}`` when the run ends: completed or interrupted,
   trials finished (and of those, kept from before a resume), wall time.

Each line is appended with one ``write`` and flushed to disk, so the file is
valid after every finished trial, including after Ctrl-C; a reader ignores a
torn last line (a hard kill mid-write) and a missing footer.

``experiment --resume`` continues such a file: :func:`read_for_resume` checks
the configuration against the header and keeps the trial lines, and
:class:`ResultsWriter` rewrites the file from them (header with a ``resumed``
list of times, the kept lines verbatim, no torn tail, no old footer) before
appending the missing trials and a new footer (``trials_kept`` of
``trials_finished``; ``wall_seconds`` of the last session).
"""

import json
import math
import os
import time
from dataclasses import dataclass, field

import numpy as np

FORMAT = "mcsps_ros.results"
FORMAT_VERSION = 1
FILENAME = "results.jsonl"

FIELDS = {
    "iteration": "swarm sweep (0 = initial swarm) or gradient step (0 = initial policy)",
    "estimate": "stored fitness estimate of the best (equation 4; gradient: latest batch fitness)",
    "metric": "mean metric of that policy over the re-test trajectories (units: steps)",
    "trajectories": "cumulative training trajectories (re-tests excluded)",
    "seconds": "wall time of the history row in s",
    "initial_best": "parameter vector of the best after initialisation",
    "final_best": "parameter vector of the best at the end",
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
        tmp = self.path + ".tmp"
        with open(tmp, "w", encoding="utf-8") as f:
            f.write(json.dumps(_clean(header)) + "\n")
            f.writelines(line + "\n" for line in kept.values())
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, self.path)
        self._file = open(self.path, "a", encoding="utf-8")

    @property
    def trials(self):
        """Trials in the file (kept from an earlier run and new)."""
        return len(self.indices)

    def _append(self, obj):
        self._file.write(json.dumps(_clean(obj), separators=(",", ":")) + "\n")
        self._file.flush()
        os.fsync(self._file.fileno())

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
        if self._file.closed:
            return
        self._append({"kind": "footer", "interrupted": bool(interrupted), "trials_finished": self.trials,
                      "trials_kept": self.kept, "wall_seconds": time.time() - self.started})
        self._file.close()


@dataclass
class Results:
    """A loaded results file: ``header``, ``trials`` (sorted by index) and ``footer`` (None if missing)."""

    path: str
    header: dict
    trials: list
    footer: dict = None
    torn_lines: int = 0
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
        """Short name of the run for legends: method, and the personal-best mode of a swarm."""
        if self.method == "swarm":
            return f"swarm ({self.config['swarm']['personal_best']})"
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


def _parse(path):
    """``(path, header, trials, footer, torn)`` of a results file; trials map index -> (line, object)."""
    path = os.fspath(path)
    if os.path.isdir(path):
        path = os.path.join(path, FILENAME)
    with open(path, encoding="utf-8") as f:
        lines = f.read().split("\n")
    last = max((n for n, line in enumerate(lines) if line.strip()), default=-1)
    header, trials, footer, torn = None, {}, None, 0
    for number, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            obj = json.loads(line)
        except json.JSONDecodeError:
            if number == last:  # only the last line may be torn by a hard kill
                torn += 1
                continue
            raise ValueError(f"{path}: line {number + 1} is not JSON") from None
        kind = obj.get("kind")
        if kind == "header":
            header = obj
        elif kind == "trial":
            trials[obj["trial"]] = (line, obj)
        elif kind == "footer":
            footer = obj
    if header is None or header.get("format") != FORMAT:
        raise ValueError(f"{path}: not an mcsps_ros results file (no {FORMAT} header)")
    if header.get("format_version") != FORMAT_VERSION:
        raise ValueError(f"{path}: results format version {header.get('format_version')} is not supported "
                         f"(this package reads version {FORMAT_VERSION})")
    return path, header, trials, footer, torn


def load_results(path):
    """Read a results file (or the ``results.jsonl`` inside a directory); ``ValueError`` if it is not one."""
    path, header, trials, footer, torn = _parse(path)
    return Results(path, header, [trials[k][1] for k in sorted(trials)], footer, torn)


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


def read_for_resume(path, config, seed):
    """The finished trials of a results file that a run of ``config`` from ``seed`` can continue.

    A missing footer and a torn last line (a hard kill) are fine; a different configuration is a
    ``ValueError`` naming each differing field with both values. Nothing is written.
    """
    path, header, trials, footer, torn = _parse(path)
    differences = config_differences(header, config, seed)
    if differences:
        raise ValueError(f"cannot resume {path}: it was made with a different configuration: "
                         + "; ".join(differences) + " (give the options of the run that made it)")
    return Resumable(path, header, {k: line for k, (line, _) in trials.items()}, torn, footer)


def headline(results):
    """The paper's headline numbers for one results file, as a dict (see ``benchmarks/reproduce.py``)."""
    cfg = results.config
    out = {"benchmark": results.benchmark, "method": results.method, "label": results.label,
           "trials": len(results.trials), "trials_requested": cfg["trials"],
           "interrupted": bool(results.footer and results.footer["interrupted"]) or results.footer is None,
           "wall_seconds": results.footer["wall_seconds"] if results.footer else float("nan"),
           "trial_seconds_mean": float(np.mean([t["wall_seconds"] for t in results.trials]))
           if results.trials else float("nan")}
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


def format_headline(h):
    """One or two lines of text for :func:`headline`'s dict."""
    head = (f"{h['benchmark']} / {h['label']}: {h['trials']} of {h['trials_requested']} trials"
            f"{' (interrupted)' if h['interrupted'] else ''}, wall {h['wall_seconds']:.0f} s")
    if h["trials"] == 0:
        return head
    name = {"pendulum": "balancing steps", "mountain_car": "steps to goal", "acrobot": "steps in goal box"}
    body = (f"  final {name[h['benchmark']]} (iteration {h['iterations']}): mean {h['final_metric_mean']:.1f} "
            f"+- {h['final_metric_std']:.1f}, median {h['final_metric_median']:.1f}, best "
            f"{h['final_metric_best']:.1f}, worst {h['final_metric_worst']:.1f}; training trajectories per trial "
            f"{h['trajectories_final_mean']:.0f}")
    if h["benchmark"] == "pendulum":
        body += (f"\n  at 3000 steps: {100 * h['share_final_at_3000']:.0f} % at the end "
                 f"({100 * h['share_final_near_3000']:.0f} % at >= {PENDULUM_NEAR:.0f}), "
                 f"{100 * h['share_reached_3000']:.0f} % at some point, first at iteration "
                 f"{h['mean_iteration_to_3000']:.1f} on average (median {h['median_iteration_to_3000']:.0f}) = "
                 f"{h['mean_trajectories_to_3000']:.0f} trajectories (median {h['median_trajectories_to_3000']:.0f})")
    if "selected_metric_mean" in h:
        body += (f"\n  final selection: mean {h['selected_metric_mean']:.1f} +- {h['selected_metric_std']:.1f}, "
                 f"worst {h['selected_metric_worst']:.1f} (confirmation re-test of the chosen personal best; "
                 f"{100 * h['selected_same_as_best']:.0f} % chose the paper's pick), "
                 f"{h['selection_trajectories_mean']:.0f} selection trajectories per trial")
        if h["benchmark"] == "pendulum":
            body += (f"\n  at the end, paper's pick vs final selection: >= {PENDULUM_SELECTION_LINE:.0f} steps "
                     f"{100 * h['share_final_at_2990']:.0f} % vs {100 * h['share_selected_at_2990']:.0f} %, "
                     f"at 3000 {100 * h['share_final_at_3000']:.0f} % vs {100 * h['share_selected_at_3000']:.0f} %")
    return head + "\n" + body
