"""Params files and values (mcsps_ros.config, no ROS): what is accepted, and what the refusals say."""

import os
import re
import uuid

import pytest

from mcsps_ros import config

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CONFIG = os.path.join(ROOT, "config")
MSG_DOCS = os.path.join(ROOT, "msg_docs")


def write(tmp_path, text, name="p.yaml"):
    path = tmp_path / name
    path.write_text(text)
    return str(path)


# The paper's protocol, written out from its text (sections 3.1-3.3): (iterations, M, re-test trajectories).
# Pendulum: 200 iterations, one trajectory per fitness, the best re-tested on 500; mountain car: 50 epochs,
# 30 trajectories, 1000; acrobot: 4000 iterations of a deterministic problem (one trajectory each).
PAPER_PROTOCOL = {"pendulum": (200, 1, 500), "mountain_car": (50, 30, 1000), "acrobot": (4000, 1, 1)}
# The paper's swarm (section 2): 5 x 5 particles, von Neumann topology.
PAPER_SWARM = {"swarm.size": 25, "swarm.topology": "von_neumann"}
# The simulator's real-time step: the plant's dt (benchmarks.md; 0.05 s for the car, a display default).
REALTIME_DT = {"pendulum": "0.1", "mountain_car": "0.05", "acrobot": "0.01"}


@pytest.mark.parametrize("benchmark", sorted(PAPER_PROTOCOL))
def test_shipped_files_are_valid_and_hold_the_paper_protocol(benchmark):
    path = os.path.join(CONFIG, f"{benchmark}.yaml")
    values = config.check_params_file(path)
    opt = values["optimizer"]
    assert opt["benchmark"] == values["simulator"]["benchmark"] == values["controller"]["benchmark"] == benchmark
    assert (opt["iterations"], opt["trajectories"], opt["retest_trajectories"]) == PAPER_PROTOCOL[benchmark]
    assert {k: opt[k] for k in PAPER_SWARM} == PAPER_SWARM
    assert (opt["swarm.update"], opt["swarm.personal_best"], opt["evaluator"]) == ("asynchronous", "reestimate",
                                                                                    "batch")
    # Every optimizer and simulator parameter is named in the file, each with a comment; one without a default
    # (the node declares it unset) is shown commented out.
    text = open(path).read()
    for node in ("optimizer", "simulator"):
        unset = {name for name, spec in config.known(node).items() if spec.default is None}
        assert set(values[node]) == set(config.known(node)) - unset, node
        for name in unset:
            assert re.search(rf"^\s+# {name}: \S.*#", text, re.M), f"{path}: {name} is not shown"
    for line in text.splitlines():
        if re.match(r"^\s+\w+: \S", line):
            assert "#" in line, f"{path}: value without a comment: {line!r}"
    # The comments quote the paper's numbers too, and the simulator's comment its real-time step.
    iterations, m, retest = PAPER_PROTOCOL[benchmark]
    assert re.search(rf"^\s+iterations: {iterations} .*paper: {iterations}", text, re.M)
    assert re.search(rf"^\s+trajectories: {m} .*paper: {m}\)", text, re.M)
    assert re.search(rf"^\s+retest_trajectories: {retest} .*paper: {retest}\)", text, re.M)
    assert re.search(rf"^\s+mode: realtime .*dt = {REALTIME_DT[benchmark]} s", text, re.M)


@pytest.mark.parametrize("benchmark", [None] + sorted(PAPER_PROTOCOL))
def test_nodes_declare_the_paper_protocol_by_default(ros, benchmark):
    """What an optimizer node declares with no params file (through the function its __init__ calls):
    the paper's protocol for its benchmark, the pendulum's when none is given."""
    from rclpy.node import Node
    from rclpy.parameter import Parameter

    from mcsps_ros.nodes.common import declare_parameters

    overrides = [] if benchmark is None else [Parameter("benchmark", value=benchmark)]
    node = Node("optimizer", namespace=f"/t{uuid.uuid4().hex[:10]}", context=ros.context,
                parameter_overrides=overrides)
    try:
        values = declare_parameters(node, "optimizer")
        declared = {name: node.get_parameter(name).value for name in ("iterations", "trajectories",
                                                                       "retest_trajectories", *PAPER_SWARM)}
    finally:
        node.destroy_node()
    iterations, m, retest = PAPER_PROTOCOL[benchmark or "pendulum"]
    assert {name: values[name] for name in declared} == declared   # what the node goes on to use
    assert declared == {"iterations": iterations, "trajectories": m, "retest_trajectories": retest, **PAPER_SWARM}


def test_malformed_yaml_names_the_file(tmp_path):
    path = write(tmp_path, "/**:\n  ros__parameters:\n    iterations: [1, 2\n")
    with pytest.raises(config.ConfigError, match=re.escape(path) + ": malformed YAML"):
        config.check_params_file(path)


