"""The launch files: what they declare, the commands they build (those docs/launch.md documents), and those
commands run for real.

`launch` and `launch_ros` are not on PyPI, so the files are loaded against the stand-in in
tests/launch_standin/: the names the files use, with the real packages' checks (a nested list in a
substitution list is refused with Jazzy's TypeError, launch arguments are set and checked as launch does) and
command building (launch_ros' argv and params files). docs/launch.md says what was run against the real
packages; its --show-args blocks are what the real `ros2 launch` printed, and the stand-in must print them
byte for byte.
"""

import os
import re
import textwrap
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from ros_helpers import output, unique_namespace

pytestmark = pytest.mark.ros  # starts ROS node processes or servers

sys.path.insert(0, str(Path(__file__).parent / "launch_standin"))
import standin  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
LAUNCH = REPO / "launch"
SHARES = {"mcsps_ros": str(REPO)}   # the source tree has the share folder's layout (config/, bags/, launch/)
FILES = ("train.launch.py", "train_ros.launch.py", "replay.launch.py")
TIMEOUT = 120.0


DOC = REPO / "docs" / "launch.md"


def documented_block(kind, launch_file):
    """The text block docs/launch.md has under ``<!-- KIND: FILE -->``."""
    match = re.search(rf"<!-- {kind}: {re.escape(launch_file)} -->\s*```text\n(.*?)```", DOC.read_text(), re.S)
    assert match, f"docs/launch.md has no {kind} block for {launch_file}"
    return match.group(1)


def documented_commands(launch_file):
    """The command lines docs/launch.md lists under ``<!-- launch: FILE -->``, with ``$SHARE`` expanded."""
    return [line.replace("$SHARE", str(REPO)).split()
            for line in documented_block("launch", launch_file).strip().splitlines()]


def built_commands(launch_file, params_dir=None, **arguments):
    description = standin.load(LAUNCH / launch_file)
    context = standin.Context(description, arguments, SHARES)
    return [standin.command(node, context, params_dir) for node in standin.nodes(description, context)], \
        description


@pytest.mark.parametrize("launch_file", FILES)
def test_launch_files_build_the_commands_the_docs_document(launch_file):
    commands, _ = built_commands(launch_file)
    assert commands == documented_commands(launch_file)


@pytest.mark.parametrize("launch_file", FILES)
def test_show_args_is_what_the_real_ros2_launch_printed(launch_file):
    """docs/launch.md holds the real ``ros2 launch mcsps_ros FILE --show-args`` output: the stand-in's
    descriptions of every default (PathJoin, FindPackageShare, LaunchConfig, choices) match it byte for byte."""
    assert standin.show_args(standin.load(LAUNCH / launch_file)) == documented_block("show-args", launch_file)


# The constructs the launch files had before they were checked against Jazzy: a list nested in a
# PathJoinSubstitution's parts. Jazzy refuses both before any node starts.
OLD_CONSTRUCTS = {
    "params_file": '''PathJoinSubstitution([FindPackageShare("mcsps_ros"), "config", [benchmark, ".yaml"]])''',
    "bag": '''PathJoinSubstitution([FindPackageShare("mcsps_ros"), "bags", ["example_", benchmark, ".mcap"]])''',
}
LAUNCH_FILE_TEMPLATE = textwrap.dedent('''\
    from launch import LaunchDescription
    from launch.actions import DeclareLaunchArgument
    from launch.substitutions import LaunchConfiguration, PathJoinSubstitution
    from launch_ros.actions import Node
    from launch_ros.substitutions import FindPackageShare


    def generate_launch_description():
        benchmark = LaunchConfiguration("benchmark")
        return LaunchDescription([
            DeclareLaunchArgument("benchmark", default_value="pendulum"),
            DeclareLaunchArgument("{name}", default_value={default}),
            Node(package="mcsps_ros", executable="replay", arguments=[LaunchConfiguration("{name}")]),
        ])
    ''')
NESTED_LIST_ERROR = ("Failed to normalize given item of type '<class 'list'>', when only 'str' or "
                     "'launch.Substitution' were expected.")


