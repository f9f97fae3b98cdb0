"""Read rosbag2 bags (MCAP or sqlite3 storage) without ROS.

:func:`open_bag` accepts a rosbag2 directory (with ``metadata.yaml``), a bare ``.mcap`` file or
a bare ``.db3`` file and returns a :class:`Bag`: topics with types and counts, raw messages
``(topic, msgtype, recv_ns, pub_ns, data)`` in receive-time order, and decoding into rosbags
message objects.

How a bag is read:

- A closed bag (``metadata.yaml`` present and every MCAP file has its footer, or a complete bare
  file) is opened with ``rosbags.highlevel.AnyReader``: it lists the connections and builds the
  typestore from the message definitions stored in the bag (MCAP schema records, sqlite3
  ``message_definitions`` table), checking the stored type hashes. So a type that is not part
  of Jazzy, e.g. ``mocap4r2_msgs/msg/RigidBodies``, decodes when the bag carries its definition.
  Standard Jazzy types are added for connections whose definition is missing. (The
  typestore is rebuilt from the same stored definitions AnyReader uses, skipping *empty*
  definitions: rosbags registers a field-less type for those, which "decodes" any bytes.)
  AnyReader only yields the receive time; for MCAP storage the messages are therefore read
  from the MCAP chunks directly, which also gives the publish time (``pub_ns``): the ``mcap``
  library reads the summary, the chunk records and decompresses/CRC-checks them, and the
  message records inside a chunk are split here with ``struct`` (the library's per-record
  objects and its log-time priority queue cost ~15 us per message, most of an offline
  replay's reading time). The order is the library's ``log_time_order``: by receive time,
  ties in file order. A file without chunk indexes is iterated by the library itself.
  sqlite3 storage has no publish time on Jazzy: ``pub_ns`` is ``None``.
- A bag left behind by a killed writer (``metadata.yaml`` missing and/or an MCAP file without
  footer/summary) is recovered: each MCAP file is read sequentially with
  ``mcap.stream_reader.StreamReader`` (CRCs checked) up to the first incomplete record; the
  schemas read on the way give the typestore. Whatever was in the writer's unflushed chunk is
  lost. :attr:`Bag.warnings` then says ``bag ... was not closed cleanly (...): recovered N
  messages``; ``open_bag(path, recover=False)`` raises instead. Recovered messages are held in
  memory.

Every failure is a :class:`~soft_dosmc_ros.bags.errors.BagError` naming the bag (and topic).

:func:`read_mocap` turns pose topics into a :class:`MocapSeries` of homogeneous transforms
(:func:`mocap_from_bag` does the same on a bag that is already open). ``PoseStamped`` in the
standard Jazzy layout is decoded with ``struct`` (about 10x faster than the generic
deserializer, identical numbers); anything else goes through the bag's typestore.
"""

from __future__ import annotations

import heapq
import struct
import warnings as _warnings
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from os import PathLike
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np
import yaml
from mcap.data_stream import ReadDataStream
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, Message, Schema
from mcap.stream_reader import StreamReader, get_chunk_data_stream
from rosbags.highlevel import AnyReader
from rosbags.interfaces import MessageDefinitionFormat, QosReliability
from rosbags.rosbag2.metadata import parse_qos
from rosbags.typesys import Stores, get_types_from_idl, get_types_from_msg, get_typestore
from ruamel.yaml import YAML

from .errors import BagError, bag_error

if TYPE_CHECKING:
    from rosbags.typesys.store import Typestore

__all__ = [
    "Bag",
    "MocapSeries",
    "MocapSource",
    "RawMessage",
    "TopicSummary",
    "mocap_from_bag",
    "open_bag",
    "read_mocap",
]

_MCAP_MAGIC = b"\x89MCAP0\r\n"
_IDL_SEPARATOR = "=" * 80 + "\n"


class RawMessage(NamedTuple):
    """One stored message, undecoded. Times are integer nanoseconds."""

    topic: str
    msgtype: str
    recv_ns: int
    pub_ns: int | None
    data: bytes


@dataclass(frozen=True)
class TopicSummary:
    """A topic of a bag."""

    name: str
    msgtype: str
    count: int
    reliability: str | None = None  # offered QoS: "reliable", "best_effort", ... or None
    has_definition: bool = True  # the bag carries the message definition


# ------------------------------------------------------------------------------------------
# typestore helpers


def _types_from_definition(name: str, encoding: str, text: str) -> dict[str, Any]:
    if not text:
        return {}
    if encoding == "ros2msg":
        return dict(get_types_from_msg(text, name))
    types: dict[str, Any] = {}
    if text.startswith(_IDL_SEPARATOR + "IDL: "):
        for part in text.split(_IDL_SEPARATOR)[1:]:
            types.update(get_types_from_idl(part.split("\n", 1)[1]))
    else:
        types.update(get_types_from_idl(text))
    return types


def _has_text(msgdef: Any) -> bool:
    return msgdef.format != MessageDefinitionFormat.NONE and bool(str(msgdef.data).strip())


def _typestore_of(connections: Iterable[Any]) -> Typestore:
    """Types from the definitions stored with the connections; empty definitions are skipped
    (rosbags would register a field-less type for them, which "decodes" anything)."""
    types: dict[str, Any] = {}
    for conn in connections:
        if _has_text(conn.msgdef) and conn.msgtype not in types:
            encoding = "ros2msg" if conn.msgdef.format == MessageDefinitionFormat.MSG else "idl"
            types.update(_types_from_definition(conn.msgtype, encoding, conn.msgdef.data))
    store = get_typestore(Stores.EMPTY)
    store.register(types)
    return store


def _add_jazzy_defaults(store: Typestore, needed: Iterable[str]) -> None:
    """Register standard Jazzy types for msgtypes the store lacks (bag definitions win)."""
    missing = [t for t in needed if t not in store.fielddefs]
    if not missing:
        return
    jazzy = get_typestore(Stores.ROS2_JAZZY)
    if not any(t in jazzy.fielddefs for t in missing):
        return
    store.register({k: v for k, v in jazzy.fielddefs.items() if k not in store.fielddefs})


def _reliability(qos_text: str | list[Any] | None) -> str | None:
    if not qos_text:
        return None
    try:
        profiles = parse_qos(qos_text)
    except Exception:  # noqa: BLE001 - QoS is informational only
        return None
    if not profiles:
        return None
    value = profiles[0].reliability
    return value.name.lower() if isinstance(value, QosReliability) else str(value)


