"""Checkpoints: a run stopped and continued from its checkpoint ends with the bits of an
uninterrupted run, in the core, through `train` killed with SIGKILL, and through the optimizer node with the batch
and the ros evaluator; the file is always whole; a checkpoint of another configuration is refused.

``seconds`` (wall time) is the one history field that is not compared: it is measured, not computed."""

import dataclasses
import inspect
import json
import os
import random
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from mcsps_ros import train
from mcsps_ros.core.problems import make_problem
from mcsps_ros.core.search import RECORD_FIELDS, IterationRecord, MonteCarloSwarmPolicySearch
from mcsps_ros.recording import checkpoint
from mcsps_ros.recording.bag import read_recording
from ros_helpers import output, run_node_cmd, start_node, stop, unique_namespace

COMPUTED = [f for f in RECORD_FIELDS if f != "seconds"]


def computed(history):
    """The history without wall times, as tuples of Python values (compared with ==, float by float)."""
    return [tuple(getattr(r, f) for f in COMPUTED) for r in history]


def make_search(benchmark="pendulum", seed=5, trajectories=1, retest=7, **swarm):
    return MonteCarloSwarmPolicySearch(make_problem(benchmark), seed=seed, trajectories=trajectories,
                                       retest_trajectories=retest, **swarm)


def assert_same_run(a, b):
    assert computed(a.history) == computed(b.history)
    for name in ("positions", "velocities", "best_positions", "best_fitness", "best_samples"):
        x, y = getattr(a.swarm, name), getattr(b.swarm, name)
        assert x.dtype == y.dtype and np.array_equal(x, y), name  # exact: no tolerance
    assert a.swarm.rng.bit_generator.state == b.swarm.rng.bit_generator.state
    assert (a.swarm.iteration, a.swarm.evaluations) == (b.swarm.iteration, b.swarm.evaluations)
    for ea, eb in ((a.evaluator, b.evaluator), (a.retester, b.retester)):
        assert (ea.next_episode, ea.trajectories_used) == (eb.next_episode, eb.trajectories_used)


def test_record_fields_are_the_records():
    assert RECORD_FIELDS == tuple(f.name for f in dataclasses.fields(IterationRecord))


@pytest.mark.parametrize("benchmark, trajectories, swarm", [
    ("pendulum", 1, {}),
    ("pendulum", 1, {"update": "synchronous"}),
    ("acrobot", 1, {"size": 9}),
    ("acrobot", 1, {"size": 9, "update": "synchronous"}),
    ("mountain_car", 2, {"size": 9, "personal_best": "average", "topology": "ring"}),
])
def test_a_run_continued_from_a_checkpoint_file_is_bit_identical(tmp_path, benchmark, trajectories, swarm):
    whole = make_search(benchmark, trajectories=trajectories, **swarm)
    whole.run(15)
    first = make_search(benchmark, trajectories=trajectories, **swarm)
    first.run(7)
    path = tmp_path / "ck.json"
    checkpoint.save(path, first)
    del first
    again = make_search(benchmark, trajectories=trajectories, **swarm)
    assert checkpoint.load_into(path, again) == 7
    assert [r.iteration for r in again.history] == list(range(8))
    again.run(15)
    assert_same_run(again, whole)
    # The final selection after the run draws on the re-tester's restored counter too.
    a, b = again.final_selection(), whole.final_selection()
    assert (a.index, a.fitness, a.metric, a.candidates, a.candidate_fitness) == (b.index, b.fitness, b.metric,
                                                                                b.candidates, b.candidate_fitness)


def test_the_cached_retest_is_part_of_the_state():
    # While the best is unchanged its re-test is reused and uses no episode; a restore that forgot the
    # cache would re-test again and shift every later re-test's episodes.
    whole = make_search(seed=1)
    whole.run(12)
    cut = next(k for k in range(1, 11) if whole.history[k].best_index == whole.history[k + 1].best_index
               and whole.history[k].best_metric == whole.history[k + 1].best_metric)
    first = make_search(seed=1)
    first.run(cut)
    state = json.loads(json.dumps(first.state()))
    assert state["retested"] is not None
    again = make_search(seed=1)
    again.restore(state)
    again.run(12)
    assert_same_run(again, whole)
    forgetful = make_search(seed=1)
    forgetful.restore(dict(state, retested=None))
    forgetful.run(12)
    assert forgetful.retester.next_episode != whole.retester.next_episode


