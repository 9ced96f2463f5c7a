"""Figures and tables from results files (mcsps_ros.reproduction.report)."""

import json

import matplotlib.image
import numpy as np
import pytest

import plant_equations as eq
from mcsps_ros.core.problems import make_problem
from mcsps_ros.recording import replay
from mcsps_ros.reproduction import experiment, report
from mcsps_ros.reproduction.results import share_text


def _run(tmp_path, name, argv):
    out = tmp_path / name
    args = experiment.build_parser().parse_args(argv + ["--out", str(out)])
    config = experiment.make_config(args)
    experiment.run_experiment(config, args.seed, str(out), workers=1, progress=False)
    return out


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("runs")
    return {
        "pendulum": _run(tmp, "pendulum", ["--trials", "2", "--iterations", "10", "--retest", "20"]),
        "keep": _run(tmp, "keep", ["--trials", "2", "--iterations", "3", "--retest", "20", "--personal-best",
                                   "keep"]),
        "gradient": _run(tmp, "gradient", ["--method", "gradient", "--trials", "2", "--iterations", "6",
                                           "--retest", "20", "--retest-every", "3"]),
        "mountain_car": _run(tmp, "car", ["--benchmark", "mountain_car", "--trials", "2", "--iterations", "2",
                                          "--trajectories", "3", "--retest", "20"]),
        "acrobot": _run(tmp, "acrobot", ["--benchmark", "acrobot", "--trials", "2", "--iterations", "10"]),
    }


EXPECTED = {"fig1.png": "curve", "fig1_keep.png": "curve", "fig1_gradient.png": "curve", "fig2a.png": "curve",
            "fig2b.png": "heatmap", "fig2c.png": "heatmap", "fig3b.png": "curve", "fig3c.png": "trajectory",
            "comparison.png": "wide", "ablation.png": "curve"}


def trials(run):
    """The trials of a run's results file, read here as plain JSON (not through mcsps_ros.reproduction.results)."""
    with open(run / "results.jsonl") as f:
        rows = [json.loads(line) for line in f]
    return [r for r in rows if r["kind"] == "trial"]


def metric_matrix(run):
    return np.array([t["metric"] for t in trials(run)], dtype=float)


def check_median_band(ax, index, x, metric, bounds=None):
    """Curve ``index`` of ``ax`` plots the median over trials against ``x``, with the band between the 25th
    and 75th percentiles filled (``bounds``: the metric's range, which the band must not leave)."""
    line, band = ax.lines[index], ax.collections[index]
    lower, median, upper = np.percentile(metric, [25, 50, 75], axis=0)
    np.testing.assert_allclose(line.get_xdata(), x)
    np.testing.assert_allclose(line.get_ydata(), median)
    [path] = band.get_paths()
    vertices = path.vertices
    for k, xk in enumerate(x):
        ys = vertices[np.isclose(vertices[:, 0], xk), 1]
        assert ys.min() == pytest.approx(lower[k]) and ys.max() == pytest.approx(upper[k]), k
    if bounds is not None:
        assert bounds[0] <= vertices[:, 1].min() and vertices[:, 1].max() <= bounds[1]
    assert "median, 25-75 % band" in line.get_label() or "median, 25-75 % band" in ax.get_ylabel()


def test_report_draws_every_figure_at_its_size(runs, tmp_path, capsys):
    out = tmp_path / "figures"
    assert report.main([str(p) for p in runs.values()] + ["--out", str(out), "--grid-trajectories", "1"]) == 0
    for name, kind in EXPECTED.items():
        path = out / name
        assert path.exists(), name
        height, width = matplotlib.image.imread(path).shape[:2]
        assert (width, height) == report.pixels(kind), name
        assert path.stat().st_size < 200_000
    summary = (out / "summary.md").read_text()
    assert "Trajectories to a 3000-step pendulum policy" in summary
    assert "| keep | 2 |" in summary
    assert "fig3c.png" in capsys.readouterr().out


@pytest.fixture(scope="module")
def figures(runs, tmp_path_factory):
    """Every Figure report draws from the runs, left open so the tests read back what is plotted."""
    import matplotlib.pyplot as plt

    keep = {}
    report.draw(list(runs.values()), tmp_path_factory.mktemp("figures"), grid_trajectories=1, keep=keep)
    yield keep
    for fig in keep.values():
        plt.close(fig)


@pytest.mark.parametrize("name, run", [("fig1.png", "pendulum"), ("fig1_keep.png", "keep"),
                                       ("fig1_gradient.png", "gradient"), ("fig2a.png", "mountain_car")])
