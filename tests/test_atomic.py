"""mcsps_ros.files: every file the package writes under a final name is whole, whatever happens to its writer.

The helper itself (old file intact when the writer raises, no temporary left, concurrent writers, fsync of the
file and of the folder, results lines appended whole) and the writers that go through it: the MCAP recorder,
the results file, report's summary and figures, checkpoints."""

import json
import os
import subprocess
import sys
import threading

import pytest

from mcsps_ros import files
from mcsps_ros.files import AtomicFile, append_line, atomic_write, leftovers, open_append, write_bytes, write_text


def names(folder):
    return sorted(os.listdir(folder))


def test_a_write_appears_whole_under_its_name_with_no_temporary_left(tmp_path):
    path = tmp_path / "a.txt"
    with atomic_write(path) as f:
        f.write("first ")
        assert not path.exists()  # nothing under the name until the block ends
        assert [os.path.basename(p) for p in leftovers(path)] == [n for n in names(tmp_path)]
        f.write("line\n")
    assert path.read_text() == "first line\n" and names(tmp_path) == ["a.txt"]
    write_bytes(path, b"\x00\x01")
    assert path.read_bytes() == b"\x00\x01" and names(tmp_path) == ["a.txt"]
    assert write_text(tmp_path / "b.md", "# b\n") == tmp_path / "b.md"
    assert (tmp_path / "b.md").read_text() == "# b\n"


def test_the_file_has_the_permissions_of_an_ordinary_open(tmp_path):
    write_text(tmp_path / "ordinary", "x")
    with open(tmp_path / "reference", "w") as f:
        f.write("x")
    assert os.stat(tmp_path / "ordinary").st_mode == os.stat(tmp_path / "reference").st_mode


@pytest.mark.parametrize("error", [RuntimeError("disk said no"), KeyboardInterrupt(), SystemExit(143)],
                         ids=["exception", "KeyboardInterrupt", "SystemExit"])
def test_a_writer_that_raises_mid_write_leaves_the_old_file_and_no_temporary(tmp_path, error):
    path = tmp_path / "results.jsonl"
    path.write_text("the old file\n")
    with pytest.raises(type(error)):
        with atomic_write(path) as f:
            f.write("half of the new")
            f.flush()  # on disk, under the temporary name
            raise error
    assert path.read_text() == "the old file\n"
    assert names(tmp_path) == ["results.jsonl"]


def test_a_failed_commit_leaves_the_old_file_and_no_temporary(tmp_path, monkeypatch):
    path = tmp_path / "x.json"
    path.write_text("old")

    def refuse(src, dst):
        raise OSError(28, "No space left on device")
    monkeypatch.setattr(files.os, "replace", refuse)
    with pytest.raises(OSError, match="No space left"):
        write_text(path, "new")
    assert path.read_text() == "old" and names(tmp_path) == ["x.json"]


def test_file_and_folder_are_fsynced_around_the_rename(tmp_path, monkeypatch):
    events = []
    real_fsync, real_replace = os.fsync, os.replace

    def fsync(fd):
        events.append(("fsync", os.readlink(f"/proc/self/fd/{fd}")))
        real_fsync(fd)

    def replace(src, dst):
        events.append(("replace", os.fspath(src), os.fspath(dst)))
        real_replace(src, dst)
    monkeypatch.setattr(files.os, "fsync", fsync)
    monkeypatch.setattr(files.os, "replace", replace)
    path = tmp_path / "ck.json"
    write_text(path, "{}")
    [(_, synced_file), (_, src, dst), (_, synced_folder)] = events
    assert synced_file == src and os.path.dirname(src) == str(tmp_path)  # the data, before its name
    assert os.path.basename(src).startswith(".ck.json.") and src.endswith(".part")
    assert dst == str(path) and synced_folder == str(tmp_path)  # then the rename itself


