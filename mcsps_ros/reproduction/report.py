"""``report``: the paper's figures and tables from results files, without re-running any search.

``report RESULTS [RESULTS ...] --out DIR`` draws, for each results file
(a ``results.jsonl`` or the directory holding it):

* pendulum: ``fig1.png`` (paper Fig. 1: the best's balancing steps vs
  iteration, median over trials with the 25-75 % band between the quartiles;
  the paper draws mean +- std, which leaves the bounds 0 and 3000 of a
  mostly-saturated metric; ``fig1_keep.png`` etc. for the other
  personal-best modes, ``fig1_gradient.png`` for the policy gradient,
  ``fig1_<method>.png`` for a baseline, e.g. ``fig1_cmaes.png``; the same
  suffixes on ``fig2a`` and ``fig3b`` for the other benchmarks' non-swarm runs,
  which get no heat maps or Fig. 3c);
* mountain car: ``fig2a.png`` (Fig. 2a: steps to goal vs epoch) and
  ``fig2b.png`` / ``fig2c.png`` (Fig. 2b, 2c: mean steps to goal from a 50 x 50
  grid of start states, colour clipped at 200, for the initial and the final
  best of one typical trial: the trial whose final metric is the median);
* acrobot: ``fig3b.png`` (Fig. 3b: mean steps in the goal box vs iteration)
  and ``fig3c.png`` (Fig. 3c: angles as published, th1 wrapped into
  [-pi/2, 3pi/2] with the goal box shaded, torque and tip height of the best
  final policy over the 20 s episode);

and across files: ``comparison.png`` (pendulum balancing steps vs training
trajectories for the swarm and the gradient, with the table of trajectories
to a 3000-step policy) when both methods are given, ``comparison_<benchmark>.png``
per benchmark that has a baseline run (``experiment --method cmaes`` etc.:
every method's re-test metric against training trajectories, median and
quartile band, with the table of every method's metric at the swarm's
trajectory budget), ``ablation.png``
(personal best re-estimated / kept / averaged) when several swarm modes are
given, and ``summary.md`` with every table. The heat maps and Fig. 3c
simulate the stored parameter vectors (deterministic given the results
file); nothing is optimised again.
"""

if __name__ == "__main__":  # python -m: the signal handler goes in before the imports below
    from mcsps_ros.entry import report as _entry

    raise SystemExit(_entry())


import argparse
import math
import os
import sys

import numpy as np

from ..core.plants import ACRO_DT, ACRO_L1
from ..core.problems import make_problem
from ..core.rng import rollout_key
from ..files import save_figure, write_text
from ..recording.replay import mark_acrobot_goal, wrap_breaks
from .results import (PENDULUM_TARGET, budget_of, comparison_row, format_headline, headline, load_results, share_text,
                      torn_note)

DPI = 100
# Figure sizes in inches; at DPI these are the PNG sizes in pixels (tests check them).
SIZES = {"curve": (6.4, 4.0), "wide": (9.6, 4.0), "heatmap": (5.0, 4.0), "trajectory": (6.4, 6.0)}
GRID = 50                  # Fig. 2b/2c: 50 x 50 start states
HEATMAP_CLIP = 200.0       # Fig. 2b/2c colour scale, steps
ACRO_L2 = 1.0              # m, paper 3.3 (the dynamics need only lc2, so plants.py has no l2)
METRIC_LABEL = {"pendulum": "balancing steps", "mountain_car": "steps to goal", "acrobot": "steps in goal box"}


def pixels(kind):
    """(width, height) in pixels of a figure of ``kind`` ("curve", "wide", "heatmap", "trajectory")."""
    w, h = SIZES[kind]
    return int(round(w * DPI)), int(round(h * DPI))


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _figure(kind, **kwargs):
    return _pyplot().subplots(figsize=SIZES[kind], dpi=DPI, layout="constrained", **kwargs)


def _save(fig, path, keep=None):
    """Write ``fig`` to ``path`` (atomically); then close it, or hand it to ``keep[file name]`` (the tests
    read its data)."""
    save_figure(fig, path, dpi=DPI)
    if keep is None:
        _pyplot().close(fig)
    else:
        keep[os.path.basename(path)] = fig
    return path