def test_curves_plot_median_and_quartiles_of_the_results_file(figures, runs, name, run):
    [ax] = figures[name].axes
    rows = trials(runs[run])
    bounds = (0, 3000) if name.startswith("fig1") else (1, 1500)
    check_median_band(ax, 0, np.array(rows[0]["iteration"], dtype=float), metric_matrix(runs[run]), bounds)


def test_the_band_stays_within_the_metrics_bounds_where_mean_std_does_not():
    # Nine trials at the 3000-step cap and one that fell at 100: mean + std passes 3000, the quartiles do not.
    metric = np.array([[3000.0]] * 9 + [[100.0]])
    assert metric.mean() + metric.std() > 3000
    lower, median, upper = report.quartile_band(metric)
    assert (lower[0], median[0], upper[0]) == (3000.0, 3000.0, 3000.0)


def test_fig3b_plots_mean_and_the_best_trial(figures, runs):
    [ax] = figures["fig3b.png"].axes
    metric = metric_matrix(runs["acrobot"])
    x = np.array(trials(runs["acrobot"])[0]["iteration"], dtype=float)
    check_median_band(ax, 0, x, metric, (0, 2000))
    [best] = [line for line in ax.lines if line.get_label() == "best trial"]
    np.testing.assert_allclose(best.get_ydata(), metric[np.argmax(metric[:, -1])])


def test_fig3c_plays_the_best_final_policy(figures, runs):
    rows = trials(runs["acrobot"])
    best = max(rows, key=lambda t: t["metric"][-1])
    assert best["final_best"] != best["initial_best"]   # else the wrong vector would go unnoticed
    angles, torque, height = figures["fig3c.png"].axes
    tau = torque.lines[0].get_ydata()
    np.testing.assert_allclose(torque.lines[0].get_xdata(), 0.01 * np.arange(2000))   # 20 s at dt = 0.01 s
    # The episode of the best trial's final parameters (rollouts follow benchmarks.md: test_rollout.py), the
    # angles as published: wrapped, with a NaN break at each wrap so that no line crosses the axes.
    r = make_problem("acrobot").rollout(np.array(best["final_best"]), [[0]], 0, record=True)
    th1, th2 = r.states[0, 0, :, 0], r.states[0, 0, :, 1]
    for line, angle in zip(angles.lines[:2], (th1, th2)):
        x, y = replay.wrap_breaks(0.01 * np.arange(2001), angle)
        np.testing.assert_allclose(line.get_xdata(), x)
        np.testing.assert_array_equal(line.get_ydata(), y)
        np.testing.assert_array_equal(y[np.isfinite(y)], angle)          # every sample, unchanged
    assert np.all((-np.pi / 2 <= th1) & (th1 <= 3 * np.pi / 2))
    np.testing.assert_array_equal(tau, r.commands[0, 0])
    assert any(p.get_label() == "goal box" for p in angles.patches)    # th1's band [pi/4, 3pi/4]
    assert r.rewards[0, 0].sum() == best["metric"][-1]   # deterministic: the re-test is this episode
    # Tip height l1 sin th1 + l2 sin(th1 + th2) with l1 = l2 = 1 m (th1 = pi/2 upright).
    np.testing.assert_allclose(height.lines[0].get_ydata(), np.sin(th1) + np.sin(th1 + th2), atol=1e-12)
    assert f"trial {best['trial']}: {best['metric'][-1]:.0f} of 2000 steps" in angles.get_title()


