"""A rosbag2-compatible MCAP bag writer that survives being killed, and the repair of a killed bag.

The bag is a folder with ``metadata.yaml`` (rosbag2 format version 9, as ROS 2 Jazzy writes it) and one
``.mcap`` file: profile ``ros2``, ``cdr`` messages, ``ros2msg`` schemas (the full concatenated message
definition, as rosbag2 stores it), ``offered_qos_profiles`` on every channel.  :meth:`BagWriter.flush`
closes the chunk in progress, ends the file with a provisional end (a DataEnd record, the summary and
index of everything so far, the footer and the closing magic, which the next write replaces) and rewrites
``metadata.yaml`` with the counts written so far.  So whatever kills the writer (SIGKILL of it or of its
whole process group, a closed terminal, a full disk), the file is at every moment but the instant of a
write a complete, indexed MCAP file that every reader opens (rosbags, mcap, ros2 bag), holding every
message up to the last flush, and ``metadata.yaml`` says what that is.  :func:`reindex` (like ``ros2 bag
reindex``) repairs a file cut in the middle of a write (or by another writer).
"""
from __future__ import annotations

import copy
import errno
import json
import os
import shutil
import sys
import tempfile
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import TYPE_CHECKING, Any

import yaml

from policy_tools.data.bag import MAGIC, BagContents, read_bag, typestore
from policy_tools.data.tracks import DataError

from .cdr import first_element_time_ns, leading_time_ns

if TYPE_CHECKING:
    from mcap.writer import Writer

#: offered QoS as rosbag2 (Jazzy) writes it; durations "infinite" as rmw reports them
_INFINITE = {"sec": 9223372036, "nsec": 854775807}


def qos_profile(reliable: bool = True, transient_local: bool = False, depth: int = 20) -> dict[str, Any]:
    return {"history": "keep_last", "depth": depth, "reliability": "reliable" if reliable else "best_effort",
            "durability": "transient_local" if transient_local else "volatile", "deadline": dict(_INFINITE),
            "lifespan": dict(_INFINITE), "liveliness": "automatic", "liveliness_lease_duration": dict(_INFINITE),
            "avoid_ros_namespace_conventions": False}


@lru_cache(maxsize=None)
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


class _Tail:
    """A stream that collects what a writer writes after position ``start`` of the file (``tell`` counts from it)."""

    def __init__(self, start: int) -> None:
        self.start, self.data = start, bytearray()

    def write(self, data) -> int:
        self.data += data
        return len(data)

    def tell(self) -> int:
        return self.start + len(self.data)

    def flush(self) -> None:
        pass


def _provisional_end(w: "Writer", at: int) -> bytes:
    """What ``w.finish()`` would write if the file ended at ``at`` now: a DataEnd record, the summary (schemas,
    channels, statistics, the index of every chunk so far), the footer and the closing magic, so that readers
    open the file by its index (rosbags reads an unindexed file only if its messages are in time order).  ``w``
    is left as it was: its chunk in progress must be empty (flushed), and ``finish`` runs on a copy whose
    stream, record builder and summary offsets are its own.  An mcap version whose writer is built otherwise
    gets a summary-less end (DataEnd, footer, magic): still a complete file."""
    from mcap.data_stream import RecordBuilder
    from mcap.records import DataEnd, Footer

    tail = _Tail(at)
    if all(hasattr(w, f"_Writer__{a}") for a in ("stream", "record_builder", "summary_offsets")):
        c = copy.copy(w)
        c._Writer__stream, c._Writer__record_builder, c._Writer__summary_offsets = tail, RecordBuilder(), []
        c.finish()
        return bytes(tail.data)
    b = RecordBuilder()
    DataEnd(data_section_crc=0).write(b)  # 0: no CRC computed
    Footer(summary_start=0, summary_offset_start=0, summary_crc=0).write(b)  # no summary: readers scan the data
    return bytes(b.end()) + MAGIC


class DiskFullError(OSError):
    """The bag's disk has no space left: the message names the disk and how far the bag goes."""


