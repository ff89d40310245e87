"""What is left of a damaged bag: readers that take what is still whole.

Recorders die, disks fill, copies stop half-way. Like ``mcap recover`` and SQLite's own recovery, occmae reads
what is still whole instead of refusing the file:

- MCAP: records are walked from the file's start, so the summary section is not needed. A chunk that fails its
  CRC or its decompression is skipped (its messages are lost, the ones after it are not); a record that runs past
  the end of the file ends the read (the file was cut there).
- SQLite (``.db3``): a file cut short is padded back to the page count its header declares (SQLite refuses it
  otherwise); then message rows are read one by one, and rows on lost pages are skipped.
- zstd-compressed storage files (rosbag2's file compression, ``bag_0.mcap.zstd``) are decompressed as far as
  their data goes, then read as above. Per-message zstd payloads are recognised by their magic number wherever
  metadata.yaml, which would say so, is missing (:mod:`occmae_core.sources.bags`).

Which sources of a run are damaged, and what the run does with them, is :mod:`occmae_core.sources.health`'s.
"""
from __future__ import annotations

import mmap
import sqlite3
import struct
import tempfile
from collections import Counter
from dataclasses import dataclass, field
from io import BytesIO
from pathlib import Path
from typing import Any, Iterator

from occmae_core.sources.decoding import ZSTD_MAGIC, MessageDecoder, TopicInfo, ros2_type_name

MCAP_MAGIC = b"\x89MCAP0\r\n"
SQLITE_MAGIC = b"SQLite format 3\x00"
_OP_HEADER, _OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK, _OP_DATA_END = 0x01, 0x02, 0x03, 0x04, 0x05, \
    0x06, 0x0F
_RECORD_NAMES = {0x01: "header", 0x02: "footer", 0x03: "schema", 0x04: "channel", 0x05: "message", 0x06: "chunk",
                 0x07: "message index", 0x08: "chunk index", 0x09: "attachment", 0x0A: "attachment index",
                 0x0B: "statistics", 0x0C: "metadata", 0x0D: "metadata index", 0x0E: "summary offset",
                 0x0F: "data end"}
#: SQLite rows are probed by id; this many missing ids in a row after the last readable one end the probe.
_ID_GAP = 256


@dataclass
class Salvage:
    """Messages recovered from one storage file.

    ``channels``: channel id -> (topic, message type, schema or None, message encoding or None); ``counts``: readable messages per channel
    id; ``problems``: what is damaged, each naming where.
    """

    profile: str = ""
    channels: dict[int, tuple[str, str, Any, str | None]] = field(default_factory=dict)
    counts: Counter = field(default_factory=Counter)
    problems: list[str] = field(default_factory=list)


def _mcap_records(data: bytes | mmap.mmap, out: Salvage) -> Iterator[tuple[int, int, bytes]]:
    """(channel id, log time ns, payload) of every readable message of an MCAP image, in file order; schemas,
    channels and problems are recorded in ``out`` as they are met."""
    from mcap.data_stream import ReadDataStream
    from mcap.records import Channel, Chunk, Header, Message, Schema
    from mcap.stream_reader import breakup_chunk

    size = len(data)
    if size == 0:
        out.problems.append("empty file (0 bytes)")
        return
    if bytes(data[:8]) != MCAP_MAGIC:
        out.problems.append("does not start with the MCAP magic bytes")
        return
    schemas: dict[int, Any] = {}

    def take(record: Any) -> Iterator[tuple[int, int, bytes]]:
        if isinstance(record, Schema):
            schemas[record.id] = record
        elif isinstance(record, Channel):
            schema = schemas.get(record.schema_id)
            out.channels[record.id] = (record.topic, schema.name if schema else "", schema, record.message_encoding)
        elif isinstance(record, Message) and record.channel_id in out.channels:
            out.counts[record.channel_id] += 1
            yield record.channel_id, record.log_time, record.data

    pos = 8
    while pos < size:
        if pos + 9 > size:
            out.problems.append(f"cut short at byte {size}: the record at byte {pos} has no complete header")
            return
        op = data[pos]
        (length,) = struct.unpack_from("<Q", data, pos + 1)
        if op not in _RECORD_NAMES:
            out.problems.append(f"unreadable record at byte {pos} (opcode 0x{op:02x}); nothing after it is read")
            return
        end = pos + 9 + length
        if end > size:
            out.problems.append(f"cut short at byte {size}: the {_RECORD_NAMES[op]} record at byte {pos} needs "
                                f"{length} bytes")
            return
        if op in (_OP_DATA_END, _OP_FOOTER):  # the summary after it repeats what the data section said
            if bytes(data[size - 8:]) != MCAP_MAGIC:
                out.problems.append(f"cut short at byte {size}, in the summary section after the data (every "
                                    "message is whole; the index is lost)")
            return
        stream = ReadDataStream(BytesIO(bytes(data[pos + 9:end])))
        try:
            if op == _OP_HEADER:
                out.profile = Header.read(stream).profile
            elif op == _OP_CHUNK:
                for record in breakup_chunk(Chunk.read(stream), validate_crc=True):
                    yield from take(record)
            elif op == _OP_SCHEMA:
                yield from take(Schema.read(stream))
            elif op == _OP_CHANNEL:
                yield from take(Channel.read(stream))
            elif op == _OP_MESSAGE:
                yield from take(Message.read(stream, length))
        except Exception as exc:  # the mcap library raises CRCValidationError, zstd and struct errors
            out.problems.append(f"the {_RECORD_NAMES[op]} record at byte {pos} is damaged ({type(exc).__name__}: "
                                f"{exc}); skipped")
        pos = end


