"""experiment --resume: an interrupted results file continued to the same trial lines as an uninterrupted run."""

import json
import os
import signal
import subprocess
import sys
import time

import pytest

from mcsps_ros.reproduction import experiment, report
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


# -- malformed files: one line naming the file, the line and the field, exit 2, through the real executables ------
def executable(name):
    """The console script ``name`` of this environment (what a user runs)."""
    path = os.path.join(os.path.dirname(sys.executable), name)
    assert os.path.exists(path), f"no {name} beside {sys.executable}: install the package (pip install -e .)"
    return path


def damaged(lines, case):
    """The lines of a FAST results file (header, 4 trials, footer) with one fault of kind ``case``."""
    trial = json.loads(lines[2])
    if case == "no trial field":
        del trial["trial"]
        return lines[:2] + [json.dumps(trial)] + lines[3:], "line 3: field 'trial' is missing"
    if case == "not JSON":
        return lines[:1] + ["{\"kind\": \"trial\", oops}"] + lines[2:], "line 2: not JSON"
    if case == "wrong type":
        trial["metric"] = "6 numbers"
        return lines[:2] + [json.dumps(trial)] + lines[3:], \
            "line 3: field 'metric' must be a list of 6 entries, got string \"6 numbers\""
    if case == "wrong entry":
        trial["trajectories"][4] = -1
        return lines[:2] + [json.dumps(trial)] + lines[3:], \
            "line 3: field 'trajectories[4]' must be an integer >= 0, got integer -1"
    if case == "truncated line, then more":  # a cut line that is not the file's last bytes
        return lines[:2] + [lines[2][:60]] + lines[3:5], "line 3: not JSON"
    if case == "header field":
        header = json.loads(lines[0])
        header["config"]["trials"] = "4"
        return [json.dumps(header)] + lines[1:], "line 1: field 'config.trials' must be an integer >= 1, got string \"4\""
    if case == "trial twice":
        return lines[:3] + [lines[2]] + lines[4:], f"line 4: field 'trial' = {trial['trial']} again (first on line 3)"
    if case == "trial out of range":
        trial["trial"] = 4
        return lines[:2] + [json.dumps(trial)] + lines[3:], \
            "line 3: field 'trial' = 4 is outside 0 .. 3 (the header's config.trials)"
    raise AssertionError(case)


CASES = ["no trial field", "not JSON", "wrong type", "wrong entry", "truncated line, then more", "header field",
         "trial twice", "trial out of range"]


@pytest.fixture(scope="module")
def fast_lines(tmp_path_factory):
    path = run(FAST + ["--workers", "1"], tmp_path_factory.mktemp("fast_lines"))
    return path.read_text().splitlines()


def damaged_dir(tmp_path, fast_lines, case):
    """A results folder holding the damaged file: (folder, file, its bytes, the line every reader must print)."""
    lines, says = damaged(fast_lines, case)
    folder = tmp_path / case.replace(" ", "_").replace(",", "")
    folder.mkdir()
    path = folder / FILENAME
    path.write_text("\n".join(lines) + "\n")
    return folder, path, path.read_bytes(), f"{path}, {says}"


@pytest.mark.parametrize("case", CASES)
def test_a_malformed_results_file_is_one_line_and_exit_2(tmp_path, fast_lines, case, capsys):
    # experiment --resume and report in this process (their main(), as the executables call it); the
    # executables themselves are run on one of the cases below.
    folder, path, before, line = damaged_dir(tmp_path, fast_lines, case)
    with pytest.raises(SystemExit) as stopped:
        experiment.main([*FAST, "--workers", "1", "--quiet", "--resume", str(folder)])
    assert (stopped.value.code, capsys.readouterr().err) == (2, f"experiment: error: {line}\n")
    out = folder / "figures"
    with pytest.raises(SystemExit) as stopped:
        report.main([str(folder), "--out", str(out)])
    assert (stopped.value.code, capsys.readouterr().err) == (2, f"report: error: {line}\n")
    assert path.read_bytes() == before and not out.exists()  # nothing written, nothing changed


def test_the_executables_say_the_same_line_of_a_malformed_file(tmp_path, fast_lines):
    folder, path, before, line = damaged_dir(tmp_path, fast_lines, "wrong entry")
    resume = subprocess.run([executable("experiment"), *FAST, "--workers", "1", "--quiet", "--resume", str(folder)],
                            capture_output=True, text=True, timeout=300)
    assert (resume.returncode, resume.stderr) == (2, f"experiment: error: {line}\n"), resume.stderr
    out = folder / "figures"
    drawn = subprocess.run([executable("report"), str(folder), "--out", str(out)], capture_output=True, text=True,
                           timeout=300)
    assert (drawn.returncode, drawn.stderr) == (2, f"report: error: {line}\n"), drawn.stderr
    assert path.read_bytes() == before and not out.exists()


def test_a_torn_last_line_is_named_and_the_rest_is_read(tmp_path, fast_lines, capsys):
    # Only a hard kill mid-write leaves a torn line, and only as the file's last bytes (no newline after it):
    # the trial it held is not in the file; report draws the others and says so, --resume runs it again.
    path = tmp_path / FILENAME
    path.write_text("\n".join(fast_lines[:3] + [fast_lines[3][:80]]))
    note = f"{path}, line 4: torn (cut short by a hard kill while it was written); ignored, the rest of the file is read"
    out = tmp_path / "figures"
    drawn = subprocess.run([executable("report"), str(tmp_path), "--out", str(out)], capture_output=True, text=True,
                           timeout=300)
    assert drawn.returncode == 0 and drawn.stderr == f"report: {note}\n", drawn.stderr
    assert "2 of 4 trials (interrupted)" in drawn.stdout and sorted(os.listdir(out)) == ["fig1.png", "summary.md"]
    assert experiment.main(FAST + ["--workers", "1", "--quiet", "--resume", str(tmp_path)]) == 0
    assert f"experiment: {note}\n" in capsys.readouterr().err
    assert kinds(path) == ["header"] + ["trial"] * 4 + ["footer"]
