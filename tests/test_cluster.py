"""experiment --scheduler: trials on a real Dask cluster (`dask scheduler`, `dask worker` processes on 127.0.0.1).

No mocks: the test starts the scheduler and two workers with the `dask` command of this environment and
runs experiments on them, in this process and as `experiment` subprocesses. Every wait is on an event
(scheduler file, worker count, a trial line, a task running on a worker) with a deadline.
"""

import json
import os
import signal
import socket
import subprocess
import sys
import sysconfig
import time
from types import SimpleNamespace

import dask
import pytest
from distributed import Client

import mcsps_ros
from mcsps_ros.reproduction import experiment
from mcsps_ros.reproduction.results import FILENAME, load_results

pytestmark = pytest.mark.ros  # starts ROS node processes or servers

DASK = os.path.join(os.path.dirname(sys.executable), "dask")
STARTUP = 180  # s: processes start slowly while both cores are busy
RUN = 300      # s: longest a test's experiment may take on a loaded machine
# About 1 s per trial on an idle core: long enough to catch one running on a worker.
SLOW = ["--trials", "8", "--iterations", "40", "--retest", "100", "--seed", "3"]


def trial_lines(path):
    """The trial lines of a results file as parsed JSON, sorted by index, wall times left out."""
    out = []
    with open(path, encoding="utf-8") as f:
        for line in f:
            obj = json.loads(line)
            if obj["kind"] == "trial":
                obj.pop("seconds")
                obj.pop("wall_seconds")
                out.append(obj)
    return sorted(out, key=lambda t: t["trial"])


def wait_for(condition, timeout, what, procs=()):
    """Poll ``condition`` until it returns something true; fail after ``timeout`` s or if a process died."""
    deadline = time.monotonic() + timeout
    while True:
        value = condition()
        if value:
            return value
        for proc, log in procs:
            if proc.poll() is not None:
                pytest.fail(f"{what}: process {proc.args[:3]} exited ({proc.returncode}):\n{log.read_text()[-3000:]}")
        if time.monotonic() > deadline:
            pytest.fail(f"no {what} within {timeout} s")
        time.sleep(0.05)


def start(args, log, **kwargs):
    """A process in a session of its own (killing its group ends a worker's nanny and worker both)."""
    return subprocess.Popen(args, stdout=open(log, "w"), stderr=subprocess.STDOUT, start_new_session=True, **kwargs)


def stop(proc):
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=30)


def start_worker(address, name, tmp):
    log = tmp / f"{name}.log"
    # --death-timeout: a worker left behind by a crashed test run ends once the scheduler is gone.
    proc = start([DASK, "worker", address, "--nthreads", "1", "--name", name, "--no-dashboard",
                  "--local-directory", str(tmp / name), "--death-timeout", "60"], log)
    return proc, log


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    """A scheduler on a free port of 127.0.0.1 and two single-thread workers; a client of it for the checks."""
    tmp = tmp_path_factory.mktemp("dask")
    scheduler_file = tmp / "scheduler.json"
    log = tmp / "scheduler.log"
    scheduler = start([DASK, "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
                       "--scheduler-file", str(scheduler_file), "--idle-timeout", "900"], log)
    procs = [scheduler]
    client = None
    try:
        def address():
            try:  # the file is written in place: it may be there but not complete yet
                return json.loads(scheduler_file.read_text())["address"]
            except (OSError, ValueError, KeyError):
                return None

        addr = wait_for(address, STARTUP, "scheduler file", [(scheduler, log)])
        workers = [start_worker(addr, f"w{i}", tmp) for i in range(2)]
        procs += [p for p, _ in workers]
        client = Client(addr, timeout=STARTUP)
        client.wait_for_workers(2, timeout=STARTUP)
        client.get_task_stream()  # installs the scheduler's task-stream record, read by the tests
        yield SimpleNamespace(address=addr, client=client, tmp=tmp, procs=procs)
    finally:
        if client is not None:
            client.close()
        for proc in reversed(procs):
            stop(proc)


@pytest.fixture(scope="module")
def slow_reference(tmp_path_factory):
    """Trial lines of the SLOW experiment run locally, in this process."""
    out = tmp_path_factory.mktemp("local")
    assert experiment.main(SLOW + ["--workers", "1", "--quiet", "--out", str(out)]) == 0
    return trial_lines(out / FILENAME)


