"""The baselines (mcsps_ros.core.baselines) through the experiment runner: budgets, accounting, seeds, routes."""

import json
import sys

import numpy as np
import pytest

from mcsps_ros.core import baselines
from mcsps_ros.core.lockstep import run_lockstep
from mcsps_ros.core.problems import make_problem
from mcsps_ros.core.search import serve
from mcsps_ros.reproduction import experiment, report
from mcsps_ros.reproduction.results import (FILENAME, ResultsFileError, comparison_row, load_results, metric_at)

# Small budgets: 4 pendulum sweeps (225 trajectories), 1 mountain-car epoch at M = 2 (150 trajectories).
PENDULUM = ["--benchmark", "pendulum", "--iterations", "4", "--retest", "20"]
CAR = ["--benchmark", "mountain_car", "--iterations", "1", "--trajectories", "2", "--retest", "10"]
METHODS = ["cmaes", "random", "nevergrad:NGOpt", "nevergrad:PSO"]
SEED = 11
LABELS = {"cmaes": f"CMA-ES (sigma {baselines.DEFAULT_SIGMA:g} of the box, population 14)", "random": "random search",
          "nevergrad:NGOpt": "nevergrad NGOpt", "nevergrad:PSO": "nevergrad PSO"}


def config_of(argv):
    return experiment.make_config(experiment.build_parser().parse_args(argv + ["--out", "unused"]))


def trial_lines(path):
    """A results file's trial lines, wall times left out, sorted by index."""
    out = []
    for line in open(path, encoding="utf-8"):
        try:
            obj = json.loads(line)
        except json.JSONDecodeError:
            continue
        if obj.pop("kind") == "trial":
            obj.pop("seconds")
            obj.pop("wall_seconds")
            out.append(obj)
    return sorted(out, key=lambda t: t["trial"])


def without_times(record):
    return {k: v for k, v in record.items() if k not in ("seconds", "wall_seconds")}


def run_file(tmp, name, argv, trials=2):
    out = tmp / name
    args = experiment.build_parser().parse_args(argv + ["--trials", str(trials), "--seed", str(SEED), "--out", str(out)])
    config = experiment.make_config(args)
    experiment.run_experiment(config, args.seed, str(out), workers=1, progress=False)
    return out / FILENAME


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """Results files of every method on both benchmarks and of the swarm: two trials each on the pendulum, the
    baselines one on the mountain car."""
    tmp = tmp_path_factory.mktemp("baselines")
    out = {}
    for bench, argv in (("pendulum", PENDULUM), ("mountain_car", CAR)):
        out[bench, "swarm"] = run_file(tmp, f"{bench}_swarm", argv)
        for method in METHODS:
            out[bench, method] = run_file(tmp, f"{bench}_{method.replace(':', '_')}", argv + ["--method", method],
                                          trials=2 if bench == "pendulum" else 1)
    return out


@pytest.mark.parametrize("bench", ["pendulum", "mountain_car"])
@pytest.mark.parametrize("method", METHODS)
def test_every_method_runs_to_the_swarms_budget_and_reads_back(files, bench, method):
    swarm, res = load_results(files[bench, "swarm"]), load_results(files[bench, method])
    assert res.method == method and res.config["baseline"] == {"population": None, "sigma": baselines.DEFAULT_SIGMA,
                                                              "pick": baselines.DEFAULT_PICK}
    assert res.footer["trials_finished"] == (2 if bench == "pendulum" else 1) and not res.footer["interrupted"]
    for t, s in zip(res.trials, swarm.trials):
        # One row per swarm iteration, at the swarm's own trajectory count of that iteration.
        assert t["iteration"] == s["iteration"] and t["trajectories"] == s["trajectories"]
        assert all(0 < m <= 3000 for m in t["metric"])
        assert t["method_settings"]["method"] == method
        assert len(t["final_best"]) == len(t["initial_best"]) == 30
        assert np.all(np.abs(t["final_best"]) <= 100)
    assert res.label == LABELS[method]