class _SealedFile:
    """The bag's file as the MCAP writer sees it (``write``, ``tell``, ``flush``).  The writer's records are
    held in memory and reach the file only at :meth:`seal`, which removes the provisional end of the seal
    before and writes the held records and a new end in one write: a process killed at any moment leaves
    the last seal's complete file, or (for the microseconds between the truncation and the write) that file
    without its end or with part of the new records (read up to the last complete record), never a stale
    end whose index points into new data."""

    def __init__(self, path: Path) -> None:
        self._f = path.open("xb", buffering=0)
        self._pos = 0  # where the data ends, held records included (the MCAP writer's offsets)
        self._held = bytearray()  # records written since the last seal
        self._sealed_at: int | None = None  # data end of the last seal: the file is complete up to there
        self._end = b""  # the provisional end written there

    @property
    def held(self) -> int:
        """Bytes written since the last seal (not yet in the file)."""
        return len(self._held)

    def write(self, data) -> int:
        self._held += data
        self._pos += len(data)
        return len(data)

    def tell(self) -> int:
        return self._pos

    def flush(self) -> None:
        pass  # the file changes only at seals

    def seal(self, end: bytes) -> None:
        """Write the held records and end the file after them with ``end`` (the provisional end; empty after
        the writer's own end): a complete file up to the data written so far."""
        at = self._pos - len(self._held)
        if self._sealed_at is not None:
            self._f.truncate(at)  # the previous end first: a short write must not leave its tail behind
        self._f.seek(at)
        view = memoryview(bytes(self._held) + end)
        while view:  # an unbuffered write may be short (a full disk): finish it, or raise
            view = view[self._f.write(view):]
        self._held.clear()
        self._sealed_at, self._end = self._pos, end

    def roll_back(self) -> None:
        """After a failed seal: back to the last seal (truncating frees the space its end needs), the records
        held since then dropped."""
        self._held.clear()
        if self._sealed_at is None:
            self._pos = 0
            self._f.truncate(0)
            return
        self._pos = self._sealed_at
        self.seal(self._end)  # (it truncates there first)

    def close(self) -> None:
        self._f.truncate(self._f.tell())  # nothing after the file's own end
        self._f.close()


def mount_point(path: Path) -> Path:
    """The mount point of the file system that holds ``path`` (what a 'disk full' message names)."""
    p = path.resolve()
    dev = p.stat().st_dev if p.exists() else p.parent.stat().st_dev
    while p.parent != p and p.parent.stat().st_dev == dev:
        p = p.parent
    return p


@dataclass
class _Topic:
    channel: int
    msgtype: str
    qos: list[dict[str, Any]]
    type_hash: str  # RIHS01, computed once
    count: int = 0


def _yaml(data: Any) -> str:
    """YAML as ``yaml.safe_dump`` writes it, by libyaml's emitter where PyYAML has it (the same text, 5x faster:
    metadata.yaml is rewritten at every flush, and the pure-Python emitter was most of the recorder's time)."""
    return yaml.dump(data, Dumper=getattr(yaml, "CSafeDumper", yaml.SafeDumper), sort_keys=False)