def key_trials(key):
    """The trial indices of a task key ``mcsps-trial-I_J_..-RUN`` (one lockstep group)."""
    return [int(k) for k in str(key).split("-")[2].split("_")]


def trial_workers(client, since):
    """{trial key: [workers that finished it]} from the scheduler's task stream, for runs started after ``since``."""
    out = {}
    for record in client.get_task_stream(start=since):
        started = min(s["start"] for s in record["startstops"])
        if str(record["key"]).startswith("mcsps-trial-") and started >= since:
            out.setdefault(record["key"], []).append(record["worker"])
    return out


def test_cluster_gives_the_local_trials(cluster, tmp_path, capsys):
    argv = ["--trials", "6", "--iterations", "5", "--retest", "5", "--seed", "11"]
    assert experiment.main(argv + ["--workers", "1", "--quiet", "--out", str(tmp_path / "local")]) == 0
    since = time.time()
    assert experiment.main(argv + ["--scheduler", cluster.address, "--out", str(tmp_path / "dask")]) == 0
    err = capsys.readouterr().err
    assert f"on the Dask cluster at {cluster.address}" in err and "6/6 trials" in err  # same progress bar
    local, remote = trial_lines(tmp_path / "local" / FILENAME), trial_lines(tmp_path / "dask" / FILENAME)
    assert [t["trial"] for t in remote] == list(range(6))
    assert remote == local
    res = load_results(tmp_path / "dask")
    assert res.footer["interrupted"] is False and res.footer["trials_finished"] == 6
    ran = trial_workers(cluster.client, since)
    # Default groups: at least 2 per worker thread, so 3 tasks of 2 trials here.
    assert sorted(t for key in ran for t in key_trials(key)) == list(range(6)) and len(ran) == 3
    assert all(len(w) == 1 for w in ran.values())  # each group ran once
    assert len({w[0] for w in ran.values()}) == 2  # both workers took trials


def test_lockstep_groups_on_the_cluster_give_the_local_trials(cluster, tmp_path):
    """--lockstep 4: one task per group of trials (keys name the group's trials), the same trial lines."""
    argv = ["--trials", "7", "--iterations", "3", "--retest", "5", "--seed", "12", "--quiet"]
    assert experiment.main(argv + ["--workers", "1", "--lockstep", "1", "--out", str(tmp_path / "local")]) == 0
    since = time.time()
    assert experiment.main(argv + ["--scheduler", cluster.address, "--lockstep", "4",
                                   "--out", str(tmp_path / "dask")]) == 0
    assert trial_lines(tmp_path / "dask" / FILENAME) == trial_lines(tmp_path / "local" / FILENAME)
    groups = sorted(k.split("-")[2] for k in trial_workers(cluster.client, since))
    assert groups == ["0_1_2_3", "4_5_6"]


def test_a_lost_worker_costs_its_trial_a_rerun(cluster, slow_reference, tmp_path):
    """A third worker is killed (SIGKILL, nanny and all) while a trial runs on it; the file is the same."""
    client = cluster.client
    proc, log = start_worker(cluster.address, "doomed", tmp_path)
    try:
        client.wait_for_workers(3, timeout=STARTUP)
        doomed = wait_for(lambda: [a for a, info in client.scheduler_info()["workers"].items()
                                   if info.get("name") == "doomed"], STARTUP, "doomed worker")[0]
        since = time.time()
        out = tmp_path / "out"
        run_log = tmp_path / "experiment.log"
        run = start([sys.executable, "-m", "mcsps_ros.reproduction.experiment", *SLOW, "--scheduler", cluster.address,
                     "--out", str(out)], run_log)
        try:
            def running_on_doomed():
                keys = [k for k in client.call_stack().get(doomed, {}) if str(k).startswith("mcsps-trial-")]
                return keys[0] if keys else None

            key = wait_for(running_on_doomed, RUN, "trial running on the doomed worker", [(run, run_log)])
            os.killpg(proc.pid, signal.SIGKILL)
            assert run.wait(timeout=RUN) == 0, run_log.read_text()
        finally:
            stop(run)
    finally:
        stop(proc)
    assert trial_lines(out / FILENAME) == slow_reference
    res = load_results(out)
    assert res.footer["interrupted"] is False and res.footer["trials_finished"] == len(res.trials) == 8
    assert sum('"kind":"trial"' in line for line in open(out / FILENAME)) == 8  # each trial written once
    # The killed trial finished on another worker (the doomed one never reported it).
    finished_by = trial_workers(client, since)[key]
    assert doomed not in finished_by and finished_by


