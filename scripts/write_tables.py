#!/usr/bin/env python3
"""Write the tables of measured figures in README.md and docs/*.md from the benchmarks' JSON documents.

Every figure in those tables comes from a file in ``docs/data/``, each the ``--json`` output of one
benchmark run (``benchmarks/run_info.py``: machine, date, command, commit, rows), so a figure can always
be traced to the run that measured it. A table sits between two marker comments::

    <!-- table:NAME -->
    ... (rewritten by this script)
    <!-- /table:NAME -->

and NAME says which table (``TABLES`` below: its data file and how it is drawn). Each table starts with
one line naming the machine, the date (not in the README, which carries no dates), the commit and the
command of its run. Usage::

    python scripts/write_tables.py            # rewrite the tables in place
    python scripts/write_tables.py --check    # exit 1 if a table differs from its data (a hand edit)

A table whose data file does not exist yet says so, with the command that writes it. A data file that is
not JSON or lacks a field, an unknown table name or an unclosed marker is one line on stderr naming the
file (and the field or the line) and exit status 2.
"""

import argparse
import json
import math
import os
import re
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)  # run from a checkout: the package's own files module, without an install
from mcsps_ros import files  # noqa: E402  (no numpy, no ROS)
MARKER = re.compile(r"<!-- table:([a-z0-9_]+) -->\n(.*?)<!-- /table:\1 -->", re.DOTALL)
OPENING = re.compile(r"<!-- table:([a-z0-9_]+) -->")


class TableError(Exception):
    """A problem with a data file or a page: the message is the one line printed."""


# -- reading the data ------------------------------------------------------------------------------------------

RUN_FIELDS = ("benchmark", "format", "machine", "date", "command", "commit", "rows")
MACHINE_FIELDS = ("cpu", "cores")
ROW_FIELDS = {
    "rollout": ("plant", "kernel", "batch", "cores", "steps_per_s"),
    "ros_loop": ("setup", "steps_per_s", "same_returns"),
    "gym_rollout": ("env", "policy", "batch", "steps_per_s", "make_vec_steps_per_s", "ratio"),
    "reproduce": ("run", "experiment", "wall_seconds", "headline"),
    "realtime_rate": ("check", "measured", "target", "unit", "bounds", "ok"),
    "compile_time": ("case",),
    "external_loop": ("setup", "copies", "episodes", "steps", "episodes_per_s", "steps_per_s", "same_returns"),
    "tune_baselines": ("stage", "setting", "method", "label", "benchmark", "trials", "final_mean", "final_median",
                       "final_min", "final_max"),
    "reproduce_profile": ("run", "variant", "trials", "cpu_seconds", "phases"),
    "reproduce_compare": ("round", "side", "code", "all_runs_seconds", "runs", "same_results"),
}
HEADLINE_FIELDS = ("benchmark", "method", "trials", "final_metric_mean", "final_metric_std", "final_metric_median",
                   "final_metric_best", "final_metric_worst", "trajectories_final_mean", "iterations")


def load(root, name, benchmark):
    """The JSON document ``docs/data/<name>.json``, checked to be a ``benchmark`` run with every field."""
    rel = f"docs/data/{name}.json"
    path = os.path.join(root, rel)
    try:
        with open(path, encoding="utf-8") as f:
            doc = json.load(f)
    except FileNotFoundError:
        raise TableError(f"{rel}: missing (write it with the command in docs/performance.md)") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise TableError(f"{rel}: not a JSON document ({exc})") from None
    if not isinstance(doc, dict):
        raise TableError(f"{rel}: not a JSON object")
    for field in RUN_FIELDS:
        if field not in doc:
            raise TableError(f"{rel}: missing field '{field}'")
    if doc["benchmark"] != benchmark:
        raise TableError(f"{rel}: field 'benchmark' is {doc['benchmark']!r}, this table needs {benchmark!r}")
    if not isinstance(doc["machine"], dict):
        raise TableError(f"{rel}: field 'machine' is not an object")
    for field in MACHINE_FIELDS:
        if field not in doc["machine"]:
            raise TableError(f"{rel}: missing field 'machine.{field}'")
    if not isinstance(doc["rows"], list) or not doc["rows"]:
        raise TableError(f"{rel}: field 'rows' is not a non-empty list")
    for i, row in enumerate(doc["rows"]):
        if not isinstance(row, dict):
            raise TableError(f"{rel}: rows[{i}] is not an object")
        for field in ROW_FIELDS[benchmark]:
            if field not in row:
                raise TableError(f"{rel}: missing field 'rows[{i}].{field}'")
        if benchmark == "reproduce":
            for field in HEADLINE_FIELDS:
                if field not in row["headline"]:
                    raise TableError(f"{rel}: missing field 'rows[{i}].headline.{field}'")
    doc["_file"] = rel
    return doc


