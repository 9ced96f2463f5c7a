"""The experiment runner and its results files (mcsps_ros.reproduction.experiment, mcsps_ros.reproduction.results)."""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

import mcsps_ros
from mcsps_ros.reproduction import experiment
from mcsps_ros.reproduction.results import FILENAME, load_results


def test_tiny_run_round_trips(tmp_path, capsys):
    code = experiment.main(["--benchmark", "pendulum", "--trials", "2", "--iterations", "3", "--retest", "20",
                            "--seed", "5", "--workers", "2", "--out", str(tmp_path), "--quiet"])
    assert code == 0
    assert "pendulum / swarm (reestimate): 2 of 2 trials" in capsys.readouterr().out
    res = load_results(tmp_path)
    assert res.header["package_version"] == mcsps_ros.__version__
    assert res.header["seed"] == 5
    cfg = res.config
    assert (cfg["benchmark"], cfg["method"], cfg["trials"], cfg["iterations"], cfg["trajectories"], cfg["retest"]) \
        == ("pendulum", "swarm", 2, 3, 1, 20)
    assert cfg["swarm"] == {"size": 25, "topology": "von_neumann", "update": "asynchronous",
                            "personal_best": "reestimate"}
    assert res.footer["interrupted"] is False and res.footer["trials_finished"] == 2
    assert [t["trial"] for t in res.trials] == [0, 1]
    for t in res.trials:
        assert t["iteration"] == [0, 1, 2, 3]
        # noisy problem: 25 initial trajectories, then 2 x 25 per sweep (new position + re-estimated best)
        assert t["trajectories"] == [25, 75, 125, 175]
        assert all(1 <= m <= 3000 for m in t["metric"])
        assert len(t["initial_best"]) == len(t["final_best"]) == 30
    assert res.matrix("metric").shape == (2, 4)
    # A trial depends on its seed only: re-running trial 1 alone gives the stored numbers.
    again = experiment.run_trial(cfg, 1, res.trials[1]["seed"])
    assert again["metric"] == res.trials[1]["metric"]
    assert again["final_best"] == res.trials[1]["final_best"]
    # strict JSON on every line (no NaN tokens)
    for line in open(tmp_path / FILENAME):
        json.loads(line, parse_constant=lambda c: pytest.fail(f"non-standard JSON constant {c}"))


def test_paper_defaults_per_benchmark():
    parser = experiment.build_parser()
    for name, expected in {"pendulum": (1000, 200, 1, 500), "mountain_car": (1000, 50, 30, 1000),
                           "acrobot": (300, 4000, 1, 1)}.items():
        cfg = experiment.make_config(parser.parse_args(["--benchmark", name, "--out", "x"]))
        assert (cfg["trials"], cfg["iterations"], cfg["trajectories"], cfg["retest"]) == expected
    cfg = experiment.make_config(parser.parse_args(["--method", "gradient", "--out", "x"]))
    assert (cfg["iterations"], cfg["trajectories"]) == (20000, 10)


@pytest.mark.parametrize("argv, message", [
    (["--benchmark", "cartpole"], "unknown benchmark 'cartpole'"),
    (["--trials", "0"], "--trials must be >= 1"),
    (["--trajectories", "0"], "--trajectories must be >= 1"),
    (["--iterations", "-1"], "--iterations must be >= 0"),
    (["--benchmark", "acrobot", "--method", "gradient"], "gradient method needs a Gibbs policy"),
    (["--swarm-size", "0"], "swarm size must be >= 1"),
])
def test_bad_input_is_a_clear_error(tmp_path, capsys, argv, message):
    with pytest.raises(SystemExit) as exc:
        experiment.main(argv + ["--out", str(tmp_path)])
    assert exc.value.code == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / FILENAME).exists()


def test_existing_results_are_not_overwritten(tmp_path, capsys):
    args = ["--trials", "1", "--iterations", "0", "--retest", "5", "--workers", "1", "--out", str(tmp_path),
            "--quiet"]
    assert experiment.main(args) == 0
    with pytest.raises(SystemExit):
        experiment.main(args)
    assert "exists" in capsys.readouterr().err
    assert experiment.main(args + ["--overwrite"]) == 0