def test_unknown_key_names_file_key_and_value(tmp_path):
    path = write(tmp_path, "/**/optimizer:\n  ros__parameters:\n    iteratons: 12\n")
    with pytest.raises(config.ConfigError) as err:
        config.check_params_file(path)
    text = str(err.value)
    assert path in text and "'iteratons'" in text and "12" in text and "unknown parameter" in text


def test_unknown_key_in_a_shared_block(tmp_path):
    path = write(tmp_path, "/**:\n  ros__parameters:\n    swarm:\n      sise: 5\n")
    with pytest.raises(config.ConfigError, match=r"unknown parameter 'swarm.sise' = 5"):
        config.check_params_file(path)


@pytest.mark.parametrize("key, value, why", [
    ("iterations", "-3", "must be >= 0"),
    ("trajectories", "0", "must be >= 1"),
    ("swarm.topology", "star", "must be one of"),
    ("evaluator", "gpu", "must be one of"),
    ("episode_timeout", "5", "floating-point"),
    ("episode_timeout", "-1.0", "must be >= 0.01"),
    ("seed", "1.5", "must be an integer"),
    ("benchmark", "cartpole", "must be one of"),
])
def test_out_of_range_value_names_file_key_and_value(tmp_path, key, value, why):
    path = write(tmp_path, f"/**/optimizer:\n  ros__parameters:\n    {key}: {value}\n")
    with pytest.raises(config.ConfigError) as err:
        config.check_params_file(path)
    text = str(err.value)
    assert path in text and f"'{key}'" in text and value in text and why in text


def test_simulator_and_controller_values_are_checked(tmp_path):
    path = write(tmp_path, "/**/simulator:\n  ros__parameters:\n    mode: fast\n")
    with pytest.raises(config.ConfigError, match="'mode' = 'fast' must be one of realtime, lockstep"):
        config.check_params_file(path)
    path = write(tmp_path, "/**/controller:\n  ros__parameters:\n    policy_parameters: [1.0, .nan]\n")
    with pytest.raises(config.ConfigError, match="must be finite"):
        config.check_params_file(path)
    # A key of one node in another node's block is unknown there.
    path = write(tmp_path, "/**/controller:\n  ros__parameters:\n    mode: lockstep\n")
    with pytest.raises(config.ConfigError, match="unknown parameter 'mode'"):
        config.check_params_file(path)


def test_bad_structure(tmp_path):
    with pytest.raises(config.ConfigError, match="unknown node '/\\*\\*/optimiser'"):
        config.check_params_file(write(tmp_path, "/**/optimiser:\n  ros__parameters:\n    seed: 1\n"))
    with pytest.raises(config.ConfigError, match="ros__parameters"):
        config.check_params_file(write(tmp_path, "/**:\n  parameters:\n    seed: 1\n"))
    with pytest.raises(config.ConfigError, match="maps node names"):
        config.check_params_file(write(tmp_path, "- 1\n- 2\n"))
    with pytest.raises(config.ConfigError, match="cannot read"):
        config.check_params_file(str(tmp_path / "missing.yaml"))


def test_accepted_file_with_ros_builtins_and_nesting(tmp_path):
    path = write(tmp_path, "/**:\n  ros__parameters:\n    use_sim_time: true\n    benchmark: acrobot\n"
                           "/mcsps/optimizer:\n  ros__parameters:\n    swarm:\n      size: 9\n")
    values = config.check_params_file(path)
    assert values["optimizer"] == {"use_sim_time": True, "benchmark": "acrobot", "swarm.size": 9}
    assert values["simulator"] == {"use_sim_time": True, "benchmark": "acrobot"}


def test_params_files_from_the_command_line():
    argv = ["optimizer", "--params-file", "not_ros.yaml", "--ros-args", "-p", "a:=1", "--params-file", "a.yaml",
            "--", "--ros-args", "--params-file", "b.yaml"]
    assert config.params_files(argv) == ["a.yaml", "b.yaml"]


def test_check_value_for_overrides():
    config.check_value("optimizer", "iterations", 5, "cmd")
    with pytest.raises(config.ConfigError, match="cmd: parameter 'iterations' = -1 must be >= 0"):
        config.check_value("optimizer", "iterations", -1, "cmd")
    with pytest.raises(config.ConfigError, match="unknown parameter 'x'"):
        config.check_value("simulator", "x", 1, "cmd")


def test_every_parameter_is_documented():
    for node in config.NODES:
        with open(os.path.join(MSG_DOCS, f"{node}.md")) as f:
            text = f.read()
        for name in config.known(node):
            assert f"`{name}`" in text, f"msg_docs/{node}.md does not document {name}"


def test_unknown_command_line_overrides():
    argv = ["optimizer", "--ros-args", "-p", "iterations:=5", "--param", "use_sim_time:=true", "-p", "iteratons:=5"]
    assert config.override_names(argv) == ["iterations", "use_sim_time", "iteratons"]
    with pytest.raises(config.ConfigError, match="command line: unknown parameter 'iteratons'"):
        config.check_overrides("optimizer", argv)
    config.check_overrides("optimizer", argv[:-2])