def provenance(doc, dated=True):
    """The one line that states a table's machine, date, commit and command (the README's: no date)."""
    m = doc["machine"]
    isa = f", {m['vector_isa'].upper().replace('AVX512', 'AVX-512')}" if m.get("vector_isa") else ""
    when = f" on {doc['date']}" if dated else ""
    return (f"*Measured on {m['cpu']} ({m['cores']} cores{isa}){when}, commit {doc['commit']}: "
            f"`{doc['command']}` ([data]({doc['_link']}))*")


def table(header, rows):
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(lines)


def mega(steps_per_s):
    """Steps/s in millions: one decimal, two below a million."""
    return f"{steps_per_s / 1e6:.{1 if steps_per_s >= 1e6 else 2}f} M"


def number(x, digits=1):
    """A figure with ``digits`` decimals; whole numbers (digits 0) with thousands separators."""
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    return f"{x:,.0f}" if digits == 0 else f"{x:.{digits}f}"


def count(share, trials):
    """A share of trials as 'k of n' (shares of small samples read better as counts)."""
    return "-" if share is None else f"{round(share * trials)} of {trials}"


PLANT = {"pendulum": "pendulum", "mountain_car": "mountain car", "acrobot": "acrobot"}
KERNELS = ("scalar", "lanes", "lanes-vector")


# -- the tables ------------------------------------------------------------------------------------------------

def rollout_table(doc):
    """Steps/s of every plant, batch and kernel, one column per core count."""
    cores = sorted({r["cores"] for r in doc["rows"]})
    by = {(r["plant"], r["batch"], r["kernel"], r["cores"]): r["steps_per_s"] for r in doc["rows"]}
    out = []
    for plant in dict.fromkeys(r["plant"] for r in doc["rows"]):
        for batch in sorted({r["batch"] for r in doc["rows"] if r["plant"] == plant}):
            for kernel in (k for k in KERNELS if any((plant, batch, k, c) in by for c in cores)):
                out.append([PLANT.get(plant, plant), batch, kernel]
                           + [mega(by[plant, batch, kernel, c]) if (plant, batch, kernel, c) in by else "-"
                              for c in cores])
    return table(["plant", "episodes per call", "kernel"] + [f"{c} core{'s' * (c > 1)}" for c in cores], out)


def rollout_targets_table(doc):
    targets = doc.get("targets_steps_per_s", {})
    out = [[PLANT.get(r["plant"], r["plant"]), r["batch"], r["cores"], r["kernel"], mega(r["steps_per_s"]),
            mega(targets[r["plant"]]) if r["plant"] in targets else "-",
            f"{r['steps_per_s'] / targets[r['plant']]:.2f}x" if r["plant"] in targets else "-"]
           for r in doc["rows"]]
    return table(["plant", "episodes per call", "cores", "kernel", "steps/s", "target", "ratio"], out)


def rollout_plugins_table(doc):
    """A plug-in's lane speed beside the pendulum's (same batch and cores, measured in the same run)."""
    out = [[PLANT.get(r["plant"], r["plant"]), r["batch"], r["cores"], r["kernel"], mega(r["steps_per_s"]),
            f"{r['vs_pendulum_lanes']:.2f}" if "vs_pendulum_lanes" in r else "-"]
           for r in doc["rows"]]
    return table(["plant", "episodes per call", "cores", "kernel", "steps/s", "share of the pendulum's lanes"], out)


def gym_rollout_table(doc):
    """train --gym's rollouts beside a gymnasium.make_vec loop, per environment and batch (same run)."""
    out = [[r["env"], r["policy"], r["batch"], number(r["steps_per_s"], 0), number(r["make_vec_steps_per_s"], 0),
            f"{r['ratio']:.2f}x"] for r in doc["rows"]]
    return table(["environment", "policy", "episodes per call", "steps/s", "make_vec loop, steps/s", "ratio"], out)


