"""What is read of a CDR-serialised ROS message without deserialising it."""
from __future__ import annotations

import struct


def leading_time_ns(data: bytes) -> int | None:
    """The builtin_interfaces/Time a message starts with (its std_msgs/Header's stamp, or /clock's time) in ns:
    after the 4-byte encapsulation header (its second byte odd for little-endian), sec (int32) and nanosec
    (uint32).  None when ``data`` is too short to hold them."""
    if len(data) < 12:
        return None
    sec, nsec = struct.unpack_from("<iI" if data[1] & 1 else ">iI", data, 4)
    return sec * 1_000_000_000 + nsec
