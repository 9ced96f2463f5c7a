"""CDR bytes of the lockstep loop's per-step messages, without rclpy's message objects.

rclpy converts every message between a Python object and a C struct in
Python-level code: about 13 us to build and publish a ``JointState`` and
another 13 us to deserialize one, most of the Python work of a lockstep step
(``benchmarks/ros_loop.py``). The simulator and the controller therefore
publish the per-step topics as serialized bytes (``publisher.publish(bytes)``)
and read them with ``create_subscription(..., raw=True)``, using the functions
here. What goes over the wire is unchanged: any other subscriber (``ros2
topic echo``, the monitor, Foxglove) receives ordinary messages.

Encoding: classic CDR (XCDR1) as Fast DDS sends ROS 2 messages, a 4-byte
encapsulation header (``00 01 00 00``: little endian), then the fields in
order, each aligned to its size counted from the end of that header; strings
are a uint32 length (with the NUL), the bytes and a NUL; sequences a uint32
count then the elements. Readers accept both byte orders and raise
:class:`ValueError` naming the problem for anything else (foreign or
truncated data). Tests check every function against rclpy's own
serialization.
"""

import struct

ENCAPSULATION_LE = b"\x00\x01\x00\x00"
_HEADER = 4  # encapsulation bytes before the payload; alignment counts from here

_FLOAT64 = struct.Struct("<d")
_U32 = {"<": struct.Struct("<I"), ">": struct.Struct(">I")}
_TIME = struct.Struct("<iI")


def float64(value):
    """``std_msgs/msg/Float64`` with ``data = value``."""
    return ENCAPSULATION_LE + _FLOAT64.pack(value)


def clock(nanoseconds):
    """``rosgraph_msgs/msg/Clock`` at ``nanoseconds`` (a non-negative int) of simulated time."""
    return ENCAPSULATION_LE + _TIME.pack(nanoseconds // 1_000_000_000, nanoseconds % 1_000_000_000)


def _byte_order(data, what):
    if len(data) < _HEADER or data[0] != 0 or data[1] not in (0, 1):
        raise ValueError(f"{what}: not a classic CDR message (encapsulation {bytes(data[:_HEADER]).hex()})")
    return "<" if data[1] == 1 else ">"


def read_float64(data):
    """The ``data`` field of a serialized ``std_msgs/msg/Float64``."""
    order = _byte_order(data, "Float64")
    if len(data) < _HEADER + 8:
        raise ValueError(f"Float64: {len(data)} bytes, truncated")
    return struct.unpack_from(order + "d", data, _HEADER)[0]


def _string(text):
    """A CDR string without trailing padding (uint32 length including the NUL, bytes, NUL)."""
    raw = text.encode()
    return struct.pack("<I", len(raw) + 1) + raw + b"\0"


def _pad(offset, size):
    return -offset % size


def _arrays(start, counts):
    """A Struct of float64 sequences after a 4-aligned ``start`` offset (mod 8): each is a uint32 count,
    4 padding bytes where the doubles would otherwise start 4 bytes off an 8-byte boundary, the doubles."""
    fmt, offset = "<", start
    for n in counts:
        fmt += "I"
        offset += 4
        if n and offset % 8:
            fmt += "4x"
            offset += 4
        fmt += f"{n}d"
        offset += 8 * n
    return struct.Struct(fmt)


class JointStateEncoder:
    """``sensor_msgs/msg/JointState`` bytes for a fixed list of joint names.

    The names are encoded once; :meth:`encode` adds the header and the
    position, velocity and effort arrays (any lengths; the simulator sends
    positions and velocities, the controller one effort).
    """

    def __init__(self, names):
        self.names = list(names)
        block = struct.pack("<I", len(self.names))
        for name in self.names:
            block += b"\0" * _pad(len(block), 4) + _string(name)
        self._names = block + b"\0" * _pad(len(block), 4)  # starts and ends 4-aligned
        self._structs = {}  # (head length mod 8, array lengths) -> Struct

    def encode(self, stamp_ns, frame_id, positions=(), velocities=(), efforts=()):
        """Bytes of ``header.stamp = stamp_ns`` (ns, non-negative), ``header.frame_id``, and the three arrays."""
        head = _TIME.pack(stamp_ns // 1_000_000_000, stamp_ns % 1_000_000_000) + _string(frame_id)
        head += b"\0" * _pad(len(head), 4) + self._names
        shape = (len(head) % 8, len(positions), len(velocities), len(efforts))
        arrays = self._structs.get(shape)
        if arrays is None:
            arrays = self._structs[shape] = _arrays(shape[0], shape[1:])
        return ENCAPSULATION_LE + head + arrays.pack(shape[1], *positions, shape[2], *velocities, shape[3],
                                                     *efforts)


def read_joint_state(data):
    """``(stamp_ns, frame_id, names, positions, velocities, efforts)`` of a serialized
    ``sensor_msgs/msg/JointState``: names a tuple of strings, the arrays tuples of floats. ``ValueError``
    names what is wrong with bytes that are not such a message.
    """
    order = _byte_order(data, "JointState")
    view = bytes(data[_HEADER:])
    size = len(view)
    u32 = _U32[order]
    try:
        sec, nanosec = struct.unpack_from(order + "iI", view, 0)
        offset = 8  # after the stamp: int32 sec, uint32 nanosec
        strings = []
        count = 1   # the frame_id, then the names once their count is read
        while count:
            offset += -offset % 4
            length = u32.unpack_from(view, offset)[0]
            offset += 4
            if length == 0 or offset + length > size:
                raise ValueError(f"JointState: string of {length} bytes at offset {offset} does not fit")
            strings.append(view[offset:offset + length - 1].decode())
            offset += length
            count -= 1
            if len(strings) == 1:
                offset += -offset % 4
                count = u32.unpack_from(view, offset)[0]
                offset += 4
        arrays = []
        for _ in range(3):  # position, velocity, effort
            offset += -offset % 4
            n = u32.unpack_from(view, offset)[0]
            offset += 4
            if 8 * n > size - offset:
                raise ValueError(f"JointState: {n} doubles at offset {offset} do not fit in {len(data)} bytes")
            if n:
                offset += -offset % 8
            arrays.append(struct.unpack_from(f"{order}{n}d", view, offset))
            offset += 8 * n
    except struct.error as exc:
        raise ValueError(f"JointState: {len(data)} bytes, truncated ({exc})") from None
    except UnicodeDecodeError as exc:
        raise ValueError(f"JointState: frame_id is not UTF-8 ({exc})") from None
    return (sec * 1_000_000_000 + nanosec, strings[0], tuple(strings[1:]), *arrays)


def read_frame_id(data):
    """Just the ``header.frame_id`` of serialized bytes of a message that starts with a ``std_msgs/Header``
    (cheaper than :func:`read_joint_state` for a listener that only needs the tag)."""
    order = _byte_order(data, "Header")
    if len(data) < _HEADER + 12:
        raise ValueError(f"Header: {len(data)} bytes, truncated")
    length = struct.unpack_from(order + "I", data, _HEADER + 8)[0]
    if length == 0 or _HEADER + 12 + length > len(data):
        raise ValueError(f"Header: frame_id of {length} bytes does not fit in {len(data)} bytes")
    try:
        return bytes(data[_HEADER + 12:_HEADER + 11 + length]).decode()
    except UnicodeDecodeError as exc:
        raise ValueError(f"Header: frame_id is not UTF-8 ({exc})") from None
