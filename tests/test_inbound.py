"""The one layer where wire messages enter the nodes: each decoder accepts what it should and names what it refuses."""

import json
import math

import pytest
from rclpy.serialization import serialize_message
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, String, UInt64MultiArray

from mcsps_ros import topics
from mcsps_ros.core.plants import PLANTS
from mcsps_ros.nodes import cdr, inbound


def joint_state(frame_id="", positions=(), velocities=(), efforts=(), names=()):
    msg = JointState(name=list(names), position=list(positions), velocity=list(velocities), effort=list(efforts))
    msg.header.frame_id = frame_id
    return serialize_message(msg)


@pytest.mark.parametrize("frame_id, want", [
    ("mcsps:0:0:0", (0, 0, 0, False)),
    ("mcsps:9223372036854775807:5:2999:final", (2 ** 63 - 1, 5, 2999, True)),
    ("", None), ("base_link", None), ("mcsps", None), ("MCSPS:1:2:3", None),
])
def test_state_tags_parse_or_are_foreign(frame_id, want):
    assert topics.parse_state_tag(frame_id) == want


@pytest.mark.parametrize("frame_id", [
    "mcsps:99999999999999999999:0:0",          # an OverflowError once
    "mcsps:9223372036854775808:0:0",           # 2**63
    "mcsps:1:2", "mcsps:1:2:3:4", "mcsps:1:2:3:done", "mcsps:-1:2:3", "mcsps:+1:2:3", "mcsps:1:2: 3",
    "mcsps:١:2:3",                             # Arabic-Indic digit: int() would take it
    "mcsps:" + "9" * 5000 + ":0:0",            # int() refuses more than 4300 digits
    "mcsps:::",
])
def test_malformed_tags_are_refused_with_a_reason(frame_id):
    with pytest.raises(ValueError, match="state tag"):
        topics.parse_state_tag(frame_id)


def test_a_state_of_the_benchmark_is_accepted():
    s = inbound.state(joint_state("mcsps:3:4:5", [0.25], [-1.5]), "pendulum")
    assert (s.tag, s.values, s.frame_id) == ((3, 4, 5, False), [0.25, -1.5], "mcsps:3:4:5")
    s = inbound.state(joint_state("", [1.0, 2.0], [3.0, 4.0]), "acrobot")
    assert s.tag is None and s.values == [1.0, 2.0, 3.0, 4.0]


@pytest.mark.parametrize("data, benchmark, reason", [
    (joint_state(), "pendulum", "1 position"),                          # `{}` from ros2 topic pub
    (joint_state("", [], [0.0]), "pendulum", "got 0 and 1"),
    (joint_state("", [0.0], []), "pendulum", "got 1 and 0"),
    (joint_state("", [0.0], [0.0]), "acrobot", "2 position"),
    (joint_state("", [math.nan], [0.0]), "pendulum", "non-finite"),
    (joint_state("", [0.0], [math.inf]), "mountain_car", "non-finite"),
    (joint_state("mcsps:99999999999999999999:0:0", [0.0], [0.0]), "pendulum", "below 2\\*\\*63"),
    (b"\x00\x01\x00\x00\x01", "pendulum", "truncated"),
])
def test_states_that_are_not_states_of_the_benchmark_are_refused(data, benchmark, reason):
    with pytest.raises(inbound.Rejected, match=reason):
        inbound.state(data, benchmark)


def test_joint_names_given_must_be_the_benchmarks():
    assert inbound.state(joint_state("", [0.0], [0.0], names=["pole"]), "pendulum").values == [0.0, 0.0]
    with pytest.raises(inbound.Rejected, match=r"joints \['car'\] is not for this node's benchmark \(joints \['pole'\]"):
        inbound.state(joint_state("", [0.0], [0.0], names=["car"]), "pendulum")
    assert inbound.command(joint_state(efforts=[0.5], names=["elbow"]), PLANTS["acrobot"]).value == 0.5
    with pytest.raises(inbound.Rejected, match=r"a command of joints \['pole'\]"):
        inbound.command(joint_state(efforts=[1.0], names=["pole"]), PLANTS["mountain_car"])


def test_commands_carry_the_tag_of_the_state_they_answer():
    data = cdr.JointStateEncoder(["pole"]).encode(5, "mcsps:1:2:3", efforts=(-1.0,))
    assert inbound.command(data, PLANTS["pendulum"]) == inbound.Command(5, (1, 2, 3), -1.0)
    # By hand, as `ros2 topic pub ... "{effort: [1.0]}"` sends it: untagged.
    assert inbound.command(joint_state(efforts=[1.0]), PLANTS["mountain_car"]).tag is None
    assert inbound.command(joint_state(efforts=[-2.0]), PLANTS["acrobot"]).value == -2.0


@pytest.mark.parametrize("efforts, plant, reason", [
    ([], "pendulum", "exactly one effort"),
    ([1.0, 0.0], "pendulum", "exactly one effort"),
    ([0.5], "pendulum", "not an action"),
    ([50.0], "mountain_car", "not an action"),
    ([math.nan], "pendulum", "not finite"),
    ([2.0001], "acrobot", "outside"),
    ([-math.inf], "acrobot", "not finite"),
])
def test_commands_outside_the_action_set_are_refused(efforts, plant, reason):
    with pytest.raises(inbound.Rejected, match=reason):
        inbound.command(joint_state(efforts=efforts), PLANTS[plant])