# ------------------------------------------------------------------------------------------
# MCAP file inspection


def _has_footer(path: Path) -> bool:
    """True if ``path`` starts and ends with the MCAP magic (a finished file)."""
    size = path.stat().st_size
    with path.open("rb") as fh:
        head = fh.read(8)
        if size < 16:
            return False
        fh.seek(-8, 2)
        tail = fh.read(8)
    return head == _MCAP_MAGIC and tail == _MCAP_MAGIC


def _check_mcap_start(bag: Path, path: Path) -> None:
    try:
        with path.open("rb") as fh:
            head = fh.read(8)
    except OSError as err:
        raise bag_error(bag, f"cannot open {path.name}: {err.strerror}") from err
    if not head:
        raise bag_error(bag, f"{path.name} is empty (0 bytes)")
    if head != _MCAP_MAGIC[: len(head)] or len(head) < 8:
        if len(head) < 8 and head == _MCAP_MAGIC[: len(head)]:
            raise bag_error(bag, f"{path.name} is truncated ({len(head)} bytes)")
        raise bag_error(bag, f"{path.name} is corrupt: not an MCAP file (bad magic)")


def _ros_distro_from_mcap(path: Path) -> str | None:
    try:
        with path.open("rb") as fh:
            for record in make_reader(fh).iter_metadata():
                if record.name != "rosbag2":
                    continue
                if "ROS_DISTRO" in record.metadata:
                    return record.metadata["ROS_DISTRO"]
                text = record.metadata.get("serialized_metadata")
                if text:
                    info = YAML(typ="safe").load(text) or {}
                    return info.get("ros_distro")
    except Exception:  # noqa: BLE001 - informational
        return None
    return None


_RECORD_HEAD = struct.Struct("<BQ")          # opcode, content length
_MESSAGE_HEAD = struct.Struct("<HIQQ")       # channel id, sequence, log time, publish time
_OPCODE_MESSAGE = 0x05


def _chunk_data(fh: Any, index: Any) -> bytes:
    """Uncompressed records of the chunk that ``index`` (a ChunkIndex) points to; the mcap
    library reads the chunk record, decompresses it and checks its CRC."""
    fh.seek(index.chunk_start_offset + 1 + 8)          # skip the chunk's opcode and length
    chunk = Chunk.read(ReadDataStream(fh))
    stream, length = get_chunk_data_stream(chunk, validate_crc=True)
    return stream.read(length)


def _chunk_messages(data: bytes, topic_of: dict[int, str], types: dict[str, str], lo: int,
                    hi: int | None, chunk_offset: int) -> list[tuple]:
    """The wanted message records of one chunk as heap items ``(log_time, chunk_offset,
    position, RawMessage)``: ``lo <= log_time < hi``, channel in ``topic_of``. The record
    framing is checked (a length running past the chunk is corrupt data)."""
    out = []
    unpack_record, unpack_message = _RECORD_HEAD.unpack_from, _MESSAGE_HEAD.unpack_from
    pos, end = 0, len(data)
    while pos < end:
        opcode, length = unpack_record(data, pos)
        body = pos + 9
        pos = body + length
        if opcode != _OPCODE_MESSAGE:
            continue
        if length < _MESSAGE_HEAD.size or pos > end:
            raise ValueError(f"message record of {length} bytes at chunk position {body - 9} "
                             f"does not fit the chunk ({end} bytes)")
        channel_id, _sequence, log_time, publish_time = unpack_message(data, body)
        topic = topic_of.get(channel_id)
        if topic is None or log_time < lo or (hi is not None and log_time >= hi):
            continue
        out.append((log_time, chunk_offset, body, RawMessage(
            topic, types[topic], log_time, publish_time, data[body + _MESSAGE_HEAD.size:pos])))
    if pos != end:
        raise ValueError(f"chunk records overrun the chunk ({pos} of {end} bytes)")
    return out


def _indexed_messages(fh: Any, summary: Any, wanted: set[str], types: dict[str, str],
                      start_ns: int | None, end_ns: int | None) -> Iterator[RawMessage]:
    """Messages of ``wanted`` topics of a chunk-indexed MCAP file, in the order of the mcap
    library's ``iter_messages(log_time_order=True)``: by ``(log_time, chunk offset, position
    in the chunk)``.

    Chunks are loaded in the order of their first log time; before a chunk is loaded, every
    pending message that sorts before the chunk's ``(message_start_time, offset)`` is final
    (no message of that or a later chunk can precede it), so at most the chunks overlapping
    in time are held in memory. Chunks are selected as the library does: by time range and,
    when they have message indexes, by the channels they contain."""
    topic_of = {cid: ch.topic for cid, ch in summary.channels.items() if ch.topic in wanted}
    if not topic_of:
        return
    lo = -1 if start_ns is None else int(start_ns)
    hi = None if end_ns is None else int(end_ns)
    chunks = []
    for index in summary.chunk_indexes:
        if start_ns is not None and index.message_end_time < lo:
            continue
        if hi is not None and index.message_start_time >= hi:
            continue
        if index.message_index_offsets and not any(
                cid in topic_of for cid in index.message_index_offsets):
            continue
        chunks.append(index)
    chunks.sort(key=lambda c: (c.message_start_time, c.chunk_start_offset))
    pending: list[tuple] = []
    for index in chunks:
        key = (index.message_start_time, index.chunk_start_offset)
        while pending and pending[0][:2] < key:
            yield heapq.heappop(pending)[3]
        for item in _chunk_messages(_chunk_data(fh, index), topic_of, types, lo, hi,
                                    index.chunk_start_offset):
            heapq.heappush(pending, item)
    while pending:
        yield heapq.heappop(pending)[3]


@dataclass
class _Recovered:
    """What a sequential read of one MCAP file produced."""

    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    messages: list[Message] = field(default_factory=list)
    complete: bool = False  # footer reached
    stop_reason: str = ""
    ros_distro: str | None = None