def test_the_swarm_state_holds_a_sweep_in_progress():
    # Mid-sweep (asynchronous, with a pending ask): the swarm's own state is whole there too.
    a, b = make_search().swarm, make_search().swarm
    rng = np.random.default_rng(0)
    for _ in range(5):
        a.tell(rng.random(len(a.ask())))
    request = a.ask()
    b.restore(json.loads(json.dumps(a.state())))
    np.testing.assert_array_equal(b.ask(), request)
    for _ in range(40):
        f = rng.random(len(request))
        a.tell(f)
        b.tell(f)
        request = a.ask()
        assert np.array_equal(b.ask(), request)
    assert a.rng.bit_generator.state == b.rng.bit_generator.state


def test_a_search_state_is_only_taken_between_iterations():
    s = make_search()
    s.run(1)
    s.swarm.tell(np.zeros(len(s.swarm.ask())))  # one particle of the next sweep
    with pytest.raises(RuntimeError, match="between iterations"):
        s.state()


@pytest.mark.parametrize("change, field", [
    ({"seed": 6}, "seed"),
    ({"trajectories": 2}, "trajectories"),
    ({"retest": 8}, "retest_trajectories"),
    ({"size": 9}, "swarm.size"),
    ({"update": "synchronous"}, "swarm.update"),
    ({"benchmark": "mountain_car"}, "benchmark"),
])
def test_a_checkpoint_of_another_configuration_is_refused_naming_the_field(tmp_path, change, field):
    s = make_search()
    s.run(2)
    path = tmp_path / "ck.json"
    checkpoint.save(path, s)
    other = make_search(**change)
    before = other.swarm.positions.copy()
    with pytest.raises(checkpoint.CheckpointMismatch) as exc:
        checkpoint.load_into(path, other)
    assert [f for f, _, _ in exc.value.fields] == [field] or field in [f for f, _, _ in exc.value.fields]
    assert f"{field} = " in str(exc.value) and str(path) in str(exc.value)
    assert np.array_equal(other.swarm.positions, before) and other.history == []


def test_the_file_is_json_with_exact_floats_and_no_code(tmp_path):
    s = make_search()
    s.run(3)
    path = tmp_path / "ck.json"
    checkpoint.save(path, s)
    doc = json.loads(path.read_text())
    assert (doc["format"], doc["version"], doc["iteration"]) == ("mcsps_ros.checkpoint", 2, 3)
    assert np.array_equal(np.array(doc["state"]["swarm"]["positions"]), s.swarm.positions)
    assert doc["state"]["swarm"]["rng"] == s.swarm.rng.bit_generator.state
    assert [f for f in os.listdir(tmp_path)] == ["ck.json"]  # the temporary file was renamed, not left


@pytest.mark.parametrize("text, says", [
    ("", "not whole JSON"),
    ('{"format": "mcsps_ros.checkpoint", "version": 1, "configuration": {}', "not whole JSON"),
    ('{"a": 1}', "not an mcsps_ros checkpoint"),
    ('{"format": "mcsps_ros.checkpoint", "version": 99, "configuration": {}, "state": {}}', "format version 99"),
    ('{"format": "mcsps_ros.checkpoint", "version": 1, "configuration": {}, "state": {"x": NaN}}',
     "not whole JSON"),
])
def test_a_broken_file_is_refused_and_named(tmp_path, text, says):
    path = tmp_path / "ck.json"
    path.write_text(text)
    with pytest.raises(checkpoint.CheckpointError, match=says) as exc:
        checkpoint.load_into(path, make_search())
    assert str(path) in str(exc.value)


def test_a_malformed_state_leaves_the_search_unchanged(tmp_path):
    s = make_search()
    s.run(2)
    doc = checkpoint.document(s, s.state())
    doc["state"]["swarm"]["positions"] = doc["state"]["swarm"]["positions"][:-1]
    path = tmp_path / "ck.json"
    checkpoint.write(path, doc)
    other = make_search()
    before = other.swarm.rng.bit_generator.state
    with pytest.raises(checkpoint.CheckpointError, match="malformed: state.swarm.positions must be a list of 25 rows, "
                                                         "got a list of 24"):
        checkpoint.load_into(path, other)
    assert other.swarm.rng.bit_generator.state == before and other.evaluator.next_episode == 0


def saved_state(iterations=2, **swarm):
    """A search run for ``iterations`` and its checkpoint document, as JSON would give it back."""
    s = make_search(**swarm)
    s.run(iterations)
    return s, json.loads(json.dumps(checkpoint.document(s, s.state())))


def set_in(doc, where, value):
    """Set the field at ``where`` (``state.swarm.pending``, ``state.history[1].seconds``...) of ``doc``."""
    keys = [int(k) if k.isdigit() else k for k in where.replace("[", ".").replace("]", "").split(".")]
    target = doc
    for k in keys[:-1]:
        target = target[k]
    if value is DELETE:
        del target[keys[-1]]
    else:
        target[keys[-1]] = value


DELETE = object()
ROW = [0.0] * 30