#: metadata.yaml's numbers that change as messages come (start, duration, counts) are emitted once as these
#: placeholders (negative: no count or time is), then put in as text at each flush (``BagWriter._metadata_text``)
_MARK = -(10**18)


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
        kind = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
        if self.compression not in kind:
            raise ValueError(f"compression {self.compression!r}: expected one of {sorted(kind)}")
        self._file = _SealedFile(self.path)
        self._w = Writer(self._file, chunk_size=self.chunk_size, compression=kind[self.compression],
                         enable_data_crcs=True)  # a closed bag's every byte is covered by a CRC
        self._schemas: dict[str, int] = {}
        self.start_ns: int | None = None
        self.end_ns = 0
        self.flushed_ns: int | None = None  # the last message time the file holds for certain
        self.closed = False
        self.failed: DiskFullError | None = None
        self._template: tuple[str, list[str]] | None = None  # metadata.yaml with placeholders, per set of topics
        self._guard(self._w.start, profile=Profile.ROS2, library="lane_change_sim bag_writer")
        self._guard(self._seal)
        self._write_metadata()

    def add_topic(self, topic: str, msgtype: str, qos: list[dict[str, Any]] | None = None) -> None:
        from mcap.well_known import MessageEncoding, SchemaEncoding

        if topic in self.topics:
            return
        if msgtype not in self._schemas:
            self._schemas[msgtype] = self._guard(self._w.register_schema, msgtype, SchemaEncoding.ROS2,
                                                 msgdef(msgtype).encode())
        qos = qos or [qos_profile()]
        ch = self._guard(self._w.register_channel, topic, MessageEncoding.CDR, self._schemas[msgtype],
                         metadata={"offered_qos_profiles": _yaml(qos).strip()})
        self.topics[topic] = _Topic(ch, msgtype, qos, typestore().hash_rihs01(msgtype))
        self._template = None

    def _guard(self, write, *args, **kwargs) -> Any:
        """``write(*args, **kwargs)``, a write of the file; on a full disk go back to the last seal (the file
        stays complete up to it) and raise :class:`DiskFullError` naming the disk; every later write is
        refused the same way."""
        if self.failed is not None:
            raise self.failed
        try:
            return write(*args, **kwargs)
        except OSError as exc:
            if exc.errno not in (errno.ENOSPC, errno.EDQUOT):
                raise
            upto = "nothing" if self.flushed_ns is None else f"the run up to t = {(self.flushed_ns - (self.start_ns or 0)) * 1e-9:.2f} s"
            try:
                self._file.roll_back()
                state = "is readable as it is"
            except OSError:  # the space freed was taken before the last seal's end went back: the file stops
                state = "ends without its index (readable up to its last complete record; bag_tools reindex completes it)"
            self.failed = DiskFullError(exc.errno, f"{self.path}: no space left on the disk {mount_point(self.path)} "
                                                   f"({exc.strerror}); the bag holds {upto} and {state}")
            raise self.failed from None

    def _seal(self) -> None:
        """Write the chunk in progress and end the file after it with the summary so far (see ``_SealedFile``)."""
        self._w.flush()
        self._file.seal(_provisional_end(self._w, self._file.tell()))

    def write(self, topic: str, t_ns: int, data: bytes) -> None:
        tp = self.topics[topic]
        self._guard(self._w.add_message, tp.channel, log_time=t_ns, publish_time=t_ns, data=data, sequence=tp.count)
        tp.count += 1
        if self._file.held:  # the writer completed a chunk: into the file with it
            self._guard(self._seal)
        self.start_ns = t_ns if self.start_ns is None else min(self.start_ns, t_ns)
        self.end_ns = max(self.end_ns, t_ns)

    def add_metadata(self, name: str, values: dict[str, Any]) -> None:
        """An MCAP metadata record (string values), written at once so that it survives a crash."""
        self._guard(self._w.add_metadata, name, {str(k): v if isinstance(v, str) else json.dumps(v, sort_keys=True)
                                                 for k, v in values.items()})
        self._guard(self._seal)

    def flush(self) -> None:
        """Write the chunk in progress, end the file there (readable as it is) and bring metadata.yaml up to
        date with it."""
        self._guard(self._seal)
        self.flushed_ns = self.end_ns
        self._write_metadata()

    def close(self) -> None:
        """Finish the file (summary and index); after a full disk, keep it as the last seal left it."""
        if self.closed:
            return
        self.closed = True
        if self.failed is None:
            info = self._info()
            try:
                self._guard(self._w.add_metadata, "rosbag2", {"serialized_metadata": _yaml(info)})
                self._guard(self._w.finish)
                self._guard(self._file.seal, b"")  # the writer's own end, held by the file until now
            except DiskFullError:
                pass  # rolled back to the last seal: readable, with the summary of that moment
        self._file.close()
        if self.failed is None:  # else the last flush's metadata.yaml describes the file exactly
            self._write_metadata()

    def _numbers(self) -> list[int]:
        """The bag's changing numbers: start, duration, message count, then each topic's count."""
        start = self.start_ns or 0
        counts = [t.count for t in self.topics.values()]
        return [start, max(0, self.end_ns - start), sum(counts), *counts]

    def _info(self, numbers: list[int] | None = None) -> dict[str, Any]:
        """rosbag2's bag information of the file so far (``numbers`` instead of the bag's, as ``_numbers``)."""
        start, duration, count, *counts = self._numbers() if numbers is None else numbers
        return {
            "version": 9, "storage_identifier": "mcap", "duration": {"nanoseconds": duration},
            "starting_time": {"nanoseconds_since_epoch": start}, "message_count": count,
            "topics_with_message_count": [
                {"topic_metadata": {"name": name, "type": t.msgtype, "serialization_format": "cdr",
                                    "offered_qos_profiles": t.qos, "type_description_hash": t.type_hash},
                 "message_count": n} for (name, t), n in zip(self.topics.items(), counts)],
            "compression_format": "", "compression_mode": "", "relative_file_paths": [self.path.name],
            "files": [{"path": self.path.name, "starting_time": {"nanoseconds_since_epoch": start},
                       "duration": {"nanoseconds": duration}, "message_count": count}],
            "custom_data": None, "ros_distro": "jazzy",
        }

    def _metadata_text(self) -> str:
        """metadata.yaml's text, as ``_yaml`` writes the bag information.  A run's (18 topics, 13 KB) took 6.7 ms
        to emit, at each flush (one per simulated second: 8 a wall second in lockstep), so it is emitted once per
        set of topics with a placeholder for each changing number, and each flush puts the numbers in: the write
        path with a run's topics and flushes went from 63-64 to 23-29 us a message."""
        if self._template is None:
            marks = [_MARK - i for i in range(3 + len(self.topics))]
            self._template = (_yaml({"rosbag2_bagfile_information": self._info(marks)}), [f": {m}\n" for m in marks])
        text, marks = self._template
        for mark, value in zip(marks, self._numbers()):
            text = text.replace(mark, f": {value}\n")
        return text

    def _write_metadata(self) -> None:
        """metadata.yaml rewritten atomically; on a full disk the previous one stays (it describes less)."""
        tmp = self.folder / "metadata.yaml.tmp"
        try:
            tmp.write_text(self._metadata_text())
            tmp.replace(self.folder / "metadata.yaml")
        except OSError as exc:
            tmp.unlink(missing_ok=True)
            if exc.errno not in (errno.ENOSPC, errno.EDQUOT):
                raise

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
def _stamp_kind(msgtype: str) -> str:
    """'leading' for a message that starts with a std_msgs/Header or a builtin_interfaces/Time (e.g. /clock),
    'first element' for one that starts with a sequence of such messages (a visualization_msgs/MarkerArray), ''."""
    from rosbags.interfaces import Nodetype

    _register(msgtype)
    fields = typestore().fielddefs[msgtype][1]
    if not fields:
        return ""
    kind, detail = fields[0][1]
    if detail in ("std_msgs/msg/Header", "builtin_interfaces/msg/Time"):
        return "leading"
    if kind == Nodetype.SEQUENCE and detail[0][0] == Nodetype.NAME and _stamp_kind(detail[0][1]) == "leading":
        return "first element"
    return ""


def header_stamp_ns(msgtype: str, data: bytes) -> int | None:
    """The header stamp (or leading time) of a CDR message in ns, read without deserialising it: a MarkerArray's
    is its first marker's; None when the type has none (or an empty MarkerArray).  A zero stamp is t = 0 of the
    simulation, not "unset": the nodes of this simulator stamp every message with its step's time."""
    kind = _stamp_kind(msgtype)
    if kind == "leading":
        return leading_time_ns(data)
    return first_element_time_ns(data) if kind else None