def test_two_writers_of_one_path_never_share_a_temporary(tmp_path):
    path = tmp_path / "f.bin"
    a, b = AtomicFile(path), AtomicFile(path)
    assert a.temporary != b.temporary and len(leftovers(path)) == 2
    a.write(b"A" * 100_000)
    b.write(b"B" * 50_000)
    b.commit()
    assert path.read_bytes() == b"B" * 50_000
    a.commit()
    assert path.read_bytes() == b"A" * 100_000 and names(tmp_path) == ["f.bin"]
    with pytest.raises(ValueError, match="already committed"):
        a.commit()
    assert a.discard() is None and path.exists()  # discarding a committed file leaves it


def test_concurrent_writers_each_leave_a_whole_file(tmp_path):
    # Threads writing the same path as fast as they can: at every moment and at the end, the file is one
    # writer's whole text, never a mix or a prefix.
    path = tmp_path / "shared.json"
    write_text(path, json.dumps({"writer": -1, "rows": []}))
    rows = 20_000
    stop = threading.Event()
    seen, errors = [], []

    def writer(k):
        try:
            for n in range(15):
                text = json.dumps({"writer": k, "n": n, "rows": list(range(rows))})
                with atomic_write(path) as f:
                    for start in range(0, len(text), 4096):  # many writes per file: a mix would show
                        f.write(text[start:start + 4096])
        except BaseException as exc:  # reported below
            errors.append(exc)

    def reader():
        try:
            while not stop.is_set():
                doc = json.loads(path.read_text())
                seen.append(doc["writer"])
                assert doc["writer"] == -1 or doc["rows"] == list(range(rows)), doc["writer"]
        except BaseException as exc:
            errors.append(exc)

    threads = [threading.Thread(target=writer, args=(k,)) for k in range(4)]
    watcher = threading.Thread(target=reader)
    watcher.start()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    stop.set()
    watcher.join()
    assert errors == [] and seen  # the reader saw only whole files
    final = json.loads(path.read_text())
    assert final["writer"] in range(4) and final["n"] == 14 and final["rows"] == list(range(rows))
    assert names(tmp_path) == ["shared.json"]


WRITER = """
import sys
from mcsps_ros.files import write_text
k = int(sys.argv[2])
for n in range(int(sys.argv[3])):
    write_text(sys.argv[1], f"writer {k} file {n} " + "x" * 200_000 + " end")
"""


def test_concurrent_processes_each_leave_a_whole_file(tmp_path):
    path = tmp_path / "shared.txt"
    procs = [subprocess.Popen([sys.executable, "-c", WRITER, str(path), str(k), "20"]) for k in range(3)]
    assert [p.wait(timeout=120) for p in procs] == [0, 0, 0]
    text = path.read_text()
    head, tail = text.split(" x", 1)[0], text[-4:]
    assert head.split()[0] == "writer" and head.split()[3] == "19" and tail == " end"
    assert len(text) == len(head) + 1 + 200_000 + 4
    assert names(tmp_path) == ["shared.txt"]


def test_append_line_writes_each_line_whole_in_one_write(tmp_path, monkeypatch):
    path = tmp_path / "lines.jsonl"
    path.write_text("header\n")
    writes, syncs = [], []
    real_write, real_fsync = os.write, os.fsync
    monkeypatch.setattr(files.os, "write", lambda fd, data: writes.append(bytes(data)) or real_write(fd, data))
    monkeypatch.setattr(files.os, "fsync", lambda fd: syncs.append(fd) or real_fsync(fd))
    fd = open_append(path)
    try:
        long_line = json.dumps({"values": list(range(20_000))})
        append_line(fd, long_line)
        append_line(fd, "short")
    finally:
        os.close(fd)
    assert writes == [(long_line + "\n").encode(), b"short\n"] and syncs == [fd, fd]
    assert path.read_text() == "header\n" + long_line + "\nshort\n"