@pytest.mark.parametrize("changes, says", [
    # The pending ask's particles: in range, integers, once each, and the ones this swarm would ask.
    ({"state.swarm.pending": [25], "state.swarm.request": [ROW, ROW]}, "state.swarm.pending[0] = 25 is outside 0 .. 24"),
    ({"state.swarm.pending": [-1], "state.swarm.request": [ROW, ROW]}, "state.swarm.pending[0] = -1 is outside 0 .. 24"),
    ({"state.swarm.pending": [0, 0], "state.swarm.request": [ROW] * 4}, "state.swarm.pending holds particle 0 twice"),
    ({"state.swarm.pending": [0.0], "state.swarm.request": [ROW, ROW]},
     "state.swarm.pending[0] must be an integer particle index, got float 0.0"),
    ({"state.swarm.pending": [True], "state.swarm.request": [ROW, ROW]},
     "state.swarm.pending[0] must be an integer particle index, got bool True"),
    ({"state.swarm.pending": "0", "state.swarm.request": [ROW, ROW]},
     "state.swarm.pending must be a list of particle indices (with its request), got str '0'"),
    ({"state.swarm.pending": [3], "state.swarm.request": [ROW, ROW]},
     "state.swarm.pending is [3]; this swarm's pending ask would be the particle at the cursor (0)"),
    ({"state.swarm.pending": [0], "state.swarm.request": [ROW]},
     "state.swarm.request must be a list of 2 rows, got a list of 1"),
    ({"state.swarm.pending": [0], "state.swarm.request": None},
     "state.swarm.request must be a list of 2 rows, got NoneType None"),
    ({"state.swarm.pending": None, "state.swarm.request": [ROW, ROW]},
     "state.swarm.pending must be a list of particle indices (with its request), got NoneType None"),
    # Every other field: type, range, shape.
    ({"state.swarm.cursor": 25}, "state.swarm.cursor = 25 is outside 0 .. 24"),
    ({"state.swarm.cursor": 1.0}, "state.swarm.cursor must be an integer, got float 1.0"),
    ({"state.swarm.iteration": "2"}, "state.swarm.iteration must be an integer, got str '2'"),
    ({"state.swarm.evaluations": -3}, "state.swarm.evaluations must be >= 0, got -3"),
    ({"state.swarm.initialised": 1}, "state.swarm.initialised must be true or false, got int 1"),
    ({"state.swarm.size": 24}, "state.swarm is of 24 particles x 30 parameters, this swarm has 25 x 30"),
    ({"state.swarm.positions[3][4]": 100.5}, "state.swarm.positions[3][4] = 100.5 is outside the search box "
                                             "[-100.0, 100.0]"),
    ({"state.swarm.positions[3][4]": "1"}, "state.swarm.positions[3][4] must be a finite number, got str '1'"),
    ({"state.swarm.velocities[0]": ROW[:29]}, "state.swarm.velocities[0] must be a list of 30 values, got a list "
                                              "of 29"),
    ({"state.swarm.best_fitness[2]": None}, "state.swarm.best_fitness[2] must be a finite number, got NoneType None"),
    ({"state.swarm.best_samples[0]": 0}, "state.swarm.best_samples[0] must be >= 1, got 0"),
    ({"state.swarm.best_samples[0]": 1.5}, "state.swarm.best_samples[0] must be an integer, got float 1.5"),
    ({"state.swarm.rng": [1, 2]}, "state.swarm.rng must be a generator state object, got list [1, 2]"),
    ({"state.swarm.rng.bit_generator": "MT19937"}, "state.swarm.rng is of generator 'MT19937', this swarm's is 'PCG64'"),
    ({"state.swarm.rng.state": "x"}, "state.swarm.rng is not a PCG64 state"),
    ({"state.swarm.best_positions": DELETE}, "state.swarm.best_positions is missing"),
    ({"state.evaluator.next_episode": -1}, "state.evaluator.next_episode must be >= 0, got -1"),
    ({"state.retester.trajectories_used": 2.5}, "state.retester.trajectories_used must be an integer, got float 2.5"),
    ({"state.retester": None}, "state.retester must be an object, got NoneType None"),
    ({"state.retested": {"position": ROW[:3], "metric": 1.0}},
     "state.retested.position must be a list of 30 values, got a list of 3"),
    ({"state.retested": {"position": ROW, "metric": "a"}}, "state.retested.metric must be a finite number, got str 'a'"),
    ({"state.history[1].best_metric": DELETE}, "state.history[1].best_metric is missing"),
    ({"state.history[1].iteration": 2}, "state.history[1].iteration must be 1, got 2"),
    ({"state.history[2].best_index": 25}, "state.history[2].best_index = 25 is outside 0 .. 24"),
    ({"state.history[0].seconds": -1.0}, "state.history[0].seconds must be >= 0.0, got -1.0"),
    ({"state.history": []}, "state.history holds 0 iterations, state.swarm is at iteration 2"),
    ({"state.history": None}, "state.history must be a list of iteration records, got NoneType None"),
    ({"iteration": 3}, "iteration is 3 but state.swarm.iteration is 2"),
    ({"iteration": 2.0}, "iteration must be an integer, got 2.0"),
])
def test_every_field_of_a_checkpoint_is_checked_and_named(tmp_path, changes, says):
    _, doc = saved_state()
    for where, value in changes.items():
        set_in(doc, where, value)
    path = tmp_path / "ck.json"
    checkpoint.write(path, doc)
    other = make_search()
    before = (other.swarm.rng.bit_generator.state, other.swarm.positions.copy())
    with pytest.raises(checkpoint.CheckpointError) as exc:
        checkpoint.load_into(path, other)
    assert str(exc.value).startswith(f"checkpoint {path} is malformed: {says}"), str(exc.value)
    assert "\n" not in str(exc.value)
    # Refused before anything changed.
    assert other.swarm.rng.bit_generator.state == before[0] and np.array_equal(other.swarm.positions, before[1])
    assert other.history == [] and other.evaluator.next_episode == 0 and other.swarm.iteration == 0


