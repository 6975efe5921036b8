"""A rosbag2-compatible MCAP bag writer that survives being killed, and the repair of a killed bag.

The bag is a folder with ``metadata.yaml`` (rosbag2 format version 9, as ROS 2 Jazzy writes it) and one
``.mcap`` file: profile ``ros2``, ``cdr`` messages, ``ros2msg`` schemas (the full concatenated message
definition, as rosbag2 stores it), ``offered_qos_profiles`` on every channel.  :meth:`BagWriter.flush`
closes the chunk in progress and rewrites ``metadata.yaml`` with the counts written so far, so after a
SIGKILL the file holds every message up to the last flush, and ``metadata.yaml`` says what that is.
:func:`reindex` (like ``ros2 bag reindex``) turns such a file into a complete one with a summary.
"""
from __future__ import annotations

import json
import os
import shutil
import struct
import sys
import tempfile
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any

import yaml

from policy_tools.data.bag import BagContents, read_bag, typestore
from policy_tools.data.tracks import DataError

#: offered QoS as rosbag2 (Jazzy) writes it; durations "infinite" as rmw reports them
_INFINITE = {"sec": 9223372036, "nsec": 854775807}


def qos_profile(reliable: bool = True, transient_local: bool = False, depth: int = 20) -> dict[str, Any]:
    return {"history": "keep_last", "depth": depth, "reliability": "reliable" if reliable else "best_effort",
            "durability": "transient_local" if transient_local else "volatile", "deadline": dict(_INFINITE),
            "lifespan": dict(_INFINITE), "liveliness": "automatic", "liveliness_lease_duration": dict(_INFINITE),
            "avoid_ros_namespace_conventions": False}


def msgdef(msgtype: str) -> str:
    """The ros2msg schema text of ``msgtype`` (with its dependencies), from the type store or the
    ``share/<pkg>/msg/*.msg`` files of the installed ROS packages."""
    ts = typestore()
    _register(msgtype)
    text, _ = ts.generate_msgdef(msgtype, ros_version=2)
    return text


def _register(msgtype: str) -> None:
    """Make ``msgtype`` and the types it uses known to the type store."""
    from rosbags.interfaces import Nodetype
    from rosbags.typesys import get_types_from_msg

    ts = typestore()
    if msgtype not in ts.types:
        pkg, _, name = msgtype.split("/")
        prefixes = [p for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p] + [sys.prefix]
        files = [Path(p) / "share" / pkg / "msg" / f"{name}.msg" for p in prefixes]
        found = next((f for f in files if f.is_file()), None)
        if found is None:
            raise KeyError(f"message type {msgtype}: not a ROS 2 Jazzy standard type, and no {pkg}/msg/{name}.msg "
                           "in the installed packages")
        ts.register(get_types_from_msg(found.read_text(), msgtype))

    def refs(kind, ref):
        if kind == Nodetype.NAME:
            yield ref
        elif kind in (Nodetype.ARRAY, Nodetype.SEQUENCE):
            yield from refs(*ref[0])

    for _, (kind, ref) in ts.fielddefs[msgtype][1]:
        for sub in refs(kind, ref):
            if sub not in ts.types:
                _register(sub)


@dataclass
class _Topic:
    channel: int
    msgtype: str
    qos: list[dict[str, Any]]
    type_hash: str  # RIHS01, computed once: metadata.yaml is rewritten at every flush
    count: int = 0


