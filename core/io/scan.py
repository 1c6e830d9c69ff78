"""Reading any MCAP file front to back, record by record, checking every CRC on the way.

:func:`scan` needs no summary (a file whose writer was killed has none), so it reads what a
damaged or unclosed file still holds: every record is framed by an opcode and a length, a
chunk's content is checked against its stored uncompressed size and CRC-32, and the first
damage is described in a :class:`ScanReport` with the byte offset where it lies. A damaged chunk
whose framing is intact is skipped and reading goes on after it; broken framing ends the scan.
The messages come out as stored (:class:`RawMessage`): decoding them is the caller's job
(:mod:`core.io.reader` for our recordings, :mod:`core.io.replay` for ROS 2 bags).

The record opcodes are :class:`Opcode` (the MCAP specification's, as the ``mcap`` library
names them).
"""

from __future__ import annotations

import logging
import os
import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from io import BytesIO
from pathlib import Path
from typing import Any, BinaryIO

from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, DataEnd, Footer, Header, Message, Schema, Statistics

from core.io.schemas import RecordingError

__all__ = ["MCAP_MAGIC", "Opcode", "RawMessage", "ScanReport", "scan"]

logger = logging.getLogger(__name__)

MCAP_MAGIC = b"\x89MCAP0\r\n"
"""The 8 bytes an MCAP file starts and ends with."""

_RECORD_HEAD = struct.Struct("<BQ")  # every record: opcode u8, content length u64
_FIRST_PRIVATE_OPCODE = 0x80  # 0x80..0xFF are for private records, 0x00 is reserved
_CONTENT_RECORDS = (Opcode.SCHEMA, Opcode.CHANNEL, Opcode.MESSAGE)  # also found inside chunks


@dataclass
class ScanReport:
    """What :func:`scan` found in a file."""

    path: str
    size_bytes: int
    complete: bool = False  # footer and closing magic present, nothing damaged
    profile: str = ""
    writer_library: str = ""
    chunks: int = 0
    bad_chunks: int = 0
    messages: int = 0
    messages_by_topic: dict[str, int] = field(default_factory=dict)
    schemas_by_topic: dict[str, str] = field(default_factory=dict)
    compressions: dict[str, int] = field(default_factory=dict)
    start_ns: int | None = None
    end_ns: int | None = None
    readable_bytes: int = 0  # the data up to here was read without damage
    error: str | None = None
    error_offset: int | None = None
    problems: list[str] = field(default_factory=list)
    has_summary: bool = False
    bad_messages: int = 0  # messages that were read but did not decode (each one in problems)

    def to_dict(self) -> dict[str, Any]:
        dur = None if self.start_ns is None or self.end_ns is None else round((self.end_ns - self.start_ns) / 1e9, 6)
        return {
            "path": self.path,
            "size_bytes": self.size_bytes,
            "complete": self.complete,
            "profile": self.profile,
            "writer_library": self.writer_library,
            "chunks": self.chunks,
            "bad_chunks": self.bad_chunks,
            "compressions": self.compressions,
            "messages": self.messages,
            "messages_by_topic": dict(sorted(self.messages_by_topic.items())),
            "schemas_by_topic": dict(sorted(self.schemas_by_topic.items())),
            "start_s": None if self.start_ns is None else self.start_ns / 1e9,
            "end_s": None if self.end_ns is None else self.end_ns / 1e9,
            "duration_s": dur,
            "has_summary": self.has_summary,
            "bad_messages": self.bad_messages,
            "readable_bytes": self.readable_bytes,
            "error": self.error,
            "error_offset": self.error_offset,
            "problems": list(self.problems),
        }

    def damage(self, message: str, offset: int) -> None:
        """Note damage at byte ``offset``: the first is the report's ``error``."""
        if self.error is None:
            self.error, self.error_offset = message, offset
        self.problems.append(f"offset {offset}: {message}")


@dataclass(frozen=True)
class RawMessage:
    """One MCAP message as stored: its topic, schema name and encoding, log time and bytes."""

    topic: str
    schema_name: str
    schema_encoding: str
    schema_data: bytes
    message_encoding: str
    log_time_ns: int
    data: bytes