def test_a_valid_pending_ask_is_restored():
    # The checks refuse what this swarm could not have saved, and nothing it could: a pending ask of the
    # particle at the cursor, its two rows (new position, personal best) inside the box.
    s, _ = saved_state()
    request = s.swarm.ask()
    state = json.loads(json.dumps(s.swarm.state()))
    assert state["pending"] == [0] and len(state["request"]) == 2
    other = make_search()
    other.swarm.restore(state)
    assert np.array_equal(other.swarm.ask(), request)


def test_a_version_1_checkpoint_is_refused_by_name(tmp_path):
    _, doc = saved_state()
    doc["version"] = 1
    path = tmp_path / "ck.json"
    checkpoint.write(path, doc)
    with pytest.raises(checkpoint.CheckpointError, match=f"checkpoint {path} has format version 1; this mcsps_ros "
                                                         f"reads version 2"):
        checkpoint.load_into(path, make_search())


@pytest.mark.parametrize("benchmark", ["pendulum", "mountain_car", "acrobot"])
def test_the_configuration_holds_every_option_of_the_problem_and_its_policy(benchmark):
    problem = make_problem(benchmark)
    config = MonteCarloSwarmPolicySearch(problem, retest_trajectories=1).configuration()
    options = {name for owner in (problem, problem.policy)
               for name in inspect.signature(type(owner).__init__).parameters if name != "self"}
    assert {k for k in config if k.startswith("problem.")} == {f"problem.{name}" for name in options}
    assert config["problem.maths"] == "libm"
    assert config["problem.bounds"] == list(problem.policy.bounds)
    assert config["problem.centres"] == [list(c) for c in problem.policy.centres]  # every float
    json.dumps(config, allow_nan=False)  # plain JSON


def test_an_option_kept_by_neither_object_is_an_error():
    # A new constructor option must be stored on the problem or its policy, or the checkpoint could not check it.
    class Forgetful(type(make_problem("mountain_car"))):
        def __init__(self, maths="libm", noise=0.1):
            super().__init__(maths=maths)

    with pytest.raises(AttributeError, match="Forgetful option 'noise' is kept neither on the problem nor on its "
                                             "policy"):
        MonteCarloSwarmPolicySearch(Forgetful(), retest_trajectories=1).configuration()


@pytest.mark.parametrize("benchmark, options, field", [
    ("pendulum", {"sigma": 0.5}, "problem.sigma"),
    ("pendulum", {"centres": ((-0.5, 0.0, 0.5), (-1.0, 0.0, 1.0))}, "problem.centres"),
    ("pendulum", {"fitness": "sum"}, "problem.fitness"),
    ("pendulum", {"bounds": (-50.0, 50.0)}, "problem.bounds"),
    ("mountain_car", {"sigma": 0.25}, "problem.sigma"),
    ("acrobot", {"widths": (0.25, 0.25, 4.5, 4.5)}, "problem.widths"),
    ("acrobot", {"maths": "vector"}, "problem.maths"),
])
def test_a_checkpoint_of_other_policy_options_is_refused_naming_them(tmp_path, benchmark, options, field):
    def search(**kw):
        return MonteCarloSwarmPolicySearch(make_problem(benchmark, **kw), seed=3, retest_trajectories=1, size=4)

    s = search()
    s.run(1)
    path = tmp_path / "ck.json"
    checkpoint.save(path, s)
    other = search(**options)
    with pytest.raises(checkpoint.CheckpointMismatch) as exc:
        checkpoint.load_into(path, other)
    assert field in [f for f, _, _ in exc.value.fields], exc.value.fields
    assert f"{field} = " in str(exc.value) and other.history == []
    assert checkpoint.load_into(path, search()) == 1  # the same options continue