def _read_sequentially(bag: Path, path: Path) -> _Recovered:
    out = _Recovered()
    try:
        fh = path.open("rb")
    except OSError as err:
        raise bag_error(bag, f"cannot open {path.name}: {err.strerror}") from err
    with fh:
        reader = StreamReader(fh, validate_crcs=True)
        try:
            for record in reader.records:
                kind = type(record).__name__
                if kind == "Message":
                    out.messages.append(record)
                elif kind == "Schema":
                    out.schemas[record.id] = record
                elif kind == "Channel":
                    out.channels[record.id] = record
                elif kind == "Metadata" and record.name == "rosbag2":
                    text = record.metadata.get("serialized_metadata", "")
                    if "ROS_DISTRO" in record.metadata:
                        out.ros_distro = record.metadata["ROS_DISTRO"]
                    elif text:
                        try:
                            out.ros_distro = (YAML(typ="safe").load(text) or {}).get(
                                "ros_distro")
                        except Exception:  # noqa: BLE001 - informational
                            pass
                elif kind == "Footer":
                    out.complete = True
        except Exception as err:  # noqa: BLE001 - end of the usable data of a damaged file
            out.stop_reason = f"{type(err).__name__}: {err}".rstrip(": ")
    return out


# ------------------------------------------------------------------------------------------
# the Bag


class Bag:
    """An open bag. Use as a context manager or call :meth:`close`.

    Attributes: ``path``, ``storage`` (``"mcap"``/``"sqlite3"``), ``ros_distro``, ``clean``
    (closed properly by its writer), ``warnings`` (tuple of strings), ``topics``
    (name -> :class:`TopicSummary`), ``message_count``, ``start_ns``/``end_ns`` (receive times
    of the first and last message), ``typestore``.
    """

    def __init__(self, path: Path) -> None:
        self.path = path
        self.storage = "mcap"
        self.ros_distro: str | None = None
        self.clean = True
        self.warnings: tuple[str, ...] = ()
        self.topics: dict[str, TopicSummary] = {}
        self.message_count = 0
        self.start_ns = 0
        self.end_ns = 0
        self.typestore: Typestore = get_typestore(Stores.EMPTY)
        self._any: AnyReader | None = None
        self._mcap_files: list[Path] = []  # clean MCAP files read through the mcap library
        self._recovered: list[RawMessage] | None = None

    # context management ---------------------------------------------------------------------
    def close(self) -> None:
        """Release the files."""
        reader, self._any = self._any, None
        if reader is not None:
            try:
                reader.close()
            except Exception:  # noqa: BLE001, S110 - closing must not raise
                pass
        self._recovered = None

    def __enter__(self) -> Bag:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return (f"Bag({str(self.path)!r}, storage={self.storage!r}, "
                f"messages={self.message_count}, topics={len(self.topics)})")

    # iteration ------------------------------------------------------------------------------
    def _select(self, topics: str | Iterable[str] | None) -> set[str]:
        if topics is None:
            return set(self.topics)
        wanted = {topics} if isinstance(topics, str) else set(topics)
        for name in sorted(wanted):
            if name not in self.topics:
                available = ", ".join(sorted(self.topics)) or "none"
                raise bag_error(self.path, f"topic not in bag (topics: {available})", topic=name)
        return wanted

    def messages(self, topics: str | Iterable[str] | None = None, *,
                 start_ns: int | None = None, end_ns: int | None = None) -> Iterator[RawMessage]:
        """Raw messages in receive-time order, optionally only ``topics`` and
        ``start_ns <= recv_ns < end_ns``. An unknown topic name is a :class:`BagError`."""
        wanted = self._select(topics)
        return self._iterate(wanted, start_ns, end_ns)

    def _iterate(self, wanted: set[str], start_ns: int | None,
                 end_ns: int | None) -> Iterator[RawMessage]:
        lo = -1 if start_ns is None else int(start_ns)
        hi = None if end_ns is None else int(end_ns)
        if self._recovered is not None:
            for msg in self._recovered:
                if msg.topic in wanted and msg.recv_ns >= lo and (hi is None or msg.recv_ns < hi):
                    yield msg
            return
        if self._any is None:
            raise bag_error(self.path, "bag is closed")
        try:
            if self._mcap_files:
                yield from self._iterate_mcap(wanted, start_ns, end_ns)
            else:
                yield from self._iterate_anyreader(wanted, start_ns, end_ns)
        except BagError:
            raise
        except Exception as err:
            raise bag_error(self.path, f"corrupt data while reading messages: "
                                       f"{type(err).__name__}: {err}") from err

    def _iterate_mcap(self, wanted: set[str], start_ns: int | None,
                      end_ns: int | None) -> Iterator[RawMessage]:
        types = {name: info.msgtype for name, info in self.topics.items()}

        def one_file(path: Path) -> Iterator[RawMessage]:
            with path.open("rb") as fh:
                reader = make_reader(fh, validate_crcs=True)
                summary = reader.get_summary()
                if summary is not None and summary.chunk_indexes:
                    yield from _indexed_messages(fh, summary, wanted, types, start_ns, end_ns)
                    return
                for _schema, channel, message in reader.iter_messages(
                        topics=sorted(wanted), starting_at=start_ns, ending_before=end_ns,
                        log_time_order=True):
                    topic = channel.topic
                    yield RawMessage(topic, types[topic], message.log_time,
                                     message.publish_time, message.data)

        streams = [one_file(p) for p in self._mcap_files]
        if len(streams) == 1:
            yield from streams[0]
        else:
            yield from heapq.merge(*streams, key=lambda m: m.recv_ns)

    def _iterate_anyreader(self, wanted: set[str], start_ns: int | None,
                           end_ns: int | None) -> Iterator[RawMessage]:
        reader = self._any
        assert reader is not None
        connections = [c for c in reader.connections if c.topic in wanted]
        if not connections:
            return
        for connection, timestamp, data in reader.messages(
                connections=connections, start=start_ns, stop=end_ns):
            yield RawMessage(connection.topic, connection.msgtype, timestamp, None, bytes(data))

    # decoding -------------------------------------------------------------------------------
    def decode(self, message: RawMessage) -> Any:
        """Deserialize a :class:`RawMessage` into a rosbags message object."""
        msgtype = message.msgtype
        if msgtype not in self.typestore.fielddefs:
            raise bag_error(self.path, f"unknown message type {msgtype!r}: the bag carries no "
                                       "definition for it and it is not a standard Jazzy type",
                            topic=message.topic)
        try:
            return self.typestore.deserialize_cdr(message.data, msgtype)
        except Exception as err:
            raise bag_error(self.path, f"cannot decode a {msgtype!r} message at "
                                       f"recv_ns={message.recv_ns}: {err}",
                            topic=message.topic) from err

    def decoded(self, topics: str | Iterable[str] | None = None, *,
                start_ns: int | None = None,
                end_ns: int | None = None) -> Iterator[tuple[RawMessage, Any]]:
        """``(raw, decoded)`` pairs in receive-time order."""
        wanted = self._select(topics)
        for name in sorted(wanted):
            self._require_decodable(name)
        for raw in self._iterate(wanted, start_ns, end_ns):
            yield raw, self.decode(raw)

    def _require_decodable(self, topic: str) -> None:
        msgtype = self.topics[topic].msgtype
        if msgtype not in self.typestore.fielddefs:
            raise bag_error(self.path, f"unknown message type {msgtype!r}: the bag carries no "
                                       "definition for it and it is not a standard Jazzy type",
                            topic=topic)


