"""recover: every complete record of a cut log rewritten into an indexed, readable file."""

from __future__ import annotations

import logging
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mcap.records import Attachment, Channel, Header, Message, Metadata, Schema
from mcap.writer import CompressionType, Writer

from workbench.logformat.reader import _Stream
from workbench.model.errors import LogFormatError

log = logging.getLogger(__name__)

# -- recovery -------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class RecoverReport:
    """What :func:`recover` copied, and where and why reading the source stopped."""

    src: Path
    dst: Path
    messages: int
    channels: int
    metadata: int
    attachments: int
    truncated: bool
    detail: str  # the read error at the cut, "" when the source was complete


def recover(src: str | Path, dst: str | Path) -> RecoverReport:
    """Return a report after rewriting every complete record of ``src`` into an indexed ``dst``."""
    src_p, dst_p = Path(src), Path(dst)
    if dst_p.exists() and src_p.exists() and dst_p.samefile(src_p):
        raise LogFormatError(f"recover: {dst_p} is the source file; choose another output")
    stream = _Stream(src_p)
    records = stream.records()
    try:
        out = open(dst_p, "wb")
    except OSError as err:
        raise LogFormatError(f"cannot create {dst_p}: {err.strerror}") from err
    try:
        counts = _copy_records(records, Writer(out, compression=CompressionType.ZSTD))
    except OSError as err:
        raise LogFormatError(f"cannot write {dst_p}: {err.strerror}") from err
    finally:
        out.close()
    log.info("recovered %d messages from %s into %s (cut: %s)", counts[0], src_p, dst_p,
             stream.cut or "none")
    return RecoverReport(src_p, dst_p, *counts, stream.cut is not None, stream.cut or "")


def _copy_records(records: Iterator[Any], writer: Writer) -> tuple[int, int, int, int]:
    """Return (messages, channels, metadata, attachments) after copying ``records``."""
    schemas: dict[int, int] = {0: 0}
    channels: dict[int, int] = {}
    n_msg = n_meta = n_att = 0
    started = False
    for rec in records:
        if isinstance(rec, Header):
            writer.start(profile=rec.profile, library=rec.library)
            started = True
        elif not started:
            writer.start()
            started = True
        if isinstance(rec, Schema):
            schemas[rec.id] = writer.register_schema(rec.name, rec.encoding, rec.data)
        elif isinstance(rec, Channel):
            channels[rec.id] = writer.register_channel(
                rec.topic, rec.message_encoding, schemas.get(rec.schema_id, 0), rec.metadata
            )
        elif isinstance(rec, Message) and rec.channel_id in channels:
            writer.add_message(channels[rec.channel_id], rec.log_time, rec.data,
                               rec.publish_time, rec.sequence)
            n_msg += 1
        elif isinstance(rec, Metadata):
            writer.add_metadata(rec.name, rec.metadata)
            n_meta += 1
        elif isinstance(rec, Attachment):
            writer.add_attachment(rec.create_time, rec.log_time, rec.name, rec.media_type,
                                  rec.data)
            n_att += 1
    if not started:
        writer.start()
    writer.finish()
    return n_msg, len(channels), n_meta, n_att
