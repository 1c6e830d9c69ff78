"""Oculus log files (``.oculus``): the sonar's own messages, each stamped with when it arrived.

This is the record format of Blueprint Subsea's Oculus ViewPoint software, as its SDK declares
the two structures (``RmLogHeader``, ``RmLogItem``; repeated with fixed-size types by the
oculus_driver project's ``Recorder.h``). They are plain C structs, little-endian, with natural
alignment (not packed), which gives these layouts:

=================  ======  =====================================================
LogHeader (48 B)   offset  field
=================  ======  =====================================================
u32 fileHeader     0       0x11223344
u32 sizeHeader     4       48
char source[16]    8       "Oculus", NUL-padded
u16 version        24      file version (we write 1)
u16 encryption     26      0 = none
i64 key            32      0
f64 time           40      creation time [s since the Unix epoch]
=================  ======  =====================================================

=================  ======  =====================================================
LogItem (40 B)     offset  field
=================  ======  =====================================================
u32 itemHeader     0       0xaabbccdd
u32 sizeHeader     4       40
u16 type           8       10 = rt_oculusSonar (a raw Oculus network message)
u16 version        10      0
f64 time           16      arrival time [s since the Unix epoch]
u16 compression    24      0 = none (1 = Qt's qCompress: a 4-byte big-endian size, then zlib)
u32 originalSize   28      payload size before compression
u32 payloadSize    32      payload size in the file
=================  ======  =====================================================

A reader takes each structure's size from its ``sizeHeader``, so a writer with other padding
still reads. Items of other types are skipped. The payload of an rt_oculusSonar item is one whole
Oculus message (header included), so :func:`core.io.oculus.parse_ping` reads it as it reads the
network stream.
"""

from __future__ import annotations

import os
import struct
import time
import zlib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

from core.io.oculus import OculusError

__all__ = [
    "FILE_MAGIC",
    "ITEM_MAGIC",
    "RT_OCULUS_SONAR",
    "LogRecord",
    "OculusLogWriter",
    "is_oculus_log",
    "read_oculus_log",
]

FILE_MAGIC = 0x11223344
ITEM_MAGIC = 0xAABBCCDD
RT_OCULUS_SONAR = 10
_HEADER = struct.Struct("<II16sHHxxxxqd")  # 48 bytes
_ITEM = struct.Struct("<IIHHxxxxdHxxIIxxxx")  # 40 bytes
_MAX_PAYLOAD = 64 << 20


@dataclass(frozen=True)
class LogRecord:
    """One item: its type, arrival time [s since the Unix epoch], payload and file offset."""

    type: int
    time_s: float
    payload: bytes
    offset: int


class OculusLogWriter:
    """Append Oculus messages to a ``.oculus`` log (the file header is written when it is made).
    Each :meth:`write` is flushed: a crash loses at most the item being written."""

    def __init__(self, path: str | os.PathLike[str], *, created_s: float | None = None):
        self.path = Path(path)
        self._file: BinaryIO | None = open(self.path, "wb")  # noqa: SIM115 - held open until close()
        created = time.time() if created_s is None else float(created_s)
        self._file.write(_HEADER.pack(FILE_MAGIC, _HEADER.size, b"Oculus", 1, 0, 0, created))
        self._file.flush()
        self.items = 0
        self.bytes = _HEADER.size

    def write(self, message: bytes, *, time_s: float | None = None, record_type: int = RT_OCULUS_SONAR) -> None:
        """One message, stamped ``time_s`` [s since the Unix epoch] (default: now)."""
        if self._file is None:
            raise ValueError(f"{self.path}: the log is closed")
        t = time.time() if time_s is None else float(time_s)
        n = len(message)
        self._file.write(_ITEM.pack(ITEM_MAGIC, _ITEM.size, record_type, 0, t, 0, n, n))
        self._file.write(message)
        self._file.flush()
        self.items += 1
        self.bytes += _ITEM.size + n

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None

    def __enter__(self) -> OculusLogWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def is_oculus_log(path: str | os.PathLike[str]) -> bool:
    """True if the file starts with the log's magic number."""
    try:
        with open(path, "rb") as f:
            head = f.read(4)
    except OSError:
        return False
    return len(head) == 4 and struct.unpack("<I", head)[0] == FILE_MAGIC


def read_oculus_log(
    path: str | os.PathLike[str], *, types: tuple[int, ...] = (RT_OCULUS_SONAR,)
) -> Iterator[LogRecord]:
    """The items of ``types`` in file order. A bad magic number, a size past the end of the file or
    a payload that does not decompress raises :class:`core.io.oculus.OculusError` naming the
    file and the byte offset; a file cut short in its last item ends the iteration there (a
    recording that was stopped by a crash)."""
    path = Path(path)
    size = path.stat().st_size
    with open(path, "rb") as f:
        head = f.read(_HEADER.size)
        if len(head) < 8:
            raise OculusError(f"{path}: offset 0: too short for an Oculus log header ({len(head)} bytes)")
        magic, header_size = struct.unpack_from("<II", head)
        if magic != FILE_MAGIC:
            raise OculusError(f"{path}: offset 0: not an Oculus log (magic 0x{magic:08x}, expected 0x{FILE_MAGIC:08x})")
        if not 8 <= header_size <= 4096:
            raise OculusError(f"{path}: offset 4: header size {header_size} is not plausible")
        offset = header_size
        f.seek(offset)
        while True:
            item = f.read(_ITEM.size)
            if not item:
                return
            if len(item) < 8:
                return  # cut short in the last item's header
            magic, item_size = struct.unpack_from("<II", item)
            if magic != ITEM_MAGIC:
                raise OculusError(
                    f"{path}: offset {offset}: bad item magic 0x{magic:08x} (expected 0x{ITEM_MAGIC:08x})"
                )
            if item_size < _ITEM.size:
                raise OculusError(f"{path}: offset {offset + 4}: item header size {item_size} < {_ITEM.size}")
            if len(item) < _ITEM.size:
                return
            _, _, rtype, _, t, compression, original, payload_size = _ITEM.unpack(item)
            if payload_size > _MAX_PAYLOAD or offset + item_size + payload_size > size:
                if offset + item_size + payload_size > size and payload_size <= _MAX_PAYLOAD:
                    return  # the last item, cut short
                raise OculusError(f"{path}: offset {offset + 32}: payload size {payload_size} is not plausible")
            f.seek(offset + item_size)
            payload = f.read(payload_size)
            if rtype in types:
                if compression == 1:
                    try:
                        payload = zlib.decompress(payload[4:])
                    except zlib.error as exc:
                        raise OculusError(f"{path}: offset {offset}: payload does not decompress ({exc})") from None
                elif compression != 0:
                    raise OculusError(f"{path}: offset {offset + 24}: unknown compression {compression}")
                if len(payload) != original:
                    raise OculusError(
                        f"{path}: offset {offset + 28}: payload is {len(payload)} bytes, the item says {original}"
                    )
                yield LogRecord(rtype, t, payload, offset)
            offset += item_size + payload_size
