"""A bounded, streaming reader of the messages in an MCAP file (a bag's ``.mcap``).

A bag comes from elsewhere, so reading one costs what its limits allow, not what its bytes
ask for: a chunk of a few kB can inflate to gigabytes (a zstd bomb), and a record's length
field can claim any size. Here

* a chunk whose header claims more than ``max_chunk_bytes`` uncompressed is refused before
  any of it is inflated, and one that inflates past the size its header claims is refused at
  the first byte too many (decompression runs in pieces of at most 1 MiB, never whole);
* a record (a message, a schema, a channel) longer than ``max_record_bytes`` is refused before
  it is read, and so is one longer than what is left of its file or chunk, a chunk of more
  than ``MAX_CHUNK_RECORDS`` records, and opcode 0 (reserved: what inflated zeros read as);
* messages are yielded one at a time, in the order they were written (the recorder writes in
  arrival order), so memory holds one message, never the bag.

Every refusal is :class:`McapError` with the file offset and the limit. Chunks may be stored,
zstd- or lz4-compressed; their CRC is checked when the writer recorded one. Records other
than schemas, channels, messages and chunks are skipped unread.
"""

from __future__ import annotations

import io
import struct
import sys
import zlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

import lz4.frame

if sys.version_info >= (3, 14):
    from compression import zstd
else:
    from backports import zstd

MAGIC = b"\x89MCAP0\r\n"
OP_CHANNEL, OP_MESSAGE, OP_CHUNK, OP_DATA_END, OP_FOOTER = 0x04, 0x05, 0x06, 0x0F, 0x02
MAX_RECORD_BYTES = 32 << 20  # one message: a 4K rgb8 image is 25 MB
MAX_CHUNK_BYTES = 64 << 20  # one chunk, uncompressed (writers close theirs at ~1 MiB)
# Records in one chunk: a 1 MiB chunk of the smallest messages (a clock, ~45 bytes each) holds
# ~25,000; the bound keeps the work of one chunk of tiny records to a fraction of a second.
MAX_CHUNK_RECORDS = 200_000
# The decompression window a zstd frame may ask for: 2^25 = 32 MiB covers every standard
# level (level 19 uses 2^23); a crafted frame asking for 2 GiB is refused, not allocated.
ZSTD_WINDOW_LOG_MAX = 25
_PIECE = 1 << 20  # decompression and copying go in pieces of this size
_MESSAGE_HEAD = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time


class McapError(ValueError):
    """An MCAP file that is damaged or over a limit; the message says where and why."""


@dataclass(frozen=True)
class McapMessage:
    topic: str
    log_time_ns: int
    data: bytes


class _Limited(io.RawIOBase):
    """At most ``size`` bytes of ``raw`` from where it stands (a record's body)."""

    def __init__(self, raw: BinaryIO, size: int) -> None:
        self._raw, self.left = raw, size

    def readable(self) -> bool:
        return True

    def readinto(self, buffer: bytearray | memoryview) -> int:  # type: ignore[override]
        n = min(len(buffer), self.left)
        if n <= 0:
            return 0
        data = self._raw.read(n)
        buffer[: len(data)] = data
        self.left -= len(data)
        return len(data)


class _Inflated:
    """A chunk's records as they inflate, refused past the size the chunk claims."""

    def __init__(self, source: BinaryIO, claimed: int, crc: int, where: str) -> None:
        self._source, self.left, self._where = source, claimed, where
        self._crc, self._want_crc = 0, crc

    def read_exact(self, n: int) -> bytes:
        if n > self.left:
            raise McapError(f"{self._where}: a record runs past the chunk's end")
        parts, need = [], n
        while need:
            data = self._source.read(min(need, _PIECE))
            if not data:
                raise McapError(f"{self._where}: the chunk ends short of its claimed size")
            parts.append(data)
            need -= len(data)
        out = b"".join(parts)
        self.left -= n
        self._crc = zlib.crc32(out, self._crc)
        return out

    def finish(self) -> None:
        """The claimed size is all there is; the CRC matches (when the writer kept one)."""
        if self._source.read(1):
            raise McapError(f"{self._where}: the chunk inflates past its claimed size")
        if self._want_crc and self._crc != self._want_crc:
            raise McapError(f"{self._where}: the chunk's CRC does not match")


def _decompressor(compression: str, body: _Limited, where: str) -> BinaryIO:
    if compression == "":
        return io.BufferedReader(body)
    if compression == "zstd":
        # every frame, read in pieces; a frame asking for a window past 32 MiB is refused
        options = {zstd.DecompressionParameter.window_log_max: ZSTD_WINDOW_LOG_MAX}
        return zstd.ZstdFile(io.BufferedReader(body), mode="rb", options=options)
    if compression == "lz4":
        return lz4.frame.LZ4FrameFile(io.BufferedReader(body), mode="rb")
    raise McapError(f"{where}: unsupported chunk compression {compression[:20]!r}")


def _string(data: bytes, pos: int, where: str) -> tuple[str, int]:
    if pos + 4 > len(data):
        raise McapError(f"{where}: a string runs past its record")
    (n,) = struct.unpack_from("<I", data, pos)
    if pos + 4 + n > len(data):
        raise McapError(f"{where}: a string runs past its record")
    try:
        return data[pos + 4 : pos + 4 + n].decode("utf-8"), pos + 4 + n
    except UnicodeDecodeError:
        raise McapError(f"{where}: a string is not UTF-8") from None