@pytest.mark.parametrize("method", ["cmaes", "random", "nevergrad:NGOpt"])
def test_every_trajectory_is_counted_and_only_those_the_estimates_use(method):
    config = config_of(PENDULUM + ["--method", method])
    seed = experiment.trial_seed(SEED, 0)
    search = experiment.build_method(config, seed)
    trained, retests = [0], []

    def requests():
        # drive(), counting the episodes each request runs under the training key, keeping the re-tests
        gen = search.requests(config["iterations"])
        try:
            request = next(gen)
            while True:
                assert request.key in (search.trainer.key, search.retester.key)
                if request.key == search.trainer.key:
                    trained[0] += request.episodes.size
                else:
                    retests.append(request)
                request = gen.send(serve(search.problem, request))
        except StopIteration as stop:
            return stop.value

    history = requests()
    budget = 25 + 4 * 50
    assert trained[0] == search.trainer.trajectories_used == budget == search.evaluations * 1
    assert [r.trajectories_used for r in history] == [25, 75, 125, 175, 225]
    # One re-test of 20 trajectories per row whose policy changed; an unchanged one reuses its number.
    assert 1 <= len(retests) <= len(history) and all(r.episodes.shape == (1, 20) for r in retests)
    assert sum(r.episodes.size for r in retests) == search.retester.trajectories_used
    assert all(not np.array_equal(a.params, b.params) for a, b in zip(retests, retests[1:]))


def test_mountain_car_estimates_use_m_trajectories_each():
    config = config_of(CAR + ["--method", "cmaes"])
    search = experiment.build_method(config, experiment.trial_seed(SEED, 0))
    search.run(config["iterations"])
    # M = 2: 25 M initially, then 2 x 25 M per epoch; every estimate of 2 trajectories.
    assert search.trainer.trajectories_used == 2 * 25 + 2 * 25 * 2 == 2 * search.evaluations


def test_checkpoints_are_the_swarms_trajectory_counts():
    cases = [("pendulum", ["--iterations", "2", "--retest", "5"]),
             ("pendulum", ["--iterations", "2", "--retest", "5", "--personal-best", "keep"]),
             ("mountain_car", ["--iterations", "1", "--trajectories", "3", "--retest", "5"]),
             ("acrobot", ["--iterations", "1", "--swarm-size", "9"])]
    for bench, argv in cases:
        config = config_of(["--benchmark", bench] + argv)
        record = experiment.run_trial(config, 0, experiment.trial_seed(SEED, 0))
        first, step = baselines.swarm_checkpoints(experiment.build_problem(config), config["trajectories"],
                                                  config["swarm"]["size"], config["swarm"]["personal_best"])
        assert record["trajectories"] == [first + k * step for k in range(config["iterations"] + 1)], (bench, argv)
    # A baseline on the deterministic acrobot: one trajectory per estimate, the swarm's rows.
    config = config_of(["--benchmark", "acrobot", "--iterations", "1", "--swarm-size", "9", "--method", "random"])
    record = experiment.run_trial(config, 0, experiment.trial_seed(SEED, 0))
    assert record["trajectories"] == [9, 18] and all(0 <= m <= 2000 for m in record["metric"])


@pytest.mark.parametrize("method", METHODS)
def test_the_same_seed_gives_the_same_history_alone_and_in_lockstep(files, method):
    """The fixture's file ran each trial alone; here both trials run again, interleaved in one lockstep
    group (one kernel call per round, the libraries' calls alternating): each gets its own history."""
    config = config_of(PENDULUM + ["--method", method])
    alone = trial_lines(files["pendulum", method])
    together = [without_times(r) for r in experiment.run_trials(config, list(enumerate(experiment.trial_seeds(SEED,
                                                                                                              2))))]
    assert json.loads(json.dumps(together)) == alone  # bit for bit: every float of every row, every vector
    assert alone[0]["metric"] != alone[1]["metric"] or alone[0]["final_best"] != alone[1]["final_best"]


@pytest.mark.parametrize("method, extra", [("cmaes", ["--pick", "estimate"]),
                                           ("nevergrad:TwoPointsDE", ["--population", "6"])])
def test_other_settings_give_the_same_history_alone_and_in_lockstep(method, extra):
    config = config_of(PENDULUM + ["--method", method] + extra)
    seeds = experiment.trial_seeds(SEED, 2)
    alone = without_times(experiment.run_trial(config, 1, seeds[1]))
    together = [without_times(r) for r in experiment.run_trials(config, list(enumerate(seeds)))]
    assert together[1] == alone and together[0]["metric"] != alone["metric"]


