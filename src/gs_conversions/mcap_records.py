"""The record layer of an mcap file, read without a library: what reindex scans and what the
chunk checksums are written into.

An mcap file is the magic, then records of (opcode u8, body length u64, body). A chunk's body
starts with its message times, its uncompressed size and the CRC-32 of its uncompressed
records (0: none). rosbags writes that CRC as 0, so a flipped bit in a bag went unnoticed;
`seal_chunk_crcs` fills it in once the bag is closed, and every reader that checks it
(rosbags' own, the mcap tools, reindex) then finds the damage.
"""
from __future__ import annotations

import struct
import zlib
from pathlib import Path
from typing import Iterator

try:                      # what rosbags itself decompresses mcap chunks with
    from compression import zstd
except ImportError:       # Python < 3.14
    from backports import zstd

MCAP_MAGIC = b"\x89MCAP0\r\n"
OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK, OP_DATA_END = 0x02, 0x03, 0x04, 0x05, 0x06, 0x0F
RECORD_HEAD = 9           # opcode (1 byte) + body length (8)
CHUNK_CRC_OFFSET = 24     # in a chunk's body: after the start time, end time and uncompressed size
MAX_CHUNK_BYTES = 1 << 30        # a chunk of a recorder's (a few MiB) is far under this


class McapError(ValueError):
    """A record that cannot be what it says it is."""


class Truncated(Exception):
    """The data ends inside a record (at `offset`, where `records` knows it)."""
    offset = 0


class Cursor:
    def __init__(self, data: memoryview):
        self.data, self.pos = data, 0

    def take(self, size: int) -> memoryview:
        if self.pos + size > len(self.data):
            raise Truncated
        self.pos += size
        return self.data[self.pos - size:self.pos]

    def unpack(self, fmt: str) -> tuple:
        return struct.unpack(fmt, self.take(struct.calcsize(fmt)))

    def string(self) -> str:
        (size,) = self.unpack("<I")
        return bytes(self.take(size)).decode()


def records(data: memoryview) -> Iterator[tuple[int, int, memoryview]]:
    """(offset, opcode, body) of each record in `data`; Truncated (with .offset) at a partial one."""
    cursor = Cursor(data)
    while cursor.pos < len(data):
        start = cursor.pos
        try:
            opcode, size = cursor.unpack("<BQ")
            body = cursor.take(size)
        except Truncated as exc:
            exc.offset = start
            raise
        yield start, opcode, body


def chunk_records(body: memoryview) -> tuple[memoryview, int, int]:
    """(the records a chunk holds, decompressed; its declared uncompressed size; its CRC).
    Of a chunk cut short, the records its part decodes to."""
    cursor = Cursor(body)
    _, _, declared, crc = cursor.unpack("<QQQI")    # start time, end time, uncompressed size, crc
    compression = cursor.string()
    (size,) = cursor.unpack("<Q")
    payload = body[cursor.pos:cursor.pos + size]
    if compression == "":
        return payload, declared, crc
    if declared > MAX_CHUNK_BYTES:
        raise McapError(f"a chunk declares {declared} bytes uncompressed, more than {MAX_CHUNK_BYTES}")
    # Decompressed no further than the chunk declares: a small chunk can expand to gigabytes.
    if compression == "zstd":
        return memoryview(zstd.ZstdDecompressor().decompress(bytes(payload), max_length=declared)), declared, crc
    if compression == "lz4":
        from lz4.frame import LZ4FrameDecompressor
        return memoryview(LZ4FrameDecompressor().decompress(bytes(payload), max_length=declared)), declared, crc
    raise McapError(f"unknown chunk compression {compression!r}")


def checked_chunk_records(body: memoryview, offset: int) -> memoryview:
    """chunk_records, refusing a whole chunk whose records do not match its CRC."""
    payload, declared, crc = chunk_records(body)
    if crc and len(payload) == declared and zlib.crc32(payload) != crc:
        raise McapError(f"the chunk at byte {offset} does not match its CRC: the file is corrupt there")
    return payload


def seal_chunk_crcs(path: str | Path) -> int:
    """Write each chunk's CRC into a closed mcap file (in place), one chunk in memory at a
    time; returns how many were written."""
    sealed = 0
    with open(path, "r+b") as stream:
        if stream.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
            raise McapError(f"{path}: not an mcap file")
        while True:
            start = stream.tell()
            head = stream.read(RECORD_HEAD)
            if len(head) < RECORD_HEAD:
                break
            opcode, size = struct.unpack("<BQ", head)
            if opcode in (OP_DATA_END, OP_FOOTER):
                break
            if opcode != OP_CHUNK:
                stream.seek(size, 1)
                continue
            body = stream.read(size)
            payload, declared, crc = chunk_records(memoryview(body))
            if crc == 0 and len(payload) == declared:
                stream.seek(start + RECORD_HEAD + CHUNK_CRC_OFFSET)
                stream.write(struct.pack("<I", zlib.crc32(payload)))
                sealed += 1
            stream.seek(start + RECORD_HEAD + size)
    return sealed
