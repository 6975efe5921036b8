"""rosbag2 MCAP bags as driving data: a reader that needs no ROS install, and bags -> scenes.

:func:`read_bag` yields every message of a bag folder (``metadata.yaml`` + ``*.mcap``) or of a bare
``.mcap`` file in log-time order.  A file that was never closed (a killed recorder: no summary, no
footer, maybe half a chunk at the end) is read record by record up to its last complete chunk, and the
report says where it stopped.  Messages are decoded with the rosbags type store (ROS 2 Jazzy types, no
rclpy needed).

:func:`read_bag_scene` turns a bag of this simulator (``/lkv/odom``, ``/lcv/odom``, and the lane width
from ``/run/initial_conditions``) into a :class:`Scene` for the lane-change extractor, so a TPM can be
learned from people who drove in the simulator.
"""
from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any, Iterator, NamedTuple

import numpy as np

from .tracks import DataError, NumberedLanes, ReadReport, VehicleTrack

log = logging.getLogger(__name__)


class BagMessage(NamedTuple):
    topic: str
    msgtype: str  # e.g. nav_msgs/msg/Odometry
    log_time: int  # ns (simulation time for this project's bags)
    data: bytes  # CDR


@dataclass
class BagContents:
    """What :func:`read_bag` found: files, topics and types, MCAP metadata records, truncation."""

    files: list[Path] = field(default_factory=list)
    topics: dict[str, str] = field(default_factory=dict)
    qos: dict[str, str] = field(default_factory=dict)  # offered_qos_profiles text per topic
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    truncated: dict[str, int] = field(default_factory=dict)  # file -> messages read before the break


@lru_cache(maxsize=1)
def typestore():
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


def decode(m: BagMessage) -> Any:
    """The message as an object with the ROS field names (``m.pose.pose.position.x`` ...)."""
    return typestore().deserialize_cdr(m.data, m.msgtype)


def bag_files(path: str | Path) -> list[Path]:
    """The MCAP files of a bag folder (in the order metadata.yaml lists them) or a bare .mcap file."""
    p = Path(path)
    if p.is_file():
        if p.suffix != ".mcap":
            raise DataError(f"{p}: not an .mcap file or a bag folder")
        return [p]
    if not p.is_dir():
        raise DataError(f"{p}: no such bag folder or .mcap file")
    meta = p / "metadata.yaml"
    if meta.is_file():
        import yaml

        try:
            info = yaml.safe_load(meta.read_text())["rosbag2_bagfile_information"]
            files = [p / f for f in info["relative_file_paths"]]
        except (yaml.YAMLError, KeyError, TypeError) as exc:
            raise DataError(f"{meta}: not a rosbag2 metadata file ({exc})") from None
        missing = [f.name for f in files if not f.is_file()]
        if missing:
            raise DataError(f"{meta}: field relative_file_paths names {missing}, which are not in {p}")
        return files
    files = sorted(p.glob("*.mcap"))
    if not files:
        raise DataError(f"{p}: bag folder holds no metadata.yaml and no .mcap file")
    return files


def read_bag(path: str | Path, topics: set[str] | None = None,
             contents: BagContents | None = None) -> Iterator[BagMessage]:
    """Every message (of ``topics``, if given) in log-time order; fills ``contents`` as it goes."""
    contents = contents if contents is not None else BagContents()
    out: list[BagMessage] = []
    for f in bag_files(path):
        contents.files.append(f)
        out += _read_file(f, topics, contents)
    out.sort(key=lambda m: m.log_time)
    return iter(out)