# ------------------------------------------------------------------------------------------
# opening


#: metadata.yaml is parsed with PyYAML's libyaml loader when available: ~10x faster than the
#: pure-Python ruamel parser (~30 ms for a bag of a dozen topics, twice per open with
#: rosbags' own parse); only plain strings and lists are read from it.
_YAML_LOADER = getattr(yaml, "CSafeLoader", yaml.SafeLoader)


def _split_order(path: Path) -> tuple[str, int, str]:
    """Sort key of a bag's storage files: ``run_2.mcap`` before ``run_10.mcap`` (the index
    ``ros2 bag record`` appends to each split file), other names by name."""
    stem, _, number = path.stem.rpartition("_")
    if stem and number.isdigit():
        return (stem, int(number), path.name)
    return (path.stem, -1, path.name)


def _storage_files(bag: Path, directory: Path) -> tuple[str | None, list[Path], dict[str, Any]]:
    """Storage id, files and parsed metadata (``{}`` if metadata.yaml is missing)."""
    meta_path = directory / "metadata.yaml"
    if meta_path.is_file():
        try:
            meta = yaml.load(meta_path.read_text("utf8"), Loader=_YAML_LOADER)  # noqa: S506
            info = meta["rosbag2_bagfile_information"]
            storage = str(info.get("storage_identifier", "")) or None
            files = [directory / str(p) for p in info.get("relative_file_paths") or []]
        except Exception as err:
            raise bag_error(bag, f"metadata.yaml is corrupt: {type(err).__name__}: "
                                 f"{err}") from err
        return storage, files, info
    mcaps = sorted(directory.glob("*.mcap"), key=_split_order)
    db3s = sorted(directory.glob("*.db3"), key=_split_order)
    if mcaps:
        return "mcap", mcaps, {}
    if db3s:
        return "sqlite3", db3s, {}
    raise bag_error(bag, "is not a rosbag2 bag: no metadata.yaml and no .mcap or .db3 file")


def open_bag(path: str | PathLike[str], *, recover: bool = True) -> Bag:
    """Open a bag for reading (directory, ``.mcap`` or ``.db3`` file).

    Raises :class:`BagError` for a missing path, a corrupt or truncated file with nothing
    recoverable, a bag without messages, or (``recover=False``) a bag that was not closed
    cleanly. With ``recover=True`` such a bag is read as far as it goes and
    :attr:`Bag.warnings` says so.
    """
    bag_path = Path(path)
    if not bag_path.exists():
        raise bag_error(bag_path, "does not exist")
    notes: list[str] = []
    if bag_path.is_dir():
        storage, files, meta = _storage_files(bag_path, bag_path)
        metadata_missing = not meta
        if metadata_missing:
            notes.append("metadata.yaml missing")
    elif bag_path.suffix == ".mcap":
        storage, files, meta, metadata_missing = "mcap", [bag_path], {}, False
    elif bag_path.suffix == ".db3":
        storage, files, meta, metadata_missing = "sqlite3", [bag_path], {}, False
    else:
        raise bag_error(bag_path, f"unrecognised bag file {bag_path.name!r} (expected a rosbag2 "
                                  "directory, a .mcap or a .db3 file)")

    for file in files:
        if not file.exists():
            raise bag_error(bag_path, f"storage file {file.name} listed in metadata.yaml is "
                                      "missing")

    if storage == "mcap" and all(f.suffix == ".mcap" for f in files):
        for file in files:
            _check_mcap_start(bag_path, file)
        no_footer = [f for f in files if not _has_footer(f)]
        if no_footer:
            notes.append(f"no MCAP footer in {', '.join(f.name for f in no_footer)}")
        if notes:
            result = _open_recovered(bag_path, files, notes, recover=recover)
        else:
            result = _open_clean(bag_path, bag_path, files, storage="mcap")
    else:
        if metadata_missing:
            if not recover:
                raise bag_error(bag_path, "was not closed cleanly (metadata.yaml missing)")
            target = files[0]
            if len(files) > 1:
                notes.append(f"only {target.name} read")
        else:
            target = bag_path
        result = _open_clean(bag_path, target, [], storage=storage or "unknown")
        if metadata_missing:
            result.clean = False
            result.warnings = (f"bag {str(bag_path)!r} was not closed cleanly "
                               f"({'; '.join(notes)}): read {result.message_count} messages",)
    if result.message_count == 0:
        result.close()
        raise bag_error(bag_path, "contains no messages")
    for text in result.warnings:
        _warnings.warn(text, stacklevel=2)
    return result


def _open_clean(bag_path: Path, target: Path, mcap_files: list[Path], *, storage: str) -> Bag:
    bag = Bag(bag_path)
    bag.storage = storage
    try:
        reader = AnyReader([target], default_typestore=get_typestore(Stores.ROS2_JAZZY))
        reader.open()
    except Exception as err:
        text = " ".join(str(a) for a in err.args) or type(err).__name__
        raise bag_error(bag_path, f"cannot read bag: {text}") from err
    bag._any = reader  # noqa: SLF001
    try:
        counts: dict[str, int] = {}
        found: dict[str, TopicSummary] = {}
        for conn in reader.connections:
            counts[conn.topic] = counts.get(conn.topic, 0) + conn.msgcount
            qos = getattr(conn.ext, "offered_qos_profiles", None)
            found.setdefault(conn.topic, TopicSummary(
                conn.topic, conn.msgtype, 0,
                reliability=(qos[0].reliability.name.lower() if qos else None),
                has_definition=_has_text(conn.msgdef)))
        bag.topics = {name: TopicSummary(info.name, info.msgtype, counts[name],
                                         info.reliability, info.has_definition)
                      for name, info in sorted(found.items())}
        bag.typestore = _typestore_of(reader.connections)
        _add_jazzy_defaults(bag.typestore, {t.msgtype for t in bag.topics.values()})
        bag.message_count = reader.message_count
        bag.start_ns = reader.start_time if bag.message_count else 0
        bag.end_ns = reader.end_time - 1 if bag.message_count else 0
        distro = getattr(reader.readers[0], "ros_distro", None)
        if distro is None and mcap_files:
            distro = _ros_distro_from_mcap(mcap_files[0])
        bag.ros_distro = distro
        bag._mcap_files = list(mcap_files)  # noqa: SLF001
        if storage == "mcap" and not mcap_files:
            bag._mcap_files = _mcap_files_of(target)  # noqa: SLF001
    except BagError:
        bag.close()
        raise
    except Exception as err:
        bag.close()
        raise bag_error(bag_path, f"cannot read bag: {type(err).__name__}: {err}") from err
    return bag


