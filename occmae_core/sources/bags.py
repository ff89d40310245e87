"""Bags: rosbag2 folders, bare ``.mcap`` and ``.db3`` files, ROS 1 ``.bag`` files (rosbags), and MCAP files
with the ros1 profile or with schemas rosbags cannot parse (the ``mcap`` library).

A bag is opened once as a :class:`Bag`; it lists its topics with the counts the bag declares, picks the
PointCloud2 topic, and yields raw messages or decoded :class:`~occmae_core.sources.frame.Frame` records. It never
yields zero messages silently: a bag folder that yields nothing while its storage files hold messages is read
through the storage files, and a read that ends short of the declared count raises :class:`BagReadError`.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterator, Protocol, Sequence

from occmae_core.pointcloud2 import PointCloudLayoutError, decode
from occmae_core.sources.frame import Frame, FrameOrigin
from occmae_core.sources.mcap_index import IndexedMcap
from occmae_core.sources.decoding import (POINTCLOUD2_TYPES, BagReadError, MessageDecoder, TopicInfo, decompressed,
                                          ros2_type_name)
from occmae_core.sources.salvage import SalvagedFile
from occmae_core.sources.wire import WireFormatError, parse_cdr_pointcloud2, parse_ros1_pointcloud2

log = logging.getLogger(__name__)

TF_TYPES = ("tf2_msgs/msg/TFMessage", "tf2_msgs/TFMessage")
ODOMETRY_TYPES = ("nav_msgs/msg/Odometry", "nav_msgs/Odometry")
STORAGE_SUFFIXES = (".mcap", ".db3")


class _Backend(Protocol):
    def topics(self) -> list[TopicInfo]: ...
    def messages(self, topics: list[str], raw: bool = False) -> Iterator[tuple[str, int, Any]]: ...
    def close(self) -> None: ...


def stamp_ns(header: Any) -> int:
    """Header stamp in nanoseconds, for ROS 2 (sec, nanosec) and ROS 1 (secs, nsecs or genpy Time) headers."""
    st = header.stamp
    if hasattr(st, "nanosec"):
        return int(st.sec) * 1_000_000_000 + int(st.nanosec)
    if hasattr(st, "to_nsec"):
        return int(st.to_nsec())
    if hasattr(st, "nsecs"):
        return int(st.secs) * 1_000_000_000 + int(st.nsecs)
    return int(st)


class _RosbagsBackend:
    """rosbags' AnyReader over one rosbag2 folder, one storage file, or one ROS 1 bag.

    PointCloud2 messages are parsed zero-copy (:mod:`occmae_core.sources.wire`); every other type is
    deserialized by rosbags.
    """

    def __init__(self, paths: list[Path]):
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore

        # Storage files (.db3 in particular) often carry no message definitions; the Jazzy store fills in.
        self.path = paths[0]
        self._reader = AnyReader(paths, default_typestore=get_typestore(Stores.ROS2_JAZZY))
        self._reader.open()

    def topics(self) -> list[TopicInfo]:
        merged: dict[str, TopicInfo] = {}
        for c in self._reader.connections:
            old = merged.get(c.topic)
            merged[c.topic] = TopicInfo(c.topic, c.msgtype, c.msgcount + (old.count if old else 0))
        return list(merged.values())

    def messages(self, topics: list[str], raw: bool = False) -> Iterator[tuple[str, int, Any]]:
        conns = [c for c in self._reader.connections if c.topic in topics]
        if not conns:
            return
        cloud_parser = parse_cdr_pointcloud2 if self._reader.is2 else parse_ros1_pointcloud2
        try:
            for conn, log_time, data in self._reader.messages(connections=conns):
                if raw:
                    yield conn.topic, int(log_time), data
                elif conn.msgtype in POINTCLOUD2_TYPES:
                    yield conn.topic, int(log_time), cloud_parser(decompressed(data))
                else:
                    try:
                        msg = self._reader.deserialize(decompressed(data), conn.msgtype)
                    except Exception as exc:  # rosbags: KeyError for unknown types, its own errors for bad CDR
                        raise BagReadError(f"{self.path}: cannot deserialize {conn.msgtype} on {conn.topic} "
                                           f"({type(exc).__name__}: {exc}); the bag carries no usable "
                                           "definition for it") from exc
                    yield conn.topic, int(log_time), msg
        except (BagReadError, WireFormatError):
            raise
        except Exception as exc:  # rosbags raises its own types for damaged storage
            raise BagReadError(f"{self.path}: cannot read messages ({type(exc).__name__}: {exc})") from exc

    def close(self) -> None:
        self._reader.close()


class _McapBackend:
    """The ``mcap`` library on one MCAP file, ros1 or ros2 profile.

    It reads raw messages faster than rosbags does, parses PointCloud2 zero-copy, and decodes other types lazily
    per topic (mcap_ros1 / mcap_ros2), so that one unparsable schema (service events, say) does not make the
    other topics unreadable.
    """

    def __init__(self, path: Path):
        from mcap.reader import make_reader

        self.path = path
        self._file = open(path, "rb")
        try:
            self._reader = make_reader(self._file)
            profile = self._reader.get_header().profile
            self._summary = self._reader.get_summary()
        except Exception as exc:  # the mcap library raises its own types for bad magic, records and truncation
            self._file.close()
            raise BagReadError(f"{path}: not a readable MCAP file ({type(exc).__name__}: {exc})") from exc
        self._decode = MessageDecoder(path, profile)
        if self._summary is None:
            self._file.close()
            raise BagReadError(f"{path}: MCAP file has no summary section (unfinished recording?)")

    def _msgtype(self, schema_id: int) -> str:
        schema = self._summary.schemas.get(schema_id)
        return ros2_type_name(schema.name if schema else "")

    def topics(self) -> list[TopicInfo]:
        s = self._summary
        counts = s.statistics.channel_message_counts if s.statistics else {}
        merged: dict[str, TopicInfo] = {}
        for cid, ch in s.channels.items():
            old = merged.get(ch.topic)
            merged[ch.topic] = TopicInfo(ch.topic, self._msgtype(ch.schema_id),
                                         counts.get(cid, 0) + (old.count if old else 0))
        return list(merged.values())

    def _raw_messages(self, topics: list[str]) -> Iterator[tuple[Any, int, Any]]:
        """(channel, log time, payload): zero-copy views for indexed uncompressed files, else the library's."""
        channels = self._summary.channels
        indexed = IndexedMcap(self.path, self._summary)
        try:
            if indexed.usable:
                ids = {cid for cid, ch in channels.items() if ch.topic in topics}
                for cid, log_time, data in indexed.messages(ids):
                    yield channels[cid], log_time, data
                return
        finally:
            indexed.close()
        for _, channel, message in self._reader.iter_messages(topics=topics, log_time_order=True):
            yield channel, message.log_time, message.data

    def messages(self, topics: list[str], raw: bool = False) -> Iterator[tuple[str, int, Any]]:
        schemas = self._summary.schemas
        try:
            for channel, log_time, data in self._raw_messages(topics):
                if raw:
                    yield channel.topic, int(log_time), data
                    continue
                schema = schemas.get(channel.schema_id)
                yield channel.topic, int(log_time), self._decode(channel.id, channel.topic, schema.name if schema
                                                                 else "", schema, data, channel.message_encoding)
        except (WireFormatError, BagReadError):
            raise
        except Exception as exc:  # truncated chunks and bad records surface as assorted mcap exceptions
            raise BagReadError(f"{self.path}: cannot read messages ({type(exc).__name__}: {exc})") from exc

    def close(self) -> None:
        self._file.close()