def readme_performance_table(doc):
    """The README's small table: one core, 256 episodes per call, each kernel."""
    by = {(r["plant"], r["kernel"]): r["steps_per_s"] for r in doc["rows"] if r["batch"] == 256 and r["cores"] == 1}
    if not by:
        raise TableError(f"{doc['_file']}: no row with batch 256 on 1 core (the README's performance table)")
    out = [[PLANT.get(p, p)] + [mega(by[p, k]) if (p, k) in by else "-" for k in KERNELS]
           for p in dict.fromkeys(p for p, _ in by)]
    return table(["plant (one core, 256 episodes per call)"] + [f"`{k}`" for k in KERNELS], out)


def ros_loop_table(doc):
    out = [[r["setup"], f"{r['steps_per_s']:,}", number(r.get("batch_over_this"), 0),
            "yes" if r["same_returns"] else "**no**"] for r in doc["rows"] if not r.get("fleet")]
    return table(["setup", "steps/s", "batch engine / this", "same returns as the batch engine"], out)


def ros_fleet_table(doc):
    rows = [r for r in doc["rows"] if r.get("fleet")]
    if not rows:
        raise TableError(f"{doc['_file']}: no fleet rows (run ros_loop.py with --pairs)")
    out = [[r["setup"], f"{r['steps_per_s']:,}", number(r.get("vs_one_pair"), 2) + "x",
            "yes" if r["same_returns"] else "**no**"] for r in rows]
    return table(["setup", "steps/s", "vs one pair", "same returns"], out)


def external_loop_table(doc):
    """Episodes and steps per second of the external evaluator and of the built-in ros route."""
    out = [[r["setup"], number(r["episodes_per_s"]), f"{r['steps_per_s']:,}", number(r["steps"] / r["episodes"]),
            "yes" if r["same_returns"] else "**no**"] for r in doc["rows"]]
    return table(["setup", "episodes/s", "steps/s", "steps per episode", "same returns as offline"], out)


def realtime_rate_table(doc):
    out = [[r["check"], f"{r['measured']:.4g} {r['unit']}".strip(), f"{r['target']:.4g} {r['unit']}".strip(),
            f"{r['bounds'][0]:g} to {r['bounds'][1]:g}", "ok" if r["ok"] else "**out of bounds**"]
           for r in doc["rows"]]
    return table(["check", "measured", "target", "ratio bounds", "result"], out)


METRIC = {"pendulum": "balancing steps", "mountain_car": "steps to goal", "acrobot": "steps in the goal box"}
STEP = {"mountain_car": "epoch"}  # what one iteration is called in the paper (default: iteration)


def headline_text(h):
    """A run's headline in words: the final metric and, for the pendulum, how many reached 3000."""
    n = h["trials"]
    step = "gradient step" if h["method"] == "gradient" else STEP.get(h["benchmark"], "iteration")
    text = (f"{METRIC[h['benchmark']]} at {step} {h['iterations']}: "
            f"{number(h['final_metric_mean'])} "
            f"+- {number(h['final_metric_std'])} (median {number(h['final_metric_median'])}, best "
            f"{number(h['final_metric_best'])}, worst {number(h['final_metric_worst'])})")
    if h["benchmark"] == "pendulum":
        text += (f"; at 3000 at the end {count(h.get('share_final_at_3000'), n)}; reached 3000 at some re-test "
                 f"{count(h.get('share_reached_3000'), n)}")
        if h.get("share_reached_3000"):
            if h["method"] != "swarm":  # a gradient step or a baseline's row is no swarm iteration
                text += f", after {number(h.get('mean_trajectories_to_3000'), 0)} trajectories on average"
            else:
                text += (f", first at iteration {number(h.get('mean_iteration_to_3000'))} on average "
                         f"({number(h.get('mean_trajectories_to_3000'), 0)} trajectories)")
    if "selected_metric_mean" in h:
        text += (f". Final selection: {number(h['selected_metric_mean'])} +- {number(h['selected_metric_std'])}, "
                 f">= 2990 steps {count(h.get('share_selected_at_2990'), n)} (the paper's pick: "
                 f"{count(h.get('share_final_at_2990'), n)}), {number(h['selection_trajectories_mean'], 0)} "
                 f"selection trajectories per trial")
    return text