@pytest.mark.parametrize("name", sorted(OLD_CONSTRUCTS))
def test_the_stand_in_refuses_the_old_nested_lists_as_jazzy_does(tmp_path, name):
    old = tmp_path / f"old_{name}.launch.py"
    old.write_text(LAUNCH_FILE_TEMPLATE.format(name=name, default=OLD_CONSTRUCTS[name]))
    with pytest.raises(TypeError) as refused:
        standin.load(old)
    assert str(refused.value) == NESTED_LIST_ERROR
    # The same file with the flat form the launch files use now loads and resolves.
    flat = {"params_file": '''[PathJoinSubstitution([FindPackageShare("mcsps_ros"), "config", benchmark]), ".yaml"]''',
            "bag": '''[PathJoinSubstitution([FindPackageShare("mcsps_ros"), "bags", "example_"]), benchmark, ".mcap"]'''}
    new = tmp_path / f"new_{name}.launch.py"
    new.write_text(LAUNCH_FILE_TEMPLATE.format(name=name, default=flat[name]))
    description = standin.load(new)
    context = standin.Context(description, {"benchmark": "acrobot"}, {"mcsps_ros": "/share"})
    [node] = standin.nodes(description)
    expected = {"params_file": "/share/config/acrobot.yaml", "bag": "/share/bags/example_acrobot.mcap"}[name]
    assert standin.command(node, context) == ["replay", expected, "--ros-args"]


def test_every_other_substitution_list_is_checked_as_jazzy_checks_it():
    from launch.actions import DeclareLaunchArgument, EmitEvent
    from launch.substitutions import LaunchConfiguration
    from launch_ros.actions import Node

    for build in (lambda: DeclareLaunchArgument("x", default_value=["a", ["b"]]),
                  lambda: Node(executable="replay", arguments=[["a", ["b"]]]),
                  lambda: Node(executable="replay", namespace=["/a", ["b"]]),
                  lambda: Node(executable="replay", parameters=[["a", ["b"]]]),
                  lambda: LaunchConfiguration(["a", ["b"]])):
        with pytest.raises(TypeError, match=re.escape(NESTED_LIST_ERROR)):
            build()
    with pytest.raises(TypeError, match="'Node' expected 'parameters' to be one of"):
        Node(executable="replay", parameters="file.yaml")
    with pytest.raises(RuntimeError, match="EmitEvent\\(\\) expected an event instance"):
        EmitEvent(event="shutdown")


def test_the_benchmark_choices_are_the_packages_benchmarks():
    from launch.actions import DeclareLaunchArgument

    from mcsps_ros.core.problems import PROBLEMS

    for launch_file in FILES:
        [benchmark] = [e for e in standin.load(LAUNCH / launch_file).entities
                       if isinstance(e, DeclareLaunchArgument) and e.name == "benchmark"]
        assert sorted(benchmark.choices) == sorted(PROBLEMS), launch_file


def test_launch_arguments_reach_every_node():
    commands, description = built_commands("train_ros.launch.py", benchmark="acrobot", namespace="/lab", cpu=1)
    assert [c[0] for c in commands] == ["simulator", "controller", "optimizer"]
    for c in commands:
        assert c[c.index("-r") + 1] == "__ns:=/lab"
        assert c[c.index("--params-file") + 1] == str(REPO / "config" / "acrobot.yaml")
        assert "benchmark:=acrobot" in c and "cpu:=1" in c
    # The launch ends with the optimizer.
    from launch.actions import EmitEvent, RegisterEventHandler
    from launch.events import Shutdown

    [handler] = [e.event_handler for e in description.entities if isinstance(e, RegisterEventHandler)]
    assert [s.text for s in handler.target_action.executable] == ["optimizer"]
    [emit] = handler.on_exit
    assert isinstance(emit, EmitEvent) and isinstance(emit.event, Shutdown)


def test_launch_arguments_are_checked_as_ros2_launch_checks_them():
    # A benchmark outside the choices: the real launch's error, before any node starts.
    with pytest.raises(RuntimeError) as refused:
        built_commands("train.launch.py", benchmark="pendlum")
    assert str(refused.value) == ('Argument "benchmark" provided value "pendlum" is not valid. Valid options are: '
                                  "['pendulum', 'mountain_car', 'acrobot']")
    # An undeclared argument is accepted and changes nothing, as in the real launch (docs/launch.md warns).
    assert built_commands("train.launch.py", bench="acrobot")[0] == built_commands("train.launch.py")[0]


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
    ros_args = command.index("--ros-args")   # nobody listens here: no wait
    proc = start(command[:ros_args] + ["--wait-for-subscribers", "0"] + command[ros_args:], str(tmp_path))
    assert proc.wait(timeout=TIMEOUT) == 0, output(proc)
    assert "replaying" in output(proc)[1]