def _mcap_messages(path: Path, image: bytes | None, out: Salvage) -> Iterator[tuple[int, int, bytes]]:
    """:func:`_mcap_records` over the file (memory-mapped) or over its decompressed ``image``."""
    if image is not None:
        yield from _mcap_records(image, out)
        return
    if path.stat().st_size == 0:
        yield from _mcap_records(b"", out)
        return
    with open(path, "rb") as f, mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as m:
        yield from _mcap_records(m, out)


def _padded_sqlite(path: Path, out: Salvage) -> Path | None:
    """``path`` itself when whole, else a temporary copy padded to the page count its header declares; None (with
    the problem recorded) when it is not an SQLite file."""
    size = path.stat().st_size
    with open(path, "rb") as f:
        header = f.read(100)
    if size == 0:
        out.problems.append("empty file (0 bytes)")
        return None
    if not header.startswith(SQLITE_MAGIC) or len(header) < 100:
        out.problems.append("not an SQLite file (no 'SQLite format 3' header)")
        return None
    (page_size,) = struct.unpack_from(">H", header, 16)
    page_size = 65536 if page_size == 1 else page_size
    (pages,) = struct.unpack_from(">I", header, 28)
    whole = page_size * pages
    if size >= whole:
        return path
    out.problems.append(f"cut short at byte {size} of {whole} (its header declares {pages} pages of {page_size} "
                        "bytes); rows on the lost pages are skipped")
    tmp = tempfile.NamedTemporaryFile(prefix="occmae-salvage-", suffix=".db3", delete=False)
    with open(path, "rb") as src, tmp:
        while chunk := src.read(1 << 24):
            tmp.write(chunk)
        tmp.truncate(whole)  # zero pages: SQLite opens the file and reports each lost page as it meets it
    return Path(tmp.name)


class _SqliteRows:
    """The readable message rows of a rosbag2 SQLite file, in timestamp order; ``out`` gets topics, counts and
    problems."""

    def __init__(self, path: Path, out: Salvage, temporary: bool = False):
        self._temporary = [path] if temporary else []
        self._con: sqlite3.Connection | None = None
        self.rows: list[tuple[int, int, int]] = []  # (timestamp, id, topic id)
        db = _padded_sqlite(path, out)
        if db is None:
            return
        if db != path:
            self._temporary.append(db)
        try:
            self._con = con = sqlite3.connect(f"file:{db}?mode=ro&immutable=1", uri=True)
            for tid, name, msgtype in con.execute("SELECT id, name, type FROM topics"):
                out.channels[int(tid)] = (str(name), str(msgtype), None, None)
        except sqlite3.DatabaseError as exc:
            out.problems.append(f"its topics table is unreadable ({exc})")
            return
        try:
            rows = [(int(t), int(i), int(tid)) for i, tid, t in
                    con.execute("SELECT id, topic_id, timestamp FROM messages")]
        except sqlite3.DatabaseError as exc:
            if db == path:  # not cut, so a page inside is damaged
                out.problems.append(f"its messages table is damaged (SQLite: {exc}); rows on the damaged pages "
                                    "are skipped")
            rows = _probe_rows(con)
        lost = 0
        for row in sorted(rows):  # a row can be there while its payload lies on lost overflow pages
            try:
                con.execute("SELECT data FROM messages WHERE id = ?", (row[1],)).fetchone()
            except sqlite3.DatabaseError:
                lost += 1
                continue
            self.rows.append(row)
            out.counts[row[2]] += 1
        if lost:
            out.problems.append(f"{lost} message payloads are unreadable")

    def messages(self) -> Iterator[tuple[int, int, bytes]]:
        for t, i, tid in self.rows:
            (data,) = self._con.execute("SELECT data FROM messages WHERE id = ?", (i,)).fetchone()
            yield tid, t, data

    def close(self) -> None:
        if self._con is not None:
            self._con.close()
        for p in self._temporary:
            p.unlink(missing_ok=True)