@dataclass
class BagWriter:
    """Write messages (already CDR-serialised) to ``folder``; timestamps in ns of simulation time."""

    folder: Path
    chunk_size: int = 256 * 1024
    compression: str = "zstd"  # zstd, lz4 or none
    file_name: str = ""  # default: <folder name>_0.mcap, as rosbag2 names it
    topics: dict[str, _Topic] = field(default_factory=dict)

    def __post_init__(self) -> None:
        from mcap.well_known import Profile
        from mcap.writer import CompressionType, Writer

        self.folder = Path(self.folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.path = self.folder / (self.file_name or f"{self.folder.name}_0.mcap")
        if self.path.exists() or (self.folder / "metadata.yaml").exists():
            raise FileExistsError(f"{self.folder}: already holds a bag; give a new folder")
        self._file = self.path.open("wb")
        kind = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
        if self.compression not in kind:
            raise ValueError(f"compression {self.compression!r}: expected one of {sorted(kind)}")
        self._w = Writer(self._file, chunk_size=self.chunk_size, compression=kind[self.compression],
                         enable_data_crcs=True)  # a closed bag's every byte is covered by a CRC
        self._w.start(profile=Profile.ROS2, library="lane_change_sim bag_writer")
        self._schemas: dict[str, int] = {}
        self.start_ns: int | None = None
        self.end_ns = 0
        self.closed = False
        self._write_metadata()

    def add_topic(self, topic: str, msgtype: str, qos: list[dict[str, Any]] | None = None) -> None:
        from mcap.well_known import MessageEncoding, SchemaEncoding

        if topic in self.topics:
            return
        if msgtype not in self._schemas:
            self._schemas[msgtype] = self._w.register_schema(msgtype, SchemaEncoding.ROS2, msgdef(msgtype).encode())
        qos = qos or [qos_profile()]
        ch = self._w.register_channel(topic, MessageEncoding.CDR, self._schemas[msgtype],
                                      metadata={"offered_qos_profiles": yaml.safe_dump(qos, sort_keys=False).strip()})
        self.topics[topic] = _Topic(ch, msgtype, qos, typestore().hash_rihs01(msgtype))

    def write(self, topic: str, t_ns: int, data: bytes) -> None:
        tp = self.topics[topic]
        self._w.add_message(tp.channel, log_time=t_ns, publish_time=t_ns, data=data, sequence=tp.count)
        tp.count += 1
        self.start_ns = t_ns if self.start_ns is None else min(self.start_ns, t_ns)
        self.end_ns = max(self.end_ns, t_ns)

    def add_metadata(self, name: str, values: dict[str, Any]) -> None:
        """An MCAP metadata record (string values), written at once so that it survives a crash."""
        self._w.add_metadata(name, {str(k): v if isinstance(v, str) else json.dumps(v, sort_keys=True)
                                    for k, v in values.items()})

    def flush(self) -> None:
        """Write the chunk in progress and bring metadata.yaml up to date with it."""
        self._w.flush()
        self._write_metadata()

    def close(self) -> None:
        if self.closed:
            return
        info = self._info()
        self._w.add_metadata("rosbag2", {"serialized_metadata": yaml.safe_dump(info, sort_keys=False)})
        self._w.finish()
        self._file.close()
        self.closed = True
        self._write_metadata()

    def _info(self) -> dict[str, Any]:
        start = self.start_ns or 0
        duration = max(0, self.end_ns - start)
        count = sum(t.count for t in self.topics.values())
        return {
            "version": 9, "storage_identifier": "mcap", "duration": {"nanoseconds": duration},
            "starting_time": {"nanoseconds_since_epoch": start}, "message_count": count,
            "topics_with_message_count": [
                {"topic_metadata": {"name": name, "type": t.msgtype, "serialization_format": "cdr",
                                    "offered_qos_profiles": t.qos, "type_description_hash": t.type_hash},
                 "message_count": t.count} for name, t in self.topics.items()],
            "compression_format": "", "compression_mode": "", "relative_file_paths": [self.path.name],
            "files": [{"path": self.path.name, "starting_time": {"nanoseconds_since_epoch": start},
                       "duration": {"nanoseconds": duration}, "message_count": count}],
            "custom_data": None, "ros_distro": "jazzy",
        }

    def _write_metadata(self) -> None:
        tmp = self.folder / "metadata.yaml.tmp"
        tmp.write_text(yaml.safe_dump({"rosbag2_bagfile_information": self._info()}, sort_keys=False))
        tmp.replace(self.folder / "metadata.yaml")

    def __enter__(self) -> "BagWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def reindex(folder: str | Path) -> BagContents:
    """Rewrite a bag whose recorder was killed into a complete one (every readable message, the metadata
    records, a summary); the original file is kept beside it as ``<name>.mcap.unindexed``.  Nothing is
    changed unless the bag reads as a rosbag2 bag and its complete copy has been written."""
    folder = Path(folder)
    if not folder.is_dir():
        raise DataError(f"{folder}: reindex takes a bag folder (metadata.yaml and its .mcap file)"
                        + (", not a file" if folder.exists() else ": no such folder"))
    contents = BagContents()
    msgs = list(read_bag(folder, None, contents))
    if len(contents.files) != 1:
        raise DataError(f"{folder}: reindex handles bags of one .mcap file, found {len(contents.files)}")
    src = contents.files[0]
    keep = src.with_name(src.name + ".unindexed")
    if keep.exists():
        raise DataError(f"{folder}: {keep.name} exists already (reindexed before); move it away to reindex again")
    tmp = Path(tempfile.mkdtemp(prefix=folder.name + ".reindex-", dir=folder.parent))
    try:
        w = BagWriter(tmp, file_name=src.name)
        for topic, msgtype in contents.topics.items():
            w.add_topic(topic, msgtype, yaml.safe_load(contents.qos.get(topic) or "null"))
        for name, values in contents.metadata.items():
            if name != "rosbag2":
                w.add_metadata(name, values)
        for m in msgs:
            w.write(m.topic, m.log_time, m.data)
        w.close()
    except KeyError as exc:  # a message type this reader does not know
        shutil.rmtree(tmp, ignore_errors=True)
        raise DataError(f"{folder}: {exc.args[0] if exc.args else exc}") from None
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    shutil.move(src, keep)
    shutil.move(w.path, src)
    shutil.move(tmp / "metadata.yaml", folder / "metadata.yaml")
    tmp.rmdir()
    return contents


@lru_cache(maxsize=None)
def _stamped(msgtype: str) -> bool:
    """True when the message starts with a std_msgs/Header or a builtin_interfaces/Time (e.g. /clock)."""
    _register(msgtype)
    fields = typestore().fielddefs[msgtype][1]
    return bool(fields) and fields[0][1][1] in ("std_msgs/msg/Header", "builtin_interfaces/msg/Time")


def header_stamp_ns(msgtype: str, data: bytes) -> int | None:
    """The header stamp (or leading time) of a CDR message in ns, read without deserialising it;
    None when the type has none.  A zero stamp is t = 0 of the simulation, not "unset": the nodes of
    this simulator stamp every message with its step's time."""
    if not _stamped(msgtype) or len(data) < 12:
        return None
    sec, nsec = struct.unpack_from("<iI" if data[1] == 1 else ">iI", data, 4)
    return sec * 1_000_000_000 + nsec