def _read_file(f: Path, topics: set[str] | None, contents: BagContents) -> list[BagMessage]:
    from mcap.exceptions import McapError
    from mcap.records import Channel, Message, Metadata, Schema
    from mcap.stream_reader import StreamReader

    schemas: dict[int, str] = {}
    channels: dict[int, tuple[str, str]] = {}
    out: list[BagMessage] = []
    with f.open("rb") as fh:
        if fh.read(8) != b"\x89MCAP0\r\n":
            raise DataError(f"{f}: not an MCAP file (bad magic)")
        fh.seek(0)
        try:
            for rec in StreamReader(fh, skip_magic=False, emit_chunks=False).records:
                if isinstance(rec, Schema):
                    schemas[rec.id] = rec.name
                elif isinstance(rec, Channel):
                    msgtype = schemas.get(rec.schema_id, "")
                    if rec.message_encoding != "cdr" or not msgtype:
                        raise DataError(f"{f}: channel {rec.topic} has encoding {rec.message_encoding!r} and "
                                        f"schema {msgtype!r}; expected cdr with a ros2msg schema")
                    channels[rec.id] = (rec.topic, msgtype)
                    contents.topics[rec.topic] = msgtype
                    contents.qos[rec.topic] = rec.metadata.get("offered_qos_profiles", "")
                elif isinstance(rec, Message):
                    topic, msgtype = channels[rec.channel_id]
                    if topics is None or topic in topics:
                        out.append(BagMessage(topic, msgtype, rec.log_time, bytes(rec.data)))
                elif isinstance(rec, Metadata):
                    contents.metadata[rec.name] = dict(rec.metadata)
        except (McapError, EOFError, ValueError) as exc:  # EndOfFile, a half-written chunk, a bad CRC
            contents.truncated[str(f)] = len(out)
            log.warning("%s: file ends early (%s: %s); read %d messages up to the last complete chunk",
                        f, type(exc).__name__, exc or "end of file", len(out))
    return out


# ---- bags of this simulator as driving data ------------------------------------------------------

@dataclass
class BagScene(NumberedLanes):
    """The two vehicles of one recorded run; lanes are numbered from the LKV's lane (1) leftwards."""

    source: str
    dt: float
    tracks: dict[str, VehicleTrack]
    lane_width: float


def read_bag_scene(path: str | Path) -> tuple[BagScene, ReadReport]:
    """The LKV and LCV tracks of a recorded run (``/lkv/odom``, ``/lcv/odom``), one sample per step."""
    report = ReadReport(str(path))
    contents = BagContents()
    msgs = list(read_bag(path, {"/lkv/odom", "/lcv/odom", "/run/initial_conditions"}, contents))
    initial = [m for m in msgs if m.topic == "/run/initial_conditions"]
    if not initial:
        raise DataError(f"{path}: topic /run/initial_conditions is missing: not a bag of this simulator's runs")
    info = json.loads(decode(initial[0]).data)
    lane_width, dt = float(info["lane_width"]), float(info["dt"])
    samples: dict[str, dict[int, tuple[float, float]]] = {"lkv": {}, "lcv": {}}
    for m in msgs:
        if m.topic == "/run/initial_conditions":
            continue
        report.rows += 1
        o = decode(m)
        t = o.header.stamp.sec + o.header.stamp.nanosec * 1e-9
        k = round(t / dt)
        role = m.topic.split("/")[1]
        if k in samples[role]:
            continue  # the clock repeats a step while it waits, and the vehicles their answer: not a bad row
        samples[role][k] = (o.pose.pose.position.x, o.pose.pose.position.y)
        report.used += 1
    tracks = {}
    for role, s in samples.items():
        if not s:
            raise DataError(f"{path}: topic /{role}/odom has no messages")
        ks = np.array(sorted(s))
        xy = np.array([s[k] for k in ks])
        lane = 1 + np.clip(np.round(xy[:, 1] / lane_width), 0, None).astype(int)
        tracks[role] = VehicleTrack(role, ks * dt, xy[:, 0], xy[:, 1], lane)
    if contents.truncated:
        report.skip("file ends early", ", ".join(f"{Path(f).name} after {n} messages" for f, n in contents.truncated.items()))
    report.log()
    return BagScene(str(path), dt, tracks, lane_width), report
