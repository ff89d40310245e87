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
from typing import Any, Iterator, Protocol

from occmae_core.pointcloud2 import PointCloudLayoutError, decode
from occmae_core.sources.frame import Frame, FrameOrigin

log = logging.getLogger(__name__)

POINTCLOUD2_TYPES = ("sensor_msgs/msg/PointCloud2", "sensor_msgs/PointCloud2")
TF_TYPES = ("tf2_msgs/msg/TFMessage", "tf2_msgs/TFMessage")
ODOMETRY_TYPES = ("nav_msgs/msg/Odometry", "nav_msgs/Odometry")
STORAGE_SUFFIXES = (".mcap", ".db3")


class BagReadError(RuntimeError):
    """A bag that cannot be read as asked; the message names the file and, where it matters, the topic."""


@dataclass(frozen=True)
class TopicInfo:
    """A topic as the bag declares it: name, message type and message count."""

    topic: str
    msgtype: str
    count: int

    @property
    def is_pointcloud2(self) -> bool:
        return self.msgtype in POINTCLOUD2_TYPES


class _Backend(Protocol):
    def topics(self) -> list[TopicInfo]: ...
    def messages(self, topics: list[str]) -> Iterator[tuple[str, int, Any]]: ...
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
    """rosbags' AnyReader over one rosbag2 folder, one storage file, or one ROS 1 bag."""

    def __init__(self, paths: list[Path]):
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore

        # Storage files (.db3 in particular) often carry no message definitions; the Jazzy store fills in.
        self._reader = AnyReader(paths, default_typestore=get_typestore(Stores.ROS2_JAZZY))
        self._reader.open()

    def topics(self) -> list[TopicInfo]:
        merged: dict[str, TopicInfo] = {}
        for c in self._reader.connections:
            old = merged.get(c.topic)
            merged[c.topic] = TopicInfo(c.topic, c.msgtype, c.msgcount + (old.count if old else 0))
        return list(merged.values())

    def messages(self, topics: list[str]) -> Iterator[tuple[str, int, Any]]:
        conns = [c for c in self._reader.connections if c.topic in topics]
        if not conns:
            return
        for conn, log_time, raw in self._reader.messages(connections=conns):
            yield conn.topic, int(log_time), self._reader.deserialize(raw, conn.msgtype)

    def close(self) -> None:
        self._reader.close()


class _McapBackend:
    """The ``mcap`` library on one MCAP file: ros1 profile (mcap_ros1) or ros2 (mcap_ros2), decoded lazily per
    topic so that one unparsable schema (service events, say) does not make the other topics unreadable."""

    def __init__(self, path: Path, profile: str):
        from mcap.reader import make_reader

        if profile == "ros1":
            from mcap_ros1.decoder import DecoderFactory
        else:
            from mcap_ros2.decoder import DecoderFactory
        self._file = open(path, "rb")
        self._reader = make_reader(self._file, decoder_factories=[DecoderFactory()])
        self._summary = self._reader.get_summary()
        if self._summary is None:
            raise BagReadError(f"{path}: MCAP file has no summary section (unfinished recording?)")

    def topics(self) -> list[TopicInfo]:
        s = self._summary
        counts = s.statistics.channel_message_counts if s.statistics else {}
        merged: dict[str, TopicInfo] = {}
        for cid, ch in s.channels.items():
            schema = s.schemas.get(ch.schema_id)
            msgtype = _ros2_type_name(schema.name if schema else "")
            old = merged.get(ch.topic)
            merged[ch.topic] = TopicInfo(ch.topic, msgtype, counts.get(cid, 0) + (old.count if old else 0))
        return list(merged.values())

    def messages(self, topics: list[str]) -> Iterator[tuple[str, int, Any]]:
        for _, channel, message, decoded in self._reader.iter_decoded_messages(topics=topics, log_time_order=True):
            yield channel.topic, int(message.log_time), decoded

    def close(self) -> None:
        self._file.close()


def _ros2_type_name(name: str) -> str:
    """'sensor_msgs/PointCloud2' -> 'sensor_msgs/msg/PointCloud2' (ros1 schema names lack the 'msg' part)."""
    parts = name.split("/")
    return f"{parts[0]}/msg/{parts[1]}" if len(parts) == 2 else name


def mcap_profile(path: Path) -> str:
    """The profile in an MCAP file's header ('ros1', 'ros2', ...)."""
    from mcap.reader import make_reader

    try:
        with open(path, "rb") as f:
            return make_reader(f).get_header().profile
    except Exception as exc:  # the mcap library raises its own error types for bad magic and truncation
        raise BagReadError(f"{path}: not a readable MCAP file ({type(exc).__name__}: {exc})") from exc


def is_bag(path: Path) -> bool:
    """True for a rosbag2 folder, an .mcap, .db3 or ROS 1 .bag file."""
    return (path.is_dir() and (path / "metadata.yaml").exists()) or path.suffix in (".mcap", ".db3", ".bag")


def _storage_files(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.suffix in STORAGE_SUFFIXES)