def reproduce_table(doc):
    out = []
    for r in doc["rows"]:
        h = r["headline"]
        size = f"{h['trials']} x {h['iterations']}"
        out.append([f"`{r['run']}`", size, headline_text(h), number(h["trajectories_final_mean"], 0),
                    f"{r['wall_seconds']:.0f} s"])
    out.append(["all runs", "", "", "", f"{doc.get('all_runs_seconds', sum(r['wall_seconds'] for r in doc['rows'])):.0f} s"])
    return table(["run", "trials x iterations", "headline", "training trajectories per trial", "wall"], out)


COMPARISON_FIELDS = ("benchmark", "label", "trials", "budget", "at_budget_median", "at_budget_q25", "at_budget_q75",
                     "at_budget_mean", "at_budget_std")


def methods_table(doc):
    """Every method's re-test metric at the swarm's trajectory budget, per benchmark (the ``comparison`` of
    benchmarks/reproduce.py's JSON: MCSPS, the gradient and the baselines on the same trajectories)."""
    rows = doc.get("comparison")
    if not rows:
        return ("*This data file has no comparison yet (it predates the baselines): "
                f"`{COMMANDS['reproduce_full' if doc.get('scale') == 'full' else 'reproduce']}`, then "
                "`python scripts/write_tables.py`.*")
    for i, r in enumerate(rows):
        for field in COMPARISON_FIELDS:
            if field not in r:
                raise TableError(f"{doc['_file']}: missing field 'comparison[{i}].{field}'")
    out = []
    for r in rows:
        pendulum = r["benchmark"] == "pendulum"
        reached = (f"{r['reached_3000']} of {r['trials']}: {number(r.get('trajectories_to_3000_mean'), 0)} "
                   f"(median {number(r.get('trajectories_to_3000_median'), 0)})" if pendulum else "")
        out.append([PLANT.get(r["benchmark"], r["benchmark"]), r["label"], r["trials"], f"{r['budget']:,}",
                    f"{number(r['at_budget_median'])} ({number(r['at_budget_q25'])} to {number(r['at_budget_q75'])})",
                    f"{number(r['at_budget_mean'])} +- {number(r['at_budget_std'])}", reached])
    return table(["benchmark", "method", "trials", "budget (trajectories)", "re-test metric at the budget: median "
                  "(quartiles)", "mean +- std", "pendulum: trials at 3000 within it, trajectories to 3000 mean "
                  "(median)"], out)


def tune_baselines_table(doc):
    """The tuning grid of benchmarks/tune_baselines.py: each setting's final re-test metric per benchmark, and
    the choice."""
    by = {}
    for r in doc["rows"]:
        by.setdefault((r["stage"], r["setting"], r["label"]), {})[r["benchmark"]] = r
    choice = doc.get("choice", {})
    chosen = {choice.get("cmaes", {}).get("setting"), choice.get("de", {}).get("setting")}
    ranks = {**choice.get("cma_mean_ranks", {}), **choice.get("de_mean_ranks", {})}
    out = []
    for (stage, setting, label), cells in by.items():
        row = [stage, label + (" (chosen)" if stage == 1 and setting in chosen else "")]
        for bench in ("pendulum", "mountain_car"):
            r = cells.get(bench)
            row.append("-" if r is None else f"{number(r['final_mean'])} (median {number(r['final_median'])}, "
                       f"{number(r['final_min'])} to {number(r['final_max'])})"
                       + (f"; {r['reached_3000']} of {r['trials']} reached 3000" if "reached_3000" in r else ""))
        row.append(number(ranks.get(setting), 2) if stage == 1 else "-")
        out.append(row)
    return table(["stage", "setting", "pendulum: final balancing steps, mean (median, range)",
                  "mountain car: final steps to goal, mean (median, range)", "mean rank (stage 1)"], out)


# The paper's own claims (text of the paper, not measured here), by run.
PAPER = {
    "pendulum": "every one of 1000 trials balances 3000 steps, after about 50 iterations (1250 trajectories)",
    "pendulum_gradient": "about 200,000 trajectories to a 3000-step policy",
    "mountain_car": "a good policy within 50 epochs",
    "acrobot": "plateaus; some trials close to optimal",
}