def test_ctrl_c_on_a_cluster_keeps_finished_trials_and_resume_completes(cluster, slow_reference, tmp_path):
    out = tmp_path / "out"
    path = out / FILENAME
    run_log = tmp_path / "experiment.log"
    argv = [*SLOW, "--scheduler", cluster.address, "--out", str(out)]
    run = start([sys.executable, "-m", "mcsps_ros.reproduction.experiment", *argv], run_log)
    try:
        wait_for(lambda: path.exists() and sum('"kind":"trial"' in line for line in open(path)) >= 2,
                 RUN, "two finished trials", [(run, run_log)])
        os.killpg(run.pid, signal.SIGINT)  # as a terminal's Ctrl-C
        assert run.wait(timeout=60) == 130, run_log.read_text()
    finally:
        stop(run)
    assert "interrupted" in run_log.read_text()
    res = load_results(path)
    assert res.footer is not None and res.footer["interrupted"] is True and res.torn_lines == 0
    assert 2 <= len(res.trials) < 8 and res.footer["trials_finished"] == len(res.trials)
    kept = {t["trial"] for t in res.trials}
    # The cancelled trials leave the cluster (none stays queued or held for a client that is gone).
    wait_for(lambda: not [k for k in cluster.client.run_on_scheduler(lambda dask_scheduler: list(dask_scheduler.tasks))
                          if str(k).startswith("mcsps-trial-")], 60, "empty scheduler")
    # The rest, on the cluster again.
    since = time.time()
    assert experiment.main(argv[:-2] + ["--resume", str(out), "--quiet"]) == 0
    assert trial_lines(path) == slow_reference
    ran = [t for key in trial_workers(cluster.client, since) for t in key_trials(key)]
    assert sorted(ran) == sorted(set(range(8)) - kept)  # only the missing trials ran, once each


def test_a_worker_without_the_package_is_named_before_anything_runs(cluster, tmp_path, capsys):
    """A worker of the same Python that cannot import mcsps_ros: no site (-S), so no editable-install hook."""
    client = cluster.client
    env = {**os.environ, "PYTHONPATH": sysconfig.get_paths()["purelib"]}
    log = tmp_path / "bare.log"
    proc = start([sys.executable, "-S", "-m", "distributed.cli.dask_worker", cluster.address, "--nthreads", "1",
                  "--no-nanny", "--no-dashboard", "--name", "bare", "--local-directory", str(tmp_path / "w")],
                 log, env=env, cwd=tmp_path)

    def bare():
        return [a for a, w in client.scheduler_info()["workers"].items() if w.get("name") == "bare"]
    try:
        address = wait_for(bare, STARTUP, "worker without the package", [(proc, log)])[0]
        with pytest.raises(SystemExit) as exc:
            experiment.main(["--trials", "2", "--iterations", "1", "--scheduler", cluster.address, "--quiet",
                             "--out", str(tmp_path / "out")])
    finally:
        stop(proc)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert f"Dask workers without mcsps_ros {mcsps_ros.__version__}: {address} (ModuleNotFoundError" in err
    assert "No module named 'mcsps_ros'" in err
    assert not (tmp_path / "out" / FILENAME).exists()
    wait_for(lambda: not bare(), 60, "bare worker gone")


@pytest.mark.parametrize("address, reason", [
    (None, "Timed out trying to connect"),  # a free port: nothing listens there
    ("tcp://127.0.0.1", "missing port number"),
    ("udp://127.0.0.1:8786", "unknown address scheme 'udp'"),
])
def test_unreachable_scheduler_is_a_clear_error(tmp_path, capsys, address, reason):
    address = address or f"tcp://127.0.0.1:{free_port()}"
    with dask.config.set({"distributed.comm.timeouts.connect": "2s"}):
        with pytest.raises(SystemExit) as exc:
            experiment.main(["--trials", "2", "--iterations", "1", "--scheduler", address, "--out", str(tmp_path),
                             "--quiet"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert f"cannot reach the Dask scheduler at {address}: " in err and reason in err
    assert not (tmp_path / FILENAME).exists()
