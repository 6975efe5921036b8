"""rosbag2 MCAP bags as driving data: a reader that needs no ROS install, and bags -> scenes.

:func:`read_bag` yields every message of a bag folder (``metadata.yaml`` + ``*.mcap``) or of a bare
``.mcap`` file in log-time order.  A file that was never closed (a killed recorder) is read up to its last
flush: this project's writer ends the file at every flush with the summary so far (or, with an mcap version
it cannot copy the writer of, a footer without a summary: the report calls it unindexed); a file that just
stops (a kill during a write, or another writer's: no closing magic, maybe half a chunk at the end) is read
record by record up to its last complete record, and the report says where it stopped.  Messages are
decoded with the rosbags type store (ROS 2 Jazzy types, no rclpy needed).

:func:`read_bag_scene` turns a bag of this simulator (``/lkv/odom``, ``/lcv/odom``, and the lane width
from ``/run/initial_conditions``) into a :class:`Scene` for the lane-change extractor, so a TPM can be
learned from people who drove in the simulator.
"""
from __future__ import annotations

import io
import json
import logging
import struct
import zlib
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any, BinaryIO, Iterator, NamedTuple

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
    unindexed: dict[str, int] = field(default_factory=dict)  # file -> messages: complete, but without summary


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


MAGIC = b"\x89MCAP0\r\n"
SCHEMA_ENCODINGS = ("ros2msg", "ros2idl")


def _complete_end(fh: BinaryIO, size: int) -> int:
    """Where the last complete top-level record of an unfinished file ends (records are opcode, length, body)."""
    pos = len(MAGIC)
    while pos + 9 <= size:
        fh.seek(pos)
        _, length = struct.unpack("<BQ", fh.read(9))
        if pos + 9 + length > size:
            break
        pos += 9 + length
    return pos


class _Prefix(io.RawIOBase):
    """The first ``n`` bytes of a file, as a stream."""

    def __init__(self, fh: BinaryIO, n: int) -> None:
        self.fh, self.left = fh, n

    def readable(self) -> bool:
        return True

    def readinto(self, b) -> int:
        k = self.fh.readinto(memoryview(b)[:min(len(b), self.left)])
        self.left -= k
        return k


def _read_file(f: Path, topics: set[str] | None, contents: BagContents) -> list[BagMessage]:
    """The messages of one file.  A file without its closing magic (a killed recorder) is read up to its
    last complete record; anything else that cannot be read (a bad CRC, a malformed record, an MCAP that
    is not a rosbag2 bag of CDR messages) is a :class:`DataError` naming the file."""
    from mcap.exceptions import EndOfFile
    from mcap.records import Footer, Header
    from mcap.stream_reader import StreamReader

    size = f.stat().st_size
    if size == 0:
        raise DataError(f"{f}: empty file, not an MCAP bag")
    state = _FileState(f, topics, contents)
    with f.open("rb") as fh:
        if fh.read(len(MAGIC)) != MAGIC:
            raise DataError(f"{f}: not an MCAP file (bad magic)")
        fh.seek(max(0, size - len(MAGIC)))
        closed = size >= 2 * len(MAGIC) and fh.read(len(MAGIC)) == MAGIC  # a finished file ends with the magic
        end = size if closed else _complete_end(fh, size)
        fh.seek(0)
        stream = _Prefix(fh, end)
        header = False
        try:
            for rec in StreamReader(io.BufferedReader(stream), validate_crcs=True, record_size_limit=size).records:
                header |= isinstance(rec, Header)
                state.add(rec)
                if isinstance(rec, Footer) and not rec.summary_start:  # the writer's provisional end: not closed
                    contents.unindexed[str(f)] = len(state.out)
                if closed and isinstance(rec, Footer) and rec.summary_start and rec.summary_crc:
                    here = fh.tell()
                    fh.seek(rec.summary_start)  # the CRC covers the summary and the footer up to the CRC itself
                    if zlib.crc32(fh.read(max(0, size - 12 - rec.summary_start))) != rec.summary_crc:
                        raise DataError(f"{f}: corrupt MCAP file (the summary section's CRC does not match)")
                    fh.seek(here)
        except DataError:
            raise
        except EndOfFile:
            if closed or stream.left:  # (a footer without the magic after it: a kill before the file's last bytes)
                raise DataError(f"{f}: corrupt MCAP file (a record runs past the end of the file)") from None
            if not header:
                raise DataError(f"{f}: ends before its MCAP header is complete: nothing to read") from None
            contents.truncated[str(f)] = len(state.out)
            log.warning("%s: file ends early; read %d messages up to the last complete chunk", f, len(state.out))
        except Exception as exc:  # a bad CRC, a chunk that does not decompress, a malformed record
            raise DataError(f"{f}: corrupt MCAP file ({type(exc).__name__}: {exc})") from None
    return state.out


@dataclass
class _FileState:
    """The schemas, channels and messages read so far from one file, each record checked as it comes."""

    f: Path
    topics: set[str] | None
    contents: BagContents
    schemas: dict[int, str] = field(default_factory=dict)
    channels: dict[int, tuple[str, str]] = field(default_factory=dict)
    out: list[BagMessage] = field(default_factory=list)

    def add(self, rec: Any) -> None:
        from mcap.records import Channel, Header, Message, Metadata, Schema

        f = self.f
        if isinstance(rec, Header):
            if rec.profile != "ros2":
                raise DataError(f"{f}: MCAP profile {rec.profile!r}, expected 'ros2': not a rosbag2 bag")
        elif isinstance(rec, Schema):
            if rec.encoding not in SCHEMA_ENCODINGS:
                raise DataError(f"{f}: schema {rec.name!r} has encoding {rec.encoding!r}, expected one of "
                                f"{SCHEMA_ENCODINGS}: not a rosbag2 bag")
            self.schemas[rec.id] = rec.name
        elif isinstance(rec, Channel):
            msgtype = self.schemas.get(rec.schema_id, "")
            if rec.message_encoding != "cdr" or not msgtype:
                raise DataError(f"{f}: channel {rec.topic} has encoding {rec.message_encoding!r} and "
                                f"schema {msgtype!r}; expected cdr with a ros2msg schema")
            self.channels[rec.id] = (rec.topic, msgtype)
            self.contents.topics[rec.topic] = msgtype
            self.contents.qos[rec.topic] = rec.metadata.get("offered_qos_profiles", "")
        elif isinstance(rec, Message):
            if rec.channel_id not in self.channels:
                raise DataError(f"{f}: corrupt MCAP file (a message on channel {rec.channel_id}, which no channel "
                                f"record defines)")
            topic, msgtype = self.channels[rec.channel_id]
            if self.topics is None or topic in self.topics:
                self.out.append(BagMessage(topic, msgtype, rec.log_time, bytes(rec.data)))
        elif isinstance(rec, Metadata):
            self.contents.metadata[rec.name] = dict(rec.metadata)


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