def test_a_command_for_a_final_state_is_refused():
    with pytest.raises(inbound.Rejected, match="final state"):
        inbound.command(joint_state("mcsps:1:2:3:final", efforts=[0.0]), PLANTS["pendulum"])


def test_resets():
    assert inbound.reset([5, 7]) == (5, 7, None)
    assert inbound.reset([5, 7, 2 ** 64 - 1]) == (5, 7, 2 ** 64 - 1)
    for data, reason in (([], "got 0"), ([1], "got 1"), ([1, 2, 3, 4], "got 4"), ([2 ** 63, 0], "below 2"),
                         ([0, 2 ** 64 - 1], "below 2")):
        with pytest.raises(inbound.Rejected, match=reason):
            inbound.reset(data)


END = {"event": "end", "benchmark": "pendulum", "mode": "lockstep", "key": 1, "episode": 2, "steps": 30, "return": -1.0,
       "terminated": True, "request": 4}


def test_episode_events_are_checked_field_by_field():
    assert inbound.episode_event(json.dumps(END), 3000) == END
    start = {"event": "start", "benchmark": "acrobot", "mode": "realtime", "key": 0, "episode": 0, "state": [1, 2, 3, 4]}
    assert inbound.episode_event(json.dumps(start), 2000) == start
    bad = [("not json", "not JSON"), ("[1, 2]", "JSON object"), ("{}", "'event'"), ("null", "JSON object"),
           ("[" * 100000, "too long"), ('"' + "x" * 70000 + '"', "too long")]
    for field, value, reason in (("event", "middle", "'event'"), ("benchmark", 3, "'benchmark'"), ("mode", None, "'mode'"),
                                 ("key", -1, "'key'"), ("key", 2 ** 63, "'key'"), ("episode", "2", "'episode'"),
                                 ("steps", 0, "'steps'"), ("steps", 3001, "'steps'"), ("steps", True, "'steps'"),
                                 ("return", float("nan"), "'return'"), ("return", "x", "'return'"),
                                 ("terminated", 1, "'terminated'"), ("request", -3, "'request'")):
        bad.append((json.dumps({**END, field: value}), reason))
    bad.append(('{"event": "end", "benchmark": "pendulum", "mode": "lockstep", "key": 1, "episode": 2}', "'steps'"))
    for text, reason in bad:
        with pytest.raises(inbound.Rejected, match=reason):
            inbound.episode_event(text, 3000)
    with pytest.raises(inbound.Rejected, match="not JSON"):
        inbound.episode_event("[" * 5000 + "]" * 5000, 3000)  # nesting deep enough for RecursionError


def test_bytes_of_another_type_are_a_rejection_not_an_exception():
    assert inbound.message(serialize_message(String(data="x")), String).data == "x"
    with pytest.raises(inbound.Rejected, match="not a UInt64MultiArray"):
        inbound.message(b"\x00\x01\x00\x00\xff\xff\xff\x7f", UInt64MultiArray)
    assert inbound.float64(serialize_message(Float64(data=2.5)), "reward") == 2.5
    with pytest.raises(inbound.Rejected, match="reward nan is not finite"):
        inbound.float64(cdr.float64(math.nan), "reward")


class Logger:
    def __init__(self):
        self.lines = []

    def warning(self, text):
        self.lines.append(text)


def test_drops_are_counted_and_logged_at_most_once_per_period():
    logger = Logger()
    drops = inbound.DropLog(logger, period=3600.0)
    callback = inbound.guarded(drops, "state", lambda m: inbound.state(m, "pendulum"))
    for _ in range(1000):
        callback(joint_state())
    assert drops.dropped == {"state": 1000}
    assert len(logger.lines) == 1 and logger.lines[0].startswith("dropped 1 message(s) on state: a pendulum state")
    now_logs = inbound.DropLog(logger, period=0.0)
    inbound.guarded(now_logs, "reset", lambda m: 1 / 0)(None)  # a bug is a logged drop too, never a raise
    assert "ZeroDivisionError" in logger.lines[-1]


def test_a_costly_reason_is_worked_out_only_when_it_is_logged():
    logger = Logger()
    drops = inbound.DropLog(logger, period=3600.0)
    asked = []

    def reason():
        asked.append(1)
        return "who published it"

    for _ in range(50):
        drops("episode", reason)
    assert drops.dropped == {"episode": 50} and asked == [1]
    assert logger.lines == ["dropped 1 message(s) on episode: who published it"]


def test_an_episode_return_is_the_simulators_running_sum_bit_for_bit():
    # Summed left to right in float64 from 0.0: neither math.fsum (exact) nor any reordering.
    rewards = [1e16, 1.0, -1e16, 0.1, 0.2]
    running = 0.0
    for r in rewards:
        running += r
    assert inbound.episode_return(rewards) == running == 0.30000000000000004
    assert math.fsum(rewards) != running
    assert inbound.episode_return([]) == 0.0