def _probe_rows(con: sqlite3.Connection) -> list[tuple[int, int, int]]:
    """(timestamp, id, topic id) of every message row reachable by its id (rosbag2 numbers rows 1, 2, ...)."""
    rows, i, gap = [], 1, 0
    while gap < _ID_GAP:
        try:
            row = con.execute("SELECT topic_id, timestamp FROM messages WHERE id = ?", (i,)).fetchone()
        except sqlite3.DatabaseError:
            row = None
        if row is None:
            gap += 1
        else:
            gap = 0
            rows.append((int(row[1]), i, int(row[0])))
        i += 1
    return rows


def decompress_zstd(path: Path, out: Salvage) -> bytes:
    """The decompressed bytes of a zstd file, as far as its data goes (a cut file gives what arrived)."""
    import zstandard

    d = zstandard.ZstdDecompressor().decompressobj()
    parts = []
    try:
        with open(path, "rb") as f:
            while chunk := f.read(1 << 22):
                parts.append(d.decompress(chunk))
        if not d.eof:
            out.problems.append("its zstd stream is cut short")
    except zstandard.ZstdError as exc:
        out.problems.append(f"its zstd stream is damaged ({exc})")
    return b"".join(parts)


class SalvagedFile:
    """One storage file (``.mcap``, ``.db3``, or either one ``.zstd``-compressed) read through the salvaging
    readers: the backend of a :class:`~occmae_core.sources.bags.Bag` opened with ``salvage=True``.

    Opening reads the file once to count what is readable; ``problems`` then says what is damaged.
    """

    def __init__(self, path: Path):
        self.path = path
        self._found = Salvage()
        self._image: bytes | None = None
        self._sqlite: _SqliteRows | None = None
        kind = path.suffix
        if kind == ".zstd":
            kind = Path(path.stem).suffix
            self._image = decompress_zstd(path, self._found)
        if kind == ".db3":
            db, temporary = path, False
            if self._image is not None:
                with tempfile.NamedTemporaryFile(prefix="occmae-salvage-", suffix=".db3", delete=False) as tmp:
                    tmp.write(self._image)
                db, temporary, self._image = Path(tmp.name), True, None
            self._sqlite = _SqliteRows(db, self._found, temporary)
        else:
            for _ in _mcap_messages(path, self._image, self._found):
                pass
        self.problems = list(self._found.problems)

    def topics(self) -> list:
        merged: dict[str, Any] = {}
        for cid, (topic, msgtype, _, _) in self._found.channels.items():
            old = merged.get(topic)
            merged[topic] = TopicInfo(topic, ros2_type_name(msgtype),
                                      self._found.counts[cid] + (old.count if old else 0))
        return list(merged.values())

    def messages(self, topics: list[str], raw: bool = False) -> Iterator[tuple[str, int, Any]]:
        if self._sqlite is not None:
            decoder = MessageDecoder(self.path, "ros2")
            source: Iterator[tuple[int, int, bytes]] = self._sqlite.messages()
        else:
            decoder = MessageDecoder(self.path, self._found.profile)
            source = _mcap_messages(self.path, self._image, Salvage(channels={}))
        channels = self._found.channels
        for cid, log_time, data in source:
            topic, msgtype, schema, encoding = channels.get(cid, ("", "", None, None))
            if topic in topics:
                yield topic, int(log_time), data if raw else decoder(cid, topic, msgtype, schema, data, encoding)

    def close(self) -> None:
        if self._sqlite is not None:
            self._sqlite.close()