class _FolderBackend:
    """A rosbag2 folder. When every storage file is plain MCAP, topics and declared counts come from
    metadata.yaml and messages from the files through :class:`_McapBackend`; otherwise rosbags reads it all."""

    def __init__(self, folder: Path):
        meta = _metadata(folder)
        files = _storage_files(folder, meta)
        self._fast = None
        self._rosbags = None
        if not meta.get("compression_mode") and files and all(f.suffix == ".mcap" for f in files):
            self._fast = _MultiFileBackend(files)
            self._topics = [TopicInfo(t["topic_metadata"]["name"], t["topic_metadata"]["type"], int(t["message_count"]))
                            for t in meta.get("topics_with_message_count") or []]
        else:
            self._rosbags = _RosbagsBackend([folder])
            self._topics = self._rosbags.topics()

    def topics(self) -> list[TopicInfo]:
        return list(self._topics)

    def messages(self, topics: list[str], raw: bool = False) -> Iterator[tuple[str, int, Any]]:
        return (self._fast or self._rosbags).messages(topics, raw)

    def close(self) -> None:
        for b in (self._fast, self._rosbags):
            if b is not None:
                b.close()


def is_storage_file(path: Path) -> bool:
    """True for a rosbag2 storage file: .mcap or .db3, or either one zstd-compressed (rosbag2's file mode)."""
    return path.suffix in STORAGE_SUFFIXES or (path.suffix == ".zstd" and Path(path.stem).suffix in STORAGE_SUFFIXES)