def readme_results_table(doc):
    """The README's small table: the paper's headline against ours, per benchmark."""
    out = []
    for r in doc["rows"]:
        if r["run"] not in PAPER:
            continue
        h, n = r["headline"], r["headline"]["trials"]
        if r["run"] == "pendulum":
            ours = (f"{count(h.get('share_reached_3000'), n)} reach 3000 steps, first at iteration "
                    f"{number(h.get('mean_iteration_to_3000'))} on average; with the final selection "
                    f"{count(h.get('share_selected_at_2990'), n)} end at >= 2990")
        elif r["run"] == "pendulum_gradient":
            ours = (f"{count(h.get('share_reached_3000'), n)} reach 3000 steps, after "
                    f"{number(h.get('mean_trajectories_to_3000'), 0)} trajectories on average")
        else:
            ours = (f"{number(h['final_metric_mean'])} +- {number(h['final_metric_std'])} {METRIC[h['benchmark']]} "
                    f"at {STEP.get(h['benchmark'], 'iteration')} {h['iterations']} (best {number(h['final_metric_best'])})")
        out.append([PLANT.get(h["benchmark"], h["benchmark"]) + (" (gradient)" if h["method"] == "gradient" else ""),
                    PAPER[r["run"]], f"{n} trials: {ours}"])
    return table(["benchmark", "paper", "here (reduced run)"], out)


COMPILE_FIELDS = ("runs_as", "cold_s", "warm_s", "kernels_compiled")
RUN_FIELDS_OPTIMIZER = ("cache", "compile_line_s", "iteration0_s", "total_s")


def _compile_rows(doc):
    """``(per-executable rows, {cache: the quick start's optimizer run})``, each field checked."""
    kernels, runs = [], {}
    for i, r in enumerate(doc["rows"]):
        fields = RUN_FIELDS_OPTIMIZER if r["case"] == "optimizer-run" else COMPILE_FIELDS
        for field in fields:
            if field not in r:
                raise TableError(f"{doc['_file']}: missing field 'rows[{i}].{field}'")
        if r["case"] == "optimizer-run":
            runs[r["cache"]] = r
        else:
            kernels.append(r)
    return kernels, runs


def compile_time_table(doc):
    """Each executable's warm-up: compiling its kernels into an empty cache, and loading them from the cache."""
    kernels, _ = _compile_rows(doc)
    return table(["runs as", "kernels compiled", "compile (empty cache), s", "load (warm cache), s"],
                 [[f"`{r['runs_as']}`", r["kernels_compiled"], number(r["cold_s"]), number(r["warm_s"])]
                  for r in kernels])


def readme_first_run_table(doc):
    """The quick start's optimizer: its first run (compiling) and a later one (the kernels from the cache)."""
    _, runs = _compile_rows(doc)
    rows = []
    for cache, what in (("cold", "first run (compiles the kernels)"), ("warm", "every later run")):
        if cache in runs:
            r = runs[cache]
            rows.append([what, number(r["iteration0_s"]), number(r["total_s"])])
    return table(["`.venv/bin/optimizer`", "iteration 0 logged after, s", "exits after, s"], rows)


PHASES = (("training", "training"), ("training_recorded", "of it recorded"), ("retest", "re-tests"),
          ("selection", "final selection"), ("gradient", "gradient"), ("other", "other"))


def reproduce_phases_table(doc):
    """CPU seconds by phase of each run's first lockstep group, one row per run and route: each repeat's
    total, the phases' means over the repeats; a gradient run on its current and its reference route."""
    both = {r["run"] for r in doc["rows"] if r["variant"] == "reference"}
    groups = {}
    for r in doc["rows"]:
        groups.setdefault((r["run"], r["variant"]), []).append(r)
    rows = []
    for (run, variant), repeats in groups.items():
        route = ("current" if variant == "current" else "reference (before)") if run in both else ""
        rows.append([f"`{run}`", route, len(repeats[0]["trials"]), ", ".join(number(r["cpu_seconds"]) for r in repeats)]
                    + [number(sum(r["phases"].get(name, 0.0) for r in repeats) / len(repeats)) for name, _ in PHASES])
    return table(["run", "route", "trials", "CPU, s (each repeat)"] + [title + ", s" for _, title in PHASES], rows)