def test_pycma_gets_its_own_seed_and_leaves_the_global_generator_alone():
    import cma

    problem = make_problem("pendulum")
    search = baselines.make_baseline("cmaes", problem, seed=experiment.trial_seed(SEED, 0), retest_trajectories=5)
    outside = np.random.get_state()
    search.run(1)
    after = np.random.get_state()
    assert all(np.array_equal(a, b) for a, b in zip(outside, after))  # the caller's draws are untouched
    # pycma itself with seed s (NumPy's global generator seeded with s) asks the same first population.
    plain = cma.CMAEvolutionStrategy([0.0] * 30, search.settings()["sigma0"], {"bounds": [[-100.0] * 30, [100.0] * 30], "verbose": -9,
                                                               "seed": search.pycma_seed})
    ours = baselines.make_baseline("cmaes", problem, seed=experiment.trial_seed(SEED, 0), retest_trajectories=5)
    with ours._own_global_rng():
        ours._start(1000)
        first = np.array(ours._ask(1000))
    assert np.array_equal(first, np.array(plain.ask()))
    assert search.settings()["population"] == 14


class GlobalDrawer(baselines._Baseline):
    """A library that draws from NumPy's global generator in every call: its ask, each tell, its pick."""

    method = "global-drawer"
    _uses_global_rng = True

    def _start(self, budget):
        np.random.seed(self._seed_ints(1)[0])

    def _ask(self, room):
        return np.random.uniform(self.lower, self.upper, (min(3, room), self.lower.size))

    def _tell_one(self, j, fitness):
        np.random.random()

    def _recommendation(self):
        return np.random.uniform(self.lower, self.upper)


def test_a_library_drawing_from_the_global_generator_gets_its_own_draws_alone_and_interleaved():
    """Two such methods interleaved in one lockstep group each get the history they get alone, and the
    caller's own draws between their requests are untouched: the swap of the global generator covers each
    stretch of library calls and ends before anything else runs."""
    def method(seed):
        return GlobalDrawer(make_problem("pendulum", maths="vector"), seed=seed, retest_trajectories=3)

    def rows(history):
        return [(r.iteration, r.best_estimate, r.best_metric, r.trajectories_used, r.best_index) for r in history]

    alone = [rows(method(seed).run(6)) for seed in (1, 2)]
    assert len(alone[0]) == 7 and alone[0] != alone[1]
    caller_draws = [0]

    def drawing_between(search):
        requests = search.requests(6)
        request = next(requests)
        while True:
            np.random.random()  # the caller's own draw, between two of the method's requests
            caller_draws[0] += 1
            try:
                request = requests.send((yield request))
            except StopIteration as stop:
                return stop.value

    np.random.seed(77)
    searches = [method(seed) for seed in (1, 2)]
    together = run_lockstep([drawing_between(s) for s in searches], searches[0].problem)
    assert [rows(h) for h in together] == alone
    reference = np.random.RandomState(77)  # what np.random.seed(77) and the caller's draws alone give
    reference.random_sample(caller_draws[0])
    assert caller_draws[0] > 14 and np.random.random() == reference.random_sample()
    # Nested, the inner one swaps nothing: the draw is the method's next, as with one; the caller's is back after.
    twin = method(1)
    twin.run(6)
    with searches[0]._own_global_rng():
        with searches[0]._own_global_rng():
            nested = np.random.random()
    with twin._own_global_rng():
        single = np.random.random()
    assert nested == single and np.random.random() == reference.random_sample()


def test_population_options():
    cma_search = experiment.build_method(config_of(PENDULUM + ["--method", "cmaes", "--population", "6"]), [1, 2, 3, 4])
    request = next(cma_search.requests(4))
    assert request.params.shape == (6, 30) and cma_search.settings()["population"] == 6
    de = experiment.build_method(config_of(PENDULUM + ["--method", "nevergrad:TwoPointsDE", "--population", "6"]),
                                 [1, 2, 3, 4])
    request = next(de.requests(4))
    assert request.params.shape == (6, 30) and de.optimizer.llambda == 6 and de.settings()["num_workers"] == 6
    ngopt = experiment.build_method(config_of(PENDULUM + ["--method", "nevergrad:NGOpt"]), [1, 2, 3, 4])
    assert next(ngopt.requests(4)).params.shape == (1, 30)  # one candidate at a time, the registry's optimiser