def _mcap_files_of(target: Path) -> list[Path]:
    if target.is_file():
        return [target] if target.suffix == ".mcap" else []
    _storage, files, _meta = _storage_files(target, target)
    return [f for f in files if f.suffix == ".mcap"]


def _open_recovered(bag_path: Path, files: list[Path], notes: list[str], *,
                    recover: bool) -> Bag:
    what = "; ".join(notes)
    if not recover:
        raise bag_error(bag_path, f"was not closed cleanly ({what}); open with recover=True "
                                  "to read what it holds")
    bag = Bag(bag_path)
    bag.clean = False
    schemas_text: dict[str, tuple[str, str]] = {}
    messages: list[RawMessage] = []
    topics: dict[str, dict[str, Any]] = {}
    stops: list[str] = []
    for file in files:
        part = _read_sequentially(bag_path, file)
        if part.ros_distro and bag.ros_distro is None:
            bag.ros_distro = part.ros_distro
        if part.stop_reason and not part.complete:
            stops.append(f"{file.name}: {part.stop_reason}")
        channel_type: dict[int, tuple[str, str]] = {}
        for channel in part.channels.values():
            schema = part.schemas.get(channel.schema_id)
            msgtype = schema.name if schema is not None else ""
            if schema is not None and schema.data.strip():
                schemas_text.setdefault(msgtype, (schema.encoding, schema.data.decode()))
            channel_type[channel.id] = (channel.topic, msgtype)
            entry = topics.setdefault(channel.topic, {
                "msgtype": msgtype, "count": 0,
                "reliability": _reliability(channel.metadata.get("offered_qos_profiles")),
                "has_definition": bool(schema is not None and schema.data.strip())})
            if not entry["msgtype"]:
                entry["msgtype"] = msgtype
        for message in part.messages:
            if message.channel_id not in channel_type:
                continue  # its channel record was lost with the truncated part
            topic, msgtype = channel_type[message.channel_id]
            topics[topic]["count"] += 1
            messages.append(RawMessage(topic, msgtype, message.log_time, message.publish_time,
                                       message.data))
    if not messages:
        detail = f" ({'; '.join(stops)})" if stops else ""
        raise bag_error(bag_path, f"is truncated or corrupt ({what}) and no complete message "
                                  f"could be recovered{detail}")
    messages.sort(key=lambda m: m.recv_ns)  # stable: file order among equal stamps
    store = get_typestore(Stores.EMPTY)
    types: dict[str, Any] = {}
    for msgtype, (encoding, text) in schemas_text.items():
        try:
            types.update(_types_from_definition(msgtype, encoding, text))
        except Exception as err:  # noqa: BLE001 - type stays undecodable, reported on use
            stops.append(f"definition of {msgtype} unreadable: {err}")
    store.register(types)
    _add_jazzy_defaults(store, {t["msgtype"] for t in topics.values()})
    bag.typestore = store
    bag.topics = {name: TopicSummary(name, t["msgtype"], t["count"], t["reliability"],
                                     t["has_definition"])
                  for name, t in sorted(topics.items())}
    bag._recovered = messages  # noqa: SLF001
    bag.message_count = len(messages)
    bag.start_ns = messages[0].recv_ns
    bag.end_ns = messages[-1].recv_ns
    bag.warnings = (f"bag {str(bag_path)!r} was not closed cleanly ({what}): recovered "
                    f"{len(messages)} messages",)
    return bag


# ------------------------------------------------------------------------------------------
# mocap


_POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
_TRANSFORM_STAMPED = "geometry_msgs/msg/TransformStamped"
_TF_MESSAGE = "tf2_msgs/msg/TFMessage"
_RIGID_BODIES = "mocap4r2_msgs/msg/RigidBodies"


@dataclass(frozen=True)
class MocapSource:
    """Where a segment's pose comes from.

    ``topic``: a ``geometry_msgs/PoseStamped`` topic (one rigid body), a
    ``geometry_msgs/TransformStamped`` topic, ``/tf``-like ``tf2_msgs/TFMessage`` or a
    ``mocap4r2_msgs/RigidBodies`` topic. ``frame``: the ``child_frame_id`` (transforms, required
    for TFMessage, optional filter for TransformStamped) or the ``rigid_body_name``
    (RigidBodies, required). Ignored for PoseStamped.
    """

    topic: str
    frame: str | None = None


@dataclass(frozen=True)
class MocapSeries:
    """Segment poses aligned by header stamp.

    Rows are the sorted union of the header stamps seen for any segment (so frames whose
    segments arrive at different stamps stay separate rows). For segment ``s``:

    - ``poses[s]``: ``(N, 4, 4)`` homogeneous transforms, position in m, rotation from the
      normalised quaternion;
    - ``valid[s]``: ``(N,)`` bool, True where the segment has a sample at that stamp;
    - ``recv[s]``: ``(N,)`` receive times in s.

    Missing samples contain no NaN: they hold the segment's previous valid sample (its first
    valid one before that), with ``valid`` False; always consult ``valid`` (or
    :meth:`complete`). ``stamps`` are the row stamps in s (``stamp_ns`` exact), ``recv_time``
    the latest receive time among the valid samples of each row. A header stamp of zero is
    replaced by the receive time. Samples with a non-finite position or a zero / non-finite
    quaternion are dropped (counted in ``rejected``); repeated stamps keep the first sample
    (counted in ``duplicates``).
    """

    segments: tuple[str, ...]
    stamp_ns: np.ndarray
    stamps: np.ndarray
    recv_time: np.ndarray
    poses: dict[str, np.ndarray]
    valid: dict[str, np.ndarray]
    recv: dict[str, np.ndarray]
    sources: dict[str, MocapSource]
    duplicates: dict[str, int]
    rejected: dict[str, int]
    warnings: tuple[str, ...] = ()

    def __len__(self) -> int:
        return int(self.stamp_ns.shape[0])

    def complete(self) -> np.ndarray:
        """``(N,)`` bool: rows where every segment is valid."""
        mask = np.ones(len(self), dtype=bool)
        for name in self.segments:
            mask &= self.valid[name]
        return mask


