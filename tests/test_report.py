"""Figures and tables from results files (mcsps_ros.report)."""

import matplotlib.image
import numpy as np
import pytest

from mcsps_ros import experiment, report
from mcsps_ros.problems import make_problem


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
        "pendulum": _run(tmp, "pendulum", ["--trials", "2", "--iterations", "3", "--retest", "20"]),
        "keep": _run(tmp, "keep", ["--trials", "2", "--iterations", "3", "--retest", "20", "--personal-best",
                                   "keep"]),
        "gradient": _run(tmp, "gradient", ["--method", "gradient", "--trials", "2", "--iterations", "6",
                                           "--retest", "20", "--retest-every", "3"]),
        "mountain_car": _run(tmp, "car", ["--benchmark", "mountain_car", "--trials", "2", "--iterations", "2",
                                          "--trajectories", "3", "--retest", "20"]),
        "acrobot": _run(tmp, "acrobot", ["--benchmark", "acrobot", "--trials", "2", "--iterations", "3"]),
    }


EXPECTED = {"fig1.png": "curve", "fig1_keep.png": "curve", "fig1_gradient.png": "curve", "fig2a.png": "curve",
            "fig2b.png": "heatmap", "fig2c.png": "heatmap", "fig3b.png": "curve", "fig3c.png": "trajectory",
            "comparison.png": "wide", "ablation.png": "curve"}


def test_report_draws_every_figure(runs, tmp_path, capsys):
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


def test_single_file_draws_only_its_figures(runs, tmp_path):
    written = report.draw([runs["acrobot"]], tmp_path, grid_trajectories=1)
    assert sorted(p.rsplit("/", 1)[-1] for p in written) == ["fig3b.png", "fig3c.png", "summary.md"]


def test_steps_to_goal_grid():
    problem = make_problem("mountain_car")
    grid = report.steps_to_goal_grid(problem, np.zeros(30), trajectories=1, key=3)
    assert grid.shape == (50, 50)
    assert np.all((grid >= 1) & (grid <= 1500))
    # start states next to the goal moving right arrive at once; the grid's last row is x = 0.5 - tiny step
    assert grid[-1, -1] <= 2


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
