"""Zero-copy parsing of serialized ``sensor_msgs/PointCloud2``: ROS 2 CDR and ROS 1 wire formats.

Bags hold clouds of several MB; generic deserializers copy ``data`` and build Python objects field by field.
These parsers read the few header fields and return ``data`` as a read-only view into the serialized buffer,
which is what makes frame reading keep pace with raw message iteration. Every other message type goes through
the general deserializers of rosbags and mcap. Tests check both against rosbags' own deserialization.
"""
from __future__ import annotations

import struct
from dataclasses import dataclass

import numpy as np

from occmae_core.pointcloud2 import CloudMessage, PointField


class WireFormatError(ValueError):
    """A serialized PointCloud2 that ends early or holds impossible lengths."""


@dataclass
class CloudHeader:
    """std_msgs/Header with the stamp already in nanoseconds."""

    stamp: int
    frame_id: str


@dataclass
class SerializedCloud(CloudMessage):
    """PointCloud2 attributes over a serialized buffer; ``data`` is a read-only uint8 view into it."""

    header: CloudHeader = None  # type: ignore[assignment]


class _Cursor:
    def __init__(self, buf: memoryview, base: int, little: bool, aligned: bool):
        self.buf, self.pos, self.base, self.aligned = buf, base, base, aligned
        self.e = "<" if little else ">"

    def _align(self, n: int) -> None:
        if self.aligned:
            self.pos += (-(self.pos - self.base)) % n

    def _word(self, fmt: str) -> int:
        self._align(4)
        if self.pos + 4 > len(self.buf):
            raise WireFormatError(f"message ends at byte {len(self.buf)} while reading a 4-byte integer at {self.pos}")
        (v,) = struct.unpack_from(self.e + fmt, self.buf, self.pos)
        self.pos += 4
        return v

    def u32(self) -> int:
        return self._word("I")

    def i32(self) -> int:
        return self._word("i")

    def u8(self) -> int:
        if self.pos >= len(self.buf):
            raise WireFormatError(f"message ends at byte {len(self.buf)} while reading a byte")
        v = self.buf[self.pos]
        self.pos += 1
        return v

    def string(self, nul_terminated: bool) -> str:
        n = self.u32()
        if self.pos + n > len(self.buf):
            raise WireFormatError(f"string of {n} bytes at {self.pos} runs past the message end {len(self.buf)}")
        raw = bytes(self.buf[self.pos:self.pos + n])
        self.pos += n
        return (raw[:-1] if nul_terminated and raw.endswith(b"\0") else raw).decode("utf-8", "replace")

    def blob(self) -> np.ndarray:
        n = self.u32()
        if self.pos + n > len(self.buf):
            raise WireFormatError(f"data of {n} bytes at {self.pos} runs past the message end {len(self.buf)}")
        arr = np.frombuffer(self.buf, dtype=np.uint8, count=n, offset=self.pos)
        self.pos += n
        return arr


def _body(c: _Cursor, header: CloudHeader, nul: bool) -> SerializedCloud:
    height, width = c.u32(), c.u32()
    nfields = c.u32()
    if nfields > 10_000:
        raise WireFormatError(f"{nfields} point fields is not a plausible PointCloud2")
    fields = []
    for _ in range(nfields):
        name = c.string(nul)
        offset = c.u32()
        datatype = c.u8()
        count = c.u32()
        fields.append(PointField(name, offset, datatype, count))
    is_bigendian = bool(c.u8())
    point_step, row_step = c.u32(), c.u32()
    data = c.blob()
    is_dense = bool(c.u8()) if c.pos < len(c.buf) else True
    return SerializedCloud(height, width, fields, is_bigendian, point_step, row_step, data, is_dense, header)


def parse_cdr_pointcloud2(raw: bytes | memoryview | np.ndarray) -> SerializedCloud:
    """Parse a ROS 2 CDR (XCDR1, either byte order) sensor_msgs/PointCloud2."""
    buf = memoryview(raw).cast("B") if not isinstance(raw, np.ndarray) else memoryview(raw.view(np.uint8))
    if len(buf) < 4:
        raise WireFormatError(f"message of {len(buf)} bytes is too short for CDR")
    c = _Cursor(buf, 4, little=buf[1] == 1, aligned=True)
    sec, nsec = c.i32(), c.u32()
    header = CloudHeader(sec * 1_000_000_000 + nsec, c.string(nul_terminated=True))
    return _body(c, header, nul=True)


def parse_ros1_pointcloud2(raw: bytes | memoryview | np.ndarray) -> SerializedCloud:
    """Parse a ROS 1 serialized sensor_msgs/PointCloud2 (little endian, unaligned)."""
    buf = memoryview(raw).cast("B") if not isinstance(raw, np.ndarray) else memoryview(raw.view(np.uint8))
    c = _Cursor(buf, 0, little=True, aligned=False)
    c.u32()  # seq
    sec, nsec = c.u32(), c.u32()
    header = CloudHeader(sec * 1_000_000_000 + nsec, c.string(nul_terminated=False))
    return _body(c, header, nul=False)