def _as_source(segment: str, spec: object) -> MocapSource:
    if isinstance(spec, MocapSource):
        return spec
    if isinstance(spec, str):
        return MocapSource(spec)
    if isinstance(spec, Mapping):
        unknown = set(spec) - {"topic", "frame"}
        if "topic" not in spec or unknown:
            msg = (f"mapping[{segment!r}]: expected keys 'topic' and optional 'frame', got "
                   f"{sorted(spec)}")
            raise BagError(msg)
        return MocapSource(str(spec["topic"]), None if spec.get("frame") is None
                           else str(spec["frame"]))
    if isinstance(spec, tuple | list) and len(spec) in (1, 2):
        return MocapSource(str(spec[0]), None if len(spec) == 1 or spec[1] is None
                           else str(spec[1]))
    msg = (f"mapping[{segment!r}]: expected a topic string, (topic, frame), a mapping or "
           f"MocapSource, got {spec!r}")
    raise BagError(msg)


def _strip(frame: str) -> str:
    return frame[1:] if frame.startswith("/") else frame


def _stamp_ns(header: Any) -> int:
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def _pose_values(p: Any, q: Any) -> tuple[float, ...]:
    """``(x, y, z, qx, qy, qz, qw)`` of a decoded position and orientation."""
    return (float(p.x), float(p.y), float(p.z), float(q.x), float(q.y), float(q.z), float(q.w))


#: The message types a PoseStamped is made of; the struct decoder below assumes their
#: standard Jazzy definitions.
_POSE_STAMPED_PARTS = (_POSE_STAMPED, "std_msgs/msg/Header", "builtin_interfaces/msg/Time",
                       "geometry_msgs/msg/Pose", "geometry_msgs/msg/Point",
                       "geometry_msgs/msg/Quaternion")


def _is_standard_pose_stamped(store: Typestore) -> bool:
    """True when the bag's definitions of PoseStamped and its parts are Jazzy's (a bag could
    carry its own definition under the same name: then only the generic decoder is right)."""
    return _has_standard_definition(store, _POSE_STAMPED)


def _pose_stamped_values(data: bytes) -> tuple[int, tuple[float, ...]] | None:
    """``(stamp_ns, (x, y, z, qx, qy, qz, qw))`` of a CDR-encoded PoseStamped, or None when the
    bytes are not plain CDR of that layout (the generic decoder then decides, and reports).

    Layout after the 4-byte encapsulation header (offsets relative to its end): ``int32 sec``,
    ``uint32 nanosec``, ``uint32`` length of ``frame_id`` including its NUL, the characters,
    padding to 8, then seven ``float64`` (position, orientation). Up to 3 trailing padding bytes
    are accepted, as the generic decoder does. Numbers are the same IEEE doubles it returns.
    """
    size = len(data)
    if size < 16 or data[0] != 0 or data[1] > 1:        # CDR_BE = 00 00, CDR_LE = 00 01
        return None
    order = "<" if data[1] == 1 else ">"
    sec, nanosec, length = struct.unpack_from(order + "iII", data, 4)
    start = 4 + ((12 + length + 7) & ~7)
    if length == 0 or not start + 56 <= size <= start + 59 or data[15 + length] != 0:
        return None
    try:
        data[16:15 + length].decode()                   # frame_id must be valid UTF-8
    except UnicodeDecodeError:
        return None
    return sec * 1_000_000_000 + nanosec, struct.unpack_from(order + "7d", data, start)


#: The other message types with a struct decoder, and the types each is made of (decoded
#: with ``struct`` only when the bag's definitions of all of them are Jazzy's).
_JOINT_STATE = "sensor_msgs/msg/JointState"
_FLOAT64_MULTI_ARRAY = "std_msgs/msg/Float64MultiArray"
_STRUCT_DECODED_PARTS = {
    _POSE_STAMPED: _POSE_STAMPED_PARTS,
    _JOINT_STATE: (_JOINT_STATE, "std_msgs/msg/Header", "builtin_interfaces/msg/Time"),
    _FLOAT64_MULTI_ARRAY: (_FLOAT64_MULTI_ARRAY, "std_msgs/msg/MultiArrayLayout",
                           "std_msgs/msg/MultiArrayDimension"),
}


def _has_standard_definition(store: Typestore, msgtype: str) -> bool:
    """True when ``msgtype`` has a struct decoder here (PoseStamped, JointState,
    Float64MultiArray) and ``store`` defines it and its parts exactly as Jazzy does."""
    parts = _STRUCT_DECODED_PARTS.get(msgtype)
    if parts is None:
        return False
    jazzy = get_typestore(Stores.ROS2_JAZZY).fielddefs
    return all(store.fielddefs.get(name) == jazzy[name] for name in parts)


_U32 = {"<": struct.Struct("<I").unpack_from, ">": struct.Struct(">I").unpack_from}
_STAMP_AND_LENGTH = {"<": struct.Struct("<iII").unpack_from,
                     ">": struct.Struct(">iII").unpack_from}
_F64 = {"<": np.dtype("<f8"), ">": np.dtype(">f8")}


def _cdr_order(data: bytes) -> str | None:
    """``"<"``/``">"`` for plain little/big-endian CDR (encapsulation 00 01 / 00 00)."""
    if len(data) < 8 or data[0] != 0 or data[1] > 1:
        return None
    return "<" if data[1] == 1 else ">"


def _cdr_string(data: bytes, pos: int, order: str) -> tuple[str, int]:
    """The string whose 4-aligned length field is at or after ``pos`` (offsets count from the
    start of ``data``; CDR alignment from the end of the 4-byte encapsulation header) and the
    position after it. Raises ValueError/struct.error/UnicodeDecodeError on bad data, as the
    generic decoder would refuse it."""
    pos = (pos + 3) & ~3                                  # 4 is aligned like the header end
    (length,) = _U32[order](data, pos)
    end = pos + 4 + length
    if length < 1 or end > len(data) or data[end - 1] != 0:
        raise ValueError("bad string")
    return data[pos + 4:end - 1].decode(), end