def scan(path: str | os.PathLike[str], *, report: ScanReport | None = None) -> Iterator[RawMessage]:
    """Yield every message of the MCAP file at ``path`` in file order, reading records front to
    back (no summary needed) and checking every chunk's CRC. At the first damage (a truncated
    record, a bad CRC, an undecodable chunk) the damage is described in ``report.error`` with
    its byte offset, and reading goes on after a damaged chunk whose framing is intact, or stops
    when the framing itself is broken. ``report`` is filled in as reading goes.

    A file that is not MCAP at all raises :class:`RecordingError`.
    """
    path = Path(path)
    try:
        size = path.stat().st_size
        f = open(path, "rb")  # noqa: SIM115 - closed by the `with f:` below, once open errors are translated
    except OSError as exc:
        raise RecordingError(f"{path}: cannot open ({exc})") from None
    rep = report if report is not None else ScanReport(str(path), size)
    rep.size_bytes = size
    with f:
        yield from _Scanner(rep, path).file(f, size)


def _decompress(chunk: Chunk) -> bytes:
    if chunk.compression == "zstd":
        import zstandard

        return zstandard.ZstdDecompressor().decompress(chunk.data, max_output_size=chunk.uncompressed_size)
    if chunk.compression == "lz4":
        import lz4.frame

        data: bytes = lz4.frame.decompress(chunk.data)  # lz4 is untyped
        return data
    if chunk.compression == "":
        return bytes(chunk.data)
    raise RecordingError(f"unknown chunk compression {chunk.compression!r}")


