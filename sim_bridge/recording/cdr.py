"""What is read of a CDR-serialised ROS message without deserialising it."""
from __future__ import annotations

import struct
from typing import NamedTuple


def leading_time_ns(data: bytes) -> int | None:
    """The builtin_interfaces/Time a message starts with (its std_msgs/Header's stamp, or /clock's time) in ns:
    after the 4-byte encapsulation header (its second byte odd for little-endian), sec (int32) and nanosec
    (uint32).  None when ``data`` is too short to hold them."""
    if len(data) < 12:
        return None
    sec, nsec = struct.unpack_from("<iI" if data[1] & 1 else ">iI", data, 4)
    return sec * 1_000_000_000 + nsec


class OdometryView(NamedTuple):
    """What the simulator reads of a nav_msgs/Odometry: its stamp, child frame, planar pose and body-frame velocity."""

    stamp_ns: int
    child_frame_id: str
    x: float  # pose.pose.position
    y: float
    qz: float  # pose.pose.orientation (z, w)
    qw: float
    vx: float  # twist.twist.linear
    vy: float


def odometry_view(data: bytes) -> OdometryView:
    """An Odometry's :class:`OdometryView` off its CDR bytes (rclpy takes 0.1-0.2 ms to deserialise one, most of it
    for the two 36-element covariances, which the simulator does not read).  Layout (offsets from the end of the
    encapsulation header, each field aligned to its size): header (stamp, frame_id), child_frame_id, pose (position
    3 doubles, orientation 4, covariance 36), twist (linear 3, angular 3, covariance 36)."""
    e = "<" if len(data) > 1 and data[1] & 1 else ">"
    try:
        sec, nsec, n1 = struct.unpack_from(e + "iII", data, 4)
        o = (12 + n1 + 3) & ~3  # child_frame_id's length
        (n2,) = struct.unpack_from(e + "I", data, 4 + o)
        child = str(data[8 + o:8 + o + n2 - 1], "utf-8")
        p = (o + 4 + n2 + 7) & ~7  # pose.pose.position
        x, y, _, _, _, qz, qw = struct.unpack_from(e + "7d", data, 4 + p)
        vx, vy = struct.unpack_from(e + "2d", data, 4 + p + 8 * (7 + 36))
    except (struct.error, UnicodeDecodeError) as exc:
        raise ValueError(f"not a CDR nav_msgs/msg/Odometry ({len(data)} bytes): {exc}") from None
    return OdometryView(sec * 1_000_000_000 + nsec, child, x, y, qz, qw, vx, vy)


class AccelView(NamedTuple):
    """What the simulator reads of a geometry_msgs/AccelStamped: its stamp and planar linear acceleration."""

    stamp_ns: int
    ax: float  # accel.linear
    ay: float


def accel_view(data: bytes) -> AccelView:
    """An AccelStamped's :class:`AccelView` off its CDR bytes: header (stamp, frame_id), then accel.linear (3
    doubles, aligned to 8) and accel.angular."""
    e = "<" if len(data) > 1 and data[1] & 1 else ">"
    try:
        sec, nsec, n1 = struct.unpack_from(e + "iII", data, 4)
        ax, ay = struct.unpack_from(e + "2d", data, 4 + ((12 + n1 + 7) & ~7))
    except struct.error as exc:
        raise ValueError(f"not a CDR geometry_msgs/msg/AccelStamped ({len(data)} bytes): {exc}") from None
    return AccelView(sec * 1_000_000_000 + nsec, ax, ay)


def holds_any(data: bytes, words: tuple[bytes, ...]) -> bool:
    """Whether any of ``words`` occurs in the serialised message: a CDR string is its UTF-8 bytes, so a message
    holding one of them as a field's value passes (then deserialise it to be sure), and one that fails holds none."""
    return any(w in data for w in words)