def test_the_checkpointer_writes_every_n_the_last_and_on_flush(tmp_path):
    s = make_search()
    path = tmp_path / "ck.json"
    ck = checkpoint.Checkpointer(path, 4, s, last=10)
    written = []
    s.run(6, lambda r: written.append(r.iteration) if ck.after_iteration(r) else None)
    assert written == [0, 4]
    assert ck.pending() == 6 and json.loads(path.read_text())["iteration"] == 4
    assert ck.flush() == 6 and ck.flush() is None
    again = make_search()
    assert checkpoint.load_into(path, again) == 6
    s.run(10, lambda r: written.append(r.iteration) if ck.after_iteration(r) else None)
    assert written == [0, 4, 8, 10]


# -- train, killed with SIGKILL ------------------------------------------------------------------------------------
TRAIN = ["--iterations", "30", "--trajectories", "3", "--retest", "20", "--seed", "4", "--every", "1"]


def train_cmd(*args):
    return [sys.executable, "-m", "mcsps_ros.train", *TRAIN, *args]


def file_iteration(path):
    """The iteration of the checkpoint at ``path``, or -1 while there is none; any file there must be whole."""
    if not os.path.exists(path):
        return -1
    return checkpoint.read(path)["iteration"]


def reference_run(tmp_path, capsys):
    """The uninterrupted run, in-process: its printed lines and its final checkpoint (the whole history)."""
    path = tmp_path / "reference.json"
    assert train.main([*TRAIN, "--checkpoint", str(path)]) == 0
    return capsys.readouterr().out.splitlines(), checkpoint.read(path)


def without_seconds(history):
    return [{k: v for k, v in r.items() if k != "seconds"} for r in history]


def test_train_killed_at_random_points_ends_with_the_uninterrupted_history(tmp_path, capsys):
    ref_lines, ref = reference_run(tmp_path, capsys)
    path = str(tmp_path / "run.json")
    rng = random.Random(11)
    seen, kills = -1, 0
    while kills < 5 and seen < 20:  # leave iterations to continue; a kill may still land after the last one
        proc = subprocess.Popen(train_cmd("--checkpoint", path, "--checkpoint-every", "1"), stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True)
        deadline = time.monotonic() + 120
        # Once the run has checkpointed past the last kill, kill it a random moment later (mid-write or not).
        while file_iteration(path) <= seen and proc.poll() is None:
            assert time.monotonic() < deadline, "no checkpoint progress"
            time.sleep(0.01)
        time.sleep(rng.uniform(0.0, 0.2))
        if proc.poll() is not None:
            break  # the run finished before the kill (a quiet, fast machine): what remains is tested below
        proc.send_signal(signal.SIGKILL)
        assert proc.wait(timeout=30) == -signal.SIGKILL
        proc.communicate()
        kills += 1
        # Whatever moment the kill came, the file is a whole checkpoint that continues the run.
        fresh = make_search(seed=4, trajectories=3, retest=20)
        seen = checkpoint.load_into(path, fresh)
        assert [r.iteration for r in fresh.history] == list(range(seen + 1))
        assert computed(fresh.history) == [tuple(r[f] for f in COMPUTED) for r in ref["state"]["history"][:seen + 1]]
    assert kills >= 2, "the run ended before it could be killed twice: make it longer"
    res = subprocess.run(train_cmd("--checkpoint", path, "--checkpoint-every", "1"), capture_output=True, text=True,
                         timeout=300)
    assert res.returncode == 0, res.stderr
    lines = res.stdout.splitlines()
    assert f"resuming from {path} at iteration {seen}" in lines
    final = checkpoint.read(path)
    assert final["iteration"] == 30
    assert without_seconds(final["state"]["history"]) == without_seconds(ref["state"]["history"])  # every float
    assert final["state"]["swarm"] == ref["state"]["swarm"] and final["state"]["retester"] == ref["state"]["retester"]
    # What the continued run prints is what the uninterrupted one printed from there (timings aside).
    # (lines: the header, iteration 0 .. 30, final best, final selection; continued: header, resuming line, ...)
    if seen < 30:  # else the kill came after the last checkpoint: only the final lines are left to print
        assert ref_lines[seen + 2].startswith(f"iteration {seen + 1:5d} ") and lines[2].startswith(
            f"iteration {seen + 1:5d} ")
    assert ([line for line in lines[2:] if not line.startswith("final best")]
            == [line for line in ref_lines[seen + 2:] if not line.startswith("final best")])