class _Scanner:
    """One pass over one file: the schemas and channels seen so far, and the report it fills."""

    def __init__(self, report: ScanReport, path: Path):
        self.report = report
        self.path = path
        self.schemas: dict[int, tuple[str, str, bytes]] = {}  # id -> name, encoding, data
        self.channels: dict[int, tuple[str, int, str]] = {}  # id -> topic, schema id, message encoding

    def damage(self, message: str, offset: int) -> None:
        """Damage at byte ``offset``: into the report, and to the log as it is found."""
        logger.info("%s: damage at offset %d: %s", self.path, offset, message)
        self.report.damage(message, offset)

    def file(self, f: BinaryIO, size: int) -> Iterator[RawMessage]:
        """The top-level records of the file, from the magic to the footer or the damage."""
        rep = self.report
        magic = f.read(8)
        if magic != MCAP_MAGIC:
            raise RecordingError(
                f"{self.path}: not an MCAP file (the first 8 bytes are {magic!r}, expected the MCAP magic)", offset=0
            )
        offset = 8
        rep.readable_bytes = 8
        footer_seen = False
        while True:
            head = f.read(_RECORD_HEAD.size)
            if not head:
                if not footer_seen:
                    self.damage(
                        f"file ends at offset {offset} without a footer (the recording was not closed; "
                        "every chunk before it is readable)",
                        offset,
                    )
                break
            if len(head) < _RECORD_HEAD.size:
                self.damage(f"truncated record header at offset {offset} ({len(head)} of 9 bytes)", offset)
                break
            opcode, length = _RECORD_HEAD.unpack(head)
            if offset + 9 + length > size:
                self.damage(
                    f"truncated record at offset {offset}: opcode 0x{opcode:02x} claims {length} bytes, "
                    f"the file ends {size - offset - 9} bytes later",
                    offset,
                )
                break
            body = f.read(length)
            try:
                if opcode == Opcode.FOOTER:
                    Footer.read(_stream(body))
                    footer_seen = True
                    tail = f.read(8)
                    if tail != MCAP_MAGIC:
                        self.damage(
                            f"footer at offset {offset} is not followed by the closing magic", offset + 9 + length
                        )
                    offset += 9 + length + len(tail)
                    rep.readable_bytes = offset
                    break
                yield from self._top_record(opcode, head, body, offset)
            except (McapError, RecordingError, struct.error, UnicodeDecodeError, ValueError, EOFError) as exc:
                self.damage(f"corrupt record at offset {offset} (opcode 0x{opcode:02x}: {exc})", offset)
                if opcode == Opcode.CHUNK:
                    rep.bad_chunks += 1
                    offset += 9 + length  # the framing held: read on after this chunk
                    continue
                break
            offset += 9 + length
            if rep.error is None:
                rep.readable_bytes = offset
        rep.complete = footer_seen and rep.error is None

    def _top_record(self, opcode: int, head: bytes, body: bytes, offset: int) -> Iterator[RawMessage]:
        """One record outside the chunks (the footer aside). Records this reader has no use for
        (indexes, attachments, metadata, ...) are passed over."""
        rep = self.report
        if opcode == Opcode.HEADER:
            header = Header.read(_stream(body))
            rep.profile = header.profile
            rep.writer_library = header.library  # the library that wrote the file
        elif opcode == Opcode.CHUNK:
            yield from self._chunk(Chunk.read(_stream(body)), offset)
        elif opcode in _CONTENT_RECORDS:
            yield from self._records(head + body, offset)
        elif opcode == Opcode.DATA_END:
            DataEnd.read(_stream(body))
        elif opcode == Opcode.STATISTICS:
            Statistics.read(_stream(body))
            rep.has_summary = True
        elif opcode == 0x00 or opcode >= _FIRST_PRIVATE_OPCODE:
            raise RecordingError(f"invalid opcode 0x{opcode:02x}")

    def _chunk(self, chunk: Chunk, offset: int) -> Iterator[RawMessage]:
        """A chunk's messages, once its size and CRC are checked; a damaged one is skipped."""
        rep = self.report
        rep.chunks += 1
        rep.compressions[chunk.compression or "none"] = rep.compressions.get(chunk.compression or "none", 0) + 1
        try:
            data = _decompress(chunk)
            if len(data) != chunk.uncompressed_size:
                raise RecordingError(f"uncompressed size {len(data)} != {chunk.uncompressed_size}")
            if chunk.uncompressed_crc and zlib.crc32(data) != chunk.uncompressed_crc:
                raise RecordingError(
                    f"CRC mismatch: stored 0x{chunk.uncompressed_crc:08x}, computed 0x{zlib.crc32(data):08x}"
                )
        except Exception as exc:
            rep.bad_chunks += 1
            self.damage(f"corrupt chunk at offset {offset} ({exc}); skipped", offset)
        else:
            yield from self._records(data, offset)

    def _records(self, content: bytes, where: int) -> Iterator[RawMessage]:
        """The schemas, channels and messages of a chunk's (or the file's) record stream."""
        pos = 0
        while pos < len(content):
            opcode, length = _RECORD_HEAD.unpack_from(content, pos)
            body = content[pos + 9 : pos + 9 + length]
            if len(body) != length:
                raise RecordingError("record runs past the end of the chunk", offset=where)
            if opcode == Opcode.SCHEMA:
                s = Schema.read(_stream(body))
                self.schemas[s.id] = (s.name, s.encoding, bytes(s.data))
            elif opcode == Opcode.CHANNEL:
                c = Channel.read(_stream(body))
                self.channels[c.id] = (c.topic, c.schema_id, c.message_encoding)
                self.report.schemas_by_topic[c.topic] = self.schemas.get(c.schema_id, ("",))[0]
            elif opcode == Opcode.MESSAGE:
                out = self._message(Message.read(_stream(body), length), where)
                if out is not None:
                    yield out
            pos += 9 + length

    def _message(self, rec: Message, where: int) -> RawMessage | None:
        ch = self.channels.get(rec.channel_id)
        rep = self.report
        if ch is None:
            self.damage(f"message on unknown channel id {rec.channel_id}", where)
            return None
        topic, sid, enc = ch
        sname, sencoding, sdata = self.schemas.get(sid, ("", "", b""))
        rep.messages += 1
        rep.messages_by_topic[topic] = rep.messages_by_topic.get(topic, 0) + 1
        rep.start_ns = rec.log_time if rep.start_ns is None else min(rep.start_ns, rec.log_time)
        rep.end_ns = rec.log_time if rep.end_ns is None else max(rep.end_ns, rec.log_time)
        return RawMessage(topic, sname, sencoding, sdata, enc, rec.log_time, bytes(rec.data))


def _stream(body: bytes) -> ReadDataStream:
    return ReadDataStream(BytesIO(body))
