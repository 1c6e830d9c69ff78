"""Reading tiltscan recordings back, whole or damaged: the messages, and a check of the file.

:func:`read_recording` decodes the messages :func:`core.io.scan.scan` finds (with
:class:`core.io.codec.MessageDecoder`), in the order they were written; :func:`check_recording`
reads the whole file and reports what it holds and the first damage, with its byte offset (it
is ``tiltscan recording check``).
"""

from __future__ import annotations

import logging
import os
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from typing import Any

from core.io.codec import MessageDecoder
from core.io.scan import ScanReport, scan
from core.io.schemas import SNAPSHOT_TOPICS, TOPICS, RecordingError

__all__ = ["RecordedMessage", "check_recording", "read_recording"]

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class RecordedMessage:
    """One decoded message of a recording: its ``topic``, MCAP log time and the value, a
    ``core.types`` message (or a ``Cloud`` / ``Trajectory`` for the map and plan topics, the
    :class:`~core.io.snapshot.StartSnapshot` for /snapshot/state)."""

    topic: str
    log_time_ns: int
    value: Any


def read_recording(
    path: str | os.PathLike[str],
    *,
    topics: Iterable[str] | None = None,
    report: ScanReport | None = None,
    strict: bool = False,
) -> Iterator[RecordedMessage]:
    """Decode the tiltscan messages of a recording in the order they were written.

    ``topics`` limits the output to those topics (the sonar's image, frame and spec topics are
    read together, and so are the start snapshot's, which comes out whole on /snapshot/state).
    Display-only topics are skipped. A damaged file yields what is readable and describes the
    damage in ``report``; with ``strict`` it raises :class:`RecordingError` naming the offset
    instead, after yielding what came before it.
    """
    rep = report if report is not None else ScanReport(str(path), 0)
    wanted = None if topics is None else set(topics)
    if wanted is not None and "/sonar/frame" in wanted:
        wanted |= {"/sonar/image", "/sonar/spec"}
    if wanted is not None and "/snapshot/state" in wanted:
        wanted |= set(SNAPSHOT_TOPICS)
    decoder = MessageDecoder()
    for raw in scan(path, report=rep):
        if wanted is not None and raw.topic not in wanted:
            continue
        if raw.message_encoding != "json" or raw.topic not in TOPICS:
            continue
        try:
            value = decoder.decode(raw.topic, raw.log_time_ns, raw.data)
        except (RecordingError, ValueError) as exc:
            if strict:
                raise RecordingError(f"{path}: {exc}") from None
            logger.info("%s: %s at log time %d ns does not decode: %s", path, raw.topic, raw.log_time_ns, exc)
            rep.bad_messages += 1
            rep.problems.append(f"{raw.topic} at log time {raw.log_time_ns} ns: {exc}")
            continue
        if value is not None and raw.topic != "/sonar/spec":
            yield RecordedMessage(raw.topic, raw.log_time_ns, value)
    if strict and rep.error is not None:
        raise RecordingError(f"{path}: {rep.error}", offset=rep.error_offset)


def check_recording(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Read the whole file and report what it holds and whether it is complete: chunks,
    messages per topic, time span, and the first damage with its byte offset. Decodes every
    tiltscan message too, so a message that does not parse is reported as well."""
    rep = ScanReport(str(path), 0)
    decoded = 0
    for _ in read_recording(path, report=rep):
        decoded += 1
    if rep.bad_messages:
        rep.complete = False
    out = rep.to_dict()
    out["decoded_messages"] = decoded
    return out
