"""What a ROS 2 user expects of the executables: a `ros2 param dump` file starts the node again, `--help` lists the
parameters, a stray argument is refused, and a watcher gets every iteration, from the start even when late."""

import re
import subprocess
import sys
import time

import pytest
import yaml
from rcl_interfaces.srv import GetParameters, ListParameters
from rclpy.parameter import parameter_value_to_python

from mcsps_ros import config
from ros_helpers import Probe, call_service, output, start_node, stop, unique_namespace

pytestmark = pytest.mark.ros  # starts ROS node processes or servers

TIMEOUT = 60.0


def call(ros_env, client, request):
    return call_service(ros_env, client, request)


def dump(ros_env, probe, node_name):
    """What `ros2 param dump NODE` writes: every parameter of the node, dotted names nested, under its name."""
    lister = probe.node.create_client(ListParameters, f"{node_name}/list_parameters")
    getter = probe.node.create_client(GetParameters, f"{node_name}/get_parameters")
    assert probe.wait(lambda: lister.service_is_ready() and getter.service_is_ready(), TIMEOUT)
    names = sorted(call(ros_env, lister, ListParameters.Request()).result.names)
    values = call(ros_env, getter, GetParameters.Request(names=names)).values
    params = {}
    for name, value in zip(names, values):
        *path, leaf = name.split(".")
        here = params
        for part in path:
            here = here.setdefault(part, {})
        here[leaf] = parameter_value_to_python(value)
    return {node_name: {"ros__parameters": params}}


@pytest.mark.parametrize("kind, args", [("simulator", ["-p", "mode:=lockstep", "-p", "benchmark:=acrobot"]),
                                        ("controller", ["-p", "benchmark:=mountain_car"])])
def test_a_param_dump_starts_the_node_again_with_the_same_values(ros, tmp_path, kind, args):
    ns = unique_namespace()
    probe = Probe(ros, ns, {})
    first = start_node(kind, ns, *args, log_dir=str(tmp_path))
    try:
        dumped = dump(ros, probe, f"{ns}/{kind}")
    finally:
        assert stop(first) == [0]
    params = dumped[f"{ns}/{kind}"]["ros__parameters"]
    # rclpy's own parameters are in the dump: the node must take them back. On a full ROS install the dump
    # also holds rclpy's qos_overrides of /parameter_events (these wheels declare none): add one as it writes it.
    assert "start_type_description_service" in params and "use_sim_time" in params, params
    params.setdefault("qos_overrides", {"/parameter_events": {"publisher": {"depth": 1000, "durability": "volatile",
                                                                            "history": "keep_last",
                                                                            "reliability": "reliable"}}})
    path = tmp_path / "dump.yaml"
    path.write_text(yaml.safe_dump(dumped))
    again = start_node(kind, ns, "--params-file", str(path), "-p", "start_type_description_service:=false",
                       log_dir=str(tmp_path))
    try:
        redumped = dump(ros, probe, f"{ns}/{kind}")
    finally:
        code = stop(again)
        probe.close()
    assert code == [0], output(again)
    ours = set(params) - {"start_type_description_service", "qos_overrides"}
    got = redumped[f"{ns}/{kind}"]["ros__parameters"]
    assert {k: got[k] for k in ours} == {k: params[k] for k in ours}
    assert got["start_type_description_service"] is False


@pytest.mark.parametrize("kind", ["optimizer", "simulator", "controller"])
def test_help_lists_every_parameter_of_the_schema(kind):
    res = subprocess.run([sys.executable, "-m", f"mcsps_ros.nodes.{kind}", "--help"], capture_output=True, text=True,
                         timeout=TIMEOUT)
    assert res.returncode == 0, res.stderr
    assert res.stdout.startswith(f"usage: {kind} [--help] [--ros-args")
    for name, spec in config.known(kind).items():
        assert re.search(rf"^  {re.escape(name)} \(", res.stdout, re.M), name
        assert spec.doc.split(";")[0] in res.stdout, name
    assert "start_type_description_service" in res.stdout


@pytest.mark.parametrize("argv, says", [
    (["optimizer", "--bogus-flag"], "optimizer: unexpected argument(s) --bogus-flag"),
    (["optimizer", "-p", "iterations:=2"], "ROS arguments go after --ros-args: optimizer --ros-args -p iterations:=2"),
    (["simulator", "lockstep"], "simulator: unexpected argument(s) lockstep"),
    (["monitor", "--ros-args", "-p", "iterations:=2"], "unknown parameter 'iterations' for the monitor node"),
    (["controller", "--ros-args", "-p", "qos_overrides./x.publisher.depth:=7", "-p", "policy:=1"],
     "unknown parameter 'policy' for the controller node"),
])
def test_stray_arguments_stop_the_node_saying_what_they_meant(argv, says):
    res = subprocess.run([sys.executable, "-m", f"mcsps_ros.nodes.{argv[0]}", *argv[1:]], capture_output=True,
                         text=True, timeout=TIMEOUT)
    assert res.returncode == 2 and says in res.stderr, res.stderr


def monitor_lines(proc):
    return [int(line.split()[0]) for line in output(proc)[0].splitlines() if line.strip()[:1].isdigit()]


def test_watchers_get_every_iteration_from_the_first_even_when_started_late(tmp_path):
    ns = unique_namespace()
    logs = str(tmp_path)
    early = start_node("monitor", ns, log_dir=logs)
    opt = start_node("optimizer", ns, "-p", "iterations:=100000", "-p", "trajectories:=3", "-p", "bag_path:=none",
                     log_dir=logs)
    late = None
    try:
        deadline = time.monotonic() + TIMEOUT
        while "iteration    30" not in output(opt)[1]:
            assert opt.poll() is None and time.monotonic() < deadline, output(opt)
            time.sleep(0.1)  # polling a log file: the wait ends on the event, the deadline only bounds it
        late = subprocess.Popen([sys.executable, "-m", "mcsps_ros.nodes.monitor", "--count", "31", "--ros-args", "-r",
                                 f"__ns:={ns}"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                start_new_session=True)
        out, err = late.communicate(timeout=TIMEOUT)
    finally:
        stop(opt)
        stop(early)
        if late is not None and late.poll() is None:
            late.kill()
    assert late.returncode == 0, err
    got = [int(line.split()[0]) for line in out.splitlines() if line.strip()[:1].isdigit()]
    assert got == list(range(31)), out  # the history from iteration 0, in order
    seen = monitor_lines(early)
    assert seen == list(range(len(seen))) and len(seen) > 31, seen  # every iteration, none lost
    assert opt.returncode == 130, output(opt)  # stopped by stop()'s SIGINT mid-run