WRITER = """
import sys
from mcsps_ros.recording import checkpoint
n = int(sys.argv[2])
while True:
    doc = {"format": checkpoint.FORMAT, "version": checkpoint.VERSION, "iteration": n, "configuration": {},
           "state": {"values": [n + k / 7 for k in range(60000)]}}
    checkpoint.write(sys.argv[1], doc)
    print(n, flush=True)  # written: the file under its name is this one
    n += 1
"""


def test_a_writer_killed_at_random_moments_always_leaves_a_whole_file(tmp_path):
    path = str(tmp_path / "ck.json")
    rng = random.Random(3)
    last = -1
    for _ in range(15):
        # Each writer goes on from the last iteration on file, so a newer whole file is always told apart.
        proc = subprocess.Popen([sys.executable, "-c", WRITER, path, str(last + 1)], stdout=subprocess.PIPE,
                                text=True)
        assert proc.stdout.readline().strip() == str(last + 1)  # the event: its first whole file is in place
        time.sleep(rng.uniform(0.0, 0.05))  # a 60,000-float write takes tens of ms: kills land inside writes
        proc.kill()
        proc.wait(timeout=30)
        proc.stdout.close()
        doc = checkpoint.read(path)  # never torn
        assert doc["iteration"] > last
        assert doc["state"]["values"][-1] == doc["iteration"] + 59999 / 7
        last = doc["iteration"]
    # A kill may leave its temporary file (never read): nothing else is ever beside the checkpoint.
    assert all(n == "ck.json" or (n.startswith(".ck.json.") and n.endswith(".part")) for n in os.listdir(tmp_path))


# -- the optimizer node, interrupted and started again -------------------------------------------------------------
def node_run(ns, tmp_path, tag, values):
    """Start the optimizer with ``values``; its logs go to a folder of its own, ``tmp_path/tag``."""
    logs = tmp_path / tag
    logs.mkdir()
    return start_node("optimizer", ns, *[a for k, v in values.items() for a in ("-p", f"{k}:={v}")],
                      log_dir=str(logs))


def log_of(proc):
    return output(proc)[1]


def wait_for_line(proc, text, timeout=180.0):
    """Wait (polling the log, with a deadline that only bounds a hang) until ``proc`` has logged ``text``."""
    deadline = time.monotonic() + timeout
    while text not in log_of(proc):
        assert proc.poll() is None and time.monotonic() < deadline, log_of(proc)
        time.sleep(0.05)


def progress_line(r):
    return (f"iteration {r.iteration:5d}  best estimate {r.best_estimate:10.4f}  balancing_steps "
            f"{r.best_metric:8.1f}  trajectories {r.trajectories_used}  ")


def assert_continued_like_the_batch_run(first_log, second_log, path, resumed_at, search, bag):
    assert f"resuming from {path} at iteration {resumed_at}" in second_log, second_log
    for r in search.history:
        # Iterations after the checkpoint are the continued run's own (their trajectory counts carry on).
        assert progress_line(r) in (second_log if r.iteration > resumed_at else first_log), (r, second_log)
    assert progress_line(search.history[resumed_at]) not in second_log  # not run again
    sel = search.final_selection()
    recording = read_recording(bag)
    meta = recording.metadata
    assert (recording.policies[0] == sel.position).all()  # every float
    assert (meta["best_estimate"], meta["best_metric"], meta["iterations"], meta["trajectories_used"]) == (
        sel.estimate, sel.metric, search.history[-1].iteration, search.history[-1].trajectories_used)
    final = checkpoint.read(path)
    assert [tuple(r[f] for f in COMPUTED) for r in final["state"]["history"]] == computed(search.history)