def test_stop_at_ends_a_trial_at_the_first_iteration_that_meets_it():
    def trial(stop_at):
        argv = ["--trials", "1", "--iterations", "30", "--retest", "5", "--out", "x"]
        config = experiment.make_config(experiment.build_parser().parse_args(
            argv + ([] if stop_at is None else ["--stop-at", str(stop_at)])))
        return experiment.run_trial(config, 0, experiment.trial_seeds(0, 1)[0])

    full = trial(None)
    assert not full["stopped_early"] and full["iteration"] == list(range(31))
    metric = full["metric"]
    # A threshold above the initial best's metric that a later iteration reaches: the first one that does.
    stop_at = (metric[0] + max(metric)) / 2
    first = next(k for k, m in enumerate(metric) if m >= stop_at)
    assert 0 < first < 30, f"seed 0 gives no threshold to test with: {metric}"
    stopped = trial(stop_at)
    assert stopped["stopped_early"]
    assert stopped["iteration"] == list(range(first + 1))
    assert stopped["metric"] == metric[:first + 1]     # the same trial, cut where it first met the threshold
    # Reaching the threshold exactly counts as meeting it.
    assert trial(max(metric))["iteration"] == list(range(metric.index(max(metric)) + 1))
    # Just above what the run ever reaches: never met, every iteration runs.
    never = trial(max(metric) + 0.5)
    assert not never["stopped_early"] and never["metric"] == metric


def test_torn_last_line_is_ignored(tmp_path):
    assert experiment.main(["--trials", "2", "--iterations", "1", "--retest", "5", "--workers", "1",
                            "--out", str(tmp_path), "--quiet"]) == 0
    path = tmp_path / FILENAME
    lines = path.read_text().splitlines()
    path.write_text("\n".join(lines[:2]) + "\n" + lines[2][:40])  # header, trial 0, half of trial 1
    res = load_results(path)
    assert len(res.trials) == 1 and res.torn_lines == 1 and res.footer is None
    path.write_text('{"kind": "header", "format": "something else"}\n')
    with pytest.raises(ValueError, match="not an mcsps_ros results file"):
        load_results(path)


# A pool worker as Pool.terminate() finds it: the main thread blocked on the task queue's lock (which the parent
# holds while it ends the pool), and the SIGTERM handed by the kernel to another of the worker's threads.
BLOCKED_WORKER = """
import multiprocessing, signal, sys, threading
from mcsps_ros.reproduction import experiment
experiment._worker_init()
held = multiprocessing.Lock()
held.acquire()
def other_thread():
    sys.stdin.readline()
    signal.pthread_kill(threading.get_ident(), signal.SIGTERM)
threading.Thread(target=other_thread, daemon=True).start()
print("ready", flush=True)
held.acquire()
"""


