"""Zero-copy reads of messages in uncompressed MCAP chunks, through the file's own message indexes.

The mcap library copies every chunk and every message into new ``bytes``; for multi-MB clouds those copies cost
more than decoding the cloud. An indexed MCAP file says where each message lies, so a memory map gives each
message's payload as a view without copying. Only the record layouts of the MCAP specification are read here
(Chunk, MessageIndex, Message); the summary itself comes from the mcap library, and compressed chunks go back to
the library's reader.
"""
from __future__ import annotations

import mmap
import struct
from pathlib import Path
from typing import Any, Iterator

OP_CHUNK, OP_MESSAGE_INDEX, OP_MESSAGE = 0x06, 0x07, 0x05
_MESSAGE_HEADER = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time


class IndexedMcap:
    """A memory-mapped MCAP file whose indexed, uncompressed chunks can be read without copies.

    Args:
        path: the file.
        summary: its summary as the mcap library parsed it.
    """

    def __init__(self, path: Path, summary: Any):
        self.path = path
        self._summary = summary
        self._file = open(path, "rb")
        self._map = mmap.mmap(self._file.fileno(), 0, access=mmap.ACCESS_READ)

    @property
    def usable(self) -> bool:
        """True when every chunk is uncompressed and indexed (the zero-copy path applies)."""
        chunks = self._summary.chunk_indexes
        return bool(chunks) and all(c.compression == "" and c.message_index_offsets for c in chunks)

    def _index(self, offset: int) -> list[tuple[int, int]]:
        m = self._map
        if m[offset] != OP_MESSAGE_INDEX:
            raise ValueError(f"{self.path}: no message index record at byte {offset}")
        (nbytes,) = struct.unpack_from("<I", m, offset + 1 + 8 + 2)
        start = offset + 1 + 8 + 2 + 4
        return list(struct.iter_unpack("<QQ", m[start:start + nbytes]))

    def messages(self, channel_ids: set[int]) -> Iterator[tuple[int, int, memoryview]]:
        """(channel id, log time ns, payload view) in log-time order (stable within equal times)."""
        m = self._map
        entries: list[tuple[int, int, int]] = []  # (log time, absolute offset of the message record, chunk no.)
        for k, chunk in enumerate(self._summary.chunk_indexes):
            if m[chunk.chunk_start_offset] != OP_CHUNK:
                raise ValueError(f"{self.path}: no chunk record at byte {chunk.chunk_start_offset}")
            # opcode, record length, start time, end time, uncompressed size, crc, compression string, records size
            records = chunk.chunk_start_offset + 1 + 8 + 8 + 8 + 8 + 4 + 4 + len(chunk.compression) + 8
            for cid, offset in chunk.message_index_offsets.items():
                if cid in channel_ids:
                    entries.extend((t, records + off, k) for t, off in self._index(offset))
        entries.sort(key=lambda e: (e[0], e[2], e[1]))
        view = memoryview(m)
        for _, pos, _ in entries:
            if m[pos] != OP_MESSAGE:
                raise ValueError(f"{self.path}: no message record at byte {pos}")
            (length,) = struct.unpack_from("<Q", m, pos + 1)
            cid, _, log_time, _ = _MESSAGE_HEADER.unpack_from(m, pos + 9)
            start = pos + 9 + _MESSAGE_HEADER.size
            yield cid, log_time, view[start:pos + 9 + length]

    def close(self) -> None:
        try:
            self._map.close()
        except BufferError:  # a frame still holds a view of the map; it closes when that is collected
            pass
        self._file.close()