def _cdr_doubles(data: bytes, pos: int, order: str) -> tuple[np.ndarray, int]:
    """A ``sequence<float64>`` whose count is at or after ``pos``: native float64 array (the
    same IEEE values the generic decoder returns) and the position after it."""
    pos = (pos + 3) & ~3
    (count,) = _U32[order](data, pos)
    pos += 4
    if count:
        pos = 4 + ((pos - 4 + 7) & ~7)                    # doubles aligned to 8 after the header
    end = pos + 8 * count
    if end > len(data):
        raise ValueError("sequence runs past the message")
    values = np.frombuffer(data, dtype=_F64[order], count=count, offset=pos)
    return values.astype(np.float64, copy=False), end


def _joint_state_values(data: bytes) -> tuple[int, tuple[str, ...], np.ndarray, np.ndarray,
                                                np.ndarray] | None:
    """``(stamp_ns, names, position, velocity, effort)`` of a CDR-encoded
    ``sensor_msgs/msg/JointState`` in the standard Jazzy layout, or None when the bytes are
    not plain CDR of that layout (the generic decoder then decides, and reports). The arrays
    are float64 with the same values the generic decoder gives; up to 3 trailing padding bytes
    are accepted, as it does."""
    order = _cdr_order(data)
    if order is None:
        return None
    try:
        sec, nanosec, _length = _STAMP_AND_LENGTH[order](data, 4)
        _frame, pos = _cdr_string(data, 12, order)
        pos = (pos + 3) & ~3
        (count,) = _U32[order](data, pos)
        pos += 4
        if pos + 5 * count > len(data):
            return None
        names = []
        for _ in range(count):
            name, pos = _cdr_string(data, pos, order)
            names.append(name)
        position, pos = _cdr_doubles(data, pos, order)
        velocity, pos = _cdr_doubles(data, pos, order)
        effort, pos = _cdr_doubles(data, pos, order)
    except (ValueError, struct.error, UnicodeDecodeError):
        return None
    if len(data) - pos > 3:
        return None
    return sec * 1_000_000_000 + nanosec, tuple(names), position, velocity, effort


def _float64_multi_array_data(data: bytes) -> np.ndarray | None:
    """``data`` of a CDR-encoded ``std_msgs/msg/Float64MultiArray`` in the standard Jazzy
    layout (float64, the generic decoder's values), or None when the bytes are not plain CDR
    of that layout. The layout (dimension labels, sizes, strides, data offset) is checked,
    not returned."""
    order = _cdr_order(data)
    if order is None:
        return None
    try:
        (dims,) = _U32[order](data, 4)
        pos = 8
        if pos + dims > len(data):
            return None
        for _ in range(dims):
            _label, pos = _cdr_string(data, pos, order)
            pos = ((pos + 3) & ~3) + 8                    # uint32 size, uint32 stride
        pos = ((pos + 3) & ~3) + 4                        # uint32 data_offset
        values, pos = _cdr_doubles(data, pos, order)
    except (ValueError, struct.error, UnicodeDecodeError):
        return None
    if len(data) - pos > 3 or pos > len(data):
        return None
    return values


def _quaternions_to_matrices(q: np.ndarray) -> np.ndarray:
    """``(N, 4)`` unit quaternions ``(x, y, z, w)`` -> ``(N, 3, 3)`` rotation matrices."""
    x, y, z, w = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    out = np.empty((q.shape[0], 3, 3))
    out[:, 0, 0] = 1.0 - 2.0 * (y * y + z * z)
    out[:, 0, 1] = 2.0 * (x * y - z * w)
    out[:, 0, 2] = 2.0 * (x * z + y * w)
    out[:, 1, 0] = 2.0 * (x * y + z * w)
    out[:, 1, 1] = 1.0 - 2.0 * (x * x + z * z)
    out[:, 1, 2] = 2.0 * (y * z - x * w)
    out[:, 2, 0] = 2.0 * (x * z - y * w)
    out[:, 2, 1] = 2.0 * (y * z + x * w)
    out[:, 2, 2] = 1.0 - 2.0 * (x * x + y * y)
    return out


def read_mocap(path: str | PathLike[str], mapping: Mapping[str, object], *,
               recover: bool = True) -> MocapSeries:
    """Read segment poses from a bag.

    ``mapping``: segment name -> topic (``"/vrpn_mocap/seg1/pose"``), ``(topic, frame)``,
    ``{"topic": ..., "frame": ...}`` or :class:`MocapSource`. Topic types may differ between
    segments. Raises :class:`BagError` for a missing topic, an unsupported type, a missing
    ``frame`` where one is needed, or a segment without any usable sample.
    """
    if not mapping:
        raise bag_error(path, "read_mocap: the segment mapping is empty")
    sources = {str(seg): _as_source(str(seg), spec) for seg, spec in mapping.items()}
    with open_bag(path, recover=recover) as bag:
        return mocap_from_bag(bag, sources)


