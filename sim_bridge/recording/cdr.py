"""What is read of a CDR-serialised ROS message without deserialising it."""
from __future__ import annotations

import struct
from typing import NamedTuple


def _order(data: bytes) -> str:
    """The struct byte order of a CDR message: its 4-byte encapsulation header's second byte is odd for little-endian."""
    return "<" if len(data) > 1 and data[1] & 1 else ">"


def _header(data: bytes) -> tuple[str, int, int]:
    """Byte order, stamp (ns) and frame_id's length (with its NUL) of a message that starts with a std_msgs/Header."""
    e = _order(data)
    sec, nsec, n1 = struct.unpack_from(e + "iII", data, 4)
    return e, sec * 1_000_000_000 + nsec, n1


def leading_time_ns(data: bytes) -> int | None:
    """The builtin_interfaces/Time a message starts with (its std_msgs/Header's stamp, or /clock's time) in ns:
    after the encapsulation header, sec (int32) and nanosec (uint32).  None when ``data`` is too short to hold them."""
    if len(data) < 12:
        return None
    sec, nsec = struct.unpack_from(_order(data) + "iI", data, 4)
    return sec * 1_000_000_000 + nsec


def first_element_time_ns(data: bytes) -> int | None:
    """The time the first element of a message's leading sequence starts with (a visualization_msgs/MarkerArray's
    first marker's stamp) in ns: after the encapsulation header and the sequence's length (uint32).  None for an
    empty sequence or ``data`` too short."""
    if len(data) < 16 or struct.unpack_from(_order(data) + "I", data, 4)[0] == 0:
        return None
    sec, nsec = struct.unpack_from(_order(data) + "iI", data, 8)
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
    try:
        e, stamp, n1 = _header(data)
        o = (12 + n1 + 3) & ~3  # child_frame_id's length
        (n2,) = struct.unpack_from(e + "I", data, 4 + o)
        child = str(data[8 + o:8 + o + n2 - 1], "utf-8")
        p = (o + 4 + n2 + 7) & ~7  # pose.pose.position
        x, y, _, _, _, qz, qw = struct.unpack_from(e + "7d", data, 4 + p)
        vx, vy = struct.unpack_from(e + "2d", data, 4 + p + 8 * (7 + 36))
    except (struct.error, UnicodeDecodeError) as exc:
        raise ValueError(f"not a CDR nav_msgs/msg/Odometry ({len(data)} bytes): {exc}") from None
    return OdometryView(stamp, child, x, y, qz, qw, vx, vy)


class AccelView(NamedTuple):
    """What the simulator reads of a geometry_msgs/AccelStamped: its stamp and planar linear acceleration."""

    stamp_ns: int
    ax: float  # accel.linear
    ay: float


def accel_view(data: bytes) -> AccelView:
    """An AccelStamped's :class:`AccelView` off its CDR bytes: header (stamp, frame_id), then accel.linear (3
    doubles, aligned to 8) and accel.angular."""
    try:
        e, stamp, n1 = _header(data)
        ax, ay = struct.unpack_from(e + "2d", data, 4 + ((12 + n1 + 7) & ~7))
    except struct.error as exc:
        raise ValueError(f"not a CDR geometry_msgs/msg/AccelStamped ({len(data)} bytes): {exc}") from None
    return AccelView(stamp, ax, ay)