@pytest.mark.parametrize("name, which", [("fig2b.png", "initial_best"), ("fig2c.png", "final_best")])
def test_heat_maps_show_the_typical_trials_policies(figures, runs, name, which):
    rows = trials(runs["mountain_car"])
    final = [t["metric"][-1] for t in rows]
    typical = rows[int(np.argsort(final)[(len(final) - 1) // 2])]   # the median final metric
    image_ax = figures[name].axes[0]
    [image] = image_ax.images
    grid = report.steps_to_goal_grid(make_problem("mountain_car"), np.array(typical[which]), 1,
                                     report.heatmap_key(typical))
    np.testing.assert_array_equal(image.get_array(), np.minimum(grid, 200).T)   # position on x, velocity on y
    assert image.get_extent() == [-1.2, 0.5, -0.07, 0.07]
    assert f"trial {typical['trial']}" in image_ax.get_title()


def test_comparison_plots_trajectories_and_share_at_3000(figures, runs):
    left, right = figures["comparison.png"].axes
    for k, run in enumerate(("pendulum", "gradient")):
        rows = trials(runs[run])
        longest = max(rows, key=lambda t: t["trajectories"][-1])
        x = np.maximum(np.array(longest["trajectories"], dtype=float), 1)
        check_median_band(left, k, x, metric_matrix(runs[run]), (0, 3000))
        # Share of trials whose metric has reached 3000 by each trajectory count.
        first = [next((t["trajectories"][i] for i, m in enumerate(t["metric"]) if m >= 3000), np.inf)
                 for t in rows]
        share = [np.mean([f <= v for f in first]) for v in x]
        if run == "pendulum":
            assert 0 < share[-1], "no swarm trial reached 3000: the share curve would test nothing"
        np.testing.assert_allclose(right.lines[k].get_xdata(), x)
        np.testing.assert_allclose(right.lines[k].get_ydata(), share)


def test_ablation_plots_one_mean_curve_per_mode(figures, runs):
    [ax] = figures["ablation.png"].axes
    for k, run in enumerate(("pendulum", "keep")):   # reestimate first, then keep
        x = np.array(trials(runs[run])[0]["iteration"], dtype=float)
        check_median_band(ax, k, x, metric_matrix(runs[run]), (0, 3000))
    assert [t.get_text().split(" ")[0] for t in ax.get_legend().get_texts()] == ["reestimate", "keep"]


def test_single_file_draws_only_its_figures(runs, tmp_path):
    written = report.draw([runs["acrobot"]], tmp_path, grid_trajectories=1)
    assert sorted(p.rsplit("/", 1)[-1] for p in written) == ["fig3b.png", "fig3c.png", "summary.md"]


def test_steps_to_goal_grid_follows_the_equations_from_each_start_state():
    problem = make_problem("mountain_car")
    grid = report.steps_to_goal_grid(problem, np.zeros(30), trajectories=1, key=3)
    assert grid.shape == (50, 50)
    assert np.all((grid >= 1) & (grid <= 1500))
    # A policy that pushes right with probability 1 - 1e-43: every start state's steps follow from the
    # car's equations alone (plant_equations.py), on the 50 x 50 grid of benchmarks.md (x outer).
    right = np.zeros(30)
    right[20] = 100.0
    grid = report.steps_to_goal_grid(problem, right, trajectories=2, key=3)
    expected = np.empty((50, 50))
    for i in range(50):
        for j in range(50):
            state, steps, done = (-1.2 + 1.7 * i / 49, -0.07 + 0.14 * j / 49), 0, False
            while not done and steps < 1500:
                state, _, done = eq.car_next(*state, 1.0)
                steps += 1
            expected[i, j] = steps
    np.testing.assert_array_equal(grid, expected)
    assert 1 < len(np.unique(expected)) and expected.max() == 1500   # both kinds of start states occur


def test_tip_height_sign_convention():
    assert report.tip_height(np.pi / 2, 0.0) == pytest.approx(2.0)        # upright
    assert report.tip_height(1.5 * np.pi, 0.0) == pytest.approx(-2.0)     # hanging down (start)
    assert report.tip_height(np.pi / 2, np.pi / 2) == pytest.approx(1.0)  # link 2 horizontal


def test_bad_results_file_is_a_clear_error(tmp_path, capsys):
    bad = tmp_path / "results.jsonl"
    bad.write_text('{"kind": "header", "format": "other"}\n')
    with pytest.raises(SystemExit) as exc:
        report.main([str(bad), "--out", str(tmp_path / "o")])
    assert exc.value.code == 2
    assert "not an mcsps_ros results file" in capsys.readouterr().err


def test_fig3c_and_replay_png_plot_the_same_angles_for_the_same_episode(figures, runs, tmp_path):
    """One convention in both figures: the recording of the best final policy's episode (key 0, episode 0, as
    Fig. 3c rolls it out), drawn by replay --png, has exactly Fig. 3c's theta1 and theta2 values."""
    import matplotlib.pyplot as plt

    from mcsps_ros.recording.bag import read_recording, record_best_policy

    best = max(trials(runs["acrobot"]), key=lambda t: t["metric"][-1])
    path = tmp_path / "best.mcap"
    record_best_policy(make_problem("acrobot"), np.array(best["final_best"]), path, key=0, episodes=1)
    fig, _ = replay.draw(read_recording(path))
    try:
        for panel in (0, 1):
            np.testing.assert_array_equal(fig.axes[panel].lines[0].get_ydata(),
                                          figures["fig3c.png"].axes[0].lines[panel].get_ydata())
        assert any(p.get_label() == "goal box" for p in fig.axes[0].patches)
    finally:
        plt.close(fig)


def test_shares_print_counts_and_one_decimal():
    assert share_text(998 / 1000, 1000) == "998 of 1000 (99.8 %)"
    assert share_text(1.0, 1000) == "1000 of 1000 (100.0 %)"
    assert share_text(1 / 3, 3) == "1 of 3 (33.3 %)"
    assert share_text(0.0, 0) == "0 of 0"
