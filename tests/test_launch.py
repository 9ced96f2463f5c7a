"""The launch files: what they declare, the commands they build (those the README documents), and those commands
run for real.

`launch` and `launch_ros` are not on PyPI, so the files are loaded against the stand-in in
tests/launch_standin/ (the few names they use, resolving substitutions and building commands as launch_ros
does). What this cannot show, the README says: that the real launch_ros accepts the files.
"""

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from ros_helpers import output, unique_namespace

sys.path.insert(0, str(Path(__file__).parent / "launch_standin"))
import standin  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
LAUNCH = REPO / "launch"
SHARES = {"mcsps_ros": str(REPO)}   # the source tree has the share folder's layout (config/, bags/, launch/)
FILES = ("train.launch.py", "train_ros.launch.py", "replay.launch.py")
TIMEOUT = 120.0


def documented_commands(launch_file):
    """The command lines the README lists under ``<!-- launch: FILE -->``, with ``$SHARE`` expanded."""
    text = (REPO / "README.md").read_text()
    match = re.search(rf"<!-- launch: {re.escape(launch_file)} -->\s*```text\n(.*?)```", text, re.S)
    assert match, f"README.md documents no commands for {launch_file}"
    return [line.replace("$SHARE", str(REPO)).split() for line in match.group(1).strip().splitlines()]


def built_commands(launch_file, params_dir=None, **arguments):
    description = standin.load(LAUNCH / launch_file)
    context = standin.Context(description, arguments, SHARES)
    return [standin.command(node, context, params_dir) for node in standin.nodes(description)], description


@pytest.mark.parametrize("launch_file", FILES)
def test_launch_files_build_the_commands_the_readme_documents(launch_file):
    commands, _ = built_commands(launch_file)
    assert commands == documented_commands(launch_file)


def test_launch_arguments_reach_every_node():
    commands, description = built_commands("train_ros.launch.py", benchmark="acrobot", namespace="/lab", cpu=1)
    assert [c[0] for c in commands] == ["simulator", "controller", "optimizer"]
    for c in commands:
        assert c[c.index("-r") + 1] == "__ns:=/lab"
        assert c[c.index("--params-file") + 1] == str(REPO / "config" / "acrobot.yaml")
        assert "benchmark:=acrobot" in c and "cpu:=1" in c
    # The launch ends with the optimizer.
    from launch.actions import RegisterEventHandler

    [handler] = [e.event_handler for e in description.entities if isinstance(e, RegisterEventHandler)]
    assert handler.target_action.executable == "optimizer"
    with pytest.raises(KeyError, match="undeclared"):
        built_commands("train.launch.py", bench="pendulum")


def executable(argv):
    """``argv`` with its executable resolved as ``ros2 run`` would (here: the same module run by this Python)."""
    modules = {"simulator": "mcsps_ros.nodes.simulator", "controller": "mcsps_ros.nodes.controller",
               "optimizer": "mcsps_ros.nodes.optimizer", "monitor": "mcsps_ros.nodes.monitor",
               "replay": "mcsps_ros.recording.replay"}
    return [sys.executable, "-m", modules[argv[0]]] + argv[1:]


def start(argv, log_dir):
    name = argv[0]
    proc = subprocess.Popen(executable(argv), env=os.environ.copy(), start_new_session=True,
                            stdout=open(os.path.join(log_dir, f"{name}.out"), "w"),
                            stderr=open(os.path.join(log_dir, f"{name}.err"), "w"))
    proc.log_dir, proc.node_name, proc.log_stem = log_dir, name, name  # as ros_helpers.start_node sets them
    return proc


def params_file(tmp_path, iterations):
    path = tmp_path / "tiny.yaml"
    path.write_text(f"/**:\n  ros__parameters:\n    benchmark: pendulum\n    iterations: {iterations}\n    swarm:\n"
                    "      size: 4\n    retest_trajectories: 5\n    log_every: 1\n    bag_path: none\n")
    return str(path)


def launched(tmp_path, launch_file, iterations):
    """The launch file's processes, started as launch_ros starts them (dict parameters in temporary params
    files), with a params_file of our own and a namespace of the test's."""
    commands, _ = built_commands(launch_file, params_dir=str(tmp_path), namespace=unique_namespace(),
                                 params_file=params_file(tmp_path, iterations))
    return {c[0]: start(c, str(tmp_path)) for c in commands}


def interrupt(procs):
    """SIGINT to each, as Ctrl-C of the launch sends; their exit codes."""
    for p in procs.values():
        if p.poll() is None:
            p.send_signal(signal.SIGINT)
    return {name: p.wait(timeout=30) for name, p in procs.items()}


def test_the_launched_ros_training_runs_to_its_end(tmp_path):
    procs = launched(tmp_path, "train_ros.launch.py", iterations=2)
    optimizer = procs.pop("optimizer")
    try:
        status = optimizer.wait(timeout=TIMEOUT)
    finally:
        codes = interrupt({"optimizer": optimizer, **procs})  # the launch's shutdown once the optimizer ends
    _, err = output(optimizer)
    assert status == 0 and "ros evaluator" in err and "final best" in err, err
    assert set(codes.values()) == {0}, {name: output(p) for name, p in procs.items()}


def test_the_launched_display_pair_shows_the_training(tmp_path):
    procs = launched(tmp_path, "train.launch.py", iterations=100000)
    try:
        deadline = time.monotonic() + TIMEOUT
        # The monitor prints progress lines and the display controller receives the optimizer's bests.
        while not (re.search(r"^\s+\d+\s", output(procs["monitor"])[0], re.M)
                   and "policy swapped" in output(procs["controller"])[1]):
            assert time.monotonic() < deadline and all(p.poll() is None for p in procs.values()), \
                {name: output(p) for name, p in procs.items()}
            time.sleep(0.1)  # polling log files: the wait ends on the event, the deadline only bounds it
    finally:
        codes = interrupt(procs)
    assert codes == {"simulator": 0, "controller": 0, "monitor": 0, "optimizer": 130}, \
        {name: output(p) for name, p in procs.items()}


def test_the_launched_replay_plays_the_installed_example(tmp_path):
    [command], _ = built_commands("replay.launch.py", params_dir=str(tmp_path), benchmark="mountain_car",
                                  speed=1000.0, namespace=unique_namespace())
    assert command[1] == str(REPO / "bags" / "example_mountain_car.mcap")
    proc = start(command + ["--wait-for-subscribers", "0"], str(tmp_path))
    assert proc.wait(timeout=TIMEOUT) == 0, output(proc)
    assert "replaying" in output(proc)[1]