class McapMessages:
    """``for message in McapMessages(path):`` every message record of the file, in file order.

    ``topics``: only messages on these topics are yielded (None: all). ``max_record_bytes`` and
    ``max_chunk_bytes`` are the limits above."""

    def __init__(
        self,
        path: str | Path,
        topics: frozenset[str] | None = None,
        *,
        max_record_bytes: int = MAX_RECORD_BYTES,
        max_chunk_bytes: int = MAX_CHUNK_BYTES,
    ) -> None:
        self.path, self.topics = Path(path), topics
        self.max_record_bytes, self.max_chunk_bytes = max_record_bytes, max_chunk_bytes
        self._channels: dict[int, str] = {}

    def __iter__(self) -> Iterator[McapMessage]:
        with open(self.path, "rb") as fh:
            if fh.read(len(MAGIC)) != MAGIC:
                raise McapError(f"{self.path}: not an MCAP file (no magic)")
            size = fh.seek(0, io.SEEK_END)
            fh.seek(len(MAGIC))
            while True:
                offset = fh.tell()
                head = fh.read(9)
                if len(head) < 9:
                    return  # the data section ends with the file (a bag cut short)
                op, length = struct.unpack("<BQ", head)
                where = f"{self.path} at byte {offset}"
                if length > size - offset - 9:
                    raise McapError(f"{where}: a record of {length} bytes runs past the file")
                end = offset + 9 + length
                if op in (OP_DATA_END, OP_FOOTER):
                    return
                if op == 0:
                    raise McapError(f"{where}: a record with opcode 0")
                if op == OP_CHUNK:
                    yield from self._chunk(fh, length, where)
                elif op in (OP_CHANNEL, OP_MESSAGE):
                    message = self._record(op, self._body(fh.read, length, where), where)
                    if message is not None:
                        yield message
                fh.seek(end)

    def _body(self, read: Callable[[int], bytes], length: int, where: str) -> bytes:
        if length > self.max_record_bytes:
            raise McapError(
                f"{where}: a record of {length} bytes, more than the {self.max_record_bytes} "
                "allowed"
            )
        data = read(length)
        if len(data) != length:
            raise McapError(f"{where}: a record runs past its end")
        return data

    def _record(self, op: int, body: bytes, where: str) -> McapMessage | None:
        if op == OP_CHANNEL:
            if len(body) < 4:
                raise McapError(f"{where}: a channel record too short")
            (channel_id,) = struct.unpack_from("<H", body)
            topic, _ = _string(body, 4, where)
            self._channels[channel_id] = topic
            return None
        if len(body) < _MESSAGE_HEAD.size:
            raise McapError(f"{where}: a message record too short")
        channel_id, _, log_time, _ = _MESSAGE_HEAD.unpack_from(body)
        topic = self._channels.get(channel_id)
        if topic is None or (self.topics is not None and topic not in self.topics):
            return None
        return McapMessage(topic, log_time, body[_MESSAGE_HEAD.size :])

    def _chunk(self, fh: BinaryIO, length: int, where: str) -> Iterator[McapMessage]:
        fixed = fh.read(28)  # start time, end time, uncompressed size, uncompressed crc
        if len(fixed) < 28 or length < 28 + 4:
            raise McapError(f"{where}: a chunk record too short")
        _, _, claimed, crc = struct.unpack("<QQQI", fixed)
        if claimed > self.max_chunk_bytes:
            raise McapError(
                f"{where}: a chunk of {claimed} bytes uncompressed, more than the "
                f"{self.max_chunk_bytes} allowed"
            )
        (name_len,) = struct.unpack("<I", fh.read(4))
        if name_len > 64 or 28 + 4 + name_len + 8 > length:
            raise McapError(f"{where}: a chunk's compression name is damaged")
        compression = fh.read(name_len).decode("utf-8", "replace")
        (records_len,) = struct.unpack("<Q", fh.read(8))
        if records_len > length - (28 + 4 + name_len + 8):
            raise McapError(f"{where}: a chunk's records run past the chunk")
        body = _Limited(fh, records_len)
        inflated = _Inflated(_decompressor(compression, body, where), claimed, crc, where)
        try:
            records = 0
            while inflated.left:
                op, record_len = struct.unpack("<BQ", inflated.read_exact(9))
                records += 1
                if op == 0:
                    raise McapError(f"{where}: a record with opcode 0 in the chunk")
                if records > MAX_CHUNK_RECORDS:
                    raise McapError(f"{where}: more than {MAX_CHUNK_RECORDS} records in one chunk")
                if op in (OP_CHANNEL, OP_MESSAGE):
                    message = self._record(
                        op, self._body(inflated.read_exact, record_len, where), where
                    )
                    if message is not None:
                        yield message
                else:  # other records: read past in pieces, never held
                    skip = record_len
                    if skip > inflated.left:
                        raise McapError(f"{where}: a record runs past the chunk's end")
                    while skip:
                        step = min(skip, _PIECE)
                        inflated.read_exact(step)
                        skip -= step
            inflated.finish()
        except (zstd.ZstdError, RuntimeError, OSError, EOFError) as exc:  # damaged data
            raise McapError(f"{where}: the chunk does not decompress: {exc}") from None