@pytest.mark.parametrize("argv, message", [
    (["--method", "nevergrad:NGOpt", "--population", "4"], "nevergrad:NGOpt has no population option"),
    (["--method", "random", "--population", "4"], "random search has no population"),
    (["--population", "4"], "--population applies to the baselines"),
    (["--method", "cmaes", "--sigma", "0"], "CMA-ES sigma (a fraction of the box's width) must be in (0, 1]"),
    (["--method", "cmaes", "--population", "1"], "CMA-ES population must be >= 2"),
    (["--method", "gradient", "--final-selection"], "--final-selection applies to the swarm and the baselines"),
])
def test_bad_baseline_settings_are_a_clear_error(tmp_path, capsys, argv, message):
    with pytest.raises(SystemExit) as exc:
        experiment.main(argv + ["--out", str(tmp_path)])
    assert exc.value.code == 2 and message in capsys.readouterr().err
    assert not (tmp_path / FILENAME).exists()


def test_an_unknown_method_lists_the_known_ones(tmp_path, capsys):
    for method, expected in (("foo", "unknown method 'foo'"), ("nevergrad:PSOO", "unknown nevergrad optimiser 'PSOO'")):
        with pytest.raises(SystemExit) as exc:
            experiment.main(["--method", method, "--out", str(tmp_path)])
        err = capsys.readouterr().err
        assert exc.value.code == 2 and expected in err
        assert "swarm, gradient, cmaes, random, nevergrad:NAME" in err
    assert "(close: PSO" in err  # the registry's names close to a misspelt one


@pytest.mark.parametrize("module, method", [("cma", "cmaes"), ("nevergrad", "nevergrad:NGOpt")])
def test_without_the_baselines_extra_one_line_names_it(tmp_path, capsys, monkeypatch, module, method):
    monkeypatch.setitem(sys.modules, module, None)  # import fails as if the package were not installed
    with pytest.raises(SystemExit) as exc:
        experiment.main(["--method", method, "--out", str(tmp_path)])
    err = capsys.readouterr().err
    assert exc.value.code == 2
    assert err.strip().splitlines() == [f"experiment: error: --method {method} needs the {module} package (the "
                                        "baselines extra): pip install 'mcsps_ros[baselines]'"]


def test_stop_at_ends_a_baseline_trial_at_the_first_row_that_meets_it():
    seed = experiment.trial_seed(SEED, 1)
    full = experiment.run_trial(config_of(PENDULUM + ["--method", "random"]), 1, seed)
    metric = full["metric"]
    first = metric.index(max(metric))
    assert 0 < first and not full["stopped_early"], f"seed {SEED} gives no threshold to test with: {metric}"
    stopped = experiment.run_trial(config_of(PENDULUM + ["--method", "random", "--stop-at", str(max(metric))]), 1, seed)
    assert stopped["stopped_early"] and stopped["metric"] == metric[:first + 1]
    assert stopped["trajectories"] == full["trajectories"][:first + 1]


def test_resume_after_an_interruption_gives_the_uninterrupted_trials(tmp_path):
    argv = PENDULUM + ["--method", "cmaes", "--trials", "3", "--seed", str(SEED), "--workers", "1", "--quiet"]
    assert experiment.main(argv + ["--out", str(tmp_path / "whole")]) == 0
    reference = trial_lines(tmp_path / "whole" / FILENAME)
    # What a hard kill during the second trial's write leaves: header, one trial, a torn line, no footer.
    lines = (tmp_path / "whole" / FILENAME).read_text().splitlines()
    cut = tmp_path / "cut"
    cut.mkdir()
    (cut / FILENAME).write_text(lines[0] + "\n" + lines[1] + "\n" + lines[2][:60])
    assert experiment.main(argv + ["--resume", str(cut)]) == 0
    assert trial_lines(cut / FILENAME) == reference
    assert load_results(cut).footer["trials_kept"] == 1


@pytest.mark.ros  # a Dask scheduler and worker in this process: listening sockets
def test_a_dask_cluster_gives_the_local_trials(files, tmp_path):
    from distributed import LocalCluster

    config = config_of(PENDULUM + ["--method", "cmaes", "--trials", "2"])
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None) as cluster:
        experiment.run_experiment(config, SEED, str(tmp_path / "dask"), progress=False,
                                  scheduler=cluster.scheduler_address)
    assert trial_lines(tmp_path / "dask" / FILENAME) == trial_lines(files["pendulum", "cmaes"])