def test_the_optimizer_stopped_by_sigint_continues_from_its_checkpoint(tmp_path):
    # checkpoint_every is beyond the run: the only checkpoint before the end is the one written on SIGINT.
    path, bag = str(tmp_path / "opt.json"), str(tmp_path / "best.mcap")
    values = {"seed": 9, "iterations": 40, "trajectories": 3, "retest_trajectories": 20, "log_every": 1,
              "checkpoint_path": path, "checkpoint_every": 1000, "bag_path": bag}
    ns = unique_namespace()
    first = node_run(ns, tmp_path, "first", values)
    try:
        wait_for_line(first, "iteration     5 ")
        first.send_signal(signal.SIGINT)
        assert first.wait(timeout=60) == 130, log_of(first)
    finally:
        first.kill()
    resumed_at = checkpoint.read(path)["iteration"]
    assert 5 <= resumed_at < 40 and f"wrote checkpoint {path} at iteration {resumed_at}" in log_of(first)
    assert not os.path.exists(bag)
    # A watcher of the continued run gets the whole history on `progress`, the restored iterations first.
    monitor = subprocess.Popen([sys.executable, "-m", "mcsps_ros.nodes.monitor", "--count", "41", "--ros-args", "-r",
                                f"__ns:={ns}"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                               start_new_session=True)
    second = node_run(ns, tmp_path, "second", values)
    try:
        assert second.wait(timeout=180) == 0, log_of(second)
        watched, err = monitor.communicate(timeout=60)
    finally:
        second.kill()
        monitor.kill()
    assert monitor.returncode == 0, err
    search = MonteCarloSwarmPolicySearch(make_problem("pendulum"), seed=9, trajectories=3, retest_trajectories=20)
    search.run(40)
    assert_continued_like_the_batch_run(log_of(first), log_of(second), path, resumed_at, search, bag)
    rows = [line.split() for line in watched.splitlines() if line.strip()[:1].isdigit()]
    assert [int(r[0]) for r in rows] == list(range(41)), watched
    assert [r[2] for r in rows] == [f"{r.best_metric:.1f}" for r in search.history], watched  # as printed


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGINT, None])
def test_the_optimizer_on_the_ros_evaluator_continues_from_its_checkpoint(tmp_path, sig):
    # SIGKILL lands between two checkpoints (every 3 iterations); SIGINT wherever it lands (often mid-episode,
    # the search mid-iteration): the checkpoint written then is the last whole iteration's. None: a finished
    # 4-iteration batch run, continued to 9 on the ros evaluator (both give the same history by design).
    path, bag = str(tmp_path / "opt.json"), str(tmp_path / "best.mcap")
    values = {"seed": 7, "iterations": 9, "swarm.size": 4, "retest_trajectories": 5, "log_every": 1,
              "evaluator": "ros", "episode_timeout": 5.0, "checkpoint_path": path, "checkpoint_every": 3,
              "bag_path": bag}
    ns, logs = unique_namespace(), str(tmp_path)
    pair = [start_node("simulator", ns, "-p", "mode:=lockstep", log_dir=logs), start_node("controller", ns,
                                                                                          log_dir=logs)]
    try:
        if sig is None:
            first = node_run(ns, tmp_path, "first", {**values, "evaluator": "batch", "iterations": 4,
                                                     "bag_path": "none"})
        else:
            first = node_run(ns, tmp_path, "first", values)
        try:
            if sig is None:
                assert first.wait(timeout=120) == 0, log_of(first)
            else:
                wait_for_line(first, "iteration     4 ")
                first.send_signal(sig)
                assert first.wait(timeout=60) == (-9 if sig == signal.SIGKILL else 130), log_of(first)
        finally:
            first.kill()
        resumed_at = checkpoint.read(path)["iteration"]
        assert 3 <= resumed_at < 9, resumed_at
        if sig == signal.SIGKILL:
            assert resumed_at % 3 == 0  # nothing was written at the kill
        second = node_run(ns, tmp_path, "second", values)
        try:
            assert second.wait(timeout=180) == 0, log_of(second)
        finally:
            second.kill()
    finally:
        codes = stop(*pair)
    assert "ros evaluator" in log_of(second)
    search = MonteCarloSwarmPolicySearch(make_problem("pendulum"), seed=7, trajectories=1, retest_trajectories=5,
                                         size=4)
    search.run(9)
    assert_continued_like_the_batch_run(log_of(first), log_of(second), path, resumed_at, search, bag)
    assert codes == [0, 0]


def test_the_optimizer_refuses_a_checkpoint_of_another_configuration(tmp_path):
    path = str(tmp_path / "opt.json")
    common = ["-r", f"__ns:={unique_namespace()}", "-p", "swarm.size:=4", "-p", "retest_trajectories:=5", "-p",
              "bag_path:=none", "-p", f"checkpoint_path:={path}"]
    res = run_node_cmd("optimizer", *common, "-p", "iterations:=3", timeout=120)
    assert res.returncode == 0 and checkpoint.read(path)["iteration"] == 3, res.stderr
    before = open(path).read()
    res = run_node_cmd("optimizer", *common, "-p", "iterations:=6", "-p", "seed:=1", "-p", "swarm.update:=synchronous",
                       timeout=120)
    assert res.returncode == 2, res.stderr
    assert (f"checkpoint {path} was written by a run of another configuration: seed = 0 in the checkpoint, 1 here; "
            f'swarm.update = "asynchronous" in the checkpoint, "synchronous" here') in res.stderr, res.stderr
    assert open(path).read() == before  # refused, not overwritten


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_train_stopped_by_a_signal_writes_the_last_whole_iteration_and_continues(tmp_path, capsys, sig):
    _, ref = reference_run(tmp_path, capsys)
    path = str(tmp_path / "run.json")
    # Every 1000: the only checkpoint before the end is the one written on Ctrl-C.
    proc = subprocess.Popen([*train_cmd("--checkpoint", path, "--checkpoint-every", "1000")], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"},
                            start_new_session=True)
    try:
        while not proc.stdout.readline().startswith("iteration     5 "):  # a line per iteration (--every 1)
            assert proc.poll() is None, proc.stderr.read()
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 130, err
    at = checkpoint.read(path)["iteration"]
    assert 5 <= at < 30 and f"{path} holds iteration {at} (written now)" in err and "Traceback" not in err, err
    assert f"train: interrupted by {signal.Signals(sig).name} after iteration " in err, err
    res = subprocess.run(train_cmd("--checkpoint", path), capture_output=True, text=True, timeout=300)
    assert res.returncode == 0 and f"resuming from {path} at iteration {at}" in res.stdout, res.stderr
    assert without_seconds(checkpoint.read(path)["state"]["history"]) == without_seconds(ref["state"]["history"])