def _open_file(path: Path) -> _Backend:
    """A backend for one bag file (not a folder)."""
    if path.suffix == ".mcap":
        profile = mcap_profile(path)
        if profile == "ros1":
            return _McapBackend(path, "ros1")
        try:
            return _RosbagsBackend([path])
        except Exception as exc:
            log.info("rosbags cannot open %s (%s); reading it with the mcap library", path, exc)
            return _McapBackend(path, "ros2")
    try:
        return _RosbagsBackend([path])
    except Exception as exc:
        raise BagReadError(f"{path}: cannot open bag ({type(exc).__name__}: {exc})") from exc


class Bag:
    """One bag (folder or file) opened for reading.

    Args:
        path: a rosbag2 folder, or an .mcap, .db3 or ROS 1 .bag file.
    """

    def __init__(self, path: str | Path):
        self.path = Path(path)
        if not self.path.exists():
            raise BagReadError(f"{self.path}: no such file or folder")
        self._fallback_files: list[Path] = []
        if self.path.is_dir():
            self._backend = self._open_folder()
        else:
            self._backend = _open_file(self.path)
        self._topics = self._backend.topics()

    def _open_folder(self) -> _Backend:
        files = _storage_files(self.path)
        try:
            return _RosbagsBackend([self.path])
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

    def messages(self, topics: list[str]) -> Iterator[tuple[str, int, Any]]:
        """(topic, log time ns, message) in log-time order, checked against the declared counts.

        A bag folder that yields nothing for topics it declares messages for is read again through its storage
        files; a read that ends with fewer messages than declared raises :class:`BagReadError`.
        """
        declared = {t.topic: t.count for t in self._topics if t.topic in topics}
        read = dict.fromkeys(declared, 0)
        source = self._backend.messages(topics)
        first = next(source, None)
        if first is None and sum(declared.values()) > 0 and self.path.is_dir() and not self._fallback_files:
            files = _storage_files(self.path)
            log.warning("%s: the bag folder yields no messages for %s although metadata.yaml declares %d; "
                        "reading the storage files %s directly", self.path, topics, sum(declared.values()),
                        [f.name for f in files])
            if not files:
                raise BagReadError(f"{self.path}: metadata.yaml declares {sum(declared.values())} messages on "
                                   f"{topics} but the folder yields none and holds no storage files")
            fallback = _MultiFileBackend(files)
            source = fallback.messages(topics)
            first = next(source, None)
        if first is not None:
            read[first[0]] += 1
            yield first
        for item in source:
            read[item[0]] += 1
            yield item
        short = {t: (read[t], n) for t, n in declared.items() if read[t] < n}
        if short:
            what = "; ".join(f"{t}: read {r} of {n} declared" for t, (r, n) in short.items())
            raise BagReadError(f"{self.path}: the bag ended early ({what}); the file may be truncated or its "
                               "index out of date")

    def frames(self, topic: str | None = None, *, drop_zeros: bool = False, poses: Any = None) -> Iterator[Frame]:
        """Decoded frames of the PointCloud2 topic (see :meth:`pointcloud_topic`).

        Args:
            topic: topic name, or None to pick the only PointCloud2 topic.
            drop_zeros: drop exact (0, 0, 0) points (no-return marker of older Ouster recordings).
            poses: a :class:`~occmae_core.sources.poses.PoseBuffer` to attach poses from, or None.

        Raises :class:`BagReadError` naming file, topic and index for a message that does not decode.
        """
        info = self.pointcloud_topic(topic)
        for index, (_, log_time, msg) in enumerate(self.messages([info.topic])):
            try:
                frame = frame_from_message(msg, log_time, FrameOrigin(str(self.path), info.topic, index),
                                           drop_zeros=drop_zeros)
            except PointCloudLayoutError as exc:
                raise BagReadError(f"{self.path}: {info.topic} message {index}: {exc}") from exc
            if poses is not None:
                frame.pose = poses.lookup(frame.frame_id, frame.stamp_ns)
            yield frame


class _MultiFileBackend:
    """Storage files of one folder read one after another, each with the backend that opens it."""

    def __init__(self, files: list[Path]):
        self._files = files
        self._backends = [_open_file(f) for f in files]

    def topics(self) -> list[TopicInfo]:
        merged: dict[str, TopicInfo] = {}
        for b in self._backends:
            for t in b.topics():
                old = merged.get(t.topic)
                merged[t.topic] = TopicInfo(t.topic, t.msgtype, t.count + (old.count if old else 0))
        return list(merged.values())

    def messages(self, topics: list[str]) -> Iterator[tuple[str, int, Any]]:
        for b in self._backends:
            yield from b.messages(topics)

    def close(self) -> None:
        for b in self._backends:
            b.close()


def frame_from_message(msg: Any, log_time_ns: int, origin: FrameOrigin, *, drop_zeros: bool = False) -> Frame:
    """A Frame from a PointCloud2-like message: channels reordered so that x, y, z come first."""
    names = [str(f.name) for f in msg.fields]
    missing = [a for a in ("x", "y", "z") if a not in names]
    if missing:
        raise PointCloudLayoutError(f"cloud has no field {missing[0]!r}; fields are {names}")
    order = ["x", "y", "z"] + [n for n in names if n not in ("x", "y", "z")]
    cloud = decode(msg, order, drop_zeros=drop_zeros)
    shape = (cloud.height, cloud.width) if cloud.height > 1 else None
    return Frame(cloud.points, cloud.channels, stamp_ns(msg.header), log_time_ns, str(msg.header.frame_id),
                 origin, shape)