def is_bag(path: Path) -> bool:
    """True for a rosbag2 folder, a storage file (:func:`is_storage_file`) or a ROS 1 .bag file."""
    return (path.is_dir() and (path / "metadata.yaml").exists()) or path.suffix == ".bag" or \
        (not path.is_dir() and is_storage_file(path))


def _metadata(folder: Path) -> dict:
    """The ``rosbag2_bagfile_information`` mapping of a folder's metadata.yaml."""
    import yaml

    loader = getattr(yaml, "CSafeLoader", yaml.SafeLoader)  # the C loader is five times faster
    path = folder / "metadata.yaml"
    try:
        meta = yaml.load(path.read_text(), Loader=loader) or {}
    except yaml.YAMLError as exc:
        raise BagReadError(f"{path}: not valid YAML ({exc})") from exc
    return meta.get("rosbag2_bagfile_information") or {}


def _storage_files(folder: Path, meta: dict | None = None) -> list[Path]:
    """Storage files of a bag folder in split order: those metadata.yaml lists that exist, else every .mcap and
    .db3 file in the folder (bag_2 before bag_10)."""
    meta = _metadata(folder) if meta is None else meta
    listed = [folder / f for f in meta.get("relative_file_paths") or []]
    listed = [p for p in listed if is_storage_file(p) and p.exists()]
    if listed:
        return listed

    def key(p: Path) -> tuple:
        stem, _, num = p.name.split(".")[0].rpartition("_")
        return (stem, int(num)) if num.isdigit() else (p.name, -1)
    return sorted((p for p in folder.iterdir() if is_storage_file(p)), key=key)


def _open_file(path: Path) -> _Backend:
    """A backend for one bag file (not a folder)."""
    if path.suffix == ".mcap":
        return _McapBackend(path)
    if path.suffix == ".zstd":  # a file-compressed storage file read without its metadata.yaml
        backend = SalvagedFile(path)
        if backend.problems:
            backend.close()
            raise BagReadError(f"{path}: {'; '.join(backend.problems)}")
        return backend
    try:
        return _RosbagsBackend([path])
    except Exception as exc:
        raise BagReadError(f"{path}: cannot open bag ({type(exc).__name__}: {exc})") from exc


