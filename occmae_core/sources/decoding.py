"""Bag messages to Python objects, below every reader (:mod:`~occmae_core.sources.bags` and the salvaging readers
of :mod:`~occmae_core.sources.salvage`): topic records, type names, per-message decompression and decoding."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from occmae_core.sources.wire import parse_cdr_pointcloud2, parse_ros1_pointcloud2

POINTCLOUD2_TYPES = ("sensor_msgs/msg/PointCloud2", "sensor_msgs/PointCloud2")
ZSTD_MAGIC = b"\x28\xb5\x2f\xfd"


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


def ros2_type_name(name: str) -> str:
    """'sensor_msgs/PointCloud2' -> 'sensor_msgs/msg/PointCloud2' (ros1 schema names lack the 'msg' part)."""
    parts = name.split("/")
    return f"{parts[0]}/msg/{parts[1]}" if len(parts) == 2 else name


def decompressed(data: Any) -> Any:
    """``data`` itself, or its decompression where it starts with the zstd magic number (rosbag2's per-message
    compression read without the metadata.yaml that says so; no CDR or ROS 1 message starts with those bytes)."""
    if bytes(data[:4]) != ZSTD_MAGIC:
        return data
    import zstandard

    return zstandard.ZstdDecompressor().decompressobj().decompress(bytes(data))


class MessageDecoder:
    """Payloads of one storage file to messages: PointCloud2 parsed zero-copy (ROS 1 or CDR by the file's profile),
    other types by mcap_ros1 / mcap_ros2 from the channel's schema, or by rosbags' Jazzy store where the file has no
    schemas (SQLite). A payload that starts with the zstd magic number is decompressed first: rosbag2's
    per-message compression, where the metadata.yaml that says so is missing.

    Args:
        path: the file, for messages.
        profile: the MCAP profile ("ros1" or else ROS 2).
    """

    def __init__(self, path: Path, profile: str):
        self.path = path
        self._ros1 = profile == "ros1"
        self._cloud_parser = parse_ros1_pointcloud2 if self._ros1 else parse_cdr_pointcloud2
        self._decoders: dict[int, Callable[[bytes], Any]] = {}
        self._factory: Any = None

    def __call__(self, channel_id: int, topic: str, msgtype: str, schema: Any, data: Any,
                 encoding: str | None = None) -> Any:
        data = decompressed(data)
        if ros2_type_name(msgtype) in POINTCLOUD2_TYPES:
            return self._cloud_parser(data)
        if channel_id not in self._decoders:
            self._decoders[channel_id] = self._decoder(topic, msgtype, schema, encoding)
        return self._decoders[channel_id](bytes(data))

    def _decoder(self, topic: str, msgtype: str, schema: Any, encoding: str | None) -> Callable[[bytes], Any]:
        if schema is None:
            from rosbags.typesys import Stores, get_typestore

            store = get_typestore(Stores.ROS2_JAZZY)
            name = ros2_type_name(msgtype)
            if name not in store.types:
                raise BagReadError(f"{self.path}: cannot deserialize {name} on {topic}: the file carries no "
                                   "definition for it")
            return lambda raw: store.deserialize_cdr(raw, name)
        if self._factory is None:
            if self._ros1:
                from mcap_ros1.decoder import DecoderFactory
            else:
                from mcap_ros2.decoder import DecoderFactory
            self._factory = DecoderFactory()
        encoding = encoding or ("ros1" if self._ros1 else "cdr")
        decoder = self._factory.decoder_for(encoding, schema)
        if decoder is None:
            raise BagReadError(f"{self.path}: topic {topic} has message encoding {encoding!r}; readable encodings "
                               "are cdr and ros1")
        return decoder