BAND = (25, 50, 75)   # percentiles over trials: the band's lower edge, the line, the band's upper edge
BAND_LABEL = "median, 25-75 % band"


def quartile_band(values):
    """``(lower, median, upper)`` over trials (axis 0) of ``values`` (trials x rows): the percentiles
    :data:`BAND`. Each lies within the trials' range, so within the metric's bounds (0 to 3000 steps for the
    pendulum), where mean +- std does not."""
    lower, median, upper = np.percentile(values, BAND, axis=0)
    return lower, median, upper


def _median_band(ax, x, values, label=None, color=None):
    """Median line over trials with the band between the quartiles (:func:`quartile_band`)."""
    lower, median, upper = quartile_band(values)
    [line] = ax.plot(x, median, lw=1.2, label=label, color=color)
    ax.fill_between(x, lower, upper, color=line.get_color(), alpha=0.25, lw=0)


def _curve_figure(results, path, xlabel, title, keep=None):
    fig, ax = _figure("curve")
    _median_band(ax, results.iterations, results.matrix("metric"),
                 label=f"{BAND_LABEL} over {len(results.trials)} trials")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(f"{METRIC_LABEL[results.benchmark]} of the best")
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    return _save(fig, path, keep)


def figure1(results, path, keep=None):
    """Fig. 1: median and quartiles over trials of the best's balancing steps (re-test mean) vs iteration."""
    cfg = results.config
    what = {"swarm": "iteration", "gradient": "gradient step"}.get(results.method,
                                                                 "swarm iteration of the same trajectory count")
    return _curve_figure(results, path, what,
                         f"Pendulum, {results.label}: best re-tested on {cfg['retest']} trajectories", keep)


def figure2a(results, path, keep=None):
    """Fig. 2a: median and quartiles over trials of the best's steps to goal vs epoch."""
    return _curve_figure(results, path, "epoch",
                         f"Mountain car, {results.label}: best re-tested on {results.config['retest']} trajectories",
                         keep)