def reproduce_compare_table(doc):
    """reproduce.py's wall times before and after a change, round by round, and the mean of each side."""
    runs = doc.get("only") or ["pendulum_gradient", "mountain_car_gradient"]

    def cells(values):
        return ([number(values["runs"].get(name)) for name in runs]
                + [number(values["all_runs_seconds"]), number(values.get("cpu_seconds"))])

    rows = [[r["round"], r["side"], number(r.get("load_before"))] + cells(r)
            + [{True: "yes", False: "no"}.get(r["same_results"], "-")] for r in doc["rows"]]
    for side in ("before", "after"):
        mine = [r for r in doc["rows"] if r["side"] == side]
        if mine:
            def mean(values):
                return None if None in values else sum(values) / len(values)
            rows.append(["mean", side, ""] + cells({
                "runs": {name: mean([r["runs"].get(name) for r in mine]) for name in runs},
                "all_runs_seconds": mean([r["all_runs_seconds"] for r in mine]),
                "cpu_seconds": mean([r.get("cpu_seconds") for r in mine])}) + [""])
    header = (["round", "code", "load before"] + [f"`{name}`, s" for name in runs]
              + ["all runs, s", "CPU (all processes), s", "same results as before"])
    return f"Before: {doc.get('before', '-')}; after: {doc.get('after', '-')}.\n\n" + table(header, rows)


# The command that writes each data file (on a quiet machine).
COMMANDS = {
    "rollout": "python benchmarks/rollout.py --json docs/data/rollout.json",
    "rollout_targets": "python benchmarks/rollout.py --vector-width 512 --batches 256 --cores 1 --kernels lanes-vector "
                       "--json docs/data/rollout_targets.json",
    "rollout_plugins": "python benchmarks/rollout.py --plants pendulum cartpole --batches 256 --cores 1 --kernels "
                       "lanes --json docs/data/rollout_plugins.json",
    "gym_rollout": "python benchmarks/gym_rollout.py --json docs/data/gym_rollout.json",
    "ros_loop": "python benchmarks/ros_loop.py --json docs/data/ros_loop.json",
    "realtime_rate": "python benchmarks/realtime_rate.py --json docs/data/realtime_rate.json",
    "reproduce": "python benchmarks/reproduce.py --quiet --json docs/data/reproduce.json",
    "reproduce_full": "python benchmarks/reproduce.py --full --quiet --json docs/data/reproduce_full.json",
    "compile_time": "python benchmarks/compile_time.py --optimizer --json docs/data/compile_time.json",
    "external_loop": "python benchmarks/external_loop.py --json docs/data/external_loop.json",
    "tune_baselines": "python benchmarks/tune_baselines.py --json docs/data/tune_baselines.json",
    "reproduce_profile": "python benchmarks/reproduce_profile.py --json docs/data/reproduce_profile.json",
    "reproduce_compare": "python benchmarks/reproduce_profile.py --compare BEFORE AFTER --json "
                         "docs/data/reproduce_compare.json",
    "reproduce_compare_gradient": "python benchmarks/reproduce_profile.py --compare BEFORE AFTER --only "
                                  "pendulum_gradient mountain_car_gradient --json "
                                  "docs/data/reproduce_compare_gradient.json",
    "reproduce_compare_baselines": "python benchmarks/reproduce_profile.py --compare BEFORE AFTER --paths "
                                   "mcsps_ros/core/baselines.py --only pendulum_pso mountain_car_pso acrobot_pso "
                                   "pendulum_ngopt --json docs/data/reproduce_compare_baselines.json",
}