def test_train_refuses_another_configuration_or_fewer_iterations(tmp_path, capsys):
    path = str(tmp_path / "run.json")
    assert train.main(["--iterations", "3", "--retest", "5", "--swarm-size", "4", "--checkpoint", path]) == 0
    before = open(path).read()
    assert train.main(["--iterations", "3", "--retest", "5", "--swarm-size", "5", "--trajectories", "2",
                       "--checkpoint", path]) == 2
    err = capsys.readouterr().err
    assert (f"train: checkpoint {path} was written by a run of another configuration: swarm.size = 4 in the "
            f"checkpoint, 5 here; trajectories = 1 in the checkpoint, 2 here") in err, err
    assert train.main(["--iterations", "2", "--retest", "5", "--swarm-size", "4", "--checkpoint", path]) == 2
    assert f"checkpoint {path} is at iteration 3, beyond --iterations 2" in capsys.readouterr().err
    assert open(path).read() == before
    # More iterations than the checkpoint's run: it goes on to the new count.
    assert train.main(["--iterations", "5", "--retest", "5", "--swarm-size", "4", "--checkpoint", path]) == 0
    assert f"resuming from {path} at iteration 3" in capsys.readouterr().out
    assert checkpoint.read(path)["iteration"] == 5
    with pytest.raises(SystemExit) as exc:
        train.main(["--checkpoint", path, "--checkpoint-every", "0"])
    assert exc.value.code == 2 and "argument --checkpoint-every: must be an integer >= 1" in capsys.readouterr().err


OPTIMIZER_SMALL = ["-p", "swarm.size:=4", "-p", "retest_trajectories:=5"]


def test_the_optimizer_refuses_a_malformed_checkpoint_in_one_line(tmp_path):
    # The checkpoint this optimizer configuration writes (seed 0, 4 particles, re-test 5) after 2 iterations,
    # made in-process, with a pending ask of a particle the swarm does not have.
    path = str(tmp_path / "opt.json")
    search = MonteCarloSwarmPolicySearch(make_problem("pendulum"), seed=0, trajectories=1, retest_trajectories=5,
                                         size=4)
    search.run(2)
    doc = json.loads(json.dumps(checkpoint.document(search, search.state())))
    doc["state"]["swarm"].update(pending=[9], request=[[0.0] * 30] * 2)
    checkpoint.write(path, doc)
    before = open(path).read()
    res = run_node_cmd("optimizer", "-r", f"__ns:={unique_namespace()}", *OPTIMIZER_SMALL, "-p", "iterations:=4",
                       "-p", "bag_path:=none", "-p", f"checkpoint_path:={path}", timeout=180)
    assert res.returncode == 2, res.stderr
    said = [line for line in res.stderr.splitlines() if "malformed" in line]
    assert len(said) == 1 and said[0].endswith(f"checkpoint {path} is malformed: state.swarm.pending[0] = 9 is "
                                               f"outside 0 .. 3"), res.stderr
    assert "Traceback" not in res.stderr and open(path).read() == before


def test_the_optimizer_says_it_replaces_an_existing_mcap(tmp_path):
    bag = tmp_path / "best.mcap"
    bag.write_bytes(b"an older file")
    res = run_node_cmd("optimizer", "-r", f"__ns:={unique_namespace()}", *OPTIMIZER_SMALL, "-p", "iterations:=1",
                       "-p", f"bag_path:={bag}", "-p", "bag_episodes:=1", timeout=180)
    assert res.returncode == 0, res.stderr
    assert f"replacing existing {bag}" in res.stderr and f"wrote {bag}" in res.stderr, res.stderr
    assert read_recording(bag).episodes and sorted(os.listdir(tmp_path)) == ["best.mcap"]  # whole, no temporary
