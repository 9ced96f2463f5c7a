"""experiment --resume: an interrupted results file continued to the same trial lines as an uninterrupted run."""

import json
import os
import signal
import subprocess
import sys
import time

import pytest

from mcsps_ros.reproduction import experiment
from mcsps_ros.reproduction.results import FILENAME, load_results

# About 1 s per trial on an idle core: a SIGKILL after two trials lands mid-way.
SLOW = ["--trials", "8", "--iterations", "40", "--retest", "100", "--seed", "7"]
FAST = ["--trials", "4", "--iterations", "5", "--retest", "5", "--seed", "7"]


def trial_lines(path):
    """The trial lines of a results file as parsed JSON, sorted by index, wall times left out."""
    out = []
    with open(path, encoding="utf-8") as f:
        for line in f:
            try:
                obj = json.loads(line)
            except json.JSONDecodeError:
                continue  # a torn last line
            if obj["kind"] == "trial":
                obj.pop("seconds")
                obj.pop("wall_seconds")
                out.append(obj)
    return sorted(out, key=lambda t: t["trial"])


def kinds(path):
    return [json.loads(line)["kind"] for line in open(path, encoding="utf-8")]


def run(argv, out):
    assert experiment.main(argv + ["--quiet", "--out", str(out)]) == 0
    return out / FILENAME


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """Uninterrupted runs: {name: trial lines}, computed when first asked for."""
    cache = {}

    def get(name, argv):
        if name not in cache:
            cache[name] = trial_lines(run(argv + ["--workers", "1"], tmp_path_factory.mktemp(name)))
        return cache[name]
    return get


def test_resume_after_sigkill_gives_the_uninterrupted_trials(tmp_path, reference):
    out = tmp_path / "out"
    path = out / FILENAME
    cmd = [sys.executable, "-m", "mcsps_ros.reproduction.experiment", *SLOW, "--workers", "2", "--quiet", "--out", str(out)]
    proc = subprocess.Popen(cmd, start_new_session=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 300
    try:
        while not (path.exists() and sum('"kind":"trial"' in line for line in open(path)) >= 2):
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, "no two trials within 300 s"
            time.sleep(0.05)
        os.killpg(proc.pid, signal.SIGKILL)  # the run and its pool's workers: no clean-up at all
        proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    before = path.read_text()
    killed = load_results(path)
    assert killed.footer is None and 2 <= len(killed.trials) < 8  # really mid-way
    assert experiment.main(SLOW + ["--workers", "2", "--quiet", "--resume", str(out)]) == 0
    assert trial_lines(path) == reference("slow", SLOW)
    assert kinds(path) == ["header"] + ["trial"] * 8 + ["footer"]
    res = load_results(path)
    assert res.torn_lines == 0 and res.footer["interrupted"] is False
    assert res.footer["trials_kept"] == len(killed.trials) and res.footer["trials_finished"] == 8
    assert len(res.header["resumed"]) == 1 and res.header["created"] == killed.header["created"]
    # The kept trials are the earlier lines, byte for byte.
    after = set(path.read_text().splitlines())
    assert all(line in after for line in before.splitlines() if '"kind":"trial"' in line)


@pytest.mark.parametrize("tail", ["torn line", "footer"])
def test_resume_drops_a_torn_line_or_an_old_footer(tmp_path, reference, tail):
    path = run(FAST + ["--workers", "1"], tmp_path)
    lines = path.read_text().splitlines()
    assert kinds(path) == ["header"] + ["trial"] * 4 + ["footer"]
    if tail == "torn line":  # a hard kill in the middle of writing trial line 3
        path.write_text("\n".join(lines[:3] + [lines[3][:len(lines[3]) // 2]]))
    else:  # a Ctrl-C'd run's file
        path.write_text("\n".join(lines[:3] + ['{"kind":"footer","interrupted":true,"trials_finished":2,'
                                               '"wall_seconds":1.0}']) + "\n")
    assert len(load_results(path).trials) == 2
    assert experiment.main(FAST + ["--workers", "1", "--quiet", "--resume", str(tmp_path)]) == 0
    assert trial_lines(path) == reference("fast", FAST)
    assert kinds(path) == ["header"] + ["trial"] * 4 + ["footer"]
    assert load_results(path).footer["trials_kept"] == 2


def test_resume_of_a_complete_file_leaves_it_as_it_is(tmp_path):
    path = run(FAST + ["--workers", "1"], tmp_path)
    before = path.read_bytes()
    assert experiment.main(FAST + ["--workers", "1", "--quiet", "--resume", str(tmp_path)]) == 0
    assert path.read_bytes() == before


def test_resume_may_grow_the_trials(tmp_path, reference):
    run(FAST + ["--workers", "1"], tmp_path)
    grown = [a if a != "4" else "6" for a in FAST]
    assert experiment.main(grown + ["--workers", "1", "--quiet", "--resume", str(tmp_path)]) == 0
    assert trial_lines(tmp_path / FILENAME) == reference("fast6", grown)
    res = load_results(tmp_path)
    assert res.config["trials"] == 6 and res.footer["trials_kept"] == 4


@pytest.mark.parametrize("change, messages", [
    (["--iterations", "6", "--seed", "8"], ["iterations: 5 in the file, 6 here", "seed: 7 in the file, 8 here"]),
    (["--trials", "3"], ["trials: 4 in the file, 3 here (--trials may grow on resume, not shrink)"]),
    (["--topology", "ring"], ['swarm.topology: "von_neumann" in the file, "ring" here']),
    (["--fitness", "sum"], ['problem.fitness: (not set) in the file, "sum" here']),
])
def test_a_different_configuration_is_named_and_nothing_changes(tmp_path, capsys, change, messages):
    path = run(FAST + ["--workers", "1"], tmp_path)
    before = path.read_bytes()
    argv = FAST + change  # argparse: the later option wins
    with pytest.raises(SystemExit) as exc:
        experiment.main(argv + ["--quiet", "--resume", str(tmp_path)])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "cannot resume" in err and "different configuration" in err
    for message in messages:
        assert message in err
    assert path.read_bytes() == before


def test_nothing_to_resume_is_a_clear_error(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        experiment.main(FAST + ["--quiet", "--resume", str(tmp_path)])
    assert exc.value.code == 2
    assert "nothing to resume" in capsys.readouterr().err
