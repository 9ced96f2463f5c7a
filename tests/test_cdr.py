"""The hand-written CDR of the per-step messages against rclpy's own serialization."""

import struct

import pytest
from builtin_interfaces.msg import Time
from rclpy.serialization import deserialize_message, serialize_message
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64

from mcsps_ros.nodes import cdr

# Tag lengths 0..8 walk the position count through both 8-byte alignments.
FRAME_IDS = ["x" * n for n in range(9)] + ["mcsps:6425878328524:1001:2999:final", "pôle"]
JOINT_SETS = [("pole",), ("car",), ("shoulder", "elbow")]


def joint_state(frame_id, names, positions, velocities, stamp_ns=1_500_000_007, efforts=()):
    msg = JointState()
    msg.header.stamp = Time(sec=stamp_ns // 10 ** 9, nanosec=stamp_ns % 10 ** 9)
    msg.header.frame_id = frame_id
    msg.name, msg.position, msg.velocity, msg.effort = list(names), list(positions), list(velocities), list(efforts)
    return msg


def values(names, scale):
    return [scale * (i + 1.25) for i in range(len(names))]


@pytest.mark.parametrize("names", JOINT_SETS)
@pytest.mark.parametrize("frame_id", FRAME_IDS)
def test_joint_state_bytes_deserialize_to_the_message(names, frame_id):
    positions, velocities = values(names, 0.1), values(names, -3.0)
    data = cdr.JointStateEncoder(names).encode(7_000_000_123, frame_id, positions, velocities)
    assert deserialize_message(data, JointState) == joint_state(frame_id, names, positions, velocities, 7_000_000_123)


@pytest.mark.parametrize("names", JOINT_SETS + [("a", "bb", "ccc")])
@pytest.mark.parametrize("frame_id", FRAME_IDS)
def test_read_joint_state_reads_rclpy_bytes(names, frame_id):
    positions, velocities = values(names, 2.0), values(names, -0.5)
    # Efforts and odd name lengths too: the reader must skip what the simulator never sends.
    data = serialize_message(joint_state(frame_id, names, positions, velocities, efforts=values(names, 9.0)))
    efforts = tuple(values(names, 9.0))
    assert cdr.read_joint_state(data) == (1_500_000_007, frame_id, tuple(positions), tuple(velocities), efforts)
    assert cdr.read_frame_id(data) == frame_id


@pytest.mark.parametrize("frame_id", FRAME_IDS)
@pytest.mark.parametrize("lengths", [(0, 0, 1), (1, 1, 0), (2, 2, 1), (0, 3, 0), (3, 0, 2), (1, 0, 1)])
def test_any_array_lengths_encode_as_rclpy_reads_them(frame_id, lengths):
    # The simulator sends positions and velocities, the controller a single effort (its command).
    names = ("elbow",)
    arrays = [[(k + 1) * 0.5 + i for i in range(n)] for k, n in enumerate(lengths)]
    data = cdr.JointStateEncoder(names).encode(42, frame_id, *arrays)
    assert deserialize_message(data, JointState) == joint_state(frame_id, names, arrays[0], arrays[1], 42, arrays[2])
    assert cdr.read_joint_state(data) == (42, frame_id, *map(tuple, arrays))


def test_float64_and_clock_round_trip():
    for value in (0.0, -1.0, 2.5e-300, float("inf")):
        assert deserialize_message(cdr.float64(value), Float64).data == value
        assert cdr.read_float64(serialize_message(Float64(data=value))) == value
    assert deserialize_message(cdr.clock(12_345_678_901), Clock).clock == Time(sec=12, nanosec=345_678_901)
    assert deserialize_message(cdr.clock(0), Clock).clock == Time(sec=0, nanosec=0)


def test_big_endian_messages_are_read():
    assert cdr.read_float64(b"\x00\x00\x00\x00" + struct.pack(">d", -0.75)) == -0.75
    # stamp, frame_id "f" (+2 padding), names ["j"] (+2), then the position count at offset 28: its double
    # follows at 32 with no padding, the velocity count at 40 needs 4 bytes before its double at 48.
    payload = (struct.pack(">iII", 1, 2, 2) + b"f\0" + b"\0\0" + struct.pack(">II", 1, 2) + b"j\0" + b"\0\0"
               + struct.pack(">Id", 1, 0.5) + struct.pack(">I", 1) + b"\0" * 4 + struct.pack(">d", -0.5)
               + struct.pack(">I", 0))
    assert cdr.read_joint_state(b"\x00\x00\x00\x00" + payload) == (1_000_000_002, "f", (0.5,), (-0.5,), ())


def test_every_truncation_and_foreign_encoding_is_a_value_error():
    data = cdr.JointStateEncoder(("shoulder", "elbow")).encode(0, "mcsps:1:2:3", [1.0, 2.0], [3.0, 4.0])
    for n in range(len(data)):
        with pytest.raises(ValueError, match="JointState"):
            cdr.read_joint_state(data[:n])
    with pytest.raises(ValueError, match="encapsulation 00070000"):
        cdr.read_joint_state(b"\x00\x07\x00\x00" + data[4:])  # XCDR2
    # The position count sits at payload offset 56 (after stamp, tag and names), byte 60 of the message.
    assert struct.unpack_from("<I", data, 60)[0] == 2
    with pytest.raises(ValueError, match="do not fit"):
        cdr.read_joint_state(data[:60] + struct.pack("<I", 2 ** 31) + data[64:])
    for n in range(12):
        with pytest.raises(ValueError, match="Float64"):
            cdr.read_float64(cdr.float64(1.0)[:n])
    for n in range(16):
        with pytest.raises(ValueError, match="Header"):
            cdr.read_frame_id(data[:n])