def test_a_pool_worker_blocked_on_a_lock_ends_on_a_sigterm_taken_by_another_thread():
    """The kernel gives a process's SIGTERM to any of its threads that does not block it (numba's and the BLAS's
    included). Then the main thread, blocked in a semaphore, is not interrupted and never runs the Python
    handler: Pool.terminate() waited forever for such a worker (seen once in a whole-suite run)."""
    proc = subprocess.Popen([sys.executable, "-c", BLOCKED_WORKER], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline() == "ready\n", proc.stderr.read()
        wchan = f"/proc/{proc.pid}/task/{proc.pid}/wchan"
        deadline = time.monotonic() + 60
        while "futex" not in open(wchan).read():  # the main thread is in the semaphore's wait
            assert time.monotonic() < deadline and proc.poll() is None, "the worker never blocked"
            time.sleep(0.01)
        proc.stdin.write("signal\n")
        proc.stdin.flush()
        assert proc.wait(timeout=60) == 128 + signal.SIGTERM, proc.stderr.read()
    finally:
        proc.kill()
        proc.wait()


def test_a_pool_workers_sigterm_inside_a_locks_enter_or_exit_leaves_the_lock_free(monkeypatch):
    """multiprocessing's Lock.__enter__/__exit__ are Python around the C acquire/release, so a SystemExit raised in
    them can leave the lock taken (the result queue's, shared with the parent: Pool.terminate() then hangs).
    Handled there with the lock taken by this thread, the SIGTERM releases it before it raises; a lock this
    thread does not hold is left alone; a second SIGTERM does nothing."""
    import multiprocessing.synchronize

    def frame_of(method, lock):
        return type("Frame", (), {"f_code": method.__code__, "f_locals": {"self": lock}})

    enter, exit_ = multiprocessing.synchronize.SemLock.__enter__, multiprocessing.synchronize.SemLock.__exit__
    for method in (enter, exit_):
        monkeypatch.setattr(experiment, "_sigterm_seen", False)
        lock = multiprocessing.Lock()
        lock.acquire()  # as at the acquire's return in __enter__, or before the release in __exit__
        with pytest.raises(SystemExit) as stopped:
            experiment._exit_on_sigterm(signal.SIGTERM, frame_of(method, lock))
        assert stopped.value.code == 128 + signal.SIGTERM
        assert lock.acquire(block=False)  # released
        lock.release()
    monkeypatch.setattr(experiment, "_sigterm_seen", False)
    held_elsewhere = multiprocessing.Lock()
    taken = held_elsewhere.acquire(block=False)  # taken, but as if by another process: not ours
    held_elsewhere._semlock._after_fork()  # forgets this thread's ownership (count 0), the semaphore stays taken
    with pytest.raises(SystemExit):
        experiment._exit_on_sigterm(signal.SIGTERM, frame_of(enter, held_elsewhere))
    assert taken and not held_elsewhere.acquire(block=False)  # still taken: not released by us
    experiment._exit_on_sigterm(signal.SIGTERM, sys._getframe())  # a second SIGTERM: nothing


def test_ctrl_c_keeps_finished_trials(tmp_path):
    """SIGINT to the whole process group (as a terminal's Ctrl-C) mid-run: valid file, finished trials kept."""
    # --lockstep 1: trials finish one by one, so the signal comes two trials in, not after a lockstep group's.
    cmd = [sys.executable, "-m", "mcsps_ros.reproduction.experiment", "--benchmark", "pendulum", "--trials", "60",
           "--iterations", "40", "--retest", "50", "--workers", "2", "--lockstep", "1", "--out", str(tmp_path)]
    proc = subprocess.Popen(cmd, start_new_session=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    path = tmp_path / FILENAME
    deadline = time.monotonic() + 300   # a hang guard: waits for two finished trials, however loaded the machine
    try:
        while time.monotonic() < deadline:
            if path.exists() and sum('"kind":"trial"' in line for line in path.read_text().splitlines()) >= 2:
                break
            assert proc.poll() is None, proc.communicate()
            time.sleep(0.1)
        else:
            pytest.fail("no trial finished within 300 s")
        os.killpg(proc.pid, signal.SIGINT)
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 130, err
    assert "interrupted" in err
    res = load_results(path)
    assert res.footer is not None and res.footer["interrupted"] is True
    assert res.torn_lines == 0
    assert 2 <= len(res.trials) < 60
    assert res.footer["trials_finished"] == len(res.trials)
    for t in res.trials:
        assert t["iteration"] == list(range(41))
    assert np.all(res.matrix("metric") >= 1)


def _hold_lock_until_killed(lock, holding):
    """A pool worker's start (experiment._worker_init), then inside ``lock`` until a signal ends the process:
    as a worker inside the result queue's put when Pool.terminate() ends it."""
    experiment._worker_init()
    with lock:
        holding.set()
        while True:
            time.sleep(1.0)   # the child's idle wait; the test waits on events


def test_a_pool_worker_ended_by_sigterm_releases_the_locks_it_holds():
    """Pool.terminate() ends its workers with SIGTERM; a worker killed inside the result queue's lock left
    it held and terminate() waited forever for the parent's task thread (a busy-loop run of the suite hung
    so in test_lockstep's shared-pool test). A worker of ours exits through an exception instead, which
    releases the lock: the parent can take it, and the worker's status is 128 + SIGTERM."""
    import multiprocessing

    ctx = multiprocessing.get_context("spawn")   # as experiment.worker_pool starts its workers
    lock, holding = ctx.Lock(), ctx.Event()
    worker = ctx.Process(target=_hold_lock_until_killed, args=(lock, holding))
    worker.start()
    try:
        assert holding.wait(timeout=120), "the worker never took the lock"
        worker.terminate()
        assert lock.acquire(timeout=120), "the lock stayed held by the ended worker"
        lock.release()
        worker.join(timeout=120)
        assert worker.exitcode == 128 + signal.SIGTERM
    finally:
        if worker.is_alive():
            worker.kill()
            worker.join(timeout=30)