def figure3b(results, path, keep=None):
    """Fig. 3b: median and quartiles of the steps in the goal box vs iteration, with the best trial."""
    fig, ax = _figure("curve")
    metric = results.matrix("metric")
    _median_band(ax, results.iterations, metric, label=f"{BAND_LABEL} over {len(results.trials)} trials")
    ax.plot(results.iterations, metric[np.argmax(metric[:, -1])], lw=0.8, color="grey", label="best trial")
    ax.set_xlabel("iteration")
    ax.set_ylabel("steps in goal box (of 2000)")
    ax.set_title(f"Acrobot, {results.label}", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    return _save(fig, path, keep)


def typical_trial(results):
    """Index (into ``results.trials``) of the trial whose final metric is the median one."""
    final = results.matrix("metric")[:, -1]
    return int(np.argsort(final)[(len(final) - 1) // 2])


def steps_to_goal_grid(problem, params, trajectories=10, key=0):
    """Fig. 2b/2c data: mean steps to goal from each of the 50 x 50 start states (x outer, x_dot inner).

    Start states x_i = -1.2 + 1.7 i/49, x_dot_j = -0.07 + 0.14 j/49
    (``benchmarks.md``), ``trajectories`` episodes from each; returns (50, 50).
    """
    xs = np.linspace(-1.2, 0.5, GRID)
    vs = np.linspace(-0.07, 0.07, GRID)
    starts = np.repeat(np.stack(np.meshgrid(xs, vs, indexing="ij"), axis=-1).reshape(-1, 2), trajectories, axis=0)
    episodes = np.arange(starts.shape[0], dtype=np.int64)[None, :]
    steps = problem.rollout(params, episodes, key, starts=starts).steps
    return steps.reshape(GRID, GRID, trajectories).mean(axis=2)


def heatmap(grid, path, title, keep=None):
    """One heat map of Fig. 2b/2c: position on x, velocity on y, colour clipped at 200 steps."""
    fig, ax = _figure("heatmap")
    image = ax.imshow(np.minimum(grid, HEATMAP_CLIP).T, origin="lower", aspect="auto", cmap="viridis",
                      extent=(-1.2, 0.5, -0.07, 0.07), vmin=0, vmax=HEATMAP_CLIP)
    fig.colorbar(image, ax=ax, label=f"mean steps to goal (clipped at {HEATMAP_CLIP:.0f})")
    ax.set_xlabel("position x")
    ax.set_ylabel("velocity dx/dt")
    ax.set_title(title, fontsize=9)
    return _save(fig, path, keep)


def heatmap_key(trial):
    """The rollout key of a trial's Fig. 2b/2c episodes (from its seed, apart from its training streams)."""
    return rollout_key(np.random.SeedSequence([*trial["seed"], 2026]))


def figures2bc(results, out_dir, trajectories=10, trial=None, keep=None):
    """Fig. 2b and 2c for ``trial`` (default: the typical one); returns the two paths and the grids."""
    k = typical_trial(results) if trial is None else trial
    t = results.trials[k]
    problem = make_problem("mountain_car", **results.config["problem"])
    key = heatmap_key(t)
    paths, grids = [], []
    for name, params, when in (("fig2b.png", t["initial_best"], "initial best (epoch 0)"),
                               ("fig2c.png", t["final_best"], f"best after {t['iteration'][-1]} epochs")):
        grid = steps_to_goal_grid(problem, np.asarray(params), trajectories, key)
        grids.append(grid)
        paths.append(heatmap(grid, os.path.join(out_dir, name),
                             f"Mountain car, trial {t['trial']}: {when}\nmean over start grid "
                             f"{grid.mean():.0f} steps (max {grid.max():.0f})", keep))
    return paths, grids


def tip_height(th1, th2):
    """Height of the acrobot's tip above the pivot in m: l1 sin(th1) + l2 sin(th1 + th2) (th1 = pi/2 upright)."""
    return ACRO_L1 * np.sin(th1) + ACRO_L2 * np.sin(th1 + th2)


def figure3c(results, path, trial=None, keep=None):
    """Fig. 3c: the best final acrobot policy's episode: angles, torque and tip height over 20 s."""
    final = results.matrix("metric")[:, -1]
    k = int(np.argmax(final)) if trial is None else trial
    t = results.trials[k]
    problem = make_problem("acrobot", **results.config["problem"])
    r = problem.rollout(np.asarray(t["final_best"]), np.zeros((1, 1), dtype=np.int64), 0, record=True)
    n = int(r.steps[0, 0])
    states, torque = r.states[0, 0, :n + 1], r.commands[0, 0, :n]
    time_s = np.arange(n + 1) * ACRO_DT
    fig, axes = _figure("trajectory", nrows=3, sharex=True)
    # As published and as replay --png draws them: th1 wrapped into [-pi/2, 3pi/2], th2 into [-pi, pi].
    axes[0].plot(*wrap_breaks(time_s, states[:, 0]), label="theta1 (pi/2 = up; shaded: its goal range)")
    axes[0].plot(*wrap_breaks(time_s, states[:, 1]), label="theta2 (relative)")
    mark_acrobot_goal(axes[0])            # th1's goal range (both angles share this panel)
    axes[0].set_ylabel("angle (rad)")
    axes[0].legend(fontsize=7, loc="best")
    axes[1].plot(time_s[:-1], torque, lw=0.8, color="C2")
    axes[1].set_ylabel("torque (N m)")
    axes[2].plot(time_s, tip_height(states[:, 0], states[:, 1]), color="C3")
    axes[2].axhline(ACRO_L1 + ACRO_L2, color="grey", lw=0.6, ls=":", label="upright")
    axes[2].axhline(ACRO_L1 * math.sin(math.pi / 4), color="C2", lw=0.6, ls="--",
                    label="lowest tip in the goal box")
    axes[2].legend(fontsize=7, loc="best")
    axes[2].set_ylabel("tip height (m)")
    axes[2].set_xlabel("time (s)")
    axes[0].set_title(f"Acrobot, trial {t['trial']}: {final[k]:.0f} of 2000 steps in the goal box", fontsize=10)
    for ax in axes:
        ax.grid(alpha=0.3)
    return _save(fig, path, keep)


def _trajectory_table(runs):
    """Markdown table: trajectories to a 3000-step pendulum policy, per run.

    Statistics over the trials that got there, and a mean over all trials
    that counts a trial that never got there at the budget's end (a lower bound).
    """
    lines = ["| method | trials | reached 3000 | trajectories to 3000: mean | median | min | max | "
             "mean, unreached at budget | budget |", "|---|---|---|---|---|---|---|---|---|"]
    for res in runs:
        _, traj = res.first_reaching(PENDULUM_TARGET)
        reached = np.isfinite(traj)
        budget = int(_nominal_trajectories(res)[-1])
        stats = ([f"{np.mean(traj[reached]):.0f}", f"{np.median(traj[reached]):.0f}", f"{np.min(traj[reached]):.0f}",
                  f"{np.max(traj[reached]):.0f}"] if reached.any() else ["-"] * 4)
        censored = np.where(reached, traj, budget).mean()
        lines.append(f"| {res.label} | {len(res.trials)} | {share_text(reached.mean(), len(res.trials))} | "
                     + " | ".join(stats) + f" | {'>= ' if not reached.all() else ''}{censored:.0f} | {budget} |")
    return "\n".join(lines)


def _nominal_trajectories(res):
    """The trajectory axis of a run: the cumulative count of its longest trial (all trials pay the same per row)."""
    t = res.matrix("trajectories")
    return t[int(np.argmax(t[:, -1]))]


def comparison_figure(runs, path, keep=None):
    """Swarm vs gradient on the pendulum, against training trajectories (log axis).

    Left: median and quartiles over trials of the balancing steps of the best (swarm)
    or current (gradient) policy. Right: share of trials whose policy has
    reached 3000 steps on every re-test trajectory by then.
    """
    fig, (left, right) = _figure("wide", ncols=2)
    for k, res in enumerate(runs):
        x = np.maximum(_nominal_trajectories(res), 1)
        _median_band(left, x, res.matrix("metric"), label=f"{res.label}, {len(res.trials)} trials", color=f"C{k}")
        _, traj = res.first_reaching(PENDULUM_TARGET)
        share = [(traj <= v).mean() for v in x]  # NaN (never) compares False
        right.step(x, share, where="post", color=f"C{k}", label=res.label)
    for ax in (left, right):
        ax.set_xscale("log")
        ax.set_xlabel("training trajectories")
        ax.grid(alpha=0.3)
    left.set_ylabel(f"balancing steps ({BAND_LABEL})")
    right.set_ylabel("share of trials at 3000 steps")
    right.set_ylim(-0.02, 1.02)
    left.legend(fontsize=7, loc="upper left")
    fig.suptitle("Pendulum: MCSPS vs likelihood-ratio policy gradient (GPOMDP)", fontsize=10)
    return _save(fig, path, keep)


def method_slug(res):
    """The file-name suffix of a non-swarm run: ``gradient``, ``cmaes``, ``nevergrad_ngopt`` (plus ``_p<P>``
    for a population and ``_estimate`` for the best-estimate pick)."""
    if res.method == "gradient":
        return "gradient"
    settings = res.config["baseline"]
    slug = res.method.replace(":", "_").lower()
    if settings.get("population"):
        slug += f"_p{settings['population']}"
    return slug + ("_estimate" if settings.get("pick") == "estimate" else "")


def _is_baseline(res):
    return res.method not in ("swarm", "gradient")


def compared_runs(runs):
    """Per benchmark with a baseline run: ``(benchmark, budget, runs)``, the runs in legend order: the swarm
    (its first run with re-estimated personal bests), the gradient, then the baselines as given. ``budget``:
    the swarm run's trajectories per trial (else the smallest of the others'), where the table compares."""
    out = []
    for benchmark in dict.fromkeys(r.benchmark for r in runs):
        mine = [r for r in runs if r.benchmark == benchmark]
        if not any(_is_baseline(r) for r in mine):
            continue
        swarm = [r for r in mine if r.method == "swarm" and r.config["swarm"]["personal_best"] == "reestimate"][:1]
        others = [r for r in mine if r.method == "gradient"] + [r for r in mine if _is_baseline(r)]
        budget = budget_of(swarm[0]) if swarm else min(budget_of(r) for r in others)
        out.append((benchmark, budget, swarm + others))
    return out


def methods_figure(benchmark, budget, runs, path, keep=None):
    """Every method's re-test metric against training trajectories on one benchmark (median and quartile
    band over trials, log axis), the swarm's budget marked."""
    fig, ax = _figure("wide")
    for k, res in enumerate(runs):
        x = np.maximum(_nominal_trajectories(res), 1)
        _median_band(ax, x, res.matrix("metric"), label=f"{res.label}, {len(res.trials)} trials", color=f"C{k}")
    ax.axvline(budget, color="grey", lw=0.8, ls=":", label=f"the swarm's budget, {budget:,} trajectories")
    ax.set_xscale("log")
    # From the first row that used trajectories (the gradient's row 0, its initial policy, used none).
    first = min(float(t[t > 0].min()) for t in (_nominal_trajectories(r) for r in runs) if (t > 0).any())
    ax.set_xlim(left=first / 1.2)
    ax.set_xlabel("training trajectories")
    ax.set_ylabel(f"{METRIC_LABEL[benchmark]} (median, 25-75 %)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="best")
    retest = runs[0].config["retest"]
    ax.set_title(f"{benchmark.replace('_', ' ').capitalize()}: MCSPS against the baselines, re-tested on "
                 f"{retest} trajector{'y' if retest == 1 else 'ies'}", fontsize=10)
    return _save(fig, path, keep)


def _number(value, digits=0):
    return "-" if value is None or not np.isfinite(value) else f"{value:,.{digits}f}"


def methods_table(benchmark, budget, runs):
    """Markdown table: every method's re-test metric at ``budget`` training trajectories (and, on the
    pendulum, the trials at 3000 steps within it and the trajectories they needed)."""
    pendulum = benchmark == "pendulum"
    header = ["method", "trials", f"{METRIC_LABEL[benchmark]} at {budget:,} trajectories: median (quartiles)",
              "mean +- std"] + (["reached 3000", "trajectories to 3000: mean", "median"] if pendulum else [])
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for res in runs:
        row = comparison_row(res, budget)
        cells = [res.label, str(row["trials"]),
                 f"{_number(row['at_budget_median'], 1)} ({_number(row['at_budget_q25'], 1)} to "
                 f"{_number(row['at_budget_q75'], 1)})",
                 f"{_number(row['at_budget_mean'], 1)} +- {_number(row['at_budget_std'], 1)}"]
        if pendulum:
            cells += [f"{row['reached_3000']} of {row['trials']}", _number(row["trajectories_to_3000_mean"]),
                      _number(row["trajectories_to_3000_median"])]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _ablation_table(runs):
    lines = ["| personal best | trials | final balancing steps (mean +- std) | at 3000 at the end | "
             "reached 3000 | mean iteration to 3000 | training trajectories |", "|---|---|---|---|---|---|---|"]
    for res in runs:
        h = headline(res)
        lines.append(f"| {res.config['swarm']['personal_best']} | {h['trials']} | {h['final_metric_mean']:.0f} +- "
                     f"{h['final_metric_std']:.0f} | {share_text(h['share_final_at_3000'], h['trials'])} | "
                     f"{share_text(h['share_reached_3000'], h['trials'])} | {h['mean_iteration_to_3000']:.1f} | "
                     f"{h['trajectories_final_mean']:.0f} |")
        if "share_selected_at_3000" in h:  # --final-selection: the chosen personal best, confirmation re-test
            lines.append(f"| {res.config['swarm']['personal_best']}, final selection | {h['trials']} | "
                         f"{h['selected_metric_mean']:.0f} +- {h['selected_metric_std']:.0f} | "
                         f"{share_text(h['share_selected_at_3000'], h['trials'])} | - | - | "
                         f"{h['trajectories_final_mean']:.0f} "
                         f"+ {h['selection_trajectories_mean']:.0f} selection |")
    return "\n".join(lines)


def ablation_figure(runs, path, keep=None):
    """Personal best re-estimated / kept / averaged: median and quartiles of balancing steps vs iteration."""
    fig, ax = _figure("curve")
    for k, res in enumerate(runs):
        _median_band(ax, res.iterations, res.matrix("metric"), color=f"C{k}",
                  label=f"{res.config['swarm']['personal_best']} ({len(res.trials)} trials)")
    ax.set_xlabel("iteration")
    ax.set_ylabel(f"balancing steps of the best ({BAND_LABEL})")
    ax.set_title("Pendulum: what the swarm does with a personal best's estimate", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    return _save(fig, path, keep)


def draw(paths, out_dir, grid_trajectories=10, keep=None):
    """Every figure and table that the results files at ``paths`` support; returns the files written.

    ``keep``: a dict that receives each Figure under its file name, left open (for tests)."""
    runs = [load_results(p) for p in paths]  # every file checked before anything is written
    for r in runs:
        if r.torn_line is not None:
            print(f"report: {torn_note(r.path, r.torn_line)}", file=sys.stderr)
    os.makedirs(out_dir, exist_ok=True)
    empty = [r.path for r in runs if not r.trials]
    if empty:
        raise ValueError(f"no finished trial in {', '.join(empty)}")
    written, summary = [], ["# Results", ""]
    for res in runs:
        summary += ["```", format_headline(headline(res)), "```", ""]
        if res.benchmark == "pendulum":
            if res.method != "swarm":
                name = f"fig1_{method_slug(res)}.png"
            else:
                mode = res.config["swarm"]["personal_best"]
                name = "fig1.png" if mode == "reestimate" else f"fig1_{mode}.png"
            written.append(figure1(res, os.path.join(out_dir, name), keep))
        elif res.method != "swarm":  # no heat maps or Fig. 3c: those show the swarm's policies
            if res.benchmark == "mountain_car":
                written.append(figure2a(res, os.path.join(out_dir, f"fig2a_{method_slug(res)}.png"), keep))
            elif res.benchmark == "acrobot":
                written.append(figure3b(res, os.path.join(out_dir, f"fig3b_{method_slug(res)}.png"), keep))
        elif res.benchmark == "mountain_car":
            written.append(figure2a(res, os.path.join(out_dir, "fig2a.png"), keep))
            written += figures2bc(res, out_dir, grid_trajectories, keep=keep)[0]
        elif res.benchmark == "acrobot":
            written.append(figure3b(res, os.path.join(out_dir, "fig3b.png"), keep))
            written.append(figure3c(res, os.path.join(out_dir, "fig3c.png"), keep=keep))
    pendulum = [r for r in runs if r.benchmark == "pendulum"]
    swarms = [r for r in pendulum if r.method == "swarm"]
    if swarms and any(r.method == "gradient" for r in pendulum):
        compared = [r for r in swarms if r.config["swarm"]["personal_best"] == "reestimate"][:1] + [
            r for r in pendulum if r.method == "gradient"]
        written.append(comparison_figure(compared, os.path.join(out_dir, "comparison.png"), keep))
        summary += ["## Trajectories to a 3000-step pendulum policy", "", _trajectory_table(compared), ""]
    for benchmark, budget, compared in compared_runs(runs):
        written.append(methods_figure(benchmark, budget, compared, os.path.join(out_dir, f"comparison_{benchmark}.png"),
                                      keep))
        summary += [f"## {benchmark.replace('_', ' ').capitalize()}: every method at the swarm's budget", "",
                    methods_table(benchmark, budget, compared), ""]
    if len({r.config["swarm"]["personal_best"] for r in swarms}) > 1:
        order = {"reestimate": 0, "keep": 1, "average": 2}
        ablation = sorted(swarms, key=lambda r: order[r.config["swarm"]["personal_best"]])
        written.append(ablation_figure(ablation, os.path.join(out_dir, "ablation.png"), keep))
        summary += ["## Personal best: re-estimated, kept or averaged", "", _ablation_table(ablation), ""]
    summary_path = os.path.join(out_dir, "summary.md")
    write_text(summary_path, "\n".join(summary))
    written.append(summary_path)
    return written


def build_parser():
    p = argparse.ArgumentParser(prog="report", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("results", nargs="+", help="results.jsonl files or directories holding one")
    p.add_argument("--out", required=True, help="directory for the PNG figures and summary.md")
    p.add_argument("--grid-trajectories", type=int, default=10,
                   help="episodes per start state in the Fig. 2b/2c heat maps (default 10)")
    return p


def main(argv=None):
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.grid_trajectories < 1:
        parser.error("--grid-trajectories must be >= 1")
    try:
        written = draw(args.results, args.out, args.grid_trajectories)
    except (OSError, ValueError) as exc:  # a results file's fault names the file, the line and the field
        parser.exit(2, f"{parser.prog}: error: {exc}\n")
    for path in written:
        print(path)
    with open(written[-1], encoding="utf-8") as f:
        print(f.read())
    return 0