class Bag:
    """One bag (folder or file) opened for reading.

    Args:
        path: a rosbag2 folder, or an .mcap, .db3 (either may be .zstd-compressed) or ROS 1 .bag file.
        salvage: read it through the salvaging readers (:mod:`occmae_core.sources.salvage`): what is still whole
            of a damaged bag, with ``problems`` saying what is not; the counts are those of the readable messages.
    """

    def __init__(self, path: str | Path, salvage: bool = False):
        self.path = Path(path)
        if not self.path.exists():
            raise BagReadError(f"{self.path}: no such file or folder")
        self._fallback_files: list[Path] = []
        #: what the salvaging readers found damaged (always empty without ``salvage``)
        self.problems: list[str] = []
        #: what they found wrong that loses no message (an unreadable metadata.yaml beside whole storage files)
        self.notes: list[str] = []
        if salvage:
            self._backend = self._open_salvaged()
        elif self.path.is_dir():
            self._backend = self._open_folder()
        else:
            self._backend = _open_file(self.path)
        self._topics = self._backend.topics()

    def _open_salvaged(self) -> _Backend:
        if not self.path.is_dir():
            if self.path.suffix == ".bag":  # ROS 1 bags have no salvaging reader: whole or refused
                return _open_file(self.path)
            backend = SalvagedFile(self.path)
            self.problems = backend.problems
            return backend
        meta: dict = {}
        try:
            meta = _metadata(self.path)
        except BagReadError as exc:
            self.notes.append(str(exc).replace(f"{self.path}/", "") + "; its storage files are read directly")
        missing = [f for f in meta.get("relative_file_paths") or [] if not (self.path / f).exists()]
        self.problems.extend(f"metadata.yaml lists {f}, which is missing" for f in missing)
        files = _storage_files(self.path, meta)
        if not files:
            self.problems.append("the folder holds no .mcap or .db3 storage file")
        backends = [SalvagedFile(f) for f in files]
        self.problems.extend(f"{b.path.name}: {p}" for b in backends for p in b.problems)
        return _MultiFileBackend(files, backends)

    def _open_folder(self) -> _Backend:
        try:
            files = _storage_files(self.path)
        except BagReadError:  # an unreadable metadata.yaml: the storage files may still be whole
            files = _storage_files(self.path, {})
        try:
            return _FolderBackend(self.path)
        except Exception as exc:
            if not files:
                raise BagReadError(f"{self.path}: cannot open bag folder ({type(exc).__name__}: {exc}) "
                                   "and it holds no .mcap or .db3 storage files") from exc
            log.warning("%s: cannot open as a bag folder (%s); reading its storage files %s directly",
                        self.path, exc, [f.name for f in files])
            self._fallback_files = files
            return _MultiFileBackend(files)

    def close(self) -> None:
        self._backend.close()

    def __enter__(self) -> "Bag":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def topics(self) -> list[TopicInfo]:
        """Every topic with its type and declared message count."""
        return list(self._topics)

    def pointcloud_topic(self, topic: str | None = None) -> TopicInfo:
        """The PointCloud2 topic to read: ``topic`` if given, else the only one; otherwise an error listing all."""
        listing = ", ".join(f"{t.topic} ({t.msgtype}, {t.count})" for t in self._topics) or "none"
        if topic is not None:
            for t in self._topics:
                if t.topic == topic:
                    if not t.is_pointcloud2:
                        raise BagReadError(f"{self.path}: topic {topic} is {t.msgtype}, not sensor_msgs/PointCloud2")
                    return t
            raise BagReadError(f"{self.path}: no topic {topic}; topics are: {listing}")
        clouds = [t for t in self._topics if t.is_pointcloud2]
        if len(clouds) == 1:
            return clouds[0]
        what = "no" if not clouds else f"{len(clouds)}"
        raise BagReadError(f"{self.path}: {what} PointCloud2 topics; choose one with --topic. Topics: {listing}")

    def messages(self, topics: list[str], raw: bool = False) -> Iterator[tuple[str, int, Any]]:
        """(topic, log time ns, message) in log-time order, checked against the declared counts.

        ``raw=True`` yields the serialized bytes instead (for counting, or for types without definitions).

        A bag folder that yields nothing for topics it declares messages for is read again through its storage
        files; a read that ends with fewer messages than declared raises :class:`BagReadError`.
        """
        declared = {t.topic: t.count for t in self._topics if t.topic in topics}
        read = dict.fromkeys(declared, 0)
        source = self._backend.messages(topics, raw)
        first = _next_or_error(source, self.path)
        if first is None and sum(declared.values()) > 0 and self.path.is_dir() and not self._fallback_files:
            files = _storage_files(self.path)
            log.warning("%s: the bag folder yields no messages for %s although metadata.yaml declares %d; "
                        "reading the storage files %s directly", self.path, topics, sum(declared.values()),
                        [f.name for f in files])
            if not files:
                raise BagReadError(f"{self.path}: metadata.yaml declares {sum(declared.values())} messages on "
                                   f"{topics} but the folder yields none and holds no storage files")
            fallback = _MultiFileBackend(files)
            source = fallback.messages(topics, raw)
            first = _next_or_error(source, self.path)
        try:
            if first is not None:
                read[first[0]] += 1
                yield first
            for item in source:
                read[item[0]] += 1
                yield item
        except WireFormatError as exc:
            where = ", ".join(f"{t} after {n} messages" for t, n in read.items())
            raise BagReadError(f"{self.path}: malformed PointCloud2 ({where}): {exc}") from exc
        short = {t: (read[t], n) for t, n in declared.items() if read[t] < n}
        if short:
            what = "; ".join(f"{t}: read {r} of {n} declared" for t, (r, n) in short.items())
            raise BagReadError(f"{self.path}: the bag ended early ({what}); the file may be truncated or its "
                               "index out of date")

    def frames(self, topic: str | None = None, *, fields: Sequence[str] | None = None, drop_zeros: bool = False,
               poses: Any = None, select: Callable[[int], bool] | None = None) -> Iterator[Frame]:
        """Decoded frames of the PointCloud2 topic (see :meth:`pointcloud_topic`).

        Args:
            topic: topic name, or None to pick the only PointCloud2 topic.
            fields: channels to decode after x, y, z (default: every field of the message).
            drop_zeros: drop exact (0, 0, 0) points (no-return marker of older Ouster recordings).
            poses: a :class:`~occmae_core.sources.poses.PoseBuffer` to attach poses from, or None.
            select: decode only the frames whose index it accepts (sharding); the others are skipped undecoded.

        Raises :class:`BagReadError` naming file, topic and index for a message that does not decode.
        """
        info = self.pointcloud_topic(topic)
        for index, (_, log_time, msg) in enumerate(self.messages([info.topic])):
            if select is not None and not select(index):
                continue
            try:
                frame = frame_from_message(msg, log_time, FrameOrigin(str(self.path), info.topic, index),
                                           fields=fields, drop_zeros=drop_zeros)
            except PointCloudLayoutError as exc:
                raise BagReadError(f"{self.path}: {info.topic} message {index}: {exc}") from exc
            if poses is not None:
                frame.pose = poses.lookup(frame.frame_id, frame.stamp_ns)
            yield frame