@pytest.mark.parametrize("pick", ["recommendation", "estimate"])
def test_final_selection_races_the_reported_policy_and_the_best_estimates(pick):
    argv = PENDULUM + ["--method", "cmaes", "--pick", pick]
    seed = experiment.trial_seed(SEED, 0)
    plain = experiment.run_trial(config_of(argv), 0, seed)
    selected = experiment.run_trial(config_of(argv + ["--final-selection"]), 0, seed)
    chosen = selected.pop("final_selection")
    assert without_times(selected) == without_times(plain)  # after the search: its history is unchanged
    search = experiment.build_method(config_of(argv), seed)
    search.run(4)
    positions, indices, estimates = search.selection_candidates()
    assert np.array_equal(positions[0], plain["final_best"])  # the reported policy first, as the swarm's best
    if pick == "recommendation":
        assert indices[0] == -1  # CMA-ES's mean, never scored itself
    else:
        assert indices[0] == search.best_estimate_position()[2] and estimates[0] == max(estimates)
    assert len(indices) == len(set(indices)) <= 8 and all(e >= np.nanmax(estimates) - 1e-3 for e in estimates[1:])
    assert chosen["candidates"] == indices and chosen["index"] in indices
    assert chosen["position"] == positions[indices.index(chosen["index"])].tolist()
    assert 0 < chosen["metric"] <= 3000 and chosen["trajectories_used"] >= 20 * (len(indices) + 1)


def test_metric_at_a_budget_and_the_comparison(files, tmp_path):
    res = load_results(files["pendulum", "cmaes"])
    metric = res.matrix("metric")
    assert np.array_equal(metric_at(res, 225), metric[:, -1])
    assert np.array_equal(metric_at(res, 174), metric[:, 2])  # rows at 25, 75, 125, 175, 225: the last <= 174
    assert np.isnan(metric_at(res, 24)).all()
    row = comparison_row(res, 125)
    assert row["at_budget_median"] == float(np.median(metric[:, 2])) and row["budget"] == 125
    assert row["trial_budget"] == 225 and row["reached_3000"] == int((metric[:, :3] >= 3000).any(axis=1).sum())
    keep = {}
    paths = [files["pendulum", m] for m in ("swarm", "cmaes", "nevergrad:NGOpt")] + [files["mountain_car", "random"]]
    written = report.draw(paths, str(tmp_path / "figures"), keep=keep)
    assert sorted(p.split("/")[-1] for p in written) == [
        "comparison_mountain_car.png", "comparison_pendulum.png", "fig1.png", "fig1_cmaes.png",
        "fig1_nevergrad_ngopt.png", "fig2a_random.png", "summary.md"]  # no heat maps of a baseline's policies
    ax = keep["comparison_pendulum.png"].axes[0]
    assert len(ax.collections) == 3  # one quartile band per method
    for line, name in zip(ax.lines, ("swarm", "cmaes", "nevergrad:NGOpt")):
        res = load_results(files["pendulum", name])
        np.testing.assert_array_equal(line.get_ydata(), np.median(res.matrix("metric"), axis=0))
    summary = (tmp_path / "figures" / "summary.md").read_text()
    assert "## Pendulum: every method at the swarm's budget" in summary
    swarm = comparison_row(load_results(files["pendulum", "swarm"]), 225)
    assert f"| swarm (reestimate) | 2 | {swarm['at_budget_median']:,.1f} (" in summary


def test_a_baseline_header_without_its_settings_is_named(files, tmp_path):
    lines = files["pendulum", "cmaes"].read_text().splitlines()
    header = json.loads(lines[0])
    del header["config"]["baseline"]
    bad = tmp_path / FILENAME
    bad.write_text(json.dumps(header) + "\n" + "\n".join(lines[1:]) + "\n")
    with pytest.raises(ResultsFileError, match="line 1: field 'config.baseline' is missing"):
        load_results(bad)
    header["config"]["method"] = "nevergrad:"
    bad.write_text(json.dumps(header) + "\n")
    with pytest.raises(ResultsFileError, match="field 'config.method' must be one of"):
        load_results(bad)