def test_append_line_finishes_a_short_write(tmp_path, monkeypatch):
    # A write the kernel takes in part (a signal, a nearly full disk): the rest follows in the same call.
    path = tmp_path / "lines.jsonl"
    path.write_text("")
    real_write = os.write
    monkeypatch.setattr(files.os, "write", lambda fd, data: real_write(fd, bytes(data)[:7]))
    fd = open_append(path)
    try:
        append_line(fd, "a line longer than seven bytes")
    finally:
        os.close(fd)
    assert path.read_text() == "a line longer than seven bytes\n"


# -- the package's writers go through the helper ------------------------------------------------------------------
@pytest.fixture
def commits(monkeypatch):
    """Paths committed through AtomicFile, in order (the helper still writes)."""
    done = []
    real = AtomicFile.commit

    def commit(self):
        done.append(os.path.basename(self.path))
        return real(self)
    monkeypatch.setattr(AtomicFile, "commit", commit)
    return done


def test_the_checkpoint_writer_goes_through_the_helper(tmp_path, commits):
    from mcsps_ros.recording import checkpoint

    checkpoint.write(tmp_path / "ck.json", {"format": checkpoint.FORMAT})
    assert commits == ["ck.json"] and names(tmp_path) == ["ck.json"]


def test_the_recorder_goes_through_the_helper(tmp_path, commits):
    from mcsps_ros.recording.bag import McapRecorder

    with McapRecorder(tmp_path / "r.mcap", "pendulum") as rec:
        rec.write_step(0, [0.0, 0.0])
    assert commits == ["r.mcap"] and names(tmp_path) == ["r.mcap"]


def test_the_results_writer_goes_through_the_helper(tmp_path, commits, monkeypatch):
    from mcsps_ros.reproduction import results

    appended = []
    real_append = results.append_line
    monkeypatch.setattr(results, "append_line", lambda fd, line: appended.append(json.loads(line)["kind"])
                        or real_append(fd, line))
    config = {"benchmark": "pendulum", "method": "swarm", "trials": 1, "iterations": 0, "trajectories": 1,
              "retest": 1, "problem": {}, "swarm": {"size": 1, "personal_best": "keep"}}
    writer = results.ResultsWriter(tmp_path / "results.jsonl", config, 0)
    writer.add_trial({"trial": 0, "seed": [1], "iteration": [0], "estimate": [0.0], "metric": [1.0],
                      "trajectories": [1], "seconds": [0.0], "initial_best": [0.0], "final_best": [0.0],
                      "wall_seconds": 0.0})
    writer.close()
    assert commits == ["results.jsonl"] and appended == ["trial", "footer"]
    assert names(tmp_path) == ["results.jsonl"]
    loaded = results.load_results(tmp_path)
    assert len(loaded.trials) == 1 and loaded.footer["trials_finished"] == 1


def test_report_writes_its_figures_and_summary_through_the_helper(tmp_path, commits):
    from mcsps_ros.reproduction import experiment, report

    assert experiment.main(["--trials", "1", "--iterations", "1", "--retest", "2", "--workers", "1", "--quiet",
                            "--out", str(tmp_path / "run")]) == 0
    del commits[:]
    written = report.draw([str(tmp_path / "run")], str(tmp_path / "out"))
    assert sorted(commits) == sorted(os.path.basename(p) for p in written) == ["fig1.png", "summary.md"]
    assert names(tmp_path / "out") == ["fig1.png", "summary.md"]
    assert (tmp_path / "out" / "fig1.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_save_figure_writes_the_format_of_the_suffix(tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(2, 1), dpi=50)
    ax.plot([0, 1], [1, 0])
    files.save_figure(fig, tmp_path / "a.png", dpi=50)
    files.save_figure(fig, tmp_path / "a.svg")
    plt.close(fig)
    assert (tmp_path / "a.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert b"<svg" in (tmp_path / "a.svg").read_bytes()[:500]
    assert names(tmp_path) == ["a.png", "a.svg"]