# NAME: (data file, its benchmark, how to draw it)
TABLES = {
    "rollout": ("rollout", "rollout", rollout_table),
    "rollout_targets": ("rollout_targets", "rollout", rollout_targets_table),
    "readme_performance": ("rollout", "rollout", readme_performance_table),
    "rollout_plugins": ("rollout_plugins", "rollout", rollout_plugins_table),
    "gym_rollout": ("gym_rollout", "gym_rollout", gym_rollout_table),
    "ros_loop": ("ros_loop", "ros_loop", ros_loop_table),
    "ros_fleet": ("ros_loop", "ros_loop", ros_fleet_table),
    "realtime_rate": ("realtime_rate", "realtime_rate", realtime_rate_table),
    "reproduce": ("reproduce", "reproduce", reproduce_table),
    "reproduce_full": ("reproduce_full", "reproduce", reproduce_table),
    "readme_results": ("reproduce", "reproduce", readme_results_table),
    "reproduce_methods": ("reproduce", "reproduce", methods_table),
    "reproduce_full_methods": ("reproduce_full", "reproduce", methods_table),
    "tune_baselines": ("tune_baselines", "tune_baselines", tune_baselines_table),
    "compile_time": ("compile_time", "compile_time", compile_time_table),
    "readme_first_run": ("compile_time", "compile_time", readme_first_run_table),
    "external_loop": ("external_loop", "external_loop", external_loop_table),
    "reproduce_phases": ("reproduce_profile", "reproduce_profile", reproduce_phases_table),
    "reproduce_compare": ("reproduce_compare", "reproduce_compare", reproduce_compare_table),
    "reproduce_compare_gradient": ("reproduce_compare_gradient", "reproduce_compare", reproduce_compare_table),
    "reproduce_compare_baselines": ("reproduce_compare_baselines", "reproduce_compare", reproduce_compare_table),
}


# -- the pages -------------------------------------------------------------------------------------------------

def pages(root):
    found = [os.path.join(root, "README.md")]
    docs = os.path.join(root, "docs")
    if os.path.isdir(docs):
        found += sorted(os.path.join(docs, f) for f in os.listdir(docs) if f.endswith(".md"))
    return [p for p in found if os.path.exists(p)]


def render(root, page_path, text):
    """``text`` with every table between its markers written from its data, and the tables that changed."""
    rel = os.path.relpath(page_path, root)
    opened = [(m.group(1), text.count("\n", 0, m.start()) + 1) for m in OPENING.finditer(text)]
    closed = {m.group(1) for m in MARKER.finditer(text)}
    for name, line in opened:
        if name not in closed:
            raise TableError(f"{rel}:{line}: table '{name}' has no closing <!-- /table:{name} -->")
        if name not in TABLES:
            raise TableError(f"{rel}:{line}: unknown table '{name}' (known: {', '.join(sorted(TABLES))})")
    cache = {}
    changed = []

    def draw(match):
        name = match.group(1)
        data, benchmark, how = TABLES[name]
        if not os.path.exists(os.path.join(root, "docs", "data", data + ".json")):
            # Not measured yet: the table says so, and how (a data file that exists but is wrong is an error).
            block = (f"<!-- table:{name} -->\n*Not measured yet: `{COMMANDS[data]}`, then "
                     f"`python scripts/write_tables.py`.*\n<!-- /table:{name} -->")
            if block != match.group(0):
                changed.append(f"{rel}: table {name}")
            return block
        if data not in cache:
            cache[data] = load(root, data, benchmark)
        doc = dict(cache[data])
        doc["_link"] = os.path.relpath(os.path.join(root, "docs", "data", data + ".json"),
                                       os.path.dirname(page_path)).replace(os.sep, "/")
        dated = rel != "README.md"  # the README carries no dates; its tables link their data, which does
        block = f"<!-- table:{name} -->\n{provenance(doc, dated)}\n\n{how(doc)}\n<!-- /table:{name} -->"
        if block != match.group(0):
            changed.append(f"{rel}: table {name}")
        return block

    return MARKER.sub(draw, text), changed


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--check", action="store_true", help="change nothing; exit 1 if a table differs from its data")
    p.add_argument("--root", default=ROOT, help="the repository (default: this script's)")
    args = p.parse_args(argv)
    stale = []
    try:
        for page in pages(args.root):
            with open(page, encoding="utf-8") as f:
                old = f.read()
            new, changed = render(args.root, page, old)
            stale += changed
            if new != old:
                if not args.check:
                    files.write_text(page, new)  # whole or not at all
    except TableError as exc:
        print(f"write_tables: {exc}", file=sys.stderr)
        return 2
    if args.check:
        if stale:
            print(f"write_tables: {'; '.join(stale)}: differs from docs/data (a hand edit, or new data: run "
                  f"python scripts/write_tables.py)", file=sys.stderr)
            return 1
        return 0
    print(f"write_tables: rewrote {', '.join(stale)}" if stale else "write_tables: every table up to date")
    return 0


if __name__ == "__main__":
    sys.exit(main())