def mocap_from_bag(bag: Bag, mapping: Mapping[str, object], *, also: Iterable[str] = (),
                   visit: Callable[[RawMessage], None] | None = None) -> MocapSeries:
    """:func:`read_mocap` on an open :class:`Bag` (e.g. to read other topics of the same bag
    without opening it twice).

    ``also``: other topics read in the same pass over the bag (one read of the MCAP chunks
    instead of two): each of their messages is handed to ``visit(raw)`` in receive-time order,
    interleaved with the mocap messages as stored. A topic of ``also`` must be in the bag and
    decodable (:class:`BagError` otherwise, before any message is read); an exception raised
    by ``visit`` ends the pass and propagates."""
    if not mapping:
        raise bag_error(bag.path, "read_mocap: the segment mapping is empty")
    sources = {str(seg): _as_source(str(seg), spec) for seg, spec in mapping.items()}
    bag_warnings = bag.warnings
    by_topic: dict[str, list[str]] = {}
    for seg, src in sources.items():
        if src.topic not in bag.topics:
            available = ", ".join(sorted(bag.topics)) or "none"
            raise bag_error(bag.path, f"segment {seg!r}: topic not in bag (topics: "
                                      f"{available})", topic=src.topic)
        msgtype = bag.topics[src.topic].msgtype
        if msgtype not in (_POSE_STAMPED, _TRANSFORM_STAMPED, _TF_MESSAGE, _RIGID_BODIES):
            raise bag_error(bag.path, f"segment {seg!r}: unsupported pose type {msgtype!r} "
                                      f"(expected PoseStamped, TransformStamped, TFMessage "
                                      f"or mocap4r2 RigidBodies)", topic=src.topic)
        if msgtype in (_TF_MESSAGE, _RIGID_BODIES) and not src.frame:
            what = "child frame" if msgtype == _TF_MESSAGE else "rigid body name"
            raise bag_error(bag.path, f"segment {seg!r}: a {what} ('frame') is needed for "
                                      f"{msgtype}", topic=src.topic)
        by_topic.setdefault(src.topic, []).append(seg)

    samples: dict[str, dict[int, tuple[int, tuple[float, ...]]]] = {s: {} for s in sources}
    duplicates = dict.fromkeys(sources, 0)
    seen_names: dict[str, set[str]] = {t: set() for t in by_topic}

    def put(seg: str, stamp: int, recv: int, pose: tuple[float, ...]) -> None:
        if stamp == 0:
            stamp = recv
        store = samples[seg]
        if stamp in store:
            duplicates[seg] += 1
            return
        store[stamp] = (recv, pose)

    others = set(also)
    if others and visit is None:
        raise BagError("mocap_from_bag: 'also' needs a 'visit' callable")
    for name in sorted(by_topic):
        bag._require_decodable(name)  # noqa: SLF001
    for name in sorted(bag._select(others)):  # noqa: SLF001 - unknown topic: BagError
        bag._require_decodable(name)  # noqa: SLF001
    fast_pose = _is_standard_pose_stamped(bag.typestore)
    for raw in bag.messages(others.union(by_topic)):
        if raw.topic in others:
            visit(raw)
            if raw.topic not in by_topic:
                continue
        segs = by_topic[raw.topic]
        msgtype = raw.msgtype
        if msgtype == _POSE_STAMPED:
            values = _pose_stamped_values(raw.data) if fast_pose else None
            if values is None:
                msg = bag.decode(raw)
                values = (_stamp_ns(msg.header),
                          _pose_values(msg.pose.position, msg.pose.orientation))
            for seg in segs:
                put(seg, values[0], raw.recv_ns, values[1])
            continue
        msg = bag.decode(raw)
        if msgtype == _TRANSFORM_STAMPED:
            child = _strip(msg.child_frame_id)
            seen_names[raw.topic].add(child)
            for seg in segs:
                frame = sources[seg].frame
                if frame is None or _strip(frame) == child:
                    put(seg, _stamp_ns(msg.header), raw.recv_ns,
                        _pose_values(msg.transform.translation, msg.transform.rotation))
        elif msgtype == _TF_MESSAGE:
            for tf in msg.transforms:
                child = _strip(tf.child_frame_id)
                seen_names[raw.topic].add(child)
                for seg in segs:
                    if _strip(sources[seg].frame or "") == child:
                        put(seg, _stamp_ns(tf.header), raw.recv_ns,
                            _pose_values(tf.transform.translation, tf.transform.rotation))
        else:  # RigidBodies
            stamp = _stamp_ns(msg.header)
            for body in msg.rigidbodies:
                name = str(body.rigid_body_name)
                seen_names[raw.topic].add(name)
                for seg in segs:
                    if sources[seg].frame == name:
                        put(seg, stamp, raw.recv_ns,
                            _pose_values(body.pose.position, body.pose.orientation))

    return _assemble(bag.path, sources, samples, duplicates, seen_names, bag_warnings)


def _assemble(bag_path: Path, sources: dict[str, MocapSource],
              samples: dict[str, dict[int, tuple[int, tuple[float, ...]]]],
              duplicates: dict[str, int], seen_names: dict[str, set[str]],
              bag_warnings: tuple[str, ...]) -> MocapSeries:
    per_seg: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
    rejected: dict[str, int] = {}
    for seg, store in samples.items():
        stamps = np.fromiter(store.keys(), dtype=np.int64, count=len(store))
        recvs = np.fromiter((v[0] for v in store.values()), dtype=np.int64, count=len(store))
        vals = np.array([v[1] for v in store.values()], dtype=float).reshape(-1, 7)
        norms = np.linalg.norm(vals[:, 3:], axis=1)
        ok = np.isfinite(vals).all(axis=1) & np.isfinite(norms) & (norms > 1e-9)
        rejected[seg] = int((~ok).sum())
        if not ok.any():
            src = sources[seg]
            names = sorted(seen_names.get(src.topic, ()))
            hint = f"; names seen: {', '.join(names[:10])}" if names else ""
            frame = f" (frame {src.frame!r})" if src.frame else ""
            reason = "no usable sample" if store else "no sample"
            raise bag_error(bag_path, f"segment {seg!r}{frame}: {reason}{hint}",
                            topic=src.topic)
        order = np.argsort(stamps[ok], kind="stable")
        vals = vals[ok][order]
        vals[:, 3:] /= norms[ok][order][:, None]
        per_seg[seg] = (stamps[ok][order], recvs[ok][order], vals)

    row_stamps = np.unique(np.concatenate([v[0] for v in per_seg.values()]))
    n = row_stamps.shape[0]
    poses: dict[str, np.ndarray] = {}
    valid: dict[str, np.ndarray] = {}
    recv: dict[str, np.ndarray] = {}
    recv_row = np.zeros(n, dtype=np.int64)
    for seg, (stamps, recvs, vals) in per_seg.items():
        rows = np.searchsorted(row_stamps, stamps)
        mask = np.zeros(n, dtype=bool)
        mask[rows] = True
        # index of the sample to show in each row: the last valid one at or before it
        src_idx = np.cumsum(mask) - 1
        src_idx[src_idx < 0] = 0
        transforms = np.zeros((stamps.shape[0], 4, 4))
        transforms[:, :3, :3] = _quaternions_to_matrices(vals[:, 3:])
        transforms[:, :3, 3] = vals[:, :3]
        transforms[:, 3, 3] = 1.0
        poses[seg] = transforms[src_idx]
        valid[seg] = mask
        seg_recv = recvs[src_idx]
        recv[seg] = seg_recv * 1e-9
        recv_row = np.where(mask, np.maximum(recv_row, seg_recv), recv_row)
    notes = list(bag_warnings)
    for seg in sources:
        if rejected[seg]:
            notes.append(f"segment {seg!r}: {rejected[seg]} samples with non-finite or zero "
                         "pose dropped")
    return MocapSeries(
        segments=tuple(sources),
        stamp_ns=row_stamps,
        stamps=row_stamps * 1e-9,
        recv_time=recv_row * 1e-9,
        poses=poses,
        valid=valid,
        recv=recv,
        sources=dict(sources),
        duplicates=duplicates,
        rejected=rejected,
        warnings=tuple(notes),
    )