def _next_or_error(source: Iterator[tuple[str, int, Any]], path: Path) -> tuple[str, int, Any] | None:
    try:
        return next(source, None)
    except WireFormatError as exc:
        raise BagReadError(f"{path}: malformed PointCloud2 in the first message: {exc}") from exc


class _MultiFileBackend:
    """Storage files of one folder read one after another, each with the backend that opens it."""

    def __init__(self, files: list[Path], backends: list[_Backend] | None = None):
        self._files = files
        self._backends = backends if backends is not None else [_open_file(f) for f in files]

    def topics(self) -> list[TopicInfo]:
        merged: dict[str, TopicInfo] = {}
        for b in self._backends:
            for t in b.topics():
                old = merged.get(t.topic)
                merged[t.topic] = TopicInfo(t.topic, t.msgtype, t.count + (old.count if old else 0))
        return list(merged.values())

    def messages(self, topics: list[str], raw: bool = False) -> Iterator[tuple[str, int, Any]]:
        for b in self._backends:
            yield from b.messages(topics, raw)

    def close(self) -> None:
        for b in self._backends:
            b.close()


def frame_from_message(msg: Any, log_time_ns: int, origin: FrameOrigin, *, fields: Sequence[str] | None = None,
                       drop_zeros: bool = False) -> Frame:
    """A Frame from a PointCloud2-like message: x, y, z first, then ``fields`` (default: all other fields)."""
    names = [str(f.name) for f in msg.fields]
    missing = [a for a in ("x", "y", "z") if a not in names]
    if missing:
        raise PointCloudLayoutError(f"cloud has no field {missing[0]!r}; fields are {names}")
    rest = [n for n in (names if fields is None else fields) if n not in ("x", "y", "z")]
    cloud = decode(msg, ["x", "y", "z", *rest], drop_zeros=drop_zeros)
    shape = (cloud.height, cloud.width) if cloud.height > 1 else None
    return Frame(cloud.points, cloud.channels, stamp_ns(msg.header), log_time_ns, str(msg.header.frame_id),
                 origin, shape)
